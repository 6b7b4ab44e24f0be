"""Dynamixel Protocol 2.0 on the wire: CRC-16, byte stuffing, packet building and an incremental packet parser.

The leader driver talks through dynamixel-sdk; this module is the independent description of the same
wire format that the fake servo chain speaks and the tests check against hardware.md's check vectors.
Facts: ../shared/reference/hardware.md section 2 (ROBOTIS e-manual, Protocol 2.0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tasa_data.drivers.errors import DriverError


class DynamixelError(DriverError):
    """A Dynamixel leader problem: the message names the port, the servo IDs and what to check."""


HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC
# Largest LEN field accepted (the SDK's own packet buffers are 1 KiB).
MAX_PACKET_LENGTH = 1024

INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_STATUS = 0x55
INST_SYNC_READ = 0x82
INST_SYNC_WRITE = 0x83

# Status error byte: bit 7 hardware alert, low bits an error number.
ERR_NONE = 0
ERR_RESULT_FAIL = 1
ERR_INSTRUCTION = 2
ERR_CRC = 3
ERR_DATA_RANGE = 4
ERR_DATA_LENGTH = 5
ERR_DATA_LIMIT = 6
ERR_ACCESS = 7
ERR_ALERT_BIT = 0x80

# Control table (XL330 and XM430 share these addresses).
ADDR_MODEL_NUMBER = 0
ADDR_FIRMWARE_VERSION = 6
ADDR_ID = 7
ADDR_BAUD_RATE = 8
ADDR_RETURN_DELAY_TIME = 9
ADDR_DRIVE_MODE = 10
ADDR_OPERATING_MODE = 11
ADDR_TORQUE_ENABLE = 64
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_VELOCITY = 128
ADDR_PRESENT_POSITION = 132
LEN_PRESENT_POSITION = 4
# The EEPROM area (addresses below this) is writable only with torque off.
EEPROM_END = 64
RETURN_DELAY_UNIT_S = 2e-6

COUNTS_PER_TURN = 4096
RAD_PER_COUNT = 2.0 * math.pi / COUNTS_PER_TURN

# Baud Rate register value -> bit/s, up to the 4 Mbit/s the U2D2 supports.
BAUD_RATE_CODES: dict[int, int] = {0: 9600, 1: 57600, 2: 115200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000, 6: 4_000_000}
BAUD_RATES: tuple[int, ...] = tuple(sorted(BAUD_RATE_CODES.values()))

MODEL_NAMES: dict[int, str] = {1200: "XL330-M288", 1190: "XL330-M077", 1020: "XM430-W350", 1030: "XM430-W210"}


def model_name(model_number: int) -> str:
    """Human name of a Dynamixel model number, e.g. 'XL330-M288 (1200)'."""
    return f"{MODEL_NAMES.get(model_number, 'unknown model')} ({model_number})"


def baud_code(baudrate: int) -> int:
    """Baud Rate register value for a bit rate; ValueError for one outside the table."""
    for code, rate in BAUD_RATE_CODES.items():
        if rate == baudrate:
            return code
    raise ValueError(f"baud rate {baudrate} is not in the Dynamixel table {list(BAUD_RATES)}")


def _crc_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview) -> int:
    """Protocol 2.0 CRC-16 (polynomial 0x8005, initial 0, not reflected) over `data`."""
    crc = 0
    table = _CRC_TABLE
    for b in data:
        crc = ((crc << 8) ^ table[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Byte stuffing of a packet body (instruction onwards): every FF FF FD gains an extra FD."""
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-2] == 0xFF and out[-3] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Undo byte stuffing: FF FF FD FD becomes FF FF FD."""
    out = bytearray()
    i = 0
    n = len(body)
    while i < n:
        b = body[i]
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-2] == 0xFF and out[-3] == 0xFF and i + 1 < n and body[i + 1] == 0xFD:
            i += 1  # skip the stuffed FD
        i += 1
    return bytes(out)


def build_packet(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A complete packet (header, id, length, instruction, stuffed params, CRC) ready for the wire."""
    body = stuff(bytes([instruction]) + bytes(params))
    length = len(body) + 2
    head = HEADER + bytes([dxl_id & 0xFF, length & 0xFF, (length >> 8) & 0xFF])
    crc = crc16(head + body)
    return head + body + bytes([crc & 0xFF, crc >> 8])


def build_status(dxl_id: int, error: int = 0, params: bytes = b"") -> bytes:
    """A status packet (instruction 0x55) as a servo sends it."""
    return build_packet(dxl_id, INST_STATUS, bytes([error & 0xFF]) + bytes(params))


def sync_read_request(address: int, length: int, ids: list[int] | tuple[int, ...]) -> bytes:
    """Sync Read instruction: broadcast, params address (2), data length (2), then the IDs."""
    params = address.to_bytes(2, "little") + length.to_bytes(2, "little") + bytes(ids)
    return build_packet(BROADCAST_ID, INST_SYNC_READ, params)


def to_int32(value: int) -> int:
    """Wrap an integer into the signed 32-bit range, as the servo's Present Position register holds it."""
    return ((int(value) + (1 << 31)) % (1 << 32)) - (1 << 31)


@dataclass(frozen=True)
class Packet:
    """One decoded packet: id, instruction and unstuffed parameters (for a status packet: error byte first)."""

    id: int
    instruction: int
    params: bytes

    @property
    def error(self) -> int:
        """A status packet's error byte."""
        return self.params[0] if self.params else 0

    @property
    def data(self) -> bytes:
        """A status packet's data (after the error byte)."""
        return self.params[1:]


class PacketParser:
    """Incremental Protocol 2.0 parser: bytes in, whole CRC-checked packets out; bad bytes are counted, never raised.

    Resynchronises on the next header after garbage, a bad length or a CRC mismatch. `crc_failed_ids` lists
    the ids of packets whose CRC failed since the last call to `take_crc_failures()` (a servo answers those
    with a CRC error status).
    """

    def __init__(self, max_buffer: int = 4 * MAX_PACKET_LENGTH) -> None:
        self._buf = bytearray()
        self._max_buffer = max_buffer
        self.packets = 0
        self.discarded_bytes = 0
        self.bad_length = 0
        self.crc_errors = 0
        self._crc_failed_ids: list[int] = []

    @property
    def rejected(self) -> int:
        """Packets rejected (bad length or CRC)."""
        return self.bad_length + self.crc_errors

    def pending(self) -> int:
        return len(self._buf)

    def clear(self) -> None:
        self._buf.clear()

    def take_crc_failures(self) -> list[int]:
        out, self._crc_failed_ids = self._crc_failed_ids, []
        return out

    def _drop(self, n: int) -> None:
        del self._buf[:n]
        self.discarded_bytes += n

    def feed(self, data: bytes | bytearray) -> list[Packet]:
        """Add bytes; return every packet completed by them, in order."""
        self._buf.extend(data)
        out: list[Packet] = []
        buf = self._buf
        while True:
            start = buf.find(b"\xff\xff\xfd")
            if start < 0:
                # Keep a possible partial header (up to 2 bytes) at the end.
                keep = 2 if buf.endswith(b"\xff\xff") else (1 if buf.endswith(b"\xff") else 0)
                self._drop(len(buf) - keep)
                break
            if start:
                self._drop(start)
            if len(buf) < 7:
                break
            if buf[3] != 0x00:
                self._drop(1)
                continue
            length = buf[5] | (buf[6] << 8)
            if length < 3 or length > MAX_PACKET_LENGTH:
                self.bad_length += 1
                self._drop(1)
                continue
            total = 7 + length
            if len(buf) < total:
                break
            crc = buf[total - 2] | (buf[total - 1] << 8)
            if crc16(memoryview(buf)[: total - 2]) != crc:
                self.crc_errors += 1
                self._crc_failed_ids.append(buf[4])
                self._drop(1)
                continue
            body = unstuff(bytes(buf[7 : total - 2]))
            out.append(Packet(id=buf[4], instruction=body[0], params=body[1:]))
            self.packets += 1
            del buf[:total]
        if len(buf) > self._max_buffer:
            self._drop(len(buf) - self._max_buffer)
        return out
