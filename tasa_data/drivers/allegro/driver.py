"""The Allegro Hand V4 follower driver: CAN start-up and shut-down, the host-side PD loop at 333 Hz, and safety.

The V4 hand is torque-controlled: it streams its 16 joint positions (4 frames, one per finger) every
`period_ms`, and the PC closes the position loop. The `allegro-pd` thread runs one control cycle per complete
set of 4 finger frames: decode, vendor filter, PD on the rate-limited target, clip each joint to its PWM cap,
send the 4 SET_TORQUE frames. Safety is part of the loop: a watchdog zeroes torque and turns the servos off
when position frames stop, stale targets are held, target steps are rate-limited, every PWM is capped.

The transport seam is any `can.BusABC` (a python-can virtual bus in tests, socketcan or PCAN at the rig).
The hot path uses plain Python floats and preallocated lists: on 16 values that is faster than numpy.
"""

from __future__ import annotations

import atexit
import logging
import math
import os
import sys
import threading
import time
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field

import can
import numpy as np

from tasa_data.drivers.allegro import protocol as proto
from tasa_data.drivers.allegro.protocol import (
    AllegroError,
    AllegroFrameError,
    HandInfo,
    UnsupportedHardwareError,
)
from tasa_data.drivers.errors import DeviceNotFoundError, DriverConfigError, StreamStaleError
from tasa_data.hand import DEFAULT_PROFILE, JOINTS_PER_FINGER, HandProfile

__all__ = [
    "AllegroBusError",
    "AllegroConfig",
    "AllegroConfigError",
    "AllegroConnectError",
    "AllegroError",
    "AllegroFrameError",
    "AllegroHand",
    "AllegroState",
    "AllegroTargetError",
    "AllegroWatchdogError",
    "UnsupportedHardwareError",
    "send_off",
]

log = logging.getLogger(__name__)

PD_ISOLATION = ("auto", "process", "thread")
# Interfaces whose buses only exist inside one process: a PD loop in another process could not reach them.
IN_PROCESS_INTERFACES = frozenset({"virtual"})

# Latency and rate figures are kept over this many recent cycles (about 12 s at 333 Hz).
_RING = 4096
_RATE_WINDOW = 333


class AllegroConfigError(AllegroError, DriverConfigError):
    """An AllegroConfig value is wrong (raised before the bus is touched)."""


class AllegroConnectError(AllegroError, DeviceNotFoundError):
    """The hand did not answer on the CAN bus during start-up."""


class AllegroWatchdogError(AllegroError, StreamStaleError):
    """Position frames stopped for longer than watchdog_s: torque was zeroed and the servos turned off."""


class AllegroBusError(AllegroError):
    """The CAN interface failed while the control loop was running (send or receive raised)."""


class AllegroTargetError(AllegroError, ValueError):
    """set_targets got the wrong number of values or a non-finite value."""


@dataclass
class AllegroConfig:
    """How to reach the hand, the PD gains and filter, and the safety limits (safe defaults)."""

    # python-can interface: "socketcan" (channel can0), "pcan" (channel PCAN_USBBUS1) or "virtual" (tests, sim).
    interface: str = "socketcan"
    # CAN channel name; for socketcan the bitrate is set with `ip link`, not here.
    channel: str = "can0"
    # Bus bitrate (bit/s); passed to interfaces that set it (pcan). The V4 hand runs at 1 Mbit/s.
    bitrate: int = 1_000_000
    # Further keyword arguments for can.Bus (interface specific, e.g. {"peer": ...} for the simulated link).
    bus_kwargs: dict[str, str] = field(default_factory=dict)
    # Where the PD loop runs: "process" (its own process, so no thread of the recorder can hold the GIL it
    # needs), "thread" (a thread of this process), or "auto": a process unless the bus object is passed in or
    # the interface only exists inside this process ("virtual"). See tasa_data.drivers.allegro.process.
    pd_isolation: str = "auto"
    # Allegro device id (0..3), the low two bits of every wire id; 0 unless the hand was reconfigured.
    device_id: int = 0
    # Expected hand side; None takes the hand profile's. A HAND_INFO that disagrees only warns.
    handedness: str | None = None
    # Proportional gain, PWM counts per rad: one value for all joints or one per joint (bus order).
    kp: float | list[float] = 600.0
    # Derivative gain, PWM counts per rad/s: one value or one per joint.
    kd: float | list[float] = 15.0
    # (a, b, c) of the vendor filter x_f = a x_f + b x_prev + c x, used on positions and velocities.
    # The vendor's (0.6, 0.198, 0.198) has a DC gain of 0.99 (a 1 percent position bias); (0.6, 0.2, 0.2) has none.
    filter_coeffs: tuple[float, float, float] = (0.6, 0.2, 0.2)
    # Per-joint PWM caps; None uses the hand profile's. May only lower them (one value or one per joint).
    pwm_caps: float | list[float] | None = None
    # Position stream period the hand is asked for (ms); 3 ms is the hand's 333 Hz.
    period_ms: int = 3
    # Torque off (zero PWM, then SYSTEM_OFF) when no complete set of position frames came for this long (s).
    watchdog_s: float = 0.015
    # No set_targets for this long (s): hold the target in force instead of moving on towards an old goal.
    stale_target_s: float = 0.5
    # Largest change of any joint's target per control cycle (rad); 0.02 rad per 3 ms is 6.7 rad/s.
    max_step_rad: float = 0.02
    # Pose (degrees, 16, bus order) for joints not given by a subset target; None: the profile's hold pose.
    hold_pose_deg: list[float] | None = None
    # How long start-up waits for each reply and for the first position frames (s).
    connect_timeout_s: float = 1.0
    # Process-wide GIL switch interval set while connected (s); None leaves Python's 5 ms. Every CAN send and
    # receive releases the GIL, and getting it back from a CPU-bound thread waits up to this long, several
    # times per cycle: 0.1 ms keeps p99 latency under 1 ms with a busy recorder (benchmarks/bench_allegro.py).
    gil_switch_interval_s: float | None = 0.0001
    # SCHED_FIFO priority for the `allegro-pd` thread (Linux; needs root, CAP_SYS_NICE or an rtprio limit in
    # /etc/security/limits.conf). It then runs the moment its frames arrive instead of queueing behind other
    # processes for the CPU. 0 keeps the normal scheduler; when not permitted the loop runs without it (logged).
    realtime_priority: int = 50

    def resolved_handedness(self, profile: HandProfile) -> str:
        return profile.handedness if self.handedness is None else self.handedness


@dataclass(frozen=True)
class AllegroState:
    """One control cycle's view of the hand: 16-vectors in bus order, monotonic ns of the 4th frame's arrival."""

    q: np.ndarray  # measured joint positions (rad), as decoded (unfiltered)
    qdot: np.ndarray  # filtered joint velocities (rad/s)
    pwm: np.ndarray  # PWM commanded in this cycle (counts, after the caps)
    timestamp_ns: int
    cycle: int


@dataclass
class _Counters:
    """Loop counters: written by the loop thread only, read by health() (ints are safe to read under the GIL)."""

    cycles: int = 0
    malformed_frames: int = 0
    unknown_frames: int = 0
    error_frames: int = 0
    other_frames: int = 0
    incomplete_cycles: int = 0
    dropped_cycles: int = 0
    watchdog_trips: int = 0
    stale_target_events: int = 0
    send_errors: int = 0
    lat_ns: list[int] = field(default_factory=lambda: [0] * _RING)
    rx_delay_ns: list[int] = field(default_factory=lambda: [0] * _RING)
    arrival_ns: list[int] = field(default_factory=lambda: [0] * _RING)
    lat_max_ns: int = 0


def _per_joint(value: float | Sequence[float], name: str, n: int) -> tuple[float, ...]:
    if isinstance(value, int | float):
        values = (float(value),) * n
    else:
        values = tuple(float(v) for v in value)
        if len(values) != n:
            raise AllegroConfigError(f"Allegro {name} has {len(values)} values, expected 1 or {n} (bus order)")
    if any(not math.isfinite(v) or v < 0 for v in values):
        raise AllegroConfigError(f"Allegro {name} must be finite and >= 0, got {values}")
    return values


def send_off(bus: can.BusABC, device_id: int = 0) -> None:
    """The shut-down sequence on its own: stop the position stream (SET_PERIOD 0), then SYSTEM_OFF."""
    bus.send(proto.frame(proto.SET_PERIOD, proto.encode_period(0, 0, 0), device_id))
    bus.send(proto.frame(proto.SYSTEM_OFF, b"", device_id))


class AllegroHand:
    """An Allegro Hand V4 on CAN, position-controlled by the host PD loop on the `allegro-pd` thread."""

    def __init__(self, config: AllegroConfig, bus: can.BusABC | None = None, profile: HandProfile = DEFAULT_PROFILE):
        self.config = config
        self.profile = profile
        self._n = len(profile.all_joint_names)
        self._validate()
        self._where = f"{config.interface} channel {config.channel!r} (device_id {config.device_id})"
        self._bus = bus
        self._own_bus = bus is None
        limits = profile.joint_limits_all
        self._lo = tuple(float(x) for x in limits[:, 0])
        self._hi = tuple(float(x) for x in limits[:, 1])
        if config.hold_pose_deg is None:
            hold = profile.hold_pose_all
        else:
            hold = np.clip(np.deg2rad(np.asarray(config.hold_pose_deg, dtype=np.float64)), limits[:, 0], limits[:, 1])
        self._hold = hold.astype(np.float64)
        self._active = list(profile.active_joint_indices)
        self._gains: tuple[tuple[float, ...], tuple[float, ...]] = (
            _per_joint(config.kp, "kp", self._n),
            _per_joint(config.kd, "kd", self._n),
        )
        self._caps = self._resolve_caps()
        # Shared with the loop by reference swap (never mutated in place): (targets tuple, set time ns).
        self._desired: tuple[tuple[float, ...], int] | None = None
        self._snapshot: tuple | None = None  # (q, qdot, pwm, t_ns, cycle, target) tuples
        self._info: HandInfo | None = None
        self._serial: str | None = None
        self._info_request = False
        self._error: AllegroError | None = None
        self._counters = _Counters()
        self._targets_clipped = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._connected = False
        self._started_ns = 0
        self._atexit_ref: object | None = None
        self._prev_switch_interval: float | None = None
        self.realtime_applied = False  # SCHED_FIFO granted to the PD thread (set when it starts)

    # ----- configuration -----
    def _validate(self) -> None:
        c = self.config
        if not 0 <= c.device_id <= proto.DEVICE_ID_MAX:
            raise AllegroConfigError(f"Allegro device_id {c.device_id} out of range 0..{proto.DEVICE_ID_MAX}")
        side = c.resolved_handedness(self.profile)
        if side not in ("left", "right"):
            raise AllegroConfigError(f"Allegro handedness must be 'left' or 'right', got {side!r}")
        if side != self.profile.handedness:
            raise AllegroConfigError(
                f"Allegro handedness {side!r} disagrees with the hand profile's {self.profile.handedness!r}: "
                "the joint limits come from the profile, so set both to the hand you have"
            )
        a, b, cc = (float(x) for x in c.filter_coeffs)
        if not (0.0 <= a < 1.0 and b >= 0.0 and cc > 0.0 and a + b + cc <= 1.0 + 1e-9):
            raise AllegroConfigError(
                f"Allegro filter_coeffs {tuple(c.filter_coeffs)} must be a in [0, 1), b >= 0, c > 0, a + b + c <= 1"
            )
        for name, v in (("watchdog_s", c.watchdog_s), ("stale_target_s", c.stale_target_s)):
            if not v > 0:
                raise AllegroConfigError(f"Allegro {name} must be > 0 s, got {v}")
        if not c.max_step_rad > 0:
            raise AllegroConfigError(f"Allegro max_step_rad must be > 0 rad per cycle, got {c.max_step_rad}")
        if not 1 <= c.period_ms <= proto.INT16_MAX:
            raise AllegroConfigError(f"Allegro period_ms must be >= 1 ms, got {c.period_ms}")
        if c.watchdog_s * 1000.0 < 2 * c.period_ms:
            raise AllegroConfigError(
                f"Allegro watchdog_s {c.watchdog_s} s is under two position periods ({c.period_ms} ms each)"
            )
        if c.hold_pose_deg is not None and len(c.hold_pose_deg) != self._n:
            raise AllegroConfigError(f"Allegro hold_pose_deg has {len(c.hold_pose_deg)} values, expected {self._n}")
        if not 0 <= c.realtime_priority <= 99:
            raise AllegroConfigError(f"Allegro realtime_priority must be 0..99 (0: normal), got {c.realtime_priority}")
        if c.pd_isolation not in PD_ISOLATION:
            raise AllegroConfigError(f"Allegro pd_isolation must be one of {PD_ISOLATION}, got {c.pd_isolation!r}")
        if c.gil_switch_interval_s is not None and not c.gil_switch_interval_s > 0:
            raise AllegroConfigError(
                f"Allegro gil_switch_interval_s must be > 0 or None, got {c.gil_switch_interval_s}"
            )

    def _resolve_caps(self) -> tuple[float, ...]:
        profile_caps = tuple(float(x) for x in self.profile.pwm_caps_all)
        if self.config.pwm_caps is None:
            return profile_caps
        caps = _per_joint(self.config.pwm_caps, "pwm_caps", self._n)
        over = [i for i, (c, p) in enumerate(zip(caps, profile_caps)) if c > p]
        if over:
            names = ", ".join(f"{self.profile.all_joint_names[i]} {caps[i]:g} > {profile_caps[i]:g}" for i in over)
            raise AllegroConfigError(f"Allegro pwm_caps may only lower the hand profile's caps: {names}")
        return tuple(float(math.floor(c)) for c in caps)

    @property
    def pwm_caps(self) -> np.ndarray:
        """The per-joint PWM caps in force (16, bus order)."""
        return np.asarray(self._caps, dtype=np.float64)

    def set_gains(self, kp: float | Sequence[float] | None = None, kd: float | Sequence[float] | None = None) -> None:
        """Change the PD gains while running (one value or one per joint); takes effect at the next cycle."""
        old_kp, old_kd = self._gains
        new_kp = old_kp if kp is None else _per_joint(kp, "kp", self._n)
        new_kd = old_kd if kd is None else _per_joint(kd, "kd", self._n)
        self._gains = (new_kp, new_kd)

    # ----- lifecycle -----
    @property
    def connected(self) -> bool:
        return self._connected

    def __enter__(self) -> AllegroHand:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    def connect(self) -> None:
        """Start-up: flush, SYSTEM_OFF, RTR HAND_INFO, RTR SERIAL, SET_PERIOD {period,0,0}, SYSTEM_ON, then run PD.

        Returns once the first complete set of position frames was answered with torques. Raises
        UnsupportedHardwareError for a hardware version other than V4, AllegroConnectError when the hand is silent.
        """
        if self._connected:
            return
        c = self.config
        if self._bus is None:
            try:
                self._bus = can.Bus(interface=c.interface, channel=c.channel, bitrate=c.bitrate, **c.bus_kwargs)
            except (can.CanError, OSError, ValueError, ImportError) as e:
                raise AllegroConnectError(
                    f"cannot open CAN {self._where}: {e}: check the adapter is plugged in and the interface is up "
                    "(`ip link set can0 up type can bitrate 1000000` for socketcan)"
                ) from None
            self._own_bus = True
        bus = self._bus
        dev = c.device_id
        self._error = None
        self._counters = _Counters()
        streaming = False
        try:
            self._flush_input()
            bus.send(proto.frame(proto.SYSTEM_OFF, b"", dev))
            info = self._request(proto.HAND_INFO, proto.decode_hand_info, "HAND_INFO")
            proto.check_hw_version(info, self._where)
            serial = self._request(proto.SERIAL, proto.decode_serial, "SERIAL")
            self._info, self._serial = info, serial
            side = c.resolved_handedness(self.profile)
            if info.handedness != side:
                log.warning(
                    "Allegro hand %s on %s reports a %s hand (HAND_INFO hand type %d) but handedness is %r: "
                    "check the hand and the rig config (joint limits follow the configured side)",
                    serial,
                    self._where,
                    info.handedness,
                    info.hand_type,
                    side,
                )
            log.info(
                "Allegro hand %s on %s: hardware V%d (0x%04x), firmware %d, %s hand, %d C, status 0x%02x",
                serial,
                self._where,
                info.hw_version,
                info.hw_raw,
                info.fw_version,
                info.handedness,
                info.temperature_c,
                info.status,
            )
            streaming = True
            bus.send(proto.frame(proto.SET_PERIOD, proto.encode_period(c.period_ms, 0, 0), dev))
            bus.send(proto.frame(proto.SYSTEM_ON, b"", dev))
            if c.gil_switch_interval_s is not None:
                self._prev_switch_interval = sys.getswitchinterval()
                sys.setswitchinterval(min(self._prev_switch_interval, c.gil_switch_interval_s))
            self._stop.clear()
            self._started_ns = time.monotonic_ns()
            self._thread = threading.Thread(target=self._run, name="allegro-pd", daemon=True)
            self._thread.start()
            self._connected = True
            self._register_atexit()
            deadline = time.monotonic() + c.connect_timeout_s
            while self._snapshot is None and self._error is None and time.monotonic() < deadline:
                time.sleep(0.002)
            if self._error is not None:
                raise self._error
            if self._snapshot is None:
                raise AllegroConnectError(
                    f"Allegro hand {serial} on {self._where} sent no complete set of position frames within "
                    f"{c.connect_timeout_s} s after SET_PERIOD {c.period_ms} ms and SYSTEM_ON: check the CAN "
                    "cable and termination and the hand's power"
                )
        except BaseException:
            if self._connected:
                self.disconnect()
            else:
                try:
                    if streaming:
                        send_off(bus, dev)
                finally:
                    self._close_bus()
            raise

    def disconnect(self) -> None:
        """Stop the PD loop, then SET_PERIOD {0,0,0} and SYSTEM_OFF; closes the bus if this driver opened it."""
        if not self._connected:
            return
        self._connected = False
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
            if self._thread.is_alive():
                log.error("Allegro PD thread did not stop within 2 s; sending the shut-down sequence anyway")
        self._thread = None
        try:
            if self._bus is not None:
                send_off(self._bus, self.config.device_id)
        except (can.CanError, OSError) as e:
            log.error("Allegro shut-down on %s failed (%s): the hand may still be on; power it off", self._where, e)
        finally:
            self._close_bus()
            self._unregister_atexit()
            if self._prev_switch_interval is not None:
                sys.setswitchinterval(self._prev_switch_interval)
                self._prev_switch_interval = None
        log.info("Allegro hand on %s: stream stopped, servos off", self._where)

    def _close_bus(self) -> None:
        if self._own_bus and self._bus is not None:
            try:
                self._bus.shutdown()
            finally:
                self._bus = None

    def _register_atexit(self) -> None:
        # A weak reference so the hook never keeps a dropped driver alive; the hook turns a live hand off
        # when the interpreter exits without disconnect (an unhandled exception in the main thread).
        ref = weakref.ref(self)

        def _off() -> None:
            hand = ref()
            if hand is not None:
                hand.disconnect()

        self._atexit_ref = _off
        atexit.register(_off)

    def _unregister_atexit(self) -> None:
        if self._atexit_ref is not None:
            atexit.unregister(self._atexit_ref)
            self._atexit_ref = None

    def _flush_input(self) -> None:
        assert self._bus is not None
        # Bounded: a hand left streaming by an earlier session would otherwise keep this busy forever.
        for _ in range(10_000):
            if self._bus.recv(timeout=0.0) is None:
                return

    def _request(self, msg_id: int, decode, what: str):
        """Send an RTR for `msg_id` and decode the reply, skipping unrelated frames until connect_timeout_s."""
        assert self._bus is not None
        c = self.config
        want = proto.wire_id(msg_id, c.device_id)
        self._bus.send(proto.frame(msg_id, device_id=c.device_id, remote=True))
        deadline = time.monotonic() + c.connect_timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AllegroConnectError(
                    f"no {what} reply from the Allegro hand on {self._where} within {c.connect_timeout_s} s: check "
                    "the hand is powered, the CAN cable and 120 ohm termination, the bitrate (1 Mbit/s) and device_id"
                )
            msg = self._bus.recv(timeout=left)
            if msg is None or msg.is_error_frame or msg.is_remote_frame or msg.arbitration_id != want:
                continue
            try:
                return decode(msg.data)
            except AllegroFrameError as e:
                raise AllegroFrameError(f"Allegro hand on {self._where}: {e}: check the hand firmware") from None

    # ----- targets -----
    def set_targets(self, q: Sequence[float] | np.ndarray) -> None:
        """Joint targets (rad): 16 in bus order, or the profile's n_joints active joints (others held).

        Values outside the joint limits are clipped (counted in health()["targets_clipped"]); the PD loop then
        moves towards them at most max_step_rad per cycle.
        """
        arr = np.asarray(q, dtype=np.float64)
        if arr.shape == (self._n,):
            full = arr
        elif arr.shape == (self.profile.n_joints,):
            full = self._hold.copy()
            full[self._active] = arr
        else:
            raise AllegroTargetError(
                f"Allegro targets have shape {arr.shape}, expected ({self._n},) or ({self.profile.n_joints},) "
                f"for the active joints {self.profile.joint_names}"
            )
        if not np.all(np.isfinite(full)):
            raise AllegroTargetError(f"Allegro targets must be finite, got {arr.tolist()}")
        lo, hi = self.profile.joint_limits_all.T
        clipped = np.clip(full, lo, hi)
        if np.any(clipped != full):
            self._targets_clipped += 1
        self._desired = (tuple(clipped.tolist()), time.monotonic_ns())

    def target(self) -> tuple[np.ndarray, int] | None:
        """The target in force in the PD loop (after rate limiting) and the ns time of the cycle that used it."""
        snap = self._snapshot
        if snap is None:
            return None
        return np.asarray(snap[5], dtype=np.float64), snap[3]

    # ----- readers -----
    def state(self) -> AllegroState | None:
        """The latest control cycle's q, qdot, pwm (16, bus order) and arrival time; None before the first."""
        snap = self._snapshot
        if snap is None:
            return None
        q, qd, pwm, t_ns, cycle, _ = snap
        return AllegroState(
            q=np.asarray(q, dtype=np.float64),
            qdot=np.asarray(qd, dtype=np.float64),
            pwm=np.asarray(pwm, dtype=np.float64),
            timestamp_ns=t_ns,
            cycle=cycle,
        )

    def error(self) -> AllegroError | None:
        """The fatal error the PD loop met (watchdog trip, bus failure), else None."""
        return self._error

    def request_info(self) -> None:
        """Ask the hand for a fresh HAND_INFO (temperature, status); the loop sends the RTR after its next cycle."""
        self._info_request = True

    def info(self) -> dict:
        """Hardware and firmware version, hand type, serial, temperature and status from HAND_INFO."""
        i = self._info
        if i is None:
            return {"serial": self._serial}
        return {
            "hw_version": i.hw_version,
            "hw_raw": f"0x{i.hw_raw:04x}",
            "fw_version": i.fw_version,
            "hand_type": i.handedness,
            "serial": self._serial,
            "temperature_c": i.temperature_c,
            "status": i.status,
            "servo_on": i.servo_on,
            "over_temperature": i.over_temperature,
            "comm_fault": i.comm_fault,
        }

    def health(self) -> dict:
        """Loop figures: cycles, rate, latency (4th position frame in -> 4th torque frame out), error counters."""
        k = self._counters
        n = k.cycles
        now = time.monotonic_ns()
        snap = self._snapshot
        out: dict = {
            "connected": self._connected,
            "pd_isolation": "thread",
            "realtime": self.realtime_applied,
            "cycles": n,
            "rate_hz": 0.0,
            "age_s": None if snap is None else (now - snap[3]) / 1e9,
            "latency_us_p50": None,
            "latency_us_p99": None,
            "latency_us_max": k.lat_max_ns / 1e3 if n else None,
            "rx_delay_us_p50": None,
            "rx_delay_us_p99": None,
            "malformed_frames": k.malformed_frames,
            "unknown_frames": k.unknown_frames,
            "error_frames": k.error_frames,
            "incomplete_cycles": k.incomplete_cycles,
            "dropped_cycles": k.dropped_cycles,
            "watchdog_trips": k.watchdog_trips,
            "stale_target_events": k.stale_target_events,
            "targets_clipped": self._targets_clipped,
            "send_errors": k.send_errors,
            "target_stale": self._desired is None or (now - self._desired[1]) / 1e9 > self.config.stale_target_s,
            "error": None if self._error is None else str(self._error),
        }
        if n:
            m = min(n, _RING)
            lat = sorted(k.lat_ns[:m]) if n <= _RING else sorted(k.lat_ns)
            rx = sorted(k.rx_delay_ns[:m]) if n <= _RING else sorted(k.rx_delay_ns)
            out["latency_us_p50"] = lat[m // 2] / 1e3
            out["latency_us_p99"] = lat[min(m - 1, int(0.99 * m))] / 1e3
            out["rx_delay_us_p50"] = rx[m // 2] / 1e3
            out["rx_delay_us_p99"] = rx[min(m - 1, int(0.99 * m))] / 1e3
            w = min(n, _RATE_WINDOW)
            if w >= 2:
                last = k.arrival_ns[(n - 1) % _RING]
                first = k.arrival_ns[(n - w) % _RING]
                if last > first:
                    out["rate_hz"] = (w - 1) * 1e9 / (last - first)
        return out

    # ----- the control loop (thread `allegro-pd`) -----
    def _fail(self, err: AllegroError) -> None:
        """Keep the error for error(), then zero torque and SYSTEM_OFF; the loop ends after this.

        The error is kept first, so whoever sees the hand go off also finds the reason in error().
        """
        self._error = err
        bus = self._bus
        dev = self.config.device_id
        zero = proto.encode_torques((0,) * JOINTS_PER_FINGER)
        try:
            if bus is not None:
                for msg_id in proto.SET_TORQUE_IDS:
                    bus.send(proto.frame(msg_id, zero, dev))
                bus.send(proto.frame(proto.SYSTEM_OFF, b"", dev))
        except (can.CanError, OSError):
            pass  # the error kept above already says the link is gone

    def _apply_priority(self) -> None:
        prio = self.config.realtime_priority
        self.realtime_applied = False
        if prio <= 0 or not hasattr(os, "sched_setscheduler"):
            return
        try:  # pid 0 is the calling thread on Linux
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            self.realtime_applied = True
        except OSError as e:
            log.info(
                "Allegro PD loop runs without SCHED_FIFO priority %d (%s): grant CAP_SYS_NICE or an rtprio limit "
                "for tighter latency under load",
                prio,
                e.strerror or e,
            )

    def _run(self) -> None:
        self._apply_priority()
        # One flat loop on purpose: helper calls cost more than the arithmetic on the hot path.
        c = self.config
        k = self._counters
        bus = self._bus
        assert bus is not None
        recv, send = bus.recv, bus.send
        n = self._n
        jpf = JOINTS_PER_FINGER
        nf = n // jpf
        dev = c.device_id
        pose_finger = {proto.wire_id(proto.FINGER_POSE + f, dev): f for f in range(nf)}
        known_other = {
            proto.wire_id(i, dev) for i in (proto.IMU, proto.HAND_INFO, proto.SERIAL, *proto.TEMPERATURE_IDS)
        }
        hand_info_id = proto.wire_id(proto.HAND_INFO, dev)
        finger_dlc = proto.FINGER_DLC
        unpack = proto.FINGER_STRUCT.unpack
        pack_into = proto.FINGER_STRUCT.pack_into
        out_msgs = [proto.frame(i, bytes(finger_dlc), dev) for i in proto.SET_TORQUE_IDS]
        scale = proto.RAD_PER_COUNT
        fa, fb, fc = (float(x) for x in c.filter_coeffs)
        dt = c.period_ms / 1000.0
        inv_dt = 1.0 / dt
        lo, hi = self._lo, self._hi
        caps = tuple(int(x) for x in self._caps)
        neg_caps = tuple(-x for x in caps)
        step = float(c.max_step_rad)
        wd_ns = int(c.watchdog_s * 1e9)
        wd_s = c.watchdog_s
        stale_ns = int(c.stale_target_s * 1e9)
        period_s = dt
        full = (1 << nf) - 1
        ring = _RING
        lat_ring, rx_ring, arr_ring = k.lat_ns, k.rx_delay_ns, k.arrival_ns
        mono = time.monotonic_ns
        wall = time.time
        rng = range(n)

        raw = [0.0] * n
        q_prev = [0.0] * n
        qf = [0.0] * n
        v_prev = [0.0] * n
        vf = [0.0] * n
        tgt = [0.0] * n
        pwm = [0] * n
        mask = 0
        started = False
        last_desired = None
        goal: Sequence[float] = tgt
        stale = False
        last_cycle_ns = mono()
        last_cycle_bus_ts = 0.0
        poll_s = min(wd_s, 0.05)

        try:
            while not self._stop.is_set():
                msg = recv(poll_s)
                t_arr = mono()
                if msg is None:
                    if started and t_arr - last_cycle_ns > wd_ns:
                        k.watchdog_trips += 1
                        self._fail(
                            AllegroWatchdogError(
                                f"Allegro hand on {self._where} sent no complete set of position frames for "
                                f"{(t_arr - last_cycle_ns) / 1e6:.1f} ms (watchdog {wd_s * 1e3:.0f} ms): torque zeroed "
                                "and servos turned off; check the CAN cable, the adapter and the hand's power"
                            )
                        )
                        return
                    continue
                if msg.is_error_frame:
                    k.error_frames += 1
                    continue
                aid = msg.arbitration_id
                f = pose_finger.get(aid)
                if f is None:
                    if aid in known_other:
                        k.other_frames += 1
                        if aid == hand_info_id and not msg.is_remote_frame and len(msg.data) == proto.HAND_INFO_DLC:
                            self._info = proto.decode_hand_info(msg.data)
                    else:
                        k.unknown_frames += 1
                    continue
                data = msg.data
                if msg.is_remote_frame or msg.is_extended_id or len(data) != finger_dlc:
                    k.malformed_frames += 1
                    continue
                # A missing frame shows as a finger arriving twice before the set completes: start a new set.
                bit = 1 << f
                if mask & bit:
                    k.incomplete_cycles += 1
                    mask = 0
                mask |= bit
                base = f * jpf
                for j, cnt in enumerate(unpack(data)):
                    raw[base + j] = cnt * scale
                bus_ts = msg.timestamp
                if mask != full:
                    # Frames flowing but no set completing (a finger always missing) also trips the watchdog,
                    # judged on the bus's timestamps so a host stall with frames queued never trips it.
                    if started and last_cycle_bus_ts and bus_ts - last_cycle_bus_ts > wd_s:
                        k.watchdog_trips += 1
                        self._fail(
                            AllegroWatchdogError(
                                f"Allegro hand on {self._where} sent position frames but no complete set for "
                                f"{(bus_ts - last_cycle_bus_ts) * 1e3:.1f} ms (watchdog {wd_s * 1e3:.0f} ms): "
                                "torque zeroed and servos turned off; check for a finger board fault"
                            )
                        )
                        return
                    continue
                mask = 0

                # ---- one control cycle ----
                if not started:
                    started = True
                    for i in rng:
                        x = raw[i]
                        q_prev[i] = x
                        qf[i] = x
                        # Start from where the hand is, never from a stale or default target.
                        tgt[i] = lo[i] if x < lo[i] else hi[i] if x > hi[i] else x
                    goal = tuple(tgt)
                desired = self._desired
                if desired is not last_desired and desired is not None:
                    last_desired = desired
                    goal = desired[0]
                    if stale:
                        stale = False
                if desired is not None and not stale and t_arr - desired[1] > stale_ns:
                    stale = True
                    k.stale_target_events += 1
                    goal = tuple(tgt)  # hold the target in force
                kp, kd = self._gains
                for i in rng:
                    x = raw[i]
                    f_new = fa * qf[i] + fb * q_prev[i] + fc * x
                    v = (f_new - qf[i]) * inv_dt
                    vf[i] = fa * vf[i] + fb * v_prev[i] + fc * v
                    v_prev[i] = v
                    qf[i] = f_new
                    q_prev[i] = x
                    t = tgt[i]
                    d = goal[i] - t
                    t += step if d > step else -step if d < -step else d
                    tgt[i] = t
                    u = kp[i] * (t - f_new) - kd[i] * vf[i]
                    if u != u:  # NaN (never expected): no torque rather than a random one
                        u = 0.0
                    cap = caps[i]
                    pwm[i] = cap if u > cap else neg_caps[i] if u < neg_caps[i] else round(u)
                for f in range(nf):
                    b = f * jpf
                    m = out_msgs[f]
                    pack_into(m.data, 0, *pwm[b : b + jpf])
                    send(m)
                t_done = mono()

                # ---- bookkeeping, after the torques are out ----
                idx = k.cycles % ring
                lat = t_done - t_arr
                lat_ring[idx] = lat
                if lat > k.lat_max_ns:
                    k.lat_max_ns = lat
                rx_ring[idx] = int((wall() - bus_ts) * 1e9) if bus_ts else 0
                arr_ring[idx] = t_arr
                if last_cycle_bus_ts and bus_ts:
                    gap = bus_ts - last_cycle_bus_ts
                    if gap > 1.5 * period_s:
                        k.dropped_cycles += round(gap / period_s) - 1
                last_cycle_bus_ts = bus_ts
                last_cycle_ns = t_arr
                k.cycles += 1
                self._snapshot = (tuple(raw), tuple(vf), tuple(pwm), t_arr, k.cycles, tuple(tgt))
                if self._info_request:
                    self._info_request = False
                    send(proto.frame(proto.HAND_INFO, device_id=dev, remote=True))
        except (can.CanError, OSError) as e:
            k.send_errors += 1
            self._fail(AllegroBusError(f"CAN {self._where} failed in the PD loop: {e}: check the adapter and cable"))
        except Exception as e:  # a bug must still leave the hand off, and say so through error()
            self._fail(AllegroError(f"Allegro PD loop on {self._where} stopped: {type(e).__name__}: {e}"))
