"""Every PWM the driver commands stays within the per-joint caps, whatever the targets and gains.

Checked from the SET_TORQUE frames the simulated hand received, so the wire is what is asserted.
"""

import itertools
import os
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tasa_data.drivers.allegro.driver import AllegroConfig, AllegroHand
from tasa_data.drivers.allegro.fake import SimulatedAllegro
from tasa_data.hand import DEFAULT_PROFILE, JOINTS_PER_FINGER

N = len(DEFAULT_PROFILE.all_joint_names)
_ids = itertools.count()


def _rig(**kw):
    channel = f"test-allegro-safety-{os.getpid()}-{next(_ids)}"
    sim = SimulatedAllegro(channel).start()
    cfg = AllegroConfig(interface="virtual", channel=channel, watchdog_s=0.5, connect_timeout_s=5.0, **kw)
    hand = AllegroHand(cfg)
    hand.connect()
    return sim, hand


@pytest.fixture(scope="module")
def rig():
    sim, hand = _rig(max_step_rad=0.5)  # large steps: the targets jump, the PD saturates
    yield sim, hand
    hand.disconnect()
    sim.stop()


@pytest.fixture(scope="module")
def rig_low_caps():
    sim, hand = _rig(pwm_caps=[float(50 + 10 * i) for i in range(N)], max_step_rad=0.5)
    yield sim, hand
    hand.disconnect()
    sim.stop()


def _check_caps(sim, hand, targets, kp, kd, caps):
    hand.set_gains(kp=kp, kd=kd)
    sim.clear_received()
    c0 = hand.health()["cycles"]
    hand.set_targets(np.asarray(targets))
    deadline = time.monotonic() + 10.0
    # Four PD cycles after the new targets, and their frames through the simulated hand's receive thread (on a
    # busy machine that thread can run well after the driver counted its cycle).
    while time.monotonic() < deadline and (hand.health()["cycles"] < c0 + 4 or len(sim.received_pwm()) < 4):
        time.sleep(0.003)
    assert hand.error() is None
    frames = sim.received_pwm()
    assert frames, "no SET_TORQUE frames received in 10 s"
    for _, finger, values in frames:
        for j, v in enumerate(values):
            joint = finger * JOINTS_PER_FINGER + j
            assert abs(v) <= caps[joint], f"{DEFAULT_PROFILE.all_joint_names[joint]} PWM {v} > cap {caps[joint]}"


targets = st.lists(st.floats(-6.0, 6.0), min_size=N, max_size=N)
gains = st.one_of(st.floats(0.0, 1e6), st.lists(st.floats(0.0, 1e6), min_size=N, max_size=N))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(q=targets, kp=gains, kd=gains)
def test_pwm_never_exceeds_the_profile_caps(rig, q, kp, kd):
    sim, hand = rig
    _check_caps(sim, hand, q, kp, kd, DEFAULT_PROFILE.pwm_caps_all)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(q=targets, kp=gains, kd=gains)
def test_pwm_never_exceeds_lowered_caps(rig_low_caps, q, kp, kd):
    sim, hand = rig_low_caps
    _check_caps(sim, hand, q, kp, kd, hand.pwm_caps)


def test_saturating_gains_reach_but_do_not_pass_the_caps(rig):
    sim, hand = rig
    far = np.where(DEFAULT_PROFILE.home_pose_all > 0, -10.0, 10.0)
    _check_caps(sim, hand, far, 1e6, 0.0, DEFAULT_PROFILE.pwm_caps_all)
    seen = np.zeros(N)
    for _, finger, values in sim.received_pwm():
        seen[finger * JOINTS_PER_FINGER : (finger + 1) * JOINTS_PER_FINGER] = np.maximum(
            seen[finger * JOINTS_PER_FINGER : (finger + 1) * JOINTS_PER_FINGER], np.abs(values)
        )
    assert np.any(seen == DEFAULT_PROFILE.pwm_caps_all)  # saturated joints sit exactly at their caps
    hand.set_gains(kp=600.0, kd=15.0)
