"""Episode contents as the harness compares them: the recorded arrays, hashed the same way on both sides."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from tasa_data.hand import TIMING_STREAMS, timing_key

RECORDED_KEYS: tuple[str, ...] = (
    "observation.state",
    "observation.tactile",
    "action",
    *(timing_key(s) for s in TIMING_STREAMS),
)


def frames_digest(frames: Mapping[str, np.ndarray]) -> tuple[str, int]:
    """(sha256, frames) of an episode's recorded arrays, each as (T, -1) in its contract dtype."""
    h = hashlib.sha256()
    length = 0
    for key in RECORDED_KEYS:
        a = np.asarray(frames[key])
        a = a.astype(np.int64 if key.startswith("timing.") else np.float32).reshape(len(a), -1)
        length = len(a)
        h.update(key.encode() + np.ascontiguousarray(a).tobytes())
    return h.hexdigest(), length


def read_episode(root: Path, episode_index: int) -> dict[str, np.ndarray] | None:
    """An episode's recorded arrays straight from the dataset's parquet files (None when absent)."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    parts = []
    for f in sorted(Path(root, "data").glob("*/*.parquet")):
        if f.name.startswith("."):
            continue
        t = pq.read_table(f, columns=["episode_index", "frame_index", *RECORDED_KEYS])
        t = t.filter(pc.equal(t.column("episode_index"), episode_index))
        if t.num_rows:
            parts.append(t)
    if not parts:
        return None
    t = pa.concat_tables(parts).sort_by("frame_index")
    out = {}
    for key in RECORDED_KEYS:
        col = t.column(key).to_numpy(zero_copy_only=False)
        out[key] = np.stack([np.asarray(v) for v in col]) if col.dtype == object else np.asarray(col)
    return out
