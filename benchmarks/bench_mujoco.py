"""MuJoCo world: physics step, world step and taxel readout costs, real-time headroom, self-touch episode cost.

Costs are process CPU time (time.process_time), so a figure means one core's work even on a loaded,
shared machine; the episode is also given in wall time.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import mujoco
import numpy as np
from _common import parse_args, report

from tasa_data.datasets.tasks import get_task
from tasa_data.sim.mujoco.model import DEFAULT_PARAMS, MujocoParams
from tasa_data.sim.mujoco.world import MujocoWorld
from tasa_data.sim.operator import Operator, pinch_library, project_to_separation
from tasa_data.sim.presets import DEFAULT_PRESET

DATASET_FPS = 10.0
PRESS_M = 0.02  # pinch depth of the contact benchmark
HEADROOM_GOAL = 3.0  # the simulated rig: real time with 3x headroom on one core
BATCH_GOAL_S = 300.0  # 200 x 400 self-touch episodes in at most 5 minutes
COARSE_STEP_S = 0.0025  # a coarser physics step a batch generator may choose (2 per world step)
COARSE = dataclasses.replace(DEFAULT_PARAMS, timestep_s=COARSE_STEP_S)


def _per_call_us(fn, n: int) -> float:
    t0 = time.process_time()
    for _ in range(n):
        fn()
    return (time.process_time() - t0) / n * 1e6


def _physics_step_us(world: MujocoWorld, n: int) -> float:
    t0 = time.process_time()
    mujoco.mj_step(world.model, world.data, nstep=n)
    return (time.process_time() - t0) / n * 1e6


def _episode(seed: int, duration_s: float, params: MujocoParams = DEFAULT_PARAMS) -> tuple[float, float, float]:
    """One self-touch episode driven by the simulated operator: (CPU s, wall s, share of frames in contact)."""
    world = MujocoWorld(seed=seed, params=params)
    op = Operator(world.profile, world.preset, seed)
    traj = op.plan(duration_s)
    world.reset(traj[0])
    every = round(1.0 / (DATASET_FPS * world.preset.dt_s))
    n_steps = round(duration_s / world.preset.dt_s)
    contact = []
    c0, t0 = time.process_time(), time.perf_counter()
    for k in range(n_steps):
        world.step(op.command(k * world.preset.dt_s))
        if k % every == every - 1:
            contact.append(bool(world.observe().taxels.self_contact.any()))
    return time.process_time() - c0, time.perf_counter() - t0, float(np.mean(contact))


def main() -> None:
    args = parse_args(__doc__)
    n = 500 if args.quick else 3000
    figures: list[tuple[str, float | int | str, str, str]] = []
    dt = DEFAULT_PRESET.dt_s

    # 1. Physics steps (one MuJoCo timestep) and world steps (preset.dt_s) in typical states.
    world = MujocoWorld()
    figures.append(("physics step, free fingers", _physics_step_us(world, n), "us", ""))
    q_touch = pinch_library(world.profile, world.preset)[(0, 1)][0]
    q_cmd, _ = project_to_separation(world.kin, q_touch[None], 0, 1, -PRESS_M)
    world.reset(q_touch)
    world.run(q_cmd[0], 0.5)
    figures.append(("physics step, tip-tip pinch", _physics_step_us(world, n), "us", ""))
    world_step = _per_call_us(lambda: world.step(q_cmd[0]), n // world.hand.substeps)
    figures.append((f"world step ({dt * 1e3:.0f} ms), pinch", world_step, "us", ""))
    observe = _per_call_us(world.observe, n // 5)
    figures.append(("observe (taxels + uSkin counts), pinch", observe, "us", ""))
    for task in ("pencil", "coin", "clip"):
        cond = next(iter(get_task(task).conditions()))
        w = MujocoWorld(task, cond)
        figures.append((f"physics step, {task} held", _physics_step_us(w, n), "us", ""))
        figures.append(
            (f"world step, {task} held (+ task state)", _per_call_us(lambda w=w: w.step(w.q_cmd), n // 5), "us", "")
        )

    # 2. The simulated rig: world steps at 1/dt plus taxels at the sensor rate, per second of simulated time.
    rig_s = world_step * 1e-6 / dt + observe * 1e-6 * DEFAULT_PRESET.tactile_hz
    figures.append(("rig: headroom over real time (one core)", 1.0 / rig_s, "x", f">= {HEADROOM_GOAL:.0f}x"))

    # 3. Self-touch episodes as the batch generator would run them (operator commands, 10 Hz readout).
    spec = get_task("self_touch")
    steps = spec.episode_steps
    episodes = spec.extra["paper_episodes"]
    duration = steps / DATASET_FPS
    runs = 1 if args.quick else 3
    for label, params in (("", DEFAULT_PARAMS), (f", timestep {COARSE_STEP_S * 1e3} ms", COARSE)):
        cpus, walls, shares = zip(*(_episode(seed, duration, params) for seed in range(runs)))
        per_episode = float(np.mean(cpus))
        figures.append((f"self-touch episode ({steps} frames{label}), CPU", per_episode, "s", ""))
        figures.append((f"self-touch episode ({steps} frames{label}), wall", float(np.mean(walls)), "s", ""))
        figures.append((f"self-contact share of frames{label}", float(np.mean(shares)), "", ""))
        figures.append(
            (f"{episodes} x {steps} episodes{label}, one core", per_episode * episodes, "s", f"<= {BATCH_GOAL_S:.0f} s")
        )
    report("mujoco", figures, args.json)


if __name__ == "__main__":
    main()
