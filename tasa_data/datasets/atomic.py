"""Crash-safe dataset edits: build the edited dataset in a sibling folder, verify it loads, swap it in.

A researcher's recordings must survive a killed edit. Every dataset tool writes its result into a
staging folder next to the target (`.NAME.tasa-staging`, same filesystem), loads it with stock
`LeRobotDataset` and checks its episode count and sidecar, and only then puts it in place:

- in place (delete-episodes, relabel of a condition): one `renameat2(RENAME_EXCHANGE)` swaps the two
  folders atomically, so the dataset path always holds a complete dataset, old or new. Where the
  kernel or filesystem cannot exchange, two renames are used and the short gap between them is
  recovered on the next command (the verified staging folder is rolled forward);
- a new dataset (select, merge, resample, import): one rename of the staging folder to the output.

A journal (`.NAME.tasa-edit.json`, beside the dataset) names the edit and its process while it runs.
`recover(root)`, called by every command before it reads or writes, finds what an interrupted edit
left (staging folder, journal, a sidecar's temporary file) and cleans it up, leaving the old or the new
dataset, never a mix.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import json
import logging
import os
import shutil
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tasa_data.datasets import sidecar
from tasa_data.datasets.durable import STAGING_DIR
from tasa_data.hand import DEFAULT_PROFILE, PROFILES, HandProfile

if TYPE_CHECKING:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

log = logging.getLogger(__name__)

# The recorder's writer keeps these in meta/tasa/ (named once in sidecar.py). Pending journal entries mean an
# episode awaits `tasa-dataset repair`.
WRITER_LOCK = sidecar.WRITER_LOCK_FILE
WRITER_JOURNAL = sidecar.JOURNAL_DIR
GROUND_TRUTH = sidecar.GROUND_TRUTH_DIR
QUARANTINE = sidecar.QUARANTINE_DIR

STAGING_SUFFIX = ".tasa-staging"
BACKUP_SUFFIX = ".tasa-backup"
JOURNAL_SUFFIX = ".tasa-edit.json"

# Test seam: called with the name of each step of an edit ("built", "verified", "swapped", ...). Tests set it
# to raise or to SIGKILL the process at a chosen step; it is None in normal use.
fault_hook: Callable[[str], None] | None = None


class DatasetEditError(RuntimeError):
    """A dataset edit was refused or failed; the dataset on disk is unchanged. The message says what to check."""


def _step(name: str) -> None:
    if fault_hook is not None:
        fault_hook(name)


def staging_path(root: Path) -> Path:
    return root.parent / f".{root.name}{STAGING_SUFFIX}"


def backup_path(root: Path) -> Path:
    return root.parent / f".{root.name}{BACKUP_SUFFIX}"


def journal_path(root: Path) -> Path:
    return root.parent / f".{root.name}{JOURNAL_SUFFIX}"


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def repo_id_for(root: Path) -> str:
    """A local repo id for lerobot (never used to reach the Hub)."""
    return f"local/{root.name.lstrip('.') or 'dataset'}"


# ----------------------------------------------------------------------------------------------- reading


def open_dataset(root: str | Path) -> LeRobotDataset:
    """The dataset at `root` opened with stock `LeRobotDataset`; a clear error when it is not one."""
    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise DatasetEditError(f"{root} is not a LeRobot dataset (no meta/info.json): check the path")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    try:
        return LeRobotDataset(repo_id_for(root), root=root)
    except Exception as e:  # lerobot raises many kinds; name the dataset and what to run
        raise DatasetEditError(
            f"{root} does not load with LeRobotDataset ({type(e).__name__}: {e}); try `tasa-dataset repair`"
        ) from e


def read_info(root: str | Path) -> dict[str, Any]:
    """meta/info.json of a dataset (fps, features, counts), read without lerobot."""
    path = Path(root) / "meta" / "info.json"
    try:
        info: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetEditError(f"{root} is not a LeRobot dataset (no meta/info.json): check the path") from None
    except json.JSONDecodeError as e:
        raise DatasetEditError(f"{path} is not valid JSON ({e}): try `tasa-dataset repair`") from None
    return info


def dataset_profile(root: str | Path) -> HandProfile:
    """The hand profile a dataset was recorded with: from the sidecar, else inferred from its feature names."""
    info = sidecar.read_dataset_info(root)
    for key in ("profile", "hand_profile"):
        if isinstance(info.get(key), dict):
            return HandProfile.from_dict(info[key])
    names = (read_info(root).get("features", {}).get("observation.state") or {}).get("names")
    for profile in PROFILES.values():
        if names == list(profile.joint_names):
            return profile
    return DEFAULT_PROFILE


def dataset_task(root: str | Path, records: list[sidecar.EpisodeRecord] | None = None) -> str | None:
    """The catalogue task of a dataset (one dataset per task), from the sidecar; None when unknown."""
    task = sidecar.read_dataset_info(root).get("task")
    if isinstance(task, str):
        return task
    records = sidecar.read_episodes(root) if records is None else records
    names = {r.task for r in records}
    return names.pop() if len(names) == 1 else None


def checked_records(root: str | Path, total_episodes: int) -> list[sidecar.EpisodeRecord]:
    """The sidecar records, checked to cover episodes 0..total-1 exactly ([] for a dataset without a sidecar)."""
    records = sidecar.read_episodes(root)
    if records and [r.episode_index for r in records] != list(range(total_episodes)):
        have = [r.episode_index for r in records]
        raise DatasetEditError(
            f"{root}: the sidecar lists episodes {_ranges(have)} but the dataset has {total_episodes} "
            "(0..{}): run `tasa-dataset check` / `repair` first".format(total_episodes - 1)
        )
    return records


def _ranges(values: list[int]) -> str:
    if not values:
        return "none"
    out, start, prev = [], values[0], values[0]
    for v in [*values[1:], None]:
        if v is not None and v == prev + 1:
            prev = v
            continue
        out.append(f"{start}" if start == prev else f"{start}-{prev}")
        if v is not None:
            start = prev = v
    return ",".join(out)


def check_no_pending_episodes(root: str | Path) -> None:
    """Refuse to edit a dataset whose writer left an episode half-committed (repair finishes it first)."""
    journal = Path(root) / WRITER_JOURNAL
    if journal.is_dir() and any(journal.glob("episode_*.npz")):
        raise DatasetEditError(f"{root} has an episode waiting in {WRITER_JOURNAL}: run `tasa-dataset repair` first")


@contextlib.contextmanager
def writer_lock(root: Path) -> Iterator[None]:
    """Hold the recorder's lock on a dataset (no recorder may append while it is edited in place)."""
    path = root / WRITER_LOCK
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DatasetEditError(f"{root} is open for writing by a recorder: stop it first") from None
        yield
    finally:
        os.close(fd)


def copy_sidecar_extras(src: Path, dst: Path, mapping: dict[int, int], keep_quarantine: bool = False) -> None:
    """Carry meta/tasa/ files other than the episode records from `src` to a rebuilt `dst`.

    Per-episode ground truth follows the episodes (`mapping`: old index -> new index; others are dropped); the
    writer's lock and journal stay behind; the quarantine is kept only for an in-place edit.
    """
    folder = src / sidecar.SIDECAR_DIR
    if not folder.is_dir():
        return
    out = dst / sidecar.SIDECAR_DIR
    out.mkdir(parents=True, exist_ok=True)
    skip = {sidecar.EPISODES_FILE.name, WRITER_LOCK.name, WRITER_JOURNAL.name, GROUND_TRUTH.name, QUARANTINE.name}
    skip.add(STAGING_DIR.name)  # a killed writer's staged files
    for item in folder.iterdir():
        if item.name in skip or item.name.startswith("."):
            continue
        if (out / item.name).exists():
            continue  # the rebuilt dataset's own version wins (dataset.json)
        if item.is_dir():
            shutil.copytree(item, out / item.name)
        else:
            shutil.copy2(item, out / item.name)
    if keep_quarantine and (src / QUARANTINE).is_dir():
        shutil.copytree(src / QUARANTINE, dst / QUARANTINE)
    for old, new in mapping.items():
        gt = sidecar.ground_truth_path(src, old)
        if gt.is_file():
            target = sidecar.ground_truth_path(dst, new)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(gt, target)


# ---------------------------------------------------------------------------------------------- journal


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _write_journal(root: Path, obj: dict[str, Any]) -> None:
    sidecar.atomic_write_text(journal_path(root), json.dumps(obj, indent=2) + "\n")


def _read_journal(root: Path) -> dict[str, Any] | None:
    path = journal_path(root)
    if not path.exists():
        return None
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
        return obj if isinstance(obj, dict) else {}
    except (OSError, json.JSONDecodeError):
        return {}  # torn journal: the edit never got past its start


def _rmtree(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def recover(root: str | Path) -> list[str]:
    """Clean up after an interrupted edit of `root`; returns what was done (one line each, also logged).

    Refuses (DatasetEditError) while another live process holds the journal.
    """
    root = Path(root)
    done: list[str] = []
    journal = _read_journal(root)
    staging, backup = staging_path(root), backup_path(root)
    if journal is not None:
        pid = int(journal.get("pid", -1) or -1)
        if pid != os.getpid() and _pid_alive(pid):
            raise DatasetEditError(
                f"{root} is being edited by process {pid} ({journal.get('command', '?')}); wait for it to finish"
            )
    if not root.exists():
        # Only the two-rename fallback leaves no dataset at the path: the staging copy was verified first.
        if journal and journal.get("phase") == "swapping" and staging.is_dir():
            os.rename(staging, root)
            done.append(f"completed the interrupted {journal.get('command', 'edit')} (new content in place)")
        elif backup.is_dir():
            os.rename(backup, root)
            done.append(f"restored {root} from {backup.name} (the interrupted edit was rolled back)")
    if root.exists():
        for leftover in (staging, backup):
            if leftover.exists():
                _rmtree(leftover)
                done.append(f"removed {leftover.name} left by an interrupted {_command(journal)}")
        if journal is not None and journal.get("id"):
            history = sidecar.read_dataset_info(root).get("history", []) if _is_dataset(root) else []
            applied = any(isinstance(h, dict) and h.get("id") == journal["id"] for h in history)
            done.append(
                f"the interrupted {_command(journal)} was "
                + ("applied: the dataset holds the new content" if applied else "not applied: the dataset is unchanged")
            )
    elif staging.exists():
        _rmtree(staging)  # a new dataset whose build was interrupted: nothing to keep
        done.append(f"removed {staging.name}: the interrupted {_command(journal)} never produced {root.name}")
    if journal is not None:
        journal_path(root).unlink(missing_ok=True)
    if _is_dataset(root):
        done.extend(_clean_sidecar_temp(root))
    if done:
        sidecar.fsync_dir(root.parent)
    for line in done:
        log.warning("%s: %s", root, line)
    return done


def _command(journal: dict[str, Any] | None) -> str:
    return str((journal or {}).get("command") or "edit")


def _is_dataset(root: Path) -> bool:
    return (root / "meta" / "info.json").is_file()


def _clean_sidecar_temp(root: Path) -> list[str]:
    """Temporary files of sidecar.atomic_write_text whose writer died (the name ends with its pid)."""
    done: list[str] = []
    folder = root / sidecar.SIDECAR_DIR
    if not folder.is_dir():
        return done
    for tmp in folder.glob(".*.tmp-*"):
        try:
            pid = int(tmp.name.rsplit("-", 1)[1])
        except ValueError:
            continue
        if not _pid_alive(pid) or pid == os.getpid():
            # Quarantined, never deleted, as every leftover repair finds (docs/datasets.md).
            dest = root / QUARANTINE / tmp.relative_to(root)
            dest.parent.mkdir(parents=True, exist_ok=True)
            if dest.exists():
                dest = dest.with_name(f"{dest.name}.{uuid.uuid4().hex[:8]}")
            with contextlib.suppress(FileNotFoundError):
                os.replace(tmp, dest)
            done.append(
                f"moved the torn temporary file {tmp.name} to {QUARANTINE} (the sidecar itself was never half-written)"
            )
    return done


# ------------------------------------------------------------------------------------------------- swap


def _renameat2_exchange(a: Path, b: Path) -> bool:
    """Atomically exchange two paths (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, f"exchanging {a} and {b}: {os.strerror(err)}")


@dataclass
class Verification:
    """What a freshly built dataset must hold before it may replace or become a dataset."""

    episodes: int
    frames: int | None = None
    records: int | None = None  # None: the sidecar is not checked (a dataset without one)


def verify(root: Path, expect: Verification) -> None:
    """Load `root` with stock LeRobotDataset and check its counts and sidecar; raises DatasetEditError."""
    ds = open_dataset(root)
    meta = ds.meta
    if meta.total_episodes != expect.episodes:
        raise DatasetEditError(f"built dataset has {meta.total_episodes} episodes, expected {expect.episodes}")
    if expect.frames is not None and meta.total_frames != expect.frames:
        raise DatasetEditError(f"built dataset has {meta.total_frames} frames, expected {expect.frames}")
    if expect.records is not None:
        records = checked_records(root, meta.total_episodes)
        if len(records) != expect.records:
            raise DatasetEditError(f"built sidecar has {len(records)} records, expected {expect.records}")
        for r in records:
            length = int(meta.episodes[r.episode_index]["length"])
            if r.length != length:
                raise DatasetEditError(
                    f"built sidecar says episode {r.episode_index} has {r.length} frames, the data {length}"
                )


def record_history(root: Path, edit_id: str, command: str, details: dict[str, Any]) -> None:
    """Append the edit to dataset.json's history (provenance; lets `recover` tell whether an edit landed)."""
    info = sidecar.read_dataset_info(root)
    info.pop("format_version", None)
    history = list(info.get("history", []))
    history.append({"id": edit_id, "command": command, "at": now_iso(), **details})
    info["history"] = history
    sidecar.write_dataset_info(root, info)


def replace_dataset(
    root: str | Path,
    command: str,
    build: Callable[[Path], Verification],
    details: dict[str, Any] | None = None,
) -> None:
    """Edit the dataset at `root` crash-safely: `build(staging)` writes the new dataset into `staging`.

    `build` returns what the result must hold; the result is verified, then swapped in. On any error the
    staging folder is removed and the dataset at `root` is unchanged.
    """
    root = Path(root).resolve()
    recover(root)
    check_no_pending_episodes(root)
    with writer_lock(root):
        _replace_locked(root, command, build, details)


def _replace_locked(
    root: Path, command: str, build: Callable[[Path], Verification], details: dict[str, Any] | None
) -> None:
    staging = staging_path(root)
    edit_id = uuid.uuid4().hex
    _write_journal(root, {"id": edit_id, "command": command, "pid": os.getpid(), "phase": "building"})
    try:
        expect = build(staging)
        record_history(staging, edit_id, command, details or {})
        _step("built")
        verify(staging, expect)
        _step("verified")
        _write_journal(root, {"id": edit_id, "command": command, "pid": os.getpid(), "phase": "swapping"})
        if _renameat2_exchange(staging, root):
            _step("swapped")
        else:
            backup = backup_path(root)
            os.rename(root, backup)
            _step("moved-old-aside")
            os.rename(staging, root)
            os.rename(backup, staging)
            _step("swapped")
        sidecar.fsync_dir(root.parent)
        _rmtree(staging)  # now holds the old content
        _step("cleaned")
    except BaseException:
        if root.exists():
            if staging.exists():
                _rmtree(staging)
            journal_path(root).unlink(missing_ok=True)
        else:
            recover(root)  # failed between the two fallback renames: roll the verified copy forward
        raise
    journal_path(root).unlink(missing_ok=True)


def create_dataset(
    out: str | Path, command: str, build: Callable[[Path], Verification], details: dict[str, Any] | None = None
) -> Path:
    """Write a new dataset at `out` (which must not exist) crash-safely: build in staging, verify, rename."""
    out = Path(out).resolve()
    recover(out)
    if out.exists():
        raise DatasetEditError(f"{out} already exists: choose a new --output_root (nothing was written)")
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = staging_path(out)
    edit_id = uuid.uuid4().hex
    _write_journal(out, {"id": edit_id, "command": command, "pid": os.getpid(), "phase": "building"})
    try:
        expect = build(staging)
        record_history(staging, edit_id, command, details or {})
        _step("built")
        verify(staging, expect)
        _step("verified")
        os.rename(staging, out)
        sidecar.fsync_dir(out.parent)
        _step("renamed")
    except BaseException:
        if staging.exists():
            _rmtree(staging)
        journal_path(out).unlink(missing_ok=True)
        raise
    journal_path(out).unlink(missing_ok=True)
    return out
