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

Transport seam (`port.py`): any pyserial-like object (`serial=`, see `SerialLike`) injected into the SDK's
PortHandler; a real `serial.Serial` on `config.port` otherwise. The config and the typed errors are in
`config.py`. Facts: ../shared/reference/hardware.md section 2.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt
from dynamixel_sdk import COMM_SUCCESS, GroupSyncRead, PacketHandler

from tasa_data.drivers.dynamixel import protocol as dxp
from tasa_data.drivers.dynamixel.calibration import LeaderCalibration, LeaderCalibrationError, calibrate
from tasa_data.drivers.dynamixel.config import (
    DynamixelConfigError,
    DynamixelLeaderConfig,
    LeaderDisconnectedError,
    LeaderNotFoundError,
    LeaderReadError,
)
from tasa_data.drivers.dynamixel.port import (
    IO_ERRORS,
    SDK_LATENCY_TIMER_MS,
    LeaderPortHandler,
    SerialLike,
    check_serial,
    latency_allowance,
    read_latency_timer,
)
from tasa_data.drivers.dynamixel.protocol import DynamixelError
from tasa_data.drivers.listeners import Listeners
from tasa_data.hand import DEFAULT_PROFILE, HandProfile

__all__ = [
    "FAILURE_KINDS",
    "SDK_LATENCY_TIMER_MS",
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
    "SerialLike",
    "calibrate",
    "read_latency_timer",
]

log = logging.getLogger(__name__)

PROTOCOL_VERSION = 2.0
# A numpy scalar, so counts * it is typed float64 (as fast as the Python float).
_RAD_PER_COUNT = np.float64(dxp.RAD_PER_COUNT)
_INT32_HALF = 1 << 31
_INT32_SPAN = 1 << 32
# dynamixel-sdk's COMM_* results, by the name health()["failures_by_kind"] counts them under.
_RESULT_KINDS = {
    -3001: "timeout",  # COMM_RX_TIMEOUT: no status packet (a missing or silent servo)
    -3002: "corrupt",  # COMM_RX_CORRUPT: a status packet with a bad CRC or cut short
    -1000: "port_busy",  # COMM_PORT_BUSY
    -1001: "tx_fail",  # COMM_TX_FAIL: the serial object wrote fewer bytes than asked
    -1002: "rx_fail",  # COMM_RX_FAIL
    -2000: "tx_error",  # COMM_TX_ERROR: an instruction packet the SDK could not build
    -3000: "rx_waiting",  # COMM_RX_WAITING
    -9000: "not_available",  # COMM_NOT_AVAILABLE
}
# Every kind a failed read is counted under: the SDK's results, a reply whose data has the wrong length
# ("bad_data"), and any result code the SDK adds later ("other").
FAILURE_KINDS: tuple[str, ...] = (*_RESULT_KINDS.values(), "bad_data", "other")

# What closing a port may raise: I/O errors, or AttributeError from an SDK port whose serial never opened.
_CLOSE_ERRORS: tuple[type[Exception], ...] = (*IO_ERRORS, AttributeError)

_T = TypeVar("_T")


@dataclass(frozen=True)
class LeaderSample:
    """One complete sync read of the leader: every joint from the same read."""

    angles: npt.NDArray[np.float64]  # (n_joints,): leader joint angles, rad (counts * 2 pi / 4096)
    counts: npt.NDArray[np.int64]  # (n_joints,): Present Position, multi-turn, unwrapped past int32
    timestamp_ns: int  # time.monotonic_ns() at the middle of the read
    seq: int  # 1, 2, ... per good read since connect


class DynamixelLeader:
    """The leader arm: connect, read in the background, map to follower targets; see the module docstring."""

    def __init__(
        self, config: DynamixelLeaderConfig, serial: SerialLike | None = None, profile: HandProfile = DEFAULT_PROFILE
    ) -> None:
        self.config = config
        self.profile = profile
        self.ids = config.resolved_ids(profile)
        if serial is not None:
            check_serial(serial)
        self._serial = serial
        self._calibration: LeaderCalibration | None = None
        if config.calibration_path:
            self.set_calibration(LeaderCalibration.load(config.calibration_path, profile))
        self._port: LeaderPortHandler | None = None
        self._ph = PacketHandler(PROTOCOL_VERSION)
        self._gsr: GroupSyncRead | None = None
        # The latency allowance (ms) the SDK's packet timeout uses, and where it came from (see port.py).
        self.latency_timer_ms, self.latency_source = latency_allowance(config, injected=serial is not None)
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
        self._targets: tuple[int, str, tuple[npt.NDArray[np.float64], int]] | None = None
        self._turns: npt.NDArray[np.float64] | None = None
        self._prev_raw: list[int] | None = None
        self._wraps: list[int] = [0] * len(self.ids)  # whole int32 wrap-arounds seen per servo, x 2**32
        self._error: DynamixelError | None = None
        self._reads = 0
        self._failures = 0
        self._consecutive = 0
        self._failures_by_id = dict.fromkeys(self.ids, 0)
        self._failures_by_kind = dict.fromkeys(FAILURE_KINDS, 0)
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
        if self._serial is None:
            # Read the FTDI timer at each connect: it resets to 16 ms when the U2D2 is replugged.
            self.latency_timer_ms, self.latency_source = latency_allowance(self.config, injected=False)
            if self.latency_source != "config" and self.latency_timer_ms > 1:
                log.log(
                    logging.WARNING if self.latency_source == "sysfs" else logging.INFO,
                    "USB latency timer of %s is %g ms (%s): reads will be slow and each missing reply costs %g ms; "
                    "set it to 1 ms (docs/hardware.md)",
                    self.config.port,
                    self.latency_timer_ms,
                    "from sysfs" if self.latency_source == "sysfs" else "assumed: the FTDI default, sysfs unreadable",
                    2 * self.latency_timer_ms + 2,
                )
        port = LeaderPortHandler(
            self.config.port, self._serial, self.latency_timer_ms, self.config.serial_read_timeout_s
        )
        port.baudrate = self._baudrate  # the rate openPort() opens at
        try:
            port.openPort()
        except IO_ERRORS as e:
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
            except _CLOSE_ERRORS:
                pass  # an unplugged port may fail to close; it is gone either way

    def __enter__(self) -> DynamixelLeader:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.disconnect()

    # ----- connect-time transactions -----
    def _io(self, fn: Callable[..., _T], *args: object) -> _T:
        """One SDK transaction `fn(port, *args)` under the I/O lock; I/O failures become LeaderDisconnectedError."""
        port = self._port
        if port is None:
            raise DynamixelError(f"{self._where()} is not connected: call connect() first")
        with self._io_lock:
            try:
                return fn(port, *args)
            except IO_ERRORS as e:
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
        result, error = COMM_SUCCESS, 0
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
                value, result, error = None, COMM_SUCCESS, 0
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
        self._io(LeaderPortHandler.setBaudRate, baudrate)
        self._baudrate = baudrate
        self._ping_all()

    # ----- reading -----
    def _decode(self, gsr: GroupSyncRead) -> list[int] | None:
        """Present Position of every servo (signed 32-bit), or None if a reply's data has the wrong length."""
        data = gsr.data_dict
        out = []
        for dxl_id in self.ids:
            d = data.get(dxl_id)
            if d is None or len(d) != dxp.LEN_PRESENT_POSITION:
                return None
            out.append(int.from_bytes(bytes(d), "little", signed=True))
        return out

    def _failing_id(self, gsr: GroupSyncRead) -> int | None:
        # GroupSyncRead stops at the first servo whose reply failed and leaves its data empty.
        data = gsr.data_dict
        for dxl_id in self.ids:
            d = data.get(dxl_id)
            if d is None or len(d) != dxp.LEN_PRESENT_POSITION:
                return dxl_id
        return None

    def _step(self) -> LeaderSample | None:
        """One sync read: publish a new sample, or count the failure (raising once it is fatal)."""
        gsr = self._gsr
        if gsr is None:
            raise DynamixelError(f"{self._where()} is not connected: call connect() first")
        t0 = time.monotonic_ns()
        result = self._io(_sync_read, gsr)
        t1 = time.monotonic_ns()
        raw = self._decode(gsr) if result == COMM_SUCCESS else None
        now_s = t1 * 1e-9
        if raw is None:
            kind = "bad_data" if result == COMM_SUCCESS else _RESULT_KINDS.get(result, "other")
            self._count_failure(kind, self._failing_id(gsr))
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
        angles = counts * _RAD_PER_COUNT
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
        self._failures_by_kind[kind] += 1
        if dxl_id is not None:
            self._failures_by_id[dxl_id] += 1
            self._streak_ids.add(dxl_id)

    def _tick_rate(self, now_s: float) -> None:
        elapsed = now_s - self._window_start
        if elapsed >= 0.5:
            self._rate_hz = self._window_reads / elapsed
            self._window_start, self._window_reads = now_s, 0

    def _read_error(self) -> LeaderReadError:
        kinds = ", ".join(f"{k} {n}" for k, n in sorted(self._failures_by_kind.items()) if n)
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

    def follower_targets(self) -> tuple[npt.NDArray[np.float64], int] | None:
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

    def health(self) -> dict[str, Any]:
        """A snapshot of the reader's figures (rate, sample age, counters, the fatal error if any)."""
        now_s = time.monotonic()
        sample = self._sample
        rate = self._rate_hz if now_s - self._window_start < 2.0 else 0.0
        return {
            "port": self.port_name,
            "baudrate": self._baudrate,
            "latency_timer_ms": self.latency_timer_ms,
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


def _sync_read(port: LeaderPortHandler, gsr: GroupSyncRead) -> int:
    """One GroupSyncRead transaction (for `DynamixelLeader._io`): the SDK's COMM_* result."""
    result: int = gsr.txRxPacket()
    return result
