"""A recording session: episodes of one task and condition, teleoperated, synchronized, saved durably.

For each episode: the tactile baseline is captured with the fingers free (operator off on the simulated
rig), the 10 Hz synchronizer fills an `EpisodeBuffer` for the episode's length, and the finished episode is
handed to the `dataset-writer` thread. A fault (a stream stale past its limit, a driver error, a lost
device) stops the episode at once, holds the hand (teleop stops forwarding), tells the person why, and the
episode is not saved (kept with `extra.fault` only when asked). A finished episode whose samples were too
often stale or too old (the quality gate, `quality.py`) is faulted with the figures, or kept marked degraded
with `keep_degraded`. Discarded episodes are re-recorded.
"""

from __future__ import annotations

import gc
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tasa_data.datasets.sidecar import EpisodeRecord
from tasa_data.datasets.tasks import Task
from tasa_data.datasets.writer import AsyncEpisodeWriter
from tasa_data.recorders.control import DISCARD, QUIT, STOP, EpisodeControl
from tasa_data.recorders.episode import EpisodeBuffer
from tasa_data.recorders.host_floor import steal_ms
from tasa_data.recorders.quality import QualityBounds, describe, judge_quality, rig_periods_ms
from tasa_data.recorders.rig import Rig
from tasa_data.recorders.rig_config import StreamBounds
from tasa_data.recorders.sync import Synchronizer, Tick
from tasa_data.recorders.teleop import TeleopLoop
from tasa_data.recorders.tick_process import ProcessSynchronizer, tick_sources

log = logging.getLogger(__name__)

TICK_ISOLATIONS = ("auto", "process", "thread")
_NO_SHARED_STREAMS = (
    "tick_isolation 'process' needs every stream in shared memory: the Allegro hand in its PD process "
    "(allegro pd_isolation 'process', or 'auto' on a CAN bus other processes reach) and drivers with sample "
    "listeners; use tick_isolation 'auto' or 'thread'"
)


def fault_advice(fault: str, rig_kind: str) -> str:
    """What to check after a faulted episode: the device on a real rig; on a simulated or fake rig a stale stream
    means the simulated device fell behind (the host starved it), never a cable."""
    if rig_kind in ("sim", "fake") and "stale" in fault:
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        return (
            f"The hand holds its pose. The {rig_kind} rig's simulated device fell behind (load average {load:.1f} on "
            f"{os.cpu_count()} cores): give it CPU (close other work) and start again; no cable is involved"
        )
    return "The hand holds its pose; check the device, then start again"


@dataclass
class SessionSettings:
    """How episodes are recorded (the CLI fills this from its flags)."""

    episodes: int = 1
    episode_frames: int = 400
    fps: float = 10.0
    baseline_s: float = 1.0
    bounds: StreamBounds = field(default_factory=StreamBounds)
    fault_after_s: float = 0.5
    late_after_s: float = 0.005
    label_outcomes: bool = False
    keep_faulted: bool = False
    # The quality gate (recorders/quality.py): an episode with too many stale or too old samples is faulted
    # with the figures, or saved and marked degraded with keep_degraded.
    quality: QualityBounds = field(default_factory=QualityBounds)
    keep_degraded: bool = False
    max_faults: int = 3  # faulted attempts in a row before the session gives up
    ready_timeout_s: float = 5.0
    progress_every_s: float = 1.0
    seed: int = 0
    realtime_priority: int = 40  # SCHED_FIFO priority of the tick (process or thread) where permitted (0: normal)
    # Collect garbage between episodes and freeze the heap for the episode (see _settle_heap).
    freeze_gc: bool = True
    # Where the 10 Hz clock runs: "process" (its own process, reading the rig's shared-memory board: the
    # recorder's GIL cannot delay it), "thread" (a thread of the recorder), "auto" (process when every
    # stream has a shared-memory source).
    tick_isolation: str = "auto"
    # The tick wakes this long before each deadline and spins to it (see docs/recording.md, timing).
    tick_spin_s: float = 0.002

    def __post_init__(self) -> None:
        if self.tick_isolation not in TICK_ISOLATIONS:
            raise ValueError(f"tick_isolation must be one of {TICK_ISOLATIONS}, got {self.tick_isolation!r}")
        self.quality.validate()


@dataclass
class EpisodeResult:
    """What happened to one attempt: saved (with its index future), discarded or faulted, and why."""

    attempt: int
    status: str  # "saved", "discarded", "faulted", "quit"
    frames: int
    reason: str = ""
    sync: dict[str, Any] = field(default_factory=dict)
    future: Any = None

    @property
    def episode_index(self) -> int | None:
        return None if self.future is None else self.future.result()


class RecordingSession:
    """Runs episodes on a connected rig into an open `AsyncEpisodeWriter` (both owned by the caller)."""

    def __init__(
        self,
        rig: Rig,
        writer: AsyncEpisodeWriter,
        task: Task,
        condition: dict[str, Any],
        settings: SessionSettings,
        control: EpisodeControl,
        display: Any = None,
        printer: Callable[[str], None] | None = None,
    ) -> None:
        self.rig = rig
        self.writer = writer
        self.task = task
        self.condition = task.validate(condition)
        self.task_string = task.task_string(self.condition)
        self.settings = settings
        self.control = control
        self.display = display
        self.printer = printer or control.notify
        self.results: list[EpisodeResult] = []
        self.teleop = TeleopLoop(rig.leader, rig.hand, stale_after_s=settings.bounds.leader)
        if settings.tick_isolation == "process" and tick_sources(rig.streams(settings.bounds)) is None:
            raise ValueError(_NO_SHARED_STREAMS)
        self._sync: Synchronizer | ProcessSynchronizer | None = None

    # ----- session -----
    def run(self) -> list[EpisodeResult]:
        """Record until `episodes` were saved, the person quits, or faults repeat; returns every attempt."""
        s = self.settings
        saved = 0
        faults_in_row = 0
        attempt = 0
        self.teleop.start()
        try:
            while saved < s.episodes:
                cmd = self.control.wait_start(saved, s.episodes)
                if cmd == QUIT:
                    break
                result = self.record_episode(attempt, saved)
                attempt += 1
                self.results.append(result)
                if result.status == "saved":
                    saved += 1
                    faults_in_row = 0
                elif result.status == "faulted":
                    faults_in_row += 1
                    if faults_in_row >= s.max_faults:
                        self.control.notify(f"{faults_in_row} faulted attempts in a row: stopping the session")
                        break
                if result.status == "quit":
                    break
        finally:
            self.teleop.stop()
            if s.freeze_gc:
                gc.unfreeze()
        return self.results

    @property
    def faulted(self) -> list[EpisodeResult]:
        return [r for r in self.results if r.status == "faulted"]

    # ----- one episode -----
    def _settle_heap(self) -> None:
        """Between episodes: collect what the last episode left in reference cycles, then freeze the heap.

        With torch and lerobot loaded the heap holds hundreds of thousands of objects, and a full collection,
        which holds the GIL throughout, took 90-150 ms on an idle development machine and 0.7 s on a busy one:
        the tick (on a thread) missed ticks, and on the fake and simulated rigs, whose simulated hand answers
        the PD process from a thread of this process, the PD watchdog (0.25 s there without position frames) tripped
        before the episode started. Frozen objects are left out of collections, so the first boundary of a
        session only freezes what is there (`tasa-record` collects once before the devices connect), and each
        later boundary collects just what was allocated since the last freeze (the episode's objects: a few ms)
        and freezes the survivors. The session unfreezes everything when it ends.
        """
        if not self.settings.freeze_gc:
            return
        t0 = time.perf_counter()
        if gc.get_freeze_count():
            gc.collect()
        gc.freeze()
        ms = (time.perf_counter() - t0) * 1e3
        log.debug("heap settled in %.0f ms (%d objects frozen)", ms, gc.get_freeze_count())

    def _prepare(self, attempt: int) -> np.ndarray:
        """Reset the simulated world, settle the heap and capture the tactile baseline with the fingers free."""
        self._settle_heap()
        sim = self.rig.sim
        if sim is not None:
            sim.reset_episode(seed=self.settings.seed + attempt)
            sim.set_operator_enabled(False)
        try:
            baseline = self.rig.xela.capture_baseline(self.settings.baseline_s)
        finally:
            if sim is not None:
                sim.set_operator_enabled(True)
        self.teleop.release()
        self.rig.wait_ready(self.settings.ready_timeout_s, self.settings.bounds)
        return np.asarray(baseline, dtype=np.float32)

    def record_episode(self, attempt: int, saved_so_far: int) -> EpisodeResult:
        s = self.settings
        try:
            baseline = self._prepare(attempt)
        except Exception as e:
            self.teleop.hold(str(e))
            msg = f"episode {saved_so_far + 1} could not start: {e}"
            self.control.notify(msg)
            return EpisodeResult(attempt, "faulted", 0, reason=str(e))
        buf = EpisodeBuffer(self.rig.profile, s.episode_frames, cameras=self.rig.camera_specs())
        sim = self.rig.sim
        display = self.display
        control = self.control
        set_tick = getattr(control, "set_tick", None)
        gt_at = None if sim is None else getattr(sim, "ground_truth_at", None)

        def on_tick(tick: Tick) -> None:
            # The ground truth as of the tick's reading (this runs later than that with the tick process).
            gt = gt_at(tick.taken_ns) if gt_at is not None else None
            buf.append(tick, gt)
            if set_tick is not None:
                set_tick(tick.index + 1)
            if display is not None:
                display.log_frame(buf.last_frame(), {"stale": list(tick.stale), "lateness_ms": tick.lateness_ns / 1e6})

        sync = self._sync = self._synchronizer(on_tick)
        steal0 = steal_ms()
        try:
            sync.start(s.episode_frames)
        except Exception as e:  # the tick process did not start: nothing was recorded yet
            self.teleop.hold(str(e))
            self.control.notify(f"episode {saved_so_far + 1} could not start: {e}")
            return EpisodeResult(attempt, "faulted", 0, reason=str(e))
        command = None
        next_progress = time.monotonic() + s.progress_every_s
        while not sync.wait(0.02):
            cmd = control.poll()
            if cmd in (STOP, DISCARD, QUIT):
                command = cmd
                sync.stop(cmd)
                break
            if time.monotonic() >= next_progress:
                next_progress += s.progress_every_s
                self.printer(self._progress(saved_so_far, buf.length, sync))
        sync.wait()
        sync.join()
        stats = sync.stats.summary()
        steal1 = steal_ms()
        if steal0 is not None and steal1 is not None:  # the hypervisor's share of the episode, for the gate's verdict
            stats["host_steal_ms"] = round(steal1 - steal0, 1)
        quality = stats["quality"] = judge_quality(stats, rig_periods_ms(getattr(self.rig, "config", None)), s.quality)
        if sync.fault is not None:
            self.teleop.hold(sync.fault)
            keep = s.keep_faulted and buf.length > 0
            self.control.notify(
                f"episode {saved_so_far + 1} stopped after {buf.length} frames: {sync.fault}; "
                + ("kept, marked as faulted" if keep else "not saved")
                + ". "
                + fault_advice(sync.fault, getattr(self.rig, "kind", "real"))
            )
            if keep:
                fut = self._submit(buf, baseline, stats, attempt, outcome="failure", fault=sync.fault)
                return EpisodeResult(attempt, "faulted", buf.length, sync.fault, stats, fut)
            return EpisodeResult(attempt, "faulted", buf.length, sync.fault, stats)
        if command == DISCARD:
            self.control.notify(f"episode {saved_so_far + 1} discarded ({buf.length} frames); recording it again")
            return EpisodeResult(attempt, "discarded", buf.length, "discarded by the operator", stats)
        if command == QUIT:
            self.control.notify(f"quit: episode in progress ({buf.length} frames) not saved")
            return EpisodeResult(attempt, "quit", buf.length, "quit during the episode", stats)
        if buf.length == 0:
            return EpisodeResult(attempt, "discarded", 0, "no frames", stats)
        degraded = describe(quality) if quality["degraded"] else None
        if degraded is not None and not s.keep_degraded:  # a data fault, not a device's: the hand keeps following
            self.control.notify(
                f"episode {saved_so_far + 1} recorded {buf.length} frames but is not saved: {degraded}. "
                "--keep_degraded true keeps such episodes, marked; --quality.* sets the bounds"
            )
            return EpisodeResult(attempt, "faulted", buf.length, degraded, stats)
        outcome = "unlabelled"
        if s.label_outcomes:
            suggestion = None
            if sim is not None:
                ok = sim.success()
                suggestion = None if ok is None else ("success" if ok else "failure")
            outcome = control.ask_outcome(saved_so_far, suggestion)
        fut = self._submit(buf, baseline, stats, attempt, outcome=outcome, degraded=degraded)
        reason = "stopped early" if command == STOP else ""
        if degraded is not None:
            reason = ", ".join(r for r in (reason, degraded) if r)
            self.control.notify(f"episode {saved_so_far + 1} kept, marked degraded: {degraded}")
        self.printer(
            f"episode {saved_so_far + 1}/{s.episodes} recorded: {buf.length} frames, "
            f"{stats['late_ticks']} late ticks, stale {stats['stale']}; saving"
        )
        return EpisodeResult(attempt, "saved", buf.length, reason, stats, fut)

    def _synchronizer(self, on_tick: Callable[[Tick], None]) -> Synchronizer | ProcessSynchronizer:
        """The episode's clock: in the tick process when the streams allow it (see `tick_isolation`)."""
        s = self.settings
        streams = self.rig.streams(s.bounds)
        shared = tick_sources(streams) is not None
        if s.tick_isolation == "process" and not shared:
            raise ValueError(_NO_SHARED_STREAMS)
        clock = ProcessSynchronizer if s.tick_isolation != "thread" and shared else Synchronizer
        return clock(
            streams,
            s.fps,
            on_tick,
            late_after_s=s.late_after_s,
            fault_after_s=s.fault_after_s,
            realtime_priority=s.realtime_priority,
            spin_s=s.tick_spin_s,
        )

    def _submit(
        self,
        buf: EpisodeBuffer,
        baseline: np.ndarray,
        stats: dict,
        attempt: int,
        outcome: str,
        fault: str | None = None,
        degraded: str | None = None,
    ):
        extra: dict[str, Any] = {"attempt": attempt, "seed": self.settings.seed + attempt}
        if fault is not None:
            extra["fault"] = fault
        if degraded is not None:
            extra["degraded"] = degraded
        record = EpisodeRecord(
            episode_index=0,
            task=self.task.name,
            condition=dict(self.condition),
            outcome=outcome,
            rig=self.rig.kind,
            calibration_id=self.rig.calibration_id(),
            sync=stats,
            baseline=[float(v) for v in baseline.reshape(-1)],
            extra=extra,
        )
        gt = buf.ground_truth() if self.rig.sim is not None else None
        return self.writer.submit(buf.frames(self.task_string), record, gt or None)

    def _progress(self, saved: int, frames: int, sync: Synchronizer | ProcessSynchronizer) -> str:
        s = self.settings
        left = (s.episode_frames - frames) / s.fps
        h = self.rig.health()
        rates = []
        devices = [("leader", "leader"), ("hand", "allegro"), ("xela", "xela")]
        if "camera" in h:
            devices.append(("camera", "camera"))
        for name, key in devices:
            r = h.get(key, {}).get("rate_hz")
            rates.append(f"{name} {r:.0f} Hz" if isinstance(r, int | float) else f"{name} -")
        st = sync.stats
        stale = ", ".join(f"{k} {v}" for k, v in st.stale.items() if v) or "none"
        return (
            f"episode {saved + 1}/{s.episodes}: {frames}/{s.episode_frames} frames, {left:.1f} s left | "
            + " ".join(rates)
            + f" | late ticks {st.late_ticks}, stale {stale} | writer queue {self.writer.pending}"
        )
