"""A simulated Allegro Hand V4 on a python-can bus: it speaks the V4 protocol and integrates joint dynamics.

The `allegro-sim` thread answers RTR HAND_INFO, SERIAL and FINGER_POSE, streams the 4 FINGER_POSE frames every
`period_ms` on its own clock while the position period is non-zero and the servos are on (SET_PERIOD, SYSTEM_ON)
(sets it was late for are sent when it catches up, as a real hand's frames wait in the adapter's queue), and moves
its 16 joints from the PWM it receives:

    torque_i = pwm_i / 1200 * max_torque_nm + external_i(q, qdot)        [N m]
    inertia * qddot_i = torque_i - damping * qdot_i                       (no gravity, no friction)

with the joint limits of its handedness as hard stops (the joint stops dead at a limit), unless an outside
integrator takes over (`set_dynamics`: the simulated world moves the joints under the motor torque). SYSTEM_OFF
zeroes the motor torque. Defaults (0.7 N m at PWM 1200, 2e-4 kg m^2, 0.01 N m s/rad) make the vendor's gains
(kp 600, kd 15) settle in about 0.2 s. It streams at 3 ms in real time on a lightly loaded host; its own
`stream_stats()` says how many periods it was late.

Everything it receives is logged (thread-safe) for byte-level assertions, and faults can be injected:
`stop_streaming()` / `resume_streaming()`, `drop_rate`, `send_error_frame()`, `send_malformed_frame()`,
an unsupported `hw_version`, a `handedness` that disagrees with the driver's, `answer_rtr=False`.
"""

from __future__ import annotations

import collections
import dataclasses
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import numpy as np
import numpy.typing as npt

from tasa_data.drivers.allegro import protocol as proto
from tasa_data.hand import DEFAULT_PROFILE, JOINTS_PER_FINGER, PWM_GLOBAL_MAX, HandProfile

ExternalTorque = Callable[[npt.NDArray[np.float64], npt.NDArray[np.float64]], npt.ArrayLike]
Dynamics = Callable[[npt.NDArray[np.float64], float], tuple[npt.ArrayLike, npt.ArrayLike]]

# Integration sub-step (s): small against the default dynamics' time constants and the 3 ms period.
_SUBSTEP_S = 0.0005


def _pose_payloads(q: npt.NDArray[np.float64]) -> list[bytes]:
    """The FINGER_POSE payloads of the whole hand, finger by finger, in one vectorised pass (the counts as
    `proto.rad_to_counts`: nearest, half to even, saturated to int16), for the 333 Hz stream."""
    counts = np.clip(np.rint(q * proto.COUNTS_PER_RAD), proto.INT16_MIN, proto.INT16_MAX).astype("<i2")
    return [counts[i : i + JOINTS_PER_FINGER].tobytes() for i in range(0, counts.size, JOINTS_PER_FINGER)]


@dataclass(frozen=True)
class ReceivedFrame:
    """A frame the simulated hand received, with the monotonic time it went on the wire (the bus timestamp)."""

    timestamp_ns: int
    arbitration_id: int
    msg_id: int
    device_id: int
    data: bytes
    dlc: int
    is_remote: bool
    is_error: bool


def _received_frame(t_ns: int, msg: can.Message, data: bytes) -> ReceivedFrame:
    msg_id, dev = proto.split_wire_id(msg.arbitration_id)
    return ReceivedFrame(t_ns, msg.arbitration_id, msg_id, dev, data, msg.dlc, msg.is_remote_frame, msg.is_error_frame)


class SimulatedAllegro:
    """An Allegro V4 on `channel` (python-can `interface`, "virtual" by default) driven by its own thread."""

    def __init__(
        self,
        channel: str,
        interface: str = "virtual",
        handedness: str = "left",
        hw_version: int = 4,
        serial: str = "SAH040S0",
        profile: HandProfile = DEFAULT_PROFILE,
        *,
        device_id: int = 0,
        fw_version: int = 0x0400,
        hw_minor: int = 0,
        temperature_c: int = 35,
        initial_q: npt.ArrayLike | None = None,
        max_torque_nm: float = 0.7,
        inertia: float = 2e-4,
        damping: float = 0.01,
        answer_rtr: bool = True,
        drop_rate: float = 0.0,
        seed: int = 0,
        log_maxlen: int = 200_000,
        max_backlog_sets: int = 32,
        bus: can.BusABC | None = None,
    ):
        self.channel = channel
        self.interface = interface
        self.handedness = handedness
        self.hw_version = hw_version
        self.hw_minor = hw_minor
        self.serial = serial
        self.device_id = device_id
        self.fw_version = fw_version
        self.temperature_c = temperature_c
        self.max_torque_nm = float(max_torque_nm)
        self.inertia = float(inertia)
        self.damping = float(damping)
        self.answer_rtr = answer_rtr
        self.drop_rate = float(drop_rate)
        self.max_backlog_sets = int(max_backlog_sets)
        if handedness not in ("left", "right"):
            raise ValueError(f"simulated Allegro handedness must be 'left' or 'right', got {handedness!r}")
        self.profile = dataclasses.replace(profile, handedness="left" if handedness == "left" else "right")
        self._n = len(self.profile.all_joint_names)
        self._nf = self._n // JOINTS_PER_FINGER
        limits = self.profile.joint_limits_all
        self._lo, self._hi = limits[:, 0].copy(), limits[:, 1].copy()
        q0 = self.profile.home_pose_all if initial_q is None else np.asarray(initial_q, dtype=np.float64)
        if q0.shape != (self._n,):
            raise ValueError(f"initial_q has shape {q0.shape}, expected ({self._n},)")
        self._q = np.clip(q0, self._lo, self._hi).astype(np.float64)
        self._qd = np.zeros(self._n)
        self._pwm = np.zeros(self._n)
        self._ext: ExternalTorque | None = None
        self._dyn: Dynamics | None = None
        self._rng = random.Random(seed)
        self._bus = bus
        self._own_bus = bus is None
        self._lock = threading.Lock()  # guards q/qd/pwm and the log against readers
        # What arrived, as (wire ns, message, payload) tuples: a ReceivedFrame is built only when the log is read
        # (1,332 frames a second arrive while the PD loop runs, and a test or the soak reads a few of them).
        self._log: collections.deque[tuple[int, can.Message, bytes]] = collections.deque(maxlen=log_maxlen)
        self._servo_on = False
        self._period_ms = 0
        self._paused = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t_integrated = time.monotonic()
        self.pose_sets_sent = 0
        # Set each time a position set goes out: work sharing this process can start in the 3 ms before the next.
        self.poses_sent = threading.Event()
        self.late_periods = 0
        self.late_sets = 0
        self.frames_dropped = 0
        self._stream_t0: float | None = None
        self.link_error: str | None = None  # why the thread stopped early, if the bus failed

    # ----- lifecycle -----
    def start(self) -> SimulatedAllegro:
        if self._thread is not None:
            return self
        if self._bus is None:
            self._bus = can.Bus(interface=self.interface, channel=self.channel)
        self._stop.clear()
        self._t_integrated = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="allegro-sim", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._own_bus and self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def __enter__(self) -> SimulatedAllegro:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ----- true state and the world's hook -----
    @property
    def q(self) -> npt.NDArray[np.float64]:
        """True joint positions (rad, 16, bus order)."""
        with self._lock:
            return self._q.copy()

    @property
    def qdot(self) -> npt.NDArray[np.float64]:
        with self._lock:
            return self._qd.copy()

    @property
    def pwm(self) -> npt.NDArray[np.float64]:
        """PWM the motors apply now (zero while the servos are off)."""
        with self._lock:
            return self._pwm.copy()

    def set_q(self, q: npt.ArrayLike) -> None:
        """Place the joints (clipped to the hard stops) at rest, e.g. to start a test from a known pose."""
        with self._lock:
            self._q = np.clip(np.asarray(q, dtype=np.float64), self._lo, self._hi)
            self._qd[:] = 0.0

    def set_external_torque(self, fn: ExternalTorque | None) -> None:
        """fn(q16, qdot16) -> tau16 (N m) added to the motor torque: the simulated world's contact."""
        self._ext = fn

    def set_dynamics(self, fn: Dynamics | None) -> None:
        """fn(motor_torque16 (N m), dt (s)) -> (q16, qdot16): an outside integrator moves the joints instead.

        The simulated world (tasa_data.sim.rig) integrates the joints itself under the motor torque held over
        dt; this hand then keeps no dynamics of its own (external torque, inertia, damping and hard stops
        unused) and reports the state fn returns. None restores the built-in integrator.
        """
        self._dyn = fn

    @property
    def servo_on(self) -> bool:
        return self._servo_on

    @property
    def period_ms(self) -> int:
        return self._period_ms

    @property
    def streaming(self) -> bool:
        return self._period_ms > 0 and self._servo_on and not self._paused

    def stream_stats(self) -> dict[str, Any]:
        """Sets of 4 position frames sent, sets sent late (catching up), periods skipped, achieved rate."""
        elapsed = None if self._stream_t0 is None else time.monotonic() - self._stream_t0
        return {
            "pose_sets_sent": self.pose_sets_sent,
            "late_sets": self.late_sets,
            "late_periods": self.late_periods,
            "frames_dropped": self.frames_dropped,
            "rate_hz": (self.pose_sets_sent / elapsed) if elapsed else 0.0,
        }

    # ----- the received log -----
    def received(self) -> list[ReceivedFrame]:
        with self._lock:
            entries = list(self._log)
        return [_received_frame(*e) for e in entries]

    def clear_received(self) -> None:
        with self._lock:
            self._log.clear()

    def take_received(self) -> list[ReceivedFrame]:
        """The received log, emptied in the same step: a frame that arrives meanwhile is kept for the next call."""
        with self._lock:
            entries = list(self._log)
            self._log.clear()
        return [_received_frame(*e) for e in entries]

    def received_pwm(self) -> list[tuple[int, int, tuple[int, ...]]]:
        """(receive ns, finger, 4 PWM values) of every well-formed SET_TORQUE frame received."""
        out = []
        for fr in self.received():
            if proto.SET_TORQUE <= fr.msg_id < proto.SET_TORQUE + self._nf and len(fr.data) == proto.FINGER_DLC:
                out.append((fr.timestamp_ns, fr.msg_id - proto.SET_TORQUE, proto.decode_torques(fr.data)))
        return out

    # ----- faults -----
    def stop_streaming(self) -> None:
        """Stop sending position frames (as a hand whose CAN link broke), keeping everything else."""
        self._paused = True

    def resume_streaming(self) -> None:
        self._paused = False

    def send_error_frame(self) -> None:
        self._send(can.Message(is_error_frame=True, is_extended_id=False, arbitration_id=0, dlc=0))

    def send_malformed_frame(self, kind: str = "wrong_dlc", finger: int = 0) -> None:
        """Inject one bad frame: "wrong_dlc" (a FINGER_POSE with 6 bytes) or "unknown_id" (an id V4 never sends)."""
        if kind == "wrong_dlc":
            counts = proto.encode_finger_pose(self.q[finger * JOINTS_PER_FINGER : (finger + 1) * JOINTS_PER_FINGER])
            self._send(proto.frame(proto.FINGER_POSE + finger, counts[:-2], self.device_id))
        elif kind == "unknown_id":
            self._send(proto.frame(0x1F0, b"\x01\x02", self.device_id))
        else:
            raise ValueError(f"unknown malformed frame kind {kind!r}; expected 'wrong_dlc' or 'unknown_id'")

    # ----- internals -----
    def _send(self, msg: can.Message) -> None:
        bus = self._bus
        if bus is None:
            raise RuntimeError("SimulatedAllegro is not started")
        bus.send(msg)

    def _hand_info(self) -> proto.HandInfo:
        status = proto.STATUS_SERVO_ON if self._servo_on else 0
        return proto.HandInfo(
            hw_raw=((self.hw_version & 0xFF) << 8) | (self.hw_minor & 0xFF),
            fw_version=self.fw_version,
            hand_type=1 if self.handedness == "left" else 0,
            temperature_c=self.temperature_c,
            status=status,
        )

    def _integrate(self, now: float) -> None:
        dt = now - self._t_integrated
        if dt <= 0:
            return
        self._t_integrated = now
        dt = min(dt, 0.05)  # after a long stall, do not fling the joints
        steps = max(1, int(np.ceil(dt / _SUBSTEP_S)))
        h = dt / steps
        with self._lock:
            q, qd = self._q, self._qd
            motor = self._pwm * (self.max_torque_nm / PWM_GLOBAL_MAX)
            dyn = self._dyn
            if dyn is not None:  # an outside integrator (the simulated world) moves the joints
                q_new, qd_new = dyn(motor.copy(), dt)
                q[:] = np.asarray(q_new, dtype=np.float64)
                qd[:] = np.asarray(qd_new, dtype=np.float64)
                return
            ext = self._ext
            if ext is not None:
                motor = motor + np.asarray(ext(q.copy(), qd.copy()), dtype=np.float64)
            inv_i = 1.0 / self.inertia
            for _ in range(steps):
                qd += (motor - self.damping * qd) * (inv_i * h)
                q += qd * h
                below, above = q < self._lo, q > self._hi
                if below.any() or above.any():
                    np.clip(q, self._lo, self._hi, out=q)
                    qd[(below & (qd < 0)) | (above & (qd > 0))] = 0.0

    def _send_poses(self, fingers: range | tuple[int, ...]) -> None:
        payloads = _pose_payloads(self.q)
        msgs = []
        for f in fingers:
            if self.drop_rate > 0 and self._rng.random() < self.drop_rate:
                self.frames_dropped += 1
                continue
            msgs.append(proto.frame(proto.FINGER_POSE + f, payloads[f], self.device_id))
        burst = getattr(self._bus, "send_burst", None)
        if burst is not None and msgs:  # a CAN link: the set in one packet, one wake-up of the driver
            burst(msgs)
            return
        for msg in msgs:
            self._send(msg)

    def _handle(self, msg: can.Message, now: float) -> None:
        msg_id, dev = proto.split_wire_id(msg.arbitration_id)
        data = bytes(msg.data)
        # Logged at the time the frame went on the wire (the bus's timestamp), as a real hand receives it: this
        # thread may get to it later when its process is busy.
        t_ns = time.monotonic_ns()
        if msg.timestamp:
            lag_s = time.time() - msg.timestamp
            if 0.0 < lag_s < 10.0:
                t_ns -= int(lag_s * 1e9)
        with self._lock:
            self._log.append((t_ns, msg, data))
        if msg.is_error_frame or dev != self.device_id:
            return
        if msg.is_remote_frame:
            if not self.answer_rtr:
                return
            if msg_id == proto.HAND_INFO:
                self._send(proto.frame(proto.HAND_INFO, proto.encode_hand_info(self._hand_info()), self.device_id))
            elif msg_id == proto.SERIAL:
                self._send(proto.frame(proto.SERIAL, proto.encode_serial(self.serial), self.device_id))
            elif proto.FINGER_POSE <= msg_id < proto.FINGER_POSE + self._nf:
                self._send_poses((msg_id - proto.FINGER_POSE,))
            return
        if proto.SET_TORQUE <= msg_id < proto.SET_TORQUE + self._nf:
            if len(data) != proto.FINGER_DLC or not self._servo_on:
                return
            # The old PWM acted until now. An outside world instead steps whole physics steps when the poses go out,
            # under the PWM current then: a torque set acts from the step it arrived in, as at its resolution.
            if self._dyn is None:
                self._integrate(now)
            f = msg_id - proto.SET_TORQUE
            # Clamped in Python: four ints, 1,332 times a second (np.clip's call costs more than the work).
            values = [min(max(v, -PWM_GLOBAL_MAX), PWM_GLOBAL_MAX) for v in proto.decode_torques(data)]
            with self._lock:
                self._pwm[f * JOINTS_PER_FINGER : (f + 1) * JOINTS_PER_FINGER] = values
        elif msg_id == proto.SET_PERIOD and len(data) == proto.PERIOD_DLC:
            self._period_ms = proto.decode_period(data)[0]
        elif msg_id == proto.SYSTEM_ON:
            self._servo_on = True
        elif msg_id == proto.SYSTEM_OFF:
            self._integrate(now)
            self._servo_on = False
            with self._lock:
                self._pwm[:] = 0.0

    def _drain(self, bus: can.BusABC, most: int = 64) -> None:
        """Handle the frames waiting in the queue now (at most `most`), without waiting for more."""
        for _ in range(most):
            msg = bus.recv(timeout=0.0)
            if msg is None:
                return
            self._handle(msg, time.monotonic())

    def _run(self) -> None:
        try:
            self._loop()
        except (can.CanError, OSError) as e:
            # The link went away under the hand (the driver's side closed first): stop quietly, say why.
            self.link_error = f"{type(e).__name__}: {e}"

    def _loop(self) -> None:
        bus = self._bus
        assert bus is not None
        next_t: float | None = None
        while not self._stop.is_set():
            now = time.monotonic()
            if self.streaming:
                period = self._period_ms / 1000.0
                if next_t is None:
                    next_t = now + period
                    if self._stream_t0 is None:
                        self._stream_t0 = now
                if now >= next_t:
                    # The real hand streams on its own clock whatever the host does, and the frames of a host
                    # stall wait in the adapter's queue: periods this thread was late for are sent now (up to
                    # max_backlog_sets; beyond that they are skipped, keeping the phase, and counted).
                    behind = int((now - next_t) / period)
                    if behind > self.max_backlog_sets:
                        skip = behind - self.max_backlog_sets
                        self.late_periods += skip
                        next_t += skip * period
                    elif behind >= 1:
                        self.late_sets += 1
                    self._integrate(now)
                    self._send_poses(range(self._nf))
                    self.pose_sets_sent += 1
                    self.poses_sent.set()
                    next_t += period
                    if behind >= 1:  # read the torques answering the backlog, so neither queue fills up
                        self._drain(bus)
                    continue
                timeout = next_t - now
                if self._dyn is not None:
                    # An outside world steps only when the poses go out, under the PWM then: the torques answering
                    # this set can wait in the queue until that instant, read in one go (one wake-up a period, not
                    # two; the same PWM reaches the world).
                    self._stop.wait(timeout)
                    self._drain(bus)
                    continue
            else:
                next_t = None
                timeout = 0.01
                self._integrate(now)
            msg = bus.recv(timeout=timeout)
            if msg is not None:
                self._handle(msg, time.monotonic())
