"""`make demo`: the whole TaSA pipeline on the simulated rig, from recording to a success table, in one folder.

    python -m tasa_data.demo [--out demo-out] [--quick] [--from STEP] [--fresh]

Steps (each prints the command a user would type, then its progress):
 1. record: a few self-touch and pencil episodes with `tasa-record --rig sim` (real drivers over the wire fakes);
 2. generate: simulated demonstrations with `tasa-sim generate` (same world, no real-time pacing);
 3. info: `tasa-dataset info` of both datasets;
 4. train: `tasa-train selftouch` and `tasa-train motion` (RT only and RT+Self) with reduced epochs;
 5. evaluate: `tasa-eval selftouch`, rollouts of both motion policies on a few pencil conditions, the success
    table, the PCA figure and a Rerun recording of a held-out self-touch episode.
Everything lands under --out; the last lines list the files. About 15 minutes on a 2-core machine
(`--quick`: a smaller, faster run of the same steps).

Resuming: each part of a step (a dataset recorded, a demonstration batch, a training run, the evaluation) writes
a completion marker (`<out>/.demo/<part>.json`, atomically) after its outputs, and a later run skips every part
whose marker and outputs are there, so `make demo` after a failure goes on where it stopped. A failed step
prints which step failed, why, and the command that resumes. `--from STEP` skips the steps before STEP (they
must be complete) and does STEP and the later ones again; `--fresh` deletes --out first.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shlex
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO, TypedDict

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
    # Set while the steps before --from STEP run: their parts must be complete (nothing is done again).
    check_only: bool = field(default=False, compare=False)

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

    def sizes(self) -> dict:
        """What makes two runs the same run (everything but where and what they produced)."""
        d = asdict(self)
        for k in ("out", "results", "check_only"):
            d.pop(k)
        return d


def _say(message: str) -> None:
    print(message, flush=True)


class DemoStepError(RuntimeError):
    """A demo command failed; the message says which and why."""


class _ErrorLines:
    """stderr as it was, remembering the commands' `prog: error: ...` lines (the why of a failure)."""

    def __init__(self, target: TextIO) -> None:
        self.target = target
        self.error_lines: list[str] = []

    def write(self, text: str) -> int:
        self.target.write(text)
        self.error_lines += [ln.strip() for ln in text.splitlines() if ": error:" in ln]
        return len(text)

    def __getattr__(self, name: str) -> Any:  # flush, fileno, isatty...: the real stream's
        return getattr(self.target, name)


def _run(prog: str, main: Callable[[list[str]], int], args: list[str]) -> None:
    _say(f"$ {prog} {shlex.join(args)}")
    tee = _ErrorLines(sys.stderr)
    with contextlib.redirect_stderr(tee):
        rc = main(args)
    if rc:
        why = tee.error_lines[-1] if tee.error_lines else "see the messages above"
        raise DemoStepError(f"`{prog}` exited {rc}: {why}")


# ----- completion markers -----
MARKERS = ".demo"


def _marker(plan: DemoPlan, part: str) -> Path:
    return plan.path(MARKERS, part.replace("/", "--") + ".json")


def _complete(plan: DemoPlan, part: str, outputs: list[Path]) -> bool:
    """The part finished before in a run of the same sizes, and its outputs are all still there."""
    try:
        m = json.loads(_marker(plan, part).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return m.get("sizes") == plan.sizes() and all(p.exists() for p in outputs)


def _mark(plan: DemoPlan, part: str, outputs: list[Path]) -> None:
    """Write the part's marker atomically (temporary file, fsync, rename), after its outputs."""
    path = _marker(plan, part)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"part": part, "sizes": plan.sizes(), "outputs": [str(p) for p in outputs], "finished_at": time.time()}
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(json.dumps(doc, indent=1) + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


@contextlib.contextmanager
def _part(plan: DemoPlan, part: str, outputs: list[Path]) -> Iterator[bool]:
    """`with _part(...) as todo: if todo: ...`: todo is False (and a line says so) when the part is complete;
    otherwise the body runs and the marker is written once it returns."""
    if _complete(plan, part, outputs):
        _say(f"  {part}: complete, skipped")
        yield False
        return
    if plan.check_only:
        raise DemoStepError(f"{part} is not complete: resume without --from to do it first")
    _marker(plan, part).unlink(missing_ok=True)
    yield True
    _mark(plan, part, outputs)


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
        root = plan.path("data", name)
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


def _generate_batches(plan: DemoPlan) -> list[tuple[str, str, int, int, dict]]:
    """(part, dataset, seed, episodes, condition) of every `tasa-sim generate` call."""
    from tasa_data.datasets.tasks import get_task

    out: list[tuple[str, str, int, int, dict]] = [
        ("generate/self_touch", "self_touch", 1000, plan.self_touch_episodes, {})
    ]
    pencil = get_task("pencil")
    # Demonstrations on the training cells only (the paper's protocol); test cells are seen at rollout time.
    for i, cond in enumerate(c for c in pencil.conditions() if pencil.split(c) == "train"):
        label = "_".join(f"{k}{v}" for k, v in cond.items())
        out.append((f"generate/pencil/{label}", "pencil", 2000 + 100 * i, plan.pencil_demos_per_condition, cond))
    return out


def generate(plan: DemoPlan) -> None:
    """More demonstrations from the same simulated world, without real-time pacing."""
    from tasa_data.sim.cli import main as sim_main

    for part, name, seed, episodes, cond in _generate_batches(plan):
        root = plan.path("data", name)
        with _part(plan, part, [root / "meta" / "info.json"]) as todo:
            if not todo:
                continue
            # An episode depends only on its seed: a batch cut short is topped up from its first missing seed.
            have = {int(r.extra.get("seed", -1)) for r in _episodes(root, generated=True)}
            first = next((s for s in range(seed, seed + episodes) if s not in have), None)
            if first is None:
                continue
            _run(
                "tasa-sim",
                sim_main,
                [
                    "generate",
                    f"--root={root}",
                    f"--task={name}",
                    f"--episodes={seed + episodes - first}",
                    f"--steps={plan.self_touch_steps if name == 'self_touch' else plan.pencil_steps}",
                    f"--seed={first}",
                    "--log_level=WARNING",
                ]
                + [f"--condition.{k}={v}" for k, v in cond.items()],
            )


def show_data(plan: DemoPlan) -> None:
    """`tasa-dataset info` for both datasets (prints only: it runs every time)."""
    from tasa_data.datasets.cli import main as dataset_main

    for name in ("self_touch", "pencil"):
        _run("tasa-dataset", dataset_main, ["info", f"--root={plan.path('data', name)}"])


MOTION_RUNS = (("rt_only", "rt_only", "RT only"), ("rt_self", "rt_self", "RT+Self"))


def train(plan: DemoPlan) -> None:
    """Phase 1 (self-touch FCN), then phase 2 twice: RT only and RT+Self."""
    from tasa_data.policies.train_cli import main as train_main

    runs = plan.path("runs")
    common = ["--progress=false", "--log_level=WARNING"]
    selftouch = runs / "selftouch" / "pretrained_model"
    with _part(plan, "train/selftouch", [selftouch / "model.safetensors"]) as todo:
        if todo:
            shutil.rmtree(runs / "selftouch", ignore_errors=True)  # a run cut short is started afresh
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
    for name, variant, _ in MOTION_RUNS:
        with _part(plan, f"train/{name}", [runs / name / "pretrained_model" / "model.safetensors"]) as todo:
            if not todo:
                continue
            shutil.rmtree(runs / name, ignore_errors=True)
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
    plan.results["motion_ckpts"] = {label: runs / name / "pretrained_model" for name, _, label in MOTION_RUNS}


def evaluate(plan: DemoPlan) -> None:
    """Self-touch figure and metrics, rollouts, the success table, PCA and a Rerun recording."""
    from tasa_data.evaluation.demo_steps import DemoArtifacts, evaluation_pipeline

    results = plan.path("results")
    index = results / "artifacts.json"
    with _part(plan, "evaluate", [index]) as todo:
        if todo:
            shutil.rmtree(results, ignore_errors=True)
            arts = evaluation_pipeline(
                results,
                plan.path("data", "self_touch"),
                plan.results["selftouch_ckpt"],
                plan.results["motion_ckpts"],
                task_root=plan.path("data", "pencil"),
                trials=plan.trials,
                steps=plan.pencil_steps,
                progress=_say,
            )
            arts.save(index)
    arts = DemoArtifacts.load(index)
    missing = [name for name, p in arts.files.items() if not p.exists()]
    if missing:  # removed since: the next run does the evaluation again
        _marker(plan, "evaluate").unlink(missing_ok=True)
        raise DemoStepError(f"evaluation files missing: {', '.join(missing)}")
    plan.results["artifacts"] = arts


STEPS: list[Callable[[DemoPlan], None]] = [record, generate, show_data, train, evaluate]
STEP_NAMES = {"record": record, "generate": generate, "info": show_data, "train": train, "evaluate": evaluate}
# What `--from STEP` removes so that STEP is done again (generated episodes are not: an episode depends only on
# its seed, so the ones present are what generating again would write).
_REDO = {"record": ("data",), "train": ("runs",), "evaluate": ("results",)}


def step_name(step: Callable[[DemoPlan], None]) -> str:
    return next(k for k, v in STEP_NAMES.items() if v is step)


def resume_command(plan: DemoPlan, quick: bool, from_step: str | None = None) -> str:
    """The command that goes on with this run (from a step: does that step again)."""
    args = ["--out", str(plan.out)] + (["--quick"] if quick else []) + (["--from", from_step] if from_step else [])
    return f"make demo DEMO_ARGS={shlex.quote(shlex.join(args))}"


def _check_sizes(plan: DemoPlan) -> None:
    """An --out folder holds one run: refuse to mix a quick run with a full one (or other sizes)."""
    path = plan.path(MARKERS, "plan.json")
    if path.exists():
        try:
            before = json.loads(path.read_text(encoding="utf-8"))
        except ValueError:
            before = None
        if before is not None and before != plan.sizes():
            raise DemoStepError(
                f"{plan.out} holds a demo run of other sizes ({'quick' if before.get('trials') == 1 else 'full'}): "
                "add --fresh to start over there, or choose another --out"
            )
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(plan.sizes()) + "\n", encoding="utf-8")


def run(plan: DemoPlan, from_step: str | None = None, quick: bool | None = None) -> DemoPlan:
    """Every step in order, with its duration, skipping the parts already complete; returns the plan with the
    results filled in. from_step: skip the steps before it (they must be complete) and do it and the later
    ones again. Raises DemoStepError (after printing which step, why and how to resume) when a step fails."""
    quick = plan.trials == DemoPlan.quick(plan.out).trials if quick is None else quick
    if from_step is not None and from_step not in STEP_NAMES:
        raise DemoStepError(f"--from {from_step!r}: the steps are {', '.join(STEP_NAMES)}")
    _check_sizes(plan)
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
