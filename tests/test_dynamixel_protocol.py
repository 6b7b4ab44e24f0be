"""Protocol 2.0 at the wire: check vectors from hardware.md, the SDK's own packets, and the fake's parser under fuzz."""

from __future__ import annotations

import time

from dynamixel_sdk import PacketHandler
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tasa_data.drivers.dynamixel import protocol as dxp
from tasa_data.drivers.dynamixel.fake import FakeDynamixelChain

# hardware.md section 2: sync read of address 132, 4 bytes, IDs 1 and 2; ID 1's reply holding 2048.
SYNC_READ_VECTOR = bytes.fromhex("FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA")
STATUS_2048_VECTOR = bytes.fromhex("FF FF FD 00 01 08 00 55 00 00 08 00 00 1C 38")


def _read_all(ser, n: int, timeout: float = 5.0) -> bytes:
    out = b""
    deadline = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < deadline:
        out += ser.read(n - len(out))
    return out


def test_check_vectors_build_and_parse():
    assert dxp.sync_read_request(132, 4, [1, 2]) == SYNC_READ_VECTOR
    assert dxp.build_status(1, 0, (2048).to_bytes(4, "little")) == STATUS_2048_VECTOR
    (pkt,) = dxp.PacketParser().feed(STATUS_2048_VECTOR)
    assert (pkt.id, pkt.instruction, pkt.error) == (1, dxp.INST_STATUS, 0)
    assert int.from_bytes(pkt.data, "little", signed=True) == 2048


def test_crc_matches_the_sdk_table():
    ph = PacketHandler(2.0)
    for data in (SYNC_READ_VECTOR[:-2], bytes(range(256)), b"\xff\xff\xfd\x00"):
        assert dxp.crc16(data) == ph.updateCRC(0, list(data), len(data))


def test_stuffing_matches_the_sdk_and_round_trips():
    params = bytes([0x74, 0x00, 0xFF, 0xFF, 0xFD, 0x00, 0xFF, 0xFF, 0xFD])
    ours = dxp.build_packet(3, dxp.INST_WRITE, params)
    # The SDK's own tx path: header, addStuffing, CRC over the stuffed packet.
    ph = PacketHandler(2.0)
    tx = [0] * (len(params) + 10)
    tx[4], tx[5], tx[6], tx[7] = 3, (len(params) + 3) & 0xFF, 0, dxp.INST_WRITE
    tx[8 : 8 + len(params)] = list(params)
    tx = ph.addStuffing(tx)
    tx[0:4] = [0xFF, 0xFF, 0xFD, 0x00]
    total = tx[5] + 7
    crc = ph.updateCRC(0, tx, total - 2)
    tx[total - 2], tx[total - 1] = crc & 0xFF, crc >> 8
    assert ours == bytes(tx[:total])
    assert ours.count(b"\xff\xff\xfd\xfd") == 2
    (pkt,) = dxp.PacketParser().feed(ours)
    assert pkt.params == params


def test_fake_answers_the_check_vector_sync_read():
    chain = FakeDynamixelChain([1, 2])
    chain.set_positions([2048, -3])
    ser = chain.serial()
    ser.write(SYNC_READ_VECTOR)
    replies = _read_all(ser, 2 * len(STATUS_2048_VECTOR))
    assert replies[: len(STATUS_2048_VECTOR)] == STATUS_2048_VECTOR
    second = dxp.PacketParser().feed(replies[len(STATUS_2048_VECTOR) :])
    assert second[0].id == 2 and int.from_bytes(second[0].data, "little", signed=True) == -3


def test_fake_replies_in_request_order_and_skips_missing_ids():
    chain = FakeDynamixelChain([1, 2, 3, 4])
    chain.set_positions([11, 21, 31, 41])
    chain.missing_ids = {2}
    ser = chain.serial()
    ser.write(dxp.sync_read_request(132, 4, [4, 2, 1, 3]))
    time.sleep(0.05)
    pkts = dxp.PacketParser().feed(_read_all(ser, 3 * 15))
    assert [p.id for p in pkts] == [4, 1, 3]
    assert [int.from_bytes(p.data, "little") for p in pkts] == [41, 11, 31]


def test_fake_write_read_ping_and_eeprom_lock():
    chain = FakeDynamixelChain([7], model_number=1020)
    ser = chain.serial()
    parser = dxp.PacketParser()

    def ask(packet: bytes) -> dxp.Packet:
        ser.reset_input_buffer()
        ser.write(packet)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            got = parser.feed(ser.read(64))
            if got:
                return got[0]
        raise AssertionError("no reply")

    ping = ask(dxp.build_packet(7, dxp.INST_PING))
    assert int.from_bytes(ping.data[:2], "little") == 1020
    assert ask(dxp.build_packet(7, dxp.INST_WRITE, bytes([9, 0, 0]))).error == 0
    assert chain.register(7, dxp.ADDR_RETURN_DELAY_TIME) == 0
    assert ask(dxp.build_packet(7, dxp.INST_WRITE, bytes([64, 0, 1]))).error == 0  # torque on
    assert ask(dxp.build_packet(7, dxp.INST_WRITE, bytes([9, 0, 5]))).error == dxp.ERR_ACCESS  # EEPROM locked
    assert ask(dxp.build_packet(7, dxp.INST_READ, bytes([9, 0, 1, 0]))).data == b"\x00"
    assert ask(dxp.build_packet(7, 0x55 ^ 0xFF)).error == dxp.ERR_INSTRUCTION
    # A sync write (no reply) sets the goal of every listed servo.
    ser.write(
        dxp.build_packet(dxp.BROADCAST_ID, dxp.INST_SYNC_WRITE, bytes([116, 0, 4, 0, 7]) + (500).to_bytes(4, "little"))
    )
    assert chain.register(7, dxp.ADDR_GOAL_POSITION, 4) == 500
    # A corrupted CRC gets a CRC-error status, as a servo sends it.
    bad = bytearray(dxp.build_packet(7, dxp.INST_PING))
    bad[-1] ^= 0x55
    assert ask(bytes(bad)).error == dxp.ERR_CRC
    assert chain.parser.crc_errors == 1


def test_fake_corrupts_and_drops_replies_on_request():
    chain = FakeDynamixelChain([1], seed=3)
    chain.corrupt_rate = 1.0
    ser = chain.serial()
    ser.write(dxp.build_packet(1, dxp.INST_PING))
    raw = _read_all(ser, 14)
    parser = dxp.PacketParser()
    assert parser.feed(raw) == [] and parser.crc_errors == 1
    chain.corrupt_rate, chain.drop_rate = 0.0, 1.0
    ser.write(dxp.build_packet(1, dxp.INST_PING))
    time.sleep(0.05)
    assert ser.in_waiting == 0 and chain.replies_dropped == 1


def test_parser_resyncs_after_garbage():
    good = dxp.build_status(5, 0, b"\x01\x02\x03\x04")
    parser = dxp.PacketParser()
    garbage = b"\xff\xff\xfd\x00\x05\xff\xff\x00\x13\xff\xff\xfd\x01"
    pkts = parser.feed(garbage + good[:6]) + parser.feed(good[6:] + b"\x00" + good)
    assert [p.id for p in pkts] == [5, 5]
    assert parser.bad_length >= 1 and parser.discarded_bytes > 0


_packets = st.builds(
    dxp.build_packet,
    st.integers(0, 0xFE),
    st.sampled_from([dxp.INST_PING, dxp.INST_READ, dxp.INST_WRITE, dxp.INST_SYNC_READ, dxp.INST_SYNC_WRITE, 0x7F]),
    st.binary(max_size=24),
)
_streams = st.lists(st.one_of(st.binary(max_size=40), _packets), max_size=12).map(b"".join)


@settings(max_examples=300, deadline=None)
@given(_streams, st.integers(1, 64))
def test_parser_never_raises_and_stays_bounded(data: bytes, chunk: int):
    parser = dxp.PacketParser(max_buffer=256)
    for i in range(0, len(data), chunk):
        for pkt in parser.feed(data[i : i + chunk]):
            assert 0 <= pkt.id <= 0xFF and isinstance(pkt.params, bytes)
        assert parser.pending() <= 256


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(_streams)
def test_fake_chain_takes_any_bytes(data: bytes):
    chain = FakeDynamixelChain([1, 2, 3], realtime=False)
    ser = chain.serial()
    assert ser.write(data) == len(data)
    # Whatever it answered is a sequence of well-formed status packets.
    answered = ser.read(1 << 16)
    parser = dxp.PacketParser()
    pkts = parser.feed(answered)
    assert parser.rejected == 0 and all(p.instruction == dxp.INST_STATUS for p in pkts)
