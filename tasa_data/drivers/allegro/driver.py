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
import os
import sys
import threading
import time
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import can
import numpy as np
import numpy.typing as npt

from tasa_data.drivers.allegro import protocol as proto
from tasa_data.drivers.allegro.config import (
    IN_PROCESS_INTERFACES,
    PD_ISOLATION,
    AllegroBusError,
    AllegroConfig,
    AllegroConfigError,
    AllegroConnectError,
    AllegroTargetError,
    AllegroWatchdogError,
    per_joint,
    resolve_hold_pose,
    resolve_pwm_caps,
)
from tasa_data.drivers.allegro.protocol import (
    AllegroError,
    AllegroFrameError,
    HandInfo,
    UnsupportedHardwareError,
)
from tasa_data.hand import DEFAULT_PROFILE, JOINTS_PER_FINGER, HandProfile

__all__ = [
    "INFO_KEYS",
    "IN_PROCESS_INTERFACES",
    "PD_ISOLATION",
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
    "describe_bus",
    "send_off",
]

log = logging.getLogger(__name__)

# What info() reports (HAND_INFO and SERIAL), every key present before the hand has answered.
INFO_KEYS: tuple[str, ...] = (
    "hw_version",
    "hw_raw",
    "fw_version",
    "hand_type",
    "serial",
    "temperature_c",
    "status",
    "servo_on",
    "over_temperature",
    "comm_fault",
)
# Latency and rate figures are kept over this many recent cycles (about 12 s at 333 Hz).
_RING = 4096
_RATE_WINDOW = 333

_T = TypeVar("_T")
# One control cycle as the loop publishes it: (q, qdot, pwm, arrival ns, cycle, target in force); tuples from
# the loop, arrays when read back from the PD process's shared block.
Snapshot = tuple[npt.ArrayLike, npt.ArrayLike, npt.ArrayLike, int, int, npt.ArrayLike]
# The caller's latest target as the loop reads it: (16 targets, set time ns).
Desired = tuple[tuple[float, ...], int]


@dataclass(frozen=True)
class AllegroState:
    """One control cycle's view of the hand: 16-vectors in bus order, monotonic ns of the 4th frame's arrival."""

    q: npt.NDArray[np.float64]  # measured joint positions (rad), as decoded (unfiltered)
    qdot: npt.NDArray[np.float64]  # filtered joint velocities (rad/s)
    pwm: npt.NDArray[np.float64]  # PWM commanded in this cycle (counts, after the caps)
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


def send_off(bus: can.BusABC, device_id: int = 0) -> None:
    """The shut-down sequence on its own: stop the position stream (SET_PERIOD 0), then SYSTEM_OFF."""
    bus.send(proto.frame(proto.SET_PERIOD, proto.encode_period(0, 0, 0), device_id))
    bus.send(proto.frame(proto.SYSTEM_OFF, b"", device_id))


def describe_bus(config: AllegroConfig, bus: can.BusABC | None = None) -> str:
    """The bus as error messages name it: the injected bus object's class and channel, else the config's."""
    if bus is None:
        return f"{config.interface} channel {config.channel!r} (device_id {config.device_id})"
    info = str(getattr(bus, "channel_info", "") or "")
    detail = "" if info in ("", "unknown") else f" {info!r}"
    return f"injected {type(bus).__name__}{detail} (device_id {config.device_id})"


class AllegroHand:
    """An Allegro Hand V4 on CAN, position-controlled by the host PD loop on the `allegro-pd` thread."""

    def __init__(
        self, config: AllegroConfig, bus: can.BusABC | None = None, profile: HandProfile = DEFAULT_PROFILE
    ) -> None:
        self.config = config
        self.profile = profile
        self._n = len(profile.all_joint_names)
        config.validate(profile)
        # Error messages name the bus in use: an injected one by its class and channel, never the config's.
        self._where = describe_bus(config, bus)
        self._bus = bus
        self._own_bus = bus is None
        limits = profile.joint_limits_all
        self._lo = tuple(float(x) for x in limits[:, 0])
        self._hi = tuple(float(x) for x in limits[:, 1])
        self._hold = resolve_hold_pose(config, profile)
        self._active = list(profile.active_joint_indices)
        self._gains: tuple[tuple[float, ...], tuple[float, ...]] = (
            per_joint(config.kp, "kp", self._n),
            per_joint(config.kd, "kd", self._n),
        )
        self._caps = resolve_pwm_caps(config, profile)
        # Shared with the loop by reference swap (never mutated in place): (targets tuple, set time ns).
        self._desired: Desired | None = None
        self._snapshot: Snapshot | None = None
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
        self._atexit_ref: Callable[[], None] | None = None
        self._prev_switch_interval: float | None = None
        self.realtime_applied = False  # SCHED_FIFO granted to the PD thread (set when it starts)

    # ----- configuration -----
    @property
    def pwm_caps(self) -> npt.NDArray[np.float64]:
        """The per-joint PWM caps in force (16, bus order)."""
        return np.asarray(self._caps, dtype=np.float64)

    def set_gains(self, kp: float | Sequence[float] | None = None, kd: float | Sequence[float] | None = None) -> None:
        """Change the PD gains while running (one value or one per joint); takes effect at the next cycle."""
        old_kp, old_kd = self._gains
        new_kp = old_kp if kp is None else per_joint(kp, "kp", self._n)
        new_kd = old_kd if kd is None else per_joint(kd, "kd", self._n)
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
            kwargs: dict[str, Any] = {"bitrate": c.bitrate, **c.bus_kwargs}
            try:
                self._bus = can.Bus(interface=c.interface, channel=c.channel, **kwargs)
            except (can.CanError, OSError, ValueError, ImportError) as e:
                hint = (
                    f" (`sudo ip link set {c.channel} up type can bitrate {c.bitrate}`)"
                    if c.interface == "socketcan"
                    else ""
                )
                raise AllegroConnectError(
                    f"cannot open CAN {self._where}: {e}: check the adapter is plugged in and the interface is up{hint}"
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
            info = self._query(proto.HAND_INFO, proto.decode_hand_info, "HAND_INFO")
            proto.check_hw_version(info, self._where)
            serial = self._query(proto.SERIAL, proto.decode_serial, "SERIAL")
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

    def _query(self, msg_id: int, decode: Callable[[bytes | bytearray], _T], what: str) -> _T:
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
    def set_targets(self, q: npt.ArrayLike) -> None:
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

    def target(self) -> tuple[npt.NDArray[np.float64], int] | None:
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

    def info(self) -> dict[str, Any]:
        """Hardware and firmware version, hand type, serial, temperature and status from HAND_INFO.

        Every key is there from the start: None until the hand has answered HAND_INFO (and SERIAL).
        """
        i = self._info
        if i is None:
            return {**dict.fromkeys(INFO_KEYS), "serial": self._serial}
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

    def health(self) -> dict[str, Any]:
        """Loop figures: cycles, rate, latency (4th position frame in -> 4th torque frame out), error counters."""
        k = self._counters
        n = k.cycles
        now = time.monotonic_ns()
        snap = self._snapshot
        out: dict[str, Any] = {
            "connected": self._connected,
            "pd_isolation": "thread",
            "pd_pid": None,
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
            "other_frames": k.other_frames,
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
        send_burst = getattr(bus, "send_burst", None)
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
        watchdog_hint = (
            "the simulated hand fell behind: its process or thread did not run for that long, so the host is too "
            "busy for the simulated devices (not a cable); give them CPU or widen --devices.allegro.config.watchdog_s"
            if self.config.simulated
            else "check the CAN cable, the adapter and the hand's power"
        )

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
                                f"and servos turned off; {watchdog_hint}"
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
                    pack_into(out_msgs[f].data, 0, *pwm[b : b + jpf])
                if send_burst is not None:  # the simulated hand's CAN link: the four frames in one packet
                    send_burst(out_msgs)
                else:
                    for m in out_msgs:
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
