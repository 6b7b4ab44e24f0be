"""Curating recordings: select episodes into a new dataset, delete episodes, relabel outcome, split or condition.

Episodes are chosen by an `EpisodeQuery` over the sidecar (task, condition values, split, outcome, rig,
recording date, explicit indices). The sidecar always follows the episodes: kept records are renumbered with
the episodes. Deleting and relabelling a condition rebuild the dataset beside itself and swap it in
(`atomic.replace_dataset`), so a killed edit leaves the old or the new dataset; relabelling outcome or split
touches only the sidecar, rewritten atomically.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from tasa_data.datasets import sidecar
from tasa_data.datasets.atomic import (
    DatasetEditError,
    Verification,
    check_no_pending_episodes,
    checked_records,
    copy_sidecar_extras,
    create_dataset,
    open_dataset,
    read_info,
    record_history,
    recover,
    replace_dataset,
    repo_id_for,
    writer_lock,
)
from tasa_data.datasets.tasks import OUTCOMES, SPLITS, TASKS, Task, UnknownConditionError, get_task

log = logging.getLogger(__name__)
Report = Callable[[str], None]


@dataclass
class EpisodeQuery:
    """Which episodes: every given criterion must hold (an empty query matches every episode)."""

    task: str | None = None
    condition: dict[str, Any] = field(default_factory=dict)  # partial: {"diameter": 0.7} matches every angle
    split: str | None = None
    outcome: str | None = None
    rig: str | None = None
    since: str | None = None  # recorded at or after (ISO date or time, UTC when no zone)
    until: str | None = None  # recorded before
    episodes: list[int] | None = None  # explicit episode indices

    def is_empty(self) -> bool:
        return (
            not any((self.task, self.condition, self.split, self.outcome, self.rig, self.since, self.until))
            and self.episodes is None
        )

    def describe(self) -> str:
        parts = []
        for name in ("task", "split", "outcome", "rig", "since", "until"):
            if getattr(self, name):
                parts.append(f"{name}={getattr(self, name)}")
        parts.extend(f"{k}={v}" for k, v in self.condition.items())
        if self.episodes is not None:
            parts.append(f"episodes={self.episodes}")
        return " ".join(parts) or "all episodes"


def _parse_time(text: str, what: str) -> datetime:
    try:
        t = datetime.fromisoformat(text)
    except ValueError:
        raise DatasetEditError(f"{what}={text!r} is not an ISO date or time (e.g. 2025-06-01T14:00)") from None
    return t if t.tzinfo else t.replace(tzinfo=UTC)


def match(records: list[sidecar.EpisodeRecord], query: EpisodeQuery, total_episodes: int) -> list[int]:
    """Indices of the episodes the query selects; errors name the bad criterion."""
    if query.task is not None and query.task not in TASKS:
        raise DatasetEditError(f"unknown task {query.task!r}; known: {', '.join(TASKS)}")
    if query.split is not None and query.split not in SPLITS:
        raise DatasetEditError(f"split={query.split!r}: expected one of {', '.join(SPLITS)}")
    if query.outcome is not None and query.outcome not in OUTCOMES:
        raise DatasetEditError(f"outcome={query.outcome!r}: expected one of {', '.join(OUTCOMES)}")
    if query.episodes is not None:
        bad = [e for e in query.episodes if not 0 <= e < total_episodes]
        if bad:
            raise DatasetEditError(f"episodes {bad} do not exist: the dataset has episodes 0..{total_episodes - 1}")
    needs_sidecar = dataclasses.replace(query, episodes=None) != EpisodeQuery()
    if not records:
        if needs_sidecar:
            raise DatasetEditError("the dataset has no sidecar (meta/tasa/episodes.jsonl): choose with --episodes only")
        chosen = range(total_episodes) if query.episodes is None else sorted(set(query.episodes))
        return list(chosen)
    condition = {}
    if query.condition:
        names = {r.task for r in records}
        cat = get_task(query.task or (names.pop() if len(names) == 1 else ""))
        try:
            condition = {k: cat.axis(k).parse(v) for k, v in query.condition.items()}
        except UnknownConditionError as e:
            raise DatasetEditError(str(e)) from None
    since = _parse_time(query.since, "since") if query.since else None
    until = _parse_time(query.until, "until") if query.until else None
    wanted = None if query.episodes is None else set(query.episodes)
    out = []
    for r in records:
        if wanted is not None and r.episode_index not in wanted:
            continue
        if query.task and r.task != query.task:
            continue
        if any(r.condition.get(k) != v for k, v in condition.items()):
            continue
        if query.split and r.split != query.split:
            continue
        if query.outcome and r.outcome != query.outcome:
            continue
        if query.rig and r.rig != query.rig:
            continue
        if since or until:
            if not r.recorded_at:
                continue
            t = _parse_time(r.recorded_at, f"episode {r.episode_index} recorded_at")
            if (since and t < since) or (until and t >= until):
                continue
        out.append(r.episode_index)
    return out


@dataclass
class Result:
    """What a command did (or, on a dry run, would do)."""

    root: Path
    episodes_before: int
    episodes_after: int
    frames_after: int
    chosen: list[int]
    dry_run: bool
    notes: list[str] = field(default_factory=list)


def _state(root: Path) -> tuple[dict[str, Any], list[sidecar.EpisodeRecord], list[int]]:
    """info.json, sidecar records and episode lengths of a dataset, after recovering an interrupted edit."""
    recover(root)
    info = read_info(root)
    total = int(info["total_episodes"])
    records = checked_records(root, total)
    ds = open_dataset(root)
    lengths = [int(ds.meta.episodes[i]["length"]) for i in range(total)]
    return info, records, lengths


def _build_subset(
    src: Path, staging: Path, keep: list[int], records: list[sidecar.EpisodeRecord], in_place: bool
) -> Verification:
    """Write episodes `keep` of `src` into `staging` (renumbered in order), with their sidecar records."""
    from lerobot.datasets.dataset_tools import delete_episodes

    ds = open_dataset(src)
    total = ds.meta.total_episodes
    drop = [i for i in range(total) if i not in set(keep)]
    if drop:
        delete_episodes(ds, drop, output_dir=staging, repo_id=repo_id_for(staging))
    else:
        shutil.copytree(src, staging, ignore=shutil.ignore_patterns("tasa"))
    copy_sidecar_extras(src, staging, {old: new for new, old in enumerate(sorted(keep))}, keep_quarantine=in_place)
    by_index = {r.episode_index: r for r in records}
    new_records = []
    for new, old in enumerate(sorted(keep)):
        if old in by_index:
            new_records.append(dataclasses.replace(by_index[old], episode_index=new))
    if records:
        sidecar.write_episodes(staging, new_records)
    frames = sum(int(ds.meta.episodes[i]["length"]) for i in keep)
    return Verification(episodes=len(keep), frames=frames, records=len(new_records) if records else None)


def select(
    root: str | Path, output_root: str | Path, query: EpisodeQuery, dry_run: bool = False, report: Report = print
) -> Result:
    """A new dataset at `output_root` holding the episodes `query` selects from `root` (left untouched)."""
    root, output_root = Path(root), Path(output_root)
    _info, records, lengths = _state(root)
    total = len(lengths)
    chosen = match(records, query, total)
    frames = sum(lengths[i] for i in chosen)
    report(f"select {query.describe()} from {root} ({total} episodes): {len(chosen)} episodes, {frames} frames")
    report(f"  -> new dataset {output_root}" + (" (dry run: nothing written)" if dry_run else ""))
    if not chosen:
        raise DatasetEditError(f"no episode of {root} matches {query.describe()}: nothing to write")
    if Path(output_root).exists() and not dry_run:
        raise DatasetEditError(f"{output_root} already exists: choose a new --output_root (nothing was written)")
    if not dry_run:
        create_dataset(
            output_root,
            "select",
            lambda staging: _build_subset(root, staging, chosen, records, in_place=False),
            {"source": str(root.resolve()), "query": query.describe(), "source_episodes": chosen},
        )
        report(f"wrote {output_root}: {len(chosen)} episodes, {frames} frames")
    return Result(output_root, total, len(chosen), frames, chosen, dry_run)


def delete_episodes(root: str | Path, query: EpisodeQuery, dry_run: bool = False, report: Report = print) -> Result:
    """Delete the episodes `query` selects from the dataset at `root`, in place and crash-safely."""
    root = Path(root)
    if query.is_empty():
        raise DatasetEditError("delete-episodes needs a choice (--episodes=[...], --outcome=failure, ...)")
    _info, records, lengths = _state(root)
    total = len(lengths)
    chosen = match(records, query, total)
    keep = [i for i in range(total) if i not in set(chosen)]
    frames = sum(lengths[i] for i in keep)
    report(
        f"delete-episodes {query.describe()} from {root} ({total} episodes): deleting {len(chosen)} "
        f"{chosen}, keeping {len(keep)} episodes ({frames} frames), renumbered 0..{len(keep) - 1}"
        + (" (dry run: nothing written)" if dry_run else "")
    )
    if not chosen:
        report("nothing to delete")
        return Result(root, total, total, sum(lengths), [], dry_run)
    if not keep:
        raise DatasetEditError(f"that would delete every episode of {root}: remove the folder instead")
    if not dry_run:
        replace_dataset(
            root,
            "delete-episodes",
            lambda staging: _build_subset(root, staging, keep, records, in_place=True),
            {"deleted": chosen, "query": query.describe()},
        )
        report(f"{root} now holds {len(keep)} episodes, {frames} frames")
    return Result(root, total, len(keep), frames, chosen, dry_run)


def _new_condition(cat: Task, old: dict[str, Any], change: dict[str, Any]) -> dict[str, Any]:
    if not cat.axes:
        raise DatasetEditError(f"task {cat.name!r} has no conditions to relabel")
    try:
        return cat.validate({**old, **change})
    except UnknownConditionError as e:
        raise DatasetEditError(str(e)) from None


def relabel(
    root: str | Path,
    query: EpisodeQuery,
    outcome: str | None = None,
    split: str | None = None,
    condition: dict[str, Any] | None = None,
    dry_run: bool = False,
    report: Report = print,
) -> Result:
    """Change the outcome, split or condition of the chosen episodes of the dataset at `root`.

    A new condition also changes the episodes' task string in the frames (rebuilt and swapped in) and,
    unless `split` is given, their split to the paper's split of the new condition.
    """
    root = Path(root)
    if outcome is None and split is None and not condition:
        raise DatasetEditError("relabel needs --set_outcome, --set_split or --set_condition.AXIS=VALUE")
    if outcome is not None and outcome not in OUTCOMES:
        raise DatasetEditError(f"set_outcome={outcome!r}: expected one of {', '.join(OUTCOMES)}")
    if split is not None and split not in SPLITS:
        raise DatasetEditError(f"set_split={split!r}: expected one of {', '.join(SPLITS)}")
    if query.is_empty():
        raise DatasetEditError("relabel needs a choice of episodes (--episodes=[...], --condition.AXIS=..., ...)")
    _info, records, lengths = _state(root)
    if not records:
        raise DatasetEditError(f"{root} has no sidecar (meta/tasa/episodes.jsonl): nothing to relabel")
    chosen = match(records, query, len(lengths))
    new_records = [dataclasses.replace(r) for r in records]
    task_strings: dict[int, str] = {}
    changes = []
    for r in new_records:
        if r.episode_index not in chosen:
            continue
        before = (r.outcome, r.split, dict(r.condition))
        if condition:
            cat = get_task(r.task)
            r.condition = _new_condition(cat, r.condition, condition)
            r.split = cat.split(r.condition, r.episode_index)
            if r.condition != before[2]:
                task_strings[r.episode_index] = cat.task_string(r.condition)
        if outcome is not None:
            r.outcome = outcome
        if split is not None:
            r.split = split
        if (r.outcome, r.split, r.condition) != before:
            after = _label((r.outcome, r.split, r.condition))
            changes.append(f"  episode {r.episode_index}: {_label(before)} -> {after}")
    report(
        f"relabel {query.describe()} in {root}: {len(chosen)} episodes chosen, {len(changes)} change"
        + ("" if not task_strings else f" ({len(task_strings)} get a new task string in their frames)")
        + (" (dry run: nothing written)" if dry_run else "")
    )
    for line in changes:
        report(line)
    result = Result(root, len(lengths), len(lengths), sum(lengths), chosen, dry_run)
    if dry_run or not changes:
        return result
    details = {"episodes": chosen, "outcome": outcome, "split": split, "condition": condition or None}
    if task_strings:
        replace_dataset(
            root, "relabel", lambda staging: _build_relabelled(root, staging, new_records, task_strings), details
        )
    else:
        check_no_pending_episodes(root)
        with writer_lock(root):
            sidecar.write_episodes(root, new_records)  # one atomic file replace: old or new sidecar
            record_history(root, "", "relabel", details)
    report(f"relabelled {len(changes)} episodes of {root}")
    return result


def _label(t: tuple[str, str, dict[str, Any]]) -> str:
    outcome, split, cond = t
    return f"{outcome}/{split}" + (f" {' '.join(f'{k}={v}' for k, v in cond.items())}" if cond else "")


def _build_relabelled(
    src: Path, staging: Path, records: list[sidecar.EpisodeRecord], task_strings: dict[int, str]
) -> Verification:
    from lerobot.datasets.dataset_tools import modify_tasks
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    shutil.copytree(src, staging)
    ds = LeRobotDataset(repo_id_for(staging), root=staging)
    modify_tasks(ds, episode_tasks=task_strings)
    sidecar.write_episodes(staging, records)
    return Verification(episodes=ds.meta.total_episodes, frames=ds.meta.total_frames, records=len(records))
