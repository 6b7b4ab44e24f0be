"""Small generated toolkit datasets for the dataset-tool tests, written with stock lerobot + the sidecar.

Each episode's frames carry a marker so tests can tell episodes apart after renumbering:
observation.state[:, 0] == 100 * source_id + frame_index (source_id given per episode).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tasa_data.datasets import sidecar
from tasa_data.datasets.tasks import get_task
from tasa_data.hand import DEFAULT_PROFILE, TIMING_STREAMS, HandProfile, timing_key


@dataclass
class Spec:
    """One generated episode: its condition, sidecar labels and a source id (the frame marker)."""

    condition: dict[str, Any] = field(default_factory=dict)
    source_id: int = 0
    outcome: str = "unlabelled"
    split: str | None = None  # None: the catalogue's split
    rig: str = "sim"
    recorded_at: str = "2025-06-01T10:00:00+00:00"
    length: int = 20


def episode_arrays(
    spec: Spec, profile: HandProfile = DEFAULT_PROFILE, fps: int = 10, t0_ns: int = 10**12, jitter_ns: int = 0
):
    """Deterministic frames for one episode (the tests recompute them to compare)."""
    rng = np.random.default_rng(spec.source_id)
    T = spec.length
    state = rng.normal(size=(T, profile.n_joints)).astype(np.float32)
    state[:, 0] = 100 * spec.source_id + np.arange(T)
    period = 10**9 // fps
    tick = t0_ns + np.arange(T, dtype=np.int64) * period
    if jitter_ns:
        tick = tick + rng.integers(-jitter_ns, jitter_ns + 1, size=T)
    arrays = {
        "observation.state": state,
        "observation.tactile": rng.normal(scale=50.0, size=(T, profile.n_tactile)).astype(np.float32),
        "action": (state + 0.01).astype(np.float32),
    }
    for stream in TIMING_STREAMS:
        offset = 0 if stream == "tick" else -(1 + TIMING_STREAMS.index(stream)) * 1_000_000
        arrays[timing_key(stream)] = (tick + offset).reshape(T, 1).astype(np.int64)
    return arrays


def _record(task: str, i: int, spec: Spec, profile: HandProfile = DEFAULT_PROFILE) -> sidecar.EpisodeRecord:
    cat = get_task(task)
    return sidecar.EpisodeRecord(
        episode_index=i,
        task=task,
        condition=cat.validate(spec.condition),
        split=spec.split or cat.split(spec.condition, i),
        outcome=spec.outcome,
        rig=spec.rig,
        length=spec.length,
        recorded_at=spec.recorded_at,
        sync={"ticks": spec.length},
        baseline=[float(spec.source_id)] * profile.n_tactile,  # one raw value per taxel axis, as recorded
        extra={"source_id": spec.source_id},
    )


def make_dataset(
    root: Path,
    task: str,
    specs: list[Spec],
    fps: int = 10,
    profile: HandProfile = DEFAULT_PROFILE,
    jitter_ns: int = 0,
    layout: str = "writer",
    ground_truth: bool = False,
) -> dict[int, dict[str, np.ndarray]]:
    """Write a dataset at `root`; returns episode index -> the arrays written.

    layout "writer": through the recorder's DatasetWriter (one data file per episode, as recorded at the rig);
    "lerobot": stock LeRobotDataset.create + add_frame + save_episode + finalize (one data file).
    """
    cat = get_task(task)
    written = {i: episode_arrays(spec, profile, fps, jitter_ns=jitter_ns) for i, spec in enumerate(specs)}
    records = [_record(task, i, spec, profile) for i, spec in enumerate(specs)]
    if layout == "writer":
        from tasa_data.datasets.writer import DatasetWriter

        with DatasetWriter(root, task, fps=fps, profile=profile, rig="sim") as w:
            for i, spec in enumerate(specs):
                gt = {"contact": (written[i]["observation.state"][:, 0] % 2).astype(np.int8)} if ground_truth else None
                w.write_episode(
                    {**written[i], "task": cat.task_string(spec.condition)}, _record(task, i, spec, profile), gt
                )
        sidecar.write_episodes(root, records)  # the writer sets split and rig itself: put the specs' labels back
        return written
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(f"test/{root.name}", fps, features=profile.feature_spec(), root=root, use_videos=False)
    for i, spec in enumerate(specs):
        task_string = cat.task_string(spec.condition)
        for t in range(spec.length):
            frame = {k: v[t] for k, v in written[i].items()}
            frame["task"] = task_string
            ds.add_frame(frame)
        ds.save_episode()
        sidecar.append_episode(root, records[i])
    ds.finalize()
    sidecar.write_dataset_info(root, {"task": task, "fps": fps, "profile": profile.to_dict(), "rig": "sim"})
    return written


def load_stock(root: Path):
    """The dataset opened with stock LeRobotDataset (what the Done-means asks each result to pass)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("test/check", root=root)


def markers(root: Path) -> list[int]:
    """Each episode's source id, read from its frames through stock LeRobotDataset."""
    ds = load_stock(root)
    out = []
    for e in range(ds.meta.total_episodes):
        first = int(ds.meta.episodes[e]["dataset_from_index"])
        out.append(round(float(ds[first]["observation.state"][0])) // 100)
    return out
