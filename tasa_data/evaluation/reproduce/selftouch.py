"""Phase 1's evaluation: r per tip on the held-out self-touch episodes (summed trace, all channels, Fz) with
bootstrap intervals, the error statistics, and the paper's RT / Self / Error figure."""

from __future__ import annotations

from pathlib import Path

from tasa_data.evaluation.reproduce.commands import say
from tasa_data.evaluation.reproduce.generate import self_touch_root
from tasa_data.evaluation.reproduce.plan import ReproducePlan
from tasa_data.evaluation.reproduce.train import selftouch_ckpt


def selftouch_dir(plan: ReproducePlan) -> Path:
    return plan.path("results", "selftouch")


def selftouch_outputs(plan: ReproducePlan) -> list[Path]:
    return [selftouch_dir(plan) / "selftouch_metrics.json", selftouch_dir(plan) / "selftouch.png"]


def evaluate_selftouch(plan: ReproducePlan) -> None:
    """Metrics and figure of the trained FCN on the self-touch test split."""
    from tasa_data.evaluation.plots import plot_selftouch
    from tasa_data.evaluation.policy_io import load_selftouch_predictor
    from tasa_data.evaluation.selftouch_eval import evaluate_selftouch as evaluate
    from tasa_data.evaluation.selftouch_eval import format_summary, pick_episodes, write_report
    from tasa_data.hand import HandProfile

    out = selftouch_dir(plan)
    predictor = load_selftouch_predictor(selftouch_ckpt(plan))
    report, episodes = evaluate(self_touch_root(plan), predictor, n_boot=plan.n_boot)
    profile = HandProfile.from_dict(report["profile"])
    png = plot_selftouch(pick_episodes(episodes, []), profile, out / "selftouch.png", fps=report["fps"])
    report["figure"] = str(png)
    report["policy"] = str(selftouch_ckpt(plan))
    write_report(report, out / "selftouch_metrics.json")
    say(format_summary(report))
