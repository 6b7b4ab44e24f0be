"""Adopting a dataset that stock lerobot tools edited: rebuild its sidecar (meta/tasa/) from what survived.

Stock `lerobot-edit-dataset` (delete_episodes, merge, split, ...) writes a new dataset without `meta/tasa/`:
the episodes lose their condition, split, outcome, rig, baseline and ground truth. `adopt(root)` rebuilds it:

- from the frames: each episode's task string names its catalogue task and condition (`tasks.task_of_string`),
  and its length is the episode's; this much is always recovered;
- from the original sidecar when given (`from_sidecar`: the dataset before the edit, e.g. the `NAME_old`
  folder `lerobot-edit-dataset` leaves after an in-place edit, or several for a merge, or just their
  `meta/tasa` folders): episode indices change in a stock edit, so each episode is matched by content, its
  length and a hash of its first frames, when the original's frames are there, or else by its task string
  and length where exactly one original episode has both. A matched episode gets its record back (split,
  outcome, rig, recording time, baseline, sync figures) and its ground truth;
- what it cannot recover is marked: an unmatched episode gets the catalogue's split of its condition (for
  self-touch: of its new index), outcome `unlabelled`, rig `import`, and `extra.adopted.unrecovered` lists
  those fields; `tasa-dataset check` warns about such episodes until they are relabelled.

Every record carries `extra.adopted` (how it was matched, and the original episode). The dataset's frames are
not touched: the sidecar is written beside them (ground truth first, `episodes.jsonl` last, atomically), under
the recorder's lock.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tasa_data.datasets import sidecar
from tasa_data.datasets.atomic import (
    DatasetEditError,
    check_no_pending_episodes,
    dataset_profile,
    read_info,
    record_history,
    recover,
    writer_lock,
)
from tasa_data.datasets.export import EpisodeFrames, contract_features, read_frames
from tasa_data.datasets.tasks import TASKS, Task, task_of_string

log = logging.getLogger(__name__)

FINGERPRINT_FRAMES = 8
# What an episode adopted without its original record lacks (its task, condition and length are always known).
UNRECOVERED = ["split", "outcome", "rig", "recorded_at", "calibration_id", "sync", "baseline", "ground_truth"]


@dataclass(frozen=True)
class Fingerprint:
    """An episode's identity across edits: its length and a hash of its first frames, per feature."""

    length: int
    hashes: dict[str, str]

    def same_episode(self, other: Fingerprint) -> bool:
        """Same length and the same first frames in every feature both have (a stock edit may drop one)."""
        common = set(self.hashes) & set(other.hashes)
        return self.length == other.length and bool(common) and all(self.hashes[k] == other.hashes[k] for k in common)


def fingerprint(frames: EpisodeFrames) -> Fingerprint:
    """The fingerprint of an episode's frames (every non-video feature of the dataset contract)."""
    hashes = {}
    for key, values in frames.arrays.items():
        arr = np.ascontiguousarray(values[:FINGERPRINT_FRAMES])
        hashes[key] = hashlib.sha256(str(arr.dtype).encode() + str(arr.shape).encode() + arr.tobytes()).hexdigest()
    return Fingerprint(frames.length, hashes)


@dataclass
class _Original:
    """One original episode that an adopted episode may be matched to."""

    source: Path  # the original dataset root
    record: sidecar.EpisodeRecord
    task_string: str
    fingerprint: Fingerprint | None  # None when the original's frames are gone (only its meta/tasa is left)
    used: bool = False


@dataclass
class AdoptResult:
    root: Path
    episodes: int
    matched: dict[str, int] = field(default_factory=dict)  # how many episodes per match kind
    unmatched: list[int] = field(default_factory=list)
    dry_run: bool = False


def _sidecar_root(path: Path) -> Path:
    """The dataset root of `path`: a dataset folder, or its meta/tasa folder."""
    if (path / sidecar.EPISODES_FILE).is_file():
        return path
    if (path / sidecar.EPISODES_FILE.name).is_file() and path.name == "tasa" and path.parent.name == "meta":
        return path.parent.parent
    raise DatasetEditError(
        f"--from_sidecar {path}: no {sidecar.EPISODES_FILE} there: give the original dataset folder (for an "
        "in-place stock edit, the NAME_old folder lerobot-edit-dataset left) or its meta/tasa folder"
    )


def _originals(paths: list[Path]) -> list[_Original]:
    out: list[_Original] = []
    for path in paths:
        root = _sidecar_root(path)
        records = sidecar.read_episodes(root)
        by_index = {r.episode_index: r for r in records}
        frames: dict[int, EpisodeFrames] = {}
        if (root / "meta" / "info.json").is_file() and (root / "meta" / "tasks.parquet").is_file():
            try:
                frames = {e.episode_index: e for e in read_frames(root)}
            except (DatasetEditError, OSError, ValueError, KeyError) as e:
                log.warning("%s: its frames do not read (%s): matching by task string and length only", root, e)
        for index, record in sorted(by_index.items()):
            cat = _catalogue_task(record.task)
            task_string = frames[index].task if index in frames else _task_string(cat, record)
            out.append(_Original(root, record, task_string, fingerprint(frames[index]) if index in frames else None))
    return out


def _catalogue_task(name: str) -> Task | None:
    return TASKS.get(name)


def _task_string(cat: Task | None, record: sidecar.EpisodeRecord) -> str:
    if cat is None:
        return ""
    try:
        return cat.task_string(record.condition)
    except ValueError:
        return ""


def _match(frames: EpisodeFrames, originals: list[_Original]) -> tuple[_Original | None, str | None]:
    """The original episode `frames` is, and how it was found: by content, else by a unique task string + length."""
    fp = fingerprint(frames)
    for o in originals:
        if not o.used and o.fingerprint is not None and o.fingerprint.same_episode(fp):
            return o, "content"
    candidates = [
        o
        for o in originals
        if not o.used and o.fingerprint is None and o.task_string == frames.task and o.record.length == frames.length
    ]
    if len(candidates) == 1:
        return candidates[0], "task string and length"
    return None, None


def adopt(
    root: str | Path,
    from_sidecar: Sequence[str | Path] | None = None,
    dry_run: bool = False,
    report: Callable[[str], None] = print,
) -> AdoptResult:
    """Rebuild meta/tasa/ of the dataset at `root` (see the module docstring); the frames are not touched."""
    root = Path(root)
    recover(root)
    info = read_info(root)
    total = int(info.get("total_episodes", 0))
    if total == 0:
        raise DatasetEditError(f"{root} has no episodes: nothing to adopt")
    if sidecar.episodes_path(root).exists():
        raise DatasetEditError(
            f"{root} already has a sidecar ({sidecar.EPISODES_FILE}): nothing to adopt (run `tasa-dataset check`; "
            "to rebuild it anyway, move that file aside first)"
        )
    check_no_pending_episodes(root)
    episodes = read_frames(root)
    if [e.episode_index for e in episodes] != list(range(total)):
        raise DatasetEditError(
            f"{root}: the data files hold episodes {[e.episode_index for e in episodes][:10]}, meta/info.json "
            f"says {total}: run `tasa-dataset check`"
        )
    parsed = []
    for e in episodes:
        found = task_of_string(e.task)
        if found is None:
            raise DatasetEditError(
                f"{root}: episode {e.episode_index}'s task string {e.task!r} is not one the catalogue writes: "
                "adopt rebuilds toolkit datasets (recorded by tasa-record) after a stock lerobot edit"
            )
        parsed.append(found)
    names = sorted({t.name for t, _ in parsed})
    if len(names) != 1:
        raise DatasetEditError(f"{root} holds episodes of several tasks ({', '.join(names)}): one dataset per task")
    originals = _originals([Path(p) for p in from_sidecar or []])

    records: list[sidecar.EpisodeRecord] = []
    ground_truth: dict[int, Path] = {}
    matched: Counter[str] = Counter()
    unmatched: list[int] = []
    for e, (task, condition) in zip(episodes, parsed):
        original, how = _match(e, originals)
        if original is not None and how is not None:
            original.used = True
            record = dataclasses.replace(
                original.record, episode_index=e.episode_index, length=e.length, condition=condition
            )
            record.extra = {
                **record.extra,
                "adopted": {
                    "matched": how,
                    "source": str(original.source),
                    "source_episode": original.record.episode_index,
                },
            }
            gt = sidecar.ground_truth_path(original.source, original.record.episode_index)
            if gt.is_file():
                ground_truth[e.episode_index] = gt
            matched[how] += 1
        else:
            record = sidecar.EpisodeRecord(
                episode_index=e.episode_index,
                task=task.name,
                condition=condition,
                split=task.split(condition, e.episode_index),
                outcome="unlabelled",
                rig="import",
                length=e.length,
                extra={"adopted": {"matched": None, "unrecovered": list(UNRECOVERED)}},
            )
            unmatched.append(e.episode_index)
        records.append(record.validate())

    task_name = names[0]
    result = AdoptResult(root, total, dict(matched), unmatched, dry_run)
    how_text = ", ".join(f"{n} by {k}" for k, n in matched.items()) or "none"
    report(
        f"adopt {root} ({total} episodes of task {task_name!r}): task and condition of every episode from its task "
        f"string; original records matched: {how_text}; ground truth for {len(ground_truth)}"
        + (" (dry run: nothing written)" if dry_run else "")
    )
    if unmatched:
        report(
            f"  not recovered for episodes {unmatched[:20]}{' ...' if len(unmatched) > 20 else ''}: "
            + ", ".join(UNRECOVERED)
            + " (split: the catalogue's; outcome: unlabelled; marked in extra.adopted.unrecovered): "
            + ("give --from_sidecar=<the original dataset>, or " if not originals else "")
            + "relabel them with `tasa-dataset relabel`"
        )
    if dry_run:
        return result

    with writer_lock(root):
        for index, src in ground_truth.items():
            target = sidecar.ground_truth_path(root, index)
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = target.with_name(f".{target.name}.tmp-adopt")
            tmp.write_bytes(src.read_bytes())
            tmp.replace(target)
        # dataset.json: the dataset's own if it survived, else the original's (its history is this data's lineage)
        dinfo: dict[str, Any] = dict(sidecar.read_dataset_info(root))
        if not dinfo and originals:
            dinfo = dict(sidecar.read_dataset_info(originals[0].source))
        dinfo.pop("format_version", None)
        dinfo.update(task=task_name, fps=int(info["fps"]))
        dinfo.setdefault("profile", dataset_profile(root).to_dict())
        dinfo["rig"] = Counter(r.rig for r in records).most_common(1)[0][0]
        features = contract_features(info)
        if not any(ft.get("dtype") == "video" for ft in features.values()):
            dinfo.pop("cameras", None)
        sidecar.write_dataset_info(root, dinfo)
        record_history(
            root,
            "",
            "adopt",
            {
                "from_sidecar": [str(o) for o in sorted({str(o.source) for o in originals})],
                "matched": dict(matched),
                "unrecovered_episodes": unmatched,
            },
        )
        sidecar.write_episodes(root, records)  # last: its presence says the adoption is complete
    report(f"adopted {root}: {total} sidecar records, {len(ground_truth)} ground truth files")
    return result
