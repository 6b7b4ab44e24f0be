"""Success tables like the paper's: conditions x values, k/n per cell, totals, train/test marked, policies side by side.

Rows are the task's second condition axis and columns its first, as in the paper (pencil: angle rows,
diameter columns; coin: slot rows, coin columns; clip: position rows, size columns). A row or column
header is marked "(t)" when all its cells are test conditions; a test cell not covered by a marked
header is marked "*". Totals carry a Wilson interval; two policies get a Fisher exact test.
`SuccessTable` renders itself as Markdown (`to_markdown`), a PNG figure (`to_png`) and JSON (`summary`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.patches import Rectangle

from tasa_data.datasets.tasks import Task
from tasa_data.evaluation.figures import new_figure, save_figure
from tasa_data.evaluation.stats import fisher_exact, rate

CondKey = tuple  # condition values in the task's axis order
Counts = dict[CondKey, tuple[int, int]]  # condition -> (successes, trials)


class TableInputError(ValueError):
    """Outcomes that cannot be tabulated (unknown condition, condition-less task, no labelled trials)."""


def condition_key(task: Task, condition: Mapping) -> CondKey:
    cond = task.validate(dict(condition))
    return tuple(cond[a] for a in task.axis_names)


def counts_from_outcomes(task: Task, outcomes: Iterable[tuple[Mapping, str]]) -> Counts:
    """Tally (condition, outcome) pairs; 'unlabelled' outcomes are skipped (they are not trials yet)."""
    counts: dict[CondKey, list[int]] = {}
    for condition, outcome in outcomes:
        if outcome not in ("success", "failure"):
            continue
        c = counts.setdefault(condition_key(task, condition), [0, 0])
        c[0] += outcome == "success"
        c[1] += 1
    return {k: (v[0], v[1]) for k, v in counts.items()}


def counts_by_policy(task: Task, records: Iterable, policy_key: str = "policy") -> dict[str, Counts]:
    """Group sidecar EpisodeRecords by the policy named in `record.extra[policy_key]` and tally them."""
    grouped: dict[str, list[tuple[Mapping, str]]] = {}
    for r in records:
        name = str(r.extra.get(policy_key, "unnamed"))
        grouped.setdefault(name, []).append((r.condition, r.outcome))
    return {name: counts_from_outcomes(task, pairs) for name, pairs in grouped.items()}


@dataclass
class SuccessTable:
    """Success counts of one or more policies on one task."""

    task: Task
    policies: dict[str, Counts]  # insertion order is the column order
    confidence: float = 0.95

    def __post_init__(self) -> None:
        if not self.task.axes:
            raise TableInputError(f"task {self.task.name!r} has no conditions: there is no success table")
        if not self.policies:
            raise TableInputError("no policies with labelled trials to tabulate")

    # ----- layout -----
    @property
    def col_axis(self):
        return self.task.axes[0]

    @property
    def row_axis(self):
        return self.task.axes[1] if len(self.task.axes) > 1 else None

    def _key(self, col_value, row_value) -> CondKey:
        return (col_value,) if self.row_axis is None else (col_value, row_value)

    def _is_test(self, col_value, row_value) -> bool:
        key = self._key(col_value, row_value)
        return self.task.split(dict(zip(self.task.axis_names, key))) == "test"

    def _row_values(self) -> tuple:
        return self.row_axis.values if self.row_axis is not None else (None,)

    def col_label(self, v) -> str:
        test = all(self._is_test(v, r) for r in self._row_values())
        return f"{v}{' (t)' if test else ''}"

    def row_label(self, r) -> str:
        if r is None:
            return "all"
        test = all(self._is_test(c, r) for c in self.col_axis.values)
        value = f"{r:+d}" if isinstance(r, int) and r else str(r)
        return f"{value}{' (t)' if test else ''}"

    def _cell_mark(self, c, r) -> str:
        if not self._is_test(c, r):
            return ""
        col_marked = self.col_label(c).endswith("(t)")
        row_marked = r is not None and self.row_label(r).endswith("(t)")
        return "" if col_marked or row_marked else "*"

    # ----- numbers -----
    def total(self, policy: str, split: str | None = None) -> tuple[int, int]:
        k = n = 0
        for key, (kk, nn) in self.policies[policy].items():
            if split is not None and self.task.split(dict(zip(self.task.axis_names, key))) != split:
                continue
            k += kk
            n += nn
        return k, n

    def summary(self) -> dict:
        """All numbers as JSON-ready dicts: per cell, totals (all, train, test) with Wilson, Fisher tests."""
        out: dict = {"task": self.task.name, "confidence": self.confidence, "policies": {}}
        for name, counts in self.policies.items():
            cells = [
                {
                    "condition": dict(zip(self.task.axis_names, key)),
                    "split": self.task.split(dict(zip(self.task.axis_names, key))),
                    **rate(k, n, self.confidence).to_dict(),
                }
                for key, (k, n) in sorted(counts.items(), key=lambda kv: str(kv[0]))
            ]
            out["policies"][name] = {
                "cells": cells,
                "total": rate(*self.total(name), self.confidence).to_dict(),
                "train": rate(*self.total(name, "train"), self.confidence).to_dict(),
                "test": rate(*self.total(name, "test"), self.confidence).to_dict(),
            }
        names = list(self.policies)
        out["fisher"] = []
        for i in range(len(names)):
            for j in range(i + 1, len(names)):
                ka, na = self.total(names[i])
                kb, nb = self.total(names[j])
                if na and nb:
                    out["fisher"].append({"a": names[i], "b": names[j], **fisher_exact(ka, na, kb, nb).to_dict()})
        return out

    # ----- Markdown -----
    def _fmt_total(self, name: str) -> str:
        k, n = self.total(name)
        if n == 0:
            return "no trials"
        r = rate(k, n, self.confidence)
        return f"{k}/{n} = {100 * r.rate:.0f}% [{100 * r.low:.0f}-{100 * r.high:.0f}%]"

    def to_markdown(self) -> str:
        names = list(self.policies)
        cols = self.col_axis.values
        corner = f"{self.row_axis.name} \\ {self.col_axis.name}" if self.row_axis else self.col_axis.name
        head = [corner] + [f"{name}: {self.col_label(c)}" for name in names for c in cols]
        lines = [
            f"**{self.task.name}** success (k/n per condition; (t) test split, * test cell)",
            "",
            "| " + " | ".join(head) + " |",
            "|" + "---|" * len(head),
        ]
        for r in self._row_values():
            cells = [self.row_label(r)]
            for name in names:
                for c in cols:
                    kn = self.policies[name].get(self._key(c, r))
                    cells.append("–" if kn is None else f"{kn[0]}/{kn[1]}{self._cell_mark(c, r)}")
            lines.append("| " + " | ".join(cells) + " |")
        pct = round(100 * self.confidence)
        lines.append("")
        for name in names:
            lines.append(f"- {name} total: {self._fmt_total(name)} (Wilson {pct}%)")
            for split in ("train", "test"):
                k, n = self.total(name, split)
                if n:
                    lines.append(f"  - {split}: {k}/{n} = {100 * k / n:.0f}%")
        for f in self.summary()["fisher"]:
            lines.append(
                f"- Fisher exact ({f['a']} vs {f['b']}, two-sided): p = {f['p_value']:.3g}, odds ratio "
                f"{f['odds_ratio']:.3g}"
            )
        return "\n".join(lines) + "\n"

    # ----- PNG -----
    def to_png(self, path: str | Path) -> Path:
        """One heatmap panel per policy: cells coloured by success rate with k/n, test cells hatched."""
        names = list(self.policies)
        rows = self._row_values()
        cols = self.col_axis.values
        fig = new_figure(1.0 + 0.9 * len(cols) * len(names) + 0.8 * len(names), 1.4 + 0.45 * len(rows))
        axes = fig.subplots(1, len(names), squeeze=False)[0]
        image = None
        for ax, name in zip(axes, names):
            rates, text, test = self.grid(name)
            image = ax.imshow(np.ma.masked_invalid(rates), cmap="Greens", vmin=0, vmax=1, aspect="auto")
            for i in range(len(rows)):
                for j in range(len(cols)):
                    if test[i, j]:
                        ax.add_patch(
                            Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, hatch="//", edgecolor="#999999", lw=0)
                        )
                    ax.text(j, i, text[i][j], ha="center", va="center", fontsize=8)
            ax.set_xticks(range(len(cols)), [self.col_label(c) for c in cols], fontsize=8)
            ax.set_yticks(range(len(rows)), [self.row_label(r) for r in rows], fontsize=8)
            ax.set_xlabel(self.col_axis.name)
            if self.row_axis is not None:
                ax.set_ylabel(self.row_axis.name)
            ax.set_title(f"{name}\n{self.total_text(name)}", fontsize=9)
        if image is not None:
            fig.colorbar(image, ax=list(axes), shrink=0.8, label="success rate")
        fig.suptitle(f"{self.task.name}: success per condition (hatched: test split)", fontsize=10)
        return save_figure(fig, path)

    def grid(self, policy: str) -> tuple[np.ndarray, list[list[str]], np.ndarray]:
        """(rates (rows, cols) with nan for missing, text per cell, test mask) for plotting."""
        rows = self._row_values()
        cols = self.col_axis.values
        rates = np.full((len(rows), len(cols)), np.nan)
        text = [["–"] * len(cols) for _ in rows]
        test = np.zeros((len(rows), len(cols)), dtype=bool)
        for i, r in enumerate(rows):
            for j, c in enumerate(cols):
                test[i, j] = self._is_test(c, r)
                kn = self.policies[policy].get(self._key(c, r))
                if kn is not None and kn[1]:
                    rates[i, j] = kn[0] / kn[1]
                    text[i][j] = f"{kn[0]}/{kn[1]}"
        return rates, text, test

    def total_text(self, policy: str) -> str:
        return self._fmt_total(policy)


def table_from_records(
    task: Task, records: Sequence, policy_key: str = "policy", order: Sequence[str] | None = None
) -> SuccessTable:
    """A SuccessTable from sidecar records of evaluation episodes, policies in `order` if given."""
    grouped = counts_by_policy(task, [r for r in records if r.outcome in ("success", "failure")], policy_key)
    if order:
        missing = [o for o in order if o not in grouped]
        if missing:
            raise TableInputError(
                f"no labelled trials for policy {', '.join(missing)}; found: {', '.join(grouped) or 'none'}"
            )
        grouped = {o: grouped[o] for o in order}
    return SuccessTable(task=task, policies=grouped)
