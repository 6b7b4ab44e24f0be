"""The LeRobot v3.0 file appender: each episode as its own data and episodes-metadata parquet file and its
videos, with meta/tasks.parquet, stats.json and info.json, each staged in `meta/tasa/staging/` and published
atomically in PUBLISH_ORDER, in which every prefix loads correctly with stock lerobot or is refused by it.

`append_group` commits many episodes the same way: one data file and one episodes-metadata file for all of
them (lerobot's chunked layout, as compaction writes it), stats.json, info.json and tasks.parquet once, the
data file last. Its cost does not depend on how many episodes the dataset holds: everything it needs about
them (the last episode's file locations, the running statistics, info, the tasks) is kept in memory."""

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
    import pyarrow as pa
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

# At most this many episodes share a group (and so an episodes-metadata file: about 15 kB a row with the default
# hand's statistics, far below lerobot's data_files_size_in_mb).
MAX_GROUP_EPISODES = 1000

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


def _metadata_table(rows: Sequence[Mapping[str, Any]]) -> pa.Table:
    """Episodes-metadata rows as the table `pa.Table.from_pydict` makes of their `tolist()` values (statistics as
    lists of doubles, counts as lists of int64), built from the arrays without a Python float per value."""
    import pyarrow as pa

    columns: dict[str, pa.Array] = {}
    for name in rows[0]:
        values = [r[name] for r in rows]
        if all(isinstance(v, np.ndarray) and v.ndim == 1 for v in values):
            integer = all(np.issubdtype(v.dtype, np.integer) for v in values)
            flat = np.concatenate(values).astype(np.int64 if integer else np.float64)
            offsets = np.cumsum([0, *(len(v) for v in values)]).astype(np.int32)
            columns[name] = pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat))
        else:
            columns[name] = pa.array([v.tolist() if isinstance(v, np.ndarray) else v for v in values])
    return pa.Table.from_pydict(columns)


def episode_row(
    episode_index: int,
    task_string: str,
    length: int,
    data_loc: tuple[int, int],
    from_index: int,
    stats: Mapping[str, Any],
    meta_loc: tuple[int, int],
    video_meta: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """One episodes-metadata row, in the column order and value types lerobot's own writer produces."""
    from lerobot.utils.utils import flatten_dict

    row: dict[str, Any] = {
        "episode_index": episode_index,
        "tasks": [task_string],
        "length": length,
        "data/chunk_index": data_loc[0],
        "data/file_index": data_loc[1],
        "dataset_from_index": from_index,
        "dataset_to_index": from_index + length,
        **(video_meta or {}),
    }
    row.update(flatten_dict({"stats": stats}))
    row["meta/episodes/chunk_index"] = meta_loc[0]
    row["meta/episodes/file_index"] = meta_loc[1]
    return row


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
        ep_dict = episode_row(episode_index, task_string, length, (dc, df), from_index, ep_stats, (mc, mf), video_meta)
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

    # ----- groups

    def group_sizes(self, lengths: Sequence[int], frame_bytes: int) -> list[int]:
        """How many of these episodes (in order) each group takes, so that a group's data file stays under the
        dataset's data_files_size_in_mb (lerobot's rule; sizes estimated uncompressed, an upper bound)."""
        from tasa_data.datasets.compact import MB, Limits

        limit = Limits.of(self.info.to_dict()).data_mb * MB
        sizes: list[int] = []
        current = 0.0
        for n in lengths:
            size = float(n * frame_bytes)
            if sizes and sizes[-1] < MAX_GROUP_EPISODES and current + size < limit:
                sizes[-1] += 1
                current += size
            else:
                sizes.append(1)
                current = size
        return sizes

    def frame_bytes(self) -> int:
        """Uncompressed bytes of one frame's row (every non-video feature)."""
        total = 0
        for ft in self.info.features.values():
            if ft["dtype"] in ("video", "image", "string", "language"):
                continue
            total += np.dtype(ft["dtype"]).itemsize * int(np.prod(ft["shape"]))
        return total

    def append_group(self, episodes: Sequence[tuple[Mapping[str, NDArray[Any]], str]]) -> list[int]:
        """Append these episodes (arrays of the dataset's features, task string) as one group: one data file
        and one episodes-metadata file for all of them, committed by the data file's rename; their indices.

        The caller sizes the group (`group_sizes`). A dataset with video features has no groups (each episode
        has its own mp4s): call `append` per episode. When this raises the appender forgets the whole group.
        """
        if self.video_keys:
            raise ValueError(f"{self.root}: a dataset with videos {self.video_keys} is appended episode by episode")
        if not episodes:
            return []
        saved = copy.deepcopy(self.info)
        try:
            return self._append_group(episodes)
        except BaseException:
            self.info = saved
            raise

    def _group_table(self, buf: Mapping[str, NDArray[Any]], length: int) -> pa.Table:
        """The group's rows as the table `datasets` would make of them (same schema and metadata), built with
        pyarrow directly: `datasets.Dataset.from_dict` fingerprints its input, which costs more than the write."""
        import datasets
        import pyarrow as pa
        from lerobot.datasets.feature_utils import get_hf_features_from_features

        hf_features = get_hf_features_from_features(self.info.features)
        schema = hf_features.arrow_schema
        columns = []
        for fld in schema:
            arr = np.ascontiguousarray(buf[fld.name])
            if pa.types.is_fixed_size_list(fld.type) and pa.types.is_primitive(fld.type.value_type):
                values = pa.array(arr.reshape(-1), type=fld.type.value_type)
                columns.append(pa.FixedSizeListArray.from_arrays(values, type=fld.type))
            elif pa.types.is_primitive(fld.type):
                columns.append(pa.array(arr.reshape(length), type=fld.type))
            else:  # a feature of more than one axis (an extension type): leave it to datasets
                ds = datasets.Dataset.from_dict({k: buf[k] for k in hf_features}, features=hf_features)
                return ds.with_format("arrow")[:]
        return pa.Table.from_arrays(columns, schema=schema)

    def _append_group(self, episodes: Sequence[tuple[Mapping[str, NDArray[Any]], str]]) -> list[int]:
        import pandas as pd
        import pyarrow.parquet as pq
        from lerobot.datasets.compute_stats import aggregate_stats
        from lerobot.datasets.utils import DEFAULT_EPISODES_PATH, DEFAULT_TASKS_PATH, serialize_dict

        from tasa_data.datasets.batch import episodes_stats
        from tasa_data.datasets.compact import write_data_file

        root = self.root
        features = self.info.features
        first = int(self.info.total_episodes)
        from_index = int(self.last["dataset_to_index"]) if self.last is not None else 0

        tasks = self.tasks
        new_strings = [t for t in dict.fromkeys(t for _, t in episodes) if tasks is None or t not in tasks.index]
        if new_strings:  # rows added at the end, in order of first use: the frames already there keep theirs
            start = 0 if tasks is None else len(tasks)
            rows = pd.DataFrame(
                {"task_index": list(range(start, start + len(new_strings)))},
                index=pd.Index(new_strings, name="task"),
            )
            tasks = rows if tasks is None else pd.concat([tasks, rows])
        assert tasks is not None

        dc, df, mc, mf = self._next_location()
        keys = [k for k, ft in features.items() if ft["dtype"] != "video"]
        bufs: list[dict[str, Any]] = []
        lengths: list[int] = []
        offset = from_index
        for j, (frames, task_string) in enumerate(episodes):
            length = int(next(iter(frames.values())).shape[0])
            buf: dict[str, Any] = {}
            for key in keys:
                if key in frames:
                    arr = np.asarray(frames[key], dtype=features[key]["dtype"])
                    buf[key] = arr.reshape(length) if tuple(features[key]["shape"]) == (1,) else arr
            buf["timestamp"] = (np.arange(length) / self.info.fps).astype(np.float32)
            buf["frame_index"] = np.arange(length, dtype=np.int64)
            buf["episode_index"] = np.full(length, first + j, dtype=np.int64)
            buf["index"] = np.arange(offset, offset + length, dtype=np.int64)
            buf["task_index"] = np.full(length, int(tasks.loc[task_string].task_index), dtype=np.int64)
            bufs.append(buf)
            lengths.append(length)
            offset += length
        ep_stats_list = episodes_stats(bufs, features)  # lerobot's per-episode statistics, all at once
        ep_dicts: list[dict[str, Any]] = []
        offset = from_index
        for j, ((_, task_string), length, stats) in enumerate(zip(episodes, lengths, ep_stats_list, strict=True)):
            ep_dicts.append(episode_row(first + j, task_string, length, (dc, df), offset, stats, (mc, mf)))
            offset += length

        total = offset - from_index
        table = self._group_table({k: np.concatenate([b[k] for b in bufs]) for k in bufs[0]}, total)
        data_path = root / self.info.data_path.format(chunk_index=dc, file_index=df)
        data_tmp = durable.staging_path(root, data_path)
        starts = np.cumsum([0, *lengths[:-1]])
        # Row groups of whole episodes, as compaction writes them (few large ones read fastest).
        write_data_file(data_tmp, [table.slice(int(a), n) for a, n in zip(starts, lengths, strict=True)])

        # PUBLISH_ORDER, as for one episode: rows beyond info.json's total_episodes are ignored by stock lerobot,
        # and the data file (the commit point) comes last.
        if new_strings:
            tasks_path = root / DEFAULT_TASKS_PATH
            tmp = durable.staging_path(root, tasks_path)
            tasks.to_parquet(tmp)
            durable.publish(tmp, tasks_path)

        meta_path = root / DEFAULT_EPISODES_PATH.format(chunk_index=mc, file_index=mf)
        tmp = durable.staging_path(root, meta_path)
        pq.write_table(_metadata_table(ep_dicts), tmp, compression="snappy", use_dictionary=True)
        durable.publish(tmp, meta_path)

        # Incremental: the dataset's statistics so far aggregated with the group's, never recomputed.
        stats = aggregate_stats([self.stats, *ep_stats_list] if self.stats is not None else ep_stats_list)
        durable.atomic_write_json(root, root / "meta" / "stats.json", serialize_dict(stats))
        self.info.total_episodes += len(episodes)
        self.info.total_frames += total
        self.info.total_tasks = len(tasks)
        self.info.splits = {"train": f"0:{self.info.total_episodes}"}
        durable.atomic_write_json(root, root / "meta" / "info.json", self.info.to_dict())
        durable.publish(data_tmp, data_path)  # commit point: the whole group is part of the dataset

        self.stats, self.tasks = stats, tasks
        self.last = {k: ep_dicts[-1][k] for k in location_columns(self.video_keys)}
        return list(range(first, first + len(episodes)))
