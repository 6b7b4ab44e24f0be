"""`tasa-sim`: the simulated rig's command line: batch-generate datasets, or preview what the world produces.

tasa-sim generate --root=data/sim_self_touch --task=self_touch --episodes=200
tasa-sim generate --root=data/sim_pencil --task=pencil --episodes=250     # every condition in turn
tasa-sim generate --root=data/p07 --task=pencil --condition.diameter=0.7 --condition.angle=-20 --episodes=10
tasa-sim preview --task=coin --episodes=9                                  # success / contact figures only
tasa-sim view --task=pencil --condition.diameter=0.7 --condition.angle=-20     # MuJoCo's viewer (needs a display)
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from tasa_data.cli import CliError, Subcommand, run_subcommands
from tasa_data.datasets.tasks import UnknownConditionError, get_task
from tasa_data.hand import get_profile

log = logging.getLogger(__name__)


@dataclass
class GenerateConfig:
    # Dataset folder (created, or resumed: new episodes are appended).
    root: str = ""
    # Task of the catalogue: self_touch, pencil, coin, clip.
    task: str = "self_touch"
    # Episodes to generate (object tasks cycle through their conditions unless --condition is given).
    episodes: int = 200
    # Steps per episode; 0 uses the task's default (self-touch 400, object tasks 200).
    steps: int = 0
    # Dataset rate (Hz).
    fps: int = 10
    # Seed of the first episode; episode i uses seed + i.
    seed: int = 0
    # Simulator preset: default, hard or varied_grip (docs/simulation.md, "Presets and parameters").
    preset: str = "default"
    # Hand profile name: default (index + thumb) or four_finger.
    profile: str = "default"
    # A fixed condition, e.g. --condition.diameter=0.7 --condition.angle=-20 (empty: all conditions in turn).
    condition: dict = field(default_factory=dict)
    # Episodes simulated together per chunk (one chunk per worker at a time).
    batch_size: int = 25
    # Processes simulating chunks side by side (the writer stays in this one); 1 simulates here.
    workers: int = 1
    # Object tasks: DART noise on the executed command (the expert's clean command is the action).
    dart: bool = True
    # Also store the simulator's ground truth per episode (contact flags, noiseless forces).
    ground_truth: bool = True
    log_level: str = "INFO"


@dataclass
class PreviewConfig:
    # Task of the catalogue: self_touch, pencil, coin, clip.
    task: str = "self_touch"
    # Episodes to simulate (object tasks cycle through their conditions).
    episodes: int = 8
    # Steps per episode; 0 uses the task's default.
    steps: int = 0
    seed: int = 0
    preset: str = "default"
    profile: str = "default"
    condition: dict = field(default_factory=dict)
    log_level: str = "INFO"


@dataclass
class ViewConfig:
    # Task of the catalogue: self_touch, pencil, coin, clip.
    task: str = "self_touch"
    # A fixed condition, e.g. --condition.diameter=0.7 --condition.angle=-20 (empty: the first training cell).
    condition: dict = field(default_factory=dict)
    # Seed of the episode shown (the same seed as `tasa-sim generate --seed` shows the same episode).
    seed: int = 0
    # Steps (dataset ticks at 10 Hz) to show; 0 uses the task's default (self-touch 400, object tasks 200).
    steps: int = 0
    # Playback speed against the wall clock (0.25 slows it down; 0 runs as fast as the host steps).
    speed: float = 1.0
    # Object tasks: DART noise on the executed command, as in generated demonstrations.
    dart: bool = False
    preset: str = "default"
    profile: str = "default"
    log_level: str = "INFO"


def _check(task: str, condition: dict, preset: str, profile: str) -> None:
    from tasa_data.sim.presets import PRESETS

    try:
        spec = get_task(task)
        if condition:
            spec.validate(condition)
    except UnknownConditionError as e:
        raise CliError(str(e)) from None
    if preset not in PRESETS:
        raise CliError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    try:
        get_profile(profile)
    except ValueError as e:
        raise CliError(str(e)) from None


def generate_main(cfg: GenerateConfig) -> int:
    from tasa_data.sim.generate import write_dataset

    if not cfg.root:
        raise CliError("--root is required: the dataset folder to write, e.g. --root=data/sim_self_touch")
    if cfg.episodes <= 0 or cfg.fps <= 0 or cfg.steps < 0 or cfg.batch_size <= 0 or cfg.workers <= 0:
        raise CliError("--episodes, --fps, --batch_size and --workers must be positive and --steps >= 0")
    _check(cfg.task, cfg.condition, cfg.preset, cfg.profile)
    t0 = time.perf_counter()
    out = write_dataset(
        cfg.root, cfg.task, cfg.episodes, steps=cfg.steps or None, fps=cfg.fps, seed=cfg.seed, preset=cfg.preset,
        profile=get_profile(cfg.profile), condition=cfg.condition or None, batch_size=cfg.batch_size,
        ground_truth=cfg.ground_truth, workers=cfg.workers, dart=cfg.dart,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    steps = cfg.steps or get_task(cfg.task).episode_steps
    print(
        f"wrote {int(out['episodes'])} {cfg.task} episodes to {cfg.root} in {wall:.1f} s "
        f"({out['episodes'] * steps / wall:.0f} frames/s; simulate {out['generate_s']:.1f} s, "
        f"write {out['write_s']:.1f} s)"
    )
    return 0


def preview_main(cfg: PreviewConfig) -> int:
    from tasa_data.sim.generate import episode_plan, generate_batch

    if cfg.episodes <= 0 or cfg.steps < 0:
        raise CliError("--episodes must be positive and --steps >= 0")
    _check(cfg.task, cfg.condition, cfg.preset, cfg.profile)
    spec = get_task(cfg.task)
    plan = episode_plan(cfg.task, cfg.episodes, cfg.seed, cfg.condition or None)
    t0 = time.perf_counter()
    eps = generate_batch(
        cfg.task, [s for _, s in plan], [c for c, _ in plan], cfg.preset, get_profile(cfg.profile), cfg.steps or None
    )
    dt = time.perf_counter() - t0
    contact = np.concatenate([e.ground_truth["contact"].any(-1) for e in eps])
    print(
        f"{len(eps)} {cfg.task} episodes simulated in {dt:.1f} s; "
        f"self-contact in {100 * contact.mean():.0f} % of frames"
    )
    if eps[0].success is not None:
        by: dict[str, list[bool]] = {}
        for e in eps:
            by.setdefault(spec.condition_label(e.condition), []).append(bool(e.success))
        for label, s in by.items():
            print(
                f"  {label:<28} {spec.split(dict(zip(spec.axis_names, _values(label)))):<5} {sum(s)}/{len(s)} success"
            )
    return 0


def view_main(cfg: ViewConfig) -> int:
    from tasa_data.sim.generate import expert_driver, self_touch_driver
    from tasa_data.sim.viewer import NoDisplayError, display_problem, launch, run_view
    from tasa_data.sim.world import World

    if cfg.steps < 0 or cfg.speed < 0:
        raise CliError("--steps must be >= 0 and --speed >= 0")
    _check(cfg.task, cfg.condition, cfg.preset, cfg.profile)
    problem = display_problem()
    if problem:  # before building the world: say it at once
        raise CliError(problem)
    spec = get_task(cfg.task)
    # Default: the task's first training cell (what the expert demonstrates).
    cond = spec.validate(cfg.condition or next(c for c in spec.conditions() if spec.split(c) == "train"))
    duration = (cfg.steps or spec.episode_steps) / 10.0
    world = World(1, get_profile(cfg.profile), cfg.preset, seeds=[cfg.seed], task=cfg.task, conditions=[cond])
    command = expert_driver(world, dart=cfg.dart) if world.has_objects else self_touch_driver(world, duration)
    try:
        viewer = launch(world)
    except NoDisplayError as e:
        raise CliError(str(e)) from None
    label = spec.condition_label(cond)
    print(f"showing {cfg.task} {label} seed {cfg.seed} for {duration:.0f} s simulated; close the window to stop")
    try:
        shown = run_view(world, command, duration, viewer, speed=cfg.speed)
    finally:
        viewer.close()
    outcome = world.success()
    result = "" if outcome is None else f"; success: {bool(outcome[0])}"
    print(f"{shown / world.preset.command_hz:.1f} s shown{result}")
    return 0


def _values(label: str) -> list[str]:
    return [kv.split("=", 1)[1] for kv in label.split()]


COMMANDS: dict[str, Subcommand] = {
    "generate": (GenerateConfig, generate_main, "simulate episodes and write them as a LeRobot dataset"),
    "preview": (PreviewConfig, preview_main, "simulate a few episodes and print contact share / success"),
    "view": (ViewConfig, view_main, "show one episode in MuJoCo's passive viewer (needs a display)"),
}


def main(argv: list[str] | None = None) -> int:
    return run_subcommands(COMMANDS, "tasa-sim", argv, dict_fields=("condition",))


if __name__ == "__main__":
    raise SystemExit(main())
