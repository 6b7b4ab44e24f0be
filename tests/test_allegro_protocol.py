"""Allegro V4 wire format: ids, position and torque encoding, HAND_INFO, SERIAL, version check."""

import math
import struct

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tasa_data.drivers.allegro import protocol as p
from tasa_data.hand import JOINTS_PER_FINGER


def test_wire_ids_match_the_v4_table():
    assert p.wire_id(p.SYSTEM_ON) == 0x100
    assert p.wire_id(p.SYSTEM_OFF) == 0x104
    assert [p.wire_id(i) for i in p.SET_TORQUE_IDS] == [0x180, 0x184, 0x188, 0x18C]
    assert p.wire_id(p.SET_PERIOD) == 0x204
    assert p.wire_id(p.HAND_INFO) == 0x200
    assert p.wire_id(p.SERIAL) == 0x220
    assert [p.wire_id(i) for i in p.FINGER_POSE_IDS] == [0x080, 0x084, 0x088, 0x08C]
    assert p.wire_id(p.FINGER_POSE + 1, device_id=2) == 0x086
    assert p.split_wire_id(0x086) == (p.FINGER_POSE + 1, 2)
    with pytest.raises(ValueError, match="device_id"):
        p.wire_id(p.SYSTEM_ON, device_id=4)


def test_frames_use_standard_ids():
    msg = p.frame(p.SET_PERIOD, p.encode_period(3), device_id=0)
    assert msg.is_extended_id is False
    assert msg.arbitration_id == 0x204
    assert bytes(msg.data) == bytes([3, 0, 0, 0, 0, 0])
    rtr = p.frame(p.HAND_INFO, remote=True)
    assert rtr.is_remote_frame and rtr.is_extended_id is False and rtr.dlc == 0


def test_position_decoding_scale_and_sign():
    data = struct.pack("<4h", 1000, -1000, 0, 32767)
    q = p.decode_finger_pose(data)
    assert len(q) == JOINTS_PER_FINGER
    one_count_deg = 333.3 / 65536
    assert q[0] == pytest.approx(math.radians(1000 * one_count_deg))
    assert q[1] == pytest.approx(-math.radians(1000 * one_count_deg))
    assert q[2] == 0.0
    assert math.degrees(q[3]) == pytest.approx(32767 * one_count_deg)  # about +166.6 deg
    assert abs(p.RAD_PER_COUNT - 8.8766e-5) < 1e-8  # the figure in hardware.md


def test_position_encoding_little_endian():
    data = p.encode_finger_pose([math.radians(90), -math.radians(90), 0.0, 1e9])
    counts = struct.unpack("<4h", data)
    assert counts[0] == round(90 / (333.3 / 65536))
    assert counts[1] == -counts[0]
    assert counts[3] == 32767  # saturated, never wrapped
    assert data[:2] == counts[0].to_bytes(2, "little", signed=True)


@given(st.lists(st.floats(-2.8, 2.8), min_size=JOINTS_PER_FINGER, max_size=JOINTS_PER_FINGER))
def test_position_round_trip_within_half_a_count(q):
    back = p.decode_finger_pose(p.encode_finger_pose(q))
    for a, b in zip(q, back):
        assert abs(a - b) <= p.RAD_PER_COUNT / 2 + 1e-12


def test_torque_encoding_bytes():
    assert p.encode_torques([100, -200, 0, 1200]) == bytes([0x64, 0x00, 0x38, 0xFF, 0x00, 0x00, 0xB0, 0x04])
    assert p.decode_torques(bytes([0x64, 0x00, 0x38, 0xFF, 0x00, 0x00, 0xB0, 0x04])) == (100, -200, 0, 1200)


@given(st.floats(allow_nan=True, allow_infinity=False, width=64), st.integers(0, 1200))
def test_clamp_pwm_never_exceeds_cap(value, cap):
    out = p.clamp_pwm(value, cap)
    assert isinstance(out, int) and -cap <= out <= cap
    if math.isnan(value):
        assert out == 0


def test_hand_info_decoding():
    info = p.decode_hand_info(bytes([0x00, 0x04, 0x10, 0x04, 0x01, 37, 0x03]))
    assert info.hw_version == 4 and info.hw_raw == 0x0400
    assert info.fw_version == 0x0410
    assert info.handedness == "left"
    assert info.temperature_c == 37
    assert info.servo_on and info.over_temperature and not info.comm_fault
    assert p.decode_hand_info(p.encode_hand_info(info)) == info
    p.check_hw_version(info)


def test_unsupported_version_is_refused_with_a_clear_message():
    info = p.decode_hand_info(bytes([0x00, 0x05, 0x00, 0x04, 0x00, 30, 0x00]))
    with pytest.raises(p.UnsupportedHardwareError, match="hardware version 5"):
        p.check_hw_version(info, "virtual x")


def test_serial_and_period():
    assert p.decode_serial(p.encode_serial("SAH040")) == "SAH040"
    assert p.decode_serial(b"SAH040L7") == "SAH040L7"
    assert p.decode_period(p.encode_period(3, 0, 0)) == (3, 0, 0)
    with pytest.raises(ValueError):
        p.encode_period(-1)


@pytest.mark.parametrize(
    "decode,n",
    [(p.decode_finger_pose, 6), (p.decode_torques, 7), (p.decode_hand_info, 8), (p.decode_serial, 3)],
)
def test_wrong_payload_length_raises_frame_error(decode, n):
    with pytest.raises(p.AllegroFrameError, match="expected"):
        decode(bytes(n))


@given(st.lists(st.floats(min_value=-4.0, max_value=4.0), min_size=16, max_size=16))
def test_the_simulated_hands_vectorised_pose_payloads_are_the_protocols(q):
    # The simulated hand encodes its 16 joints in one pass at 333 Hz; the bytes are those of the per-finger encoder,
    # saturation (|q| > 2.9 rad) and rounding included.
    import numpy as np

    from tasa_data.drivers.allegro.fake import _pose_payloads

    expected = [p.encode_finger_pose(q[i : i + JOINTS_PER_FINGER]) for i in range(0, 16, JOINTS_PER_FINGER)]
    assert _pose_payloads(np.asarray(q)) == expected
