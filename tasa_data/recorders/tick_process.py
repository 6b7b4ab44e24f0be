"""The 10 Hz clock in a process of its own: deadlines kept without waiting for the recorder's GIL.

In the recorder's process, the tick thread shares the interpreter lock with the driver threads, the writer and
(on the simulated rig) the world; a thread that holds it, or is paused by the host while holding it, delays the
tick. Here the `tasa-tick` process does only the clock: at each absolute deadline it copies every stream's latest
sample from shared memory (the `SampleBoard` the driver threads publish into, the Allegro PD process's state
block) into a ring of frames, also in shared memory. `ProcessSynchronizer`, in the recorder, is the
`Synchronizer` interface over it: a consumer thread takes the frames as they come and judges them with the same
rules (`TickJudge`), a little later, with each tick's own times. Nothing in the tick process blocks on the
recorder; frames the recorder failed to take before the ring wrapped end the run with a fault, never silently.
"""

from __future__ import annotations

import contextlib
import json
import mmap
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from tasa_data.recorders.board import SampleBoard, shm_file
from tasa_data.recorders.sync import NS, Sample, Stream, SyncStats, Tick, TickJudge, fault_after_ns

# ring header (int64 slots)
_WRITTEN, _STOP, _DONE, _T0, _READY, _RT, _N_HEAD = 0, 1, 2, 3, 4, 5, 8
DONE_TICKS, DONE_STOPPED, DONE_ORPHANED, DONE_ERROR = 1, 2, 3, 4
_SPAWN_TIMEOUT_S = 20.0
_POLL_NS = 1_000_000  # the consumer looks for a frame this long after its deadline, then this often


def _frame_layout(streams: list[dict[str, Any]]) -> tuple[int, list[tuple[int, tuple[int, ...], str]]]:
    """Bytes per frame and, per stream, (offset of its timestamp, value shape, dtype); the value follows."""
    off = 16  # tick_ns, taken_ns
    fields = []
    for s in streams:
        shape, dtype = tuple(s["shape"]), s["dtype"]
        fields.append((off, shape, dtype))
        nbytes = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
        off += 8 + (nbytes + 7) // 8 * 8
    return (off + 63) // 64 * 64, fields


class _Ring:
    """Frames in shared memory, written by the tick process and read by the recorder."""

    def __init__(self, streams: list[dict[str, Any]], capacity: int, fd: int | None = None) -> None:
        self.capacity = capacity
        self.frame_bytes, fields = _frame_layout(streams)
        size = 64 + capacity * self.frame_bytes
        self._owner = fd is None
        if fd is None:
            self.fd, self._mm = shm_file(size, "tasa-ticks")
        else:
            self.fd, self._mm = fd, mmap.mmap(fd, size)
        # The header (written, stop, done, t0, ready, rt flags); None once closed.
        self.head: np.ndarray | None = np.ndarray((_N_HEAD,), dtype=np.int64, buffer=self._mm)
        self.times: list[np.ndarray] = []
        self.stamps: list[list[np.ndarray]] = []
        self.values: list[list[np.ndarray]] = []
        for i in range(capacity):
            base = 64 + i * self.frame_bytes
            self.times.append(np.ndarray((2,), dtype=np.int64, buffer=self._mm, offset=base))
            self.stamps.append(
                [np.ndarray((1,), dtype=np.int64, buffer=self._mm, offset=base + o) for o, _, _ in fields]
            )
            self.values.append(
                [np.ndarray(shape, dtype=dt, buffer=self._mm, offset=base + o + 8) for o, shape, dt in fields]
            )

    def close(self) -> None:
        self.head = None
        self.times, self.stamps, self.values = [], [], []
        with contextlib.suppress(BufferError, ValueError):
            self._mm.close()
        if self._owner:
            with contextlib.suppress(OSError):
                os.close(self.fd)


# ----------------------------------------------------------------------------------------------------------
# the tick process
# ----------------------------------------------------------------------------------------------------------


def _readers(streams: list[dict[str, Any]]) -> list[Callable[[np.ndarray, np.ndarray], None]]:
    """One function per stream that copies its latest sample into a frame's (timestamp, value) views."""
    boards: dict[int, SampleBoard] = {}
    views: dict[str, Any] = {}
    out: list[Callable[[np.ndarray, np.ndarray], None]] = []
    for s in streams:
        src = s["source"]
        if src["kind"] == "board":
            desc = src["board"]
            board = boards.get(desc["fd"]) or boards.setdefault(desc["fd"], SampleBoard.attach(desc))
            slot = src["slot"]

            def read_board(ts: np.ndarray, value: np.ndarray, board=board, slot=slot) -> None:
                ts[0] = board.read_into(slot, value)

            out.append(read_board)
        elif src["kind"] == "allegro":
            from tasa_data.drivers.allegro.shm import SharedStateView

            desc = src["allegro"]
            view = views.get(desc["fd"]) or views.setdefault(desc["fd"], SharedStateView(desc))
            index = np.asarray(src["index"], dtype=np.intp)
            scratch = np.empty(index.size)
            want_target = src["field"] == "target"

            def read_hand(ts, value, view=view, index=index, scratch=scratch, want_target=want_target) -> None:
                if want_target:
                    ts[0] = view.read_into(scratch, value, index)
                else:
                    ts[0] = view.read_into(value, scratch, index)

            out.append(read_hand)
        else:
            raise ValueError(f"unknown tick source kind {src['kind']!r}")
    return out


def _set_fifo(priority: int) -> bool:
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except OSError:
        return False


def child_main(spec: dict[str, Any]) -> int:
    """Tick until n_ticks, the stop flag, or the recorder's exit; every frame goes into the ring."""
    streams = spec["streams"]
    ring = _Ring(streams, int(spec["capacity"]), fd=int(spec["ring_fd"]))
    readers = _readers(streams)
    head = ring.head
    assert head is not None  # a ring just opened
    head[_RT] = 1 if _set_fifo(int(spec["realtime_priority"])) else 0
    period = int(spec["period_ns"])
    spin = int(spec["spin_ns"])
    n_ticks = spec["n_ticks"]
    parent = int(spec["parent_pid"])
    clock = time.monotonic_ns
    t0 = int(spec["t0_ns"]) if spec.get("t0_ns") is not None else clock()
    head[_T0] = t0
    head[_READY] = 1
    cap = ring.capacity
    k = 0
    done = DONE_TICKS
    try:
        while n_ticks is None or k < n_ticks:
            deadline = t0 + k * period
            remaining = deadline - clock()
            if remaining > spin:
                time.sleep((remaining - spin) / NS)
            while clock() < deadline:
                pass
            if head[_STOP]:
                done = DONE_STOPPED
                break
            if os.getppid() != parent:
                done = DONE_ORPHANED
                break
            i = k % cap
            times, stamps, values = ring.times[i], ring.stamps[i], ring.values[i]
            for read, ts, value in zip(readers, stamps, values, strict=True):
                read(ts, value)
            times[0] = deadline
            times[1] = clock()  # the frame's time: when the reads were done, so no sample is newer than it
            k += 1
            head[_WRITTEN] = k
    except BaseException:
        done = DONE_ERROR
        raise
    finally:
        head[_DONE] = done
    return 0


# ----------------------------------------------------------------------------------------------------------
# the recorder's side
# ----------------------------------------------------------------------------------------------------------


def tick_sources(streams: Sequence[Stream]) -> list[dict[str, Any]] | None:
    """The tick process's view of these streams, or None when one of them cannot be read from another process."""
    out = []
    for s in streams:
        src = getattr(s, "shm", None)
        if src is None:
            return None
        out.append({"name": s.name, "shape": list(src["shape"]), "dtype": src["dtype"], "source": src})
    return out


class ProcessSynchronizer:
    """The `Synchronizer` interface with the clock in the `tasa-tick` process; the streams need `shm` sources.

    Frames are judged on the recorder's `tick-consumer` thread, so `on_tick` runs there (later than the tick,
    by however long the recorder took to get to it; each `Tick` carries its own deadline and read time).
    ring_s: how far the recorder may fall behind the clock before the run stops with a fault.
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
        realtime_priority: int = 0,
        ring_s: float = 5.0,
    ) -> None:
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        if not 0 <= spin_s < 1.0 / fps:
            raise ValueError(f"spin_s must be in [0, one period), got {spin_s}")
        sources = tick_sources(streams)
        if sources is None:
            missing = [s.name for s in streams if getattr(s, "shm", None) is None]
            raise ValueError(f"streams {missing} cannot be read from the tick process (no shared-memory source)")
        names = [s.name for s in streams]
        if len(set(names)) != len(names):
            raise ValueError(f"stream names must be distinct, got {names}")
        self.streams = list(streams)
        self._sources = sources
        self.fps = float(fps)
        self.period_ns = round(NS / self.fps)
        self.on_tick = on_tick
        self.late_after_ns = int(late_after_s * NS)
        self._fault_after_ns = fault_after_ns(streams, fault_after_s)
        self.spin_ns = int(spin_s * NS)
        self.realtime_priority = int(realtime_priority)
        self.capacity = max(8, int(ring_s * self.fps))
        self.priority_applied = False
        self.fault: str | None = None
        self.stop_reason: str | None = None
        self.stats = SyncStats(self.fps, tuple(names), 0, self.late_after_ns)
        self.t0_ns: int | None = None
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._proc: subprocess.Popen | None = None
        self._ring: _Ring | None = None

    # ----- control -----
    def start(self, n_ticks: int | None, t0_ns: int | None = None) -> ProcessSynchronizer:
        """Start the tick process (returns once it ticks) and the consumer thread; n_ticks None runs until stop()."""
        if self._thread is not None:
            raise RuntimeError("this synchronizer already ran; make a new one per episode")
        ring = self._ring = _Ring(self._sources, self.capacity)
        head = ring.head
        assert head is not None  # a ring just opened
        fds = {ring.fd}
        for src in self._sources:
            shared = src["source"].get("board") or src["source"].get("allegro") or {}
            if "fd" in shared:
                fds.add(int(shared["fd"]))
        spec = {
            "streams": self._sources,
            "ring_fd": ring.fd,
            "capacity": self.capacity,
            "period_ns": self.period_ns,
            "spin_ns": self.spin_ns,
            "n_ticks": n_ticks,
            "t0_ns": t0_ns,
            "realtime_priority": self.realtime_priority,
            "parent_pid": os.getpid(),
        }
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", __name__, json.dumps(spec)], stdin=subprocess.DEVNULL, pass_fds=sorted(fds)
            )
            deadline = time.monotonic() + _SPAWN_TIMEOUT_S
            while not head[_READY]:
                if self._proc.poll() is not None:
                    raise RuntimeError(
                        f"the tick process exited at start-up (exit code {self._proc.returncode}): see its log above"
                    )
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the tick process did not start within {_SPAWN_TIMEOUT_S:.0f} s")
                time.sleep(0.002)
        except BaseException:
            self._teardown()
            raise
        self.t0_ns = int(head[_T0])
        self.priority_applied = bool(head[_RT])
        capacity = n_ticks if n_ticks is not None else int(60 * self.fps)
        self.stats = SyncStats(self.fps, tuple(s.name for s in self.streams), capacity, self.late_after_ns)
        self._thread = threading.Thread(target=self._consume, name="tick-consumer", daemon=True)
        self._thread.start()
        return self

    def stop(self, reason: str = "stopped") -> None:
        """End the run before its next tick (frames already ticked are still judged and emitted)."""
        if self.stop_reason is None:
            self.stop_reason = reason
        ring = self._ring
        if ring is not None and ring.head is not None:
            ring.head[_STOP] = 1
        self._stop.set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._done.wait(timeout)

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def running(self) -> bool:
        return self._thread is not None and not self._done.is_set()

    # ----- the consumer -----
    def _consume(self) -> None:
        try:
            self._consume_frames()
        except BaseException as e:  # the consumer must never die silently: end the run with the reason
            self.fault = self.fault or f"tick consumer failed: {type(e).__name__}: {e}"
            self.stop_reason = self.stop_reason or "fault"
        finally:
            self._teardown()
            self._done.set()

    def _consume_frames(self) -> None:
        ring = self._ring
        assert ring is not None and ring.head is not None and self._proc is not None
        head, cap = ring.head, ring.capacity
        judge = TickJudge(self.streams, self.stats, int(self.t0_ns or 0), self._fault_after_ns)
        t0, period = int(self.t0_ns or 0), self.period_ns
        k = 0
        while True:
            written = int(head[_WRITTEN])
            done = int(head[_DONE])
            if k < written:
                if written - k > cap:
                    self._fail(f"the recorder fell {written - k} ticks behind the clock (ring of {cap}): frames lost")
                    return
                i = k % cap
                t = ring.times[i]
                deadline, now = int(t[0]), int(t[1])
                samples: list[Sample | None] = []
                for ts_view, value in zip(ring.stamps[i], ring.values[i], strict=True):
                    ts = int(ts_view[0])
                    samples.append(None if ts == 0 else Sample(value.copy(), ts))
                if int(head[_WRITTEN]) - k >= cap:  # overwritten while it was copied
                    self._fail(f"the recorder fell behind the clock by a whole ring ({cap} ticks): frames lost")
                    return
                tick = judge.judge(k, deadline, now, samples)
                if tick is None:
                    self.fault = judge.fault
                    self.stop_reason = self.stop_reason or "fault"
                    head[_STOP] = 1
                    return
                if self.on_tick is not None:
                    self.on_tick(tick)
                k += 1
                continue
            if done:
                if done == DONE_ERROR:
                    self._fail("the tick process failed: see its log above")
                elif done == DONE_ORPHANED:
                    self._fail("the tick process lost the recorder")
                return
            if self._proc.poll() is not None and not int(head[_DONE]):
                self._fail(f"the tick process exited unexpectedly (exit code {self._proc.returncode})")
                return
            # Not a real-time wait (frames wait in the ring): sleep to just after the next deadline, then poll.
            ahead = t0 + k * period + _POLL_NS - time.monotonic_ns()
            time.sleep(max(ahead, _POLL_NS) / NS)

    def _fail(self, reason: str) -> None:
        self.fault = reason
        self.stop_reason = self.stop_reason or "fault"
        ring = self._ring
        if ring is not None and ring.head is not None:
            ring.head[_STOP] = 1

    def _teardown(self) -> None:
        ring, self._ring = self._ring, None
        if ring is not None and ring.head is not None:
            ring.head[_STOP] = 1
        proc = self._proc
        if proc is not None:
            try:
                proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=2.0)
        if ring is not None:
            ring.close()


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m tasa_data.recorders.tick_process SPEC_JSON (started by ProcessSynchronizer)")
        return 2
    return child_main(json.loads(args[0]))


if __name__ == "__main__":
    sys.exit(main())
