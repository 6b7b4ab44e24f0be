"""The durable episode writer: finished episodes go into a LeRobot v3.0 dataset that loads after every save.

Stock lerobot keeps its parquet writers open and buffers episode metadata until `finalize()`, so a killed
recorder loses the whole session. This writer never leaves the dataset in that state:

1. the finished episode (arrays, task string, sidecar record, ground truth) is written to a journal file
   `meta/tasa/journal/episode_NNNNNN.npz` (temporary name, fsync, rename): from here the episode is safe;
2. it is appended to the LeRobot dataset as its own data file and its own episodes-metadata file, each
   written under a temporary name, fsynced and renamed (the episodes-metadata file is the commit point),
   then `meta/tasks.parquet`, `meta/stats.json` and `meta/info.json` are replaced atomically;
3. the sidecar record and the ground truth are saved, and the journal file is removed.

A camera's frames (a `video` feature) travel raw in the journal; in step 2 they are encoded with lerobot's
`StreamingVideoEncoder` into `videos/<key>/chunk-XXX/file-XXX.mp4` (one file per episode), which is
fsynced and renamed into place before the episodes-metadata commit. A kill before the commit leaves an
mp4 no episode refers to: repair quarantines it and the journal replay encodes the episode again.

`repair(root)` (run by `open()` on every start, and by `tasa-dataset repair`) puts the dataset back in a
loadable state after a kill at any of these points: it quarantines files no committed episode refers to,
rebuilds info and stats from the committed episodes, trims a torn sidecar line, and replays the journal.
The layout is the one lerobot itself produces when it resumes a dataset (a new file per session), so stock
`LeRobotDataset(repo_id, root=...)` loads the result. lerobot is imported lazily (it pulls in torch).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import logging
import os
import queue
import re
import shutil
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tasa_data.datasets import sidecar
from tasa_data.datasets.sidecar import CameraSpec, EpisodeRecord
from tasa_data.datasets.tasks import get_task
from tasa_data.hand import DEFAULT_PROFILE, HandProfile

log = logging.getLogger(__name__)

JOURNAL_DIR = sidecar.JOURNAL_DIR
GROUND_TRUTH_DIR = sidecar.GROUND_TRUTH_DIR
QUARANTINE_DIR = sidecar.QUARANTINE_DIR
LOCK_FILE = sidecar.WRITER_LOCK_FILE
TMP_PREFIX = ".tasa-tmp-"
ROBOT_TYPE = "allegro_hand_v4"
_JOURNAL_RE = re.compile(r"^episode_(\d{6,})\.npz$")
_TASK_KEY = "__task__"
_RECORD_KEY = "__record__"
_GT_PREFIX = "gt__"
_VIDEO_FILE_RE = re.compile(r"^file-(\d+)\.mp4$")
_CHUNK_RE = re.compile(r"^chunk-(\d+)$")


class DatasetWriterError(RuntimeError):
    """The dataset cannot be written as asked; the message names the dataset and what to check."""


class DatasetBusyError(DatasetWriterError):
    """Another process holds the dataset's writer lock."""


# ----------------------------------------------------------------------------------------------------------
# small durable-file helpers
# ----------------------------------------------------------------------------------------------------------


def _tmp_path(path: Path) -> Path:
    return path.with_name(f"{TMP_PREFIX}{os.getpid()}-{path.name}")


def _publish(tmp: Path, path: Path) -> None:
    """fsync a finished temporary file and rename it into place, so readers see all of it or nothing."""
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)
    sidecar.fsync_dir(path.parent)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    with open(tmp, "wb") as f:
        f.write(data)
    _publish(tmp, path)


def _atomic_write_json(path: Path, obj: Any) -> None:
    # Same formatting as lerobot's write_json, so the files look as stock lerobot writes them.
    _atomic_write_bytes(path, json.dumps(obj, indent=4, ensure_ascii=False).encode("utf-8"))


def _journal_path(root: Path, episode_index: int) -> Path:
    return root / JOURNAL_DIR / f"episode_{episode_index:06d}.npz"


def ground_truth_path(root: str | Path, episode_index: int) -> Path:
    """Where an episode's ground truth arrays (simulated rig only) are kept."""
    return Path(root) / GROUND_TRUTH_DIR / f"episode_{episode_index:06d}.npz"


def load_ground_truth(root: str | Path, episode_index: int) -> dict[str, np.ndarray]:
    """An episode's ground truth arrays ({} when it has none); never unpickles."""
    path = ground_truth_path(root, episode_index)
    if not path.exists():
        return {}
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _save_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    _publish(tmp, path)


# ----------------------------------------------------------------------------------------------------------
# the journal: one finished episode, self-contained
# ----------------------------------------------------------------------------------------------------------


@dataclass
class JournalEntry:
    """A finished episode waiting to be (or being) appended: its frames, task string, record, ground truth."""

    episode_index: int
    frames: dict[str, np.ndarray]
    task_string: str
    record: EpisodeRecord
    ground_truth: dict[str, np.ndarray] = field(default_factory=dict)

    def save(self, root: Path) -> Path:
        arrays: dict[str, np.ndarray] = dict(self.frames)
        arrays[_TASK_KEY] = np.asarray(self.task_string)
        arrays[_RECORD_KEY] = np.asarray(self.record.to_json())
        for k, v in self.ground_truth.items():
            arrays[_GT_PREFIX + k] = np.asarray(v)
        path = _journal_path(root, self.episode_index)
        _save_npz(path, arrays)
        return path

    @classmethod
    def load(cls, path: Path) -> JournalEntry:
        with np.load(path, allow_pickle=False) as z:
            frames, gt = {}, {}
            task_string = str(z[_TASK_KEY])
            record = EpisodeRecord.from_obj(json.loads(str(z[_RECORD_KEY])))
            for k in z.files:
                if k in (_TASK_KEY, _RECORD_KEY):
                    continue
                if k.startswith(_GT_PREFIX):
                    gt[k[len(_GT_PREFIX) :]] = z[k]
                else:
                    frames[k] = z[k]
        return cls(record.episode_index, frames, task_string, record, gt)


def _pending_journals(root: Path) -> list[tuple[int, Path]]:
    jdir = root / JOURNAL_DIR
    if not jdir.is_dir():
        return []
    out = []
    for p in jdir.iterdir():
        m = _JOURNAL_RE.match(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


# ----------------------------------------------------------------------------------------------------------
# LeRobot v3.0 append, one episode per data file and per episodes-metadata file
# ----------------------------------------------------------------------------------------------------------


class _LeRobotAppender:
    """Appends whole episodes to a local LeRobot v3.0 dataset so that it loads after every append.

    Uses lerobot's own helpers for the schema, the statistics and the info layout; writes the files
    itself so that every file is published by an atomic rename (lerobot keeps writers open instead).
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        self._load()

    def _load(self) -> None:
        from lerobot.datasets.io_utils import load_stats
        from lerobot.datasets.utils import DatasetInfo

        info_path = self.root / "meta" / "info.json"
        self.info = DatasetInfo.from_dict(json.loads(info_path.read_text(encoding="utf-8")))
        self.stats = load_stats(self.root) if self.info.total_episodes > 0 else None
        self.tasks = _read_tasks(self.root)
        self.video_keys = [k for k, ft in self.info.features.items() if ft.get("dtype") == "video"]
        self.cameras = _camera_specs_for(self.root, self.info.features)
        self.last = _last_episode_row(self.root, self.video_keys)

    def _next_video_location(self, key: str) -> tuple[int, int]:
        from lerobot.datasets.utils import update_chunk_file_indices

        if self.last is None or self.last.get(f"videos/{key}/chunk_index") is None:
            return 0, 0
        return update_chunk_file_indices(
            int(self.last[f"videos/{key}/chunk_index"]),
            int(self.last[f"videos/{key}/file_index"]),
            self.info.chunks_size,
        )

    def _append_video(self, key: str, frames: np.ndarray) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """Encode one episode's frames into its own mp4, published before the commit; (metadata, stats)."""
        from lerobot.datasets.video_utils import get_video_duration_in_s, get_video_info

        spec = self.cameras[key]
        chunk, file = self._next_video_location(key)
        path = self.root / self.info.video_path.format(video_key=key, chunk_index=chunk, file_index=file)
        stats = encode_episode_video(frames, path, int(self.info.fps), spec)
        ft = self.info.features[key]
        if not ft.get("info"):
            # lerobot records the video's properties once, probed from the first episode's file.
            ft["info"] = get_video_info(path, spec.encoder_config())
            _atomic_write_json(self.root / "meta" / "info.json", self.info.to_dict())
        meta = {
            f"videos/{key}/chunk_index": chunk,
            f"videos/{key}/file_index": file,
            f"videos/{key}/from_timestamp": 0.0,
            f"videos/{key}/to_timestamp": float(get_video_duration_in_s(path)),
        }
        return meta, stats

    @property
    def num_episodes(self) -> int:
        return self.info.total_episodes

    def _next_location(self) -> tuple[int, int, int, int]:
        """(data chunk, data file, episodes chunk, episodes file) for the next episode: always new files."""
        from lerobot.datasets.utils import update_chunk_file_indices

        if self.last is None:
            return 0, 0, 0, 0
        dc, df = update_chunk_file_indices(
            int(self.last["data/chunk_index"]), int(self.last["data/file_index"]), self.info.chunks_size
        )
        mc, mf = update_chunk_file_indices(
            int(self.last["meta/episodes/chunk_index"]),
            int(self.last["meta/episodes/file_index"]),
            self.info.chunks_size,
        )
        return dc, df, mc, mf

    def append(self, frames: Mapping[str, np.ndarray], task_string: str) -> int:
        import datasets
        import pandas as pd
        import pyarrow as pa
        import pyarrow.parquet as pq
        from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
        from lerobot.datasets.feature_utils import get_hf_features_from_features
        from lerobot.datasets.utils import DEFAULT_EPISODES_PATH, DEFAULT_TASKS_PATH, serialize_dict
        from lerobot.utils.utils import flatten_dict

        features = self.info.features
        episode_index = self.info.total_episodes
        length = int(next(iter(frames.values())).shape[0])
        from_index = int(self.last["dataset_to_index"]) if self.last is not None else 0

        # Tasks: a new task string gets the next index; the table is replaced atomically.
        tasks = self.tasks
        new_task = tasks is None or task_string not in tasks.index
        if new_task:
            next_idx = 0 if tasks is None else len(tasks)
            row = pd.DataFrame({"task_index": [next_idx]}, index=pd.Index([task_string], name="task"))
            tasks = row if tasks is None else pd.concat([tasks, row])
        task_index = int(tasks.loc[task_string].task_index)

        buf: dict[str, Any] = {}
        for key, ft in features.items():
            if key in frames and ft["dtype"] != "video":
                arr = np.asarray(frames[key], dtype=ft["dtype"])
                buf[key] = arr.reshape(length) if tuple(ft["shape"]) == (1,) else arr
        buf["timestamp"] = (np.arange(length) / self.info.fps).astype(np.float32)
        buf["frame_index"] = np.arange(length, dtype=np.int64)
        buf["episode_index"] = np.full(length, episode_index, dtype=np.int64)
        buf["index"] = np.arange(from_index, from_index + length, dtype=np.int64)
        buf["task_index"] = np.full(length, task_index, dtype=np.int64)
        ep_stats = compute_episode_stats(buf, features)

        dc, df, mc, mf = self._next_location()
        hf_features = get_hf_features_from_features(features)
        ep_ds = datasets.Dataset.from_dict({k: buf[k] for k in hf_features}, features=hf_features, split="train")
        table = ep_ds.with_format("arrow")[:]
        data_path = self.root / self.info.data_path.format(chunk_index=dc, file_index=df)
        data_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = _tmp_path(data_path)
        pq.write_table(table, tmp, compression="snappy", use_dictionary=True)
        _publish(tmp, data_path)

        # Videos are encoded and published before the commit, so a committed episode always has its mp4.
        video_meta: dict[str, Any] = {}
        for key in self.video_keys:
            meta, ep_stats[key] = self._append_video(key, np.asarray(frames[key]))
            video_meta.update(meta)

        if new_task:
            tasks_path = self.root / DEFAULT_TASKS_PATH
            tmp = _tmp_path(tasks_path)
            tasks.to_parquet(tmp)
            _publish(tmp, tasks_path)

        # The episodes-metadata row, in the column order and value types lerobot's own writer produces.
        ep_dict: dict[str, Any] = {
            "episode_index": episode_index,
            "tasks": [task_string],
            "length": length,
            "data/chunk_index": dc,
            "data/file_index": df,
            "dataset_from_index": from_index,
            "dataset_to_index": from_index + length,
            **video_meta,
        }
        ep_dict.update(flatten_dict({"stats": ep_stats}))
        ep_dict["meta/episodes/chunk_index"] = mc
        ep_dict["meta/episodes/file_index"] = mf
        columns = {k: [v.tolist() if isinstance(v, np.ndarray) else v] for k, v in ep_dict.items()}
        meta_path = self.root / DEFAULT_EPISODES_PATH.format(chunk_index=mc, file_index=mf)
        meta_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = _tmp_path(meta_path)
        pq.write_table(pa.Table.from_pydict(columns), tmp, compression="snappy", use_dictionary=True)
        _publish(tmp, meta_path)  # commit point: from here the episode is part of the dataset

        stats = aggregate_stats([self.stats, ep_stats]) if self.stats is not None else ep_stats
        _atomic_write_json(self.root / "meta" / "stats.json", serialize_dict(stats))
        self.info.total_episodes += 1
        self.info.total_frames += length
        self.info.total_tasks = len(tasks)
        self.info.splits = {"train": f"0:{self.info.total_episodes}"}
        _atomic_write_json(self.root / "meta" / "info.json", self.info.to_dict())

        self.stats, self.tasks = stats, tasks
        self.last = {k: ep_dict[k] for k in _location_columns(self.video_keys)}
        return episode_index


_LOCATION_COLUMNS = (
    "episode_index",
    "length",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
    "meta/episodes/chunk_index",
    "meta/episodes/file_index",
)


def _video_columns(key: str) -> tuple[str, ...]:
    return tuple(f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"))


def _location_columns(video_keys: list[str] | tuple[str, ...] = ()) -> list[str]:
    """The episodes-metadata columns that say where an episode's rows and videos are."""
    cols = list(_LOCATION_COLUMNS)
    for key in video_keys:
        cols += _video_columns(key)
    return cols


def _info_video_keys(root: Path) -> list[str]:
    try:
        features = json.loads((root / "meta" / "info.json").read_text(encoding="utf-8")).get("features", {})
    except (OSError, json.JSONDecodeError):
        return []
    return [k for k, ft in features.items() if isinstance(ft, dict) and ft.get("dtype") == "video"]


def _camera_specs_for(root: Path, features: Mapping[str, Any]) -> dict[str, CameraSpec]:
    """Each video feature's camera (name, size, encoder) from meta/tasa/dataset.json, defaults otherwise."""
    try:
        known = {c.feature_key: c for c in sidecar.cameras_of(sidecar.read_dataset_info(root))}
    except sidecar.SidecarError:
        known = {}
    out = {}
    for key, ft in features.items():
        if ft.get("dtype") != "video":
            continue
        if key in known:
            out[key] = known[key]
        else:  # a video feature the toolkit did not record: encode with the defaults at its size
            height, width = int(ft["shape"][0]), int(ft["shape"][1])
            out[key] = CameraSpec(name=key.rsplit(".", 1)[-1], height=height, width=width)
    return out


def _video_path(root: Path, key: str, chunk: int, file: int) -> Path:
    from lerobot.datasets.utils import DEFAULT_VIDEO_PATH

    return root / DEFAULT_VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)


def _video_files(root: Path) -> list[tuple[str, int, int, Path]]:
    """(video key, chunk, file, path) of every published mp4 under videos/ (temporary files excluded)."""
    base = root / "videos"
    if not base.is_dir():
        return []
    out = []
    for p in sorted(base.glob("*/*/*.mp4")):
        if p.name.startswith(".") or p.parent.parent.name.startswith("."):
            continue
        mc, mf = _CHUNK_RE.match(p.parent.name), _VIDEO_FILE_RE.match(p.name)
        out.append((p.parent.parent.name, int(mc.group(1)) if mc else -1, int(mf.group(1)) if mf else -1, p))
    return out


def encode_episode_video(frames: np.ndarray, path: Path, fps: int, spec: CameraSpec) -> dict[str, np.ndarray]:
    """Encode one episode's frames (T, H, W, 3 uint8) into `path` with lerobot's streaming encoder; returns the
    episode's video statistics as lerobot stores them (per channel, in [0, 1]).

    The mp4 is encoded in a temporary folder of the dataset, fsynced and renamed into place, so `path` holds
    a whole video or nothing. Runs on the writer thread (PyAV releases the GIL while it encodes).
    """
    from lerobot.datasets.video_utils import StreamingVideoEncoder

    tmp_dir = path.parents[2] / f"{TMP_PREFIX}{os.getpid()}-encode"
    tmp_dir.mkdir(parents=True, exist_ok=True)
    key = path.parents[1].name
    # An unbounded queue: lerobot's encoder drops frames when its queue is full; here every frame is kept.
    encoder = StreamingVideoEncoder(fps=fps, rgb_encoder=spec.encoder_config(), queue_maxsize=0)
    try:
        encoder.start_episode([key], tmp_dir)
        for frame in frames:
            encoder.feed_frame(key, frame)
        mp4, raw_stats = encoder.finish_episode()[key]
        if not mp4.exists() or mp4.stat().st_size == 0:
            raise DatasetWriterError(f"video encoding of {key} gave no file: check the codec {spec.codec!r}")
        path.parent.mkdir(parents=True, exist_ok=True)
        _publish(mp4, path)
    finally:
        encoder.close()
        shutil.rmtree(tmp_dir, ignore_errors=True)
    if raw_stats is not None:  # lerobot's own conversion of its running statistics (channels, then [0, 1])
        return {
            k: v if k == "count" else np.squeeze(np.asarray(v).reshape(1, -1, 1, 1) / 255.0, axis=0)
            for k, v in raw_stats.items()
        }
    return _video_stats(frames)


def _video_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics of sampled frames, as lerobot computes them for an image feature."""
    from lerobot.datasets.compute_stats import auto_downsample_height_width, get_feature_stats, sample_indices

    images = np.stack([auto_downsample_height_width(frames[i].transpose(2, 0, 1)) for i in sample_indices(len(frames))])
    stats = get_feature_stats(images, axis=(0, 2, 3), keepdims=True)
    return {k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in stats.items()}


def _read_tasks(root: Path):
    import pandas as pd

    path = root / "meta" / "tasks.parquet"
    if not path.exists():
        return None
    tasks = pd.read_parquet(path)
    tasks.index.name = "task"
    return tasks


def _episode_meta_files(root: Path) -> list[Path]:
    return sorted(p for p in (root / "meta" / "episodes").glob("*/*.parquet") if not p.name.startswith("."))


def _data_files(root: Path) -> list[Path]:
    return sorted(p for p in (root / "data").glob("*/*.parquet") if not p.name.startswith("."))


def _last_episode_row(root: Path, video_keys: list[str] | tuple[str, ...] = ()) -> dict[str, Any] | None:
    import pyarrow.parquet as pq

    files = _episode_meta_files(root)
    if not files:
        return None
    names = set(pq.read_schema(files[-1]).names)
    columns = [c for c in _location_columns(video_keys) if c in names]
    table = pq.read_table(files[-1], columns=columns)
    if table.num_rows == 0:
        return None
    return {k: table.column(k)[table.num_rows - 1].as_py() for k in columns}


# ----------------------------------------------------------------------------------------------------------
# repair
# ----------------------------------------------------------------------------------------------------------


@dataclass
class RepairReport:
    """What `repair` found and did; `changed` is False when the dataset was already consistent."""

    root: str
    episodes: int = 0
    frames: int = 0
    replayed: list[int] = field(default_factory=list)
    completed: list[int] = field(default_factory=list)  # committed episodes whose sidecar step was finished
    quarantined: list[str] = field(default_factory=list)
    removed_temp: list[str] = field(default_factory=list)
    sidecar_dropped: list[str] = field(default_factory=list)
    metadata_rebuilt: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def changed(self) -> bool:
        return bool(
            self.replayed
            or self.completed
            or self.quarantined
            or self.removed_temp
            or self.sidecar_dropped
            or self.metadata_rebuilt
        )

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "changed": self.changed}

    def __str__(self) -> str:
        parts = [f"{self.root}: {self.episodes} episodes, {self.frames} frames"]
        if not self.changed:
            parts.append("consistent, nothing to repair")
        if self.replayed:
            parts.append(f"replayed journaled episodes {self.replayed}")
        if self.completed:
            parts.append(f"finished the sidecar of episodes {self.completed}")
        if self.metadata_rebuilt:
            parts.append("rebuilt meta/info.json and meta/stats.json from the committed episodes")
        if self.quarantined:
            parts.append(f"moved {len(self.quarantined)} unreferenced/partial files to {QUARANTINE_DIR}")
        if self.removed_temp:
            parts.append(f"removed {len(self.removed_temp)} temporary files")
        if self.sidecar_dropped:
            parts.append(f"dropped sidecar lines: {'; '.join(self.sidecar_dropped)}")
        parts.extend(self.notes)
        return "; ".join(parts)


def _quarantine(root: Path, path: Path, report: RepairReport) -> None:
    dest = root / QUARANTINE_DIR / path.relative_to(root)
    dest.parent.mkdir(parents=True, exist_ok=True)
    if dest.exists():
        dest = dest.with_name(f"{dest.name}.{int(time.time() * 1e3)}")
    shutil.move(str(path), str(dest))
    report.quarantined.append(str(path.relative_to(root)))


def _committed_episodes(root: Path, report: RepairReport) -> list[dict[str, Any]]:
    """Rows of the episodes metadata that form a loadable prefix 0..n-1; later or broken ones quarantined."""
    import pyarrow.parquet as pq

    rows: list[dict[str, Any]] = []
    broken = False
    video_keys = _info_video_keys(root)
    for path in _episode_meta_files(root):
        if broken:
            _quarantine(root, path, report)
            continue
        try:
            table = pq.read_table(path, columns=_location_columns(video_keys))
        except Exception as e:  # a torn or foreign file: nothing after it can be trusted
            report.notes.append(f"unreadable episodes metadata {path.relative_to(root)} ({type(e).__name__})")
            broken = True
            _quarantine(root, path, report)
            continue
        file_rows = table.to_pylist()
        expected = len(rows)
        ok = all(r["episode_index"] == expected + i for i, r in enumerate(file_rows))
        if ok:
            for r in file_rows:
                dpath = (
                    root / "data" / f"chunk-{r['data/chunk_index']:03d}" / f"file-{r['data/file_index']:03d}.parquet"
                )
                try:
                    n = pq.read_metadata(dpath).num_rows
                except Exception:
                    ok = False
                    break
                if n < r["length"]:
                    ok = False
                    break
                # A committed episode's videos were published before its commit; a missing one is outside damage.
                for key in video_keys:
                    vc, vf = r[f"videos/{key}/chunk_index"], r[f"videos/{key}/file_index"]
                    if vc is None or vf is None or not _video_path(root, key, vc, vf).is_file():
                        ok = False
                if not ok:
                    break
        if not ok:
            report.notes.append(f"episodes metadata {path.relative_to(root)} does not match its data")
            broken = True
            _quarantine(root, path, report)
            continue
        rows.extend(file_rows)
    return rows


def _rebuild_metadata(root: Path, rows: list[dict[str, Any]]) -> None:
    """Rewrite info.json totals and stats.json from the committed episodes' own statistics."""
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.utils import DatasetInfo, serialize_dict
    from lerobot.utils.utils import unflatten_dict

    info_path = root / "meta" / "info.json"
    info = DatasetInfo.from_dict(json.loads(info_path.read_text(encoding="utf-8")))
    tasks = _read_tasks(root)
    info.total_episodes = len(rows)
    info.total_frames = int(rows[-1]["dataset_to_index"]) if rows else 0
    info.total_tasks = 0 if tasks is None else len(tasks)
    info.splits = {"train": f"0:{info.total_episodes}"} if rows else {}
    stats_list = []
    for path in _episode_meta_files(root):
        table = pq.read_table(path)
        stat_cols = [c for c in table.column_names if c.startswith("stats/")]
        for r in table.select(stat_cols).to_pylist():
            flat = {k[len("stats/") :]: np.asarray(v) for k, v in r.items() if v is not None}
            stats_list.append(unflatten_dict(flat))
    if rows:
        from lerobot.datasets.video_utils import get_video_info

        cameras = _camera_specs_for(root, info.features)
        for key, spec in cameras.items():
            first = rows[0]
            path = _video_path(root, key, first[f"videos/{key}/chunk_index"], first[f"videos/{key}/file_index"])
            info.features[key]["info"] = get_video_info(path, spec.encoder_config())
    stats_path = root / "meta" / "stats.json"
    if stats_list:
        _atomic_write_json(stats_path, serialize_dict(aggregate_stats(stats_list)))
    elif stats_path.exists():
        stats_path.unlink()
    _atomic_write_json(info_path, info.to_dict())


def _metadata_consistent(root: Path, rows: list[dict[str, Any]]) -> bool:
    try:
        info = json.loads((root / "meta" / "info.json").read_text(encoding="utf-8"))
        if rows:
            json.loads((root / "meta" / "stats.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return False
    if rows and any(
        ft.get("dtype") == "video" and not ft.get("info") for ft in info.get("features", {}).values()
    ):  # killed before the first episode's video info reached info.json
        return False
    frames = int(rows[-1]["dataset_to_index"]) if rows else 0
    tasks = _read_tasks(root)
    n_tasks = 0 if tasks is None else len(tasks)
    return (
        info.get("total_episodes") == len(rows)
        and info.get("total_frames") == frames
        and info.get("total_tasks") == n_tasks
    )


def _repair_sidecar(root: Path, n_episodes: int, report: RepairReport) -> dict[int, EpisodeRecord]:
    """Keep the sidecar records of committed episodes; drop a torn line and records of uncommitted ones."""
    path = sidecar.episodes_path(root)
    if not path.exists():
        return {}
    kept: dict[int, EpisodeRecord] = {}
    changed = False
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rec = EpisodeRecord.from_obj(json.loads(line))
        except (json.JSONDecodeError, sidecar.SidecarError) as e:
            report.sidecar_dropped.append(f"line {n} unreadable ({str(e)[:60]})")
            changed = True
            continue
        if rec.episode_index >= n_episodes:
            report.sidecar_dropped.append(f"line {n}: episode {rec.episode_index} is not in the dataset")
            changed = True
            continue
        if rec.episode_index in kept:
            report.sidecar_dropped.append(f"line {n}: episode {rec.episode_index} twice")
            changed = True
            continue
        kept[rec.episode_index] = rec
    if changed:
        sidecar.write_episodes(root, list(kept.values()))
    return kept


def _remove_temp_files(root: Path, report: RepairReport) -> None:
    for sub in ("data", "meta", "videos"):
        base = root / sub
        if not base.is_dir():
            continue
        for p in sorted(base.rglob(f"{TMP_PREFIX}*")):
            if QUARANTINE_DIR.as_posix() in p.as_posix() or not p.exists():
                continue
            with contextlib.suppress(OSError):
                if p.is_dir():  # a video encoder's folder of a killed session
                    shutil.rmtree(p)
                else:
                    p.unlink()
                report.removed_temp.append(str(p.relative_to(root)))
        for p in base.rglob(".*.tmp-*"):  # the sidecar's own temporary files
            with contextlib.suppress(OSError):
                p.unlink()
                report.removed_temp.append(str(p.relative_to(root)))


def _finish_episode(root: Path, entry: JournalEntry, have_record: bool) -> None:
    """The steps after the LeRobot commit: sidecar record, ground truth, then drop the journal file."""
    if entry.ground_truth and not ground_truth_path(root, entry.episode_index).exists():
        _save_npz(ground_truth_path(root, entry.episode_index), entry.ground_truth)
    if not have_record:
        sidecar.append_episode(root, entry.record)
    path = _journal_path(root, entry.episode_index)
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    sidecar.fsync_dir(path.parent)


def _repair_locked(root: Path) -> RepairReport:
    report = RepairReport(root=str(root))
    if not (root / "meta" / "info.json").exists():
        raise DatasetWriterError(f"{root} is not a LeRobot dataset (no meta/info.json): check the --root path")
    _remove_temp_files(root, report)
    rows = _committed_episodes(root, report)
    referenced = {(r["data/chunk_index"], r["data/file_index"]) for r in rows}
    for p in _data_files(root):
        m = re.match(r"chunk-(\d+)$", p.parent.name), re.match(r"file-(\d+)\.parquet$", p.name)
        if not (m[0] and m[1]) or (int(m[0].group(1)), int(m[1].group(1))) not in referenced:
            _quarantine(root, p, report)
    video_keys = _info_video_keys(root)
    referenced_videos = {
        (key, r[f"videos/{key}/chunk_index"], r[f"videos/{key}/file_index"]) for r in rows for key in video_keys
    }
    for key, chunk, file, p in _video_files(root):
        if (key, chunk, file) not in referenced_videos:  # published before a commit that never came
            _quarantine(root, p, report)
    if not _metadata_consistent(root, rows):
        _rebuild_metadata(root, rows)
        report.metadata_rebuilt = True
    records = _repair_sidecar(root, len(rows), report)

    journals = _pending_journals(root)
    appender = None
    n = len(rows)
    for index, path in journals:
        try:
            entry = JournalEntry.load(path)
        except Exception as e:  # a journal is only renamed into place whole, so this is outside damage
            report.notes.append(f"journal {path.name} unreadable ({type(e).__name__}: {e})")
            _quarantine(root, path, report)
            continue
        if index < n:
            _finish_episode(root, entry, have_record=index in records)
            report.completed.append(index)
        elif index == n:
            appender = appender or _LeRobotAppender(root)
            appender.append(entry.frames, entry.task_string)
            _finish_episode(root, entry, have_record=False)
            report.replayed.append(index)
            n += 1
        else:
            report.notes.append(f"journal {path.name} skips episodes {n}..{index - 1}; kept in quarantine")
            _quarantine(root, path, report)
    report.episodes = n
    try:
        report.frames = int(json.loads((root / "meta" / "info.json").read_text())["total_frames"])
    except (OSError, KeyError, json.JSONDecodeError):
        pass
    return report


@contextlib.contextmanager
def _writer_lock(root: Path):
    path = root / LOCK_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DatasetBusyError(
                f"dataset {root} is open for writing by another process (lock {path}): stop the other recorder first"
            ) from None
        yield fd
    finally:
        os.close(fd)


def repair(root: str | Path) -> RepairReport:
    """Bring a toolkit dataset back to a loadable state after a crash; idempotent, safe to run any time.

    Files that no committed episode refers to (a partial append) move to meta/tasa/quarantine/, never deleted.
    """
    root = Path(root)
    with _writer_lock(root):
        return _repair_locked(root)


# ----------------------------------------------------------------------------------------------------------
# the writer
# ----------------------------------------------------------------------------------------------------------


def _warm_imports(videos: bool = False) -> None:
    """Import what an append needs now: importing torch and datasets later, on the writer thread, would hold
    the GIL for seconds while an episode is being recorded."""
    import datasets  # noqa: F401
    import pandas  # noqa: F401
    import pyarrow.parquet  # noqa: F401
    from lerobot.datasets import compute_stats, feature_utils, utils  # noqa: F401

    if videos:
        import av
        from lerobot.datasets import video_utils  # noqa: F401

        # FFmpeg's own log prints every encoder's statistics to stderr at INFO (lerobot's encoder hands logging
        # back to it after each video); keep its warnings and errors only.
        av.logging.set_libav_level(av.logging.WARNING)


def _stack_camera_frames(key: str, frames: Any, shape: tuple[int, ...]) -> np.ndarray:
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
        self._appender: _LeRobotAppender | None = None
        self._lock_fd: int | None = None
        self._lock_cm: contextlib.AbstractContextManager | None = None
        self.last_repair: RepairReport | None = None
        self.commit_seconds: list[float] = []

    # ----- lifecycle -----
    def open(self) -> DatasetWriter:
        """Create the dataset, or resume it (repairing it first if the last session was killed)."""
        if self._appender is not None:
            return self
        self.root.mkdir(parents=True, exist_ok=True)
        cm = _writer_lock(self.root)
        self._lock_fd = cm.__enter__()
        self._lock_cm = cm
        try:
            info_path = self.root / "meta" / "info.json"
            if info_path.exists():
                self._check_compatible()
                self.last_repair = _repair_locked(self.root)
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
            self._appender = _LeRobotAppender(self.root)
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
        from lerobot.datasets.dataset_metadata import CODEBASE_VERSION
        from lerobot.datasets.feature_utils import create_empty_dataset_info
        from lerobot.utils.constants import DEFAULT_FEATURES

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
        info = create_empty_dataset_info(
            CODEBASE_VERSION,
            self.fps,
            {**self.features, **DEFAULT_FEATURES},
            use_videos=bool(self.cameras),
            robot_type=ROBOT_TYPE,
        )
        _atomic_write_json(self.root / "meta" / "info.json", info.to_dict())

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
    def validate_frames(self, frames: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], str, int]:
        """Frames as the contract's dtypes and shapes; raises ValueError naming the key that is wrong."""
        task_string = frames.get("task")
        if not isinstance(task_string, str) or not task_string:
            raise ValueError("frames['task'] must be the episode's task string (a non-empty str)")
        missing = [k for k in self.features if k not in frames]
        extra = [k for k in frames if k != "task" and k not in self.features]
        if missing or extra:
            raise ValueError(f"frames keys do not match the dataset contract: missing {missing}, unexpected {extra}")
        out: dict[str, np.ndarray] = {}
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

    def write_episode(
        self,
        frames: Mapping[str, Any],
        record: EpisodeRecord,
        ground_truth: Mapping[str, np.ndarray] | None = None,
    ) -> int:
        """Append one finished episode; when this returns it is on disk, in the dataset and in the sidecar."""
        if self._appender is None:
            raise DatasetWriterError(f"dataset writer for {self.root} is not open: call open() first")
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
        t0 = time.perf_counter()
        index = self._appender.num_episodes
        record.episode_index = index
        # The split follows the catalogue (self-touch splits by episode index, which only the writer knows).
        record.split = self.task.split(record.condition, index)
        record.length = length
        record.rig = self.rig
        if not record.recorded_at:
            record.recorded_at = _now_iso()
        record.validate()
        entry = JournalEntry(index, arrays, task_string, record, gt)
        entry.save(self.root)  # durable from here: a kill now is replayed by repair on the next start
        self._appender.append(arrays, task_string)
        _finish_episode(self.root, entry, have_record=False)
        self.commit_seconds.append(time.perf_counter() - t0)
        log.info("saved episode %d (%d frames) in %.2f s", index, length, self.commit_seconds[-1])
        return index


# ----------------------------------------------------------------------------------------------------------
# the asynchronous front
# ----------------------------------------------------------------------------------------------------------


@dataclass
class _Job:
    frames: Mapping[str, Any]
    record: EpisodeRecord
    ground_truth: Mapping[str, np.ndarray] | None
    future: Future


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
        self, frames: Mapping[str, Any], record: EpisodeRecord, ground_truth: Mapping[str, np.ndarray] | None = None
    ) -> Future:
        """Queue a finished episode (the arrays are not copied: do not modify them afterwards)."""
        if self._thread is None:
            raise DatasetWriterError("AsyncEpisodeWriter is not started: call start() first")
        fut: Future = Future()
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
