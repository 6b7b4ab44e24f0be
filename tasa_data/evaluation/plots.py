"""Figures of the paper's analyses, drawn with matplotlib's Agg canvas (headless, no pyplot state).

- `plot_selftouch`: per fingertip, average force of RT, Self and Error over time (the paper's
  self-touch figure), self-contact segments shaded;
- `plot_pca`: case A and case B side by side, one point per trial coloured by condition, a
  translucent disk of within-class spread at each centroid (the paper's PCA figure);
- `plot_success_table`: one panel per policy, cells coloured by success rate, test cells hatched.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from tasa_data.evaluation.metrics import SelfTouchEpisode, average_force, pearson_r, segments_from_mask
from tasa_data.hand import HandProfile

if TYPE_CHECKING:
    from tasa_data.evaluation.pca import CaseAnalysis
    from tasa_data.evaluation.tables import SuccessTable

COLOURS = {"rt": "#222222", "self": "#1f77b4", "error": "#d62728", "contact": "#dddddd"}


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def plot_selftouch(
    episodes: Sequence[SelfTouchEpisode], profile: HandProfile, path: str | Path, fps: float = 10.0
) -> Path:
    """Average force RT / Self / Error per tip (columns) for each chosen episode (rows)."""
    if not episodes:
        raise ValueError("plot_selftouch needs at least one episode")
    n_tips = profile.n_tips
    fig = _new_figure(5.2 * n_tips, 2.6 * len(episodes) + 0.4)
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
    return _save(fig, path)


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
    fig = _new_figure(5.0 * len(cases) + 2.2, 4.6)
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
    return _save(fig, path)


def plot_success_table(table: SuccessTable, path: str | Path) -> Path:
    """Success rate per condition, one heatmap panel per policy, k/n in each cell, test cells hatched."""
    names = list(table.policies)
    rows = table._row_values()
    cols = table.col_axis.values
    fig = _new_figure(1.0 + 0.9 * len(cols) * len(names) + 0.8 * len(names), 1.4 + 0.45 * len(rows))
    axes = fig.subplots(1, len(names), squeeze=False)[0]
    image = None
    for ax, name in zip(axes, names):
        rates, text, test = table.grid(name)
        image = ax.imshow(np.ma.masked_invalid(rates), cmap="Greens", vmin=0, vmax=1, aspect="auto")
        for i in range(len(rows)):
            for j in range(len(cols)):
                if test[i, j]:
                    ax.add_patch(
                        _hatch_rect(j, i),
                    )
                ax.text(j, i, text[i][j], ha="center", va="center", fontsize=8)
        ax.set_xticks(range(len(cols)), [table.col_label(c) for c in cols], fontsize=8)
        ax.set_yticks(range(len(rows)), [table.row_label(r) for r in rows], fontsize=8)
        ax.set_xlabel(table.col_axis.name)
        if table.row_axis is not None:
            ax.set_ylabel(table.row_axis.name)
        ax.set_title(f"{name}\n{table.total_text(name)}", fontsize=9)
    if image is not None:
        fig.colorbar(image, ax=list(axes), shrink=0.8, label="success rate")
    fig.suptitle(f"{table.task.name}: success per condition (hatched: test split)", fontsize=10)
    return _save(fig, path)


def _hatch_rect(x: int, y: int):
    from matplotlib.patches import Rectangle

    return Rectangle((x - 0.5, y - 0.5), 1, 1, fill=False, hatch="//", edgecolor="#999999", lw=0)
