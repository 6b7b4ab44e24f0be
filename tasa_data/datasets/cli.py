"""`tasa-dataset`: inspect, validate and repair toolkit datasets (plus the dataset-management subcommands).

tasa-dataset info --root data/pencil        episodes per task / condition / split, durations, sync figures
tasa-dataset check --root data/pencil       loads with stock LeRobotDataset, validates contract + sidecar
tasa-dataset repair --root data/pencil      after a crash: a loadable dataset from the journal
tasa-dataset compact --root data/pencil     per-episode files into lerobot's chunked layout (crash-safe)
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tasa_data.cli import CliError, run_subcommands
from tasa_data.datasets.compact import COMMANDS as COMPACT_COMMANDS

try:
    from tasa_data.datasets.manage_cli import COMMANDS as MANAGE_COMMANDS
    from tasa_data.datasets.manage_cli import DICT_FIELDS as MANAGE_DICT_FIELDS
except ImportError:
    MANAGE_COMMANDS = {}
    MANAGE_DICT_FIELDS = ()


@dataclass
class InfoConfig:
    """Summarise a dataset from its metadata and sidecar."""

    # Dataset folder.
    root: str = ""
    # Print JSON instead of the table.
    json: bool = False
    log_level: str = "INFO"


@dataclass
class CheckConfig:
    """Load a dataset with stock lerobot and validate the contract and the sidecar."""

    # Dataset folder.
    root: str = ""
    # LeRobot repo id (default local/<folder name>).
    repo_id: str | None = None
    # Print JSON instead of text.
    json: bool = False
    log_level: str = "INFO"


@dataclass
class RepairConfig:
    """Bring a dataset back to a loadable state after a killed recorder (idempotent)."""

    # Dataset folder.
    root: str = ""
    log_level: str = "INFO"


def _root(root: str) -> Path:
    if not root:
        raise CliError("--root is required: the dataset folder")
    p = Path(root)
    if not (p / "meta" / "info.json").exists():
        raise CliError(f"{p} is not a LeRobot dataset (no meta/info.json): check --root")
    return p


def run_info(cfg: InfoConfig) -> int:
    from tasa_data.datasets.info import dataset_info, format_info
    from tasa_data.datasets.sidecar import SidecarError

    try:
        d = dataset_info(_root(cfg.root))
    except SidecarError as e:
        raise CliError(f"{e}; run `tasa-dataset repair --root {cfg.root}`") from None
    print(json.dumps(d, indent=2) if cfg.json else format_info(d))
    return 0


def run_check(cfg: CheckConfig) -> int:
    from tasa_data.datasets.check import NO_EPISODES, check_dataset, format_report, no_episodes, report_json

    root = _root(cfg.root)
    if no_episodes(root):
        raise CliError(NO_EPISODES.format(root=root))
    report = check_dataset(root, cfg.repo_id)
    print(report_json(report) if cfg.json else format_report(report))
    return 0 if report.ok else 1


def run_repair(cfg: RepairConfig) -> int:
    from tasa_data.datasets.check import no_episodes
    from tasa_data.datasets.errors import DatasetWriterError
    from tasa_data.datasets.repair import repair

    root = _root(cfg.root)
    try:
        report = repair(root)
    except DatasetWriterError as e:
        raise CliError(str(e)) from None
    print(report)
    if no_episodes(root):
        print(f"{root} has no episodes: there is nothing to check or edit until tasa-record records into it")
    return 0


COMMANDS: dict[str, tuple[type, Callable[[Any], int | None], str]] = {
    "info": (InfoConfig, run_info, "episodes per task / condition / split, durations, sync statistics"),
    "check": (CheckConfig, run_check, "load with stock LeRobotDataset; validate contract and sidecar"),
    "repair": (RepairConfig, run_repair, "after a crash: restore a loadable dataset from the journal"),
    **MANAGE_COMMANDS,
    **COMPACT_COMMANDS,
}


def main(argv: Sequence[str] | None = None) -> int:
    return run_subcommands(COMMANDS, "tasa-dataset", argv, dict_fields=tuple(MANAGE_DICT_FIELDS))


if __name__ == "__main__":
    sys.exit(main())
