"""The Allegro Hand V4 CAN protocol: frame ids, payload encoders and decoders, as pure functions.

Facts from docs/hardware.md (and ../shared/reference/hardware.md section 1): classic CAN 2.0A, 11-bit ids,
wire id = (message id << 2) | device id, little-endian payloads. Nothing here touches a bus or keeps state,
so the driver, the simulated hand and the fuzzers all share one definition of the wire format.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import can

from tasa_data.drivers.errors import DriverError
from tasa_data.hand import ALLEGRO_FINGERS, JOINTS_PER_FINGER

if TYPE_CHECKING:  # annotations only: the wire format needs no numpy at run time
    import numpy as np
    import numpy.typing as npt

# ----- message ids (before the device-id shift) -----
SYSTEM_ON = 0x40
SYSTEM_OFF = 0x41
SET_TORQUE = 0x60  # + finger
SET_PERIOD = 0x81
HAND_INFO = 0x80
SERIAL = 0x88
FINGER_POSE = 0x20  # + finger
IMU = 0x30
TEMPERATURE = 0x38  # + finger
CONFIG = 0x68  # changes device id / baud rate: this package never sends it

N_FINGERS = len(ALLEGRO_FINGERS)
SET_TORQUE_IDS: tuple[int, ...] = tuple(SET_TORQUE + f for f in range(N_FINGERS))
FINGER_POSE_IDS: tuple[int, ...] = tuple(FINGER_POSE + f for f in range(N_FINGERS))
TEMPERATURE_IDS: tuple[int, ...] = tuple(TEMPERATURE + f for f in range(N_FINGERS))

_FINGER = struct.Struct(f"<{JOINTS_PER_FINGER}h")  # one finger's joints, int16 each
_PERIOD = struct.Struct("<3h")  # position, imu, temperature periods (ms)
_HAND_INFO = struct.Struct("<HHBbB")  # hw, fw, hand type, temperature (C), status
_SERIAL = struct.Struct("<Q")  # a full classic-CAN payload: 8 ASCII characters

# The driver's hot path packs and unpacks with these directly.
FINGER_STRUCT = _FINGER

# ----- payload sizes -----
FINGER_DLC = _FINGER.size
PERIOD_DLC = _PERIOD.size
HAND_INFO_DLC = _HAND_INFO.size
SERIAL_DLC = _SERIAL.size

# ----- V4 scales -----
SUPPORTED_HW_VERSIONS: tuple[int, ...] = (4,)
# V4 encoder: 333.3 degrees over the int16 range, no offsets or direction flips.
RAD_PER_COUNT = 333.3 / 65536.0 * math.pi / 180.0
COUNTS_PER_RAD = 1.0 / RAD_PER_COUNT
PWM_PER_UNIT_TORQUE = 1200  # V4 at 12 V: PWM = torque * 1200
INT16_MIN, INT16_MAX = -32768, 32767
DEVICE_ID_MAX = 3

# HAND_INFO status bits.
STATUS_SERVO_ON = 0x01
STATUS_OVER_TEMPERATURE = 0x02
STATUS_COMM_FAULT = 0x04


class AllegroError(DriverError):
    """The Allegro hand (or its CAN link) could not do what was asked; the message says what to check."""


class AllegroFrameError(AllegroError, ValueError):
    """A CAN frame from the hand has the wrong length or content for its id."""


class UnsupportedHardwareError(AllegroError):
    """The hand reports a hardware version this driver does not speak (its scales would be wrong)."""


# ----- ids -----
def wire_id(msg_id: int, device_id: int = 0) -> int:
    """The 11-bit arbitration id on the wire for a message id and device id."""
    if not 0 <= device_id <= DEVICE_ID_MAX:
        raise ValueError(f"Allegro device_id {device_id} out of range 0..{DEVICE_ID_MAX}")
    return (msg_id << 2) | device_id


def split_wire_id(arbitration_id: int) -> tuple[int, int]:
    """(message id, device id) from a received arbitration id."""
    return (arbitration_id & 0x7FC) >> 2, arbitration_id & 0x3


def frame(
    msg_id: int, data: bytes | bytearray = b"", device_id: int = 0, remote: bool = False, dlc: int = 0
) -> can.Message:
    """A standard-id (never extended) CAN frame; remote frames carry no data and `dlc` (0 as the vendor sends)."""
    if remote:
        return can.Message(
            arbitration_id=wire_id(msg_id, device_id), is_extended_id=False, is_remote_frame=True, dlc=dlc
        )
    return can.Message(arbitration_id=wire_id(msg_id, device_id), is_extended_id=False, data=bytearray(data))


# ----- positions -----
def counts_to_rad(counts: int) -> float:
    return counts * RAD_PER_COUNT


def rad_to_counts(q: float) -> int:
    """Nearest encoder count, saturated to int16 (a V4 reports about +-2.9 rad at most)."""
    c = round(q * COUNTS_PER_RAD)
    return INT16_MIN if c < INT16_MIN else INT16_MAX if c > INT16_MAX else c


def decode_finger_pose(data: bytes | bytearray) -> tuple[float, ...]:
    """Joint angles (rad) of one finger from a FINGER_POSE payload."""
    if len(data) != FINGER_DLC:
        raise AllegroFrameError(f"FINGER_POSE payload has {len(data)} bytes, expected {FINGER_DLC}")
    return tuple(c * RAD_PER_COUNT for c in _FINGER.unpack(data))


def encode_finger_pose(q: Sequence[float] | npt.NDArray[np.floating[Any]]) -> bytes:
    """A FINGER_POSE payload for one finger's 4 joint angles (rad): what the hand sends."""
    if len(q) != JOINTS_PER_FINGER:
        raise ValueError(f"a finger has {JOINTS_PER_FINGER} joints, got {len(q)} angles")
    return _FINGER.pack(*(rad_to_counts(x) for x in q))


# ----- torques (PWM counts) -----
def clamp_pwm(value: float, cap: float) -> int:
    """Round a PWM command and clip it to +-cap; NaN becomes 0 (never a random torque)."""
    if value != value:  # NaN
        return 0
    c = int(cap)
    if value in (float("inf"), float("-inf")):
        return c if value > 0 else -c
    v = round(value)
    return -c if v < -c else c if v > c else v


def encode_torques(pwm: Sequence[int]) -> bytes:
    """A SET_TORQUE payload for one finger's 4 PWM values (ints within int16)."""
    if len(pwm) != JOINTS_PER_FINGER:
        raise ValueError(f"a finger has {JOINTS_PER_FINGER} joints, got {len(pwm)} PWM values")
    return _FINGER.pack(*(max(INT16_MIN, min(INT16_MAX, int(p))) for p in pwm))


def decode_torques(data: bytes | bytearray) -> tuple[int, ...]:
    """One finger's 4 PWM values from a SET_TORQUE payload (what the hand receives)."""
    if len(data) != FINGER_DLC:
        raise AllegroFrameError(f"SET_TORQUE payload has {len(data)} bytes, expected {FINGER_DLC}")
    return _FINGER.unpack(data)


# ----- period -----
def encode_period(position_ms: int, imu_ms: int = 0, temperature_ms: int = 0) -> bytes:
    """SET_PERIOD payload: stream periods in ms; 0 stops a stream."""
    for name, v in (("position", position_ms), ("imu", imu_ms), ("temperature", temperature_ms)):
        if not 0 <= v <= INT16_MAX:
            raise ValueError(f"SET_PERIOD {name} period {v} ms out of range 0..{INT16_MAX}")
    return _PERIOD.pack(position_ms, imu_ms, temperature_ms)


def decode_period(data: bytes | bytearray) -> tuple[int, int, int]:
    if len(data) != PERIOD_DLC:
        raise AllegroFrameError(f"SET_PERIOD payload has {len(data)} bytes, expected {PERIOD_DLC}")
    return _PERIOD.unpack(data)


# ----- hand info and serial -----
@dataclass(frozen=True)
class HandInfo:
    """HAND_INFO reply: versions, hand type, temperature and status bits."""

    hw_raw: int  # uint16: byte 1 is the major version (4 for V4)
    fw_version: int
    hand_type: int  # 0 right, 1 left
    temperature_c: int
    status: int

    @property
    def hw_version(self) -> int:
        return (self.hw_raw >> 8) & 0xFF

    @property
    def handedness(self) -> str:
        return {0: "right", 1: "left"}.get(self.hand_type, f"unknown({self.hand_type})")

    @property
    def servo_on(self) -> bool:
        return bool(self.status & STATUS_SERVO_ON)

    @property
    def over_temperature(self) -> bool:
        return bool(self.status & STATUS_OVER_TEMPERATURE)

    @property
    def comm_fault(self) -> bool:
        return bool(self.status & STATUS_COMM_FAULT)


def decode_hand_info(data: bytes | bytearray) -> HandInfo:
    if len(data) != HAND_INFO_DLC:
        raise AllegroFrameError(f"HAND_INFO payload has {len(data)} bytes, expected {HAND_INFO_DLC}")
    hw, fw, hand_type, temp, status = _HAND_INFO.unpack(data)
    return HandInfo(hw_raw=hw, fw_version=fw, hand_type=hand_type, temperature_c=temp, status=status)


def encode_hand_info(info: HandInfo) -> bytes:
    return _HAND_INFO.pack(info.hw_raw, info.fw_version, info.hand_type, info.temperature_c, info.status)


def check_hw_version(info: HandInfo, where: str = "the CAN bus") -> None:
    """Refuse a hardware version whose encoder scale and PWM range this driver does not know."""
    if info.hw_version not in SUPPORTED_HW_VERSIONS:
        raise UnsupportedHardwareError(
            f"Allegro hand on {where} reports hardware version {info.hw_version} (HAND_INFO byte 1 = "
            f"{info.hw_version}, raw 0x{info.hw_raw:04x}); this driver supports V{SUPPORTED_HW_VERSIONS[0]} only "
            "(its encoder scale and PWM limits differ): check the hand model"
        )


def decode_serial(data: bytes | bytearray) -> str:
    """The hand's serial number: 8 ASCII characters, trailing NULs and spaces dropped."""
    if len(data) != SERIAL_DLC:
        raise AllegroFrameError(f"SERIAL payload has {len(data)} bytes, expected {SERIAL_DLC}")
    return bytes(data).decode("ascii", errors="replace").rstrip("\x00 ")


def encode_serial(serial: str) -> bytes:
    raw = serial.encode("ascii")[:SERIAL_DLC]
    return raw.ljust(SERIAL_DLC, b"\x00")
