"""Merging recordings of one task: several datasets into a new one, episodes renumbered, sidecars joined.

Inputs must agree on what makes frames comparable: the task, fps, the hand profile and the features
(keys, dtypes, shapes, names). Any difference is refused with a reason naming the input and the field;
resample first for a different rate. The frames are joined by lerobot's `aggregate_datasets`, in the order
the inputs are given; each input's sidecar records follow, their episode indices offset.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass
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
    dataset_profile,
    dataset_task,
    read_info,
    recover,
    repo_id_for,
)
from tasa_data.datasets.export import contract_features, dataset_info_for

log = logging.getLogger(__name__)


@dataclass
class Source:
    root: Path
    info: dict[str, Any]
    records: list[sidecar.EpisodeRecord]
    task: str | None
    profile: dict[str, Any]
    features: dict[str, dict[str, Any]]

    @property
    def episodes(self) -> int:
        return int(self.info["total_episodes"])

    @property
    def frames(self) -> int:
        return int(self.info["total_frames"])


def _source(root: Path) -> Source:
    recover(root)
    check_no_pending_episodes(root)
    info = read_info(root)
    records = checked_records(root, int(info["total_episodes"]))
    return Source(
        root, info, records, dataset_task(root, records), dataset_profile(root).to_dict(), contract_features(info)
    )


def incompatibility(first: Source, other: Source) -> str | None:
    """Why `other` cannot be merged into a dataset shaped like `first` (None when it can)."""
    a, b = first.root, other.root
    if first.task != other.task:
        return f"{b} holds task {other.task!r}, {a} holds {first.task!r}: one dataset per task"
    if int(first.info["fps"]) != int(other.info["fps"]):
        return (
            f"{b} is recorded at {other.info['fps']} fps, {a} at {first.info['fps']} fps: "
            f"resample it first (tasa-dataset resample --fps={first.info['fps']})"
        )
    if first.profile != other.profile:
        keys = set(first.profile) | set(other.profile)
        diff = sorted(k for k in keys if first.profile.get(k) != other.profile.get(k))
        return f"{b} was recorded with another hand profile than {a} (differs in {', '.join(diff)})"
    if set(first.features) != set(other.features):
        missing = sorted(set(first.features) - set(other.features))
        extra = sorted(set(other.features) - set(first.features))
        return f"{b} has different features than {a} (missing {missing or 'none'}, extra {extra or 'none'})"
    for key, spec in first.features.items():
        o = other.features[key]
        for field_name in ("dtype", "shape", "names"):
            if spec.get(field_name) != o.get(field_name):
                return f"{b} feature {key!r} has {field_name} {o.get(field_name)!r}, {a} has {spec.get(field_name)!r}"
    if first.info.get("robot_type") != other.info.get("robot_type"):
        return f"{b} has robot_type {other.info.get('robot_type')!r}, {a} {first.info.get('robot_type')!r}"
    if bool(first.records) != bool(other.records):
        without = b if not other.records else a
        return f"{without} has no sidecar (meta/tasa/episodes.jsonl) and the other does: run `tasa-dataset repair`"
    return None


def merge(
    inputs: list[str | Path], output_root: str | Path, dry_run: bool = False, report: Callable[[str], None] = print
) -> Verification:
    """Merge `inputs` (in order) into a new dataset at `output_root`; returns its counts."""
    from lerobot.datasets.aggregate import aggregate_datasets

    if len(inputs) < 2:
        raise DatasetEditError("merge needs at least two --inputs")
    roots = [Path(p) for p in inputs]
    if len({r.resolve() for r in roots}) != len(roots):
        raise DatasetEditError("merge got the same input twice")
    output_root = Path(output_root)
    sources = [_source(r) for r in roots]
    for other in sources[1:]:
        reason = incompatibility(sources[0], other)
        if reason:
            raise DatasetEditError(f"cannot merge: {reason}")
    episodes = sum(s.episodes for s in sources)
    frames = sum(s.frames for s in sources)
    report(
        f"merge {len(sources)} datasets of task {sources[0].task!r} at {sources[0].info['fps']} fps: "
        + ", ".join(f"{s.root} ({s.episodes} episodes)" for s in sources)
    )
    report(
        f"  -> {output_root}: {episodes} episodes, {frames} frames" + (" (dry run: nothing written)" if dry_run else "")
    )
    expect = Verification(episodes=episodes, frames=frames, records=episodes if sources[0].records else None)
    if dry_run:
        return expect
    if output_root.exists():
        raise DatasetEditError(f"{output_root} already exists: choose a new --output_root (nothing was written)")

    def build(staging: Path) -> Verification:
        aggregate_datasets(
            repo_ids=[repo_id_for(s.root) for s in sources],
            aggr_repo_id=repo_id_for(staging),
            roots=[s.root for s in sources],
            aggr_root=staging,
        )
        records: list[sidecar.EpisodeRecord] = []
        offset = 0
        for s in sources:
            records.extend(dataclasses.replace(r, episode_index=r.episode_index + offset) for r in s.records)
            copy_sidecar_extras(s.root, staging, {i: i + offset for i in range(s.episodes)})
            offset += s.episodes
        if records:
            sidecar.write_episodes(staging, records)
        info = dataset_info_for(sources[0].root)
        sidecar.write_dataset_info(staging, info)
        return expect

    create_dataset(
        output_root,
        "merge",
        build,
        {"sources": [{"root": str(s.root.resolve()), "episodes": s.episodes} for s in sources]},
    )
    report(f"wrote {output_root}: {episodes} episodes, {frames} frames")
    return expect
