"""A policy rolled out in the simulated MuJoCo world at the dataset rate (no wire), recorded like a dataset episode."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tasa_data.sim.episode_recorder import EpisodeRecorder
from tasa_data.sim.world import World


@dataclass
class Rollout:
    """A policy rolled out in the world at the dataset rate (arrays (T, ...) for episode 0 of the batch)."""

    frames: dict[str, np.ndarray]
    ground_truth: dict[str, np.ndarray]
    success: bool | None


PolicyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def rollout(world: World, policy_fn: PolicyFn, steps: int, fps: float = 10.0, reset: bool = True) -> Rollout:
    """Run `policy_fn(q (n_joints,), tactile (n_tactile,)) -> q_cmd (n_joints,)` for `steps` ticks at `fps`.

    Each tick the policy sees the measured joints and the baseline-subtracted tactile vector (the dataset's
    `observation.state` / `observation.tactile`); its output is held as the follower target until the next
    tick. Uses episode 0 of the world's batch. Frames follow the dataset contract (timing columns included).
    reset=True puts the world back at its start (object tasks: gripped and settled again); a fresh `World`
    is already there, so pass reset=False to save that settle.
    """
    if reset:
        world.reset()
    rec = EpisodeRecorder(world, fps)
    per_tick = max(1, round(1.0 / (fps * world.preset.dt_s)))
    for _ in range(steps):
        obs = rec.tick()  # records the target in force at the tick (the previous policy output)
        q_cmd = np.asarray(policy_fn(obs.q[0], rec.last_tactile[0]), dtype=np.float64)
        world.step(np.broadcast_to(q_cmd, world.q.shape), world_steps=per_tick)
    frames, gt = rec.finish()
    succ = world.success()
    return Rollout(
        {k: v[0] for k, v in frames.items()}, {k: v[0] for k, v in gt.items()}, None if succ is None else bool(succ[0])
    )
