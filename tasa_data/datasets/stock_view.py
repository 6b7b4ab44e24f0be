"""What stock lerobot reads from a dataset's files, and the crash states in which that is not what the dataset
committed: the part of `tasa-dataset check` that looks at the files on disk before anything is loaded.

How stock `LeRobotDataset(repo_id, root=...)` (lerobot 0.6) reads a v3.0 dataset, from its source
(`datasets/io_utils.py`, `dataset_metadata.py`, `dataset_reader.py`):

- `meta/info.json`: `total_episodes` is `num_episodes`; with `total_tasks` > 0 it reads `meta/tasks.parquet`;
  with `total_episodes` > 0 it reads every `meta/episodes/*/*.parquet`, and `meta/stats.json` when present;
- every `data/*/*.parquet` (a pathlib glob: dot-files match too), concatenated in sorted path order:
  `num_frames` is their row count and `ds[i]` is row i, whatever episode the metadata says it belongs to;
- when some episode 0..total_episodes-1 has no row in the data, it looks for the dataset on the Hub (refused
  offline, or for a repo id that is not there);
- a video by the path its episode's metadata row names (no glob).

So a file in those globs that no committed episode names (a complete temporary file shifts every frame, a
torn one fails the load) and an `info.json` that counts fewer episodes than the data holds make stock lerobot
load wrong frames or a wrong count; `crash_state_problems` finds each of them, and repair fixes them.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from tasa_data.datasets import durable, sidecar

PARQUET_GLOB = "*/*.parquet"  # what stock lerobot globs under data/ and meta/episodes/
EPISODES_DIR = Path("meta") / "episodes"
_CHUNK_RE = re.compile(r"^chunk-(\d+)$")
_FILE_RE = re.compile(r"^file-(\d+)\.parquet$")
_ROW_COLUMNS = ("episode_index", "length", "data/chunk_index", "data/file_index")


def stock_data_files(root: Path) -> list[Path]:
    """Every file stock lerobot reads frames from, in its order (staged and stray files included)."""
    base = root / "data"
    return sorted(base.glob(PARQUET_GLOB)) if base.is_dir() else []


def stock_episode_files(root: Path) -> list[Path]:
    """Every file stock lerobot reads episodes metadata from, in its order (staged and stray files included)."""
    base = root / EPISODES_DIR
    return sorted(base.glob(PARQUET_GLOB)) if base.is_dir() else []


def file_location(path: Path) -> tuple[int, int] | None:
    """(chunk, file) of a file named as the dataset layout names them (`chunk-NNN/file-NNN.parquet`), else None."""
    mc, mf = _CHUNK_RE.match(path.parent.name), _FILE_RE.match(path.name)
    return (int(mc.group(1)), int(mf.group(1))) if mc and mf else None


def stray_files(root: Path) -> list[Path]:
    """Files stock lerobot reads that the layout does not name: a killed writer's temporary files, foreign files."""
    return [p for p in stock_data_files(root) + stock_episode_files(root) if file_location(p) is None]


def crash_state_problems(root: Path) -> tuple[list[str], list[str]]:
    """(problems, warnings) of the files on disk as stock lerobot reads them.

    A problem is a state in which stock LeRobotDataset loads wrong frames or a wrong count, or refuses to load;
    a warning is a leftover of an interrupted save that stock lerobot does not read. Each names repair.
    """
    import pyarrow.parquet as pq

    repair_hint = f"run `tasa-dataset repair --root {root}`"
    problems: list[str] = []
    warnings: list[str] = []
    try:
        info = json.loads((root / "meta" / "info.json").read_text(encoding="utf-8"))
        n_info = int(info["total_episodes"])
        frames_info = int(info["total_frames"])
        tasks_info = int(info.get("total_tasks") or 0)
    except (OSError, ValueError, TypeError, KeyError, AttributeError) as e:
        problems.append(f"meta/info.json does not read ({type(e).__name__}): stock lerobot cannot load; {repair_hint}")
        return problems, warnings

    def rel(p: Path) -> str:
        return p.relative_to(root).as_posix()

    strays = stray_files(root)
    for p in strays:
        what = (
            "a temporary file of a killed writer"
            if p.name.startswith(durable.STAGING_PREFIX)
            else "a file the dataset layout does not name"
        )
        problems.append(
            f"{rel(p)}: {what}, read by stock lerobot (it loads every `{rel(p.parent.parent)}/{PARQUET_GLOB}`, "
            f"dot-files too), which then misindexes the frames or fails to load; {repair_hint} (it moves the file "
            f"to {sidecar.QUARANTINE_DIR.as_posix()})"
        )

    rows: list[dict[str, Any]] = []
    for p in stock_episode_files(root):
        if file_location(p) is None:
            continue
        try:
            names = set(pq.read_schema(p).names)
            table = pq.read_table(p, columns=[c for c in _ROW_COLUMNS if c in names])
            rows += table.to_pylist()
        except Exception as e:
            problems.append(f"{rel(p)} does not read ({type(e).__name__}): stock lerobot fails to load; {repair_hint}")
            return problems, warnings
    if any(set(_ROW_COLUMNS) - set(r) for r in rows):
        problems.append(f"meta/episodes: rows without {list(_ROW_COLUMNS)}; {repair_hint}")
        return problems, warnings
    committed = rows[:n_info]
    if len(rows) < n_info:
        problems.append(
            f"meta/info.json counts {n_info} episodes, the episodes metadata holds {len(rows)}: stock lerobot "
            f"refuses the dataset; {repair_hint}"
        )
    elif [int(r["episode_index"]) for r in committed] != list(range(n_info)):
        problems.append(f"meta/episodes does not hold episodes 0..{n_info - 1} in order; {repair_hint}")
    if len(rows) > n_info:
        warnings.append(
            f"meta/episodes holds {len(rows) - n_info} episode(s) beyond the {n_info} that meta/info.json counts "
            f"(a save was interrupted; stock lerobot ignores them); {repair_hint}"
        )

    named = {(int(r["data/chunk_index"]), int(r["data/file_index"])) for r in committed}
    expected = sum(int(r["length"]) for r in committed)
    present, found = 0, set()
    for p in stock_data_files(root):
        where = file_location(p)
        if where is None:
            continue
        try:
            n = int(pq.read_metadata(p).num_rows)
        except Exception as e:
            problems.append(f"{rel(p)} does not read ({type(e).__name__}): stock lerobot fails to load; {repair_hint}")
            continue
        if where in named:
            present += n
            found.add(where)
        else:
            problems.append(
                f"{rel(p)} holds {n} frames of no episode that meta/info.json counts ({n_info}): stock lerobot "
                f"counts them and reads wrong frames or a wrong count; {repair_hint}"
            )
    missing = sorted(named - found)
    if missing:
        problems.append(
            f"meta/info.json counts {n_info} episodes but the data files of {len(missing)} of them are missing "
            f"(chunk, file {missing[:3]}): stock lerobot refuses the dataset; {repair_hint}"
        )
    elif present != expected:
        problems.append(
            f"the data files of the {n_info} committed episodes hold {present} frames, their metadata says "
            f"{expected}; {repair_hint}"
        )
    if frames_info != expected and not missing:
        problems.append(
            f"meta/info.json counts {frames_info} frames, the {n_info} committed episodes hold {expected}: stock "
            f"lerobot reports a wrong count; {repair_hint}"
        )
    if tasks_info > 0:
        try:
            n_tasks = pq.read_metadata(root / "meta" / "tasks.parquet").num_rows
        except Exception as e:
            problems.append(f"meta/tasks.parquet does not read ({type(e).__name__}); {repair_hint}")
        else:
            if n_tasks < tasks_info:
                problems.append(
                    f"meta/tasks.parquet holds {n_tasks} tasks, meta/info.json counts {tasks_info}; {repair_hint}"
                )
    stats = root / "meta" / "stats.json"
    if stats.exists():
        try:
            json.loads(stats.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            problems.append(f"meta/stats.json does not read ({type(e).__name__}): stock lerobot fails; {repair_hint}")

    leftovers = [p for p in durable.staging_leftovers(root) if p not in strays]
    if leftovers:
        warnings.append(
            f"{len(leftovers)} temporary file(s) of a killed writer ({rel(leftovers[0])}"
            + (", ..." if len(leftovers) > 1 else "")
            + f"), not read by stock lerobot; {repair_hint} moves them to {sidecar.QUARANTINE_DIR.as_posix()}"
        )
    return problems, warnings
