"""Compaction (`tasa-dataset compact`): a dataset's committed per-episode files rewritten into stock lerobot's
chunked layout, many episodes per data file, per episodes-metadata file and per video file.

The recorder writes one data parquet, one episodes-metadata parquet and one mp4 per camera for every episode,
so that each episode is committed by atomic renames (`appender.py`). That is what makes recording crash-safe,
but a dataset of thousands of episodes then holds thousands of files, and every reader (stock
`LeRobotDataset`, `load_episodes`, the Hub) pays per file. Compaction puts the episodes into the layout stock
lerobot's own writer produces:

- data: consecutive episodes share `data/chunk-CCC/file-FFF.parquet` until the next episode would take the file
  to `data_files_size_in_mb` (from the dataset's meta/info.json, lerobot's default 100 MB; episode sizes are
  estimated as lerobot's writer does, bytes per frame times frames); a chunk holds `chunks_size` files
  (lerobot's 1000); row groups hold whole episodes, ROW_GROUP_FRAMES frames or more (lerobot's writer leaves one
  per episode, which is several times slower to read);
- episodes metadata: the same rule for `meta/episodes/chunk-CCC/file-FFF.parquet` (lerobot bounds these by
  `data_files_size_in_mb` too), rows unchanged apart from the file and video locations;
- videos: consecutive episodes' mp4s of each camera are joined with lerobot's `concatenate_video_files` (a stream
  copy, no re-encoding) until `video_files_size_in_mb`; `from_timestamp` / `to_timestamp` give each episode's
  place in its file, as lerobot's aggregation writes them.

Frames, frame and episode indices, tasks, statistics, info.json and the sidecar (meta/tasa/, keyed by episode
index, ground truth included) are unchanged. The plan depends on the episodes' lengths and the first episode's
bytes only, not on the layout on disk, so compacting a compacted dataset plans the same files and does nothing.

Crash safety: the new dataset is built beside the old one in the edit staging folder (`.NAME.tasa-staging`,
same filesystem; the unchanged files are hard links), loaded with stock `LeRobotDataset` and compared with the
old one (episode and frame counts, every episode's length and index range, and sampled frames equal, videos
included), then swapped in by `atomic.replace_dataset`: one `renameat2(RENAME_EXCHANGE)` of the two folders
under the edit journal. A kill at any step leaves the old dataset (before the exchange) or the new one (after);
the next command, `DatasetWriter.open` or `repair` runs `atomic.recover`, which removes the leftovers (or, on a
filesystem without the exchange, completes the two-rename swap). Swapping data/, meta/episodes/ and videos/
one by one inside the dataset could not be atomic: a kill between two of them would leave stock lerobot a mix.

A recorder resuming a compacted dataset appends each new episode to new files after the compacted ones (the
appender continues from the last episode's file indices); the next compaction folds them in.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tasa_data.datasets import atomic, sidecar
from tasa_data.datasets.atomic import DatasetEditError, Verification

if TYPE_CHECKING:
    import pyarrow as pa

log = logging.getLogger(__name__)

Report = Callable[[str], None]
Location = tuple[int, int]  # (chunk index, file index)

DATA_DIR = "data"
EPISODES_DIR = Path("meta") / "episodes"
VIDEOS_DIR = "videos"
# Test seam steps (atomic.fault_hook), in the order compaction reaches them inside the build; then atomic's own
# "built", "verified", "swapped", "cleaned".
STEPS = ("compact-linked", "compact-data", "compact-videos", "compact-metadata", "compact-compared")
# Frames compared between the old and the new dataset through stock LeRobotDataset (evenly spread, plus the
# first and last frame of the first, middle and last episode).
SAMPLED_FRAMES = 24
MB = 1024 * 1024  # lerobot's get_file_size_in_mb divides by 1024**2
# Row groups of a compacted data file hold whole episodes, at least this many frames each (the last one fewer).
# lerobot's writer leaves one row group per episode; nothing in lerobot reads by row group, and few large row
# groups decode several times faster than many small ones (the figures in docs/datasets.md).
ROW_GROUP_FRAMES = 16_384


@dataclass
class Limits:
    """lerobot's file-size settings of a dataset (meta/info.json, lerobot's defaults where absent)."""

    data_mb: float
    video_mb: float
    chunks_size: int

    @classmethod
    def of(cls, info: dict[str, Any]) -> Limits:
        from lerobot.datasets.utils import (
            DEFAULT_CHUNK_SIZE,
            DEFAULT_DATA_FILE_SIZE_IN_MB,
            DEFAULT_VIDEO_FILE_SIZE_IN_MB,
        )

        return cls(
            data_mb=float(info.get("data_files_size_in_mb") or DEFAULT_DATA_FILE_SIZE_IN_MB),
            video_mb=float(info.get("video_files_size_in_mb") or DEFAULT_VIDEO_FILE_SIZE_IN_MB),
            chunks_size=int(info.get("chunks_size") or DEFAULT_CHUNK_SIZE),
        )


@dataclass
class Plan:
    """Where every episode goes: a new location per episode for data, metadata and each video key."""

    episodes: int
    frames: int
    data: list[Location]
    meta: list[Location]
    videos: dict[str, list[Location]]
    video_offsets: dict[str, list[float]]  # seconds added to each episode's from/to timestamps
    old_data: list[Location]
    old_meta: list[Location]
    old_videos: dict[str, list[Location]]
    limits: Limits

    @property
    def unchanged(self) -> bool:
        """True when the planned layout is the one on disk (a compacted dataset, or a single episode)."""
        return (
            self.data == self.old_data
            and self.meta == self.old_meta
            and all(self.videos[k] == self.old_videos[k] for k in self.videos)
            and all(o == 0.0 for offs in self.video_offsets.values() for o in offs)
        )

    @staticmethod
    def _count(locs: list[Location]) -> int:
        return len(set(locs))

    def describe(self) -> str:
        parts = [
            f"data files {self._count(self.old_data)} -> {self._count(self.data)}",
            f"episodes-metadata files {self._count(self.old_meta)} -> {self._count(self.meta)}",
        ]
        parts += [f"{k} videos {self._count(self.old_videos[k])} -> {self._count(v)}" for k, v in self.videos.items()]
        return ", ".join(parts)


@dataclass
class CompactResult:
    root: Path
    episodes: int
    frames: int
    plan: Plan | None
    changed: bool
    dry_run: bool
    notes: list[str] = field(default_factory=list)


# ------------------------------------------------------------------------------------------------ planning


def _read_episodes_table(root: Path) -> pa.Table:
    """Every committed episodes-metadata row, in episode order (the files as stock lerobot reads them)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from tasa_data.datasets.stock_view import file_location, stock_episode_files

    files = [p for p in stock_episode_files(root) if file_location(p) is not None]
    if not files:
        raise DatasetEditError(f"{root} has no episodes metadata: nothing to compact")
    if len(files) == 1:
        return pq.read_table(files[0]).sort_by("episode_index")
    import pyarrow.dataset as pds

    # One scan of every file (threads, no per-file Python work); files may differ in their columns (a stock
    # dataset's first file, say), so the unified schema of all of them is used.
    schema = pa.unify_schemas([pq.read_schema(f) for f in files], promote_options="default")
    return pds.dataset([str(f) for f in files], schema=schema, format="parquet").to_table().sort_by("episode_index")


def _locations(table: pa.Table, prefix: str) -> list[Location]:
    chunks = table.column(f"{prefix}/chunk_index").to_pylist()
    files = table.column(f"{prefix}/file_index").to_pylist()
    return [(int(c), int(f)) for c, f in zip(chunks, files, strict=True)]


def _group(sizes: Sequence[float], limit: float, chunks_size: int, file_overhead: float = 0.0) -> list[Location]:
    """lerobot's rotation rule: the next item opens a new file when it would take the file to `limit`."""
    from lerobot.datasets.utils import update_chunk_file_indices

    out: list[Location] = []
    loc: Location = (0, 0)
    current = file_overhead
    for size in sizes:
        if out and current + size >= limit:
            c, f = update_chunk_file_indices(loc[0], loc[1], chunks_size)
            loc, current = (int(c), int(f)), file_overhead
        out.append(loc)
        current += size
    return out


def _by_file(locations: Sequence[Location]) -> dict[Location, list[int]]:
    """Positions (episode order) of the episodes in each file."""
    out: dict[Location, list[int]] = {}
    for i, loc in enumerate(locations):
        out.setdefault(loc, []).append(i)
    return out


def _episode_data_sizes(
    root: Path, info: dict[str, Any], first: Location, lengths: list[int]
) -> tuple[list[float], float]:
    """Each episode's estimated bytes in a data file, and the bytes a file adds of its own (header, footer).

    As lerobot's writer estimates them (average bytes per frame times the episode's frames): the bytes per frame,
    the footer entry of a row group and a file's own bytes come from writing the first episode's rows in memory
    once and twice. They depend on the first episode and the schema only, so the plan is the same whichever
    layout the dataset is in (compacting twice changes nothing).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = root / info["data_path"].format(chunk_index=first[0], file_index=first[1])
    rows = pq.ParquetFile(path).read_row_group(0).slice(0, lengths[0])
    written = []
    for copies in (1, 2):
        sink = pa.BufferOutputStream()
        with pq.ParquetWriter(sink, rows.schema, compression="snappy", use_dictionary=True) as w:
            for _ in range(copies):
                w.write_table(rows)
        buf = sink.getvalue()
        written.append((buf.size, pq.read_metadata(pa.BufferReader(buf))))
    (s1, md1), (s2, _) = written
    rg = md1.row_group(0)
    data = float(sum(rg.column(c).total_compressed_size for c in range(rg.num_columns)))
    per_group = float(s2 - s1) - data
    per_frame = data / max(1, lengths[0])
    # Each episode counts a row group's footer entry (a file's row groups hold whole episodes): an upper bound.
    return [n * per_frame + per_group for n in lengths], float(2 * s1 - s2)


def _video_path(root: Path, info: dict[str, Any], key: str, loc: Location) -> Path:
    return root / str(info["video_path"]).format(video_key=key, chunk_index=loc[0], file_index=loc[1])


def _plan_videos(
    root: Path, info: dict[str, Any], key: str, old: list[Location], limits: Limits
) -> tuple[list[Location], list[float]]:
    """Video files are joined whole (a stream copy): consecutive source files of one camera share a new file
    until it would reach video_files_size_in_mb. Returns each episode's new file and the time its source file
    starts at in the new one (the sum of the durations before it, as lerobot's aggregation counts them)."""
    from lerobot.datasets.video_utils import get_video_duration_in_s

    order: list[Location] = []
    for loc in old:
        if not order or order[-1] != loc:
            if loc in order:
                raise DatasetEditError(f"{root}: the episodes of video file {loc} of {key} are not consecutive")
            order.append(loc)
    sizes = [_video_path(root, info, key, loc).stat().st_size for loc in order]
    new_locs = _group(sizes, limits.video_mb * MB, limits.chunks_size)
    new_of: dict[Location, Location] = dict(zip(order, new_locs, strict=True))
    offset_of: dict[Location, float] = {}
    for positions in _by_file(new_locs).values():
        elapsed = 0.0
        for k, p in enumerate(positions):
            offset_of[order[p]] = elapsed
            if k + 1 < len(positions):  # durations are only needed where files are joined
                elapsed += float(get_video_duration_in_s(_video_path(root, info, key, order[p])))
    return [new_of[loc] for loc in old], [offset_of[loc] for loc in old]


def plan_compaction(root: str | Path, table: pa.Table | None = None) -> Plan:
    """Where compaction puts each episode of the dataset at `root` (nothing is written); `table`: its episodes
    metadata, when already read."""
    root = Path(root)
    info = atomic.read_info(root)
    limits = Limits.of(info)
    table = _read_episodes_table(root) if table is None else table
    n = int(info["total_episodes"])
    indices = table.column("episode_index").to_pylist()
    if indices[:n] != list(range(n)) or len(indices) != n:
        raise DatasetEditError(
            f"{root}: the episodes metadata holds episodes {indices[:3]}..., meta/info.json counts {n}: "
            "run `tasa-dataset repair` first"
        )
    lengths = [int(x) for x in table.column("length").to_pylist()]
    old_data = _locations(table, "data")
    old_meta = _locations(table, "meta/episodes")
    sizes, per_file = _episode_data_sizes(root, info, old_data[0], lengths)
    data = _group(sizes, limits.data_mb * MB, limits.chunks_size, per_file)
    row_bytes = table.nbytes / max(1, table.num_rows)  # logical size: the same in either layout
    meta = _group([row_bytes] * table.num_rows, limits.data_mb * MB, limits.chunks_size)
    video_keys = [
        k for k, ft in info.get("features", {}).items() if isinstance(ft, dict) and ft.get("dtype") == "video"
    ]
    videos, offsets, old_videos = {}, {}, {}
    for key in video_keys:
        old_videos[key] = _locations(table, f"videos/{key}")
        videos[key], offsets[key] = _plan_videos(root, info, key, old_videos[key], limits)
    return Plan(
        episodes=n,
        frames=int(sum(lengths)),
        data=data,
        meta=meta,
        videos=videos,
        video_offsets=offsets,
        old_data=old_data,
        old_meta=old_meta,
        old_videos=old_videos,
        limits=limits,
    )


# ------------------------------------------------------------------------------------------------ building


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _link_tree(src: Path, dst: Path, skip: set[Path]) -> None:
    """Hard-link every file under `src` into `dst` (copies where links are not possible), except `skip`."""
    for dirpath, dirnames, filenames in os.walk(src):
        here = Path(dirpath)
        rel = here.relative_to(src)
        dirnames[:] = [d for d in dirnames if rel / d not in skip]
        (dst / rel).mkdir(parents=True, exist_ok=True)
        for name in filenames:
            if rel / name not in skip:
                _link_or_copy(here / name, dst / rel / name)


def _write_data(src: Path, dst: Path, info: dict[str, Any], plan: Plan, table: pa.Table) -> None:
    """The data files of the plan: episodes' rows copied in order, in row groups of whole episodes."""
    import pyarrow.parquet as pq

    lengths = [int(x) for x in table.column("length").to_pylist()]
    ep_index = [int(x) for x in table.column("episode_index").to_pylist()]
    old_files = _by_file(plan.old_data)
    cache: dict[Location, tuple[pa.Table, dict[int, int]]] = {}

    def episode_rows(pos: int) -> pa.Table:
        loc = plan.old_data[pos]
        if loc not in cache:
            cache.clear()  # episodes are read in order: one source file at a time
            t = pq.read_table(src / info["data_path"].format(chunk_index=loc[0], file_index=loc[1]))
            starts: dict[int, int] = {}
            offset = 0
            for p in old_files[loc]:
                starts[ep_index[p]] = offset
                offset += lengths[p]
            cache[loc] = (t, starts)
        t, starts = cache[loc]
        rows = t.slice(starts[ep_index[pos]], lengths[pos])
        if rows.num_rows != lengths[pos] or rows.column("episode_index")[0].as_py() != ep_index[pos]:
            raise DatasetEditError(f"{src}: the data file {loc} does not hold episode {ep_index[pos]} where expected")
        return rows

    for loc, positions in _by_file(plan.data).items():
        path = dst / info["data_path"].format(chunk_index=loc[0], file_index=loc[1])
        if old_files.get(loc) == positions and all(plan.old_data[p] == loc for p in positions):
            _link_or_copy(src / info["data_path"].format(chunk_index=loc[0], file_index=loc[1]), path)
            continue
        write_data_file(path, [episode_rows(p) for p in positions])


def write_data_file(path: Path, episodes: list[pa.Table]) -> None:
    """One data file of whole episodes, in row groups of at least ROW_GROUP_FRAMES frames (the last fewer)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    schema = episodes[0].schema
    with pq.ParquetWriter(path, schema, compression="snappy", use_dictionary=True) as writer:
        pending: list[pa.Table] = []
        for i, rows in enumerate(episodes):
            pending.append(rows.cast(schema) if rows.schema != schema else rows)
            if sum(t.num_rows for t in pending) >= ROW_GROUP_FRAMES or i == len(episodes) - 1:
                group = pa.concat_tables(pending) if len(pending) > 1 else pending[0]
                writer.write_table(group, row_group_size=group.num_rows)  # one row group
                pending = []


def _write_videos(src: Path, dst: Path, info: dict[str, Any], plan: Plan) -> None:
    """Each camera's new video files: one source file linked, several joined by lerobot (stream copy)."""
    from lerobot.datasets.video_utils import concatenate_video_files

    for key, new in plan.videos.items():
        sources: dict[Location, list[Location]] = {}
        for old_loc, new_loc in zip(plan.old_videos[key], new, strict=True):
            group = sources.setdefault(new_loc, [])
            if not group or group[-1] != old_loc:
                group.append(old_loc)
        for new_loc, olds in sources.items():
            out = _video_path(dst, info, key, new_loc)
            out.parent.mkdir(parents=True, exist_ok=True)
            if len(olds) == 1:
                _link_or_copy(_video_path(src, info, key, olds[0]), out)
            else:
                concatenate_video_files([_video_path(src, info, key, o) for o in olds], out)


def _write_metadata(dst: Path, plan: Plan, table: pa.Table) -> None:
    """The episodes-metadata files: every row as it was, with the new file locations and video timestamps."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.utils import DEFAULT_EPISODES_PATH

    def put(t: pa.Table, name: str, values: list[Any]) -> pa.Table:
        i = t.schema.get_field_index(name)
        return t.set_column(i, t.schema.field(i), pa.array(values, type=t.schema.field(i).type))

    t = table
    t = put(t, "data/chunk_index", [c for c, _ in plan.data])
    t = put(t, "data/file_index", [f for _, f in plan.data])
    t = put(t, "meta/episodes/chunk_index", [c for c, _ in plan.meta])
    t = put(t, "meta/episodes/file_index", [f for _, f in plan.meta])
    for key, new in plan.videos.items():
        offsets = plan.video_offsets[key]
        t = put(t, f"videos/{key}/chunk_index", [c for c, _ in new])
        t = put(t, f"videos/{key}/file_index", [f for _, f in new])
        for col in ("from_timestamp", "to_timestamp"):
            name = f"videos/{key}/{col}"
            old = t.column(name).to_pylist()
            t = put(t, name, [float(v) + o for v, o in zip(old, offsets, strict=True)])
    for loc, positions in _by_file(plan.meta).items():
        path = dst / DEFAULT_EPISODES_PATH.format(chunk_index=loc[0], file_index=loc[1])
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(t.slice(positions[0], len(positions)), path, compression="snappy", use_dictionary=True)


def _sample_frames(plan: Plan, starts: list[int], lengths: list[int]) -> list[int]:
    n = plan.frames
    picks = {int(i) for i in range(0, n, max(1, n // SAMPLED_FRAMES))}
    for e in {0, plan.episodes // 2, plan.episodes - 1}:
        picks |= {starts[e], starts[e] + lengths[e] - 1}
    return sorted(i for i in picks if 0 <= i < n)


def compare_with_stock(old: Path, new: Path, plan: Plan) -> None:
    """Load both datasets with stock LeRobotDataset: same counts, episode rows and sampled frames, or raise."""
    import torch

    a, b = atomic.open_dataset(old), atomic.open_dataset(new)
    if (a.num_episodes, a.num_frames) != (b.num_episodes, b.num_frames) or b.num_frames != plan.frames:
        raise DatasetEditError(
            f"compacted dataset holds {b.num_episodes} episodes / {b.num_frames} frames, the dataset "
            f"{a.num_episodes} / {a.num_frames}"
        )
    starts, lengths = [], []
    for e in range(plan.episodes):
        ra, rb = a.meta.episodes[e], b.meta.episodes[e]
        for col in ("episode_index", "length", "dataset_from_index", "dataset_to_index"):
            if int(ra[col]) != int(rb[col]):
                raise DatasetEditError(f"compacted episode {e}: {col} {rb[col]}, the dataset has {ra[col]}")
        starts.append(int(ra["dataset_from_index"]))
        lengths.append(int(ra["length"]))
    for i in _sample_frames(plan, starts, lengths):
        fa, fb = a[i], b[i]
        if set(fa) != set(fb):
            raise DatasetEditError(f"compacted frame {i} has keys {sorted(fb)}, the dataset {sorted(fa)}")
        for k, va in fa.items():
            vb = fb[k]
            same = torch.equal(va, vb) if isinstance(va, torch.Tensor) and isinstance(vb, torch.Tensor) else va == vb
            if not same:
                raise DatasetEditError(f"compacted frame {i}: {k} differs from the dataset's")


def _build(src: Path, staging: Path) -> Verification:
    """Write the compacted dataset into `staging` (the old one at `src` is left as it is) and compare them."""
    table = _read_episodes_table(src)
    plan = plan_compaction(src, table)
    info = atomic.read_info(src)
    video_dirs = {Path(VIDEOS_DIR)} if plan.videos else set()
    skip = {
        Path(DATA_DIR),
        EPISODES_DIR,
        *video_dirs,
        sidecar.JOURNAL_DIR,
        sidecar.SIDECAR_DIR / "staging",
    }
    _link_tree(src, staging, skip)
    atomic._step("compact-linked")
    _write_data(src, staging, info, plan, table)
    atomic._step("compact-data")
    _write_videos(src, staging, info, plan)
    atomic._step("compact-videos")
    _write_metadata(staging, plan, table)
    atomic._step("compact-metadata")
    compare_with_stock(src, staging, plan)
    atomic._step("compact-compared")
    records = sidecar.read_episodes(src)
    return Verification(episodes=plan.episodes, frames=plan.frames, records=len(records) if records else None)


def compact_dataset(root: str | Path, dry_run: bool = False, report: Report = print) -> CompactResult:
    """Rewrite the dataset at `root` into lerobot's chunked layout, in place and crash-safely (module docstring).

    Does nothing when the dataset is already in that layout. Raises DatasetEditError with the reason (a
    recorder holding the dataset, an episode waiting in the recorder's journal, a dataset that needs repair).
    """
    root = Path(root)
    atomic.recover(root)
    atomic.check_no_pending_episodes(root)
    if int(atomic.read_info(root).get("total_episodes") or 0) == 0:
        report(f"compact {root}: no episodes, nothing to compact")
        return CompactResult(root, 0, 0, None, changed=False, dry_run=dry_run)
    plan = plan_compaction(root)
    result = CompactResult(root, plan.episodes, plan.frames, plan, changed=False, dry_run=dry_run)
    if plan.unchanged:
        report(f"compact {root}: {plan.episodes} episodes, {plan.frames} frames already compact ({plan.describe()})")
        return result
    report(
        f"compact {root}: {plan.episodes} episodes, {plan.frames} frames: {plan.describe()} (limits: data "
        f"{plan.limits.data_mb:g} MB, video {plan.limits.video_mb:g} MB, {plan.limits.chunks_size} files a chunk)"
        + (" (dry run: nothing written)" if dry_run else "")
    )
    if dry_run:
        return result
    atomic.replace_dataset(
        root,
        "compact",
        lambda staging: _build(root.resolve(), staging),
        {"before": plan.describe().split(", ")[0], "episodes": plan.episodes},
    )
    result.changed = True
    report(f"{root} compacted: {plan.episodes} episodes, {plan.frames} frames")
    return result


# ------------------------------------------------------------------------------------------------------ CLI


@dataclass
class CompactConfig:
    """Rewrite a dataset's per-episode files into lerobot's chunked layout (crash-safe, in place)."""

    # Dataset folder (compacted in place; stop tasa-record on it first).
    root: str = ""
    # Print the plan (files before and after), write nothing.
    dry_run: bool = False
    log_level: str = "INFO"


def run_compact(cfg: CompactConfig) -> int:
    from tasa_data.cli import CliError

    if not cfg.root:
        raise CliError("--root is required: the dataset folder")
    try:
        compact_dataset(cfg.root, cfg.dry_run)
    except DatasetEditError as e:
        raise CliError(str(e)) from None
    return 0


COMMANDS: dict[str, tuple[type, Callable[[Any], int | None], str]] = {
    "compact": (CompactConfig, run_compact, "rewrite per-episode files into lerobot's chunked layout (crash-safe)"),
}
