"""Shared plumbing for benchmarks: each bench script prints its figures and reports them for the summary."""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Callable
from pathlib import Path

# The host-floor probe lives in the package (the tests run it too); kept importable from here.
from tasa_data.recorders.host_floor import HostFloor


def parse_args(description: str, extra: Callable[[argparse.ArgumentParser], None] | None = None) -> argparse.Namespace:
    """Common flags: --quick (shorter run, for smoke checks) and --json (where the runner wants figures);
    `extra` adds a script's own flags."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--quick", action="store_true", help="shorter run")
    ap.add_argument("--json", default=os.environ.get("TASA_BENCH_JSON"), help="append figures to this file")
    if extra is not None:
        extra(ap)
    args = ap.parse_args()
    from tasa_data.log import setup_logging

    setup_logging("WARNING")  # the figures, not library chatter (lerobot's torchcodec traceback: one line)
    return args


def report(bench: str, figures: list[tuple[str, float | int | str, str, str]], json_path: str | None) -> None:
    """Print figures as `name: value unit (goal)` and append them to the runner's JSON lines file.

    Each figure is (name, value, unit, goal); goal may be "".
    """
    print(f"\n== {bench} ==")
    for name, value, unit, goal in figures:
        shown = f"{value:,.3f}" if isinstance(value, float) else f"{value}"
        print(f"  {name:<48} {shown:>14} {unit:<10} {goal}")
    if json_path:
        with open(Path(json_path), "a", encoding="utf-8") as f:
            for name, value, unit, goal in figures:
                f.write(json.dumps({"bench": bench, "name": name, "value": value, "unit": unit, "goal": goal}) + "\n")


__all__ = ["HostFloor", "parse_args", "report"]
