"""`tasa-eval`: the paper's analyses from datasets and checkpoints (selftouch, pca, table), and all of them.

tasa-eval selftouch --policy.path=ckpt/selftouch --root=data/self_touch --out=eval/selftouch
tasa-eval pca --root=data/pencil_eval --policy.path=ckpt/selftouch --out=eval/pca
tasa-eval table --root=data/pencil_eval --policies='["RT only", "RT+Self"]' --out=eval/table
tasa-eval reproduce --out=paper-out [--size=full|demo|quick]   # the paper's whole protocol, resumable
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

from tasa_data.cli import CliError, Subcommand, run_subcommands
from tasa_data.evaluation.reproduce.cli import ReproduceConfig, reproduce_main

log = logging.getLogger(__name__)


@dataclass
class PolicyRef:
    # Checkpoint folder of a trained tasa_selftouch policy (lerobot pretrained format).
    path: str = ""


@dataclass
class SelftouchEvalConfig:
    # Self-touch dataset root (its test split is evaluated).
    root: str = ""
    policy: PolicyRef = field(default_factory=PolicyRef)
    # Output folder for selftouch_metrics.json and selftouch.png.
    out: str = "eval/selftouch"
    split: str = "test"
    # Where self-contact segments come from: auto (ground truth if present), ground_truth, data.
    contact: str = "auto"
    # Contact threshold on the average-force trace (a.u.); empty: estimated from quiet frames.
    threshold: float | None = None
    # Shortest contact segment kept (frames).
    min_len: int = 3
    # Bootstrap resamples of contact segments for the intervals.
    n_boot: int = 1000
    # Episodes to plot (dataset indices); empty: the two with the most contact.
    episodes: list[int] = field(default_factory=list)
    seed: int = 0
    log_level: str = "INFO"


@dataclass
class PcaConfig:
    # Task dataset root (one point per episode = trial).
    root: str = ""
    # Self-touch checkpoint for case B (RT + Self); empty: case A only.
    policy: PolicyRef = field(default_factory=PolicyRef)
    out: str = "eval/pca"
    # "train", "test" or empty for every episode.
    split: str = ""
    # Frame whose features are analysed (0: the initial step).
    step: int = 0
    # Colour by one condition axis (e.g. diameter); empty: the full condition.
    colour_by: str = ""
    folds: int = 5
    seed: int = 0
    log_level: str = "INFO"


@dataclass
class TableConfig:
    # Evaluation dataset roots (written by tasa-rollout); their episodes' outcomes are tallied.
    root: list[str] = field(default_factory=list)
    # Policy names in column order (as stored by tasa-rollout --name); empty: all, in order of appearance.
    policies: list[str] = field(default_factory=list)
    out: str = "eval/table"
    log_level: str = "INFO"


def _selftouch(cfg: SelftouchEvalConfig) -> int:
    from tasa_data.evaluation.plots import plot_selftouch
    from tasa_data.evaluation.policy_io import load_selftouch_predictor
    from tasa_data.evaluation.selftouch_eval import (
        evaluate_selftouch,
        format_summary,
        pick_episodes,
        write_report,
    )
    from tasa_data.hand import HandProfile

    if not cfg.root or not cfg.policy.path:
        raise CliError("--root (self-touch dataset) and --policy.path (self-touch checkpoint) are required")
    try:
        predictor = load_selftouch_predictor(cfg.policy.path)
        report, episodes = evaluate_selftouch(
            cfg.root, predictor, cfg.split, cfg.contact, cfg.threshold, cfg.min_len, cfg.n_boot, cfg.seed
        )
        chosen = pick_episodes(episodes, cfg.episodes)
    except ValueError as e:
        raise CliError(str(e)) from None
    out = Path(cfg.out)
    report["policy"] = cfg.policy.path
    profile = HandProfile.from_dict(report["profile"])
    png = plot_selftouch(chosen, profile, out / "selftouch.png", fps=report["fps"])
    report["figure"] = str(png)
    path = write_report(report, out / "selftouch_metrics.json")
    print(format_summary(report))
    print(f"wrote {path} and {png}")
    return 0


def _pca(cfg: PcaConfig) -> int:
    from tasa_data.evaluation.pca_eval import pca_analysis
    from tasa_data.evaluation.policy_io import load_selftouch_predictor

    if not cfg.root:
        raise CliError("--root (task dataset) is required")
    out = Path(cfg.out)
    try:
        predictor = load_selftouch_predictor(cfg.policy.path) if cfg.policy.path else None
        report = pca_analysis(
            cfg.root, predictor, out / "pca.png", cfg.split or None, cfg.step, cfg.colour_by, cfg.folds, cfg.seed
        )
    except ValueError as e:
        raise CliError(str(e)) from None
    out.mkdir(parents=True, exist_ok=True)
    (out / "pca.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    for c in report["cases"]:
        print(
            f"{c['case']}: silhouette {c['silhouette_pca']:.3f} (PC1-2), {c['silhouette_full']:.3f} (all dims), "
            f"LDA CV accuracy {c['cv_accuracy']:.3f} over {c['n_points']} trials"
        )
    print(f"wrote {out / 'pca.json'} and {report['figure']}")
    return 0


def write_tables(roots: list[str], policies: list[str], out: str | Path) -> dict:
    """Tally the outcomes of evaluation datasets into a success table: Markdown, PNG, JSON; returns the summary."""
    from tasa_data.evaluation.reproduce.success import TableError, write_table

    try:
        md, summary = write_table(roots, policies, out)
    except TableError as e:
        raise CliError(str(e)) from None
    out = Path(out)
    print(md)
    print(f"wrote {out / 'success_table.md'}, {out / 'success_table.png'} and {out / 'success_table.json'}")
    return summary


def _table(cfg: TableConfig) -> int:
    if not cfg.root:
        raise CliError('--root is required (one or more evaluation datasets, e.g. --root=\'["eval/rt", "eval/self"]\')')
    try:
        write_tables(cfg.root, cfg.policies, cfg.out)
    except ValueError as e:
        raise CliError(str(e)) from None
    return 0


COMMANDS: dict[str, Subcommand] = {
    "selftouch": (SelftouchEvalConfig, _selftouch, "self-touch prediction: r on contact segments, error, figure"),
    "pca": (PcaConfig, _pca, "PCA of initial-step features, case A (RT) vs case B (RT + Self)"),
    "table": (TableConfig, _table, "success tables per condition, Wilson intervals, Fisher test"),
    "reproduce": (
        ReproduceConfig,
        reproduce_main,
        "the paper's whole protocol: data, training, trials, tables, PCA, report.md (resumable)",
    ),
}


def bare_flags(argv: list[str], config_class: type) -> list[str]:
    """`--quick` for `--quick=true`: a boolean option given without a value (draccus wants one) is switched on."""
    import dataclasses

    flags = {f"--{f.name}" for f in dataclasses.fields(config_class) if f.type in (bool, "bool")}
    out = []
    for i, arg in enumerate(argv):
        following = argv[i + 1] if i + 1 < len(argv) else "--"
        bare = arg in flags and (following.startswith("--") or following == "")
        out.append(f"{arg}=true" if bare else arg)
    return out


def main(argv: list[str] | None = None) -> int:
    import sys

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "reproduce":
        argv = [argv[0], *bare_flags(argv[1:], ReproduceConfig)]
    return run_subcommands(COMMANDS, "tasa-eval", argv)


if __name__ == "__main__":
    raise SystemExit(main())
