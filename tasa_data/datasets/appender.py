"""The LeRobot v3.0 file appender: each episode as its own data and episodes-metadata parquet file and its
videos, with meta/tasks.parquet, stats.json and info.json, each staged in `meta/tasa/staging/` and published
atomically in PUBLISH_ORDER, in which every prefix loads correctly with stock lerobot or is refused by it."""

from __future__ import annotations

import copy
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from tasa_data.datasets import durable
from tasa_data.datasets.video import camera_specs_for, encode_episode_video

if TYPE_CHECKING:
    import pandas as pd
    from lerobot.datasets.utils import DatasetInfo

ROBOT_TYPE = "allegro_hand_v4"

# What `LeRobotAppender.append` publishes, in this order (the journal file comes before all of them, the
# sidecar record, ground truth and the journal's removal after). What stock LeRobotDataset sees after a kill
# right after each step, with N episodes committed before:
#   videos          an mp4 no episodes-metadata row names: ignored; N episodes, correct
#   tasks.parquet   a new task string appended as the last row: the frames' task indices still hold; correct
#   episodes meta   a row for episode N: beyond info.json's total_episodes, ignored; correct
#   stats.json      statistics including episode N: frames and counts correct (repair rebuilds the statistics)
#   info.json       announces N + 1 episodes but no frames of episode N exist: refused (stock lerobot looks
#                   for the missing episode on the Hub and raises; check says so and names repair)
#   data file       the commit point: N + 1 episodes, correct
PUBLISH_ORDER = ("videos", "tasks.parquet", "episodes metadata", "stats.json", "info.json", "data file")

# The episodes-metadata columns that say where an episode's rows are (its videos add `video_columns`).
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


def video_columns(key: str) -> tuple[str, ...]:
    """The episodes-metadata columns that say where an episode's video of feature `key` is."""
    return tuple(f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"))


def location_columns(video_keys: Sequence[str] = ()) -> list[str]:
    """The episodes-metadata columns that say where an episode's rows and videos are."""
    cols = list(_LOCATION_COLUMNS)
    for key in video_keys:
        cols += video_columns(key)
    return cols


def create_info(root: Path, fps: int, features: Mapping[str, Any], use_videos: bool) -> None:
    """Publish the meta/info.json of a new, empty dataset with these features (lerobot's defaults added)."""
    from lerobot.datasets.dataset_metadata import CODEBASE_VERSION
    from lerobot.datasets.feature_utils import create_empty_dataset_info
    from lerobot.utils.constants import DEFAULT_FEATURES

    info = create_empty_dataset_info(
        CODEBASE_VERSION,
        fps,
        {**features, **DEFAULT_FEATURES},
        use_videos=use_videos,
        robot_type=ROBOT_TYPE,
    )
    durable.atomic_write_json(root, root / "meta" / "info.json", info.to_dict())


def read_tasks(root: Path) -> pd.DataFrame | None:
    """meta/tasks.parquet (task string as index, `task_index` column); None before the first episode."""
    import pandas as pd

    path = root / "meta" / "tasks.parquet"
    if not path.exists():
        return None
    tasks = pd.read_parquet(path)
    tasks.index.name = "task"
    return tasks


def episode_meta_files(root: Path) -> list[Path]:
    """The published episodes-metadata files, in order (staged files excluded)."""
    return sorted(p for p in (root / "meta" / "episodes").glob("*/*.parquet") if not p.name.startswith("."))


def data_files(root: Path) -> list[Path]:
    """The published data files, in order (staged files excluded)."""
    return sorted(p for p in (root / "data").glob("*/*.parquet") if not p.name.startswith("."))


def last_episode_row(root: Path, video_keys: Sequence[str] = ()) -> dict[str, Any] | None:
    """The location columns of the last committed episode's metadata row; None for an empty dataset."""
    import pyarrow.parquet as pq

    files = episode_meta_files(root)
    if not files:
        return None
    names = set(pq.read_schema(files[-1]).names)
    columns = [c for c in location_columns(video_keys) if c in names]
    table = pq.read_table(files[-1], columns=columns)
    if table.num_rows == 0:
        return None
    return {k: table.column(k)[table.num_rows - 1].as_py() for k in columns}


class LeRobotAppender:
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
        self.info: DatasetInfo = DatasetInfo.from_dict(json.loads(info_path.read_text(encoding="utf-8")))
        self.stats: dict[str, Any] | None = load_stats(self.root) if self.info.total_episodes > 0 else None
        self.tasks = read_tasks(self.root)
        self.video_keys = [k for k, ft in self.info.features.items() if ft.get("dtype") == "video"]
        self.cameras = camera_specs_for(self.root, self.info.features)
        self.last = last_episode_row(self.root, self.video_keys)

    def _next_video_location(self, key: str) -> tuple[int, int]:
        from lerobot.datasets.utils import update_chunk_file_indices

        if self.last is None or self.last.get(f"videos/{key}/chunk_index") is None:
            return 0, 0
        chunk, file = update_chunk_file_indices(
            int(self.last[f"videos/{key}/chunk_index"]),
            int(self.last[f"videos/{key}/file_index"]),
            self.info.chunks_size,
        )
        return int(chunk), int(file)

    def _append_video(self, key: str, frames: NDArray[np.uint8]) -> tuple[dict[str, Any], dict[str, NDArray[Any]]]:
        """Encode one episode's frames into its own mp4, published before the commit; (metadata, stats)."""
        from lerobot.datasets.video_utils import get_video_duration_in_s, get_video_info

        spec = self.cameras[key]
        chunk, file = self._next_video_location(key)
        path = self.root / self.info.video_path.format(video_key=key, chunk_index=chunk, file_index=file)
        stats = encode_episode_video(
            frames, path, int(self.info.fps), spec, staging_dir=durable.encoder_staging_dir(self.root)
        )
        ft = self.info.features[key]
        if not ft.get("info"):
            # lerobot records the video's properties once, probed from the first episode's file; they reach
            # meta/info.json with the episode's own info.json publication.
            ft["info"] = get_video_info(path, spec.encoder_config())
        meta = {
            f"videos/{key}/chunk_index": chunk,
            f"videos/{key}/file_index": file,
            f"videos/{key}/from_timestamp": 0.0,
            f"videos/{key}/to_timestamp": float(get_video_duration_in_s(path)),
        }
        return meta, stats

    @property
    def num_episodes(self) -> int:
        return int(self.info.total_episodes)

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
        return int(dc), int(df), int(mc), int(mf)

    def append(self, frames: Mapping[str, NDArray[Any]], task_string: str) -> int:
        """Append one episode (arrays of the dataset's features, and its task string); returns its index.

        When this returns the episode is committed and meta/ agrees with it. When it raises (a full disk), the
        appender forgets the episode: the next append writes the same files again, in the same order.
        """
        saved = copy.deepcopy(self.info)
        try:
            return self._append(frames, task_string)
        except BaseException:
            self.info = saved
            raise

    def _append(self, frames: Mapping[str, NDArray[Any]], task_string: str) -> int:
        import datasets
        import pandas as pd
        import pyarrow as pa
        import pyarrow.parquet as pq
        from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
        from lerobot.datasets.feature_utils import get_hf_features_from_features
        from lerobot.datasets.utils import DEFAULT_EPISODES_PATH, DEFAULT_TASKS_PATH, serialize_dict
        from lerobot.utils.utils import flatten_dict

        root = self.root
        features = self.info.features
        episode_index = int(self.info.total_episodes)
        length = int(next(iter(frames.values())).shape[0])
        from_index = int(self.last["dataset_to_index"]) if self.last is not None else 0

        # Tasks: a new task string gets the next index; the table is replaced atomically.
        tasks = self.tasks
        new_task = tasks is None or task_string not in tasks.index
        if tasks is None or new_task:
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
        data_path = root / self.info.data_path.format(chunk_index=dc, file_index=df)
        data_tmp = durable.staging_path(root, data_path)
        pq.write_table(table, data_tmp, compression="snappy", use_dictionary=True)

        # The publication order (see PUBLISH_ORDER): every prefix of it loads correctly with stock lerobot or is
        # refused by it. Stock lerobot reads every data file it finds and counts its rows, while it takes the
        # episode count from info.json; so the data file goes last, once info.json announces its episode (a
        # dataset whose info.json announces an episode with no data is refused by stock lerobot, which then
        # looks for the missing episode on the Hub).
        # Videos first: nothing reads an mp4 that no episodes-metadata row names yet.
        video_meta: dict[str, Any] = {}
        for key in self.video_keys:
            meta, ep_stats[key] = self._append_video(key, np.asarray(frames[key]))
            video_meta.update(meta)

        if new_task:  # a row added at the end: the task indices of the frames already there stay right
            tasks_path = root / DEFAULT_TASKS_PATH
            tmp = durable.staging_path(root, tasks_path)
            tasks.to_parquet(tmp)
            durable.publish(tmp, tasks_path)

        # The episodes-metadata row, in the column order and value types lerobot's own writer produces. Stock
        # lerobot ignores a row beyond info.json's total_episodes.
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
        meta_path = root / DEFAULT_EPISODES_PATH.format(chunk_index=mc, file_index=mf)
        tmp = durable.staging_path(root, meta_path)
        pq.write_table(pa.Table.from_pydict(columns), tmp, compression="snappy", use_dictionary=True)
        durable.publish(tmp, meta_path)

        stats = aggregate_stats([self.stats, ep_stats]) if self.stats is not None else ep_stats
        durable.atomic_write_json(root, root / "meta" / "stats.json", serialize_dict(stats))
        self.info.total_episodes += 1
        self.info.total_frames += length
        self.info.total_tasks = len(tasks)
        self.info.splits = {"train": f"0:{self.info.total_episodes}"}
        # From here until the data file is in place stock lerobot refuses the dataset (an announced episode
        # without frames); repair takes the episode out again and the journal replays it.
        durable.atomic_write_json(root, root / "meta" / "info.json", self.info.to_dict())
        durable.publish(data_tmp, data_path)  # commit point: from here the episode is part of the dataset

        self.stats, self.tasks = stats, tasks
        self.last = {k: ep_dict[k] for k in location_columns(self.video_keys)}
        return episode_index
