"""Steps that train: the self-touch FCN (phase 1), then a motion LSTM per task and variant (phase 2).

Both call `tasa-train` in-process with the paper's recipe (Adam, lr 1e-3, batch 100 / 300) and the plan's
epochs. A run cut short is started afresh (its folder is removed first).
"""

from __future__ import annotations

import shutil
from pathlib import Path

from tasa_data.evaluation.reproduce.commands import run_command, say
from tasa_data.evaluation.reproduce.generate import self_touch_root, task_root
from tasa_data.evaluation.reproduce.plan import ReproducePlan

# Variants whose input carries the frozen FCN's prediction.
NEEDS_SELFTOUCH = ("rt_self", "rt_ext")


def selftouch_run(plan: ReproducePlan) -> Path:
    return plan.path("runs", "selftouch")


def selftouch_ckpt(plan: ReproducePlan) -> Path:
    return selftouch_run(plan) / "pretrained_model"


def motion_run(plan: ReproducePlan, task: str, variant: str) -> Path:
    return plan.path("runs", task, variant)


def motion_ckpt(plan: ReproducePlan, task: str, variant: str) -> Path:
    return motion_run(plan, task, variant) / "pretrained_model"


def checkpoint_outputs(ckpt: Path) -> list[Path]:
    return [ckpt / "model.safetensors", ckpt / "config.json"]


def _common(plan: ReproducePlan) -> list[str]:
    return [f"--progress={'true' if plan.progress else 'false'}", "--log_level=WARNING"]


def train_selftouch(plan: ReproducePlan) -> None:
    """The self-touch FCN on the self-touch training episodes (validated on the held-out ones)."""
    from tasa_data.policies.train_cli import main as train_main

    shutil.rmtree(selftouch_run(plan), ignore_errors=True)
    run_command(
        "tasa-train",
        train_main,
        [
            "selftouch",
            f"--dataset.root={self_touch_root(plan)}",
            f"--output_dir={selftouch_run(plan)}",
            f"--epochs={plan.selftouch_epochs}",
            "--batch_size=100",
            "--lr=0.001",
            *_common(plan),
        ],
    )


def demo_outcomes(plan: ReproducePlan, task: str) -> tuple[int, int]:
    """(successful, all) expert demonstrations of a task."""
    from tasa_data.datasets.sidecar import read_episodes

    records = read_episodes(task_root(plan, task))
    return sum(r.outcome == "success" for r in records), len(records)


def train_motion(plan: ReproducePlan, task: str, variant: str) -> None:
    """One motion LSTM (rt_only, rt_self or rt_ext) on a task's demonstrations (training cells only).

    The failed demonstrations are left out, as tasa-train does by default, unless none succeeded: then the
    policy learns from all of them (and says so), so that the protocol still runs to its tables."""
    from tasa_data.policies.train_cli import main as train_main

    ok, n = demo_outcomes(plan, task)
    if not ok:
        say(f"  no {task} demonstration succeeded (0/{n}): training on all {n}, failed ones included")
    run = motion_run(plan, task, variant)
    shutil.rmtree(run, ignore_errors=True)
    args = [
        "motion",
        f"--dataset.root={task_root(plan, task)}",
        f"--output_dir={run}",
        f"--variant={variant}",
        f"--epochs={plan.tasks[task].motion_epochs}",
        "--batch_size=300",
        "--lr=0.001",
        # The demonstrations are all on training cells: the test cells are met only in the closed-loop trials.
        "--dataset.val_split=none",
        f"--dataset.skip_failed={'true' if ok else 'false'}",
        *_common(plan),
    ]
    if variant in NEEDS_SELFTOUCH:
        args.append(f"--selftouch.path={selftouch_ckpt(plan)}")
    run_command("tasa-train", train_main, args)
