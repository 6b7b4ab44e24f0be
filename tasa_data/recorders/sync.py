"""The 10 Hz synchronizer: an absolute-deadline clock that samples every stream's latest value once per tick.

Deadlines are `t0 + k / fps` on the monotonic clock, so the clock never drifts: an episode of N / fps
seconds has exactly N frames whatever the load (a late tick is still emitted, with its lateness counted;
the sample timestamps tell what was really read). At each tick the `tick-10hz` thread reads each stream's
latest sample, checks its age against that stream's bound (counting stale samples), and hands one `Tick`
to the callback. A stream stale for longer than `fault_after_s`, or a stream whose driver reports a fatal
error, ends the run with a fault naming it. The thread never touches disk or logging in the loop.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

NS = 1_000_000_000


@dataclass(frozen=True)
class Sample:
    """A stream's latest value and the monotonic ns time it was measured."""

    value: np.ndarray
    timestamp_ns: int


class Stream(Protocol):
    """What the synchronizer reads: a named source of latest samples with an age bound."""

    name: str
    max_age_s: float

    def read(self) -> Sample | None: ...

    def error(self) -> BaseException | None: ...


@dataclass
class StreamSource:
    """A `Stream` made of two callables: `read_fn() -> (value, timestamp_ns) | None` and an optional `error_fn`."""

    name: str
    read_fn: Callable[[], tuple[np.ndarray, int] | None]
    max_age_s: float
    error_fn: Callable[[], BaseException | None] | None = None
    # Where the tick process reads this stream (see tick_process.tick_sources); None: only in this process.
    shm: dict[str, Any] | None = None

    def read(self) -> Sample | None:
        r = self.read_fn()
        if r is None:
            return None
        value, ts = r
        return Sample(value, int(ts))

    def error(self) -> BaseException | None:
        return None if self.error_fn is None else self.error_fn()


@dataclass
class Tick:
    """One synchronized frame: the deadline, when it was taken, and each stream's value and sample time."""

    index: int
    tick_ns: int
    taken_ns: int
    values: dict[str, np.ndarray]
    stamps: dict[str, int]
    stale: tuple[str, ...] = ()

    @property
    def lateness_ns(self) -> int:
        return self.taken_ns - self.tick_ns


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else 0.0


@dataclass
class SyncStats:
    """Per-run figures: ticks, late and missed ticks, lateness, per-stream stale counts and sample ages."""

    fps: float
    streams: tuple[str, ...]
    capacity: int
    late_after_ns: int
    ticks: int = 0
    late_ticks: int = 0
    missed_ticks: int = 0
    stale: dict[str, int] = field(default_factory=dict)
    lateness_ns: np.ndarray = field(init=False, repr=False)  # per tick, sized in __post_init__
    ages_ns: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        n = max(self.capacity, 1)
        self.lateness_ns = np.zeros(n, dtype=np.int64)
        self.stale = dict.fromkeys(self.streams, 0)
        self.ages_ns = {s: np.zeros(n, dtype=np.int64) for s in self.streams}

    def _grow(self) -> None:
        n = 2 * self.lateness_ns.size
        self.lateness_ns = np.resize(self.lateness_ns, n)
        self.ages_ns = {s: np.resize(a, n) for s, a in self.ages_ns.items()}

    def summary(self) -> dict[str, Any]:
        """JSON-safe figures for the episode sidecar and the progress line (milliseconds)."""
        late = self.lateness_ns[: self.ticks] / 1e6
        out: dict[str, Any] = {
            "fps": self.fps,
            "ticks": self.ticks,
            "late_ticks": self.late_ticks,
            "missed_ticks": self.missed_ticks,
            "late_after_ms": self.late_after_ns / 1e6,
            "lateness_ms_p50": round(_pct(late, 50), 4),
            "lateness_ms_p99": round(_pct(late, 99), 4),
            "lateness_ms_max": round(float(late.max()) if late.size else 0.0, 4),
            "stale": dict(self.stale),
            "age_ms": {},
        }
        for s in self.streams:
            a = self.ages_ns[s][: self.ticks] / 1e6
            out["age_ms"][s] = {
                "p50": round(_pct(a, 50), 4),
                "p99": round(_pct(a, 99), 4),
                "max": round(float(a.max()) if a.size else 0.0, 4),
            }
        return out


def fault_after_ns(streams: Sequence[Stream], fault_after_s: float | Mapping[str, float]) -> dict[str, int]:
    """Per stream, how long (ns) it may stay stale before the run stops: one value, or one per name (0.5 s default)."""
    if isinstance(fault_after_s, Mapping):
        return {s.name: int(float(fault_after_s.get(s.name, 0.5)) * NS) for s in streams}
    return {s.name: int(float(fault_after_s) * NS) for s in streams}


def _thread_name(fps: float) -> str:
    return f"tick-{fps:g}hz"


class Synchronizer:
    """Absolute-deadline tick loop over a set of streams; run it on its own thread with `start()`.

    fps: tick rate. on_tick: called on the tick thread with each `Tick` (keep it short; no disk).
    late_after_s: lateness above which a tick counts as late (a tick a whole period late counts as missed).
    fault_after_s: how long a stream may stay stale (or silent) before the run stops with a fault.
    spin_s: the last part of each wait is spent spinning, holding the GIL, instead of sleeping (sleep overshoot,
        GIL hand-over). Longer spins help behind a CPU-bound thread (docs/recording.md) but starved the
        simulated rig's threads in full runs, so the default stays 2 ms.
    """

    def __init__(
        self,
        streams: Sequence[Stream],
        fps: float = 10.0,
        on_tick: Callable[[Tick], None] | None = None,
        *,
        late_after_s: float = 0.005,
        fault_after_s: float | Mapping[str, float] = 0.5,
        spin_s: float = 0.002,
        clock: Callable[[], int] = time.monotonic_ns,
        realtime_priority: int = 0,
    ) -> None:
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        names = [s.name for s in streams]
        if len(set(names)) != len(names):
            raise ValueError(f"stream names must be distinct, got {names}")
        self.streams = list(streams)
        self.fps = float(fps)
        self.period_ns = round(NS / self.fps)
        self.on_tick = on_tick
        self.late_after_ns = int(late_after_s * NS)
        self._fault_after_ns = fault_after_ns(streams, fault_after_s)
        if not 0 <= spin_s < 1.0 / self.fps:
            raise ValueError(f"spin_s must be in [0, one period), got {spin_s}")
        self.spin_ns = int(spin_s * NS)
        self.clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.fault: str | None = None
        self.stop_reason: str | None = None
        self.stats = SyncStats(self.fps, tuple(names), 0, self.late_after_ns)
        self.t0_ns: int | None = None
        self._done = threading.Event()
        # SCHED_FIFO priority for the tick thread (Linux; needs CAP_SYS_NICE); 0 keeps the normal scheduler.
        self.realtime_priority = int(realtime_priority)
        self.priority_applied = False

    # ----- control -----
    def start(self, n_ticks: int | None, t0_ns: int | None = None) -> Synchronizer:
        """Tick on the `tick-<fps>hz` thread; n_ticks None runs until stop()."""
        if self._thread is not None:
            raise RuntimeError("this synchronizer already ran; make a new one per episode")
        self._thread = threading.Thread(
            target=self.run, args=(n_ticks, t0_ns), name=_thread_name(self.fps), daemon=True
        )
        self._thread.start()
        return self

    def stop(self, reason: str = "stopped") -> None:
        """End the run before its next tick (the tick in progress, if any, is still emitted)."""
        if self.stop_reason is None:
            self.stop_reason = reason
        self._stop.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait for the run to end; True when it has."""
        return self._done.wait(timeout)

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def running(self) -> bool:
        return self._thread is not None and not self._done.is_set()

    # ----- the loop -----
    def _wait_until(self, deadline_ns: int) -> None:
        remaining = deadline_ns - self.clock()
        if remaining > self.spin_ns:
            self._stop.wait((remaining - self.spin_ns) / NS)
        # Wake spin_s early and spin to the deadline holding the GIL: the wake-up's overshoot and the wait for
        # the GIL (up to one switch interval behind a busy thread) are then paid before the deadline, not after.
        # Other threads force the GIL back only after waiting a whole switch interval themselves, longer than
        # what is left of the spin by then. (Yielding in this loop would hand the GIL back each time.)
        clock, stop = self.clock, self._stop
        while clock() < deadline_ns:
            if stop.is_set():
                return

    def run(self, n_ticks: int | None, t0_ns: int | None = None) -> SyncStats:
        """Tick in the calling thread until n_ticks were emitted, stop() or a fault; returns the stats."""
        if self.realtime_priority > 0 and hasattr(os, "sched_setscheduler"):
            try:  # pid 0 is the calling thread on Linux
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.realtime_priority))
                self.priority_applied = True
            except OSError:
                self.priority_applied = False
        try:
            return self._run(n_ticks, t0_ns)
        finally:
            self._done.set()

    def _run(self, n_ticks: int | None, t0_ns: int | None) -> SyncStats:
        capacity = n_ticks if n_ticks is not None else int(60 * self.fps)
        stats = self.stats = SyncStats(self.fps, tuple(s.name for s in self.streams), capacity, self.late_after_ns)
        streams = self.streams
        clock = self.clock
        period = self.period_ns
        t0 = self.t0_ns = clock() if t0_ns is None else int(t0_ns)
        judge = TickJudge(streams, stats, t0, self._fault_after_ns)
        k = 0
        while n_ticks is None or k < n_ticks:
            deadline = t0 + k * period
            self._wait_until(deadline)
            if self._stop.is_set():
                break
            samples = [s.read() for s in streams]
            now = clock()  # after the reads, so no sample is newer than the frame's time
            tick = judge.judge(k, deadline, now, samples)
            if tick is None:
                self.fault = judge.fault
                self.stop_reason = self.stop_reason or "fault"
                break
            if self.on_tick is not None:
                self.on_tick(tick)
            k += 1
        return stats


class TickJudge:
    """Turns one tick's readings into a `Tick`: stale checks, faults and the stats (shared by both tick loops).

    The thread loop reads the streams at the tick itself; the process loop (`tick_process.py`) reads them in
    the tick process and judges the readings here later, with the same rules and the tick's own times.
    """

    def __init__(self, streams: Sequence[Stream], stats: SyncStats, t0_ns: int, fault_after_ns: Mapping[str, int]):
        self.streams = streams
        self.stats = stats
        self.t0 = t0_ns
        self.fault_after_ns = fault_after_ns
        self.fault: str | None = None
        self._values: dict[str, np.ndarray] = {}
        self._stamps: dict[str, int] = {}
        self._stale_since: dict[str, int | None] = {s.name: None for s in streams}

    def judge(self, k: int, deadline: int, now: int, samples: list[Sample | None]) -> Tick | None:
        """The tick for these readings (taken at `now`), or None with `fault` set when the run must stop."""
        stats = self.stats
        if stats.ticks >= stats.lateness_ns.size:
            stats._grow()
        last_values, last_stamps, stale_since, t0 = self._values, self._stamps, self._stale_since, self.t0
        lateness = now - deadline
        stale: list[str] = []
        for s, sample in zip(self.streams, samples, strict=True):
            name = s.name
            err = s.error()
            if err is not None:
                self.fault = f"{name} stream failed: {err}"
                return None
            if sample is not None:
                last_values[name] = sample.value
                last_stamps[name] = sample.timestamp_ns
            ts = last_stamps.get(name)
            age = now - ts if ts is not None else now - t0
            stats.ages_ns[name][k] = age
            if ts is None or age > s.max_age_s * NS:
                stale.append(name)
                stats.stale[name] += 1
                since = stale_since[name]
                if since is None:
                    since = stale_since[name] = now if ts is None else ts + int(s.max_age_s * NS)
                if ts is None and k == 0:
                    self.fault = f"{name} stream has no sample at the first tick: check that the device streams"
                    return None
                if now - since > self.fault_after_ns[name]:
                    self.fault = (
                        f"{name} stream stale for {(now - since) / 1e9:.2f} s (last sample "
                        f"{age / 1e6:.0f} ms old, bound {s.max_age_s * 1e3:.0f} ms)"
                    )
                    return None
            else:
                stale_since[name] = None
        stats.lateness_ns[k] = lateness
        if lateness > stats.late_after_ns:
            stats.late_ticks += 1
        if lateness >= round(NS / stats.fps):
            stats.missed_ticks += 1
        stats.ticks = k + 1
        return Tick(k, deadline, now, dict(last_values), dict(last_stamps), tuple(stale))


def relative_sleep_run(
    streams: list[Stream],
    fps: float,
    duration_s: float,
    on_tick: Callable[[Tick], None] | None = None,
    work: Callable[[], None] | None = None,
    clock: Callable[[], int] = time.monotonic_ns,
) -> SyncStats:
    """lerobot-record's pacing, for comparison: sleep what is left of the period after each iteration's work,
    stop on elapsed time. Slow iterations are never made up, so frame counts fall below fps x duration."""
    period = round(NS / fps)
    names = tuple(s.name for s in streams)
    stats = SyncStats(float(fps), names, int(duration_s * fps) + 1, int(0.005 * NS))
    start = clock()
    k = 0
    ideal = start
    while clock() - start < duration_s * NS:
        it_start = clock()
        if stats.ticks >= stats.lateness_ns.size:
            stats._grow()
        stats.lateness_ns[k] = it_start - ideal  # how far this frame sits from the ideal k / fps grid
        values, stamps = {}, {}
        for s in streams:
            sample = s.read()
            if sample is not None:
                values[s.name], stamps[s.name] = sample.value, sample.timestamp_ns
                stats.ages_ns[s.name][k] = it_start - sample.timestamp_ns
        if work is not None:
            work()
        if on_tick is not None:
            on_tick(Tick(k, ideal, it_start, values, stamps))
        k += 1
        stats.ticks = k
        ideal = start + k * period
        left = period - (clock() - it_start)
        if left > 0:
            time.sleep(left / NS)
    return stats
