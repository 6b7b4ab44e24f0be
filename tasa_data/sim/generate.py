"""The fast batch generator: simulated episodes straight to arrays (and datasets), no wire, no real-time pacing.

Same world as the simulated rig (`World`), stepped as fast as numpy allows with many episodes batched
together. `generate_episode(...)` gives one episode's frames (the dataset contract's keys) and its
ground truth; `generate_batch(...)` many at once; `write_dataset(...)` writes them through the toolkit's
`DatasetWriter` with sidecar records (`tasa-sim generate`). An episode depends only on its seed, never on
the batch it was generated in.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tasa_data.datasets.tasks import get_task
from tasa_data.hand import DEFAULT_PROFILE, HandProfile
from tasa_data.sim.episode_recorder import EpisodeRecorder
from tasa_data.sim.operator import Operator
from tasa_data.sim.presets import SimPreset, get_preset
from tasa_data.sim.world import World

log = logging.getLogger(__name__)

CommandFn = Callable[[World, float], np.ndarray]


def _self_touch_driver(world: World, duration_s: float) -> CommandFn:
    """The simulated operator's planned self-touch trajectories for every episode, as a command function."""
    ops = [Operator(world.profile, world.preset, rng) for rng in world.rngs["operator"]]
    traj = np.stack([op.plan(duration_s) for op in ops])  # (B, K, n)
    world.reset(traj[:, 0])
    rate = world.preset.command_hz

    def command(_world: World, t: float) -> np.ndarray:
        return traj[:, min(int(t * rate + 1e-9), traj.shape[1] - 1)]

    return command


def simulate(world: World, command: CommandFn, steps: int, fps: float) -> EpisodeRecorder:
    """Run `steps` dataset ticks of the world with targets from `command(world, t)` updated at command_hz."""
    p = world.preset
    per_tick = max(1, round(1.0 / (fps * p.dt_s)))
    per_cmd = max(1, round(1.0 / (p.command_hz * p.dt_s)))
    rec = EpisodeRecorder(world, fps)
    n = 0
    for _ in range(steps):
        rec.tick()
        for _ in range(per_tick):
            if n % per_cmd == 0:
                world.q_cmd = world.profile.clip_to_limits(command(world, world.t))
            world.step()
            n += 1
    return rec


@dataclass
class GeneratedEpisode:
    """One generated episode: frames (contract keys, (T, ...)), ground truth, its condition, seed and outcome."""

    frames: dict[str, np.ndarray]
    ground_truth: dict[str, np.ndarray]
    condition: dict
    seed: int
    success: bool | None = None
    extra: dict = field(default_factory=dict)


def generate_batch(
    task: str,
    seeds: Sequence[int],
    conditions: Sequence[dict | None] | None = None,
    preset: str | SimPreset = "default",
    profile: HandProfile = DEFAULT_PROFILE,
    steps: int | None = None,
    fps: float = 10.0,
) -> list[GeneratedEpisode]:
    """Generate len(seeds) episodes of `task` together (one condition per episode for object tasks)."""
    spec = get_task(task)
    preset = get_preset(preset)
    B = len(seeds)
    conds = [spec.validate(c) for c in (conditions if conditions is not None else [None] * B)]
    steps = spec.episode_steps if steps is None else steps
    duration = steps / fps
    world = World(B, profile, preset, seeds=list(seeds), task=task, conditions=conds)
    if world.objects is None:
        command = _self_touch_driver(world, duration)
    else:
        from tasa_data.sim.objects import ScriptedDemo

        world.reset()
        command = ScriptedDemo(world, duration).command
    rec = simulate(world, command, steps, fps)
    frames, gt = rec.finish()
    succ = world.success()
    out = []
    for i in range(B):
        out.append(
            GeneratedEpisode(
                {k: v[i] for k, v in frames.items()},
                {k: v[i] for k, v in gt.items()},
                conds[i],
                int(seeds[i]),
                None if succ is None else bool(succ[i]),
            )
        )
    return out


def generate_episode(
    task: str = "self_touch",
    condition: dict | None = None,
    seed: int = 0,
    preset: str | SimPreset = "default",
    profile: HandProfile = DEFAULT_PROFILE,
    steps: int | None = None,
    fps: float = 10.0,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """One episode: (frames, ground_truth). Ground truth holds per-frame `contact`, `external_contact` (T, tips),
    noiseless `self_force` / `external_force` (T, n_tactile, counts like observation.tactile), `self_force_n`
    (T, tips, N), the raw tactile `baseline` (n_tactile,) and, for object tasks, `success` (bool scalar)."""
    ep = generate_batch(task, [seed], [condition], preset, profile, steps, fps)[0]
    gt = dict(ep.ground_truth)
    if ep.success is not None:
        gt["success"] = np.array(ep.success)
    return ep.frames, gt


def episode_plan(task: str, n_episodes: int, seed: int, condition: dict | None = None) -> list[tuple[dict, int]]:
    """(condition, seed) per episode: a fixed condition, or the task's conditions in turn."""
    spec = get_task(task)
    if condition:
        conds = [spec.validate(condition)]
    else:
        conds = list(spec.conditions()) or [{}]
    return [(conds[i % len(conds)], seed + i) for i in range(n_episodes)]


def write_dataset(
    root: str | Path,
    task: str,
    n_episodes: int,
    steps: int | None = None,
    fps: int = 10,
    seed: int = 0,
    preset: str | SimPreset = "default",
    profile: HandProfile = DEFAULT_PROFILE,
    condition: dict | None = None,
    batch_size: int = 50,
    ground_truth: bool = True,
) -> dict[str, float]:
    """Generate and write a dataset through DatasetWriter; returns timings {generate_s, write_s, episodes}."""
    from tasa_data.datasets.sidecar import EpisodeRecord
    from tasa_data.datasets.writer import DatasetWriter

    spec = get_task(task)
    preset = get_preset(preset)
    plan = episode_plan(task, n_episodes, seed, condition)
    writer = DatasetWriter(root, task, fps=fps, profile=profile, rig="sim")
    writer.open()
    gen_s = write_s = 0.0
    try:
        first = writer.num_episodes
        for start in range(0, len(plan), batch_size):
            chunk = plan[start : start + batch_size]
            t0 = time.perf_counter()
            eps = generate_batch(task, [s for _, s in chunk], [c for c, _ in chunk], preset, profile, steps, fps)
            t1 = time.perf_counter()
            gen_s += t1 - t0
            for j, ep in enumerate(eps):
                index = first + start + j
                frames: dict[str, Any] = {**ep.frames, "task": spec.task_string(ep.condition)}
                outcome = "unlabelled" if ep.success is None else ("success" if ep.success else "failure")
                record = EpisodeRecord(
                    episode_index=index,
                    task=task,
                    condition=ep.condition,
                    split=spec.split(ep.condition, index),
                    outcome=outcome,
                    rig="sim",
                    length=int(frames["action"].shape[0]),
                    baseline=[float(v) for v in ep.ground_truth["baseline"]],
                    extra={"preset": preset.name, "seed": ep.seed},
                )
                gt = {k: v for k, v in ep.ground_truth.items() if k != "baseline"} if ground_truth else None
                writer.write_episode(frames, record, ground_truth=gt)
            write_s += time.perf_counter() - t1
            log.info("wrote %d/%d episodes to %s", min(start + batch_size, len(plan)), len(plan), root)
    finally:
        writer.close()
    return {"generate_s": gen_s, "write_s": write_s, "episodes": float(len(plan))}
