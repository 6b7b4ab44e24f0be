"""Does the hand's own grip vary from trial to trial, and does the self-touch prediction follow it?

The paper's case for RT + Self: the raw tactile of a pinch mixes the operator's own pinch force, which varies
between trials, with the touch of the object, which tells the conditions apart; the predicted self-touch
s_hat (from joints and command) follows the first, so adding it lets the policy discount it. This measures
the premise on a task's trials, at the first frame (the frame the PCA uses) or averaged over the first
`frames` frames (20: the first 2 s, while the policy already acts):

- `grip_cv`: trial-to-trial spread of the summed tactile per tip within a cell (std / mean, mean over cells);
- `condition_share`: the share of the summed tactile's variance that lies between cells (eta squared);
- `s_hat_tracks_grip_r`: within cells (cell means removed), Pearson r between the summed s_hat and the summed
  tactile per tip: near 0 means s_hat does not follow the trial-to-trial grip, so it has nothing to discount;
- `s_hat_within_std_ratio`: within-cell std of summed s_hat over that of the summed tactile.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from tasa_data.hand import DEFAULT_PROFILE, HandProfile

Predictor = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _within(values: np.ndarray, labels: Sequence[str] | np.ndarray) -> np.ndarray:
    """values (N, k) less the mean of each row's cell."""
    out = np.asarray(values, dtype=np.float64).copy()
    labs = np.asarray(labels)
    for lab in np.unique(labs):
        m = labs == lab
        out[m] -= out[m].mean(axis=0)
    return out


def grip_statistics(
    tactile_sum: np.ndarray, s_hat_sum: np.ndarray, labels: Sequence[str], tips: Sequence[str]
) -> dict[str, dict[str, float]]:
    """The four figures per tip from (N, tips) summed tactile and summed s_hat, one row per trial."""
    t = np.asarray(tactile_sum, dtype=np.float64)
    s = np.asarray(s_hat_sum, dtype=np.float64)
    labs = np.asarray(labels)
    cells = np.unique(labs)
    t_in, s_in = _within(t, labs), _within(s, labs)
    out: dict[str, dict[str, float]] = {}
    for j, tip in enumerate(tips):
        cv = [t[labs == c, j].std() / abs(t[labs == c, j].mean()) for c in cells if abs(t[labs == c, j].mean()) > 0]
        total = ((t[:, j] - t[:, j].mean()) ** 2).sum()
        within = (t_in[:, j] ** 2).sum()
        denom = np.sqrt((t_in[:, j] ** 2).sum() * (s_in[:, j] ** 2).sum())
        out[tip] = {
            "grip_cv": float(np.mean(cv)) if cv else float("nan"),
            "condition_share": float(1.0 - within / total) if total > 0 else float("nan"),
            "s_hat_tracks_grip_r": float((t_in[:, j] * s_in[:, j]).sum() / denom) if denom > 0 else float("nan"),
            "s_hat_within_std_ratio": float(s_in[:, j].std() / t_in[:, j].std()) if t_in[:, j].std() > 0 else 0.0,
        }
    return out


def grip_nuisance(
    root: str | Path, predictor: Predictor, frames: int = 1, profile: HandProfile = DEFAULT_PROFILE
) -> dict:
    """The figures of one task's trial dataset over its first `frames` frames, per tip, with the counts."""
    from tasa_data.datasets.loading import load_episodes
    from tasa_data.evaluation.pca_eval import condition_labels

    arrays = load_episodes(root, split=None)
    task = arrays.records[0].task if arrays.records and arrays.records[0] is not None else ""
    labels = condition_labels(arrays.records, task)
    n_tips = len(profile.active_fingers)
    tactile_sum, s_hat_sum = [], []
    for k in range(arrays.num_episodes):
        sl = arrays.episode_slice(k)
        state, tactile, action = arrays.state[sl], arrays.tactile[sl], arrays.action[sl]
        n = min(frames, len(state))
        s_hat = np.asarray(predictor(state[:n], action[:n]), dtype=np.float64).mean(axis=0)
        tactile_sum.append(np.asarray(tactile[:n], dtype=np.float64).mean(axis=0).reshape(n_tips, -1).sum(axis=1))
        s_hat_sum.append(s_hat.reshape(n_tips, -1).sum(axis=1))
    figures = grip_statistics(np.stack(tactile_sum), np.stack(s_hat_sum), labels, profile.active_fingers)
    return {
        "dataset": str(root),
        "task": task,
        "frames": frames,
        "trials": int(arrays.num_episodes),
        "cells": len(set(labels)),
        "tips": figures,
    }
