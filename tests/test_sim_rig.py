"""The simulated rig behind the three fakes: the real drivers see a moving leader, a MuJoCo hand in contact, taxels."""

import time

import numpy as np
import pytest

from tasa_data.hand import DEFAULT_PROFILE
from tasa_data.sim.rig import SimRig

P = DEFAULT_PROFILE


def _wait(cond, timeout=10.0, step=0.02):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = cond()
        if v:
            return v
        time.sleep(step)
    raise AssertionError("condition not met in time")


@pytest.mark.e2e
def test_real_drivers_run_against_the_simulated_rig():
    from tasa_data.drivers.allegro.driver import AllegroHand
    from tasa_data.drivers.dynamixel.driver import DynamixelLeader
    from tasa_data.drivers.xela.driver import XelaStream

    with SimRig(seed=3) as rig:
        other = SimRig(seed=4)
        assert other.channel != rig.channel  # one virtual CAN channel per rig
        other.stop()
        leader = DynamixelLeader(rig.leader_config(), serial=rig.leader_serial())
        hand = AllegroHand(rig.allegro_config())
        xela = XelaStream(rig.xela_config())
        with leader, hand, xela:
            targets = _wait(leader.follower_targets)
            np.testing.assert_allclose(targets[0], rig._plan[0], atol=0.01)  # the operator's plan, through counts
            seen, contact = [], False
            t0 = time.monotonic()
            while time.monotonic() - t0 < 5.0 and not (contact and len(seen) > 50):
                ft = leader.follower_targets()
                hand.set_targets(ft[0])
                seen.append(ft[0])
                contact |= bool(rig.ground_truth()["contact"].any())
                time.sleep(0.01)
            assert np.ptp(np.asarray(seen), axis=0).max() > 0.1  # the operator moves the leader
            st = hand.state()
            assert st is not None and np.all(np.isfinite(st.q))
            sample = _wait(xela.latest)
            assert sample.values.shape == P.tactile_shape
            gt = rig.ground_truth()
            assert gt["self_force"].shape == (P.n_tactile,) and gt["contact"].shape == (P.n_tips,)
            assert gt["timestamp_ns"] > 0
            assert rig.success() is None
            # One integrator: the hand reports MuJoCo's joints (the world steps under the driver's PWM torques).
            assert rig.allegro._dyn is not None
            with rig.allegro._lock, rig._lock:  # the hand thread's order: its lock, then the world's
                np.testing.assert_allclose(rig.allegro._q[list(P.active_joint_indices)], rig.world.q, atol=1e-12)
            stats = rig.stats()
            assert stats["sim_s"] > 0.5 * stats["wall_s"]  # the world keeps up with the hand's clock
            print("SimRig", {k: round(v, 2) for k, v in stats.items()})
            assert stats["realtime_factor"] > 3.0  # simulated seconds per CPU second of the world
            rig.set_operator_enabled(False)
            time.sleep(0.1)
            held = leader.follower_targets()[0]
            time.sleep(0.3)
            np.testing.assert_allclose(leader.follower_targets()[0], held, atol=1e-3)  # the leader holds still


@pytest.mark.e2e
def test_object_rig_reports_success_and_resets():
    with SimRig(task="coin", condition={"coin": "1yen", "slot": "right"}, seed=2) as rig:
        _wait(lambda: rig.ground_truth()["external_contact"].all(), timeout=10.0)
        assert rig.success() is False
        rig.reset_episode(seed=9)
        assert rig.seed == 9 and rig.success() is False


def test_rig_rejects_unknown_conditions():
    from tasa_data.datasets.tasks import UnknownConditionError

    with pytest.raises(UnknownConditionError):
        SimRig(task="pencil", condition={"diameter": 0.8, "angle": 0})
