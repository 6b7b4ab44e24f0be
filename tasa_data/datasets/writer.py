"""The durable episode writer: finished episodes go into a LeRobot v3.0 dataset that loads after every save.

Stock lerobot keeps its parquet writers open and buffers episode metadata until `finalize()`, so a killed
recorder loses the whole session. This writer never leaves the dataset in that state:

1. the finished episode (arrays, task string, sidecar record, ground truth) is written to a journal file
   `meta/tasa/journal/episode_NNNNNN.npz` (temporary name, fsync, rename): from here the episode is safe
   (`journal.py`);
2. it is appended to the LeRobot dataset (`appender.py`, `PUBLISH_ORDER`): its video, `meta/tasks.parquet`
   (a new task string), its own episodes-metadata file, `meta/stats.json`, `meta/info.json` and last its own
   data file (the commit point), each written in `meta/tasa/staging/`, fsynced and renamed into place; in this
   order every prefix loads correctly with stock lerobot or is refused by it;
3. the ground truth and the sidecar record are saved, and the journal file is removed (`journal.py`).

`write_episodes` does the same for many finished episodes at once (`tasa-sim generate`): each group
of them that fits one data file gets one journal file, one data file and one episodes-metadata file, and one
update of stats.json and info.json (`LeRobotAppender.append_group`, `batch.py`), so a short episode no longer
pays the fixed cost of a commit. The recorder keeps one durable commit per episode.

A camera's frames (a `video` feature) travel raw in the journal; in step 2 they are encoded with lerobot's
`StreamingVideoEncoder` into `videos/<key>/chunk-XXX/file-XXX.mp4` (one file per episode, `video.py`), which
is fsynced and renamed into place before anything names it. A kill before the commit leaves an mp4 no
episode refers to: repair quarantines it and the journal replay encodes the episode again.

`repair.repair(root)` (run by `open()` on every start, and by `tasa-dataset repair`) puts the dataset back in
a loadable state after a kill at any of these points: it quarantines files no committed episode refers to
and temporary files, rebuilds info and stats from the committed episodes, trims a torn sidecar line, and
replays the journal.
Where staged files go, how they are published and the writer lock are `durable.py`'s.
The layout is the one lerobot itself produces when it resumes a dataset (a new file per session), so stock
`LeRobotDataset(repo_id, root=...)` loads the result. lerobot is imported lazily (it pulls in torch).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tasa_data.datasets import sidecar, video
from tasa_data.datasets.appender import LeRobotAppender, create_info
from tasa_data.datasets.durable import writer_lock
from tasa_data.datasets.errors import DatasetWriterError
from tasa_data.datasets.journal import JournalEntry, JournalGroup, finish_episode, finish_group
from tasa_data.datasets.repair import RepairReport, finish_interrupted_edit, repair_locked
from tasa_data.datasets.sidecar import CameraSpec, EpisodeRecord
from tasa_data.datasets.tasks import get_task
from tasa_data.hand import DEFAULT_PROFILE, HandProfile

log = logging.getLogger(__name__)


def _warm_imports(videos: bool = False) -> None:
    """Import what an append needs now: importing torch and datasets later, on the writer thread, would hold
    the GIL for seconds while an episode is being recorded."""
    import datasets  # noqa: F401
    import pandas  # noqa: F401
    import pyarrow.parquet  # noqa: F401
    from lerobot.datasets import compute_stats, feature_utils, utils  # noqa: F401

    if videos:
        video.warm_imports()


def _stack_camera_frames(key: str, frames: Any, shape: tuple[int, ...]) -> NDArray[np.uint8]:
    """A camera's frames (a list of H x W x 3 uint8 arrays, or one T x H x W x 3 array) as one array."""
    try:
        arr = np.stack(frames) if isinstance(frames, list | tuple) else np.asarray(frames)
    except (ValueError, TypeError) as e:
        raise ValueError(f"frames[{key!r}]: the camera frames do not stack ({e}): check the camera stream") from None
    if arr.dtype != np.uint8:
        raise ValueError(f"frames[{key!r}] must be uint8 images, got {arr.dtype}")
    if arr.ndim != 1 + len(shape) or tuple(arr.shape[1:]) != shape:
        raise ValueError(
            f"frames[{key!r}] has shape {arr.shape}, expected (T, {', '.join(map(str, shape))}): check that "
            "devices.camera.config width/height match the camera"
        )
    return arr


def _now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


class DatasetWriter:
    """Writes finished episodes of one task into a LeRobot dataset, durably; resumes an existing one.

    root: dataset folder (created if missing). task: catalogue name (`self_touch`, `pencil`, ...).
    fps: frame rate of the recording. profile: the hand profile (feature names and sizes).
    rig: `real`, `sim`, `fake` or `import`, stored in each record. repo_id: default `local/<folder name>`.
    cameras: cameras recorded as video features (`observation.images.<name>`, with a `timing.camera_<name>_ns`
    column); a dataset keeps the cameras it was created with.
    """

    def __init__(
        self,
        root: str | Path,
        task: str,
        fps: int = 10,
        profile: HandProfile = DEFAULT_PROFILE,
        rig: str = "sim",
        repo_id: str | None = None,
        cameras: Sequence[CameraSpec] = (),
    ) -> None:
        self.root = Path(root)
        self.task = get_task(task)
        self.fps = int(fps)
        if self.fps <= 0:
            raise DatasetWriterError(f"fps must be positive, got {fps}")
        if rig not in sidecar.RIGS:
            raise DatasetWriterError(f"rig {rig!r} is not one of {sidecar.RIGS}")
        self.profile = profile
        self.rig = rig
        self.repo_id = repo_id or f"local/{self.root.name}"
        self.cameras = tuple(cameras)
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise DatasetWriterError(f"camera names must be distinct, got {names}")
        self.features = profile.feature_spec()
        for cam in self.cameras:
            self.features.update(cam.features())
        self._appender: LeRobotAppender | None = None
        self._lock_fd: int | None = None
        self._lock_cm: contextlib.AbstractContextManager[int] | None = None
        self.last_repair: RepairReport | None = None
        self.commit_seconds: list[float] = []

    # ----- lifecycle -----
    def open(self) -> DatasetWriter:
        """Create the dataset, or resume it (repairing it first if the last session was killed)."""
        if self._appender is not None:
            return self
        finish_interrupted_edit(self.root)  # e.g. a killed compaction: old or new dataset, never a mix
        self.root.mkdir(parents=True, exist_ok=True)
        cm = writer_lock(self.root)
        self._lock_fd = cm.__enter__()
        self._lock_cm = cm
        try:
            info_path = self.root / "meta" / "info.json"
            if info_path.exists():
                self._check_compatible()
                self.last_repair = repair_locked(self.root)
                if self.last_repair.changed:
                    log.warning("repaired %s", self.last_repair)
            else:
                self._create()
            for cam in self.cameras:
                try:
                    cam.encoder_config()
                except ValueError as e:
                    raise DatasetWriterError(
                        f"camera {cam.name!r}: {e}: set devices.camera.config.codec (h264, or libsvtav1 as lerobot)"
                    ) from None
            sidecar.write_dataset_info(self.root, self._dataset_info())
            _warm_imports(videos=bool(self.cameras))
            self._appender = LeRobotAppender(self.root)
        except BaseException:
            self._release_lock()
            raise
        log.info("dataset %s open for writing: %d episodes", self.root, self.num_episodes)
        return self

    def _dataset_info(self) -> dict[str, Any]:
        info = {
            "task": self.task.name,
            "fps": self.fps,
            "profile": self.profile.to_dict(),
            "repo_id": self.repo_id,
            "rig": self.rig,
        }
        if self.cameras:  # how the videos are encoded, also when a crash replay encodes one again
            info["cameras"] = [c.to_dict() for c in self.cameras]
        return info

    def _create(self) -> None:
        leftovers = [p.name for p in self.root.iterdir() if p.name != "meta"]
        leftovers += (
            [p.name for p in (self.root / "meta").iterdir() if p.name != "tasa"]
            if (self.root / "meta").is_dir()
            else []
        )
        if leftovers:
            raise DatasetWriterError(
                f"{self.root} holds {sorted(leftovers)} but no meta/info.json: not a dataset this toolkit can "
                "resume; choose an empty or new --root"
            )
        create_info(self.root, self.fps, self.features, use_videos=bool(self.cameras))

    def _check_compatible(self) -> None:
        existing = sidecar.read_dataset_info(self.root)
        info = json.loads((self.root / "meta" / "info.json").read_text(encoding="utf-8"))
        problems = []
        if existing.get("task") not in (None, self.task.name):
            problems.append(f"task {existing['task']!r} (asked {self.task.name!r})")
        if info.get("fps") != self.fps:
            problems.append(f"fps {info.get('fps')} (asked {self.fps})")
        if "profile" in existing and existing["profile"] != self.profile.to_dict():
            problems.append(f"hand profile {existing['profile']} (asked {self.profile.to_dict()})")
        feats = info.get("features", {})
        have_video = sorted(k for k, ft in feats.items() if isinstance(ft, dict) and ft.get("dtype") == "video")
        asked_video = sorted(c.feature_key for c in self.cameras)
        skip: set[str] = set()
        if have_video != asked_video:
            if not have_video:
                problems.append(
                    f"no camera (asked {', '.join(asked_video)}: leave devices.camera out of the rig config)"
                )
            elif not asked_video:
                problems.append(f"camera video {', '.join(have_video)} (asked none: name the camera in devices.camera)")
            else:
                problems.append(f"camera videos {have_video} (asked {asked_video})")
            skip = {k for c in self.cameras for k in c.features()}
        for key, ft in self.features.items():
            if key in skip:
                continue
            have = feats.get(key)
            if have is None or have.get("dtype") != ft["dtype"] or tuple(have.get("shape", ())) != tuple(ft["shape"]):
                problems.append(
                    f"feature {key} {have and (have.get('dtype'), have.get('shape'))} (asked "
                    f"{(ft['dtype'], ft['shape'])})"
                )
        if problems:
            raise DatasetWriterError(
                f"dataset {self.root} was recorded with " + "; ".join(problems) + ": record into another --root"
            )

    def _release_lock(self) -> None:
        if self._lock_cm is not None:
            self._lock_cm.__exit__(None, None, None)
        self._lock_cm = None
        self._lock_fd = None

    def close(self) -> None:
        """Release the dataset; every written episode is already on disk."""
        self._appender = None
        self._release_lock()

    def __enter__(self) -> DatasetWriter:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._appender is not None

    @property
    def num_episodes(self) -> int:
        if self._appender is None:
            try:
                return int(json.loads((self.root / "meta" / "info.json").read_text())["total_episodes"])
            except (OSError, KeyError, json.JSONDecodeError):
                return 0
        return self._appender.num_episodes

    # ----- writing -----
    def validate_frames(self, frames: Mapping[str, Any]) -> tuple[dict[str, NDArray[Any]], str, int]:
        """Frames as the contract's dtypes and shapes; raises ValueError naming the key that is wrong."""
        task_string = frames.get("task")
        if not isinstance(task_string, str) or not task_string:
            raise ValueError("frames['task'] must be the episode's task string (a non-empty str)")
        missing = [k for k in self.features if k not in frames]
        extra = [k for k in frames if k != "task" and k not in self.features]
        if missing or extra:
            raise ValueError(f"frames keys do not match the dataset contract: missing {missing}, unexpected {extra}")
        out: dict[str, NDArray[Any]] = {}
        length = None
        for key, ft in self.features.items():
            shape = tuple(ft["shape"])
            if ft["dtype"] == "video":
                arr = _stack_camera_frames(key, frames[key], shape)
            else:
                arr = np.asarray(frames[key])
            if shape == (1,) and arr.ndim == 1:
                arr = arr.reshape(-1, 1)
            if arr.ndim != 1 + len(shape) or tuple(arr.shape[1:]) != shape:
                raise ValueError(f"frames[{key!r}] has shape {arr.shape}, expected (T, {', '.join(map(str, shape))})")
            if length is None:
                length = arr.shape[0]
            elif arr.shape[0] != length:
                raise ValueError(f"frames[{key!r}] has {arr.shape[0]} frames, other keys have {length}")
            if ft["dtype"] == "video":
                pass
            elif ft["dtype"].startswith("float"):
                if not np.issubdtype(arr.dtype, np.number):
                    raise ValueError(f"frames[{key!r}] must be numeric, got {arr.dtype}")
                arr = arr.astype(ft["dtype"], copy=False)
                if not np.isfinite(arr).all():
                    raise ValueError(f"frames[{key!r}] holds NaN or inf: check the {key} stream")
            else:
                if not np.issubdtype(arr.dtype, np.integer):
                    raise ValueError(f"frames[{key!r}] must be integer ({ft['dtype']}), got {arr.dtype}")
                arr = arr.astype(ft["dtype"], copy=False)
            out[key] = np.ascontiguousarray(arr)
        if not length:
            raise ValueError("an episode needs at least one frame")
        return out, task_string, int(length)

    def _entry(
        self,
        frames: Mapping[str, Any],
        record: EpisodeRecord,
        ground_truth: Mapping[str, NDArray[Any]] | None,
        index: int,
    ) -> JournalEntry:
        """The checked episode as journal entry `index` (its record completed with index, split, length, rig)."""
        arrays, task_string, length = self.validate_frames(frames)
        gt = {}
        for k, v in (ground_truth or {}).items():
            a = np.asarray(v)
            if a.dtype == object:
                raise ValueError(f"ground_truth[{k!r}] is an object array; only numeric arrays are kept")
            gt[str(k)] = a
        if record.task != self.task.name:
            raise ValueError(f"record.task is {record.task!r} but this dataset holds task {self.task.name!r}")
        try:
            record.condition = self.task.validate(record.condition)
        except ValueError as e:
            raise ValueError(f"episode record for task {self.task.name!r}: {e}") from None
        record.episode_index = index
        # The split follows the catalogue (self-touch splits by episode index, which only the writer knows).
        record.split = self.task.split(record.condition, index)
        record.length = length
        record.rig = self.rig
        if not record.recorded_at:
            record.recorded_at = _now_iso()
        record.validate()
        return JournalEntry(index, arrays, task_string, record, gt)

    def write_episode(
        self,
        frames: Mapping[str, Any],
        record: EpisodeRecord,
        ground_truth: Mapping[str, NDArray[Any]] | None = None,
    ) -> int:
        """Append one finished episode; when this returns it is on disk, in the dataset and in the sidecar."""
        appender = self._open_appender()
        entry = self._entry(frames, record, ground_truth, appender.num_episodes)
        t0 = time.perf_counter()
        index = entry.episode_index
        entry.save(self.root)  # durable from here: a kill now is replayed by repair on the next start
        appender.append(entry.frames, entry.task_string)
        finish_episode(self.root, entry, have_record=False)
        self.commit_seconds.append(time.perf_counter() - t0)
        log.info("saved episode %d (%d frames) in %.2f s", index, entry.record.length, self.commit_seconds[-1])
        return index

    def write_episodes(
        self, episodes: Iterable[tuple[Mapping[str, Any], EpisodeRecord, Mapping[str, NDArray[Any]] | None]]
    ) -> list[int]:
        """Append many finished episodes (frames, record, ground truth) as few group commits; their indices.

        For writers that have whole episodes at hand (generation, import, resample): consecutive episodes that
        fit one data file under the dataset's data_files_size_in_mb form a group with one journal file, one
        data file and one episodes-metadata file, and stats.json and info.json are written once per group. A
        group is committed by one rename (its data file), so after a kill repair replays or finishes each group
        whole, never a part. Every episode is checked before anything is written: a bad one raises and writes
        nothing. A dataset with cameras is written episode by episode (each episode's videos are its own files;
        the episodes before a bad one are then written).
        When this returns every episode is on disk, in the dataset and in the sidecar.
        """
        appender = self._open_appender()
        items = list(episodes)
        if self.cameras or appender.video_keys:
            return [self.write_episode(frames, record, gt) for frames, record, gt in items]
        first = appender.num_episodes
        entries = [self._entry(f, r, gt, first + i) for i, (f, r, gt) in enumerate(items)]
        sizes = appender.group_sizes([e.record.length or 0 for e in entries], appender.frame_bytes())
        start = 0
        for size in sizes:
            t0 = time.perf_counter()
            group = JournalGroup(entries[start : start + size])
            group.save(self.root)  # durable from here: a kill now is replayed whole by repair
            appender.append_group([(e.frames, e.task_string) for e in group.entries])
            finish_group(self.root, group)
            seconds = time.perf_counter() - t0
            self.commit_seconds.extend([seconds / size] * size)
            log.info("saved episodes %d..%d as one group in %.2f s", group.first, group.first + size - 1, seconds)
            start += size
        return [e.episode_index for e in entries]

    def _open_appender(self) -> LeRobotAppender:
        if self._appender is None:
            raise DatasetWriterError(f"dataset writer for {self.root} is not open: call open() first")
        return self._appender


# ----------------------------------------------------------------------------------------------------------
# the asynchronous front
# ----------------------------------------------------------------------------------------------------------


@dataclass
class _Job:
    frames: Mapping[str, Any]
    record: EpisodeRecord
    ground_truth: Mapping[str, NDArray[Any]] | None
    future: Future[int]


class AsyncEpisodeWriter:
    """Takes finished episodes on a queue and writes them on the `dataset-writer` thread.

    `submit` returns at once with a Future of the episode index, so the real-time threads never wait on
    disk; `flush()` waits for every submitted episode. The owner starts and stops the thread (`with` works).
    """

    def __init__(
        self,
        writer: DatasetWriter,
        on_saved: Callable[[int, EpisodeRecord], None] | None = None,
        on_error: Callable[[BaseException, EpisodeRecord], None] | None = None,
    ) -> None:
        self.writer = writer
        self.on_saved = on_saved
        self.on_error = on_error
        self._queue: queue.Queue[_Job | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._pending = 0
        self._cond = threading.Condition()
        self.errors: list[BaseException] = []

    def start(self) -> AsyncEpisodeWriter:
        if self._thread is None:
            if not self.writer.is_open:
                self.writer.open()
            self._thread = threading.Thread(target=self._run, name="dataset-writer", daemon=True)
            self._thread.start()
        return self

    def submit(
        self, frames: Mapping[str, Any], record: EpisodeRecord, ground_truth: Mapping[str, NDArray[Any]] | None = None
    ) -> Future[int]:
        """Queue a finished episode (the arrays are not copied: do not modify them afterwards)."""
        if self._thread is None:
            raise DatasetWriterError("AsyncEpisodeWriter is not started: call start() first")
        fut: Future[int] = Future()
        with self._cond:
            self._pending += 1
        self._queue.put(_Job(frames, record, ground_truth, fut))
        return fut

    @property
    def pending(self) -> int:
        with self._cond:
            return self._pending

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every submitted episode is written (or failed); False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self._pending == 0, timeout=timeout)

    def _run(self) -> None:
        while True:
            job = self._queue.get()
            if job is None:
                return
            try:
                index = self.writer.write_episode(job.frames, job.record, job.ground_truth)
            except BaseException as e:
                log.error("episode could not be saved: %s", e)
                self.errors.append(e)
                job.future.set_exception(e)
                if self.on_error is not None:
                    with contextlib.suppress(Exception):
                        self.on_error(e, job.record)
            else:
                job.future.set_result(index)
                if self.on_saved is not None:
                    with contextlib.suppress(Exception):
                        self.on_saved(index, job.record)
            finally:
                with self._cond:
                    self._pending -= 1
                    self._cond.notify_all()

    def close(self, timeout: float | None = None) -> None:
        """Write what is queued, stop the thread, close the dataset writer."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join(timeout)
            self._thread = None
        self.writer.close()

    def __enter__(self) -> AsyncEpisodeWriter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
