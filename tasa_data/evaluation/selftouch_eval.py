"""Self-touch evaluation on held-out episodes: r on self-contact segments, error statistics, the paper's figure.

`evaluate_selftouch` reads the test split, asks a predictor for the self-touch tactile of each episode,
finds self-contact segments (from the simulator's ground truth when the dataset has it, else from the
data), and returns every number as one JSON-ready dict; `tasa-eval selftouch` writes it and the figure.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from tasa_data.evaluation.metrics import (
    SelfTouchEpisode,
    average_force,
    contact_mask_from_data,
    contact_mask_from_ground_truth,
    noise_threshold,
    selftouch_metrics,
)
from tasa_data.hand import DEFAULT_PROFILE, HandProfile

log = logging.getLogger(__name__)

# (state (T, n_joints), action (T, n_joints)) -> predicted self-touch tactile (T, n_tactile), one episode
Predictor = Callable[[np.ndarray, np.ndarray], np.ndarray]
CONTACT_SOURCES = ("auto", "ground_truth", "data")


class SelfTouchEvalError(ValueError):
    """The dataset or the options do not allow the evaluation; the message says what to change."""


def predict_selftouch_for_arrays(policy_path: str | Path, state: np.ndarray, action: np.ndarray) -> np.ndarray:
    """Predicted self-touch (T, n_tactile) for one episode from a trained self-touch checkpoint."""
    from tasa_data.evaluation.policy_io import load_selftouch_predictor

    return load_selftouch_predictor(policy_path)(state, action)


def evaluate_selftouch(
    root: str | Path,
    predictor: Predictor,
    split: str = "test",
    contact: str = "auto",
    threshold: float | None = None,
    min_len: int = 3,
    n_boot: int = 1000,
    seed: int = 0,
    profile: HandProfile | None = None,
) -> tuple[dict, list[SelfTouchEpisode]]:
    """Metrics of `predictor` on the `split` episodes of the dataset at `root`, and the evaluated episodes."""
    from tasa_data.datasets.loading import load_episodes
    from tasa_data.datasets.sidecar import load_ground_truth

    if contact not in CONTACT_SOURCES:
        raise SelfTouchEvalError(f"contact source {contact!r}: choose one of {', '.join(CONTACT_SOURCES)}")
    arrays = load_episodes(root, split=split)
    if arrays.num_episodes == 0:
        raise SelfTouchEvalError(f"{root} has no {split} episodes: check the sidecar's split labels")
    profile = profile or arrays.profile() or DEFAULT_PROFILE
    if arrays.n_tactile != profile.n_tactile:
        raise SelfTouchEvalError(
            f"{root} has {arrays.n_tactile} tactile values per frame; the hand profile expects {profile.n_tactile}"
        )
    # One data-driven threshold per tip for the whole split: pooled quiet frames give a steadier noise floor.
    if threshold is None:
        pooled = average_force(arrays.tactile, profile)
        thresholds = [noise_threshold(pooled[:, i]) for i in range(profile.n_tips)]
    else:
        thresholds = [threshold] * profile.n_tips
    episodes: list[SelfTouchEpisode] = []
    sources = set()
    for k in range(arrays.num_episodes):
        sl = arrays.episode_slice(k)
        ep_index = int(arrays.episode_index[k])
        rt = arrays.tactile[sl].astype(np.float64)
        pred = np.asarray(predictor(arrays.state[sl], arrays.action[sl]), dtype=np.float64)
        if pred.shape != rt.shape:
            raise SelfTouchEvalError(
                f"the self-touch predictor returned {pred.shape} for episode {ep_index}, expected {rt.shape}"
            )
        gt = load_ground_truth(root, ep_index) if contact in ("auto", "ground_truth") else {}
        if gt:
            mask = contact_mask_from_ground_truth(gt, profile, rt.shape[0])
            source = "ground_truth"
        elif contact == "ground_truth":
            raise SelfTouchEvalError(
                f"episode {ep_index} of {root} has no simulator ground truth; use --contact=data or auto"
            )
        else:
            mask = contact_mask_from_data(rt, profile, thresholds, min_len=min_len)
            source = "data"
        sources.add(source)
        episodes.append(SelfTouchEpisode(ep_index, rt, pred, mask, source))
    per_tip = selftouch_metrics(episodes, profile, n_boot=n_boot, seed=seed)
    report = {
        "dataset": str(root),
        "split": split,
        "fps": float(arrays.info.get("fps", 10)),
        "profile": profile.to_dict(),
        "n_episodes": len(episodes),
        "n_frames": int(sum(e.rt.shape[0] for e in episodes)),
        "contact_source": sorted(sources),
        "contact_threshold_au": None if "data" not in sources else [float(t) for t in thresholds],
        "units": "a.u. (baseline-subtracted counts); traces are mean taxel |F| per tip",
        "tips": per_tip,
    }
    return report, episodes


def pick_episodes(episodes: Sequence[SelfTouchEpisode], wanted: Sequence[int], count: int = 2) -> list:
    """The episodes to plot: those asked for, else the `count` with the most self-contact."""
    if wanted:
        by_index = {e.episode_index: e for e in episodes}
        missing = [w for w in wanted if w not in by_index]
        if missing:
            raise SelfTouchEvalError(f"episodes {missing} are not in the evaluated split; have {sorted(by_index)}")
        return [by_index[w] for w in wanted]
    return sorted(episodes, key=lambda e: -int(e.contact.sum()))[:count]


def write_report(report: dict, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2, allow_nan=True) + "\n", encoding="utf-8")
    return path


def format_summary(report: dict) -> str:
    """A few lines for the terminal: r per tip with intervals, typical/peak error vs contact."""
    lines = [
        f"self-touch on {report['n_episodes']} {report['split']} episodes ({report['n_frames']} frames), "
        f"contact from {'+'.join(report['contact_source'])}"
    ]
    for tip, m in report["tips"].items():
        parts = []
        for key, label in (("r_sum", "sum"), ("r_all", "all ch"), ("r_fz", "Fz")):
            r = m[key]
            parts.append(f"r_{label} {r['r']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}]")
        e = m["error"]
        lines.append(f"  {tip}: " + ", ".join(parts) + f" on {m['r_sum']['n_segments']} segments")
        lines.append(
            f"    error typical {e['typical_error']:.1f} / peak {e['peak_error']:.1f} a.u. vs contact typical "
            f"{e['typical_contact']:.1f} / peak {e['peak_contact']:.1f} a.u.; sustained {e['sustained_error']:.1f}, "
            f"at transitions {e['transition_error']:.1f}"
        )
    return "\n".join(lines)
