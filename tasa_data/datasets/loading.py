"""A toolkit dataset read straight from its parquet files into numpy arrays once, episodes kept whole.

Training, evaluation and export need every frame of a split as a few dense arrays, not item by item:
`load_episodes(root, split="train")` reads the data files with pyarrow (about 0.5 s for 80k frames), keeps
frames in episode order, and selects episodes by the split recorded in the sidecar. numpy only (no torch,
no lerobot), so numpy users and light tools can use it.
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
    """A parquet list column of equal-length float rows as a (rows, dim) float32 array, without Python loops."""
    import pyarrow as pa

    col = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    n = len(col)
    if n == 0:
        return np.zeros((0, 0), dtype=np.float32)
    if pa.types.is_fixed_size_list(col.type):
        dim = col.type.list_size
        values = col.flatten()
    elif pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        offsets = col.offsets.to_numpy()
        lens = np.diff(offsets)
        dim = int(lens[0])
        if not np.all(lens == dim):
            raise DatasetLoadError(f"{path}: column {name!r} has rows of different lengths (expected all {dim})")
        values = col.flatten()
    else:
        # A one-value feature may be stored as a plain scalar column.
        scalars: NDArray[Any] = col.to_numpy(zero_copy_only=False)
        return scalars.reshape(n, 1)
    arr: NDArray[Any] = values.to_numpy(zero_copy_only=False)
    return arr.reshape(n, dim)


def _data_files(root: Path) -> list[Path]:
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise DatasetLoadError(
            f"no data files under {root / 'data'} (expected chunk-*/file-*.parquet): is {root} a LeRobot v3.0 dataset?"
        )
    return files


def load_episodes(
    root: str | Path,
    split: str | None = "train",
    episodes: Sequence[int] | None = None,
) -> EpisodeArrays:
    """Every frame of the selected episodes of a dataset as dense arrays, read once with pyarrow.

    split: "train" or "test" selects episodes by their sidecar record; None takes every episode.
    episodes: dataset episode indices to keep (intersected with the split when both are given).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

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
    tables = []
    for path in _data_files(root):
        schema = pq.read_schema(path)
        missing = [c for c in wanted if c not in schema.names]
        if missing:
            raise DatasetLoadError(f"{path} lacks columns {missing}: not a toolkit dataset (see docs/architecture.md)")
        timing_cols = [c for c in schema.names if c.startswith(TIMING_PREFIX)]
        tables.append(pq.read_table(path, columns=wanted + timing_cols))
    table = pa.concat_tables(tables, promote_options="default") if len(tables) > 1 else tables[0]

    ep = table.column("episode_index").to_numpy().astype(np.int64)
    frame = table.column("frame_index").to_numpy().astype(np.int64)
    order = np.lexsort((frame, ep))
    ep = ep[order]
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

    rows = order[np.isin(ep, keep)]
    ep_kept = table.column("episode_index").to_numpy().astype(np.int64)[rows]
    uniq, starts, lengths = np.unique(ep_kept, return_index=True, return_counts=True)

    def column(name: str) -> NDArray[np.float32]:
        arr = _fixed_list_to_array(table.column(name), name, root)
        return np.ascontiguousarray(arr[rows], dtype=np.float32)

    state, tactile, action = column(STATE_KEY), column(TACTILE_KEY), column(ACTION_KEY)
    if not (state.shape[0] == tactile.shape[0] == action.shape[0]):
        raise DatasetLoadError(f"{root}: state, tactile and action have different frame counts")
    timing: dict[str, NDArray[np.int64]] = {}
    for name in table.column_names:
        if name.startswith(TIMING_PREFIX):
            timing[name] = _fixed_list_to_array(table.column(name), name, root).reshape(-1)[rows].astype(np.int64)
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
