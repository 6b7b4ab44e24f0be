"""How the writer's files reach the disk: where a file is staged before it is published (decided here only),
publication by fsync and atomic rename, and the lock that keeps one writer per dataset."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tasa_data.datasets import sidecar
from tasa_data.datasets.errors import DatasetBusyError

# Staged files and folders start with this prefix (and the writer's pid) and live in STAGING_DIR, inside the
# dataset's own sidecar folder: on the same filesystem as the files they become (so the rename is atomic), and
# outside every path stock lerobot reads (it globs `data/*/*.parquet` and `meta/episodes/*/*.parquet`, dot-files
# included, and opens info.json, stats.json, tasks.parquet and the videos the episodes metadata names).
# Every staging location is decided by the functions below.
STAGING_PREFIX = ".tasa-tmp-"
STAGING_DIR = sidecar.SIDECAR_DIR / "staging"
# Where repair looks for staged leftovers: STAGING_DIR, and the folders earlier versions staged in (beside the
# published file), which a dataset written before the move may still hold.
STAGING_AREAS = ("data", "meta", "videos")


def staging_name(name: str) -> str:
    """The name a staged file or folder for `name` gets (this process's own, so sessions never collide)."""
    return f"{STAGING_PREFIX}{os.getpid()}-{name}"


def staging_dir(root: Path) -> Path:
    """The dataset `root`'s staging folder (created when missing)."""
    path = root / STAGING_DIR
    path.mkdir(parents=True, exist_ok=True)
    return path


def staging_path(root: Path, path: Path) -> Path:
    """Where a file bound for `path` (inside the dataset `root`) is written before it is published: in the
    staging folder, named after its whole path in the dataset (`data/chunk-000/file-002.parquet` is staged as
    `.tasa-tmp-PID-data_chunk-000_file-002.parquet`), so no reader of the dataset ever sees it."""
    try:
        rel = path.relative_to(root).as_posix()
    except ValueError:
        rel = path.name
    return staging_dir(root) / staging_name(rel.replace("/", "_"))


def encoder_staging_dir(root: Path) -> Path:
    """The video encoder's working folder in the dataset `root` (removed after each episode)."""
    return staging_dir(root) / staging_name("encode")


def staging_leftovers(root: Path) -> list[Path]:
    """Staged files and encoder folders (of any session) under the dataset `root`, in the staging folder and
    where earlier versions staged them; the quarantine is left out."""
    quarantine = (root / sidecar.QUARANTINE_DIR).as_posix() + "/"
    found: list[Path] = []
    for sub in STAGING_AREAS:
        base = root / sub
        if base.is_dir():
            found += [p for p in sorted(base.rglob(f"{STAGING_PREFIX}*")) if not p.as_posix().startswith(quarantine)]
    # A folder's contents go with it: list only the outermost staged paths.
    return [p for p in found if not any(q in p.parents for q in found)]


def publish(tmp: Path, path: Path) -> None:
    """fsync a finished staged file and rename it into place (same filesystem), then fsync the folder that
    received it, so readers see all of it or nothing and the new name survives a power cut."""
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    path.parent.mkdir(parents=True, exist_ok=True)
    os.replace(tmp, path)
    sidecar.fsync_dir(path.parent)


def atomic_write_bytes(root: Path, path: Path, data: bytes) -> None:
    """Write `data` to `path` in the dataset `root`: staged, fsynced, renamed into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = staging_path(root, path)
    with open(tmp, "wb") as f:
        f.write(data)
    publish(tmp, path)


def atomic_write_json(root: Path, path: Path, obj: Any) -> None:
    """`atomic_write_bytes` of `obj` as JSON, formatted as lerobot's write_json does (so the files look stock)."""
    atomic_write_bytes(root, path, json.dumps(obj, indent=4, ensure_ascii=False).encode("utf-8"))


def save_npz(root: Path, path: Path, arrays: Mapping[str, NDArray[Any]]) -> None:
    """Save `arrays` as an npz file at `path` in the dataset `root`: staged, fsynced, renamed into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = staging_path(root, path)
    with open(tmp, "wb") as f:
        np.savez(f, allow_pickle=False, **arrays)  # numeric and text arrays only: never a pickle
    publish(tmp, path)


@contextlib.contextmanager
def writer_lock(root: Path) -> Iterator[int]:
    """Hold the dataset's writer lock (`meta/tasa/writer.lock`) while the block runs; yields its fd.

    Raises DatasetBusyError at once when another process holds it.
    """
    path = root / sidecar.WRITER_LOCK_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DatasetBusyError(
                f"dataset {root} is open for writing by another process (lock {path}): stop the other recorder first"
            ) from None
        yield fd
    finally:
        os.close(fd)
