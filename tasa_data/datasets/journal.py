"""The writer's crash journal: each finished episode saved whole in `meta/tasa/journal/` before it is appended
to the dataset, and completed (sidecar record, ground truth, journal file removed) once it is committed."""

from __future__ import annotations

import contextlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tasa_data.datasets import durable, sidecar
from tasa_data.datasets.sidecar import EpisodeRecord

_JOURNAL_RE = re.compile(r"^episode_(\d{6,})\.npz$")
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
