"""The fast batch generator: simulated episodes straight to arrays (and datasets), no wire, no real-time pacing.

The same MuJoCo world as the simulated rig and the rollouts (`tasa_data.sim.world.World`), in position
mode (MuJoCo's position servos stand in for the hand's host PD loop) with the generator's physics step
(`GENERATOR_PARAMS`, 2.5 ms: two per 5 ms world step). `generate_episode(...)` gives one episode's frames
(the dataset contract's keys) and its ground truth; `generate_batch(...)` many at once; `write_dataset(...)`
writes them through the toolkit's `DatasetWriter` with sidecar records (`tasa-sim generate`), optionally
simulating on several processes (`workers`). An episode depends only on its seed, never on the batch or
the worker it was generated in.

Who drives the world: self-touch episodes have the simulated operator (a person at the leader, `Operator`);
object tasks have the expert (`tasa_data.sim.expert.Expert`), which acts on the world's state. Object-task
demonstrations inject DART noise: the executed target is the expert's command plus `DartNoise`, the
recorded `action` is the expert's clean command, and the executed target is kept as ground truth
`executed_action`. `dart=False` records the expert without noise (then both are the same).
"""

from __future__ import annotations

import dataclasses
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

GENERATOR_TIMESTEP_S = 0.0025  # the generator's MuJoCo step; the rig and the rollouts keep MujocoParams' 1 ms

# (executed targets (B, n), recorded labels (B, n) or None: the executed ones) from (world, t)
CommandFn = Callable[[World, float], tuple[np.ndarray, np.ndarray | None]]


def generator_params():
    """MujocoParams of the batch generator (the default model with the generator's physics step)."""
    from tasa_data.sim.mujoco.model import DEFAULT_PARAMS

    return dataclasses.replace(DEFAULT_PARAMS, timestep_s=GENERATOR_TIMESTEP_S)


def self_touch_driver(world: World, duration_s: float) -> CommandFn:
    """The simulated operator's planned self-touch trajectories for every episode, as a command function."""
    ops = [Operator(world.profile, world.preset, rng) for rng in world.rngs["operator"]]
    traj = np.stack([op.plan(duration_s) for op in ops])  # (B, K, n)
    world.reset(traj[:, 0])
    rate = world.preset.command_hz

    def command(_world: World, t: float) -> tuple[np.ndarray, np.ndarray | None]:
        return traj[:, min(int(t * rate + 1e-9), traj.shape[1] - 1)], None

    return command


def expert_driver(world: World, dart: bool = True) -> CommandFn:
    """The expert of an object task for every episode, with DART noise on the executed target (dart=True)."""
    from tasa_data.sim.expert import DartNoise, Expert

    p = world.preset
    experts = [Expert(w) for w in world.worlds]
    sigma = p.dart_sigma_rad if dart else 0.0
    noise = [DartNoise(r, world.profile.n_joints, sigma, p.dart_tau_s, 1.0 / p.command_hz) for r in world.rngs["dart"]]

    def command(_world: World, t: float) -> tuple[np.ndarray, np.ndarray | None]:
        clean = np.stack([e.command() for e in experts])
        executed = world.profile.clip_to_limits(clean + np.stack([n.sample() for n in noise]))
        return executed, clean

    return command


def simulate(world: World, command: CommandFn, steps: int, fps: float, labelled: bool = False) -> EpisodeRecorder:
    """Run `steps` dataset ticks of the world with targets from `command(world, t)` updated at command_hz.

    The recorded action at a tick is the label in force then (the executed target unless the command
    function gives a separate label, as DART demonstrations do: `labelled=True`; before the first command
    the label is the target in force).
    """
    p = world.preset
    per_tick = max(1, round(1.0 / (fps * p.dt_s)))
    per_cmd = max(1, round(1.0 / (p.command_hz * p.dt_s)))
    rec = EpisodeRecorder(world, fps)
    executed: np.ndarray = world.q_cmd
    label: np.ndarray | None = world.q_cmd if labelled else None
    n = 0
    for _ in range(steps):
        rec.tick(label)
        k = 0
        while k < per_tick:
            if n % per_cmd == 0:
                executed, label = command(world, world.t)
                executed = world.profile.clip_to_limits(executed)
            run = min(per_cmd - n % per_cmd, per_tick - k)  # world steps until the next command or tick
            world.step(executed if n % per_cmd == 0 else None, world_steps=run)
            k += run
            n += run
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
    dart: bool = True,
) -> list[GeneratedEpisode]:
    """Generate len(seeds) episodes of `task` together (one condition per episode for object tasks).

    Object tasks: the expert demonstrates with DART noise (dart=False: without)."""
    spec = get_task(task)
    preset = get_preset(preset)
    B = len(seeds)
    conds = [spec.validate(c) for c in (conditions if conditions is not None else [None] * B)]
    steps = spec.episode_steps if steps is None else steps
    duration = steps / fps
    world = World(B, profile, preset, seeds=list(seeds), task=task, conditions=conds, params=generator_params())
    if not world.has_objects:
        command = self_touch_driver(world, duration)
    else:
        command = expert_driver(world, dart=dart)  # the worlds are gripped and settled at construction
    rec = simulate(world, command, steps, fps, labelled=world.has_objects)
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
                {"dart_sigma_rad": preset.dart_sigma_rad if dart else 0.0} if world.has_objects else {},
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
    dart: bool = True,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """One episode: (frames, ground_truth). Ground truth holds per-frame `contact`, `external_contact` (T, tips),
    noiseless `self_force` / `external_force` (T, n_tactile, counts like observation.tactile), `self_force_n`
    (T, tips, N), the raw tactile `baseline` (n_tactile,) and, for object tasks, `success` (bool scalar) and
    `executed_action` (T, n_joints: the target in force, the expert's command plus the DART noise)."""
    ep = generate_batch(task, [seed], [condition], preset, profile, steps, fps, dart)[0]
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
    workers: int = 1,
    dart: bool = True,
) -> dict[str, float]:
    """Generate and write a dataset through DatasetWriter; returns timings {generate_s, write_s, episodes}.

    Each simulated batch is written with `DatasetWriter.write_episodes`: one group commit per batch (one data
    file and one episodes-metadata file for its episodes), so writing costs little next to simulating.

    workers > 1 simulates chunks of `batch_size` episodes on that many processes (the writer stays in this
    one, in episode order); generate_s is then the wall time spent waiting for simulated chunks."""
    from tasa_data.datasets.sidecar import EpisodeRecord
    from tasa_data.datasets.writer import DatasetWriter

    spec = get_task(task)
    preset = get_preset(preset)
    plan = episode_plan(task, n_episodes, seed, condition)
    writer = DatasetWriter(root, task, fps=fps, profile=profile, rig="sim")
    writer.open()
    gen_s = write_s = 0.0
    starts = list(range(0, len(plan), batch_size))
    jobs = [
        (task, [s for _, s in plan[a : a + batch_size]], [c for c, _ in plan[a : a + batch_size]], preset, profile,
         steps, fps, dart)
        for a in starts
    ]  # fmt: skip
    pool = None
    if workers > 1 and len(jobs) > 1:
        from tasa_data.workers import spawn_pool

        pool = spawn_pool(min(workers, len(jobs)))
        futures = [pool.submit(generate_batch, *job) for job in jobs]
    try:
        first = writer.num_episodes
        for k, start in enumerate(starts):
            t0 = time.perf_counter()
            eps = futures[k].result() if pool is not None else generate_batch(*jobs[k])
            t1 = time.perf_counter()
            gen_s += t1 - t0
            batch = []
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
                    extra={"preset": preset.name, "seed": ep.seed, **ep.extra},
                )
                gt = {k: v for k, v in ep.ground_truth.items() if k != "baseline"} if ground_truth else None
                batch.append((frames, record, gt))
            writer.write_episodes(batch)  # the batch as one group commit (or a few, for big episodes)
            write_s += time.perf_counter() - t1
            log.info("wrote %d/%d episodes to %s", min(start + batch_size, len(plan)), len(plan), root)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
        writer.close()
    return {"generate_s": gen_s, "write_s": write_s, "episodes": float(len(plan))}
