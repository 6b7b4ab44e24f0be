"""`make demo` resumes: parts with a completion marker and their outputs are skipped, a failed step says which,
why and the command that resumes, and `--from STEP` does STEP and the later steps again (the real steps are
replaced by stubs that write one file per part: the whole pipeline takes minutes)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from tasa_data import demo
from tasa_data.demo import DemoPlan, DemoStepError


class Stubs:
    """Five stub steps named as the demo's, each with one or two parts writing one file each."""

    def __init__(self, fail_in: str | None = None) -> None:
        self.calls: list[str] = []
        self.fail_in = fail_in

    def _step(self, name: str, parts: tuple[str, ...]):
        def step(plan: DemoPlan) -> None:
            for part in parts:
                out = plan.path(name if name in ("runs", "results") else "data", f"{part.replace('/', '_')}.txt")
                with demo._part(plan, part, [out]) as todo:
                    if not todo:
                        continue
                    self.calls.append(part)
                    if part == self.fail_in:
                        demo._run("tasa-sim", _failing_main, ["generate", "--episodes=3"])
                    out.parent.mkdir(parents=True, exist_ok=True)
                    out.write_text(part)

        step.__doc__ = f"the {name} stub"
        return step

    def install(self, monkeypatch) -> None:
        steps = {
            "record": self._step("data", ("record/self_touch", "record/pencil")),
            "generate": self._step("data", ("generate/self_touch", "generate/pencil")),
            "info": demo.show_data,
            "train": self._step("runs", ("train/selftouch",)),
            "evaluate": self._step("results", ("evaluate",)),
        }
        monkeypatch.setattr(demo, "show_data", lambda plan: self.calls.append("info"))
        steps["info"] = demo.show_data
        monkeypatch.setattr(demo, "STEP_NAMES", steps)
        monkeypatch.setattr(demo, "STEPS", list(steps.values()))


def _failing_main(args: list[str]) -> int:
    print("tasa-sim: error: the world did not start (a stub)", file=sys.stderr)
    return 2


def test_a_failed_step_says_which_why_and_how_to_resume_and_the_rerun_skips_what_is_done(tmp_path, monkeypatch, capsys):
    plan = DemoPlan.quick(tmp_path / "out")
    stubs = Stubs(fail_in="generate/pencil")
    stubs.install(monkeypatch)
    with pytest.raises(DemoStepError, match="step 'generate' failed"):
        demo.run(plan)
    out = capsys.readouterr().out
    assert "step 'generate' FAILED" in out and "tasa-sim: error: the world did not start (a stub)" in out
    resume = f"make demo DEMO_ARGS='--out {plan.out} --quick'"
    assert f"resume with:  {resume}" in out
    assert f"make demo DEMO_ARGS='--out {plan.out} --quick --from generate'" in out
    assert stubs.calls == ["record/self_touch", "record/pencil", "generate/self_touch", "generate/pencil"]
    markers = sorted(p.name for p in plan.path(demo.MARKERS).iterdir())
    assert markers == ["generate--self_touch.json", "plan.json", "record--pencil.json", "record--self_touch.json"]

    # The resume does only what was left, and a third run nothing but the info step.
    stubs.calls.clear()
    stubs.fail_in = None
    demo.run(plan)
    assert stubs.calls == ["generate/pencil", "info", "train/selftouch", "evaluate"]
    assert "record/self_touch: complete, skipped" in capsys.readouterr().out
    stubs.calls.clear()
    demo.run(plan)
    assert stubs.calls == ["info"]
    assert not list(plan.path(demo.MARKERS).glob("*.tmp"))  # markers are renamed into place

    # A part whose output went missing is done again, even with its marker there.
    plan.path("data", "record_pencil.txt").unlink()
    stubs.calls.clear()
    demo.run(plan)
    assert stubs.calls == ["record/pencil", "info"]


def test_from_step_checks_the_earlier_steps_and_does_that_step_and_the_later_ones_again(tmp_path, monkeypatch, capsys):
    plan = DemoPlan.quick(tmp_path / "out")
    stubs = Stubs()
    stubs.install(monkeypatch)
    demo.run(plan)
    stubs.calls.clear()
    assert demo.main(["--out", str(plan.out), "--quick", "--from", "train"]) == 0
    assert stubs.calls == ["train/selftouch", "evaluate"]  # info is skipped too: it comes before train

    # --from a step whose earlier steps are not complete refuses, naming the part to do first.
    plan.path("data", "generate_pencil.txt").unlink()
    stubs.calls.clear()
    capsys.readouterr()
    assert demo.main(["--out", str(plan.out), "--quick", "--from", "evaluate"]) == 1
    err = capsys.readouterr().err
    assert "generate/pencil is not complete: resume without --from" in err and stubs.calls == []
    assert plan.path("results", "evaluate.txt").exists()  # refused before anything was removed

    # An --out folder holds one run: a full run there is refused instead of mixing sizes.
    assert demo.main(["--out", str(plan.out)]) == 1
    assert "holds a demo run of other sizes (quick)" in capsys.readouterr().err


def test_the_makefile_resumes_by_default_and_fresh_is_asked_for():
    text = (Path(__file__).resolve().parents[1] / "Makefile").read_text()
    demo_line = next(ln for ln in text.splitlines() if "tasa_data.demo" in ln)
    assert "--fresh" not in demo_line and "$(DEMO_ARGS)" in demo_line
