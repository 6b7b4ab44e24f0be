"""What the Allegro hand is configured with (bus, gains, filter, safety limits) and the typed errors its driver raises.

`AllegroConfig.validate(profile)` checks every field against the hand profile before a bus is touched
(`AllegroConfigError`); `resolve_pwm_caps` and `resolve_hold_pose` turn the safety fields into the
per-joint values the PD loop uses. The errors say what to check: a hand that does not answer at start-up
(`AllegroConnectError`), position frames that stop (`AllegroWatchdogError`), a CAN interface that fails
mid-run (`AllegroBusError`), bad targets (`AllegroTargetError`). The wire-level errors (`AllegroError`,
`AllegroFrameError`, `UnsupportedHardwareError`) live with the wire format in `protocol.py`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from tasa_data.drivers.allegro import protocol as proto
from tasa_data.drivers.allegro.protocol import AllegroError
from tasa_data.drivers.errors import DeviceNotFoundError, DriverConfigError, StreamStaleError
from tasa_data.hand import HandProfile

__all__ = [
    "IN_PROCESS_INTERFACES",
    "PD_ISOLATION",
    "AllegroBusError",
    "AllegroConfig",
    "AllegroConfigError",
    "AllegroConnectError",
    "AllegroTargetError",
    "AllegroWatchdogError",
    "per_joint",
    "resolve_hold_pose",
    "resolve_pwm_caps",
]

PD_ISOLATION = ("auto", "process", "thread")
# Interfaces whose buses only exist inside one process: a PD loop in another process could not reach them.
IN_PROCESS_INTERFACES = frozenset({"virtual"})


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
    # The hand is simulated (the fake rig's or the simulated world's, set by their backends): a watchdog trip then
    # says the simulated hand fell behind (a starved host), not that a cable is loose.
    simulated: bool = False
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

    def validate(self, profile: HandProfile) -> None:
        """Check every field against the hand profile; raises AllegroConfigError naming the field."""
        n = len(profile.all_joint_names)
        if not 0 <= self.device_id <= proto.DEVICE_ID_MAX:
            raise AllegroConfigError(f"Allegro device_id {self.device_id} out of range 0..{proto.DEVICE_ID_MAX}")
        side = self.resolved_handedness(profile)
        if side not in ("left", "right"):
            raise AllegroConfigError(f"Allegro handedness must be 'left' or 'right', got {side!r}")
        if side != profile.handedness:
            raise AllegroConfigError(
                f"Allegro handedness {side!r} disagrees with the hand profile's {profile.handedness!r}: "
                "the joint limits come from the profile, so set both to the hand you have"
            )
        a, b, c = (float(x) for x in self.filter_coeffs)
        if not (0.0 <= a < 1.0 and b >= 0.0 and c > 0.0 and a + b + c <= 1.0 + 1e-9):
            raise AllegroConfigError(
                f"Allegro filter_coeffs {tuple(self.filter_coeffs)} must be a in [0, 1), b >= 0, c > 0, a + b + c <= 1"
            )
        for name, v in (("watchdog_s", self.watchdog_s), ("stale_target_s", self.stale_target_s)):
            if not v > 0:
                raise AllegroConfigError(f"Allegro {name} must be > 0 s, got {v}")
        if not self.max_step_rad > 0:
            raise AllegroConfigError(f"Allegro max_step_rad must be > 0 rad per cycle, got {self.max_step_rad}")
        if not 1 <= self.period_ms <= proto.INT16_MAX:
            raise AllegroConfigError(f"Allegro period_ms must be >= 1 ms, got {self.period_ms}")
        if self.watchdog_s * 1000.0 < 2 * self.period_ms:
            raise AllegroConfigError(
                f"Allegro watchdog_s {self.watchdog_s} s is under two position periods ({self.period_ms} ms each)"
            )
        if self.hold_pose_deg is not None and len(self.hold_pose_deg) != n:
            raise AllegroConfigError(f"Allegro hold_pose_deg has {len(self.hold_pose_deg)} values, expected {n}")
        if not 0 <= self.realtime_priority <= 99:
            raise AllegroConfigError(
                f"Allegro realtime_priority must be 0..99 (0: normal), got {self.realtime_priority}"
            )
        if self.pd_isolation not in PD_ISOLATION:
            raise AllegroConfigError(f"Allegro pd_isolation must be one of {PD_ISOLATION}, got {self.pd_isolation!r}")
        if self.gil_switch_interval_s is not None and not self.gil_switch_interval_s > 0:
            raise AllegroConfigError(
                f"Allegro gil_switch_interval_s must be > 0 or None, got {self.gil_switch_interval_s}"
            )
        per_joint(self.kp, "kp", n)
        per_joint(self.kd, "kd", n)
        resolve_pwm_caps(self, profile)


def per_joint(value: float | Sequence[float], name: str, n: int) -> tuple[float, ...]:
    """One value or n values (bus order) as n floats; raises AllegroConfigError unless finite and >= 0."""
    if isinstance(value, int | float):
        values = (float(value),) * n
    else:
        values = tuple(float(v) for v in value)
        if len(values) != n:
            raise AllegroConfigError(f"Allegro {name} has {len(values)} values, expected 1 or {n} (bus order)")
    if any(not math.isfinite(v) or v < 0 for v in values):
        raise AllegroConfigError(f"Allegro {name} must be finite and >= 0, got {values}")
    return values


def resolve_pwm_caps(config: AllegroConfig, profile: HandProfile) -> tuple[float, ...]:
    """The per-joint PWM caps in force (bus order): the profile's, or the config's where they are lower."""
    profile_caps = tuple(float(x) for x in profile.pwm_caps_all)
    if config.pwm_caps is None:
        return profile_caps
    caps = per_joint(config.pwm_caps, "pwm_caps", len(profile_caps))
    over = [i for i, (c, p) in enumerate(zip(caps, profile_caps)) if c > p]
    if over:
        names = ", ".join(f"{profile.all_joint_names[i]} {caps[i]:g} > {profile_caps[i]:g}" for i in over)
        raise AllegroConfigError(f"Allegro pwm_caps may only lower the hand profile's caps: {names}")
    return tuple(float(math.floor(c)) for c in caps)


def resolve_hold_pose(config: AllegroConfig, profile: HandProfile) -> npt.NDArray[np.float64]:
    """The pose (rad, 16, bus order) that joints outside a subset target hold, clipped to the joint limits."""
    limits = profile.joint_limits_all
    if config.hold_pose_deg is None:
        return np.asarray(profile.hold_pose_all, dtype=np.float64)
    hold = np.deg2rad(np.asarray(config.hold_pose_deg, dtype=np.float64))
    return np.asarray(np.clip(hold, limits[:, 0], limits[:, 1]), dtype=np.float64)
