"""Crash recovery of a toolkit dataset (`repair(root)`): quarantine what no committed episode refers to and
temporary files, rebuild info and stats, trim a torn sidecar line and replay the journal, so the dataset
loads again."""

from __future__ import annotations

import contextlib
import json
import re
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tasa_data.datasets import durable, sidecar, stock_view
from tasa_data.datasets.appender import (
    LeRobotAppender,
    data_files,
    episode_meta_files,
    location_columns,
    read_tasks,
)
from tasa_data.datasets.errors import DatasetBusyError, DatasetWriterError
from tasa_data.datasets.journal import (
    JournalEntry,
    JournalGroup,
    finish_episode,
    finish_group,
    pending_groups,
    pending_journals,
)
from tasa_data.datasets.sidecar import EpisodeRecord
from tasa_data.datasets.video import camera_specs_for, info_video_keys, video_files, video_path

_GROUP_NAME = re.compile(r"^episode_\d{6,}_to_\d{6,}\.npz$")


@dataclass
class RepairReport:
    """What `repair` found and did; `changed` is False when the dataset was already consistent."""

    root: str
    episodes: int = 0
    frames: int = 0
    replayed: list[int] = field(default_factory=list)
    completed: list[int] = field(default_factory=list)  # committed episodes whose sidecar step was finished
    quarantined: list[str] = field(default_factory=list)
    quarantined_temp: list[str] = field(default_factory=list)  # staged files of a killed writer, also quarantined
    sidecar_dropped: list[str] = field(default_factory=list)
    metadata_rebuilt: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def changed(self) -> bool:
        return bool(
            self.replayed
            or self.completed
            or self.quarantined
            or self.quarantined_temp
            or self.sidecar_dropped
            or self.metadata_rebuilt
        )

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "changed": self.changed}

    def __str__(self) -> str:
        parts = [f"{self.root}: {self.episodes} episodes, {self.frames} frames"]
        if not self.changed:
            parts.append("consistent, nothing to repair")
        if self.replayed:
            parts.append(f"replayed journaled episodes {self.replayed}")
        if self.completed:
            parts.append(f"finished the sidecar of episodes {self.completed}")
        if self.metadata_rebuilt:
            parts.append("rebuilt meta/info.json and meta/stats.json from the committed episodes")
        if self.quarantined:
            parts.append(f"moved {len(self.quarantined)} unreferenced/partial files to {sidecar.QUARANTINE_DIR}")
        if self.quarantined_temp:
            n = len(self.quarantined_temp)
            parts.append(f"moved {n} temporary files of a killed writer to {sidecar.QUARANTINE_DIR}")
        if self.sidecar_dropped:
            parts.append(f"dropped sidecar lines: {'; '.join(self.sidecar_dropped)}")
        parts.extend(self.notes)
        return "; ".join(parts)


def _quarantine(root: Path, path: Path, report: RepairReport, temp: bool = False) -> None:
    """Move `path` to the same place under meta/tasa/quarantine/ (never deleted; an existing one is kept too)."""
    dest = root / sidecar.QUARANTINE_DIR / path.relative_to(root)
    dest.parent.mkdir(parents=True, exist_ok=True)
    if dest.exists():
        dest = dest.with_name(f"{dest.name}.{int(time.time() * 1e3)}")
    shutil.move(str(path), str(dest))
    sidecar.fsync_dir(dest.parent)
    (report.quarantined_temp if temp else report.quarantined).append(str(path.relative_to(root)))


def _committed_episodes(root: Path, report: RepairReport) -> list[dict[str, Any]]:
    """Rows of the episodes metadata that form a loadable prefix 0..n-1; later or broken ones quarantined."""
    import pyarrow.parquet as pq

    rows: list[dict[str, Any]] = []
    broken = False
    video_keys = info_video_keys(root)
    data_rows: dict[Path, int] = {}  # a data file of a group or a compacted one holds many episodes: read once
    for path in episode_meta_files(root):
        if broken:
            _quarantine(root, path, report)
            continue
        try:
            table = pq.read_table(path, columns=location_columns(video_keys))
        except Exception as e:  # a torn or foreign file: nothing after it can be trusted
            report.notes.append(f"unreadable episodes metadata {path.relative_to(root)} ({type(e).__name__})")
            broken = True
            _quarantine(root, path, report)
            continue
        file_rows: list[dict[str, Any]] = table.to_pylist()
        expected = len(rows)
        ok = all(r["episode_index"] == expected + i for i, r in enumerate(file_rows))
        if ok:
            for r in file_rows:
                dpath = (
                    root / "data" / f"chunk-{r['data/chunk_index']:03d}" / f"file-{r['data/file_index']:03d}.parquet"
                )
                try:
                    if dpath not in data_rows:
                        data_rows[dpath] = pq.read_metadata(dpath).num_rows
                    n = data_rows[dpath]
                except Exception:
                    ok = False
                    break
                if n < r["length"]:
                    ok = False
                    break
                # A committed episode's videos were published before its commit; a missing one is outside damage.
                for key in video_keys:
                    vc, vf = r[f"videos/{key}/chunk_index"], r[f"videos/{key}/file_index"]
                    if vc is None or vf is None or not video_path(root, key, vc, vf).is_file():
                        ok = False
                if not ok:
                    break
        if not ok:
            report.notes.append(f"episodes metadata {path.relative_to(root)} does not match its data")
            broken = True
            _quarantine(root, path, report)
            continue
        rows.extend(file_rows)
    return rows


def _rebuild_metadata(root: Path, rows: list[dict[str, Any]]) -> None:
    """Rewrite info.json totals and stats.json from the committed episodes' own statistics."""
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.utils import DatasetInfo, serialize_dict
    from lerobot.utils.utils import unflatten_dict

    info_path = root / "meta" / "info.json"
    info = DatasetInfo.from_dict(json.loads(info_path.read_text(encoding="utf-8")))
    tasks = read_tasks(root)
    info.total_episodes = len(rows)
    info.total_frames = int(rows[-1]["dataset_to_index"]) if rows else 0
    info.total_tasks = 0 if tasks is None else len(tasks)
    info.splits = {"train": f"0:{info.total_episodes}"} if rows else {}
    stats_list = []
    for path in episode_meta_files(root):
        table = pq.read_table(path)
        stat_cols = [c for c in table.column_names if c.startswith("stats/")]
        for r in table.select(stat_cols).to_pylist():
            flat = {k[len("stats/") :]: np.asarray(v) for k, v in r.items() if v is not None}
            stats_list.append(unflatten_dict(flat))
    if rows:
        from lerobot.datasets.video_utils import get_video_info

        cameras = camera_specs_for(root, info.features)
        for key, spec in cameras.items():
            first = rows[0]
            path = video_path(root, key, first[f"videos/{key}/chunk_index"], first[f"videos/{key}/file_index"])
            info.features[key]["info"] = get_video_info(path, spec.encoder_config())
    stats_path = root / "meta" / "stats.json"
    if stats_list:
        durable.atomic_write_json(root, stats_path, serialize_dict(aggregate_stats(stats_list)))
    elif stats_path.exists():
        stats_path.unlink()
    durable.atomic_write_json(root, info_path, info.to_dict())


def _metadata_consistent(root: Path, rows: list[dict[str, Any]]) -> bool:
    try:
        info = json.loads((root / "meta" / "info.json").read_text(encoding="utf-8"))
        if rows:
            json.loads((root / "meta" / "stats.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return False
    if rows and any(
        ft.get("dtype") == "video" and not ft.get("info") for ft in info.get("features", {}).values()
    ):  # killed before the first episode's video info reached info.json
        return False
    frames = int(rows[-1]["dataset_to_index"]) if rows else 0
    tasks = read_tasks(root)
    n_tasks = 0 if tasks is None else len(tasks)
    return bool(
        info.get("total_episodes") == len(rows)
        and info.get("total_frames") == frames
        and info.get("total_tasks") == n_tasks
    )


def _repair_sidecar(root: Path, n_episodes: int, report: RepairReport) -> dict[int, EpisodeRecord]:
    """Keep the sidecar records of committed episodes; drop a torn line and records of uncommitted ones."""
    path = sidecar.episodes_path(root)
    if not path.exists():
        return {}
    kept: dict[int, EpisodeRecord] = {}
    changed = False
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rec = EpisodeRecord.from_obj(json.loads(line))
        except (json.JSONDecodeError, sidecar.SidecarError) as e:
            report.sidecar_dropped.append(f"line {n} unreadable ({str(e)[:60]})")
            changed = True
            continue
        if rec.episode_index >= n_episodes:
            report.sidecar_dropped.append(f"line {n}: episode {rec.episode_index} is not in the dataset")
            changed = True
            continue
        if rec.episode_index in kept:
            report.sidecar_dropped.append(f"line {n}: episode {rec.episode_index} twice")
            changed = True
            continue
        kept[rec.episode_index] = rec
    if changed:
        sidecar.write_episodes(root, list(kept.values()))
    return kept


def _quarantine_temp_files(root: Path, report: RepairReport) -> None:
    """Move what a killed writer left staged (its files in meta/tasa/staging/, a video encoder's folder, files an
    earlier version staged beside their target in data/ or meta/episodes/, the sidecar's own temporary files) to
    the quarantine, as every file no committed episode refers to."""
    quarantine = (root / sidecar.QUARANTINE_DIR).as_posix() + "/"
    found = durable.staging_leftovers(root)
    for sub in durable.STAGING_AREAS:
        base = root / sub
        if base.is_dir():  # the sidecar's own temporary files
            found += [p for p in sorted(base.rglob(".*.tmp-*")) if not p.as_posix().startswith(quarantine)]
    for p in found:
        if p.exists() or p.is_symlink():
            with contextlib.suppress(OSError):
                _quarantine(root, p, report, temp=True)


def finish_interrupted_edit(root: Path) -> list[str]:
    """Complete or roll back a dataset edit (`tasa-dataset compact`, delete-episodes, ...) that was killed, so
    the dataset is the old or the new one before it is repaired or resumed (`atomic.recover`)."""
    from tasa_data.datasets.atomic import DatasetEditError, recover

    try:
        return recover(root)
    except DatasetEditError as e:  # another process is editing it right now
        raise DatasetBusyError(str(e)) from None


def repair_locked(root: Path) -> RepairReport:
    """`repair` for a caller that already holds the dataset's writer lock (`durable.writer_lock`)."""
    report = RepairReport(root=str(root))
    if not (root / "meta" / "info.json").exists():
        raise DatasetWriterError(f"{root} is not a LeRobot dataset (no meta/info.json): check the --root path")
    _quarantine_temp_files(root, report)
    for p in stock_view.stray_files(root):  # other files stock lerobot would read that the layout does not name
        _quarantine(root, p, report)
    before = len(report.quarantined)
    rows = _committed_episodes(root, report)
    # An interrupted append may have published the statistics of an episode that is now taken out again.
    dropped_metadata = len(report.quarantined) > before
    referenced = {(r["data/chunk_index"], r["data/file_index"]) for r in rows}
    for p in data_files(root):
        m = re.match(r"chunk-(\d+)$", p.parent.name), re.match(r"file-(\d+)\.parquet$", p.name)
        if not (m[0] and m[1]) or (int(m[0].group(1)), int(m[1].group(1))) not in referenced:
            _quarantine(root, p, report)
    video_keys = info_video_keys(root)
    referenced_videos = {
        (key, r[f"videos/{key}/chunk_index"], r[f"videos/{key}/file_index"]) for r in rows for key in video_keys
    }
    for key, chunk, file, p in video_files(root):
        if (key, chunk, file) not in referenced_videos:  # published before a commit that never came
            _quarantine(root, p, report)
    if dropped_metadata or not _metadata_consistent(root, rows):
        _rebuild_metadata(root, rows)
        report.metadata_rebuilt = True
    records = _repair_sidecar(root, len(rows), report)

    # Single episodes and groups, in episode order; a group is replayed or finished whole.
    journals: list[tuple[int, int, Path]] = [(i, 1, p) for i, p in pending_journals(root)]
    journals = sorted(journals + pending_groups(root))
    appender = None
    n = len(rows)
    for index, count, path in journals:
        group = _GROUP_NAME.match(path.name) is not None
        try:
            entries = JournalGroup.load(path).entries if group else [JournalEntry.load(path)]
        except Exception as e:  # a journal is only renamed into place whole, so this is outside damage
            report.notes.append(f"journal {path.name} unreadable ({type(e).__name__}: {e})")
            _quarantine(root, path, report)
            continue
        indices = list(range(index, index + count))
        if index + count <= n:  # committed before the kill: finish its sidecar step
            if group:
                finish_group(root, JournalGroup(entries), have_records=set(records))
            else:
                finish_episode(root, entries[0], have_record=index in records)
            report.completed.extend(indices)
        elif index == n:
            appender = appender or LeRobotAppender(root)
            if group:
                appender.append_group([(e.frames, e.task_string) for e in entries])
                finish_group(root, JournalGroup(entries))
            else:
                appender.append(entries[0].frames, entries[0].task_string)
                finish_episode(root, entries[0], have_record=False)
            report.replayed.extend(indices)
            n += count
        elif index < n:  # a group is committed by one rename: only outside damage splits it
            report.notes.append(
                f"journal {path.name}: episodes {index}..{n - 1} are committed, the rest not; kept in quarantine"
            )
            _quarantine(root, path, report)
        else:
            report.notes.append(f"journal {path.name} skips episodes {n}..{index - 1}; kept in quarantine")
            _quarantine(root, path, report)
    report.episodes = n
    with contextlib.suppress(OSError, KeyError, json.JSONDecodeError):
        report.frames = int(json.loads((root / "meta" / "info.json").read_text())["total_frames"])
    return report


def repair(root: str | Path) -> RepairReport:
    """Bring a toolkit dataset back to a loadable state after a crash; idempotent, safe to run any time.

    Files that no committed episode refers to (a partial append), stray files in the folders stock lerobot reads
    and a killed writer's temporary files move to meta/tasa/quarantine/ (same relative path), never deleted.
    """
    root = Path(root)
    finish_interrupted_edit(root)
    with durable.writer_lock(root):
        return repair_locked(root)
