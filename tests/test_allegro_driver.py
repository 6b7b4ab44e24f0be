"""Allegro driver against the simulated V4 hand on a python-can virtual bus: sequences, PD, safety, faults."""

import itertools
import logging
import os
import time

import can
import numpy as np
import pytest

from tasa_data.drivers.allegro import protocol as p
from tasa_data.drivers.allegro.driver import (
    INFO_KEYS,
    AllegroConfig,
    AllegroConfigError,
    AllegroConnectError,
    AllegroHand,
    AllegroTargetError,
    AllegroWatchdogError,
    UnsupportedHardwareError,
    describe_bus,
)
from tasa_data.drivers.allegro.fake import SimulatedAllegro
from tasa_data.drivers.errors import DriverError
from tasa_data.hand import DEFAULT_PROFILE, JOINTS_PER_FINGER

N = len(DEFAULT_PROFILE.all_joint_names)
_ids = itertools.count()


def wait_for(cond, timeout=10.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(0.005)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def channel():
    return f"test-allegro-{os.getpid()}-{next(_ids)}"


def make_config(channel, **kw):
    # Generous watchdog and timeouts: the test machine is loaded, and the simulated hand shares the GIL.
    kw.setdefault("watchdog_s", 0.5)
    kw.setdefault("connect_timeout_s", 5.0)
    return AllegroConfig(interface="virtual", channel=channel, **kw)


@pytest.fixture
def sim(channel):
    with SimulatedAllegro(channel) as s:
        yield s


def frames_summary(frames):
    return [(f.arbitration_id, f.data, f.dlc, f.is_remote) for f in frames]


def test_startup_sequence_byte_for_byte(sim, channel):
    with AllegroHand(make_config(channel)):
        wait_for(lambda: len(sim.received_pwm()) >= 4, what="first torques")
        frames = sim.received()
    assert frames_summary(frames[:5]) == [
        (0x104, b"", 0, False),  # SYSTEM_OFF
        (0x200, b"", 0, True),  # RTR HAND_INFO
        (0x220, b"", 0, True),  # RTR SERIAL
        (0x204, bytes([3, 0, 0, 0, 0, 0]), 6, False),  # SET_PERIOD {3, 0, 0}
        (0x100, b"", 0, False),  # SYSTEM_ON
    ]
    # Then one control cycle: the 4 SET_TORQUE frames in finger order, 8 bytes each.
    assert [f.arbitration_id for f in frames[5:9]] == [0x180, 0x184, 0x188, 0x18C]
    assert all(f.dlc == p.FINGER_DLC for f in frames[5:9])
    assert all(not f.is_remote for f in frames[5:9])


def test_shutdown_sequence_byte_for_byte(sim, channel):
    hand = AllegroHand(make_config(channel))
    hand.connect()
    wait_for(lambda: hand.health()["cycles"] >= 3, what="cycles")
    hand.disconnect()
    wait_for(lambda: not sim.servo_on, what="servos off")
    frames = sim.received()
    assert frames_summary(frames[-2:]) == [(0x204, bytes(6), 6, False), (0x104, b"", 0, False)]
    assert sim.period_ms == 0 and not sim.servo_on
    assert not hand.connected
    hand.disconnect()  # idempotent
    assert len(sim.received()) == len(frames)


def test_exception_inside_with_block_still_turns_the_hand_off(sim, channel):
    with pytest.raises(RuntimeError, match="boom"), AllegroHand(make_config(channel)):
        raise RuntimeError("boom")
    wait_for(lambda: not sim.servo_on, what="servos off")
    assert frames_summary(sim.received()[-2:]) == [(0x204, bytes(6), 6, False), (0x104, b"", 0, False)]


def test_info_reports_serial_and_versions(channel):
    with SimulatedAllegro(channel, serial="SAH040X9"), AllegroHand(make_config(channel)) as hand:
        info = hand.info()
    assert info["serial"] == "SAH040X9"
    assert info["hw_version"] == 4
    assert info["hand_type"] == "left"


def test_pd_drives_the_simulated_hand_to_a_target(sim, channel):
    with AllegroHand(make_config(channel)) as hand:
        target = DEFAULT_PROFILE.home_pose_all.copy()
        target[1] += 0.4  # index proximal
        target[13] += 0.3  # thumb j1
        target[0] -= 0.2  # index ab/adduction
        hand.set_targets(target)
        wait_for(lambda: np.max(np.abs(sim.q - target)) < 0.01, what="hand at target")
        state = hand.state()
        assert state is not None
        assert state.q.shape == (N,) and state.q.dtype == np.float64
        assert np.max(np.abs(state.q - target)) < 0.02  # the driver measures what the hand did
        assert state.timestamp_ns <= time.monotonic_ns()
        q_t, t_ns = hand.target()
        np.testing.assert_allclose(q_t, target, atol=1e-9)
        assert t_ns > 0
        h = hand.health()
        assert h["cycles"] > 10 and h["rate_hz"] > 0
        assert h["latency_us_p50"] is not None and h["latency_us_max"] >= h["latency_us_p50"]
        assert h["error"] is None


def test_subset_targets_hold_the_other_fingers(sim, channel):
    with AllegroHand(make_config(channel)) as hand:
        active = DEFAULT_PROFILE.home_pose + 0.1
        hand.set_targets(active)
        expected = DEFAULT_PROFILE.hold_pose_all.copy()
        expected[list(DEFAULT_PROFILE.active_joint_indices)] = active
        expected = DEFAULT_PROFILE.clip_to_limits(expected)
        wait_for(lambda: np.allclose(hand.target()[0], expected, atol=1e-9), what="target in force")
        with pytest.raises(AllegroTargetError, match="shape"):
            hand.set_targets(np.zeros(3))
        with pytest.raises(AllegroTargetError, match="finite"):
            hand.set_targets(np.full(N, np.nan))


def test_targets_outside_limits_are_clipped(sim, channel):
    with AllegroHand(make_config(channel)) as hand:
        lo, hi = DEFAULT_PROFILE.joint_limits_all.T
        hand.set_targets(np.full(N, 10.0))
        wait_for(lambda: np.allclose(hand.target()[0], hi), what="target at the upper limits")
        assert np.all(sim.q <= hi + 1e-9)
        hand.set_targets(np.full(N, -10.0))
        wait_for(lambda: np.allclose(hand.target()[0], lo), what="target at the lower limits")
        assert hand.health()["targets_clipped"] == 2


def test_target_steps_are_rate_limited(sim, channel):
    step = 0.001
    with AllegroHand(make_config(channel, max_step_rad=step)) as hand:
        start = hand.target()[0]
        c0 = hand.health()["cycles"]
        hand.set_targets(start + 0.2 * np.sign(DEFAULT_PROFILE.home_pose_all - start + 1e-3))
        for _ in range(20):
            time.sleep(0.01)
            moved = np.max(np.abs(hand.target()[0] - start))
            cycles = hand.health()["cycles"] - c0
            assert moved <= step * cycles + 1e-9


def test_stale_targets_hold_the_target_in_force(sim, channel):
    cfg = make_config(channel, max_step_rad=0.0005, stale_target_s=0.2)
    with AllegroHand(cfg) as hand:
        start = hand.target()[0]
        goal = DEFAULT_PROFILE.clip_to_limits(start + 0.5)
        hand.set_targets(goal)  # would take 1000 cycles (3 s) to reach at this step
        wait_for(lambda: hand.health()["stale_target_events"] == 1, what="stale target")
        held = hand.target()[0]
        c0 = hand.health()["cycles"]
        wait_for(lambda: hand.health()["cycles"] > c0 + 30, what="more cycles")
        np.testing.assert_allclose(hand.target()[0], held)
        assert np.max(np.abs(goal - held)) > 0.1  # it stopped short of the old goal
        assert hand.health()["target_stale"]
        hand.set_targets(goal)  # a fresh target moves it again
        wait_for(lambda: np.max(np.abs(hand.target()[0] - held)) > 0.005, what="moving again")


def test_watchdog_turns_torque_off_when_the_hand_stops_streaming(sim, channel, host_floor):
    # make_config's 0.5 s watchdog: with 0.1 s a busy host tripped it before the stream was stopped (two busy loops).
    with AllegroHand(make_config(channel)) as hand:
        hand.set_targets(DEFAULT_PROFILE.home_pose_all + 0.05)
        with host_floor.excusing("the PD loop running before the stream stops", lambda: str(hand.error() or "")):
            wait_for(lambda: hand.health()["cycles"] > 5 or hand.error() is not None, what="cycles")
            assert hand.error() is None, f"tripped before the stream was stopped: {hand.error()}"
        sim.stop_streaming()
        wait_for(lambda: hand.error() is not None, what="watchdog trip")
        err = hand.error()
        assert isinstance(err, AllegroWatchdogError) and isinstance(err, DriverError)
        assert "watchdog" in str(err)
        wait_for(lambda: not sim.servo_on, what="servos off")
        tail = sim.received()
        off = max(i for i, f in enumerate(tail) if f.arbitration_id == 0x104)
        assert frames_summary(tail[off - 4 : off + 1]) == [
            (0x180 + 4 * f, bytes(p.FINGER_DLC), p.FINGER_DLC, False) for f in range(N // JOINTS_PER_FINGER)
        ] + [(0x104, b"", 0, False)]
        assert hand.health()["watchdog_trips"] == 1
        assert np.all(sim.pwm == 0)
        n_before = len(sim.received_pwm())
        sim.resume_streaming()  # the loop has stopped: no torque is sent again
        time.sleep(0.05)
        assert len(sim.received_pwm()) == n_before


@pytest.mark.parametrize("kind", ["wrong_dlc", "unknown_id", "error_frame"])
def test_malformed_frames_are_counted_and_ignored(sim, channel, kind):
    counter = {"wrong_dlc": "malformed_frames", "unknown_id": "unknown_frames", "error_frame": "error_frames"}[kind]
    with AllegroHand(make_config(channel)) as hand:
        target = DEFAULT_PROFILE.home_pose_all + 0.05
        hand.set_targets(target)
        for _ in range(3):
            if kind == "error_frame":
                sim.send_error_frame()
            else:
                sim.send_malformed_frame(kind)
        wait_for(lambda: hand.health()[counter] == 3, what=counter)
        c0 = hand.health()["cycles"]
        wait_for(lambda: hand.health()["cycles"] > c0 + 10, what="cycles after the bad frames")
        assert hand.error() is None
        wait_for(lambda: np.max(np.abs(sim.q - DEFAULT_PROFILE.clip_to_limits(target))) < 0.02, what="target")


def test_dropped_frames_count_incomplete_cycles(channel):
    with SimulatedAllegro(channel, drop_rate=0.1, seed=1) as sim, AllegroHand(make_config(channel)) as hand:
        wait_for(lambda: sim.frames_dropped >= 5, what="drops")
        wait_for(lambda: hand.health()["incomplete_cycles"] >= 1, what="incomplete cycles counted")
        assert hand.error() is None


def test_unsupported_version_is_refused(channel):
    with SimulatedAllegro(channel, hw_version=5) as sim:
        hand = AllegroHand(make_config(channel))
        with pytest.raises(UnsupportedHardwareError, match="hardware version 5"):
            hand.connect()
        assert not hand.connected
        ids = [f.arbitration_id for f in sim.received()]
        assert 0x204 not in ids and 0x100 not in ids  # never started streaming or servos
        assert not sim.servo_on


def test_hand_type_disagreeing_with_handedness_warns(channel, caplog):
    with (
        SimulatedAllegro(channel, handedness="right"),
        caplog.at_level(logging.WARNING),
        AllegroHand(make_config(channel)),
    ):
        pass
    assert any("reports a right hand" in r.getMessage() for r in caplog.records)


def test_silent_bus_gives_a_connect_error(channel):
    hand = AllegroHand(make_config(channel, connect_timeout_s=0.2))
    with pytest.raises(AllegroConnectError, match="no HAND_INFO reply"):
        hand.connect()


def test_no_position_stream_gives_a_connect_error(channel):
    with SimulatedAllegro(channel) as sim:
        sim.stop_streaming()
        with pytest.raises(AllegroConnectError, match="no complete set of position frames"):
            AllegroHand(make_config(channel, connect_timeout_s=1.0)).connect()
        # It turned the hand off again on the way out.
        wait_for(lambda: not sim.servo_on, what="servos off")


@pytest.mark.parametrize(
    "kw,match",
    [
        ({"pwm_caps": 2000.0}, "only lower"),
        ({"kp": [1.0, 2.0]}, "kp has 2 values"),
        ({"kd": -1.0}, ">= 0"),
        ({"device_id": 7}, "device_id"),
        ({"handedness": "right"}, "disagrees with the hand profile"),
        ({"watchdog_s": 0.001}, "two position periods"),
        ({"filter_coeffs": (0.9, 0.2, 0.2)}, "filter_coeffs"),
    ],
)
def test_bad_config_is_refused_before_the_bus(kw, match):
    with pytest.raises(AllegroConfigError, match=match):
        AllegroHand(AllegroConfig(interface="virtual", channel="unused", **kw))


def test_lowered_caps_and_per_joint_gains_are_used():
    hand = AllegroHand(AllegroConfig(interface="virtual", channel="unused", pwm_caps=100.0, kp=[500.0] * N))
    assert np.all(hand.pwm_caps == np.minimum(100.0, DEFAULT_PROFILE.pwm_caps_all))


# ----- errors name the bus in use -----
def test_errors_with_an_injected_bus_name_that_bus_not_the_config_default(channel):
    # The config keeps its defaults (socketcan, can0): the messages must describe the bus actually used.
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        hand = AllegroHand(AllegroConfig(connect_timeout_s=0.2), bus=bus)
        with pytest.raises(AllegroConnectError, match="no HAND_INFO reply") as info:
            hand.connect()
        message = str(info.value)
        assert "VirtualBus" in message and channel in message and "injected" in message
        assert "can0" not in message and "socketcan" not in message
    finally:
        bus.shutdown()


def test_watchdog_error_with_an_injected_bus_names_that_bus(sim, channel):
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        with AllegroHand(AllegroConfig(watchdog_s=0.5, connect_timeout_s=5.0), bus=bus) as hand:
            wait_for(lambda: hand.health()["cycles"] > 5 or hand.error() is not None, what="cycles")
            assert hand.error() is None, f"tripped before the stream was stopped: {hand.error()}"
            sim.stop_streaming()
            wait_for(lambda: hand.error() is not None, what="watchdog trip")
            message = str(hand.error())
        assert isinstance(hand.error(), AllegroWatchdogError)
        assert f"Virtual bus channel {channel}" in message and "can0" not in message
    finally:
        bus.shutdown()


def test_describe_bus_names_the_config_when_the_driver_opens_the_bus():
    cfg = AllegroConfig(interface="pcan", channel="PCAN_USBBUS1", device_id=2)
    assert describe_bus(cfg) == "pcan channel 'PCAN_USBBUS1' (device_id 2)"

    class QuietBus(can.BusABC):  # a bus that never set channel_info
        def __init__(self) -> None:
            super().__init__(channel=None)

        def send(self, msg, timeout=None):
            pass

        def _recv_internal(self, timeout):
            return None, False

    assert describe_bus(cfg, QuietBus()) == "injected QuietBus (device_id 2)"


# ----- health() and info() have every key from the start -----
def test_health_and_info_have_every_key_before_connect_and_while_running(sim, channel):
    hand = AllegroHand(make_config(channel))
    before, info_before = hand.health(), hand.info()
    assert before["cycles"] == 0 and before["rate_hz"] == 0.0 and before["age_s"] is None
    assert all(before[k] == 0 for k in ("malformed_frames", "unknown_frames", "error_frames", "other_frames"))
    assert set(info_before) == set(INFO_KEYS) and all(v is None for v in info_before.values())
    with hand:
        wait_for(lambda: hand.health()["cycles"] > 3, what="cycles")
        running, info_running = hand.health(), hand.info()
    assert set(running) == set(before) and set(info_running) == set(info_before)
    assert running["latency_us_p50"] is not None and info_running["hw_version"] == 4
    assert set(hand.health()) == set(before)
