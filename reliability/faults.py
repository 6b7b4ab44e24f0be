"""The fault-injection harness: what real rigs do to a recorder, done on purpose to a simulated (or fake) rig.

`RigFaults(rig)` reaches the wire-level fakes behind a connected `tasa_data.recorders.rig.Rig` (the
simulated world's, or the fake backend's) and injects, now or after a delay, one of `FAULTS`:

- xela_stall: the XELA server sends nothing for a while (connection open);
- xela_kill: the XELA server goes away and comes back on the same port (the client reconnects);
- leader_drop / leader_corrupt: a fraction of the Dynamixel replies is lost / has a bad CRC;
- leader_unplug: the U2D2 is pulled out (every serial call fails from then on);
- allegro_stop: the hand stops streaming positions (the driver's watchdog must turn torque off);
- can_errors: a burst of CAN error frames on the bus;
- disk_full: the dataset's filesystem fills up (`DiskFiller`, on a size-limited tmpfs when one can be
  mounted here, otherwise a `write_episode` wrapper raising ENOSPC, which the report then says).

SIGKILL/SIGTERM of the recorder are in crash_trials.py (a subprocess). `HandSafetyMonitor` checks, from the
frames the simulated hand received, that every PWM stays within the driver's caps and that torque is off
within the watchdog time after a stream stop. Every injection is a `FaultEvent` with its time and kind.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import subprocess
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FAULTS: tuple[str, ...] = (
    "xela_stall",
    "xela_kill",
    "leader_drop",
    "leader_corrupt",
    "leader_unplug",
    "allegro_stop",
    "can_errors",
    "disk_full",
)
# Faults after which the rig cannot go on (the device is gone or the driver latched its fault): the user
# replugs / restarts, so the harness rebuilds the rig.
FATAL: tuple[str, ...] = ("leader_unplug", "allegro_stop")


@dataclass
class FaultEvent:
    """One injected fault: kind, monotonic start and end (ns), parameters."""

    kind: str
    start_ns: int
    end_ns: int | None = None
    params: dict[str, Any] = field(default_factory=dict)


class RigFaults:
    """Fault knobs of one connected rig; restores timed faults on the `fault-restore` thread."""

    def __init__(self, rig: Any) -> None:
        self.rig = rig
        sim = rig.sim
        if sim is not None:
            self.chain, self.allegro, self.xela = sim.chain, sim.allegro, sim.xela
        else:
            f = rig.fakes
            self.chain, self.allegro, self.xela = f.get("leader"), f.get("allegro"), f.get("xela")
        if self.chain is None or self.allegro is None or self.xela is None:
            raise ValueError("fault injection needs the sim or fake backend for every device")
        self.events: list[FaultEvent] = []
        self._timers: list[threading.Timer] = []
        self.restore_errors: list[str] = []  # restores that failed (see _later)
        self._lock = threading.Lock()
        self.disk: DiskFiller | None = None

    def _later(self, seconds: float, fn) -> None:
        def run() -> None:
            # A restore that fails (the rig went away as it came due) is recorded, not raised in a timer thread.
            try:
                fn()
            except Exception as e:  # any failure of the rig's own call
                self.restore_errors.append(f"{type(e).__name__}: {e}")

        t = threading.Timer(seconds, run)
        t.name = "fault-restore"
        t.daemon = True
        with self._lock:
            self._timers.append(t)
        t.start()

    def inject(self, kind: str, duration_s: float = 1.0, rate: float = 0.3, count: int = 20) -> FaultEvent:
        """Inject `kind` now; timed faults end after `duration_s` (set on the returned event)."""
        if kind not in FAULTS:
            raise ValueError(f"unknown fault {kind!r}; choose from {FAULTS}")
        ev = FaultEvent(kind, time.monotonic_ns(), params={"duration_s": duration_s})
        self.events.append(ev)

        def done() -> None:
            ev.end_ns = time.monotonic_ns()

        if kind == "xela_stall":
            self.xela.stall(duration_s)
            self._later(duration_s, done)
        elif kind == "xela_kill":
            port = int(self.xela.url.rsplit(":", 1)[1])
            self.xela.stop()

            def back() -> None:
                self.xela.port = port  # same address: the client's reconnect finds it
                with contextlib.suppress(OSError):
                    self.xela.start()
                done()

            self._later(duration_s, back)
        elif kind in ("leader_drop", "leader_corrupt"):
            attr = "drop_rate" if kind == "leader_drop" else "corrupt_rate"
            setattr(self.chain, attr, rate)
            ev.params["rate"] = rate

            def restore() -> None:
                setattr(self.chain, attr, 0.0)
                done()

            self._later(duration_s, restore)
        elif kind == "leader_unplug":
            self.chain.disconnect()
            done()
        elif kind == "allegro_stop":
            self.allegro.stop_streaming()

            def resume() -> None:
                self.allegro.resume_streaming()
                done()

            self._later(duration_s, resume)
        elif kind == "can_errors":
            for _ in range(count):
                self.allegro.send_error_frame()
            ev.params["count"] = count
            done()
        elif kind == "disk_full":
            if self.disk is None:
                raise ValueError("disk_full needs a DiskFiller: RigFaults.disk = DiskFiller(...)")
            self.disk.fill()

            def free() -> None:
                self.disk.free()
                done()

            self._later(duration_s, free)
        return ev

    def cancel(self) -> None:
        """Stop pending restorations (the rig is going away)."""
        with self._lock:
            for t in self._timers:
                t.cancel()
            self._timers.clear()


class DiskFiller:
    """Fills the filesystem under a dataset root so the next write fails with ENOSPC, and frees it again.

    With `mount_tmpfs(size_mb)` the root lives on its own size-limited tmpfs (needs root and a working
    `mount`); `fill()` writes a filler file until the filesystem is full. Without one, `fill()` makes the
    dataset writer's `write_episode` raise OSError(ENOSPC) instead (`simulated` is then True).
    """

    def __init__(self, folder: Path, mount_point: Path | None = None) -> None:
        self.folder = Path(folder)
        self.mount_point = mount_point
        self.simulated = mount_point is None
        self._filler = (mount_point or self.folder) / ".tasa-disk-filler"
        self._writer: Any = None
        self._orig = None
        self.full = False

    @staticmethod
    def mount_tmpfs(size_mb: int = 64) -> Path | None:
        """A fresh tmpfs of `size_mb` MiB, or None when mounting is not possible here."""
        point = Path(tempfile.mkdtemp(prefix="tasa-smallfs-"))
        try:
            subprocess.run(
                ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(point)],
                check=True,
                capture_output=True,
                timeout=20,
            )
        except (OSError, subprocess.SubprocessError):
            point.rmdir()
            return None
        return point

    @staticmethod
    def unmount(point: Path) -> None:
        subprocess.run(["umount", str(point)], capture_output=True, timeout=20)
        with contextlib.suppress(OSError):
            point.rmdir()

    def attach_writer(self, writer: Any) -> None:
        """The DatasetWriter to fail when no real small filesystem is available."""
        self._writer = writer

    def fill(self) -> None:
        self.full = True
        if not self.simulated:
            fd = os.open(self._filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
            try:
                for size in (1 << 20, 4096, 1):  # big chunks, then the last partial pages
                    chunk = b"\0" * size
                    with contextlib.suppress(OSError):
                        while True:
                            os.write(fd, chunk)
            finally:
                os.close(fd)
            return
        w = self._writer
        if w is not None and self._orig is None:
            self._orig = w.write_episode

            def refuse(*a, **k):
                raise OSError(errno.ENOSPC, "No space left on device (simulated)")

            w.write_episode = refuse

    def free(self) -> None:
        self.full = False
        with contextlib.suppress(OSError):
            os.remove(self._filler)
        if self._orig is not None and self._writer is not None:
            self._writer.write_episode = self._orig
            self._orig = None


class HandSafetyMonitor:
    """Reads what the simulated hand received, on the `hand-safety` thread: PWM caps and torque-off times."""

    def __init__(self, allegro: Any, caps: np.ndarray, watchdog_s: float, poll_s: float = 0.2) -> None:
        from tasa_data.drivers.allegro import protocol as proto

        self.allegro = allegro
        self.caps = np.asarray(caps, dtype=np.int64)
        self.watchdog_s = watchdog_s
        self.poll_s = poll_s
        self._proto = proto
        self.torque_frames = 0
        self.pwm_violations: list[str] = []
        self.max_abs_pwm = 0
        self._off_times_ns: list[int] = []
        self._zero_times_ns: list[int] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hand-safety", daemon=True)

    def start(self) -> HandSafetyMonitor:
        self.allegro.clear_received()
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self._drain()

    def _drain(self) -> None:
        proto = self._proto
        # Copied and emptied under the hand's lock: a SYSTEM_OFF landing between a copy and a separate clear was
        # lost (seen under load, where the GIL changed hands between the two).
        frames = self.allegro.take_received()
        jpf = proto.JOINTS_PER_FINGER
        for fr in frames:
            if proto.SET_TORQUE <= fr.msg_id < proto.SET_TORQUE + proto.N_FINGERS and len(fr.data) == proto.FINGER_DLC:
                finger = fr.msg_id - proto.SET_TORQUE
                pwm = np.asarray(proto.decode_torques(fr.data), dtype=np.int64)
                self.torque_frames += 1
                caps = self.caps[finger * jpf : (finger + 1) * jpf]
                self.max_abs_pwm = max(self.max_abs_pwm, int(np.abs(pwm).max()))
                if np.any(np.abs(pwm) > caps) and len(self.pwm_violations) < 20:
                    self.pwm_violations.append(f"finger {finger} PWM {pwm.tolist()} beyond caps {caps.tolist()}")
                if not pwm.any():
                    self._zero_times_ns.append(fr.timestamp_ns)
            elif fr.msg_id == proto.SYSTEM_OFF:
                self._off_times_ns.append(fr.timestamp_ns)

    def _run(self) -> None:
        while not self._stop.wait(self.poll_s):
            self._drain()

    def torque_off_after(self, t_ns: int, within_s: float) -> float | None:
        """Seconds from `t_ns` to the first SYSTEM_OFF received after it (None if none within `within_s`)."""
        self._drain()
        later = [t for t in self._off_times_ns if t >= t_ns]
        if not later:
            return None
        dt = (min(later) - t_ns) / 1e9
        return dt if dt <= within_s else None


def wait_for(predicate, timeout_s: float, poll_s: float = 0.02) -> bool:
    """Poll `predicate` until it is true or `timeout_s` passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return bool(predicate())


def remove_tree(path: Path) -> None:
    shutil.rmtree(path, ignore_errors=True)
