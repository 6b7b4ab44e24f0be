"""Importing the TaSA lab's per-step pickle recordings into a toolkit dataset (the ONLY place that unpickles).

The lab's collection code saved one pickle per step, a dict with `tactile_index_tip` and `tactile_thumb_tip`
(taxels x 3 raw counts, one key per fingertip: `tactile_<tip name>`), `hand_jnt_pos` and `hand_jnt_cmd_pos`
(all Allegro joints, bus order), optionally a time in seconds (`timestamp`, `time` or `t`).

Layout discovered: every folder that directly holds step files (`*.pkl`, `*.pickle`) is one episode, its
files ordered by the last number in their names (`step_2.pkl` before `step_10.pkl`); episodes are ordered
by their folder path the same way. A folder path may name the condition hive-style (`diameter=0.7/angle=-20/ep_03`
or `diameter=0.7_angle=-20`); `--condition.AXIS=VALUE` gives the axes the path does not name.

Conversion: observation.state = hand_jnt_pos at the profile's active joints, action = hand_jnt_cmd_pos at the
same joints (the command recorded with the step), observation.tactile = raw counts minus the episode's
baseline, the mean of its first `baseline_frames` frames (stored raw in the sidecar's `baseline`), tips in
profile order. The timing columns hold the step times (every stream the same; a regular 1/fps grid when the
files carry no time).

Unpickling runs code named in the files. It happens only with `allow_pickle=True`, with a loud warning, and
through an unpickler that accepts numpy arrays and plain containers only (anything else is refused).
"""

from __future__ import annotations

import logging
import os
import pickle
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tasa_data.datasets import sidecar
from tasa_data.datasets.atomic import DatasetEditError, Verification, create_dataset
from tasa_data.datasets.export import EpisodeFrames, write_dataset
from tasa_data.datasets.tasks import Task, UnknownConditionError, get_task
from tasa_data.hand import DEFAULT_PROFILE, TIMING_STREAMS, HandProfile, timing_key

log = logging.getLogger(__name__)

STEP_SUFFIXES = (".pkl", ".pickle")
JOINT_KEY = "hand_jnt_pos"
COMMAND_KEY = "hand_jnt_cmd_pos"
TIME_KEYS = ("timestamp", "time", "t")
PICKLE_WARNING = (
    "WARNING: unpickling the files under {src}: a pickle can run arbitrary code when loaded. "
    "Only import files you recorded yourself or got from someone you trust."
)
_NUMBER = re.compile(r"(\d+)")
_HIVE = re.compile(r"([A-Za-z][A-Za-z0-9]*)=([^/_=]+)")

# What the lab's step dicts need: numpy arrays, scalars and dtypes, and plain containers.
_ALLOWED_GLOBALS = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("collections", "OrderedDict"),
    ("builtins", "dict"),
    ("builtins", "list"),
    ("builtins", "tuple"),
    ("builtins", "float"),
    ("builtins", "int"),
    ("builtins", "complex"),
    ("_codecs", "encode"),
}


class _ArraysOnlyUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refused to load {module}.{name}: the importer only accepts numpy arrays")


def _load_step(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            obj = _ArraysOnlyUnpickler(f).load()
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, ImportError) as e:
        raise DatasetEditError(f"{path}: not a step pickle the importer can read ({e})") from None
    if not isinstance(obj, dict):
        raise DatasetEditError(f"{path}: holds a {type(obj).__name__}, expected a dict of arrays per step")
    return obj


def natural_key(text: str) -> tuple[int | str, ...]:
    """Sort key that orders embedded numbers by value (step_2 before step_10)."""
    return tuple(int(p) if p.isdigit() else p for p in _NUMBER.split(text))


def _step_key(path: Path) -> tuple[int, tuple[int | str, ...]]:
    numbers = _NUMBER.findall(path.stem)
    return (int(numbers[-1]) if numbers else -1, natural_key(path.name))


@dataclass
class EpisodeSource:
    """One episode folder: its step files in order and the condition its path names."""

    folder: Path
    relative: str
    files: list[Path]
    path_condition: dict[str, str] = field(default_factory=dict)


def discover(source: str | Path) -> list[EpisodeSource]:
    """The episodes under `source` (see the module docstring for the layout)."""
    source = Path(source)
    if not source.is_dir():
        raise DatasetEditError(f"{source} is not a folder of per-step pickle files")
    episodes = []
    for folder, _dirs, files in os.walk(source):
        steps = [Path(folder) / f for f in files if f.endswith(STEP_SUFFIXES)]
        if not steps:
            continue
        rel = os.path.relpath(folder, source)
        rel = "" if rel == "." else rel
        named = dict(_HIVE.findall(rel.replace(os.sep, "/")))
        episodes.append(EpisodeSource(Path(folder), rel, sorted(steps, key=_step_key), named))
    if not episodes:
        raise DatasetEditError(f"no step files ({', '.join(STEP_SUFFIXES)}) under {source}")
    return sorted(episodes, key=lambda e: natural_key(e.relative))


def _condition(cat: Task, ep: EpisodeSource, default: dict[str, Any]) -> dict[str, Any]:
    raw = dict(default)
    raw.update({k: v for k, v in ep.path_condition.items() if k in cat.axis_names})
    try:
        return cat.validate(raw)
    except UnknownConditionError as e:
        raise DatasetEditError(
            f"episode folder {ep.relative or '.'}: {e} (name it in the path, e.g. diameter=0.7, or pass --condition)"
        ) from None


def _vector(step: dict[str, Any], key: str, size: int, path: Path) -> NDArray[np.float64]:
    if key not in step:
        raise DatasetEditError(f"{path}: no {key!r} (keys: {', '.join(sorted(map(str, step)))})")
    arr = np.asarray(step[key], dtype=np.float64).reshape(-1)
    if arr.size != size:
        raise DatasetEditError(f"{path}: {key} has {arr.size} values, expected {size}: check the hand profile")
    return arr


def convert_episode(
    ep: EpisodeSource, profile: HandProfile, fps: int, baseline_frames: int
) -> tuple[dict[str, NDArray[Any]], list[float] | None, int]:
    """Arrays of the dataset contract for one episode folder, the raw baseline, and how many frames made it."""
    steps = [(_load_step(p), p) for p in ep.files]
    joints = np.stack([_vector(s, JOINT_KEY, len(profile.all_joint_names), p) for s, p in steps])
    commands = np.stack([_vector(s, COMMAND_KEY, len(profile.all_joint_names), p) for s, p in steps])
    per_tip = profile.taxels_per_tip * profile.n_axes
    raw = np.stack(
        [np.concatenate([_vector(s, f"tactile_{tip}", per_tip, p) for tip in profile.tip_names]) for s, p in steps]
    )
    active = list(profile.active_joint_indices)
    n = min(baseline_frames, len(raw))
    baseline = raw[:n].mean(axis=0) if n > 0 else None
    tactile = raw - baseline if baseline is not None else raw
    times = [next((s[k] for k in TIME_KEYS if k in s), None) for s, _ in steps]
    if all(t is not None for t in times):
        tick = np.round(np.asarray(times, dtype=np.float64) * 1e9).astype(np.int64)
    else:
        tick = (np.arange(len(steps), dtype=np.int64) * 10**9) // fps
    arrays = {
        "observation.state": joints[:, active].astype(np.float32),
        "observation.tactile": tactile.astype(np.float32),
        "action": commands[:, active].astype(np.float32),
    }
    for stream in TIMING_STREAMS:
        arrays[timing_key(stream)] = tick.reshape(-1, 1).copy()
    return arrays, None if baseline is None else [float(v) for v in baseline], n


def import_pickles(
    source: str | Path,
    output_root: str | Path,
    task: str,
    condition: dict[str, Any] | None = None,
    fps: int = 10,
    profile: HandProfile = DEFAULT_PROFILE,
    baseline_frames: int = 10,
    outcome: str = "unlabelled",
    allow_pickle: bool = False,
    dry_run: bool = False,
    report: Callable[[str], None] = print,
) -> Verification:
    """A new dataset at `output_root` from the lab's per-step pickles under `source` (see module docstring)."""
    source, output_root = Path(source), Path(output_root)
    cat = get_task(task)
    episodes = discover(source)
    conditions = [_condition(cat, ep, condition or {}) for ep in episodes]
    frames = sum(len(ep.files) for ep in episodes)
    report(
        f"import {len(episodes)} episodes ({frames} step files) of task {task!r} from {source} at {fps} fps, "
        f"baseline = mean of the first {baseline_frames} frames -> {output_root}"
        + (" (dry run: nothing written)" if dry_run else "")
    )
    for ep, cond in zip(episodes, conditions):
        report(f"  {ep.relative or '.'}: {len(ep.files)} steps, {cat.condition_label(cond)}")
    expect = Verification(episodes=len(episodes), frames=frames, records=len(episodes))
    if dry_run:  # a dry run reads file names only, never a pickle
        if not allow_pickle:
            report("  the import itself needs --allow_pickle=true (unpickling runs code stored in the files)")
        return expect
    if not allow_pickle:
        raise DatasetEditError(
            "importing pickles runs code stored in the files: pass --allow_pickle=true if you trust them"
        )
    if output_root.exists():
        raise DatasetEditError(f"{output_root} already exists: choose a new --output_root (nothing was written)")
    message = PICKLE_WARNING.format(src=source)
    log.warning(message)
    report(message)

    def converted() -> Iterator[tuple[EpisodeFrames, sidecar.EpisodeRecord]]:
        for i, (ep, cond) in enumerate(zip(episodes, conditions)):
            arrays, baseline, n = convert_episode(ep, profile, fps, baseline_frames)
            mtime = min(p.stat().st_mtime for p in ep.files)
            record = sidecar.EpisodeRecord(
                episode_index=i,
                task=task,
                condition=cond,
                split=cat.split(cond, i),
                outcome=outcome,
                rig="import",
                recorded_at=datetime.fromtimestamp(mtime, UTC).isoformat(timespec="seconds"),
                baseline=baseline,
                extra={"source": ep.relative or ".", "steps": len(ep.files), "baseline_frames": n},
            )
            yield EpisodeFrames(i, cat.task_string(cond), arrays), record

    info = {"task": task, "fps": fps, "profile": profile.to_dict(), "rig": "import", "imported_from": str(source)}
    create_dataset(
        output_root,
        "import",
        lambda staging: write_dataset(staging, task, fps, profile, converted(), info),
        {"source": str(source.resolve()), "format": "pickle"},
    )
    report(f"wrote {output_root}: {len(episodes)} episodes, {frames} frames")
    return expect
