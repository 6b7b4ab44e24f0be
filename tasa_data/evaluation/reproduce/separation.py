"""The paper's PCA: initial-step features of every trial of a task, case A (RT) against case B (RT + Self),
coloured by cell, with separation scores (silhouette on PC1-2 and on all dimensions, LDA cross-validated
accuracy)."""

from __future__ import annotations

import json
from pathlib import Path

from tasa_data.evaluation.reproduce.commands import say
from tasa_data.evaluation.reproduce.plan import ReproducePlan
from tasa_data.evaluation.reproduce.rollouts import rollout_root
from tasa_data.evaluation.reproduce.train import selftouch_ckpt


def pca_dir(plan: ReproducePlan, task: str) -> Path:
    return plan.path("results", "pca", task)


def pca_outputs(plan: ReproducePlan, task: str) -> list[Path]:
    return [pca_dir(plan, task) / "pca.json", pca_dir(plan, task) / "pca.png"]


def trials_for_pca(plan: ReproducePlan, task: str) -> Path:
    """The trials whose first frames are analysed: the RT+Self ones (every variant meets the same trials, and
    the first frame comes before the policy acts), else the first variant's."""
    variant = "rt_self" if "rt_self" in plan.variants else plan.variants[0]
    return rollout_root(plan, task, variant)


def task_pca(plan: ReproducePlan, task: str) -> None:
    """PCA figure and scores of one task's trials."""
    from tasa_data.evaluation.pca_eval import pca_analysis
    from tasa_data.evaluation.policy_io import load_selftouch_predictor

    out = pca_dir(plan, task)
    out.mkdir(parents=True, exist_ok=True)
    report = pca_analysis(trials_for_pca(plan, task), load_selftouch_predictor(selftouch_ckpt(plan)), out / "pca.png")
    (out / "pca.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    for c in report["cases"]:
        say(
            f"  {task} {c['case']}: silhouette {c['silhouette_pca']:.3f} (PC1-2), {c['silhouette_full']:.3f} "
            f"(all dims), LDA CV accuracy {c['cv_accuracy']:.3f} over {c['n_points']} trials"
        )


def nuisance_path(plan: ReproducePlan, task: str) -> Path:
    return plan.path("results", "grip", f"{task}.json")


def task_grip(plan: ReproducePlan, task: str) -> None:
    """Whether the grip varies between trials and s_hat follows it (`grip_nuisance`), at frame 0 and over 2 s."""
    from tasa_data.evaluation.grip_nuisance import grip_nuisance
    from tasa_data.evaluation.policy_io import load_selftouch_predictor

    predictor = load_selftouch_predictor(selftouch_ckpt(plan))
    root = trials_for_pca(plan, task)
    report = {"first_frame": grip_nuisance(root, predictor, frames=1), "first_2s": grip_nuisance(root, predictor, 20)}
    path = nuisance_path(plan, task)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    tmp.replace(path)
    for when, rep in report.items():
        for tip, f in rep["tips"].items():
            say(
                f"  {task} {when} {tip}: grip CV {f['grip_cv']:.3f}, condition share {f['condition_share']:.2f}, "
                f"s_hat tracks grip r {f['s_hat_tracks_grip_r']:.2f}"
            )
