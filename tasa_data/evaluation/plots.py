"""Figures of the paper's analyses, drawn with matplotlib's Agg canvas (headless, no pyplot state).

- `plot_selftouch`: per fingertip, average force of RT, Self and Error over time (the paper's
  self-touch figure), self-contact segments shaded;
- `plot_pca`: case A and case B side by side, one point per trial coloured by condition, a
  translucent disk of within-class spread at each centroid (the paper's PCA figure).

The success table's figure is `SuccessTable.to_png` (tasa_data.evaluation.tables).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.patches import Circle

from tasa_data.evaluation.figures import new_figure, save_figure
from tasa_data.evaluation.metrics import SelfTouchEpisode, average_force, pearson_r, segments_from_mask
from tasa_data.hand import HandProfile

if TYPE_CHECKING:
    from tasa_data.evaluation.pca import CaseAnalysis

COLOURS = {"rt": "#222222", "self": "#1f77b4", "error": "#d62728", "contact": "#dddddd"}


def plot_selftouch(
    episodes: Sequence[SelfTouchEpisode], profile: HandProfile, path: str | Path, fps: float = 10.0
) -> Path:
    """Average force RT / Self / Error per tip (columns) for each chosen episode (rows)."""
    if not episodes:
        raise ValueError("plot_selftouch needs at least one episode")
    n_tips = profile.n_tips
    fig = new_figure(5.2 * n_tips, 2.6 * len(episodes) + 0.4)
    axes = fig.subplots(len(episodes), n_tips, squeeze=False, sharex="row")
    for row, ep in enumerate(episodes):
        t = np.arange(ep.rt.shape[0]) / fps
        rt = average_force(ep.rt, profile)
        pr = average_force(ep.pred, profile)
        err = average_force(ep.rt - ep.pred, profile)
        for i, tip in enumerate(profile.tip_names):
            ax = axes[row, i]
            for a, b in segments_from_mask(ep.contact[:, i]):
                ax.axvspan(a / fps, b / fps, color=COLOURS["contact"], lw=0, zorder=0)
            ax.plot(t, rt[:, i], color=COLOURS["rt"], lw=1.2, label="RT")
            ax.plot(t, pr[:, i], color=COLOURS["self"], lw=1.2, ls="--", label="Self (predicted)")
            ax.plot(t, err[:, i], color=COLOURS["error"], lw=1.0, label="Error |RT - Self|")
            m = ep.contact[:, i]
            r = pearson_r(rt[m, i], pr[m, i]) if m.sum() > 1 else float("nan")
            ax.set_title(f"{tip.replace('_', ' ')} — episode {ep.episode_index}, r (contact) = {r:.2f}", fontsize=9)
            ax.set_ylabel("avg force (a.u.)")
            ax.grid(alpha=0.3)
            if row == len(episodes) - 1:
                ax.set_xlabel("time (s)")
    axes[0, 0].legend(loc="upper right", fontsize=7, framealpha=0.8)
    fig.suptitle(f"Self-touch prediction on test episodes (shaded: self-contact, {episodes[0].contact_source})")
    return save_figure(fig, path)


def _class_colours(names: Sequence) -> dict:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if len(names) <= 10 else "tab20"]
    return {name: cmap(i % cmap.N) for i, name in enumerate(names)}


def plot_pca(cases: Sequence[CaseAnalysis], path: str | Path, title: str = "") -> Path:
    """Cases side by side (A: RT, B: RT + Self); points coloured by condition, disks of within-class spread."""
    names: list = []
    for case in cases:
        for lab in case.labels:
            if lab not in names:
                names.append(lab)
    colours = _class_colours(names)
    fig = new_figure(5.0 * len(cases) + 2.2, 4.6)
    axes = fig.subplots(1, len(cases), squeeze=False)[0]
    for ax, case in zip(axes, cases):
        pts = case.pca.points
        labels = np.array([str(lab) for lab in case.labels])
        for name in names:
            sel = labels == str(name)
            if not sel.any():
                continue
            info = case.spread[name]
            c = colours[name]
            ax.add_patch(Circle(info["centroid"][:2], info["spread"], color=c, alpha=0.15, lw=0))
            ax.scatter(pts[sel, 0], pts[sel, 1], s=22, color=c, edgecolor="white", lw=0.5, label=str(name))
        evr = case.pca.explained_variance_ratio
        ax.set_xlabel(f"PC1 ({100 * evr[0]:.0f}% var)")
        ax.set_ylabel(f"PC2 ({100 * evr[1]:.0f}% var)")
        ax.set_title(
            f"{case.name}\nsilhouette {case.silhouette_pca:.2f} (PC1-2), LDA CV acc {case.cv_accuracy:.2f}",
            fontsize=9,
        )
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    handles, labs = axes[0].get_legend_handles_labels()
    fig.legend(handles, labs, loc="outside right center", fontsize=7, title="condition", title_fontsize=8)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)
