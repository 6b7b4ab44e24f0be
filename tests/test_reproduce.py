"""`tasa-eval reproduce`: the paper's whole protocol as one resumable command (quick size end to end), and its
sizes (the demo size fits `make demo`'s budget with n >= 10 in every cell of its table)."""

from __future__ import annotations

import json
import re
import shutil

import pytest

from tasa_data.evaluation import cli as eval_cli
from tasa_data.evaluation.reproduce import rollouts
from tasa_data.evaluation.reproduce.plan import DEMO_PENCIL_CELLS, plan_for
from tasa_data.evaluation.reproduce.steps import protocol


def test_the_demo_size_rolls_out_ten_trials_per_cell_and_every_variant(tmp_path):
    plan = plan_for("demo", tmp_path)
    assert list(plan.tasks) == ["pencil"] and plan.variants == ("rt_only", "rt_self", "rt_ext")
    pencil = plan.tasks["pencil"]
    assert pencil.trials >= 10
    cells = pencil.rollout_cells("pencil")
    assert len(cells) == len(DEMO_PENCIL_CELLS)
    from tasa_data.datasets.tasks import get_task

    splits = {get_task("pencil").split(c) for c in cells}
    assert splits == {"train", "test"}  # the demo's table shows generalisation too
    assert len(pencil.train_cells("pencil")) == 9  # demonstrations on every training cell, as the paper


def test_the_full_size_is_the_papers_protocol(tmp_path):
    plan = plan_for("full", tmp_path)
    assert (plan.self_touch_episodes, plan.self_touch_steps) == (200, 400)
    assert {t: len(s.rollout_cells(t)) for t, s in plan.tasks.items()} == {"clip": 6, "coin": 9, "pencil": 25}
    assert {t: len(s.train_cells(t)) for t, s in plan.tasks.items()} == {"clip": 4, "coin": 6, "pencil": 9}
    assert all(s.trials == 10 for s in plan.tasks.values())
    names = [s.name for s in protocol(plan)]
    assert len(names) == len(set(names))  # one marker per step
    assert names[-1] == "evaluate/totals"
    # Task by task after the FCN, the paper's main task first: each task's policies, then their evaluation.
    first = names.index("evaluate/selftouch") + 1
    assert names[first : first + 3] == ["train/pencil/rt_only", "train/pencil/rt_self", "train/pencil/rt_ext"]
    assert names.index("evaluate/grip/pencil") < names.index("train/clip/rt_only")


def test_the_preset_reaches_every_simulated_step_and_names_the_run(tmp_path, monkeypatch):
    from tasa_data.cli import CliError
    from tasa_data.evaluation.reproduce import generate
    from tasa_data.evaluation.reproduce.cli import ReproduceConfig, build_plan, resume_command

    cfg = ReproduceConfig(out=str(tmp_path), quick=True, preset="varied_grip")
    plan = build_plan(cfg)
    assert plan.preset == "varied_grip" and plan.sizes()["preset"] == "varied_grip"
    assert "--preset=varied_grip" in resume_command(cfg)
    # A default run's sizes are what they were before the option, so its plan.json still names the same run.
    assert "preset" not in build_plan(ReproduceConfig(out=str(tmp_path), quick=True)).sizes()
    seen = []
    monkeypatch.setattr(generate, "run_command", lambda name, fn, args: seen.append(args))
    generate.generate_self_touch(plan)
    assert "--preset=varied_grip" in seen[0]
    with pytest.raises(CliError, match="preset"):
        build_plan(ReproduceConfig(out=str(tmp_path), quick=True, preset="windy"))


def test_demonstrations_per_cell_override_every_task_and_the_resume_command(tmp_path):
    from tasa_data.cli import CliError
    from tasa_data.evaluation.reproduce.cli import ReproduceConfig, build_plan, resume_command

    cfg = ReproduceConfig(out=str(tmp_path), tasks=["coin"], motion_epochs=1000, demos_per_cell=30)
    plan = build_plan(cfg)
    assert list(plan.tasks) == ["coin"]
    assert plan.tasks["coin"].demos_per_cell == 30 and plan.tasks["coin"].motion_epochs == 1000
    assert "--demos_per_cell=30" in resume_command(cfg)
    assert build_plan(ReproduceConfig(out=str(tmp_path))).tasks["coin"].demos_per_cell == 10
    with pytest.raises(CliError, match="demos_per_cell"):
        build_plan(ReproduceConfig(out=str(tmp_path), demos_per_cell=-1))


def test_bare_boolean_flags_are_switched_on():
    argv = eval_cli.bare_flags(["--out", "x", "--quick", "--fresh"], eval_cli.ReproduceConfig)
    assert argv == ["--out", "x", "--quick=true", "--fresh=true"]


def _run(out, capsys, *extra: str) -> tuple[int, str]:
    rc = eval_cli.main(["reproduce", "--out", str(out), "--quick", *extra])
    captured = capsys.readouterr()
    return rc, captured.out + captured.err


@pytest.mark.e2e
def test_quick_reproduce_writes_the_report_and_resumes_after_a_failure(tmp_path, monkeypatch, capsys):
    out = tmp_path / "paper"
    real_trials = rollouts.run_trials

    def crashing_trials(plan, task, variant):
        if variant == "rt_self":  # killed half-way: a partial dataset (here: another's trials) and no marker
            shutil.copytree(rollouts.rollout_root(plan, task, "rt_only"), rollouts.rollout_root(plan, task, variant))
            raise RuntimeError("killed (a stub)")
        real_trials(plan, task, variant)

    monkeypatch.setattr(rollouts, "run_trials", crashing_trials)
    rc, text = _run(out, capsys)
    assert rc == 2
    assert "step 'evaluate/rollout/pencil/rt_self' FAILED" in text and "killed (a stub)" in text
    assert f"resume with:  tasa-eval reproduce --out={out} --size=quick" in text
    markers = {p.stem for p in (out / ".reproduce").glob("*.json")}
    assert "train--pencil--rt_ext" in markers and "evaluate--rollout--pencil--rt_only" in markers
    assert "evaluate--rollout--pencil--rt_self" not in markers
    assert not list((out / ".reproduce").glob("*.tmp"))  # markers are renamed into place

    # The resume skips every finished step and does the failed one and the later ones.
    monkeypatch.setattr(rollouts, "run_trials", real_trials)
    rc, text = _run(out, capsys)
    assert rc == 0, text
    for done in ("generate/self_touch", "train/selftouch", "train/pencil/rt_self", "evaluate/rollout/pencil/rt_only"):
        assert re.search(rf"\] {re.escape(done)}: .*: complete, skipped", text), done
    assert "evaluate/rollout/pencil/rt_self done in" in text and "evaluate/totals done in" in text

    report = (out / "report.md").read_text(encoding="utf-8")
    assert "size: **quick**" in report and "load average" in report and "| **total** |" in report
    # The success table in the paper's layout (angle rows, diameter columns, the variants side by side).
    assert "| angle \\ diameter | RT only: 0.7 |" in report and "RT+Self: 0.9 (t)" in report
    assert re.search(r"\| -20 \| \d/2 \| \d/2 \|", report)
    assert re.search(r"Fisher exact \(RT only vs RT\+Self, two-sided\): p = [\d.e-]+", report)
    assert re.search(r"\| \*\*all tasks\*\* \| \d/4 = \d+% \[\d+-\d+%\]", report)
    # Each training run with its optimiser steps and whether its loss had flattened.
    assert re.search(r"\| self-touch FCN \| \d+ \| \d+ \| \d+ \| \d+ \| \d\.\d{5} \| ", report)
    assert re.search(r"\| pencil RT\+Self \| \d+ \| \d+ \| \d+ \| \d+ \| \d\.\d{5} \| ", report)
    # r per tip (summed trace, all channels, Fz) and the PCA separation scores.
    assert re.search(r"\| index_tip \| -?\d\.\d{3} \[", report) and re.search(r"\| thumb_tip \| -?\d\.\d{3} \[", report)
    assert re.search(r"\| pencil \| Case A \(RT\) \| 4 \| 2 \| -?\d\.\d{3} \|", report)
    assert re.search(r"\| pencil \| Case B \(RT \+ Self\) \| 4 \| 2 \| -?\d\.\d{3} \|", report)
    # The grip-spread analysis of the RT+Self premise, at the first frame and over the first 2 s, per tip.
    assert re.search(r"\| pencil \| first frame \| index \| 4 \| 2 \| \d\.\d{3} \|", report)
    assert re.search(r"\| pencil \| first 2s \| thumb \| 4 \| 2 \| \d\.\d{3} \|", report)
    for figure in (
        "results/selftouch/selftouch.png",
        "results/tables/pencil/success_table.png",
        "results/pca/pencil/pca.png",
    ):
        assert f"]({figure})" in report and (out / figure).stat().st_size > 0
    summary = json.loads((out / "results/tables/pencil/success_table.json").read_text())
    # The partial dataset was replaced, not added to.
    assert summary["policies"]["RT+Self"]["total"]["n"] == 4

    # A third run has nothing left to do; a run of another size there is refused.
    rc, text = _run(out, capsys)
    assert rc == 0 and text.count("complete, skipped") == len(protocol(plan_for("quick", out)))
    assert "ran 0 of" in (out / "report.md").read_text(encoding="utf-8")
    rc = eval_cli.main(["reproduce", f"--out={out}", "--size=demo"])
    assert rc == 2 and "holds a run of other sizes (quick)" in capsys.readouterr().err


def test_a_step_that_runs_forces_the_later_steps_of_its_phase_and_the_later_phases_only(tmp_path):
    from tasa_data.evaluation.reproduce.markers import Markers
    from tasa_data.evaluation.reproduce.runner import StepRunner
    from tasa_data.evaluation.reproduce.steps import Step

    ran: list[str] = []

    def step(name: str) -> Step:
        out = tmp_path / name.replace("/", "_")

        def run(plan) -> None:
            ran.append(name)
            out.write_text("done")

        return Step(name, name, run, [out])

    steps = [step(n) for n in ("train/a", "evaluate/a", "train/b", "evaluate/b")]
    plan = plan_for("quick", tmp_path / "run")
    markers = Markers(tmp_path / "markers", plan.sizes(), say=lambda _: None)
    StepRunner(plan, markers).run(steps)
    assert ran == ["train/a", "evaluate/a", "train/b", "evaluate/b"]

    # Redoing an evaluation leaves the later training alone; redoing a training redoes every later step.
    ran.clear()
    markers.forget("evaluate/a")
    StepRunner(plan, markers).run(steps)
    assert ran == ["evaluate/a", "evaluate/b"]
    ran.clear()
    markers.forget("train/a")
    StepRunner(plan, markers).run(steps)
    assert ran == ["train/a", "evaluate/a", "train/b", "evaluate/b"]
