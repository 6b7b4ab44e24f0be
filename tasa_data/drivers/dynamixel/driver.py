"""The Dynamixel leader driver: a passive servo chain on a U2D2, read as follower joint targets for the Allegro.

The person moves a leader of Dynamixel servos (Protocol 2.0, torque off), one per active Allegro joint
in profile order. `DynamixelLeader` pings every servo at connect, sets the return delay for fast reads,
and runs one background thread (`leader-reader`) doing one GroupSyncRead of Present Position per
cycle through dynamixel-sdk. Each good read becomes one immutable `LeaderSample` (never a
half-updated vector) with multi-turn counts and a monotonic timestamp; a failed read is counted per
kind and per ID and leaves the last sample in place, whose age then grows.

Faults: `max_consecutive_failures` failed reads in a row (or none good for `max_stale_s`) stop the
reader with a `LeaderReadError` naming the port and the IDs that fail; a USB-level I/O error (the
U2D2 pulled out) stops it at once with `LeaderDisconnectedError`. The thread never raises into its
owner: `error()` returns the fatal error (also in `health()["error"]`), `latest()` and
`follower_targets()` keep returning the last sample (its age grows), and `check()` raises the error
for callers that prefer an exception.

Sample listeners (`add_sample_listener`) are called on `leader-reader` with each new sample, in order,
right after it is published (e.g. to copy it into shared memory for a tick process). A listener that
raises is counted (`health()["listener_errors"]`, first message in `health()["listener_error"]`,
logged once) and never stops the reader.

Transport seam: any object with pyserial's `read`, `write`, `in_waiting`, `reset_input_buffer` and
`close` (`serial=`), injected into the SDK's PortHandler; a real `serial.Serial` on `config.port`
otherwise. Facts: ../shared/reference/hardware.md section 2.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import serial as pyserial
from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, PacketHandler, PortHandler

from tasa_data.drivers.dynamixel import protocol as dxp
from tasa_data.drivers.dynamixel.calibration import LeaderCalibration, LeaderCalibrationError, calibrate
from tasa_data.drivers.dynamixel.protocol import DynamixelError
from tasa_data.drivers.errors import DeviceNotFoundError, DriverConfigError, StreamStaleError
from tasa_data.drivers.listeners import Listeners
from tasa_data.hand import DEFAULT_PROFILE, HandProfile

try:  # pyserial's reset_input_buffer raises termios.error (not an OSError) on a vanished tty
    from termios import error as _TermiosError  # noqa: N812
except ImportError:  # pragma: no cover - not POSIX
    _TermiosError = OSError

__all__ = [
    "DynamixelConfigError",
    "DynamixelError",
    "DynamixelLeader",
    "DynamixelLeaderConfig",
    "LeaderCalibration",
    "LeaderCalibrationError",
    "LeaderDisconnectedError",
    "LeaderNotFoundError",
    "LeaderReadError",
    "LeaderSample",
    "calibrate",
]

log = logging.getLogger(__name__)

PROTOCOL_VERSION = 2.0
# The SDK's own allowance for the USB latency timer (its LATENCY_TIMER constant, ms).
SDK_LATENCY_TIMER_MS = 16.0
_IO_ERRORS = (OSError, _TermiosError)  # serial.SerialException is an OSError
_INT32_HALF = 1 << 31
_INT32_SPAN = 1 << 32
_RESULT_KINDS = {-3001: "timeout", -3002: "corrupt", -1000: "port_busy", -1001: "tx_fail", -1002: "rx_fail"}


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
    # The SDK's packet timeout allows 2 x this (ms) for the USB latency timer; None reads the FTDI
    # latency timer from sysfs for a real port (16 ms if unreadable, the SDK's value) and uses 16 for an
    # injected serial object. Set the FTDI timer to 1 ms and this to 1 for fast reads.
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


@dataclass(frozen=True)
class LeaderSample:
    """One complete sync read of the leader: every joint from the same read."""

    angles: np.ndarray  # float64 (n_joints,): leader joint angles, rad (counts * 2 pi / 4096)
    counts: np.ndarray  # int64 (n_joints,): Present Position, multi-turn, unwrapped past int32
    timestamp_ns: int  # time.monotonic_ns() at the middle of the read
    seq: int  # 1, 2, ... per good read since connect


def read_latency_timer(port: str) -> int | None:
    """The FTDI latency timer (ms) of a USB serial port from sysfs, or None where it cannot be read."""
    try:
        name = Path(os.path.realpath(port)).name
        return int(Path(f"/sys/bus/usb-serial/devices/{name}/latency_timer").read_text().strip())
    except (OSError, ValueError):
        return None


class _LeaderPortHandler(PortHandler):
    """The SDK's PortHandler with the transport seam, a configurable latency allowance and stale-byte flushing."""

    def __init__(self, port_name: str, injected: Any, latency_ms: float, read_timeout_s: float) -> None:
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
            if not getattr(ser, "is_open", True) and hasattr(ser, "open"):
                ser.open()
            for name, value in (("baudrate", self.baudrate), ("timeout", self._read_timeout_s)):
                try:
                    setattr(ser, name, value)
                except (AttributeError, TypeError, ValueError):
                    pass  # a minimal transport without these knobs is fine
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


class DynamixelLeader:
    """The leader arm: connect, read in the background, map to follower targets; see the module docstring."""

    def __init__(
        self, config: DynamixelLeaderConfig, serial: Any = None, profile: HandProfile = DEFAULT_PROFILE
    ) -> None:
        self.config = config
        self.profile = profile
        self.ids = config.resolved_ids(profile)
        self._serial = serial
        self._calibration: LeaderCalibration | None = None
        if config.calibration_path:
            self.set_calibration(LeaderCalibration.load(config.calibration_path, profile))
        self._port: _LeaderPortHandler | None = None
        self._ph = PacketHandler(PROTOCOL_VERSION)
        self._gsr: GroupSyncRead | None = None
        self._io_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.models: dict[int, int] = {}
        self._baudrate = config.baudrate
        # They and their error figures survive disconnect()/connect().
        self._listeners = Listeners(self._where)
        self._reset_state()

    # ----- lifecycle -----
    def _reset_state(self) -> None:
        self._sample: LeaderSample | None = None
        self._targets: tuple[int, str, tuple[np.ndarray, int]] | None = None
        self._turns: np.ndarray | None = None
        self._prev_raw: list[int] | None = None
        self._wraps: list[int] = [0] * len(self.ids)  # whole int32 wrap-arounds seen per servo, x 2**32
        self._error: DynamixelError | None = None
        self._reads = 0
        self._failures = 0
        self._consecutive = 0
        self._failures_by_id = dict.fromkeys(self.ids, 0)
        self._failures_by_kind: dict[str, int] = {}
        self._streak_ids: set[int] = set()
        self._last_good_s = time.monotonic()
        self._window_start = time.monotonic()
        self._window_reads = 0
        self._rate_hz = 0.0
        self._reader_cpu_s = 0.0

    @property
    def connected(self) -> bool:
        return self._port is not None

    @property
    def port_name(self) -> str:
        return self.config.port if self._serial is None else f"{self.config.port} (injected serial)"

    def _where(self) -> str:
        return f"Dynamixel leader on {self.port_name} at {self._baudrate} baud"

    def connect(self, start_reader: bool = True) -> None:
        """Open the port, ping every servo, set torque off and the return delay, start `leader-reader`."""
        if self._port is not None:
            return
        self._reset_state()
        self._baudrate = self.config.baudrate
        latency = self.config.latency_timer_ms
        if latency is None:
            latency = SDK_LATENCY_TIMER_MS
            if self._serial is None:
                measured = read_latency_timer(self.config.port)
                if measured is not None:
                    latency = float(measured)
                    if measured > 1:
                        log.warning(
                            "USB latency timer of %s is %d ms: reads will be slow; set it to 1 ms (docs/hardware.md)",
                            self.config.port,
                            measured,
                        )
        port = _LeaderPortHandler(self.config.port, self._serial, latency, self.config.serial_read_timeout_s)
        port.baudrate = self._baudrate  # the rate openPort() opens at
        try:
            port.openPort()
        except _IO_ERRORS as e:
            raise LeaderNotFoundError(
                f"cannot open the U2D2 serial port {self.port_name} ({e}): check the USB cable and the port name "
                "(ls /dev/serial/by-id/), and that no other program holds it"
            ) from None
        self._port = port
        try:
            self._ping_all()
            if self.config.change_baudrate_to is not None and self.config.change_baudrate_to != self._baudrate:
                self._change_baudrate(self.config.change_baudrate_to)
            self._configure()
            self._gsr = GroupSyncRead(port, self._ph, dxp.ADDR_PRESENT_POSITION, dxp.LEN_PRESENT_POSITION)
            for dxl_id in self.ids:
                self._gsr.addParam(dxl_id)
        except BaseException:
            self._close_port()
            raise
        self._last_good_s = time.monotonic()
        log.info(
            "%s: %d servos (%s)",
            self._where(),
            len(self.ids),
            ", ".join(f"{i}: {dxp.model_name(m)}" for i, m in self.models.items()),
        )
        if start_reader:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="leader-reader", daemon=True)
            self._thread.start()

    def disconnect(self) -> None:
        """Stop the reader and close the port; the last sample and counters stay readable."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=5.0)
            if thread.is_alive():
                log.error("leader-reader did not stop within 5 s")
        self._close_port()

    def _close_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.closePort()
            except (*_IO_ERRORS, AttributeError):
                pass  # an unplugged port may fail to close; it is gone either way

    def __enter__(self) -> DynamixelLeader:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    # ----- connect-time transactions -----
    def _io(self, fn, *args):
        """One SDK transaction under the I/O lock; I/O-level failures become LeaderDisconnectedError."""
        port = self._port
        if port is None:
            raise DynamixelError(f"{self._where()} is not connected: call connect() first")
        with self._io_lock:
            try:
                return fn(port, *args)
            except _IO_ERRORS as e:
                port.is_using = False
                raise LeaderDisconnectedError(
                    f"{self._where()}: serial I/O failed ({e}): check the U2D2's USB cable and power; "
                    "then disconnect() and connect() again"
                ) from None

    def ping(self, dxl_id: int, retries: int = 1) -> int | None:
        """Model number of servo `dxl_id`, or None if it does not answer `retries` pings."""
        for _ in range(retries):
            model, result, _error = self._io(self._ph.ping, dxl_id)
            if result == COMM_SUCCESS:
                return int(model)
        return None

    def _ping_all(self) -> None:
        self.models = {}
        missing = []
        for dxl_id in self.ids:
            model = self.ping(dxl_id, self.config.connect_retries)
            if model is None:
                missing.append(dxl_id)
            else:
                self.models[dxl_id] = model
                if model not in dxp.MODEL_NAMES:
                    log.warning("%s: ID %d is an unexpected model %s", self._where(), dxl_id, dxp.model_name(model))
        if missing:
            answered = ", ".join(f"{i} {dxp.model_name(m)}" for i, m in self.models.items()) or "none"
            hint = (
                "check the baud rate (factory default 57600) and that the chain is powered"
                if not self.models
                else "check those servos' IDs and the cable into each"
            )
            raise LeaderNotFoundError(
                f"{self._where()}: IDs {missing} did not answer a ping (answered: {answered}): {hint}"
            )

    def _write1(self, dxl_id: int, address: int, value: int, what: str) -> None:
        for _ in range(self.config.connect_retries):
            result, error = self._io(self._ph.write1ByteTxRx, dxl_id, address, value)
            if result == COMM_SUCCESS and not error:
                return
        if result != COMM_SUCCESS or error:
            reason = self._ph.getRxPacketError(error) if result == COMM_SUCCESS else self._ph.getTxRxResult(result)
            raise DynamixelError(f"{self._where()}: setting {what} of ID {dxl_id} failed ({reason}): check that servo")

    def _configure(self) -> None:
        for dxl_id in self.ids:
            # A passive leader: torque off (which also unlocks the EEPROM for the return delay below).
            self._write1(dxl_id, dxp.ADDR_TORQUE_ENABLE, 0, "Torque Enable")
            if self.config.return_delay_time is not None:
                for _ in range(self.config.connect_retries):
                    value, result, error = self._io(self._ph.read1ByteTxRx, dxl_id, dxp.ADDR_RETURN_DELAY_TIME)
                    if result == COMM_SUCCESS:
                        break
                # Write only a changed value: EEPROM cells wear out.
                if result != COMM_SUCCESS or error or value != self.config.return_delay_time:
                    self._write1(dxl_id, dxp.ADDR_RETURN_DELAY_TIME, self.config.return_delay_time, "Return Delay Time")

    def _change_baudrate(self, baudrate: int) -> None:
        code = dxp.baud_code(baudrate)
        for dxl_id in self.ids:
            self._write1(dxl_id, dxp.ADDR_TORQUE_ENABLE, 0, "Torque Enable")
            self._write1(dxl_id, dxp.ADDR_BAUD_RATE, code, f"Baud Rate {baudrate}")
        log.warning(
            "%s: servos %s set to %d baud; use --baudrate=%d from now on", self._where(), self.ids, baudrate, baudrate
        )
        self._io(lambda port: port.setBaudRate(baudrate))
        self._baudrate = baudrate
        self._ping_all()

    # ----- reading -----
    def _decode(self) -> list[int] | None:
        """Present Position of every servo (signed 32-bit), or None if a reply's data has the wrong length."""
        data = self._gsr.data_dict
        out = []
        for dxl_id in self.ids:
            d = data.get(dxl_id)
            if d is None or len(d) != dxp.LEN_PRESENT_POSITION:
                return None
            out.append(int.from_bytes(bytes(d), "little", signed=True))
        return out

    def _failing_id(self) -> int | None:
        # GroupSyncRead stops at the first servo whose reply failed and leaves its data empty.
        data = self._gsr.data_dict
        for dxl_id in self.ids:
            d = data.get(dxl_id)
            if d is None or len(d) != dxp.LEN_PRESENT_POSITION:
                return dxl_id
        return None

    def _step(self) -> LeaderSample | None:
        """One sync read: publish a new sample, or count the failure (raising once it is fatal)."""
        t0 = time.monotonic_ns()
        result = self._io(lambda _port: self._gsr.txRxPacket())
        t1 = time.monotonic_ns()
        raw = self._decode() if result == COMM_SUCCESS else None
        now_s = t1 * 1e-9
        if raw is None:
            kind = _RESULT_KINDS.get(result, "bad_data" if result == COMM_SUCCESS else f"result_{result}")
            self._count_failure(kind, self._failing_id())
            self._tick_rate(now_s)
            if self._consecutive >= self.config.max_consecutive_failures or (
                time.monotonic() - self._last_good_s > self.config.max_stale_s
            ):
                raise self._read_error()
            return None
        prev, self._prev_raw = self._prev_raw, raw
        if prev is not None:
            # Present Position is signed 32-bit: a jump of more than half its range is a wrap-around.
            for k, (r, p) in enumerate(zip(raw, prev)):
                if r - p > _INT32_HALF:
                    self._wraps[k] -= _INT32_SPAN
                elif p - r > _INT32_HALF:
                    self._wraps[k] += _INT32_SPAN
        if any(self._wraps):
            raw = [r + w for r, w in zip(raw, self._wraps)]
        counts = np.array(raw, dtype=np.int64)
        angles = counts * dxp.RAD_PER_COUNT
        counts.setflags(write=False)
        angles.setflags(write=False)
        self._reads += 1
        sample = LeaderSample(angles=angles, counts=counts, timestamp_ns=(t0 + t1) // 2, seq=self._reads)
        self._sample = sample
        if self._listeners.fns:
            self._listeners.notify(sample)
        self._consecutive = 0
        self._streak_ids.clear()
        self._last_good_s = now_s
        self._window_reads += 1
        self._tick_rate(now_s)
        return sample

    def _count_failure(self, kind: str, dxl_id: int | None) -> None:
        self._failures += 1
        self._consecutive += 1
        self._failures_by_kind[kind] = self._failures_by_kind.get(kind, 0) + 1
        if dxl_id is not None:
            self._failures_by_id[dxl_id] += 1
            self._streak_ids.add(dxl_id)

    def _tick_rate(self, now_s: float) -> None:
        elapsed = now_s - self._window_start
        if elapsed >= 0.5:
            self._rate_hz = self._window_reads / elapsed
            self._window_start, self._window_reads = now_s, 0

    def _read_error(self) -> LeaderReadError:
        kinds = ", ".join(f"{k} {n}" for k, n in sorted(self._failures_by_kind.items()))
        # Ask each servo directly which ones are gone: the sync read only names the first failing one.
        silent = [i for i in self.ids if self.ping(i, retries=2) is None]
        failing = tuple(silent or sorted(self._streak_ids))
        if silent:
            hint = f"IDs {silent} do not answer a ping: check the cable into ID {silent[0]} and the chain's power"
        else:
            hint = f"replies from IDs {failing} were late or corrupted: check the cabling, baud rate and latency timer"
        return LeaderReadError(
            f"{self._where()}: {self._consecutive} sync reads in a row failed ({kinds} since connect); {hint}",
            port=self.config.port,
            failing_ids=failing,
        )

    def read_once(self) -> LeaderSample | None:
        """One sync read in the caller's thread (reader not running): the new sample, or None on a counted failure.

        Raises the typed fatal errors (LeaderReadError, LeaderDisconnectedError) instead of storing them.
        """
        if self._thread is not None and self._thread.is_alive():
            raise DynamixelError("read_once() while leader-reader runs: use latest()")
        if self._gsr is None or self._port is None:
            raise DynamixelError(f"{self._where()} is not connected: call connect() first")
        return self._step()

    def _run(self) -> None:
        period = 1.0 / self.config.read_hz if self.config.read_hz > 0 else 0.0
        cpu0 = time.thread_time()
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self._step()
            except DynamixelError as e:
                self._fail(e)
                return
            except Exception as e:  # the reader must never die silently or take the process down
                log.exception("leader-reader: unexpected error")
                self._fail(DynamixelError(f"{self._where()}: leader-reader stopped on {type(e).__name__}: {e}"))
                return
            finally:
                self._reader_cpu_s = time.thread_time() - cpu0
            if period:
                next_t += period
                delay = next_t - time.monotonic()
                if delay > 0:
                    self._stop.wait(delay)
                elif delay < -period:
                    next_t = time.monotonic()  # fell behind: do not burst to catch up

    def _fail(self, error: DynamixelError) -> None:
        self._error = error
        log.error("leader-reader stopped: %s", error)

    # ----- listeners -----
    def add_sample_listener(self, fn: Callable[[LeaderSample], None]) -> None:
        """Call fn(sample) on leader-reader right after each new sample is published (read_once(): on its caller).

        Listeners run in the order added and must be quick (they delay the next read); one that raises is
        counted in health()["listener_errors"] and logged once, never stopping the reader.
        """
        self._listeners.add(fn)

    def remove_sample_listener(self, fn: Callable[[LeaderSample], None]) -> None:
        """Stop calling fn (its earliest registration); a no-op if it is not registered."""
        self._listeners.remove(fn)

    # ----- outputs -----
    def latest(self) -> LeaderSample | None:
        """The newest complete sample (None before the first good read); stale after a fatal error, see error()."""
        return self._sample

    def error(self) -> DynamixelError | None:
        """The fatal error that stopped leader-reader, else None."""
        return self._error

    def check(self) -> None:
        """Raise the reader's fatal error, if any."""
        if self._error is not None:
            raise self._error

    @property
    def calibration(self) -> LeaderCalibration | None:
        return self._calibration

    def set_calibration(self, calibration: LeaderCalibration | None) -> None:
        """Use this leader->follower mapping from now on (None: follower_targets() returns None)."""
        if calibration is not None:
            calibration.check_profile(self.profile, source=f"leader calibration {calibration.id}")
            if calibration.servo_ids and tuple(calibration.servo_ids) != self.ids:
                raise LeaderCalibrationError(
                    f"leader calibration {calibration.id} was made for servo IDs {list(calibration.servo_ids)}, "
                    f"this leader uses {list(self.ids)}: re-run tasa-calibrate"
                )
        self._calibration = calibration
        self._turns = None
        self._targets = None

    def follower_targets(self) -> tuple[np.ndarray, int] | None:
        """(follower joint targets (n_joints) rad, clipped to the profile's limits; sample timestamp_ns), or None.

        None until a calibration is set and a sample exists.
        """
        cal, sample = self._calibration, self._sample
        if cal is None or sample is None:
            return None
        cached = self._targets
        if cached is not None and cached[0] == sample.seq and cached[1] == cal.id:
            return cached[2]
        turns = self._turns
        if turns is None:
            turns = np.zeros(len(self.ids))
            if self.config.resolve_turns:
                turns = cal.resolve_turns(sample.angles, self.profile.joint_limits)
                if np.any(turns):
                    log.info("leader turns resolved at connect (rad): %s", np.round(turns, 3).tolist())
            self._turns = turns
        q = self.profile.clip_to_limits(cal.to_follower(sample.angles + turns))
        q.setflags(write=False)
        out = (q, sample.timestamp_ns)
        self._targets = (sample.seq, cal.id, out)
        return out

    def health(self) -> dict:
        """A snapshot of the reader's figures (rate, sample age, counters, the fatal error if any)."""
        now_s = time.monotonic()
        sample = self._sample
        rate = self._rate_hz if now_s - self._window_start < 2.0 else 0.0
        return {
            "port": self.port_name,
            "baudrate": self._baudrate,
            "connected": self.connected,
            # a fatal error means the reader is done even while its thread is still unwinding
            "reading": self._error is None and self._thread is not None and self._thread.is_alive(),
            "rate_hz": rate,
            "age_s": None if sample is None else max(0.0, now_s - sample.timestamp_ns * 1e-9),
            "seq": 0 if sample is None else sample.seq,
            "reads": self._reads,
            "failures": self._failures,
            "consecutive_failures": self._consecutive,
            "failures_by_id": dict(self._failures_by_id),
            "failures_by_kind": dict(self._failures_by_kind),
            "reader_cpu_s": self._reader_cpu_s,
            "calibration_id": None if self._calibration is None else self._calibration.id,
            "error": None if self._error is None else str(self._error),
            **self._listeners.health(),
        }
