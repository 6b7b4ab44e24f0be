"""A policy rolled out in the simulated MuJoCo world at the dataset rate (no wire), recorded like a dataset episode.

`rollout` drives episode 0 of a world with a one-trial policy; `rollout_batch` drives every episode of a
`World(B, ...)` with a batched policy, one call per tick for all B trials. Each episode is its own MuJoCo
model and data, so a trial depends only on its seed (and on the policy's outputs for it), never on its
batch neighbours.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from tasa_data.sim.episode_recorder import EpisodeRecorder
from tasa_data.sim.world import World


@dataclass
class Rollout:
    """A policy rolled out in the world at the dataset rate (arrays (T, ...) for one episode of the batch)."""

    frames: dict[str, np.ndarray]
    ground_truth: dict[str, np.ndarray]
    success: bool | None


PolicyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
# (q (B, n_joints), tactile (B, n_tactile)) -> q_cmd (B, n_joints): one row per episode of the world.
BatchPolicyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _drive(
    world: World, policy_fn: BatchPolicyFn, steps: int, fps: float, reset: bool
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray | None]:
    """The shared loop: frames and ground truth (B, T, ...) and the success predicate (B,) or None."""
    if reset:
        world.reset()
    rec = EpisodeRecorder(world, fps)
    per_tick = max(1, round(1.0 / (fps * world.preset.dt_s)))
    shape = (world.batch, world.profile.n_joints)
    for _ in range(steps):
        obs = rec.tick()  # records the target in force at the tick (the previous policy output)
        q_cmd = np.asarray(policy_fn(obs.q, rec.last_tactile), dtype=np.float64)
        if q_cmd.shape != shape:
            raise ValueError(f"the policy returned commands of shape {q_cmd.shape}; expected {shape}")
        world.step(q_cmd, world_steps=per_tick)
    frames, gt = rec.finish()
    return frames, gt, world.success()


def _episode(frames: dict, gt: dict, succ: np.ndarray | None, b: int) -> Rollout:
    return Rollout(
        {k: v[b] for k, v in frames.items()}, {k: v[b] for k, v in gt.items()}, None if succ is None else bool(succ[b])
    )


def rollout(world: World, policy_fn: PolicyFn, steps: int, fps: float = 10.0, reset: bool = True) -> Rollout:
    """Run `policy_fn(q (n_joints,), tactile (n_tactile,)) -> q_cmd (n_joints,)` for `steps` ticks at `fps`.

    Each tick the policy sees the measured joints and the baseline-subtracted tactile vector (the dataset's
    `observation.state` / `observation.tactile`); its output is held as the follower target until the next
    tick. Uses episode 0 of the world's batch (its command goes to every episode). Frames follow the dataset
    contract (timing columns included). reset=True puts the world back at its start (object tasks: gripped
    and settled again); a fresh `World` is already there, so pass reset=False to save that settle.
    """

    def first(q: np.ndarray, tactile: np.ndarray) -> np.ndarray:
        q_cmd = np.asarray(policy_fn(q[0], tactile[0]), dtype=np.float64)
        return np.broadcast_to(q_cmd, q.shape)

    return _episode(*_drive(world, first, steps, fps, reset), 0)


def rollout_batch(
    world: World, policy_fn: BatchPolicyFn, steps: int, fps: float = 10.0, reset: bool = True
) -> list[Rollout]:
    """Run a batched policy on every episode of `world`: one `Rollout` per episode, in batch order.

    `policy_fn(q (B, n_joints), tactile (B, n_tactile)) -> q_cmd (B, n_joints)` is called once per tick with
    row b the observation of episode b, and must answer row b for episode b alone (a recurrent policy keeps
    one state per row). Otherwise as `rollout`.
    """
    frames, gt, succ = _drive(world, policy_fn, steps, fps, reset)
    return [_episode(frames, gt, succ, b) for b in range(world.batch)]
