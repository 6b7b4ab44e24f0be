"""What the Dynamixel leader is configured with, and the typed errors its driver raises.

`DynamixelLeaderConfig` is checked when it is built (a bad value raises `DynamixelConfigError` before
any port is opened). The errors say what to check: a port that is not there or servos that do not
answer (`LeaderNotFoundError`), an I/O failure mid-run (`LeaderDisconnectedError`), reads failing in
a row (`LeaderReadError`, with the servos that no longer answer).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tasa_data.drivers.dynamixel import protocol as dxp
from tasa_data.drivers.dynamixel.protocol import DynamixelError
from tasa_data.drivers.errors import DeviceNotFoundError, DriverConfigError, StreamStaleError
from tasa_data.hand import HandProfile

__all__ = [
    "DynamixelConfigError",
    "DynamixelError",
    "DynamixelLeaderConfig",
    "LeaderDisconnectedError",
    "LeaderNotFoundError",
    "LeaderReadError",
]


class DynamixelConfigError(DynamixelError, DriverConfigError):
    """A leader configuration value is wrong (raised before any device is touched)."""


class LeaderNotFoundError(DynamixelError, DeviceNotFoundError):
    """The serial port is missing, or servos did not answer a ping at connect."""


class LeaderDisconnectedError(DynamixelError):
    """The serial port failed at the I/O level mid-run (a pulled USB cable, a U2D2 reset)."""


class LeaderReadError(DynamixelError, StreamStaleError):
    """Too many sync reads failed in a row; `failing_ids` names the servos to check."""

    def __init__(self, message: str, port: str = "", failing_ids: tuple[int, ...] = ()) -> None:
        super().__init__(message)
        self.port = port
        self.failing_ids = failing_ids


@dataclass
class DynamixelLeaderConfig:
    """How to reach the leader and how fast to read it (validated at construction)."""

    # Serial port of the U2D2 (e.g. /dev/ttyUSB0, or a stable /dev/serial/by-id/... path).
    port: str = "/dev/ttyUSB0"
    # Bus rate the servos are set to (bit/s, Dynamixel table up to 4 Mbit/s; factory default 57600).
    baudrate: int = 57600
    # Servo IDs in profile joint order (index j0..j3, thumb j0..j3 by default); empty = 1..n_joints.
    ids: tuple[int, ...] = ()
    # Sync reads per second; 0 reads as fast as the bus allows.
    read_hz: float = 200.0
    # Calibration JSON from tasa-calibrate; None leaves follower_targets() at None until one is set.
    calibration_path: str | None = None
    # Failed reads in a row that stop the reader with LeaderReadError.
    max_consecutive_failures: int = 10
    # ...or this long without a good read (s) once reads fail: bounds detection time at any rate.
    max_stale_s: float = 1.0
    # The USB latency timer (ms) the SDK's packet timeout allows for, twice per transaction (2 x this + 2 ms
    # plus the reply's wire time). None: read the FTDI timer from sysfs for a real port (16 ms, the FTDI default,
    # if unreadable), 1 ms for an injected serial object (no USB latency timer). Set the FTDI timer to 1 ms.
    latency_timer_ms: float | None = None
    # Serial read timeout (s): the reader waits in the kernel instead of spinning on the GIL.
    serial_read_timeout_s: float = 0.001
    # Return Delay Time written to every servo at connect (x 2 us; 0 for speed; None leaves it).
    return_delay_time: int | None = 0
    # Write this baud rate into every servo at connect (then reopen at it); None never changes it.
    change_baudrate_to: int | None = None
    # Tries per servo transaction at connect (ping, configure) before it counts as failed.
    connect_retries: int = 3
    # Resolve whole leader turns at the first sample so mapped angles land in the follower's range.
    resolve_turns: bool = True

    def __post_init__(self) -> None:
        def bad(msg: str) -> DynamixelConfigError:
            return DynamixelConfigError(f"Dynamixel leader config: {msg}")

        for name in ("baudrate", "change_baudrate_to"):
            value = getattr(self, name)
            if value is not None and value not in dxp.BAUD_RATES:
                raise bad(f"{name}={value} is not a Dynamixel baud rate; choose one of {list(dxp.BAUD_RATES)}")
        self.ids = tuple(int(i) for i in self.ids)
        if len(set(self.ids)) != len(self.ids):
            dup = sorted({i for i in self.ids if self.ids.count(i) > 1})
            raise bad(f"ids {list(self.ids)} list ID {dup} more than once: one servo per joint")
        if any(not 0 <= i <= dxp.MAX_ID for i in self.ids):
            raise bad(f"ids {list(self.ids)} must be servo IDs 0..{dxp.MAX_ID}")
        if not math.isfinite(self.read_hz) or self.read_hz < 0:
            raise bad(f"read_hz={self.read_hz} must be >= 0 (0 = as fast as possible)")
        if self.max_consecutive_failures < 1:
            raise bad(f"max_consecutive_failures={self.max_consecutive_failures} must be >= 1")
        if not self.max_stale_s > 0:
            raise bad(f"max_stale_s={self.max_stale_s} must be > 0")
        if self.latency_timer_ms is not None and not 0 < self.latency_timer_ms <= 255:
            raise bad(f"latency_timer_ms={self.latency_timer_ms} must be in (0, 255] ms")
        if not 0 <= self.serial_read_timeout_s <= 0.1:
            raise bad(f"serial_read_timeout_s={self.serial_read_timeout_s} must be in [0, 0.1] s")
        if self.return_delay_time is not None and not 0 <= self.return_delay_time <= 254:
            raise bad(f"return_delay_time={self.return_delay_time} must be 0..254 (x 2 us)")
        if self.connect_retries < 1:
            raise bad(f"connect_retries={self.connect_retries} must be >= 1")

    def resolved_ids(self, profile: HandProfile) -> tuple[int, ...]:
        """Servo IDs in profile order, checked against the profile's joint count."""
        ids = self.ids or tuple(range(1, profile.n_joints + 1))
        if len(ids) != profile.n_joints:
            raise DynamixelConfigError(
                f"Dynamixel leader config: {len(ids)} ids {list(ids)} for {profile.n_joints} joints "
                f"{list(profile.joint_names)}: give one servo ID per joint, in that order"
            )
        return ids
