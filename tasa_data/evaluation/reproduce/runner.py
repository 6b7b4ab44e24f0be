"""Runs the protocol's steps in order with progress, timing and resuming, then writes the report.

Each step is skipped when its completion marker says it finished in a run of the same sizes and its outputs
are still there. Once a step has run, every later step of its phase and of the later phases runs too (its
inputs may have changed; an evaluation that ran changes no training input). A failed step
prints which step, why and the command that resumes; the steps that finished stay finished.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Sequence
from pathlib import Path

from tasa_data.evaluation.reproduce.commands import ReproduceError, say
from tasa_data.evaluation.reproduce.markers import IncompletePartError, Markers, claim_folder
from tasa_data.evaluation.reproduce.plan import ReproducePlan
from tasa_data.evaluation.reproduce.steps import PHASES, Step, protocol

MARKERS = ".reproduce"


class StepRunner:
    """The steps of one run: `markers` decides what is complete; once a step has run, the later steps of its
    phase and of the later phases are forced (`forced_from`: the first phase forced)."""

    def __init__(self, plan: ReproducePlan, markers: Markers, resume_hint: str = "") -> None:
        self.plan = plan
        self.markers = markers
        self.resume_hint = resume_hint
        self.forced_from: int | None = None
        self.ran: list[str] = []
        self.started = time.time()  # when this invocation began (the demo's report times the whole run)

    def is_forced(self, step: Step) -> bool:
        return self.forced_from is not None and PHASES.index(step.phase) >= self.forced_from

    def run(self, steps: Sequence[Step], label: str = "reproduce") -> None:
        total = len(steps)
        for i, step in enumerate(steps, start=1):
            if self.is_forced(step) and not self.markers.check_only:
                self.markers.forget(step.name)
            head = f"[{label} {i}/{total}] {step.name}: {step.title}"
            if self.markers.complete(step.name, step.outputs):
                say(f"{head}: complete, skipped")
                continue
            if self.markers.check_only:
                raise IncompletePartError(f"{step.name} is not complete: resume without --from to do it first")
            say(f"\n{head}")
            t0 = time.monotonic()
            try:
                with self.markers.part(step.name, step.outputs) as todo:
                    if todo:
                        phase = PHASES.index(step.phase)
                        self.forced_from = phase if self.forced_from is None else min(self.forced_from, phase)
                        step.run(self.plan)
            except Exception as e:
                say(f"[{label} {i}/{total}] step {step.name!r} FAILED after {time.monotonic() - t0:.0f} s: {e}")
                if self.resume_hint:
                    say(f"resume with:  {self.resume_hint}  (the finished steps are skipped)")
                raise ReproduceError(f"step {step.name!r} failed: {e}") from e
            self.ran.append(step.name)
            # The load when the step ended, for the report's machine section.
            m = self.markers.read(step.name) or {}
            self.markers.mark(step.name, step.outputs, wall_s=m.get("wall_s", 0.0), load=os.getloadavg())
            say(f"[{label} {i}/{total}] {step.name} done in {time.monotonic() - t0:.0f} s")


def check_sizes(plan: ReproducePlan, folder: Path) -> None:
    """An output folder holds one run: refuse to mix sizes there (the markers would redo everything)."""
    before = claim_folder(folder / "plan.json", plan.sizes())
    if before is not None:
        raise ReproduceError(
            f"{plan.out} holds a run of other sizes ({before.get('size', '?')}): add --fresh to start over "
            "there, or choose another --out"
        )


def redo_from(plan: ReproducePlan, markers: Markers, phase: str) -> None:
    """Forget the markers of `phase` and the later phases, so that they are done again."""
    if phase not in PHASES:
        raise ReproduceError(f"--redo={phase!r}: the phases are {', '.join(PHASES)}")
    later = PHASES[PHASES.index(phase) :]
    for step in protocol(plan):
        if step.phase in later:
            markers.forget(step.name)
    if phase != "generate":
        for folder in {"train": ("runs", "results"), "evaluate": ("results",)}[phase]:
            shutil.rmtree(plan.path(folder), ignore_errors=True)


def run(plan: ReproducePlan, redo: str = "", resume_hint: str = "") -> Path:
    """The whole protocol into plan.out, then report.md; returns the report's path."""
    from tasa_data.evaluation.reproduce.report import RunInfo, write_report

    folder = plan.path(MARKERS)
    check_sizes(plan, folder)
    markers = Markers(folder, plan.sizes(), say=say)
    if redo:
        redo_from(plan, markers, redo)
    info = RunInfo.start(plan)
    steps = protocol(plan)
    say(f"reproduce ({plan.size}): {len(steps)} steps into {plan.out}")
    runner = StepRunner(plan, markers, resume_hint)
    runner.run(steps)
    report = write_report(plan, markers, steps, info.finish(runner.ran))
    say(
        f"\nreproduce finished in {info.wall_s:.0f} s (all steps, this run and earlier ones: "
        f"{sum((markers.read(s.name) or {}).get('wall_s', 0.0) for s in steps):.0f} s); report: {report}"
    )
    return report
