"""The TaSA follower and leader as LeRobot plugins: discovery, features, one shared simulated world, safe shutdown."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from tasa_data.hand import DEFAULT_PROFILE as P

PKG = "tasa_data.lerobot_devices"
# Threads the devices and the simulated world start; none may outlive a disconnect.
DEVICE_THREADS = ("allegro-pd", "leader-reader", "xela-client", "sim-world", "sim-operator", "allegro-sim")


def _device_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith(DEVICE_THREADS)]


def _wait_no_device_threads(timeout_s: float = 10.0) -> list[str]:
    deadline = time.monotonic() + timeout_s
    while (left := _device_threads()) and time.monotonic() < deadline:
        time.sleep(0.05)
    return left


def _configs(tmp_path, seed: int = 0, **robot_kw):
    """Follower and leader configs on the simulated world of this seed (each test its own world)."""
    from tasa_data.lerobot_devices.config_tasa_follower import TasaFollowerConfig
    from tasa_data.lerobot_devices.config_tasa_leader import TasaLeaderConfig
    from tasa_data.lerobot_devices.shared_sim import SimRigSpec

    robot = TasaFollowerConfig(
        rig="sim", calibration_dir=tmp_path / "robot", baseline_s=0.3, sim=SimRigSpec(seed=seed), **robot_kw
    )
    teleop = TasaLeaderConfig(rig="sim", calibration_dir=tmp_path / "teleop", id="lab", sim=SimRigSpec(seed=seed))
    return robot, teleop


def test_discovery_registers_both_types_without_side_effects():
    from lerobot.configs.parser import load_plugin
    from lerobot.robots.config import RobotConfig
    from lerobot.teleoperators.config import TeleoperatorConfig

    from tasa_data.lerobot_devices import shared_sim

    before = set(_device_threads())
    load_plugin(PKG)  # what --robot.discover_packages_path does: the package and every direct submodule
    assert "tasa_follower" in RobotConfig.get_known_choices()
    assert "tasa_leader" in TeleoperatorConfig.get_known_choices()
    assert set(_device_threads()) == before
    assert shared_sim.active_worlds() == {}


def test_factories_find_the_device_classes_by_lerobot_naming(tmp_path):
    from lerobot.robots.utils import make_robot_from_config
    from lerobot.teleoperators.utils import make_teleoperator_from_config

    from tasa_data.lerobot_devices.tasa_follower import TasaFollower
    from tasa_data.lerobot_devices.tasa_leader import TasaLeader

    robot_cfg, teleop_cfg = _configs(tmp_path)
    robot = make_robot_from_config(robot_cfg)
    teleop = make_teleoperator_from_config(teleop_cfg)
    assert isinstance(robot, TasaFollower) and isinstance(teleop, TasaLeader)
    assert not robot.is_connected and not teleop.is_connected
    assert robot.cameras == {}  # lerobot-record sizes its image writers from it


def test_features_come_from_the_hand_profile_and_flatten_as_lerobot_record_does(tmp_path):
    from lerobot.utils.feature_utils import hw_to_dataset_features

    from tasa_data.lerobot_devices.tasa_follower import TasaFollower
    from tasa_data.lerobot_devices.tasa_leader import TasaLeader

    robot_cfg, teleop_cfg = _configs(tmp_path)
    robot, teleop = TasaFollower(robot_cfg), TasaLeader(teleop_cfg)
    joints = [f"{n}.pos" for n in P.joint_names]
    assert list(robot.observation_features) == joints + list(P.tactile_names)
    assert set(robot.observation_features.values()) == {float}
    assert list(robot.action_features) == joints == list(teleop.action_features)
    obs = hw_to_dataset_features(robot.observation_features, "observation", use_video=False)
    # Stock recording: one observation.state holding joints and taxels, no observation.tactile.
    assert list(obs) == ["observation.state"]
    assert obs["observation.state"]["shape"] == (P.n_joints + P.n_tactile,)
    assert obs["observation.state"]["names"] == joints + list(P.tactile_names)


def test_bad_rig_is_refused_with_the_flag_named():
    from tasa_data.lerobot_devices.config_tasa_follower import TasaFollowerConfig
    from tasa_data.lerobot_devices.config_tasa_leader import TasaLeaderConfig

    with pytest.raises(ValueError, match="--robot.rig"):
        TasaFollowerConfig(rig="fake")
    with pytest.raises(ValueError, match="--teleop.rig"):
        TasaLeaderConfig(rig="both")


@pytest.fixture(scope="class")
def connected(tmp_path_factory):
    """A leader and a follower on one simulated rig, connected as lerobot-teleoperate does (teleop first)."""
    from tasa_data.lerobot_devices import shared_sim
    from tasa_data.lerobot_devices.tasa_follower import TasaFollower
    from tasa_data.lerobot_devices.tasa_leader import TasaLeader

    robot_cfg, teleop_cfg = _configs(tmp_path_factory.mktemp("pair"))
    teleop, robot = TasaLeader(teleop_cfg), TasaFollower(robot_cfg)
    teleop.connect()
    try:
        robot.connect()
        yield teleop, robot, shared_sim
    finally:
        robot.disconnect()
        teleop.disconnect()


class TestConnectedPair:
    """A leader and a follower connected on one simulated world for the whole class (torn down after it)."""

    def test_leader_and_follower_share_one_world(self, connected):
        teleop, robot, shared_sim = connected
        assert teleop.sim is robot.sim is not None
        assert list(shared_sim.active_worlds().values()) == [2]

    def test_leader_action_is_calibrated_follower_targets_within_limits(self, connected):
        teleop, robot, _ = connected
        seen = []
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and len(seen) < 20:
            action = teleop.get_action()
            assert list(action) == list(robot.action_features)
            seen.append([action[k] for k in robot.action_features])
            time.sleep(0.02)
        q = np.asarray(seen)
        lo, hi = P.joint_limits.T
        assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)
        # The simulated operator moves the leader; its calibration maps counts back to the operator's targets.
        expected = teleop.sim.calibration.to_follower(teleop.leader.latest().angles)
        np.testing.assert_allclose(list(teleop.get_action().values()), P.clip_to_limits(expected), atol=0.01)

    def test_follower_reaches_a_sent_target_and_clips_out_of_range(self, connected):
        _, robot, _ = connected
        target = P.home_pose + 0.1 * (P.joint_limits[:, 1] - P.home_pose)
        keys = list(robot.action_features)
        # The budget is simulated time (5 s of the world), so a busy host that slows the world only makes the
        # test take longer; the wall-clock cap only catches a world that stopped.
        sim_start = robot.sim.stats()["sim_s"]
        wall_cap = time.monotonic() + 180.0
        err = np.inf
        while robot.sim.stats()["sim_s"] - sim_start < 5.0 and time.monotonic() < wall_cap:
            robot.send_action(dict(zip(keys, target)))  # the stale-target hold needs fresh targets
            obs = robot.get_observation()
            err = np.max(np.abs(np.array([obs[k] for k in keys]) - target))
            if err < 0.05:
                break
            time.sleep(0.02)
        assert err < 0.05, f"{err:.3f} rad off after {robot.sim.stats()['sim_s'] - sim_start:.1f} s of simulated time"
        sent = robot.send_action(dict(zip(keys, P.joint_limits[:, 1] + 1.0)))
        np.testing.assert_allclose([sent[k] for k in keys], P.joint_limits[:, 1])

    def test_observation_tactile_is_baseline_subtracted(self, connected):
        _, robot, _ = connected
        # The stream runs at 100 Hz: compare against the sample the observation was built from (no new frame
        # may arrive between the two reads).
        for _ in range(50):
            before = robot.xela.latest()
            obs = robot.get_observation()
            after = robot.xela.latest()
            if before.counter == after.counter:
                break
        tactile = np.array([obs[n] for n in P.tactile_names])
        raw = after.raw.reshape(-1)
        np.testing.assert_allclose(tactile, raw - robot.xela.baseline.reshape(-1), rtol=0, atol=1e-3)
        assert np.median(raw) > 10_000  # raw uSkin counts sit near mid-scale...
        assert np.median(np.abs(tactile)) < 1_000  # ...the observation does not

    def test_action_without_the_joints_is_refused(self, connected):
        from tasa_data.lerobot_devices.tasa_follower import FollowerError

        _, robot, _ = connected
        with pytest.raises(FollowerError, match="index_0.pos"):
            robot.send_action({"shoulder_pan.pos": 0.0})


def test_disconnect_turns_the_hand_off_and_stops_the_world_after_the_last_lease(tmp_path):
    from tasa_data.lerobot_devices import shared_sim
    from tasa_data.lerobot_devices.tasa_follower import TasaFollower
    from tasa_data.lerobot_devices.tasa_leader import TasaLeader

    robot_cfg, teleop_cfg = _configs(tmp_path, seed=10, capture_baseline=False)
    key = robot_cfg.sim.key(robot_cfg.profile)
    teleop, robot = TasaLeader(teleop_cfg), TasaFollower(robot_cfg)
    teleop.connect()
    robot.connect()
    observer = shared_sim.lease(robot_cfg.sim)  # keeps the world up to watch the simulated hand turn off
    hand, sim = robot.hand, robot.sim
    assert sim.allegro.servo_on
    teleop.disconnect()
    assert shared_sim.active_worlds()[key] == 2  # the follower (and the observer) still hold the world
    assert hand.connected
    robot.disconnect()
    robot.disconnect()  # idempotent
    assert not hand.connected
    deadline = time.monotonic() + 10.0
    while sim.allegro.servo_on and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not sim.allegro.servo_on  # the driver's shut-down sequence reached the hand
    observer.release()
    assert key not in shared_sim.active_worlds()
    assert _wait_no_device_threads() == []


def test_differently_seeded_devices_get_their_own_worlds(tmp_path):
    from tasa_data.lerobot_devices import shared_sim
    from tasa_data.lerobot_devices.shared_sim import SimRigSpec

    a = shared_sim.lease(SimRigSpec(seed=21), role="leader")
    b = shared_sim.lease(SimRigSpec(seed=22), role="leader")
    c = shared_sim.lease(SimRigSpec(seed=21), role="follower")
    try:
        assert a.sim is c.sim and a.sim is not b.sim
        assert sorted(shared_sim.active_worlds().values()) == [1, 2]
        with pytest.raises(RuntimeError, match="already has a leader"):
            shared_sim.lease(SimRigSpec(seed=21), role="leader")  # one servo chain per world
    finally:
        for lease in (a, b, c, c):  # a second release of the same lease is ignored
            lease.release()
    assert shared_sim.active_worlds() == {}
    assert _wait_no_device_threads() == []


def test_leader_calibration_on_sim_is_non_interactive_and_saved(tmp_path):
    from tasa_data.drivers.dynamixel.calibration import LeaderCalibration
    from tasa_data.lerobot_devices.tasa_leader import TasaLeader

    _, teleop_cfg = _configs(tmp_path, seed=30)
    teleop = TasaLeader(teleop_cfg)
    teleop.ask = lambda prompt: pytest.fail(f"rig=sim asked {prompt!r}")
    said: list[str] = []
    teleop.say = said.append
    teleop.connect(calibrate=False)
    try:
        sim_cal = teleop.sim.calibration
        teleop.calibrate()
        cal = teleop.leader.calibration
        assert cal.id != sim_cal.id
        np.testing.assert_allclose(cal.offsets, sim_cal.offsets)  # the simulated leader's assembly, recovered
        saved = LeaderCalibration.load(tmp_path / "teleop" / "lab.tasa_leader.json", P)
        assert saved.id == cal.id
        assert any(cal.id in line for line in said)
    finally:
        teleop.disconnect()


def test_real_rig_calibration_dialogue_waits_for_enter():
    from tasa_data.lerobot_devices.tasa_leader import LeaderTeleopError, calibration_dialogue

    asked, said = [], []
    calibration_dialogue(P, P.home_pose, ask=asked.append, say=said.append)
    assert len(asked) == 1 and "Enter" in asked[0]
    assert all(name in said[0] for name in P.joint_names)

    def closed(_prompt):
        raise EOFError

    with pytest.raises(LeaderTeleopError, match="nothing calibrated"):
        calibration_dialogue(P, P.home_pose, ask=closed, say=said.append)


def test_follower_calibrate_is_a_reported_no_op(tmp_path, capsys):
    from tasa_data.lerobot_devices.tasa_follower import TasaFollower

    robot_cfg, _ = _configs(tmp_path)
    robot = TasaFollower(robot_cfg)
    assert robot.is_calibrated
    robot.calibrate()
    assert "absolute joint encoders" in capsys.readouterr().out


def test_calibrate_entry_drops_plugin_arguments():
    from tasa_data.lerobot_devices.calibrate import strip_plugin_args

    args = [
        "--teleop.discover_packages_path=tasa_data.lerobot_devices",
        "--teleop.type=tasa_leader",
        "--robot.discover_packages_path",
        "tasa_data.lerobot_devices",
        "--teleop.rig=sim",
    ]
    assert strip_plugin_args(args) == ["--teleop.type=tasa_leader", "--teleop.rig=sim"]


def test_real_rig_flags_reach_the_driver_configs():
    import draccus

    from tasa_data.lerobot_devices.config_tasa_follower import TasaFollowerConfig
    from tasa_data.lerobot_devices.config_tasa_leader import TasaLeaderConfig

    leader = draccus.parse(
        TasaLeaderConfig,
        args=[
            "--leader.port=/dev/ttyUSB1",
            "--leader.ids=[11,12,13,14,15,16,17,18]",
            "--leader.calibration_path=l.json",
        ],
    )
    assert leader.leader.port == "/dev/ttyUSB1" and leader.leader.ids == tuple(range(11, 19))
    follower = draccus.parse(
        TasaFollowerConfig,
        args=["--allegro.channel=can1", "--xela.url=ws://10.0.0.2:5000", "--sim.condition={diameter: 0.7}"],
    )
    assert (follower.allegro.channel, follower.xela.url) == ("can1", "ws://10.0.0.2:5000")
    assert follower.sim.condition == {"diameter": 0.7}


def test_real_rig_without_devices_fails_clearly_and_leaves_nothing_running(tmp_path):
    from tasa_data.drivers.errors import DeviceNotFoundError
    from tasa_data.drivers.xela.driver import XelaConfig
    from tasa_data.lerobot_devices.config_tasa_follower import TasaFollowerConfig
    from tasa_data.lerobot_devices.config_tasa_leader import TasaLeaderConfig
    from tasa_data.lerobot_devices.tasa_follower import TasaFollower
    from tasa_data.lerobot_devices.tasa_leader import TasaLeader

    robot = TasaFollower(
        TasaFollowerConfig(
            calibration_dir=tmp_path,
            xela=XelaConfig(url="ws://127.0.0.1:9", connect_timeout_s=0.5, reconnect_max_s=0.2),
        )
    )
    with pytest.raises(DeviceNotFoundError, match="ws://127.0.0.1:9"):
        robot.connect()
    assert not robot.is_connected
    teleop = TasaLeader(TasaLeaderConfig(calibration_dir=tmp_path))
    teleop.config.leader.port = str(tmp_path / "no-such-u2d2")
    teleop.config.leader.calibration_path = str(tmp_path / "first-calibration.json")  # not written yet: fine
    with pytest.raises(DeviceNotFoundError, match="no-such-u2d2"):
        teleop.connect()
    assert not teleop.is_connected
    assert _wait_no_device_threads() == []
