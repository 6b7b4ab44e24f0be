"""Coverage of the paper's protocol: episodes per condition and split against the task catalogue, what is missing.

Counts come from the sidecar. An episode is usable unless its outcome is `failure` (unlabelled demonstrations
count: most are never labelled). Targets per condition: `train_target` usable episodes for every training
condition (the paper does not state its demonstration counts: 10 is the toolkit's default, set it to your
protocol) and `test_target` for test conditions (0 by default: the paper evaluates test conditions by
rollouts, 10 trials each, not from recordings). Self-touch has no conditions: its target is the paper's
200 episodes, split by the catalogue's every-n-th rule. Used by `tasa-dataset coverage` and by `info` /
`check` (`coverage_for_root(root).format()`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tasa_data.datasets import sidecar
from tasa_data.datasets.tasks import OUTCOMES, SPLITS, Task, UnknownConditionError, get_task

# The paper's self-touch data: 200 episodes x 400 steps (method.md section 2), from the catalogue.
PAPER_SELF_TOUCH_EPISODES: int = get_task("self_touch").extra["paper_episodes"]
DEFAULT_TRAIN_TARGET = 10
DEFAULT_TEST_TARGET = 0


@dataclass
class ConditionCount:
    """Episodes of one condition in one split, by outcome, against the protocol's target."""

    condition: dict[str, Any]
    label: str
    split: str
    paper_split: str
    target: int
    outcomes: dict[str, int] = field(default_factory=lambda: dict.fromkeys(OUTCOMES, 0))

    @property
    def usable(self) -> int:
        return self.outcomes["success"] + self.outcomes["unlabelled"]

    @property
    def missing(self) -> int:
        return max(0, self.target - self.usable)

    @property
    def total(self) -> int:
        return sum(self.outcomes.values())


@dataclass
class Coverage:
    task: str
    rows: list[ConditionCount]
    train_target: int
    test_target: int
    unknown_conditions: list[int] = field(default_factory=list)  # episodes whose condition is not in the catalogue
    split_differs: list[int] = field(default_factory=list)  # episodes whose split is not the paper's

    def lacking(self, split: str | None = None) -> list[ConditionCount]:
        """The conditions (of one split, or all) with fewer usable episodes than their target."""
        return [r for r in self.rows if r.missing and (split is None or r.split == split)]

    def summary(self) -> dict[str, dict[str, int]]:
        """Per split: conditions, complete, lacking, episodes, missing."""
        out = {}
        for split in SPLITS:
            rows = [r for r in self.rows if r.split == split]
            out[split] = {
                "conditions": len(rows),
                "complete": sum(1 for r in rows if not r.missing),
                "lacking": sum(1 for r in rows if r.missing),
                "episodes": sum(r.total for r in rows),
                "missing": sum(r.missing for r in rows),
            }
        return out

    def format(self, only_lacking: bool = False) -> str:
        lines = [
            f"coverage of {self.task}: usable (not failed) episodes per condition and split; target "
            f"{self.train_target} per train condition, {self.test_target} per test condition"
            if self.rows and self.rows[0].condition
            else f"coverage of {self.task}: usable (not failed) episodes per split against the paper's "
            f"{PAPER_SELF_TOUCH_EPISODES} episodes"
        ]
        width = max([len(r.label) for r in self.rows] + [9])
        lines.append(f"  {'split':<5}  {'condition':<{width}}  success  failure  unlabelled  usable  target  missing")
        for r in self.rows:
            if only_lacking and not r.missing:
                continue
            note = "" if r.split == r.paper_split else f"   (paper split: {r.paper_split})"
            o = r.outcomes
            lines.append(
                f"  {r.split:<5}  {r.label:<{width}}  {o['success']:>7}  {o['failure']:>7}  {o['unlabelled']:>10}"
                f"  {r.usable:>6}  {r.target:>6}  {r.missing:>7}{note}"
            )
        for split, s in self.summary().items():
            lines.append(
                f"{split}: {s['conditions']} conditions, {s['complete']} complete, {s['lacking']} lacking "
                f"({s['missing']} episodes missing), {s['episodes']} episodes recorded"
            )
        if self.unknown_conditions:
            lines.append(f"episodes with a condition outside the catalogue: {self.unknown_conditions}")
        if self.split_differs:
            lines.append(f"episodes whose split differs from the paper's: {self.split_differs}")
        return "\n".join(lines)


# A condition (its axes and values, sorted) and a split: one row of the coverage table.
_RowKey = tuple[tuple[tuple[str, str], ...], str]


def _key(cond: dict[str, Any], split: str) -> _RowKey:
    return (tuple(sorted((k, str(v)) for k, v in cond.items())), split)


def coverage(
    records: list[sidecar.EpisodeRecord],
    task: str | Task,
    train_target: int = DEFAULT_TRAIN_TARGET,
    test_target: int = DEFAULT_TEST_TARGET,
) -> Coverage:
    """Per-condition, per-split counts of `records` against the catalogue (see the module docstring)."""
    cat = task if isinstance(task, Task) else get_task(task)
    rows: dict[_RowKey, ConditionCount] = {}
    if not cat.axes:
        paper = [cat.split(None, i) for i in range(PAPER_SELF_TOUCH_EPISODES)]
        for split in SPLITS:
            rows[_key({}, split)] = ConditionCount({}, "none", split, split, paper.count(split))
    else:
        for cond in cat.conditions():
            split = cat.split(cond)
            target = train_target if split == "train" else test_target
            rows[_key(cond, split)] = ConditionCount(cond, cat.condition_label(cond), split, split, target)
    result = Coverage(cat.name, [], train_target, test_target)
    for r in records:
        try:
            cond = cat.validate(r.condition)
        except UnknownConditionError:
            result.unknown_conditions.append(r.episode_index)
            continue
        paper_split = cat.split(cond, r.episode_index) if cat.axes else r.split
        if r.split != paper_split:
            result.split_differs.append(r.episode_index)
        key = _key(cond, r.split)
        if key not in rows:
            rows[key] = ConditionCount(cond, cat.condition_label(cond), r.split, paper_split, 0)
        rows[key].outcomes[r.outcome] += 1
    order = {s: i for i, s in enumerate(SPLITS)}
    result.rows = sorted(rows.values(), key=lambda c: order[c.split])
    return result


def coverage_for_root(
    root: str | Path,
    task: str | None = None,
    train_target: int = DEFAULT_TRAIN_TARGET,
    test_target: int = DEFAULT_TEST_TARGET,
) -> Coverage:
    """Coverage of the dataset at `root` (its task from the sidecar unless given)."""
    records = sidecar.read_episodes(root)
    if task is None:
        info_task = sidecar.read_dataset_info(root).get("task")
        names = {r.task for r in records}
        task = info_task if isinstance(info_task, str) else (names.pop() if len(names) == 1 else None)
    if task is None:
        raise ValueError(f"{root}: cannot tell the task (no sidecar task): pass --task")
    return coverage(records, task, train_target, test_target)
