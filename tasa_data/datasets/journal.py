"""The writer's crash journal: each finished episode saved whole in `meta/tasa/journal/` before it is appended
to the dataset, and completed (sidecar record, ground truth, journal file removed) once it is committed.

A group of episodes written at once (`DatasetWriter.write_episodes`) has one journal file for all of them,
`episode_FFFFFF_to_LLLLLL.npz` (first and last index), completed as a whole: repair replays or finishes the
group, never a part of it."""

from __future__ import annotations

import contextlib
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tasa_data.datasets import durable, sidecar
from tasa_data.datasets.sidecar import EpisodeRecord

_JOURNAL_RE = re.compile(r"^episode_(\d{6,})\.npz$")
_GROUP_RE = re.compile(r"^episode_(\d{6,})_to_(\d{6,})\.npz$")
_GROUP_SEP = "/"  # group journal keys: "<position in the group>/<key>"
_TASK_KEY = "__task__"
_RECORD_KEY = "__record__"
_GT_PREFIX = "gt__"


def journal_path(root: Path, episode_index: int) -> Path:
    """The journal file of an episode that is being saved."""
    return root / sidecar.JOURNAL_DIR / f"episode_{episode_index:06d}.npz"


@dataclass
class JournalEntry:
    """A finished episode waiting to be (or being) appended: its frames, task string, record, ground truth."""

    episode_index: int
    frames: dict[str, NDArray[Any]]
    task_string: str
    record: EpisodeRecord
    ground_truth: dict[str, NDArray[Any]] = field(default_factory=dict)

    def save(self, root: Path) -> Path:
        """Publish the entry's journal file; from here the episode survives a kill."""
        arrays: dict[str, NDArray[Any]] = dict(self.frames)
        arrays[_TASK_KEY] = np.asarray(self.task_string)
        arrays[_RECORD_KEY] = np.asarray(self.record.to_json())
        for k, v in self.ground_truth.items():
            arrays[_GT_PREFIX + k] = np.asarray(v)
        path = journal_path(root, self.episode_index)
        durable.save_npz(root, path, arrays)
        return path

    @classmethod
    def load(cls, path: Path) -> JournalEntry:
        """Read a journal file back (never unpickles)."""
        frames: dict[str, NDArray[Any]] = {}
        gt: dict[str, NDArray[Any]] = {}
        with np.load(path, allow_pickle=False) as z:
            task_string = str(z[_TASK_KEY])
            record = EpisodeRecord.from_obj(json.loads(str(z[_RECORD_KEY])))
            for k in z.files:
                if k in (_TASK_KEY, _RECORD_KEY):
                    continue
                if k.startswith(_GT_PREFIX):
                    gt[k[len(_GT_PREFIX) :]] = z[k]
                else:
                    frames[k] = z[k]
        return cls(record.episode_index, frames, task_string, record, gt)


def group_journal_path(root: Path, first: int, count: int) -> Path:
    """The journal file of a group of `count` episodes from index `first` that is being saved."""
    return root / sidecar.JOURNAL_DIR / f"episode_{first:06d}_to_{first + count - 1:06d}.npz"


@dataclass
class JournalGroup:
    """Consecutive finished episodes saved as one journal file and committed together."""

    entries: list[JournalEntry]

    @property
    def first(self) -> int:
        return self.entries[0].episode_index

    def path(self, root: Path) -> Path:
        return group_journal_path(root, self.first, len(self.entries))

    def save(self, root: Path) -> Path:
        """Publish the group's journal file (one fsync for all of it); from here every episode of it is safe."""
        arrays: dict[str, NDArray[Any]] = {}
        for pos, e in enumerate(self.entries):
            if e.episode_index != self.first + pos:
                raise ValueError(
                    f"journal group: episode {e.episode_index} at position {pos} of a group from {self.first}"
                )
            p = f"{pos:06d}{_GROUP_SEP}"
            for k, v in e.frames.items():
                arrays[p + k] = v
            arrays[p + _TASK_KEY] = np.asarray(e.task_string)
            arrays[p + _RECORD_KEY] = np.asarray(e.record.to_json())
            for k, v in e.ground_truth.items():
                arrays[p + _GT_PREFIX + k] = np.asarray(v)
        path = self.path(root)
        durable.save_npz(root, path, arrays)
        return path

    @classmethod
    def load(cls, path: Path) -> JournalGroup:
        """Read a group's journal file back (never unpickles)."""
        parts: dict[int, dict[str, NDArray[Any]]] = {}
        with np.load(path, allow_pickle=False) as z:
            for name in z.files:
                pos, _, key = name.partition(_GROUP_SEP)
                parts.setdefault(int(pos), {})[key] = z[name]
        entries = []
        for pos in sorted(parts):
            arrays = parts[pos]
            task_string = str(arrays.pop(_TASK_KEY))
            record = EpisodeRecord.from_obj(json.loads(str(arrays.pop(_RECORD_KEY))))
            gt = {k[len(_GT_PREFIX) :]: v for k, v in arrays.items() if k.startswith(_GT_PREFIX)}
            frames = {k: v for k, v in arrays.items() if not k.startswith(_GT_PREFIX)}
            entries.append(JournalEntry(record.episode_index, frames, task_string, record, gt))
        if not entries or [e.episode_index for e in entries] != list(
            range(entries[0].episode_index, entries[0].episode_index + len(entries))
        ):
            raise ValueError(f"{path.name}: the group's records are not consecutive episodes")
        return cls(entries)


def pending_groups(root: Path) -> list[tuple[int, int, Path]]:
    """(first index, episode count, journal file) of every journaled group, in episode order."""
    jdir = root / sidecar.JOURNAL_DIR
    if not jdir.is_dir():
        return []
    out = []
    for p in jdir.iterdir():
        m = _GROUP_RE.match(p.name)
        if m and int(m.group(2)) >= int(m.group(1)):
            out.append((int(m.group(1)), int(m.group(2)) - int(m.group(1)) + 1, p))
    return sorted(out)


def _append_records(root: Path, records: list[EpisodeRecord]) -> None:
    """Append sidecar records in one write and one fsync. The writer knows their indices are new (repair took
    out the records of uncommitted episodes), so the sidecar is not read back: its cost does not grow with it."""
    if not records:
        return
    for r in records:
        r.validate()
    path = sidecar.episodes_path(root)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as f:
        f.write("".join(r.to_json() + "\n" for r in records))
        f.flush()
        os.fsync(f.fileno())
    sidecar.fsync_dir(path.parent)


def _save_ground_truths(root: Path, entries: list[JournalEntry]) -> None:
    """Each episode's ground truth file (staged, fsynced, renamed), with one fsync of their folder for all."""
    folder: Path | None = None
    for e in entries:
        gt_path = sidecar.ground_truth_path(root, e.episode_index)
        if not e.ground_truth or gt_path.exists():
            continue
        gt_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = durable.staging_path(root, gt_path)
        with open(tmp, "wb") as f:
            np.savez(f, allow_pickle=False, **e.ground_truth)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, gt_path)
        folder = gt_path.parent
    if folder is not None:
        sidecar.fsync_dir(folder)


def finish_group(root: Path, group: JournalGroup, have_records: set[int] | frozenset[int] = frozenset()) -> None:
    """The steps after a group's commit: ground truth, the sidecar records not there yet, drop the journal."""
    _save_ground_truths(root, group.entries)
    _append_records(root, [e.record for e in group.entries if e.episode_index not in have_records])
    path = group.path(root)
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    sidecar.fsync_dir(path.parent)


def pending_journals(root: Path) -> list[tuple[int, Path]]:
    """(episode index, journal file) of every journaled episode, in episode order."""
    jdir = root / sidecar.JOURNAL_DIR
    if not jdir.is_dir():
        return []
    out = []
    for p in jdir.iterdir():
        m = _JOURNAL_RE.match(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def finish_episode(root: Path, entry: JournalEntry, have_record: bool) -> None:
    """The steps after the LeRobot commit: sidecar record, ground truth, then drop the journal file."""
    gt_path = sidecar.ground_truth_path(root, entry.episode_index)
    if entry.ground_truth and not gt_path.exists():
        durable.save_npz(root, gt_path, entry.ground_truth)
    if not have_record:
        sidecar.append_episode(root, entry.record)
    path = journal_path(root, entry.episode_index)
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    sidecar.fsync_dir(path.parent)
