"""The leader's transport seam: dynamixel-sdk's PortHandler on a real serial port or on any pyserial-like object.

`DynamixelLeader(config, serial=obj)` runs the SDK's real PacketHandler and GroupSyncRead against `obj`
instead of opening `config.port`; the fake servo chain and anyone's tests plug in here. `obj` must
follow `SerialLike` (the part of pyserial's `Serial` the SDK and the driver touch):

- `read(size) -> bytes`: up to `size` bytes, returning after at most `timeout` s with what arrived;
- `write(data) -> int`: `data` is the SDK's packet (a list of byte values, which pyserial accepts); return
  the number of bytes written (the SDK fails the transaction when it differs);
- `in_waiting` (bytes readable now), `reset_input_buffer()` (drop received bytes: called before every
  instruction, so a late reply is never taken for the next one's), `close()`;
- `baudrate` and `timeout`, which the driver sets at connect (`timeout` = `serial_read_timeout_s`;
  `baudrate` again after `change_baudrate_to`); `is_open`, read at connect (`open()` is called, if the
  object has one, when it is False).

I/O failures must raise `OSError` (pyserial's `SerialException` is one) or `termios.error`: the driver
turns them into `LeaderDisconnectedError`. An injected object has no USB latency timer, so the SDK's
packet timeout allows `INJECTED_LATENCY_MS` for it unless `latency_timer_ms` is configured.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Protocol

import serial as pyserial
from dynamixel_sdk import PortHandler

from tasa_data.drivers.dynamixel.config import DynamixelConfigError, DynamixelLeaderConfig

__all__ = [
    "INJECTED_LATENCY_MS",
    "IO_ERRORS",
    "SDK_LATENCY_TIMER_MS",
    "LeaderPortHandler",
    "SerialLike",
    "check_serial",
    "latency_allowance",
    "read_latency_timer",
]

# The SDK's own allowance for the USB latency timer (its LATENCY_TIMER constant, ms): the Linux FTDI default.
SDK_LATENCY_TIMER_MS = 16.0
# The allowance for an injected serial object without a configured latency_timer_ms (ms): it has no USB
# latency timer, and 2 x 1 + 2 ms on top of the reply's wire time is what a fast FTDI setup (timer 1 ms) gets.
INJECTED_LATENCY_MS = 1.0


def _io_errors() -> tuple[type[Exception], ...]:
    # pyserial's reset_input_buffer raises termios.error (not an OSError) on a vanished tty.
    try:
        import termios
    except ImportError:  # pragma: no cover - not POSIX
        return (OSError,)
    return (OSError, termios.error)


# I/O-level failures of a serial port (serial.SerialException is an OSError).
IO_ERRORS = _io_errors()
# What the driver calls on an injected serial object (attributes it sets or reads are not checked).
_REQUIRED = ("read", "write", "in_waiting", "reset_input_buffer", "close")


class SerialLike(Protocol):
    """The pyserial-like object `DynamixelLeader(config, serial=...)` takes; see the module docstring."""

    baudrate: int
    timeout: float | None
    is_open: bool

    @property
    def in_waiting(self) -> int: ...

    def read(self, size: int = 1, /) -> bytes: ...

    def write(self, data: list[int], /) -> int | None: ...

    def reset_input_buffer(self) -> None: ...

    def close(self) -> None: ...


def check_serial(obj: object) -> None:
    """Raise DynamixelConfigError naming what an injected serial object lacks of `SerialLike`."""
    missing = []
    for name in _REQUIRED:
        # A class attribute (a property such as in_waiting) counts without being evaluated; a wrapper that
        # forwards through __getattr__ is asked on the instance.
        if hasattr(type(obj), name):
            continue
        try:
            present = hasattr(obj, name)
        except Exception:  # a property that raises is still there
            present = True
        if not present:
            missing.append(name)
    if missing:
        raise DynamixelConfigError(
            f"the serial object {type(obj).__name__} given to DynamixelLeader lacks {', '.join(missing)}: it must be "
            "pyserial-like (read, write, in_waiting, reset_input_buffer, close; baudrate, timeout, is_open)"
        )


def read_latency_timer(port: str) -> int | None:
    """The FTDI latency timer (ms) of a USB serial port from sysfs, or None where it cannot be read."""
    try:
        name = Path(os.path.realpath(port)).name
        return int(Path(f"/sys/bus/usb-serial/devices/{name}/latency_timer").read_text().strip())
    except (OSError, ValueError):
        return None


def latency_allowance(config: DynamixelLeaderConfig, injected: bool) -> tuple[float, str]:
    """(the latency allowance in ms, where it came from: "config", "sysfs", "ftdi_default" or "injected")."""
    if config.latency_timer_ms is not None:
        return float(config.latency_timer_ms), "config"
    if injected:
        return INJECTED_LATENCY_MS, "injected"
    measured = read_latency_timer(config.port)
    if measured is None:
        return SDK_LATENCY_TIMER_MS, "ftdi_default"
    return float(measured), "sysfs"


# dynamixel-sdk ships no type information, so its PortHandler is Any to mypy; subclassing it is the SDK's
# documented way to change its port (setupPort) and timeout (setPacketTimeout).
class LeaderPortHandler(PortHandler):  # type: ignore[misc]
    """The SDK's PortHandler with the transport seam, a configurable latency allowance and stale-byte flushing."""

    # The SDK's attributes this class uses (set in PortHandler.__init__ and setupPort).
    is_open: bool
    is_using: bool
    port_name: str
    baudrate: int
    ser: SerialLike
    tx_time_per_byte: float
    packet_start_time: float
    packet_timeout: float

    def __init__(self, port_name: str, injected: SerialLike | None, latency_ms: float, read_timeout_s: float) -> None:
        super().__init__(port_name)
        self._injected = injected
        self._latency_ms = latency_ms
        self._read_timeout_s = read_timeout_s

    def setupPort(self, cflag_baud: int) -> bool:  # noqa: N802 - the SDK's name
        if self.is_open:
            self.closePort()
        if self._injected is None:
            self.ser = pyserial.Serial(
                port=self.port_name, baudrate=self.baudrate, bytesize=pyserial.EIGHTBITS, timeout=self._read_timeout_s
            )
        else:
            ser = self._injected
            opener = getattr(ser, "open", None)
            if not getattr(ser, "is_open", True) and callable(opener):
                opener()
            for name, value in (("baudrate", self.baudrate), ("timeout", self._read_timeout_s)):
                try:
                    setattr(ser, name, value)
                except (AttributeError, TypeError, ValueError):
                    pass  # a minimal transport without these knobs still works
            self.ser = ser
        self.is_open = True
        self.ser.reset_input_buffer()
        self.tx_time_per_byte = (1000.0 / self.baudrate) * 10.0
        return True

    def clearPort(self) -> None:  # noqa: N802 - the SDK's name
        # Called before every instruction: drop late replies of an earlier failed read, so they are never
        # taken for this read's (the SDK's own clearPort only flushes output).
        self.ser.reset_input_buffer()

    def setPacketTimeout(self, packet_length: int) -> None:  # noqa: N802 - the SDK's name
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = (self.tx_time_per_byte * packet_length) + (self._latency_ms * 2.0) + 2.0
