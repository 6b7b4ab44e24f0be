"""Path containment checks for the security tests: every file a command writes stays under its dataset root."""

from __future__ import annotations

import os
from pathlib import Path


def is_within(root: str | os.PathLike, path: str | os.PathLike) -> bool:
    """True when `path`, with symlinks and `..` resolved, is `root` or inside it."""
    r = Path(root).resolve()
    p = Path(path).resolve()
    return p == r or r in p.parents


def snapshot(folder: str | os.PathLike) -> set[Path]:
    """Every file and directory under `folder` (absolute, resolved)."""
    base = Path(folder).resolve()
    out = {base}
    for dirpath, dirnames, filenames in os.walk(base):
        for name in dirnames + filenames:
            out.add(Path(dirpath, name))
    return out


def written_outside(folder: str | os.PathLike, before: set[Path], root: str | os.PathLike) -> list[Path]:
    """Paths under `folder` created since `before` that are not inside `root`."""
    return sorted(p for p in snapshot(folder) - before if not is_within(root, p))
