"""The dataset-management subcommands of `tasa-dataset`: select, filter, delete-episodes, relabel, merge, resample,
import, export, coverage and adopt.

`COMMANDS` maps each name to (config class, function, one-line help) for `tasa_data.cli.run_subcommands`;
`tasa_data.datasets.cli` merges it with info / check / repair. Pass `dict_fields=DICT_FIELDS` so that
`--condition.diameter=0.7` works. Every command prints what it will do and the resulting counts, and writes
nothing with `--dry_run=true`.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from tasa_data.cli import CliError, run_subcommands

if TYPE_CHECKING:
    from tasa_data.datasets.curate import EpisodeQuery

log = logging.getLogger(__name__)

DICT_FIELDS: tuple[str, ...] = ("condition", "set_condition")


@dataclass
class _Query:
    """Episode choice shared by select, delete-episodes and relabel (every given criterion must hold)."""

    task: str | None = None  # catalogue task name (self_touch, pencil, coin, clip)
    condition: dict[str, Any] = field(default_factory=dict)  # --condition.AXIS=VALUE, partial allowed
    split: str | None = None  # train | test
    outcome: str | None = None  # success | failure | unlabelled
    rig: str | None = None  # real | sim | fake | import
    since: str | None = None  # recorded at or after this ISO date/time (UTC unless a zone is given)
    until: str | None = None  # recorded before this ISO date/time
    episodes: list[int] | None = None  # explicit episode indices, e.g. --episodes=[0,3,7]

    def query(self) -> EpisodeQuery:
        from tasa_data.datasets.curate import EpisodeQuery

        return EpisodeQuery(
            task=self.task,
            condition=dict(self.condition),
            split=self.split,
            outcome=self.outcome,
            rig=self.rig,
            since=self.since,
            until=self.until,
            episodes=None if self.episodes is None else list(self.episodes),
        )


@dataclass
class SelectConfig(_Query):
    root: str = ""  # source dataset (left untouched)
    output_root: str = ""  # new dataset to create (must not exist)
    dry_run: bool = False  # print the plan and counts, write nothing
    log_level: str = "INFO"


@dataclass
class DeleteEpisodesConfig(_Query):
    root: str = ""  # dataset edited in place (crash-safe: rebuilt beside it, then swapped in)
    dry_run: bool = False
    log_level: str = "INFO"


@dataclass
class RelabelConfig(_Query):
    root: str = ""  # dataset edited in place
    set_outcome: str | None = None  # new outcome: success | failure | unlabelled
    set_split: str | None = None  # new split: train | test (a new condition otherwise takes the paper's split)
    set_condition: dict[str, Any] = field(default_factory=dict)  # --set_condition.AXIS=VALUE (changes task strings)
    dry_run: bool = False
    log_level: str = "INFO"


@dataclass
class MergeConfig:
    inputs: list[str] = field(default_factory=list)  # datasets of one task, e.g. --inputs=[day1,day2]
    output_root: str = ""  # new dataset (must not exist)
    dry_run: bool = False
    log_level: str = "INFO"


@dataclass
class ResampleConfig:
    root: str = ""  # source dataset (e.g. a 20 Hz recording)
    output_root: str = ""  # new dataset (must not exist)
    fps: int = 10  # target rate, lower than the source's (zero-order hold on timing.tick_ns)
    dry_run: bool = False
    log_level: str = "INFO"


@dataclass
class ImportConfig:
    source: str = ""  # folder of the lab's per-step pickles, or an exported .npz
    output_root: str = ""  # new dataset (must not exist)
    format: str = "auto"  # auto | pickle | npz (auto: a .npz file is npz, a folder is pickle)
    task: str = ""  # pickle: catalogue task name
    condition: dict[str, Any] = field(default_factory=dict)  # pickle: axes the folder names do not give
    fps: int = 10  # pickle: the rate the steps were recorded at (the lab's script used 20)
    profile: str = "default"  # pickle: hand profile (default | four_finger)
    baseline_frames: int = 10  # pickle: tactile baseline = mean of the first N raw frames (0: no subtraction)
    outcome: str = "unlabelled"  # pickle: outcome given to every imported episode
    allow_pickle: bool = False  # pickle: required; unpickling runs code stored in the files
    dry_run: bool = False
    log_level: str = "INFO"


@dataclass
class ExportConfig:
    root: str = ""  # dataset to export
    output: str = ""  # .npz file to write ([N, T, D] arrays, bounds, sidecar)
    split: str | None = None  # only this split (train | test)
    dry_run: bool = False
    log_level: str = "INFO"


@dataclass
class AdoptConfig:
    root: str = ""  # dataset edited by a stock lerobot tool (its meta/tasa is gone); its frames are not touched
    # The dataset before the stock edit (e.g. the NAME_old folder of an in-place lerobot-edit-dataset), or its
    # meta/tasa folder; several for a merge: --from_sidecar=[day1,day2]. Records are matched by content.
    from_sidecar: str | None = None
    dry_run: bool = False
    log_level: str = "INFO"


@dataclass
class CoverageConfig:
    root: str = ""  # dataset to count
    task: str | None = None  # catalogue task (default: the dataset's own)
    train_target: int = 10  # usable episodes wanted per train condition
    test_target: int = 0  # usable episodes wanted per test condition (the paper tests by rollouts)
    only_lacking: bool = False  # list only conditions that still lack episodes
    log_level: str = "INFO"


def _user_errors[C](fn: Callable[[C], int | None]) -> Callable[[C], int | None]:
    """Dataset and catalogue errors become one-line CLI errors (nothing was written when they are raised)."""

    @functools.wraps(fn)
    def wrapper(cfg: C) -> int | None:
        from tasa_data.datasets.atomic import DatasetEditError
        from tasa_data.datasets.sidecar import SidecarError
        from tasa_data.datasets.tasks import UnknownConditionError

        try:
            return fn(cfg)
        except (DatasetEditError, SidecarError, UnknownConditionError) as e:
            raise CliError(str(e)) from None
        except ValueError as e:  # lerobot's own refusals
            log.debug("refused", exc_info=True)
            raise CliError(str(e)) from None

    return wrapper


def _need(value: str, flag: str) -> str:
    if not value:
        raise CliError(f"{flag} is required")
    return value


@_user_errors
def run_select(cfg: SelectConfig) -> int:
    from tasa_data.datasets.curate import select

    select(_need(cfg.root, "--root"), _need(cfg.output_root, "--output_root"), cfg.query(), cfg.dry_run)
    return 0


@_user_errors
def run_delete_episodes(cfg: DeleteEpisodesConfig) -> int:
    from tasa_data.datasets.curate import delete_episodes

    delete_episodes(_need(cfg.root, "--root"), cfg.query(), cfg.dry_run)
    return 0


@_user_errors
def run_relabel(cfg: RelabelConfig) -> int:
    from tasa_data.datasets.curate import relabel

    relabel(
        _need(cfg.root, "--root"),
        cfg.query(),
        outcome=cfg.set_outcome,
        split=cfg.set_split,
        condition=dict(cfg.set_condition),
        dry_run=cfg.dry_run,
    )
    return 0


@_user_errors
def run_merge(cfg: MergeConfig) -> int:
    from tasa_data.datasets.merge import merge

    merge(list(cfg.inputs), _need(cfg.output_root, "--output_root"), cfg.dry_run)
    return 0


@_user_errors
def run_resample(cfg: ResampleConfig) -> int:
    from tasa_data.datasets.resample import resample

    resample(_need(cfg.root, "--root"), _need(cfg.output_root, "--output_root"), cfg.fps, cfg.dry_run)
    return 0


@_user_errors
def run_import(cfg: ImportConfig) -> int:
    from pathlib import Path

    source = Path(_need(cfg.source, "--source"))
    output = _need(cfg.output_root, "--output_root")
    fmt = cfg.format
    if fmt == "auto":
        fmt = "npz" if source.suffix == ".npz" else "pickle"
    if fmt == "npz":
        from tasa_data.datasets.export import import_npz

        import_npz(source, output, cfg.dry_run)
    elif fmt == "pickle":
        from tasa_data.datasets.import_pickle import import_pickles
        from tasa_data.hand import get_profile

        import_pickles(
            source,
            output,
            task=_need(cfg.task, "--task"),
            condition=dict(cfg.condition),
            fps=cfg.fps,
            profile=get_profile(cfg.profile),
            baseline_frames=cfg.baseline_frames,
            outcome=cfg.outcome,
            allow_pickle=cfg.allow_pickle,
            dry_run=cfg.dry_run,
        )
    else:
        raise CliError(f"--format={cfg.format!r}: expected auto, pickle or npz")
    return 0


@_user_errors
def run_export(cfg: ExportConfig) -> int:
    from tasa_data.datasets.export import export_npz

    root = _need(cfg.root, "--root")
    summary = export_npz(root, _need(cfg.output, "--output"), cfg.split, cfg.dry_run)
    what = f"{summary.episodes} episodes ({summary.frames} frames, up to {summary.max_steps} steps)"
    if cfg.dry_run:
        print(f"export {root} -> {summary.path}: {what} (dry run: nothing written)")
    else:
        print(f"exported {root} -> {summary.path}: {what}")
        for name, shape in summary.arrays.items():
            print(f"  {name}: {list(shape)}")
    return 0


def _paths(text: str | None) -> list[str]:
    """`--from_sidecar=PATH` or `--from_sidecar=[A,B]` as a list of paths."""
    if not text:
        return []
    text = text.strip()
    if text.startswith("[") and text.endswith("]"):
        return [p.strip().strip("'\"") for p in text[1:-1].split(",") if p.strip()]
    return [text]


@_user_errors
def run_adopt(cfg: AdoptConfig) -> int:
    from tasa_data.datasets.adopt import adopt

    adopt(_need(cfg.root, "--root"), _paths(cfg.from_sidecar), cfg.dry_run)
    return 0


@_user_errors
def run_coverage(cfg: CoverageConfig) -> int:
    from tasa_data.datasets.atomic import recover
    from tasa_data.datasets.coverage import coverage_for_root

    root = _need(cfg.root, "--root")
    recover(root)
    print(coverage_for_root(root, cfg.task, cfg.train_target, cfg.test_target).format(cfg.only_lacking))
    return 0


COMMANDS: dict[str, tuple[type, Callable[[Any], int | None], str]] = {
    "select": (SelectConfig, run_select, "new dataset from episodes chosen by condition, split, outcome, rig, date"),
    "filter": (SelectConfig, run_select, "alias of select"),
    "delete-episodes": (DeleteEpisodesConfig, run_delete_episodes, "delete chosen episodes in place (crash-safe)"),
    "relabel": (RelabelConfig, run_relabel, "change outcome, split or condition of chosen episodes"),
    "merge": (MergeConfig, run_merge, "join datasets of one task (same fps, profile, features) into a new one"),
    "resample": (ResampleConfig, run_resample, "a dataset at a lower rate (e.g. 20 Hz -> 10 Hz), zero-order hold"),
    "import": (ImportConfig, run_import, "the lab's per-step pickles (--allow_pickle=true) or an exported .npz"),
    "export": (ExportConfig, run_export, "[N, T, D] arrays with min-max bounds to a .npz (no pickle)"),
    "coverage": (CoverageConfig, run_coverage, "episodes per condition and split against the paper's protocol"),
    "adopt": (AdoptConfig, run_adopt, "rebuild meta/tasa after a stock lerobot edit (--from_sidecar: the original)"),
}


def main(argv: Sequence[str] | None = None) -> int:
    """These subcommands on their own (the `tasa-dataset` script adds info, check and repair)."""
    return run_subcommands(COMMANDS, "tasa-dataset", argv, dict_fields=DICT_FIELDS)
