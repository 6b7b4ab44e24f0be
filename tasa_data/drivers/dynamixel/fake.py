"""A fake Dynamixel servo chain behind a fake serial object: Protocol 2.0 at the wire, for the leader driver's tests.

`FakeDynamixelChain(ids)` models servos on one bus (XL330 by default): each has a control table (model
number, baud rate, return delay, drive and operating mode, torque enable, signed 32-bit Present
Position). Its `.serial()` object has the part of pyserial's API that dynamixel-sdk touches (`read`,
`write`, `in_waiting`, `reset_input_buffer`, `flush`, `close`, `open`, `baudrate`, `timeout`, `is_open`),
so the SDK's real PortHandler/PacketHandler/GroupSyncRead run against it. Instruction packets are
parsed with CRC check and byte stuffing; PING, READ, WRITE, SYNC_READ and SYNC_WRITE get status
packets in request order, each available after realistic wire time and return delay.

The simulated world drives the positions with `set_position_source(fn)`; faults are plain attributes
(`missing_ids`, `drop_rate`, `corrupt_rate`, `delay_s`) and `disconnect()` (a pulled USB cable).
"""

from __future__ import annotations

import errno
import random
import threading
import time
from collections.abc import Callable, Iterable, Sequence

import serial

from tasa_data.drivers.dynamixel import protocol as dxp

# Control table size modelled (covers every address the leader driver uses).
TABLE_SIZE = 256
# Addresses that are read-only in the fake: model/firmware info and ID (an ID change is not modelled),
# and the present-value block.
_READ_ONLY = set(range(0, dxp.ADDR_ID + 1)) | set(range(120, TABLE_SIZE))
FIRMWARE_VERSION = 52
FACTORY_BAUD_CODE = 1  # 57600
FACTORY_RETURN_DELAY = 250  # x 2 us
POSITION_MODE = 3

PositionSource = Callable[[float], Sequence[int]]


class _Servo:
    """One servo's control table."""

    def __init__(self, dxl_id: int, model_number: int) -> None:
        self.id = dxl_id
        self.table = bytearray(TABLE_SIZE)
        self.table[dxp.ADDR_MODEL_NUMBER : dxp.ADDR_MODEL_NUMBER + 2] = model_number.to_bytes(2, "little")
        self.table[dxp.ADDR_FIRMWARE_VERSION] = FIRMWARE_VERSION
        self.table[dxp.ADDR_ID] = dxl_id
        self.table[dxp.ADDR_BAUD_RATE] = FACTORY_BAUD_CODE
        self.table[dxp.ADDR_RETURN_DELAY_TIME] = FACTORY_RETURN_DELAY
        self.table[dxp.ADDR_OPERATING_MODE] = POSITION_MODE
        self.position = 0

    @property
    def model_number(self) -> int:
        return int.from_bytes(self.table[0:2], "little")

    @property
    def torque_on(self) -> bool:
        return bool(self.table[dxp.ADDR_TORQUE_ENABLE])

    @property
    def return_delay_s(self) -> float:
        return self.table[dxp.ADDR_RETURN_DELAY_TIME] * dxp.RETURN_DELAY_UNIT_S

    def read(self, address: int, length: int) -> tuple[int, bytes]:
        if length <= 0 or address + length > TABLE_SIZE:
            return dxp.ERR_ACCESS, b""
        pos = dxp.ADDR_PRESENT_POSITION
        self.table[pos : pos + 4] = dxp.to_int32(self.position).to_bytes(4, "little", signed=True)
        return dxp.ERR_NONE, bytes(self.table[address : address + length])

    def write(self, address: int, data: bytes) -> int:
        end = address + len(data)
        if not data or end > TABLE_SIZE or any(a in _READ_ONLY for a in range(address, end)):
            return dxp.ERR_ACCESS
        if address < dxp.EEPROM_END and self.torque_on:
            return dxp.ERR_ACCESS  # EEPROM is locked while torque is on
        if address <= dxp.ADDR_BAUD_RATE < end and data[dxp.ADDR_BAUD_RATE - address] not in dxp.BAUD_RATE_CODES:
            return dxp.ERR_DATA_RANGE
        self.table[address:end] = data
        if address <= dxp.ADDR_TORQUE_ENABLE < end and self.torque_on:
            if self.table[dxp.ADDR_OPERATING_MODE] == POSITION_MODE:
                # In position mode the servo folds Present Position into one turn when torque comes on.
                self.position %= dxp.COUNTS_PER_TURN
        return dxp.ERR_NONE


class FakeDynamixelChain:
    """A chain of Protocol 2.0 servos on one fake bus; see the module docstring.

    ids: servo IDs on the bus (any order; replies follow the request's order).
    model_number: what every servo reports (1200 XL330-M288, 1020 XM430-W350, ...).
    seed: seeds the fault draws (drop_rate, corrupt_rate), so a faulty run is reproducible.
    baudrate: None means the servos answer at whatever rate the port is opened with; an int makes them
        listen only at that rate (and follow Baud Rate writes), as real servos do.
    realtime: replies become readable after their wire time and return delay; False makes them
        readable at once (benchmarks of host overhead).
    """

    def __init__(
        self,
        ids: Iterable[int],
        model_number: int = 1200,
        seed: int = 0,
        baudrate: int | None = None,
        realtime: bool = True,
    ) -> None:
        ids = tuple(int(i) for i in ids)
        if len(set(ids)) != len(ids) or any(not 0 <= i <= dxp.MAX_ID for i in ids):
            raise ValueError(f"fake Dynamixel chain ids {ids} must be distinct, 0..{dxp.MAX_ID}")
        self.ids = ids
        self._servos = {i: _Servo(i, model_number) for i in ids}
        if baudrate is not None:
            code = dxp.baud_code(baudrate)
            for s in self._servos.values():
                s.table[dxp.ADDR_BAUD_RATE] = code
        self._strict_baud = baudrate is not None
        self.realtime = realtime
        # Fault knobs (plain attributes, change them at any time).
        self.missing_ids: set[int] = set()
        self.drop_rate = 0.0
        self.corrupt_rate = 0.0
        self.delay_s = 0.0
        self._rng = random.Random(seed)
        self._source: PositionSource | None = None
        self._cond = threading.Condition()
        self._parser = dxp.PacketParser()
        self._rx: list[tuple[float, bytes]] = []  # (readable at, bytes), in order
        self._busy_until = 0.0
        self._disconnected = False
        self._serial = FakeDynamixelSerial(self)
        self.instructions: dict[str, int] = {}  # instruction name -> count answered or applied
        self.replies_dropped = 0
        self.replies_corrupted = 0

    # ----- hooks for tests and the simulated world -----
    def serial(self) -> FakeDynamixelSerial:
        """The fake serial object to pass as `DynamixelLeader(config, serial=...)` (one per chain)."""
        return self._serial

    def set_position_source(self, fn: PositionSource | None) -> None:
        """Drive Present Position from `fn(t_monotonic_s) -> counts, one per id in chain order`."""
        with self._cond:
            self._source = fn

    def set_positions(self, counts: Sequence[int]) -> None:
        """Set every servo's Present Position (counts, one per id in chain order); clears a position source."""
        counts = list(counts)
        if len(counts) != len(self.ids):
            raise ValueError(f"expected {len(self.ids)} counts (one per id {self.ids}), got {len(counts)}")
        with self._cond:
            self._source = None
            for i, c in zip(self.ids, counts):
                self._servos[i].position = int(c)

    def positions(self) -> list[int]:
        """Current Present Position of every servo (chain order)."""
        with self._cond:
            self._refresh_positions(time.monotonic())
            return [self._servos[i].position for i in self.ids]

    def register(self, dxl_id: int, address: int, length: int = 1) -> int:
        """A control-table value (little-endian, unsigned), for tests."""
        with self._cond:
            return int.from_bytes(self._servos[dxl_id].table[address : address + length], "little")

    def set_register(self, dxl_id: int, address: int, value: int, length: int = 1) -> None:
        """Poke a control-table value directly (no protocol, no checks), for tests."""
        with self._cond:
            self._servos[dxl_id].table[address : address + length] = int(value).to_bytes(length, "little")

    @property
    def parser(self) -> dxp.PacketParser:
        """The instruction parser (its counters show rejected bytes and packets)."""
        return self._parser

    def disconnect(self) -> None:
        """Pull the USB cable: every later I/O on the serial object raises as pyserial does."""
        with self._cond:
            self._disconnected = True
            self._rx.clear()
            self._cond.notify_all()

    @property
    def disconnected(self) -> bool:
        return self._disconnected

    # ----- bus model -----
    def _refresh_positions(self, t: float) -> None:
        if self._source is None:
            return
        counts = list(self._source(t))
        if len(counts) != len(self.ids):
            raise ValueError(f"position source returned {len(counts)} counts, expected {len(self.ids)}")
        for i, c in zip(self.ids, counts):
            self._servos[i].position = int(c)

    def _wire_s(self, n_bytes: int) -> float:
        return n_bytes * 10.0 / self._serial.baudrate if self.realtime else 0.0

    def _hears(self, servo: _Servo) -> bool:
        if servo.id in self.missing_ids:
            return False
        return not self._strict_baud or dxp.BAUD_RATE_CODES[servo.table[dxp.ADDR_BAUD_RATE]] == self._serial.baudrate

    def _count(self, name: str) -> None:
        self.instructions[name] = self.instructions.get(name, 0) + 1

    def _receive(self, data: bytes) -> None:
        """Bytes from the host: parse, answer; called with the lock held."""
        now = time.monotonic()
        t = max(now, self._busy_until) + self._wire_s(len(data))
        packets = self._parser.feed(data)
        replies: list[tuple[_Servo, bytes]] = []
        for dxl_id in self._parser.take_crc_failures():
            servo = self._servos.get(dxl_id)
            if servo is not None and self._hears(servo):
                replies.append((servo, dxp.build_status(dxl_id, dxp.ERR_CRC)))
        if packets:
            self._refresh_positions(now)
        for pkt in packets:
            replies.extend(self._handle(pkt))
        if not replies:
            return
        t += self.delay_s
        for servo, status in replies:
            t += (servo.return_delay_s if self.realtime else 0.0) + self._wire_s(len(status))
            if self.drop_rate and self._rng.random() < self.drop_rate:
                self.replies_dropped += 1
                continue
            if self.corrupt_rate and self._rng.random() < self.corrupt_rate:
                status = status[:-2] + bytes([status[-2] ^ 0xFF, status[-1]])
                self.replies_corrupted += 1
            self._rx.append((t, status))
        self._busy_until = t
        self._cond.notify_all()

    def _handle(self, pkt: dxp.Packet) -> list[tuple[_Servo, bytes]]:
        """Apply one instruction; return the status replies it causes, in order."""
        p = pkt.params
        broadcast = pkt.id == dxp.BROADCAST_ID
        targets = [s for s in self._servos.values() if self._hears(s)] if broadcast else []
        if not broadcast:
            servo = self._servos.get(pkt.id)
            if servo is None or not self._hears(servo):
                return []
            targets = [servo]
        out: list[tuple[_Servo, bytes]] = []
        if pkt.instruction == dxp.INST_PING:
            self._count("ping")
            for s in sorted(targets, key=lambda s: s.id):
                out.append((s, dxp.build_status(s.id, 0, s.table[0:2] + bytes([s.table[dxp.ADDR_FIRMWARE_VERSION]]))))
        elif pkt.instruction == dxp.INST_READ:
            if broadcast:
                return []
            self._count("read")
            s = targets[0]
            if len(p) != 4:
                return [(s, dxp.build_status(s.id, dxp.ERR_DATA_LENGTH))]
            err, data = s.read(int.from_bytes(p[0:2], "little"), int.from_bytes(p[2:4], "little"))
            out.append((s, dxp.build_status(s.id, err, data)))
        elif pkt.instruction == dxp.INST_WRITE:
            self._count("write")
            if len(p) < 3:
                return [] if broadcast else [(targets[0], dxp.build_status(targets[0].id, dxp.ERR_DATA_LENGTH))]
            address = int.from_bytes(p[0:2], "little")
            for s in targets:
                err = self._write(s, address, p[2:])
                if not broadcast:
                    out.append((s, dxp.build_status(s.id, err)))
        elif pkt.instruction == dxp.INST_SYNC_READ:
            if not broadcast or len(p) < 5:
                return []
            self._count("sync_read")
            address, length = int.from_bytes(p[0:2], "little"), int.from_bytes(p[2:4], "little")
            for dxl_id in p[4:]:
                member = self._servos.get(dxl_id)
                if member is not None and self._hears(member):
                    err, data = member.read(address, length)
                    out.append((member, dxp.build_status(member.id, err, data)))
        elif pkt.instruction == dxp.INST_SYNC_WRITE:
            if not broadcast or len(p) < 5:
                return []
            address, length = int.from_bytes(p[0:2], "little"), int.from_bytes(p[2:4], "little")
            block = p[4:]
            if length <= 0 or len(block) % (1 + length):
                return []
            self._count("sync_write")
            for k in range(0, len(block), 1 + length):
                member = self._servos.get(block[k])
                if member is not None and self._hears(member):
                    self._write(member, address, block[k + 1 : k + 1 + length])
        elif not broadcast:
            self._count("unknown")
            out.append((targets[0], dxp.build_status(targets[0].id, dxp.ERR_INSTRUCTION)))
        return out

    def _write(self, servo: _Servo, address: int, data: bytes) -> int:
        err = servo.write(address, data)
        pos = dxp.ADDR_GOAL_POSITION
        if err == dxp.ERR_NONE and address <= pos and address + len(data) >= pos + 4 and servo.torque_on:
            # A torqued servo reaches its goal at once (the leader never does this; it keeps the model honest).
            servo.position = int.from_bytes(servo.table[pos : pos + 4], "little", signed=True)
        return err

    # ----- serial side (called by FakeDynamixelSerial) -----
    def _check_connected(self, what: str) -> None:
        if self._disconnected:
            if what == "in_waiting":
                raise OSError(errno.EIO, "Input/output error")
            if what == "read":
                raise serial.SerialException(
                    "device reports readiness to read but returned no data "
                    "(device disconnected or multiple access on port?)"
                )
            raise serial.SerialException(f"{what} failed: [Errno {errno.EIO}] Input/output error")

    def _readable(self, now: float) -> int:
        return sum(len(b) for t, b in self._rx if t <= now)

    def _take(self, n: int, now: float) -> bytes:
        out = bytearray()
        while self._rx and len(out) < n and self._rx[0][0] <= now:
            t, chunk = self._rx[0]
            need = n - len(out)
            out += chunk[:need]
            if need < len(chunk):
                self._rx[0] = (t, chunk[need:])
            else:
                self._rx.pop(0)
        return bytes(out)

    def _serial_read(self, n: int, timeout: float | None) -> bytes:
        with self._cond:
            self._check_connected("read")
            if n <= 0:
                return b""
            deadline = None if timeout is None else time.monotonic() + timeout
            out = bytearray()
            while True:
                now = time.monotonic()
                out += self._take(n - len(out), now)
                if len(out) >= n or (deadline is not None and now >= deadline):
                    return bytes(out)
                wake = deadline
                if self._rx:
                    wake = self._rx[0][0] if wake is None else min(wake, self._rx[0][0])
                self._cond.wait(None if wake is None else max(0.0, wake - now))
                self._check_connected("read")

    def _serial_write(self, data: bytes) -> int:
        with self._cond:
            self._check_connected("write")
            data = bytes(data)
            self._receive(data)
            return len(data)


class FakeDynamixelSerial:
    """The fake serial port of a `FakeDynamixelChain`: the part of pyserial's `Serial` that dynamixel-sdk uses."""

    def __init__(self, chain: FakeDynamixelChain, port: str = "fake-u2d2") -> None:
        self._chain = chain
        self.port = port
        self.baudrate = 57600
        self.timeout: float | None = 0.0
        self.write_timeout: float | None = None
        self.is_open = True

    def _check_open(self) -> None:
        if not self.is_open:
            raise serial.PortNotOpenError()

    def open(self) -> None:
        self._chain._check_connected("open")
        self.is_open = True

    def close(self) -> None:
        self.is_open = False

    def read(self, size: int = 1) -> bytes:
        self._check_open()
        return self._chain._serial_read(int(size), self.timeout)

    def write(self, data: bytes | bytearray | list[int]) -> int:
        self._check_open()
        return self._chain._serial_write(bytes(data))

    @property
    def in_waiting(self) -> int:
        self._check_open()
        with self._chain._cond:
            self._chain._check_connected("in_waiting")
            return self._chain._readable(time.monotonic())

    def reset_input_buffer(self) -> None:
        """Drop bytes already received; bytes still on the wire arrive later, as on a real port."""
        self._check_open()
        with self._chain._cond:
            self._chain._check_connected("reset_input_buffer")
            now = time.monotonic()
            self._chain._rx = [(t, b) for t, b in self._chain._rx if t > now]

    def reset_output_buffer(self) -> None:
        self._check_open()

    def flush(self) -> None:
        self._check_open()
        with self._chain._cond:
            self._chain._check_connected("flush")
