"""The `tasa-eval reproduce` subcommand: its options and what it does with them.

tasa-eval reproduce --out=paper-out                 # the full protocol (hours on a CPU)
tasa-eval reproduce --out=demo-out --size=demo      # what `make demo` runs (about 10 minutes)
tasa-eval reproduce --out=/tmp/q --quick=true       # tiny sizes, every step (about a minute)
"""

from __future__ import annotations

import json
import shlex
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from tasa_data.cli import CliError


@dataclass
class ReproduceConfig:
    # Output folder for everything (datasets, runs, results, report.md); a run there is resumed.
    out: str = "paper-out"
    # full (the paper's protocol), demo (what `make demo` runs) or quick (tiny, for tests).
    size: str = "full"
    # Same as --size=quick.
    quick: bool = False
    # Delete --out first instead of resuming.
    fresh: bool = False
    # Do this phase and the later ones again: generate, train or evaluate (empty: resume).
    redo: str = ""
    # Only these tasks (e.g. '["pencil"]'); empty: the size's tasks.
    tasks: list[str] = field(default_factory=list)
    # Simulation processes for tasa-sim generate and the closed-loop trials (0: one per core, at most 8).
    workers: int = 0
    # Override the size's epochs (0: keep): self-touch FCN, motion policies.
    selftouch_epochs: int = 0
    motion_epochs: int = 0
    # Override the trials per cell per variant (0: keep; the paper: 10).
    trials: int = 0
    # Override the demonstrations per training cell (0: keep; the full size: 10).
    demos_per_cell: int = 0
    # Simulator preset of every episode and trial: default, hard or varied_grip (a grasp that varies by trial).
    preset: str = "default"
    log_level: str = "WARNING"


def build_plan(cfg: ReproduceConfig):
    """The ReproducePlan the options describe."""
    from dataclasses import replace

    from tasa_data.evaluation.reproduce.plan import plan_for

    size = "quick" if cfg.quick else cfg.size
    try:
        plan = plan_for(
            size,
            Path(cfg.out),
            workers=cfg.workers or None,
            selftouch_epochs=cfg.selftouch_epochs or None,
            motion_epochs=cfg.motion_epochs or None,
            preset=cfg.preset,
        )
    except ValueError as e:
        raise CliError(str(e)) from None
    if cfg.tasks:
        unknown = [t for t in cfg.tasks if t not in ("clip", "coin", "pencil")]
        if unknown:
            raise CliError(f"--tasks: unknown {unknown}; choose from clip, coin, pencil")
        from tasa_data.evaluation.reproduce.plan import full_plan

        every = full_plan(plan.out).tasks
        plan.tasks = {t: plan.tasks.get(t, every[t]) for t in cfg.tasks}
    if cfg.trials:
        plan.tasks = {t: replace(s, trials=cfg.trials) for t, s in plan.tasks.items()}
    if cfg.demos_per_cell < 0:
        raise CliError(f"--demos_per_cell={cfg.demos_per_cell}: give a count of demonstrations (0 keeps the size's)")
    if cfg.demos_per_cell:
        plan.tasks = {t: replace(s, demos_per_cell=cfg.demos_per_cell) for t, s in plan.tasks.items()}
    return plan


def resume_command(cfg: ReproduceConfig) -> str:
    args = [f"--out={cfg.out}", f"--size={'quick' if cfg.quick else cfg.size}"]
    for name in ("workers", "selftouch_epochs", "motion_epochs", "trials", "demos_per_cell"):
        if getattr(cfg, name):
            args.append(f"--{name}={getattr(cfg, name)}")
    if cfg.tasks:
        args.append(f"--tasks={json.dumps(cfg.tasks)}")
    if cfg.preset != "default":
        args.append(f"--preset={cfg.preset}")
    return "tasa-eval reproduce " + shlex.join(args)


def reproduce_main(cfg: ReproduceConfig) -> int:
    from tasa_data.evaluation.reproduce.commands import ReproduceError
    from tasa_data.evaluation.reproduce.markers import IncompletePartError
    from tasa_data.evaluation.reproduce.runner import run

    plan = build_plan(cfg)
    if cfg.fresh and plan.out.exists():
        shutil.rmtree(plan.out)
    try:
        run(plan, redo=cfg.redo, resume_hint=resume_command(cfg))
    except (ReproduceError, IncompletePartError) as e:
        raise CliError(str(e)) from None
    return 0
