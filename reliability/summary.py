"""One table of every figure: the benchmarks' (`make bench`) and the reliability runs' (fuzz, crash trials, soak).

    .venv/bin/python reliability/summary.py                 # reliability figures from reliability/results/
    .venv/bin/python reliability/summary.py --bench         # also run benchmarks/run_all.py and merge its figures

The reliability scripts write their JSON reports to reliability/results/ (fuzz.json, crash_trials.json,
soak.json); this reads whichever exist, so the table always shows the latest run of each.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "reliability" / "results"


def reliability_rows(results: Path = RESULTS) -> list[dict]:
    """Figures of the latest fuzz, crash-trial and soak reports, as benchmark-style rows."""
    rows: list[dict] = []

    def add(bench: str, name: str, value, unit: str = "", goal: str = "") -> None:
        rows.append({"bench": bench, "name": name, "value": value, "unit": unit, "goal": goal})

    fuzz = _load(results / "fuzz.json")
    if fuzz:
        for r in fuzz["results"]:
            t = r["target"]
            add("fuzz", f"{t} inputs", r["inputs"], "inputs", ">= 100,000")
            add("fuzz", f"{t} rejected", sum(r["rejected"].values()), "inputs")
            add("fuzz", f"{t} unhandled + property", r["unhandled_exceptions"] + r["property_violations"], "", "0")
    crash = _load(results / "crash_trials.json")
    if crash:
        add("crash", "kills", crash["kills"]["SIGKILL"] + crash["kills"]["SIGTERM"], "kills", ">= 50")
        add("crash", "episodes saved", crash["episodes_saved"], "episodes")
        add("crash", "saved episodes lost", crash["saved_episodes_lost"], "episodes", "0")
        add("crash", "problems", len(crash["problems"]), "", "0")
    soak = _load(results / "soak.json")
    if soak:
        add("soak", "duration", float(soak["minutes"]), "min", ">= 30")
        add("soak", "ticks", soak["ticks"], "ticks")
        add("soak", "late ticks", soak["late_ticks"], "ticks")
        add("soak", "stale samples", sum(soak["stale_samples"].values()), "samples")
        add("soak", "faults injected", sum(soak["faults_injected"].values()), "faults")
        for kind, n in sorted(soak["episodes_aborted_by_fault"].items()):
            add("soak", f"aborted by {kind}", n, "episodes")
        add("soak", "episodes saved", soak["episodes_saved"], "episodes")
        add("soak", "saved episodes lost", soak["saved_episodes_lost"], "episodes", "0")
        off_s = soak["torque_off_s_max"]
        if off_s is None:  # no stream stop past the watchdog in that soak: nothing was measured, not 0 s
            add("soak", "torque off after stream stop (max)", "not measured", "", "no stop past the watchdog")
        else:
            add("soak", "torque off after stream stop (max)", float(off_s), "s", "<= watchdog")
        add("soak", "torque off missed", soak["torque_off_missed"], "", "0")
        add("soak", "max |PWM| received", soak["max_abs_pwm"], "PWM", "<= per-joint cap")
        add("soak", "RSS growth, second half", float(soak["rss_growth_mb_second_half"] or 0.0), "MB", "bounded")
        add("soak", "CPU mean", float(soak["cpu_pct_mean"]), "%")
        add("soak", "problems", len(soak["problems"]), "", "0")
    return rows


def _load(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def bench_rows() -> tuple[list[dict], int]:
    """Run the benchmark runner with a figures file; its rows and exit status."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "figures.jsonl"
        env = {**os.environ, "TASA_BENCH_JSON": str(out), "HF_HUB_OFFLINE": "1"}
        rc = 0
        for script in sorted((ROOT / "benchmarks").glob("bench_*.py")):
            rc |= subprocess.call([sys.executable, str(script)], env=env)
        rows = [json.loads(line) for line in out.read_text().splitlines()] if out.exists() else []
    return rows, rc


def print_table(rows: list[dict]) -> None:
    print(
        "\n" + "=" * 100 + "\nSUMMARY (benchmarks measured in this run; reliability figures from their latest reports)"
    )
    print("=" * 100)
    for r in rows:
        v = r["value"]
        shown = f"{v:,.3f}" if isinstance(v, float) else str(v)
        print(f"{r['bench']:<14} {r['name']:<46} {shown:>14} {r['unit']:<10} {r['goal']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="One summary table of the benchmark and reliability figures.")
    ap.add_argument("--bench", action="store_true", help="run every benchmark first and include its figures")
    ap.add_argument("--results", default=str(RESULTS), help="folder of the reliability JSON reports")
    args = ap.parse_args(argv)
    rows, rc = bench_rows() if args.bench else ([], 0)
    rows += reliability_rows(Path(args.results))
    if not rows:
        print("no figures yet: run make fuzz / make crash-trials / make soak (or --bench)")
    print_table(rows)
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
