"""`make demo`: the whole TaSA pipeline on the simulated rig, from recording to a success table, in one folder.

    python -m tasa_data.demo [--out demo-out] [--quick]

Steps (each prints the command a user would type, then its progress):
 1. record a few self-touch and pencil episodes with `tasa-record --rig sim` (real drivers over the wire fakes);
 2. add simulated demonstrations with `tasa-sim generate` (same world, no real-time pacing);
 3. `tasa-train selftouch` and `tasa-train motion` (RT only and RT+Self) with reduced epochs;
 4. `tasa-eval selftouch`, rollouts of both motion policies on a few pencil conditions, the success table,
    the PCA figure and a Rerun recording of a held-out self-touch episode.
Everything lands under --out; the last lines list the files. About 15 minutes on a 2-core machine
(`--quick`: a smaller, faster run of the same steps).
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, TypedDict

if TYPE_CHECKING:
    from tasa_data.evaluation.demo_steps import DemoArtifacts

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

PENCIL_RECORD_CONDITION = {"diameter": 0.7, "angle": -20}


class DemoResults(TypedDict, total=False):
    """What the steps hand on to the next ones: the trained checkpoints, then the evaluation's files."""

    selftouch_ckpt: Path
    motion_ckpts: dict[str, Path]
    artifacts: DemoArtifacts


@dataclass
class DemoPlan:
    """Sizes of the demo run; `quick()` is the small version used by the tests."""

    out: Path
    rig: str = "sim"
    record_episodes: int = 2
    record_episode_s: float = 6.0
    self_touch_episodes: int = 60
    self_touch_steps: int = 400
    pencil_demos_per_condition: int = 4
    pencil_steps: int = 150
    selftouch_epochs: int = 150
    motion_epochs: int = 150
    trials: int = 3
    results: DemoResults = field(default_factory=DemoResults)

    @classmethod
    def quick(cls, out: Path) -> DemoPlan:
        return cls(
            out,
            record_episodes=1,
            record_episode_s=2.0,
            self_touch_episodes=12,
            self_touch_steps=100,
            pencil_demos_per_condition=1,
            pencil_steps=60,
            selftouch_epochs=5,
            motion_epochs=3,
            trials=1,
        )

    def path(self, *parts: str) -> Path:
        return self.out.joinpath(*parts)


def _say(message: str) -> None:
    print(message, flush=True)


def _run(prog: str, main: Callable[[list[str]], int], args: list[str]) -> None:
    _say(f"$ {prog} {shlex.join(args)}")
    rc = main(args)
    if rc:
        raise SystemExit(f"demo: `{prog}` failed (exit {rc}); see the message above")


def record(plan: DemoPlan) -> None:
    """A few episodes through the real recorder, so the demo shows the recording path end to end."""
    from tasa_data.recorders.record_cli import main as record_main

    for name, task, condition in (
        ("self_touch", "self_touch", {}),
        ("pencil", "pencil", PENCIL_RECORD_CONDITION),
    ):
        args = [
            f"--rig={plan.rig}",
            f"--task={task}",
            f"--episodes={plan.record_episodes}",
            f"--episode_s={plan.record_episode_s}",
            "--headless=true",
            "--baseline_s=0.5",
            "--label_outcomes=true",
            f"--root={plan.path('data', name)}",
            "--log_level=WARNING",
        ] + [f"--condition.{k}={v}" for k, v in condition.items()]
        _run("tasa-record", record_main, args)


def generate(plan: DemoPlan) -> None:
    """More demonstrations from the same simulated world, without real-time pacing."""
    from tasa_data.datasets.tasks import get_task
    from tasa_data.sim.cli import main as sim_main

    _run(
        "tasa-sim",
        sim_main,
        [
            "generate",
            f"--root={plan.path('data', 'self_touch')}",
            "--task=self_touch",
            f"--episodes={plan.self_touch_episodes}",
            f"--steps={plan.self_touch_steps}",
            "--seed=1000",
            "--log_level=WARNING",
        ],
    )
    pencil = get_task("pencil")
    # Demonstrations on the training cells only (the paper's protocol); test cells are seen at rollout time.
    for i, cond in enumerate(c for c in pencil.conditions() if pencil.split(c) == "train"):
        _run(
            "tasa-sim",
            sim_main,
            [
                "generate",
                f"--root={plan.path('data', 'pencil')}",
                "--task=pencil",
                f"--episodes={plan.pencil_demos_per_condition}",
                f"--steps={plan.pencil_steps}",
                f"--seed={2000 + 100 * i}",
                "--log_level=WARNING",
            ]
            + [f"--condition.{k}={v}" for k, v in cond.items()],
        )


def show_data(plan: DemoPlan) -> None:
    """`tasa-dataset info` for both datasets."""
    from tasa_data.datasets.cli import main as dataset_main

    for name in ("self_touch", "pencil"):
        _run("tasa-dataset", dataset_main, ["info", f"--root={plan.path('data', name)}"])


def train(plan: DemoPlan) -> None:
    """Phase 1 (self-touch FCN), then phase 2 twice: RT only and RT+Self."""
    from tasa_data.policies.train_cli import main as train_main

    runs = plan.path("runs")
    if runs.exists():  # a demo run is never resumed: start the training folders fresh
        shutil.rmtree(runs)
    common = ["--progress=false", "--log_level=WARNING"]
    _run(
        "tasa-train",
        train_main,
        [
            "selftouch",
            f"--dataset.root={plan.path('data', 'self_touch')}",
            f"--output_dir={runs / 'selftouch'}",
            f"--epochs={plan.selftouch_epochs}",
            *common,
        ],
    )
    selftouch = runs / "selftouch" / "pretrained_model"
    for name, variant in (("rt_only", "rt_only"), ("rt_self", "rt_self")):
        args = [
            "motion",
            f"--dataset.root={plan.path('data', 'pencil')}",
            f"--output_dir={runs / name}",
            f"--variant={variant}",
            f"--epochs={plan.motion_epochs}",
            "--dataset.val_split=none",
            *common,
        ]
        if variant != "rt_only":
            args.append(f"--selftouch.path={selftouch}")
        _run("tasa-train", train_main, args)
    plan.results["selftouch_ckpt"] = selftouch
    plan.results["motion_ckpts"] = {
        "RT only": runs / "rt_only" / "pretrained_model",
        "RT+Self": runs / "rt_self" / "pretrained_model",
    }


def evaluate(plan: DemoPlan) -> None:
    """Self-touch figure and metrics, rollouts, the success table, PCA and a Rerun recording."""
    from tasa_data.evaluation.demo_steps import evaluation_pipeline

    arts = evaluation_pipeline(
        plan.path("results"),
        plan.path("data", "self_touch"),
        plan.results["selftouch_ckpt"],
        plan.results["motion_ckpts"],
        task_root=plan.path("data", "pencil"),
        trials=plan.trials,
        steps=plan.pencil_steps,
        progress=_say,
    )
    plan.results["artifacts"] = arts


STEPS: list[Callable[[DemoPlan], None]] = [record, generate, show_data, train, evaluate]


def run(plan: DemoPlan) -> DemoPlan:
    """Every step in order, with its duration; returns the plan with the results filled in."""
    t_start = time.monotonic()
    for i, step in enumerate(STEPS, start=1):
        t0 = time.monotonic()
        _say(f"\n[demo {i}/{len(STEPS)}] {(step.__doc__ or step.__name__).splitlines()[0]}")
        step(plan)
        _say(f"[demo {i}/{len(STEPS)}] {step.__name__} done in {time.monotonic() - t0:.0f} s")
    arts = plan.results.get("artifacts")
    _say(f"\ndemo finished in {time.monotonic() - t_start:.0f} s; everything is under {plan.out}:")
    _say(f"  datasets   {plan.path('data', 'self_touch')}  {plan.path('data', 'pencil')}")
    _say(f"  training   {plan.path('runs')}")
    if arts is not None:
        _say(arts.describe())
    _say(f"open the recording with: rerun {plan.path('results', 'selftouch_episode.rrd')}")
    return plan


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tasa_data.demo", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="demo-out", help="folder for everything the demo writes (default ./demo-out)")
    ap.add_argument("--quick", action="store_true", help="a smaller, faster run of the same steps")
    ap.add_argument("--fresh", action="store_true", help="delete --out first (otherwise datasets are extended)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.fresh and out.exists():
        shutil.rmtree(out)
    plan = DemoPlan.quick(out) if args.quick else DemoPlan(out)
    _say(f"demo: the TaSA pipeline on the simulated rig into {out}{' (quick)' if args.quick else ''}")
    from tasa_data.log import setup_logging

    setup_logging("WARNING")
    run(plan)
    return 0


if __name__ == "__main__":
    sys.exit(main())
