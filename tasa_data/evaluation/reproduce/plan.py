"""The sizes of a paper reproduction: how many episodes, epochs, cells and trials each step runs.

Three sizes share one protocol (`plan_for(size, out)`):
- `full`: the paper's protocol (200 x 400 self-touch episodes, every cell of clip / coin / pencil with its
  train/test split, 10 trials per cell per variant); the epochs are scaled down from the paper's 20,000 and
  6,000 to fit a CPU (override with --selftouch_epochs / --motion_epochs);
- `demo`: what `make demo` runs, at most 15 minutes on a quiet 2-core machine: the pencil task on a few cells
  (train and test), still 10 trials per cell per variant, so every cell of its success table has n >= 10;
- `quick`: tiny sizes for the tests (about a minute), every step still run.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from tasa_data.datasets.tasks import get_task
from tasa_data.sim.presets import get_preset

VARIANTS = ("rt_only", "rt_self", "rt_ext")
SIZES = ("full", "demo", "quick")
# The pencil cells of the demo: two training cells and two test cells (a test diameter, a test angle).
DEMO_PENCIL_CELLS: tuple[dict, ...] = (
    {"diameter": 2.0, "angle": 0},
    {"diameter": 0.7, "angle": -20},
    {"diameter": 1.4, "angle": 0},
    {"diameter": 2.0, "angle": 10},
)


@dataclass(frozen=True)
class TaskSizes:
    """One object task: its demonstrations, its motion training and its closed-loop trials."""

    # Expert (DART) demonstrations per training cell, and their length in steps.
    demos_per_cell: int
    demo_steps: int
    # Motion-policy epochs (the paper: 6,000).
    motion_epochs: int
    # Closed-loop trials per cell per variant (the paper: 10), and their length in steps.
    trials: int
    trial_steps: int
    # The cells rolled out; empty: every cell of the task (train and test).
    cells: tuple[dict, ...] = ()
    # The training cells demonstrated; empty: every training cell (the paper). Only the quick size cuts them.
    demo_cells: tuple[dict, ...] = ()

    def rollout_cells(self, task: str) -> list[dict]:
        spec = get_task(task)
        return [spec.validate(dict(c)) for c in self.cells] if self.cells else list(spec.conditions())

    def train_cells(self, task: str) -> list[dict]:
        """The training cells demonstrated: the paper's training cells of the task (or the plan's subset)."""
        spec = get_task(task)
        cells = [c for c in spec.conditions() if spec.split(c) == "train"]
        if self.demo_cells:
            wanted = [spec.validate(dict(c)) for c in self.demo_cells]
            if any(spec.split(c) != "train" for c in wanted):
                raise ValueError(f"{task}: demonstrations are recorded on training cells only, got {wanted}")
            cells = [c for c in cells if c in wanted]
        return cells


def default_workers() -> int:
    """Simulation processes for `tasa-sim generate`: the cores this process may use, at most 8."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, min(8, cores))


@dataclass
class ReproducePlan:
    """Everything that sizes a run, and where it writes (`out`). Two runs of equal `sizes()` are the same run."""

    out: Path
    size: str = "full"
    self_touch_episodes: int = 200
    self_touch_steps: int = 400
    # Self-touch FCN epochs (the paper: 20,000 at batch 100, lr 1e-3; batch and lr are kept).
    selftouch_epochs: int = 100
    tasks: dict[str, TaskSizes] = field(default_factory=dict)
    variants: tuple[str, ...] = VARIANTS
    # Bootstrap resamples for the r intervals.
    n_boot: int = 1000
    # The simulator preset of every generated episode and trial (tasa_data.sim.presets; e.g. varied_grip).
    preset: str = "default"
    # tqdm bars in training (off in the tests: they only clutter the captured output).
    progress: bool = True
    # Simulation processes (not part of the sizes: the episodes depend only on their seeds).
    workers: int = field(default_factory=default_workers)

    def path(self, *parts: str) -> Path:
        return self.out.joinpath(*parts)

    def sizes(self) -> dict:
        """What makes two runs the same run: every size, not where it writes or how many processes it uses."""
        d = asdict(self)
        for k in ("out", "workers", "progress"):
            d.pop(k)
        if d["preset"] == "default":
            d.pop("preset")  # so the plan.json of a run from before the option still names the same run
        d["variants"] = list(self.variants)
        d["tasks"] = {
            name: {**asdict(t), "cells": [dict(c) for c in t.cells], "demo_cells": [dict(c) for c in t.demo_cells]}
            for name, t in self.tasks.items()
        }
        return d


def full_plan(out: Path) -> ReproducePlan:
    def every() -> TaskSizes:
        return TaskSizes(demos_per_cell=10, demo_steps=200, motion_epochs=300, trials=10, trial_steps=200)

    return ReproducePlan(
        out,
        size="full",
        # 100 epochs reach r 0.965 / 0.961 on the 180 training episodes (docs/training.md); 300 do no better.
        selftouch_epochs=100,
        # The paper's main task first: a run cut short has its pencil table before the others.
        tasks={"pencil": every(), "clip": every(), "coin": every()},
    )


def demo_plan(out: Path) -> ReproducePlan:
    return ReproducePlan(
        out,
        size="demo",
        self_touch_episodes=30,
        self_touch_steps=400,
        selftouch_epochs=200,
        tasks={
            # 500 full-batch Adam steps: at 150 the loss was still falling 3.3 % per tenth of the run, from 400 on
            # under 2 % (docs/evaluation.md, "Sizes").
            "pencil": TaskSizes(
                demos_per_cell=3, demo_steps=80, motion_epochs=500, trials=10, trial_steps=80, cells=DEMO_PENCIL_CELLS
            )
        },
        n_boot=300,
    )


def quick_plan(out: Path) -> ReproducePlan:
    # One task, one training cell demonstrated, one train and one test cell rolled out: every step runs.
    train_cell = {"diameter": 0.7, "angle": -20}
    return ReproducePlan(
        out,
        size="quick",
        self_touch_episodes=10,
        self_touch_steps=40,
        selftouch_epochs=3,
        tasks={
            "pencil": TaskSizes(
                demos_per_cell=2,
                demo_steps=20,
                motion_epochs=2,
                trials=2,
                trial_steps=20,
                cells=(train_cell, {"diameter": 0.9, "angle": -20}),
                demo_cells=(train_cell,),
            )
        },
        n_boot=50,
        progress=False,
        workers=1,
    )


def plan_for(size: str, out: str | Path, **overrides) -> ReproducePlan:
    """The plan of a size (full / demo / quick) into `out`; overrides replace plan fields (None: keep)."""
    makers = {"full": full_plan, "demo": demo_plan, "quick": quick_plan}
    if size not in makers:
        raise ValueError(f"size {size!r}: choose one of {', '.join(SIZES)}")
    plan = makers[size](Path(out))
    motion_epochs = overrides.pop("motion_epochs", None)
    plan = replace(plan, **{k: v for k, v in overrides.items() if v is not None})
    get_preset(plan.preset)  # an unknown preset fails here, before any step runs
    if motion_epochs is not None:
        plan.tasks = {name: replace(t, motion_epochs=motion_epochs) for name, t in plan.tasks.items()}
    return plan
