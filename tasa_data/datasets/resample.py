"""Resampling a recording to a lower rate (the lab's 20 Hz recordings to the toolkit's 10 Hz), from its timestamps.

Method: zero-order hold on the recorded tick times, no interpolation. For each output tick
t_k = t_0 + k / fps (t_0: the episode's first recorded tick, `timing.tick_ns`), the output frame is the
latest source frame recorded at or before t_k (+ a tolerance of a quarter of the source period, or of the
output period if shorter, so that a frame stamped a few ms late for its tick is not replaced by its
predecessor). Every column of that frame is copied as it is: joints, tactile, action and the per-stream
sample times; only `timing.tick_ns` becomes t_k, so sample ages stay honest.

Why not interpolate: the toolkit's 10 Hz recorder is itself a zero-order-hold sampler (each tick takes the
latest sample of every stream), so this reproduces what a 10 Hz recording would have held. Interpolation
would invent tactile values that were never measured (a contact onset smeared over two frames) and break
the pairing of q_t, T_t and the action measured together. No low-pass filter is applied before dropping
frames, as the live recorder applies none either. Upsampling is refused: it could only repeat frames.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tasa_data.datasets import sidecar
from tasa_data.datasets.atomic import (
    DatasetEditError,
    Verification,
    checked_records,
    create_dataset,
    dataset_profile,
    dataset_task,
    read_info,
    recover,
)
from tasa_data.datasets.export import EpisodeFrames, contract_features, dataset_info_for, read_frames, write_dataset
from tasa_data.hand import timing_key

log = logging.getLogger(__name__)

TICK_KEY = timing_key("tick")
TOLERANCE_OF_SOURCE_PERIOD = 0.25


@dataclass
class Picked:
    """Which source frame each output tick holds, and how old the held frame is at the tick."""

    ticks_ns: NDArray[np.int64]  # (K,) output tick times
    source_rows: NDArray[np.intp]  # (K,) source frame per output tick
    repeats: int  # output ticks that hold the same source frame as the tick before (a gap in the source)
    max_hold_ms: float  # largest t_k - source tick


def pick_frames(tick_ns: NDArray[np.integer[Any]], fps: int, tolerance_ns: int | None = None) -> Picked:
    """Zero-order hold: for each output tick, the latest source frame at or before it (see module docstring)."""
    tick_ns = np.asarray(tick_ns, dtype=np.int64).reshape(-1)
    if len(tick_ns) == 0:
        raise DatasetEditError("an episode without frames cannot be resampled")
    if np.any(np.diff(tick_ns) <= 0):
        bad = int(np.flatnonzero(np.diff(tick_ns) <= 0)[0]) + 1
        raise DatasetEditError(f"timing.tick_ns goes backwards or repeats at frame {bad}: check the recording's clock")
    if tolerance_ns is None:
        period = float(np.median(np.diff(tick_ns))) if len(tick_ns) > 1 else 0.0
        tolerance_ns = int(TOLERANCE_OF_SOURCE_PERIOD * min(period, 1e9 / fps))
    step = 10**9 // fps if 10**9 % fps == 0 else None
    count = int((tick_ns[-1] + tolerance_ns - tick_ns[0]) * fps // 10**9) + 1
    k = np.arange(count, dtype=np.int64)
    ticks = tick_ns[0] + (k * step if step else (k * 10**9) // fps)
    rows = np.searchsorted(tick_ns, ticks + tolerance_ns, side="right") - 1
    rows = np.clip(rows, 0, len(tick_ns) - 1)
    repeats = int(np.sum(rows[1:] == rows[:-1]))
    max_hold = float(np.max(ticks - tick_ns[rows])) / 1e6
    return Picked(ticks, rows, repeats, max_hold)


def resample_episode(frames: EpisodeFrames, fps: int, source_fps: int) -> tuple[EpisodeFrames, Picked]:
    """One episode at `fps` by zero-order hold on its tick times (frame_index / fps when it has none)."""
    if TICK_KEY in frames.arrays:
        ticks = frames.arrays[TICK_KEY][:, 0]
    else:
        ticks = (np.arange(frames.length, dtype=np.int64) * 10**9) // source_fps
    picked = pick_frames(ticks, fps)
    arrays = {k: np.ascontiguousarray(v[picked.source_rows]) for k, v in frames.arrays.items()}
    if TICK_KEY in arrays:
        arrays[TICK_KEY] = picked.ticks_ns.reshape(-1, 1).astype(arrays[TICK_KEY].dtype)
    return EpisodeFrames(frames.episode_index, frames.task, arrays), picked


def resample(
    root: str | Path,
    output_root: str | Path,
    fps: int = 10,
    dry_run: bool = False,
    report: Callable[[str], None] = print,
) -> Verification:
    """A new dataset at `output_root`: the dataset at `root` resampled to `fps` (lower than its own)."""
    root, output_root = Path(root), Path(output_root)
    recover(root)
    info = read_info(root)
    source_fps = int(info["fps"])
    if fps <= 0:
        raise DatasetEditError(f"--fps={fps} must be positive")
    if fps >= source_fps:
        raise DatasetEditError(
            f"{root} is recorded at {source_fps} fps; resample only lowers the rate (asked for {fps} fps)"
        )
    features = contract_features(info)
    records = checked_records(root, int(info["total_episodes"]))
    by_index = {r.episode_index: r for r in records}
    task = dataset_task(root, records)
    if task is None:
        raise DatasetEditError(f"{root}: its task is unknown (no sidecar): resample works on toolkit datasets")
    source = read_frames(root)
    if TICK_KEY not in features:
        report(f"note: {root} has no {TICK_KEY}; using frame_index / {source_fps} as the sample times")
    plans = [resample_episode(e, fps, source_fps) for e in source]
    frames = sum(p[0].length for p in plans)
    report(
        f"resample {root} ({len(source)} episodes, {sum(e.length for e in source)} frames at {source_fps} fps) "
        f"to {fps} fps by zero-order hold on {TICK_KEY}: {frames} frames -> {output_root}"
        + (" (dry run: nothing written)" if dry_run else "")
    )
    for (_, picked), e in zip(plans, source):
        if picked.repeats:
            report(
                f"  episode {e.episode_index}: {picked.repeats} ticks repeat the previous frame "
                f"(gaps in the recording; longest hold {picked.max_hold_ms:.1f} ms)"
            )
    expect = Verification(episodes=len(plans), frames=frames, records=len(plans))
    if dry_run:
        return expect

    def episodes() -> Iterator[tuple[EpisodeFrames, sidecar.EpisodeRecord]]:
        for (out, picked), e in zip(plans, source):
            old = by_index.get(e.episode_index)
            if old is None:
                record = sidecar.EpisodeRecord(episode_index=e.episode_index, task=task, rig="import")
            else:
                record = dataclasses.replace(old)
            record.extra = {
                **record.extra,
                "resampled": {
                    "from_fps": source_fps,
                    "from_length": e.length,
                    "method": "zero-order hold",
                    "repeated_ticks": picked.repeats,
                },
            }
            out.ground_truth = _resampled_ground_truth(root, e, picked)
            yield out, record

    def build(staging: Path) -> Verification:
        write_dataset(staging, task, fps, dataset_profile(root), episodes(), dataset_info_for(root, fps=fps))
        return expect

    create_dataset(output_root, "resample", build, {"source": str(root.resolve()), "from_fps": source_fps})
    report(f"wrote {output_root}: {len(plans)} episodes, {frames} frames at {fps} fps")
    return expect


def _resampled_ground_truth(root: Path, source: EpisodeFrames, picked: Picked) -> dict[str, NDArray[Any]]:
    """The simulated rig's per-frame ground truth picked at the same rows as the frames (other arrays as is)."""
    gt = sidecar.load_ground_truth(root, source.episode_index)
    return {k: v[picked.source_rows] if v.ndim and len(v) == source.length else v for k, v in gt.items()}
