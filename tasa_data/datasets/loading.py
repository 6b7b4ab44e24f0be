"""A toolkit dataset read straight from its parquet files into numpy arrays once, episodes kept whole.

Training, evaluation and export need every frame of a split as a few dense arrays, not item by item:
`load_episodes(root, split="train")` reads only the columns it needs from every data file in one pyarrow
dataset scan (figures in docs/datasets.md: well under 0.5 s for a compacted 80k-frame dataset), keeps frames
in episode order, and selects episodes by the split recorded in the sidecar. numpy only (no torch, no
lerobot), so numpy users and light tools can use it.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from tasa_data.datasets import sidecar
from tasa_data.datasets.tasks import SPLITS
from tasa_data.hand import HandProfile

if TYPE_CHECKING:
    import pyarrow as pa

STATE_KEY = "observation.state"
TACTILE_KEY = "observation.tactile"
ACTION_KEY = "action"
TIMING_PREFIX = "timing."


class DatasetLoadError(ValueError):
    """The dataset cannot be read as a toolkit dataset; the message names the file or field to check."""


@dataclass
class EpisodeArrays:
    """Frames of whole episodes as dense arrays: frame i of episode k is row `starts[k] + i`.

    state (N, n_joints), tactile (N, n_tactile), action (N, n_joints): float32, the dataset contract.
    episode_index (E,), starts (E,), lengths (E,): int64, episodes in ascending index order.
    records: the sidecar record of each episode (None where the sidecar has none).
    timing: each `timing.*_ns` column present, int64 (N,).
    """

    state: NDArray[np.float32]
    tactile: NDArray[np.float32]
    action: NDArray[np.float32]
    episode_index: NDArray[np.int64]
    starts: NDArray[np.int64]
    lengths: NDArray[np.int64]
    records: list[sidecar.EpisodeRecord | None]
    timing: dict[str, NDArray[np.int64]] = field(default_factory=dict)
    root: Path | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.state.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(self.episode_index.shape[0])

    @property
    def n_joints(self) -> int:
        return int(self.state.shape[1])

    @property
    def n_tactile(self) -> int:
        return int(self.tactile.shape[1])

    def episode_slice(self, k: int) -> slice:
        """Rows of the k-th episode held here (position k, not the dataset's episode index)."""
        start = int(self.starts[k])
        return slice(start, start + int(self.lengths[k]))

    def episode_of_frame(self) -> NDArray[np.int_]:
        """(N,) position of each frame's episode in this selection (0 .. E-1)."""
        return np.repeat(np.arange(self.num_episodes), self.lengths)

    def profile(self) -> HandProfile | None:
        """The hand profile stored in the dataset sidecar (None when the dataset does not record one)."""
        d = self.info.get("hand_profile") or self.info.get("profile")
        return HandProfile.from_dict(d) if isinstance(d, dict) else None

    def select(self, positions: Iterable[int]) -> EpisodeArrays:
        """A new EpisodeArrays holding the episodes at these positions (copies, in the given order)."""
        pos = [int(p) for p in positions]
        rows = (
            np.concatenate([np.arange(self.starts[p], self.starts[p] + self.lengths[p]) for p in pos])
            if pos
            else np.zeros(0, dtype=np.int64)
        )
        lengths = self.lengths[pos].astype(np.int64)
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64) if pos else lengths.copy()
        return EpisodeArrays(
            state=self.state[rows],
            tactile=self.tactile[rows],
            action=self.action[rows],
            episode_index=self.episode_index[pos].astype(np.int64),
            starts=starts,
            lengths=lengths,
            records=[self.records[p] for p in pos],
            timing={k: v[rows] for k, v in self.timing.items()},
            root=self.root,
            info=self.info,
        )


def _fixed_list_to_array(column: pa.Array | pa.ChunkedArray, name: str, path: Path) -> NDArray[Any]:
    """A parquet list column of equal-length rows as a (rows, dim) array, without Python loops over rows.

    The values of each chunk (one per file or row group) are viewed without a copy and copied once into the
    result, so a column costs one pass over its bytes whatever the number of files.
    """
    import pyarrow as pa

    chunks = list(column.chunks) if isinstance(column, pa.ChunkedArray) else [column]
    chunks = [c for c in chunks if len(c)]
    n = sum(len(c) for c in chunks)
    if n == 0:
        return np.zeros((0, 0), dtype=np.float32)
    typ = chunks[0].type
    if not (pa.types.is_fixed_size_list(typ) or pa.types.is_list(typ) or pa.types.is_large_list(typ)):
        # A one-value feature may be stored as a plain scalar column.
        parts = [c.to_numpy(zero_copy_only=False) for c in chunks]
        scalars: NDArray[Any] = parts[0] if len(parts) == 1 else np.concatenate(parts)
        return scalars.reshape(n, 1)
    dim = -1
    views: list[NDArray[Any]] = []
    for c in chunks:
        if pa.types.is_fixed_size_list(c.type):
            d = int(c.type.list_size)
        else:
            offsets = c.offsets.to_numpy()
            lens = np.diff(offsets)
            d = int(lens[0])
            if not np.all(lens == d):
                raise DatasetLoadError(f"{path}: column {name!r} has rows of different lengths (expected all {d})")
        if dim not in (-1, d):
            raise DatasetLoadError(f"{path}: column {name!r} has rows of {dim} and of {d} values")
        dim = d
        views.append(c.flatten().to_numpy(zero_copy_only=False).reshape(len(c), d))
    return views[0] if len(views) == 1 else np.concatenate(views)


def _data_files(root: Path) -> list[Path]:
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise DatasetLoadError(
            f"no data files under {root / 'data'} (expected chunk-*/file-*.parquet): is {root} a LeRobot v3.0 dataset?"
        )
    return files


def _read_columns(root: Path, files: list[Path], wanted: list[str]) -> pa.Table:
    """The `wanted` columns and every timing column of all data files as one table (files in path order), read
    by pyarrow's dataset reader in one call: only those columns are decoded, files in parallel."""
    import pyarrow.dataset as pds
    import pyarrow.parquet as pq

    names = pq.read_schema(files[0]).names  # a dataset's files share one schema (lerobot writes them so)
    missing = [c for c in wanted if c not in names]
    if missing:
        raise DatasetLoadError(f"{files[0]} lacks columns {missing}: not a toolkit dataset (see docs/architecture.md)")
    columns = wanted + [c for c in names if c.startswith(TIMING_PREFIX)]
    dataset = pds.dataset([str(f) for f in files], format="parquet")
    table = dataset.to_table(columns=columns, use_threads=True)
    for name in wanted:  # a file without a column the first one has reads as nulls
        if table.column(name).null_count:
            files_missing = [f for f in files if name not in pq.read_schema(f).names]
            raise DatasetLoadError(
                f"{files_missing[0] if files_missing else root} lacks column {name!r} (or holds nulls in it): "
                "not a toolkit dataset (see docs/architecture.md)"
            )
    return table


def load_episodes(
    root: str | Path,
    split: str | None = "train",
    episodes: Sequence[int] | None = None,
) -> EpisodeArrays:
    """Every frame of the selected episodes of a dataset as dense arrays, read once with pyarrow.

    split: "train" or "test" selects episodes by their sidecar record; None takes every episode.
    episodes: dataset episode indices to keep (intersected with the split when both are given).
    """
    root = Path(root)
    if split is not None and split not in SPLITS:
        raise DatasetLoadError(f"split {split!r} is not one of {SPLITS} (or None for every episode)")
    if not (root / "meta" / "info.json").exists():
        raise DatasetLoadError(f"{root / 'meta' / 'info.json'} not found: is {root} a LeRobot dataset root?")
    records = {r.episode_index: r for r in sidecar.read_episodes(root)}
    if split is not None and not records:
        raise DatasetLoadError(
            f"{root} has no sidecar ({sidecar.EPISODES_FILE}), so it has no train/test split: pass split=None"
        )
    info = sidecar.read_dataset_info(root)

    wanted = [STATE_KEY, TACTILE_KEY, ACTION_KEY, "episode_index", "frame_index"]
    table = _read_columns(root, _data_files(root), wanted)

    ep_all = _fixed_list_to_array(table.column("episode_index"), "episode_index", root).reshape(-1).astype(np.int64)
    frame = _fixed_list_to_array(table.column("frame_index"), "frame_index", root).reshape(-1).astype(np.int64)
    # Files in path order hold the episodes in order (lerobot's layout, compacted or one file per episode): then
    # no sort and no gather is needed. Otherwise frames are put in (episode, frame) order.
    in_order = bool(
        ep_all.size == 0 or (np.all(np.diff(ep_all) >= 0) and np.all((np.diff(frame) == 1) | (np.diff(ep_all) > 0)))
    )
    order: NDArray[np.intp] | None = None if in_order else np.lexsort((frame, ep_all))
    ep = ep_all if order is None else ep_all[order]
    present = np.unique(ep)
    keep = present
    if split is not None:
        keep = np.asarray([e for e in present if e in records and records[e].split == split], dtype=np.int64)
    if episodes is not None:
        asked = np.asarray(sorted({int(e) for e in episodes}), dtype=np.int64)
        unknown = np.setdiff1d(asked, present)
        if unknown.size:
            raise DatasetLoadError(f"episodes {unknown.tolist()} are not in {root} (it has {present.size} episodes)")
        keep = np.intersect1d(keep, asked)

    if keep.size == present.size:  # every episode: rows as read (or sorted)
        rows = order
        ep_kept = ep
    else:
        mask = np.isin(ep, keep)
        rows = np.flatnonzero(mask) if order is None else order[mask]
        ep_kept = ep[mask]
    uniq, starts, lengths = np.unique(ep_kept, return_index=True, return_counts=True)

    def take(arr: NDArray[Any]) -> NDArray[Any]:
        return arr if rows is None else arr[rows]

    def column(name: str) -> NDArray[np.float32]:
        arr = _fixed_list_to_array(table.column(name), name, root)
        return np.ascontiguousarray(take(arr), dtype=np.float32)

    state, tactile, action = column(STATE_KEY), column(TACTILE_KEY), column(ACTION_KEY)
    if not (state.shape[0] == tactile.shape[0] == action.shape[0]):
        raise DatasetLoadError(f"{root}: state, tactile and action have different frame counts")
    timing: dict[str, NDArray[np.int64]] = {}
    for name in table.column_names:
        if name.startswith(TIMING_PREFIX):
            values = _fixed_list_to_array(table.column(name), name, root).reshape(-1)
            timing[name] = np.ascontiguousarray(take(values), dtype=np.int64)
    return EpisodeArrays(
        state=state,
        tactile=tactile,
        action=action,
        episode_index=uniq.astype(np.int64),
        starts=starts.astype(np.int64),
        lengths=lengths.astype(np.int64),
        records=[records.get(int(e)) for e in uniq],
        timing=timing,
        root=root,
        info=info,
    )
