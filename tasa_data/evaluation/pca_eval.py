"""The paper's PCA analysis from a task dataset: initial-step features per trial, case A vs case B, scores, figure."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from tasa_data.datasets.tasks import get_task
from tasa_data.evaluation.pca import analyse_case, initial_features
from tasa_data.evaluation.plots import plot_pca

Predictor = Callable[[np.ndarray, np.ndarray], np.ndarray]


class PcaEvalError(ValueError):
    """The dataset cannot give the PCA asked for (no episodes, no conditions, step past the end)."""


def condition_labels(records: Sequence, task_name: str, colour_by: str = "") -> list[str]:
    """A label per episode: the full condition, or one axis of it (`colour_by="diameter"`)."""
    task = get_task(task_name)
    labels = []
    for r in records:
        if r is None:
            raise PcaEvalError("an episode has no sidecar record, so its condition is unknown")
        if colour_by:
            task.axis(colour_by)  # raises naming the valid axes
            labels.append(f"{colour_by}={r.condition[colour_by]}")
        else:
            labels.append(task.condition_label(r.condition))
    return labels


def pca_analysis(
    root: str | Path,
    predictor: Predictor | None,
    out_png: str | Path,
    split: str | None = None,
    step: int = 0,
    colour_by: str = "",
    folds: int = 5,
    seed: int = 0,
) -> dict:
    """Case A ([q_0, T_0]) and, with a self-touch predictor, case B ([q_0, s_hat_0, T_0]); figure and scores."""
    from tasa_data.datasets.loading import load_episodes

    arrays = load_episodes(root, split=split)
    if arrays.num_episodes < 2:
        raise PcaEvalError(f"{root} has {arrays.num_episodes} episodes in split {split or 'all'}: PCA needs several")
    task_name = arrays.records[0].task if arrays.records[0] is not None else arrays.info.get("task", "")
    if not get_task(task_name).axes:
        raise PcaEvalError(f"task {task_name!r} has no conditions to separate; run the PCA on an object task")
    labels = condition_labels(arrays.records, task_name, colour_by)
    feats_a, feats_b = [], []
    for k in range(arrays.num_episodes):
        sl = arrays.episode_slice(k)
        if step >= int(arrays.lengths[k]):
            raise PcaEvalError(f"--step={step} is past the end of episode {int(arrays.episode_index[k])}")
        state, tactile, action = arrays.state[sl], arrays.tactile[sl], arrays.action[sl]
        feats_a.append(initial_features(state, tactile, step=step))
        if predictor is not None:
            s_hat = predictor(state[: step + 1], action[: step + 1])
            feats_b.append(initial_features(state, tactile, s_hat, step=step))
    cases = [analyse_case("Case A (RT)", np.stack(feats_a), labels, folds=folds, seed=seed)]
    if feats_b:
        cases.append(analyse_case("Case B (RT + Self)", np.stack(feats_b), labels, folds=folds, seed=seed))
    plot_pca(cases, out_png, title=f"{task_name}: PCA of initial-step features (step {step}), one point per trial")
    return {
        "dataset": str(root),
        "task": task_name,
        "split": split or "all",
        "step": step,
        "colour_by": colour_by or "condition",
        "figure": str(out_png),
        "cases": [c.to_dict() for c in cases],
    }
