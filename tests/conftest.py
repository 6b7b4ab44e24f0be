"""Shared test setup: offline Hugging Face, local roots only; the host-floor probe for tests that assert timing."""

import os
import re
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

# Failures that only timing explains: a stream stale or silent past its bound, a watchdog, frames lost behind a
# slow recorder, samples too old for the quality gate.
TIMING_FAULT = re.compile(
    r"stream stale for|sent no complete set of position frames|watchdog|no fresh samples from|frames lost|"
    r"degraded samples|no XELA frames|fell behind|timed out|did not start in time",
    re.IGNORECASE,
)

# The quality gate (recorders/quality.py) judges sample freshness; the recording tests check the recording path,
# on a test machine that is often busy while the device readers still share the recorder's GIL (issue 17,
# items 1-2), so they record with the gate open. The gate has its own tests (test_record_quality.py).
OPEN_GATE_ARGS = ("--quality.max_stale_pct=100", "--quality.max_age_periods=1e9")


def open_gate():
    """`QualityBounds` that pass every episode (see OPEN_GATE_ARGS)."""
    from tasa_data.recorders.quality import QualityBounds

    return QualityBounds(max_stale_pct=100.0, max_age_periods=1e9)


class FloorWatch:
    """The host's scheduling floor over one test (tasa_data/recorders/host_floor.py): a bare 3 ms loop at normal
    priority (the simulated devices' and driver threads' view), a bare 1 ms loop at the tick's SCHED_FIFO
    priority (the real-time loops' view), the kernel's CPU pressure and the VM's steal time.

    The host could not hold real time when, over the test, a runnable task waited for a CPU more than
    `MAX_PRESSURE_PCT` of the time, the normal-priority loop woke `MAX_NORMAL_P99_MS` late at p99, the
    real-time loop `MAX_RT_MAX_MS` late at worst, or the hypervisor kept the vCPUs off more than `MAX_STEAL_PCT`
    of the time (then every process in the guest stops at once, whatever its priority). A test whose timing
    assertion fails then skips, stating the figures; on a host that held real time the failure stands.
    """

    MAX_PRESSURE_PCT = 25.0
    MAX_NORMAL_P99_MS = 6.0  # two periods of the simulated hand's 333 Hz
    MAX_RT_MAX_MS = 100.0
    MAX_STEAL_PCT = 1.0

    def __init__(self) -> None:
        from tasa_data.recorders.host_floor import HostFloor

        self.normal = HostFloor(period_s=0.003)
        self.rt = HostFloor(period_s=0.001, realtime_priority=40)
        self._open = False

    def start(self) -> "FloorWatch":
        self.normal.__enter__()
        self.rt.__enter__()
        self._open = True
        return self

    def stop(self) -> None:
        if self._open:
            self._open = False
            self.rt.__exit__(None, None, None)
            self.normal.__exit__(None, None, None)

    def starved(self) -> list[str]:
        """Why the host could not hold real time over the test so far ([] when it could)."""
        self.stop()
        n, r = self.normal.result(), self.rt.result()
        why = []
        if n["cpu_pressure_pct"] is not None and n["cpu_pressure_pct"] > self.MAX_PRESSURE_PCT:
            why.append(f"CPU pressure {n['cpu_pressure_pct']:.0f} % (over {self.MAX_PRESSURE_PCT:g} %)")
        if n["p99_ms"] > self.MAX_NORMAL_P99_MS:
            why.append(f"a normal-priority 3 ms loop woke {n['p99_ms']:.1f} ms late at p99")
        if r["max_ms"] > self.MAX_RT_MAX_MS:
            why.append(f"a SCHED_FIFO 1 ms loop woke up to {r['max_ms']:.0f} ms late")
        if n["steal_pct"] is not None and n["steal_pct"] > self.MAX_STEAL_PCT:
            why.append(f"the hypervisor kept the vCPUs off {n['steal_pct']:.1f} % of the time (steal)")
        return why

    def describe(self) -> str:
        self.stop()
        n, r = self.normal.result(), self.rt.result()
        psi = "n/a" if n["cpu_pressure_pct"] is None else f"{n['cpu_pressure_pct']:.0f} %"
        steal = "n/a" if n["steal_pct"] is None else f"{n['steal_pct']:.1f} %"
        return (
            f"over {n['wall_s']:.0f} s: CPU pressure {psi}, steal {steal}, normal 3 ms loop late p99 "
            f"{n['p99_ms']:.1f} ms / max {n['max_ms']:.0f} ms, FIFO 1 ms loop late p99 {r['p99_ms']:.2f} ms / max "
            f"{r['max_ms']:.0f} ms, load {n['loadavg']:.1f} on {os.cpu_count()} CPUs"
        )

    def excuse(self, what: str, evidence: str | Iterable[str] = "") -> None:
        """A timing assertion failed (`what`): skip, with the figures, when the host was starved and the evidence
        (fault reasons, a command's output) names a timing fault; otherwise return, and the test fails."""
        text = evidence if isinstance(evidence, str) else "\n".join(evidence)
        if text and not TIMING_FAULT.search(text):
            return  # not a timing fault: a real failure
        why = self.starved()
        if why:
            detail = TIMING_FAULT.search(text)
            line = next((ln for ln in text.splitlines() if detail and detail.group(0) in ln), "")[:300]
            pytest.skip(
                f"the host could not hold real time during this test ({'; '.join(why)}; {self.describe()}): {what}"
                + (f" [{line.strip()}]" if line else "")
            )

    @contextmanager
    def excusing(self, what: str, evidence=lambda: "") -> Iterator[None]:
        """Run a timed section; an AssertionError in it skips the test when `excuse` allows it."""
        try:
            yield
        except AssertionError as e:
            ev = evidence() if callable(evidence) else evidence
            self.excuse(what, ev if ev else str(e))
            raise


@pytest.fixture
def host_floor() -> Iterator[FloorWatch]:
    """The host-floor probe, running through the test (see `FloorWatch`)."""
    watch = FloorWatch().start()
    try:
        yield watch
    finally:
        watch.stop()


@pytest.fixture
def stock_load_temp(tmp_path, monkeypatch) -> Iterator[None]:
    """For a test that loads a policy through lerobot 0.6.1's own `from_pretrained`, which leaves a tmp*.json in
    the temp folder per load: those files go to the test's folder, not the user's /tmp."""
    folder = tmp_path / "stock-load-temp"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    yield
