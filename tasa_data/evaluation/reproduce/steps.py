"""The protocol as an ordered list of steps, each with its phase, its outputs and the function that does it.

Phases: generate (self-touch episodes, demonstrations per training cell), train (the FCN, a motion policy per
task and variant), evaluate (self-touch r and figure, trials per task and variant, success tables, PCA, grip
analysis). The order: everything generated, then the FCN and its evaluation, then task by task its policies
and their evaluation (a long run finishes whole tasks along the way), then the totals. The report comes after
them all (tasa_data.evaluation.reproduce.report).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from tasa_data.evaluation.reproduce import generate, rollouts, selftouch, separation, success, train
from tasa_data.evaluation.reproduce.plan import ReproducePlan, TaskSizes

PHASES = ("generate", "train", "evaluate")


@dataclass(frozen=True)
class Step:
    """One resumable part of the protocol: `name` is its marker (and the `--from` prefix is its phase)."""

    name: str
    title: str
    run: Callable[[ReproducePlan], None]
    outputs: list[Path]

    @property
    def phase(self) -> str:
        return self.name.split("/", 1)[0]


def protocol(plan: ReproducePlan) -> list[Step]:
    """Every step of the plan, in the order they run."""
    steps = [
        Step(
            "generate/self_touch",
            f"{plan.self_touch_episodes} x {plan.self_touch_steps} self-touch episodes",
            generate.generate_self_touch,
            generate.dataset_outputs(generate.self_touch_root(plan)),
        )
    ]
    for task, sizes in plan.tasks.items():
        for part, seed, cond in generate.demo_batches(plan, task):
            steps.append(
                Step(
                    part,
                    f"{sizes.demos_per_cell} expert demonstrations of {task} {generate.cell_label(cond)}",
                    partial(generate.generate_demos, task=task, seed=seed, condition=cond),
                    generate.dataset_outputs(generate.task_root(plan, task)),
                )
            )
    steps.append(
        Step(
            "train/selftouch",
            f"self-touch FCN, {plan.selftouch_epochs} epochs",
            train.train_selftouch,
            train.checkpoint_outputs(train.selftouch_ckpt(plan)),
        )
    )
    steps.append(
        Step(
            "evaluate/selftouch",
            "self-touch r on held-out episodes, RT / Self / Error figure",
            selftouch.evaluate_selftouch,
            selftouch.selftouch_outputs(plan),
        )
    )
    # Task by task (the plan's order), so that a long run has whole tasks finished along the way.
    for task, sizes in plan.tasks.items():
        steps += task_steps(plan, task, sizes)
    steps.append(
        Step(
            "evaluate/totals",
            "totals over tasks, Fisher tests",
            success.total_table,
            [success.totals_path(plan)],
        )
    )
    return steps


def task_steps(plan: ReproducePlan, task: str, sizes: TaskSizes) -> list[Step]:
    """One task's motion policies, their closed-loop trials, its success table, PCA and grip analysis."""
    steps = [
        Step(
            f"train/{task}/{v}",
            f"{task} motion policy {rollouts.variant_name(v)}, {sizes.motion_epochs} epochs",
            partial(train.train_motion, task=task, variant=v),
            train.checkpoint_outputs(train.motion_ckpt(plan, task, v)),
        )
        for v in plan.variants
    ]
    n_cells = len(sizes.rollout_cells(task))
    steps += [
        Step(
            f"evaluate/rollout/{task}/{v}",
            f"{task} {rollouts.variant_name(v)}: {sizes.trials} trials x {n_cells} cells",
            partial(rollouts.run_trials, task=task, variant=v),
            generate.dataset_outputs(rollouts.rollout_root(plan, task, v)),
        )
        for v in plan.variants
    ]
    steps += [
        Step(
            f"evaluate/table/{task}",
            f"{task} success table, Wilson intervals, Fisher tests",
            partial(success.task_table, task=task),
            [success.table_dir(plan, task) / f"success_table.{ext}" for ext in ("md", "png", "json")],
        ),
        Step(
            f"evaluate/pca/{task}",
            f"{task} PCA of initial-step features, case A vs case B",
            partial(separation.task_pca, task=task),
            separation.pca_outputs(plan, task),
        ),
        Step(
            f"evaluate/grip/{task}",
            f"{task} grip spread between trials and whether s_hat follows it",
            partial(separation.task_grip, task=task),
            [separation.nuisance_path(plan, task)],
        ),
    ]
    return steps
