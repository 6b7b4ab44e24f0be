"""`make demo`: the whole TaSA pipeline on the simulated rig, from recording to a report, in one folder.

    python -m tasa_data.demo [--out demo-out] [--quick] [--from STEP] [--fresh]

Steps (each prints the command a user would type, then its progress):
 1. record: a few self-touch and pencil episodes with `tasa-record --rig sim` (real drivers over the wire
    fakes), into <out>/recorded/: it proves the recording path;
 2. generate, 3. info, 4. train, 5. evaluate: the paper's protocol (`tasa-eval reproduce`, docs/evaluation.md
    "Reproduce the paper") at its "demo" size: self-touch episodes and the FCN, pencil demonstrations on the
    training cells, RT only / RT+Self / RT+Ext motion policies, 10 closed-loop trials per cell per variant on
    four pencil cells (train and test), the success table with Wilson intervals and Fisher tests, the
    self-touch r and figure, the PCA with its scores, a Rerun recording and <out>/report.md.
Everything lands under --out; the last lines list the files. At most 15 minutes on a quiet 2-core machine
(`--quick`: the protocol's "quick" size, a minute or two).

Resuming: each part of a step (a dataset recorded, a demonstration batch, a training run, one policy's trials,
a table) writes a completion marker (`<out>/.demo/<part>.json`, atomically) after its outputs, and a later run
skips every part whose marker and outputs are there, so `make demo` after a failure goes on where it stopped.
A failed step prints which step failed, why, and the command that resumes. `--from STEP` skips the steps
before STEP (they must be complete) and does STEP and the later ones again; `--fresh` deletes --out first.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shlex
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, TypedDict

if TYPE_CHECKING:
    from tasa_data.evaluation.demo_steps import DemoArtifacts
    from tasa_data.evaluation.reproduce.plan import ReproducePlan
    from tasa_data.evaluation.reproduce.report import RunInfo
    from tasa_data.evaluation.reproduce.runner import StepRunner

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
    """Sizes of the demo run: the recording, then the reproduction at `protocol` size ("demo"; quick: "quick")."""

    out: Path
    rig: str = "sim"
    record_episodes: int = 2
    record_episode_s: float = 6.0
    # The size of the paper's protocol run after the recording (tasa_data.evaluation.reproduce.plan).
    protocol: str = "demo"
    results: DemoResults = field(default_factory=DemoResults)
    # Set while the steps before --from STEP run: their parts must be complete (nothing is done again).
    check_only: bool = field(default=False, compare=False)
    # The reproduction's step runner, shared by the steps of one run (once a part has run, later parts run).
    runner: StepRunner | None = field(default=None, compare=False, repr=False)
    # When this run began and the load then, for the report.
    info: RunInfo | None = field(default=None, compare=False, repr=False)

    @classmethod
    def quick(cls, out: Path) -> DemoPlan:
        return cls(out, record_episodes=1, record_episode_s=2.0, protocol="quick")

    def path(self, *parts: str) -> Path:
        return self.out.joinpath(*parts)

    def sizes(self) -> dict:
        """What makes two runs the same run (everything but where and what they produced)."""
        return {
            "rig": self.rig,
            "record_episodes": self.record_episodes,
            "record_episode_s": self.record_episode_s,
            "protocol": self.protocol,
        }

    def reproduction(self) -> ReproducePlan:
        """The paper's protocol at this demo's size, into the same folder."""
        from tasa_data.evaluation.reproduce.plan import plan_for

        return plan_for(self.protocol, self.out)


def _say(message: str) -> None:
    print(message, flush=True)


class DemoStepError(RuntimeError):
    """A demo command failed; the message says which and why."""


def _run(prog: str, main: Callable[[list[str]], int], args: list[str]) -> None:
    from tasa_data.evaluation.reproduce.commands import ReproduceError, run_command

    try:
        run_command(prog, main, args, out=_say)
    except ReproduceError as e:
        raise DemoStepError(str(e)) from None


# ----- completion markers -----
MARKERS = ".demo"


def _markers(plan: DemoPlan, sizes: dict | None = None):
    from tasa_data.evaluation.reproduce.markers import Markers

    m = Markers(plan.path(MARKERS), plan.sizes() if sizes is None else sizes, say=_say)
    m.check_only = plan.check_only
    return m


def _marker(plan: DemoPlan, part: str) -> Path:
    return _markers(plan).path(part)


def _complete(plan: DemoPlan, part: str, outputs: list[Path]) -> bool:
    """The part finished before in a run of the same sizes, and its outputs are all still there."""
    return _markers(plan).complete(part, outputs)


def _mark(plan: DemoPlan, part: str, outputs: list[Path]) -> None:
    """Write the part's marker atomically (temporary file, fsync, rename), after its outputs."""
    _markers(plan).mark(part, outputs)


@contextlib.contextmanager
def _part(plan: DemoPlan, part: str, outputs: list[Path]) -> Iterator[bool]:
    """`with _part(...) as todo: if todo: ...`: todo is False (and a line says so) when the part is complete;
    otherwise the body runs and the marker is written once it returns."""
    from tasa_data.evaluation.reproduce.markers import IncompletePartError

    try:
        with _markers(plan).part(part, outputs) as todo:
            yield todo
    except IncompletePartError as e:
        raise DemoStepError(str(e)) from None


def _episodes(root: Path, generated: bool) -> list:
    """The sidecar records of a dataset: recorded ones (by tasa-record) or generated ones (by tasa-sim)."""
    from tasa_data.datasets.sidecar import read_episodes

    if not (root / "meta" / "info.json").exists():
        return []
    return [r for r in read_episodes(root) if ("preset" in r.extra) == generated]


# ----- the steps -----
def record(plan: DemoPlan) -> None:
    """A few episodes through the real recorder, so the demo shows the recording path end to end."""
    from tasa_data.recorders.record_cli import main as record_main

    for name, task, condition in (
        ("self_touch", "self_touch", {}),
        ("pencil", "pencil", PENCIL_RECORD_CONDITION),
    ):
        root = plan.path("recorded", name)
        with _part(plan, f"record/{name}", [root / "meta" / "info.json"]) as todo:
            if not todo:
                continue
            missing = plan.record_episodes - len(_episodes(root, generated=False))
            if missing <= 0:
                continue
            args = [
                f"--rig={plan.rig}",
                f"--task={task}",
                f"--episodes={missing}",
                f"--episode_s={plan.record_episode_s}",
                "--headless=true",
                "--baseline_s=0.5",
                "--label_outcomes=true",
                # The demo keeps episodes the quality gate finds degraded (a busy machine), marked in the sidecar
                # and shown by `tasa-dataset info`, instead of stopping the whole pipeline.
                "--keep_degraded=true",
                f"--root={root}",
                "--log_level=WARNING",
            ] + [f"--condition.{k}={v}" for k, v in condition.items()]
            _run("tasa-record", record_main, args)


def _protocol(plan: DemoPlan, phase: str) -> None:
    """The reproduction's steps of one phase (generate, train or evaluate), resumable as the demo's parts."""
    from tasa_data.evaluation.reproduce.commands import ReproduceError
    from tasa_data.evaluation.reproduce.markers import IncompletePartError
    from tasa_data.evaluation.reproduce.runner import StepRunner
    from tasa_data.evaluation.reproduce.steps import Step, protocol

    rplan = plan.reproduction()
    steps = [s for s in protocol(rplan) if s.phase == phase]
    if phase == "evaluate":
        from tasa_data.evaluation.demo_steps import rrd_path, rrd_step

        steps.append(
            Step("evaluate/rrd", "a held-out self-touch episode as a Rerun recording", rrd_step, [rrd_path(rplan)])
        )
    if plan.runner is None:
        plan.runner = StepRunner(rplan, _markers(plan, rplan.sizes()))
    plan.runner.markers.check_only = plan.check_only
    try:
        plan.runner.run(steps, label=phase)
    except IncompletePartError as e:
        raise DemoStepError(str(e)) from None
    except ReproduceError as e:
        raise DemoStepError(str(e.__cause__ or e)) from e


def generate(plan: DemoPlan) -> None:
    """Self-touch episodes and the expert's pencil demonstrations on the training cells (`tasa-sim generate`)."""
    _protocol(plan, "generate")


def show_data(plan: DemoPlan) -> None:
    """`tasa-dataset info` of the recorded and the generated datasets (prints only: it runs every time)."""
    from tasa_data.datasets.cli import main as dataset_main

    for folder in ("recorded", "data"):
        for name in ("self_touch", "pencil"):
            root = plan.path(folder, name)
            if (root / "meta" / "info.json").exists():
                _run("tasa-dataset", dataset_main, ["info", f"--root={root}"])


MOTION_RUNS = (("rt_only", "RT only"), ("rt_self", "RT+Self"), ("rt_ext", "RT+Ext"))


def train(plan: DemoPlan) -> None:
    """Phase 1 (self-touch FCN), then phase 2: RT only, RT+Self and RT+Ext motion policies (`tasa-train`)."""
    from tasa_data.evaluation.reproduce.train import motion_ckpt, selftouch_ckpt

    _protocol(plan, "train")
    rplan = plan.reproduction()
    plan.results["selftouch_ckpt"] = selftouch_ckpt(rplan)
    plan.results["motion_ckpts"] = {label: motion_ckpt(rplan, "pencil", v) for v, label in MOTION_RUNS}


def evaluate(plan: DemoPlan) -> None:
    """Self-touch r and figure, closed-loop trials, the success table, PCA, a Rerun recording, report.md."""
    from tasa_data.evaluation.demo_steps import collect_artifacts
    from tasa_data.evaluation.reproduce.report import RunInfo, write_report
    from tasa_data.evaluation.reproduce.steps import protocol

    _protocol(plan, "evaluate")
    rplan = plan.reproduction()
    assert plan.runner is not None
    info = plan.info or RunInfo.start(rplan)
    write_report(rplan, plan.runner.markers, protocol(rplan), info.finish(plan.runner.ran))
    arts = collect_artifacts(rplan)
    missing = [name for name, p in arts.files.items() if not p.exists()]
    if missing:
        raise DemoStepError(f"evaluation files missing: {', '.join(missing)}")
    plan.results["artifacts"] = arts


STEPS: list[Callable[[DemoPlan], None]] = [record, generate, show_data, train, evaluate]
STEP_NAMES = {"record": record, "generate": generate, "info": show_data, "train": train, "evaluate": evaluate}
# What `--from STEP` removes so that STEP is done again (generated episodes are not: an episode depends only on
# its seed, so the ones present are what generating again would write).
_REDO = {"record": ("recorded",), "train": ("runs",), "evaluate": ("results",)}


def step_name(step: Callable[[DemoPlan], None]) -> str:
    return next(k for k, v in STEP_NAMES.items() if v is step)


def resume_command(plan: DemoPlan, quick: bool, from_step: str | None = None) -> str:
    """The command that goes on with this run (from a step: does that step again)."""
    args = ["--out", str(plan.out)] + (["--quick"] if quick else []) + (["--from", from_step] if from_step else [])
    return f"make demo DEMO_ARGS={shlex.quote(shlex.join(args))}"


def _check_sizes(plan: DemoPlan) -> None:
    """An --out folder holds one run: refuse to mix a quick run with a full one (or other sizes)."""
    from tasa_data.evaluation.reproduce.markers import claim_folder

    before = claim_folder(plan.path(MARKERS, "plan.json"), plan.sizes())
    if before is not None:
        raise DemoStepError(
            f"{plan.out} holds a demo run of other sizes ({before.get('protocol', 'older')}): "
            "add --fresh to start over there, or choose another --out"
        )


def run(plan: DemoPlan, from_step: str | None = None, quick: bool | None = None) -> DemoPlan:
    """Every step in order, with its duration, skipping the parts already complete; returns the plan with the
    results filled in. from_step: skip the steps before it (they must be complete) and do it and the later
    ones again. Raises DemoStepError (after printing which step, why and how to resume) when a step fails."""
    quick = plan.protocol == "quick" if quick is None else quick
    if from_step is not None and from_step not in STEP_NAMES:
        raise DemoStepError(f"--from {from_step!r}: the steps are {', '.join(STEP_NAMES)}")
    _check_sizes(plan)
    from tasa_data.evaluation.reproduce.report import RunInfo

    plan.runner = None  # a fresh run: nothing has run yet
    plan.info = RunInfo.start(plan.reproduction())
    first = 0 if from_step is None else STEPS.index(STEP_NAMES[from_step])
    t_start = time.monotonic()

    def do(i: int, step: Callable[[DemoPlan], None]) -> None:
        name = step_name(step)
        t0 = time.monotonic()
        _say(f"\n[demo {i}/{len(STEPS)}] {name}: {(step.__doc__ or name).splitlines()[0]}")
        plan.check_only = i <= first
        try:
            if not (plan.check_only and step is show_data):
                step(plan)
        except Exception as e:
            _say(f"\n[demo {i}/{len(STEPS)}] step {name!r} FAILED after {time.monotonic() - t0:.0f} s: {e}")
            _say(f"resume with:  {resume_command(plan, quick)}")
            _say(
                f"(the parts already done are skipped; to do step {name!r} again from scratch: "
                f"{resume_command(plan, quick, name)})"
            )
            raise DemoStepError(f"step {name!r} failed: {e}") from e
        finally:
            plan.check_only = False
        _say(f"[demo {i}/{len(STEPS)}] {name} done in {time.monotonic() - t0:.0f} s")

    for i, step in enumerate(STEPS[:first], start=1):  # --from: the earlier steps must be complete
        do(i, step)
    if from_step is not None:  # ...then STEP and the later ones are done again
        markers = plan.path(MARKERS)
        for step in STEPS[first:]:
            for folder in _REDO.get(step_name(step), ()):
                shutil.rmtree(plan.path(folder), ignore_errors=True)
            prefix = step_name(step) + "--"
            for m in markers.glob("*.json") if markers.exists() else ():
                if m.name.startswith(prefix) or m.stem == step_name(step):
                    m.unlink()
    for i, step in enumerate(STEPS[first:], start=first + 1):
        do(i, step)
    arts = plan.results.get("artifacts")
    _say(f"\ndemo finished in {time.monotonic() - t_start:.0f} s; everything is under {plan.out}:")
    _say(f"  recorded   {plan.path('recorded', 'self_touch')}  {plan.path('recorded', 'pencil')}")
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
    ap.add_argument(
        "--fresh", action="store_true", help="delete --out first (otherwise the parts already done are skipped)"
    )
    ap.add_argument(
        "--from",
        dest="from_step",
        choices=list(STEP_NAMES),
        help="skip the steps before this one (they must be complete) and do it and the later ones again",
    )
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.fresh and out.exists():
        shutil.rmtree(out)
    plan = DemoPlan.quick(out) if args.quick else DemoPlan(out)
    _say(f"demo: the TaSA pipeline on the simulated rig into {out}{' (quick)' if args.quick else ''}")
    from tasa_data.log import setup_logging

    setup_logging("WARNING")
    try:
        run(plan, args.from_step, quick=args.quick)
    except DemoStepError as e:
        print(f"demo: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
