"""The closed-loop trials: each motion policy of a task on its cells, `trials` each, in the simulated world.

Every policy meets the same trials (a trial's seed depends only on its cell and number), so the variants
are compared on equal terms. Each trial is an episode of an evaluation dataset with its outcome. The
trials run ROLLOUT_BATCH at a time in one simulated world with one batched policy call per tick, the
batches shared by the plan's `workers` processes; neither changes a trial's record.
"""

from __future__ import annotations

import shutil
import time
from functools import partial
from pathlib import Path

from tasa_data.evaluation.reproduce.commands import say
from tasa_data.evaluation.reproduce.plan import ReproducePlan
from tasa_data.evaluation.reproduce.train import motion_ckpt

TRIAL_SEED = 7000
# Trials per simulated world: one cell of the paper's protocol (10 trials).
ROLLOUT_BATCH = 10


def variant_name(variant: str) -> str:
    """The policy's name in tables and figures: RT only, RT+Self, RT+Ext."""
    from tasa_data.evaluation.rollout import VARIANT_NAMES

    return VARIANT_NAMES.get(variant, variant)


def rollout_root(plan: ReproducePlan, task: str, variant: str) -> Path:
    return plan.path("results", "rollouts", task, variant)


def run_trials(plan: ReproducePlan, task: str, variant: str) -> None:
    """`trials` closed-loop trials per cell of one (task, variant), written as a labelled evaluation dataset."""
    from tasa_data.evaluation.policy_io import load_motion_controller
    from tasa_data.evaluation.rollout import SimTrialRunner, run_rollouts

    sizes = plan.tasks[task]
    root = rollout_root(plan, task, variant)
    shutil.rmtree(root, ignore_errors=True)  # trials cut short are run again: they are cheap to redo
    ckpt = motion_ckpt(plan, task, variant)
    controller = load_motion_controller(ckpt)
    profile = controller.policy.config.profile
    runner = SimTrialRunner(task, profile, plan.preset, steps=sizes.trial_steps)
    cells = sizes.rollout_cells(task)
    name = variant_name(variant)
    t0 = time.monotonic()
    done = [0]

    def progress(message: str) -> None:
        done[0] += 1
        left = (time.monotonic() - t0) / done[0] * (len(cells) - done[0])
        say(f"  [{task} {name} {done[0]}/{len(cells)} cells, ~{left:.0f} s left] {message}")

    summary = run_rollouts(
        runner,
        controller,
        root,
        task,
        name,
        cells,
        sizes.trials,
        TRIAL_SEED,
        str(ckpt),
        variant,
        profile,
        progress=progress,
        batch_size=ROLLOUT_BATCH,
        workers=plan.workers,
        controller_factory=partial(load_motion_controller, ckpt),
    )
    say(f"  {task} {name}: {summary.successes}/{summary.trials} successes")
