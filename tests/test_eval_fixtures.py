"""Helpers (no tests): small toolkit datasets for the evaluation and viz tests, written through DatasetWriter."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tasa_data.datasets import sidecar
from tasa_data.datasets.sidecar import EpisodeRecord
from tasa_data.datasets.tasks import get_task
from tasa_data.datasets.writer import DatasetWriter
from tasa_data.hand import DEFAULT_PROFILE, TIMING_STREAMS, HandProfile, timing_key


def pinch_episode(seed: int, T: int = 40, profile: HandProfile = DEFAULT_PROFILE) -> tuple[dict, dict]:
    """Frames with one pinch (frames T/4 .. 3T/4) pressing every taxel's Fz, and matching ground truth."""
    rng = np.random.default_rng(seed)
    state = (profile.home_pose + rng.normal(scale=0.05, size=(T, profile.n_joints))).astype(np.float32)
    contact = np.zeros(T, bool)
    contact[T // 4 : 3 * T // 4] = True
    force = np.zeros((T, *profile.tactile_shape))
    force[contact, :, :, 2] = 40.0 + 10.0 * np.sin(np.arange(contact.sum()))[:, None, None]
    tactile = force.reshape(T, -1) + rng.normal(scale=0.5, size=(T, profile.n_tactile))
    tick = 10**12 + np.arange(T, dtype=np.int64) * 100_000_000
    frames = {
        "observation.state": state,
        "observation.tactile": tactile.astype(np.float32),
        "action": (state + 0.01).astype(np.float32),
    }
    for s in TIMING_STREAMS:
        frames[timing_key(s)] = (tick - (0 if s == "tick" else 2_000_000)).reshape(T, 1)
    gt = {"contact": contact, "self_force": force.reshape(T, -1).astype(np.float32)}
    return frames, gt


def write_dataset(
    root: Path, task: str = "self_touch", n: int = 3, T: int = 40, conditions=None, test_episodes=()
) -> Path:
    """A dataset of `n` pinch episodes (with ground truth); conditions cycle through the given list."""
    cat = get_task(task)
    with DatasetWriter(root, task, fps=10, rig="sim") as w:
        for i in range(n):
            frames, gt = pinch_episode(i, T)
            cond = conditions[i % len(conditions)] if conditions else {}
            frames["task"] = cat.task_string(cond)
            rec = EpisodeRecord(
                episode_index=i,
                task=task,
                condition=cat.validate(cond),
            )
            w.write_episode(frames, rec, ground_truth=gt)
    if test_episodes:
        # The writer takes splits from the catalogue (self-touch: every 10th episode); relabel for small sets.
        recs = sidecar.read_episodes(root)
        for r in recs:
            r.split = "test" if r.episode_index in test_episodes else "train"
        sidecar.write_episodes(root, recs)
    return root
