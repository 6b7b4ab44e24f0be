"""`make demo`: record a few short pencil and self-touch episodes on the simulated rig and summarise them.

    python -m tasa_data.demo [--out demo-out] [--episodes 2] [--episode-s 3] [--rig sim|fake]

Each step is a function taking the demo's `DemoPlan`, so later steps (training, evaluation) can be added
to `STEPS` without touching the recording ones. `--rig sim` uses the simulated world
(`tasa_data.sim.rig.SimRig`); `--rig fake` (the default for now, see DEFAULT_RIG) the wire fakes with a
scripted operator.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")


@dataclass
class DemoPlan:
    out: Path
    episodes: int = 2
    episode_s: float = 3.0
    rig: str = "sim"
    # What each step produced (dataset roots by name, ...), for the steps after it.
    results: dict[str, object] = field(default_factory=dict)

    def dataset(self, name: str) -> Path:
        return self.out / name


PENCIL_CONDITION = {"diameter": 0.7, "angle": -20}


def _record(plan: DemoPlan, name: str, task: str, condition: dict) -> None:
    from tasa_data.recorders.record_cli import main as record_main

    args = [
        f"--rig={plan.rig}",
        f"--task={task}",
        f"--episodes={plan.episodes}",
        f"--episode_s={plan.episode_s}",
        "--headless=true",
        "--baseline_s=0.5",
        f"--root={plan.dataset(name)}",
        "--log_level=WARNING",
    ]
    args += [f"--condition.{k}={v}" for k, v in condition.items()]
    rc = record_main(args)
    if rc != 0:
        raise SystemExit(f"demo: recording {name} failed (exit {rc})")
    plan.results[name] = plan.dataset(name)


def record_pencil(plan: DemoPlan) -> None:
    """Pencil lead insertion, 0.7 mm at -20 deg (a training cell)."""
    _record(plan, "pencil", "pencil", PENCIL_CONDITION)


def record_self_touch(plan: DemoPlan) -> None:
    """Free index-thumb motion, no object."""
    _record(plan, "self_touch", "self_touch", {})


def show_info(plan: DemoPlan) -> None:
    """`tasa-dataset info` and `check` for every dataset recorded."""
    from tasa_data.datasets.cli import main as dataset_main

    for name in ("pencil", "self_touch"):
        if name in plan.results:
            dataset_main(["info", f"--root={plan.results[name]}"])
            dataset_main(["check", f"--root={plan.results[name]}"])


STEPS: list[Callable[[DemoPlan], None]] = [record_pencil, record_self_touch, show_info]


# The simulated world's SimRig.reset_episode currently calls SimulatedAllegro.set_q while holding its own lock,
# and the hand's thread takes the two locks in the other order (through the contact torque): object tasks can
# deadlock on it. Until that is fixed the demo records on the wire fakes unless --rig sim is asked.
DEFAULT_RIG = "sim"


def _default_rig() -> str:
    from tasa_data.recorders.rig import simrig_class

    return "fake" if simrig_class() is None else DEFAULT_RIG


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tasa_data.demo", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="demo-out", help="folder for the demo datasets (default ./demo-out)")
    ap.add_argument("--episodes", type=int, default=2, help="episodes per task")
    ap.add_argument("--episode-s", type=float, default=3.0, help="seconds per episode")
    ap.add_argument("--rig", choices=("sim", "fake"), default=None, help=f"default: {DEFAULT_RIG}")
    args = ap.parse_args(argv)
    plan = DemoPlan(Path(args.out), args.episodes, args.episode_s, args.rig or _default_rig())
    print(f"demo: recording on the {plan.rig} rig into {plan.out}", file=sys.stderr)
    for step in STEPS:
        step(plan)
    return 0


if __name__ == "__main__":
    sys.exit(main())
