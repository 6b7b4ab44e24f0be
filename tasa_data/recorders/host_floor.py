"""The host's own scheduling floor, measured beside a timed section: what no loop of ours can beat.

Two probes run over the same section:
- a bare deadline loop in a separate, otherwise idle process (`python -c`, numpy only), at the priority our
  real-time loops ask for: it sleeps to each deadline and records how late it wakes. On a shared VM the host
  pauses the guest's vCPUs for milliseconds at a time, and a busy guest delays even a sleeper; no process in
  the guest can be more punctual than this loop.
- the kernel's CPU pressure (`/proc/pressure/cpu`, "some"): the share of the section during which a runnable
  task waited for a CPU. Threads at normal priority (the simulated world, the fakes, the driver threads in
  the recorder) fall behind their rates when it is high, whatever the code does.
- the guest's steal time (`/proc/stat`): how long the hypervisor kept this VM's vCPUs off their host CPUs. While
  it does, no process in the guest runs, whatever its priority.

Benchmarks print both next to their own figures (benchmarks/bench_record.py); tests that assert timing run the
same probe and, where a timing assertion fails while the probe shows the host starved, skip with the figures
instead of failing (tests/conftest.py, `host_floor`).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import tempfile
import time
from typing import Any

_PSI = "/proc/pressure/cpu"
_STAT = "/proc/stat"


def cpu_pressure_us() -> int | None:
    """The kernel's cumulative CPU pressure ("some" total, us), or None where PSI is not available."""
    try:
        with open(_PSI, encoding="ascii") as f:
            for line in f:
                if line.startswith("some"):
                    return int(line.rsplit("total=", 1)[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def steal_ms() -> float | None:
    """CPU time the hypervisor took from this VM's vCPUs since boot, summed over them (ms), or None where the
    kernel does not say (no /proc/stat, or no steal column)."""
    try:
        with open(_STAT, encoding="ascii") as f:
            fields = f.readline().split()
        if fields[0] != "cpu" or len(fields) < 9:
            return None
        return int(fields[8]) * 1e3 / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


class HostFloor:
    """`with HostFloor(period_s, realtime_priority) as floor: ...` then `floor.result()` (figures, ms and %).

    period_s: the bare loop's period (1 ms: fine-grained stalls; 0.1 s: a 10 Hz clock's view).
    realtime_priority: SCHED_FIFO priority of the bare loop where permitted (0: normal scheduling).
    """

    def __init__(self, period_s: float = 0.001, realtime_priority: int = 0) -> None:
        self.period_s = float(period_s)
        self.realtime_priority = int(realtime_priority)
        self._proc: subprocess.Popen[bytes] | None = None
        self._out: str | None = None
        self._psi0: int | None = None
        self._t0 = self._t1 = 0.0
        self._psi1: int | None = None
        self._steal0: float | None = None
        self._steal1: float | None = None
        self._lateness_ms: Any = None
        self._result: dict[str, Any] | None = None

    def __enter__(self) -> HostFloor:
        fd, self._out = tempfile.mkstemp(prefix="tasa-floor-", suffix=".npy")
        os.close(fd)
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _FLOOR_CHILD, self._out, str(self.period_s), str(self.realtime_priority)],
            stdin=subprocess.PIPE,
        )
        self._psi0, self._steal0, self._t0 = cpu_pressure_us(), steal_ms(), time.monotonic()
        return self

    def __exit__(self, *exc: object) -> None:
        self._psi1, self._steal1, self._t1 = cpu_pressure_us(), steal_ms(), time.monotonic()
        assert self._proc is not None and self._proc.stdin is not None
        self._proc.stdin.close()  # the child stops when its stdin closes
        try:
            self._proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        self._collect()

    def _collect(self) -> Any:
        """The child's lateness samples (ms), read once and the scratch file removed, so that a section whose
        figures are never asked for leaves nothing behind in the temp folder."""
        if self._lateness_ms is not None:
            return self._lateness_ms
        import numpy as np

        a = np.zeros(0)
        if self._out is not None:
            try:
                a = np.load(self._out) / 1e6
            except (OSError, ValueError, EOFError):
                a = np.zeros(0)  # the probe did not get to write (it was starved or killed)
            finally:
                with contextlib.suppress(OSError):
                    os.unlink(self._out)
                self._out = None
        self._lateness_ms = a
        return a

    def result(self) -> dict[str, Any]:
        """Bare-loop lateness p50/p99/max (ms), wake-ups over 2 ms late (%), time in such stalls (%), periods
        missed (woken a whole period late or more), wake-ups, the CPU pressure over the section (%, None
        without PSI) and the steal time over it (% of the vCPUs' time, None where the kernel does not say)."""
        if self._result is not None:
            return self._result
        import numpy as np

        a = self._collect()
        total_ms = max(float(a.size) * self.period_s * 1e3 + float(a.sum()), 1e-9)
        wall_s = max(self._t1 - self._t0, 1e-9)
        pressure = None
        if self._psi0 is not None and self._psi1 is not None:
            pressure = min(100.0, 100.0 * (self._psi1 - self._psi0) / 1e6 / wall_s)
        steal = None
        if self._steal0 is not None and self._steal1 is not None:
            steal = 100.0 * (self._steal1 - self._steal0) / 1e3 / wall_s / (os.cpu_count() or 1)
        self._result = {
            "period_ms": self.period_s * 1e3,
            "p50_ms": float(np.percentile(a, 50)) if a.size else 0.0,
            "p99_ms": float(np.percentile(a, 99)) if a.size else 0.0,
            "max_ms": float(a.max()) if a.size else 0.0,
            "stalled_pct": 100.0 * float(a[a > 2.0].sum()) / total_ms,
            "late_2ms_pct": 100.0 * float((a > 2.0).mean()) if a.size else 0.0,
            "missed_periods": int((a >= self.period_s * 1e3).sum()),
            "wakeups": int(a.size),
            "cpu_pressure_pct": pressure,
            "steal_pct": steal,
            "wall_s": wall_s,
            "loadavg": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        }
        return self._result

    def describe(self) -> str:
        r = self.result()
        psi = "n/a" if r["cpu_pressure_pct"] is None else f"{r['cpu_pressure_pct']:.0f} %"
        steal = "n/a" if r["steal_pct"] is None else f"{r['steal_pct']:.1f} %"
        return (
            f"host floor over {r['wall_s']:.1f} s: bare {r['period_ms']:g} ms loop late p99 {r['p99_ms']:.2f} ms, "
            f"max {r['max_ms']:.1f} ms, {r['missed_periods']} periods missed; CPU pressure {psi}; steal {steal}; "
            f"load {r['loadavg']:.1f} on {os.cpu_count()} CPUs"
        )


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
