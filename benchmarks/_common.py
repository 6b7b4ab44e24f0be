"""Shared plumbing for benchmarks: each bench script prints its figures and reports them for the summary."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


def parse_args(description: str) -> argparse.Namespace:
    """Common flags: --quick (shorter run, for smoke checks) and --json (where the runner wants figures)."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--quick", action="store_true", help="shorter run")
    ap.add_argument("--json", default=os.environ.get("TASA_BENCH_JSON"), help="append figures to this file")
    return ap.parse_args()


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


class HostFloor:
    """The machine's own scheduling floor, measured while a benchmark runs: a separate, otherwise idle process
    sleeps 1 ms at a time and records how late it wakes. On a shared VM the host pauses the guest for
    milliseconds at a time; no thread in the guest can be more punctual than this, so a figure of ours is read
    against it (same run, same machine). `with HostFloor() as floor: ...` then `floor.result()`.
    """

    def __init__(self, period_s: float = 0.001, realtime_priority: int = 0) -> None:
        self.period_s = period_s
        self.realtime_priority = realtime_priority  # SCHED_FIFO for the probe, where permitted (as our loops ask)
        self._proc = None
        self._out: str | None = None

    def __enter__(self) -> HostFloor:
        import subprocess
        import sys
        import tempfile

        fd, self._out = tempfile.mkstemp(prefix="tasa-floor-", suffix=".npy")
        os.close(fd)
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _FLOOR_CHILD, self._out, str(self.period_s), str(self.realtime_priority)],
            stdin=subprocess.PIPE,
        )
        return self

    def __exit__(self, *exc: object) -> None:
        assert self._proc is not None
        self._proc.stdin.close()  # the child stops when its stdin closes
        self._proc.wait(timeout=10)

    def result(self) -> dict[str, float]:
        """Wake-up lateness p50/p99/max (ms), the share of wake-ups over 2 ms late, and of time in such stalls."""
        import numpy as np

        assert self._out is not None
        a = np.load(self._out) / 1e6
        os.unlink(self._out)
        total_ms = max(float(a.size) * self.period_s * 1e3 + float(a.sum()), 1e-9)
        return {
            "p50_ms": float(np.percentile(a, 50)) if a.size else 0.0,
            "p99_ms": float(np.percentile(a, 99)) if a.size else 0.0,
            "max_ms": float(a.max()) if a.size else 0.0,
            "stalled_pct": 100.0 * float(a[a > 2.0].sum()) / total_ms,
            "late_2ms_pct": 100.0 * float((a > 2.0).mean()) if a.size else 0.0,
            "missed_periods": int((a >= self.period_s * 1e3).sum()),
            "wakeups": int(a.size),
        }


_FLOOR_CHILD = """
import os, sys, threading, time, numpy as np
out, period, prio = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
if prio > 0:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except OSError:
        pass
done = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
late = []
p_ns = int(period * 1e9)
nxt = time.monotonic_ns() + p_ns
while not done.is_set():
    d = nxt - time.monotonic_ns()
    if d > 0:
        time.sleep(d / 1e9)
    now = time.monotonic_ns()
    late.append(now - nxt)
    nxt = max(nxt + p_ns, now)
np.save(out, np.asarray(late, dtype=np.int64))
"""
