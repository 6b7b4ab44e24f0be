"""The MuJoCo hand model matches the hand profile and the kinematic world's FK."""

import dataclasses

import mujoco
import numpy as np
import pytest

from tasa_data.hand import DEFAULT_PROFILE, FOUR_FINGER_PROFILE, HandProfile
from tasa_data.sim.kinematics import TIP_RADIUS_M, HandKinematics
from tasa_data.sim.mujoco.model import DEFAULT_PARAMS, HandModel, build_mjcf, tip_geom_name, tip_site_name
from tasa_data.sim.presets import DEFAULT_PRESET

TOL_M = 1e-4  # 0.1 mm


@pytest.mark.parametrize("profile", [DEFAULT_PROFILE, FOUR_FINGER_PROFILE], ids=["default", "four_finger"])
def test_joints_and_actuators_follow_the_profile(profile: HandProfile) -> None:
    hand = HandModel(profile)
    m = hand.model
    assert m.njnt == profile.n_joints and m.nu == profile.n_joints
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(m.njnt)]
    assert tuple(names) == profile.joint_names
    np.testing.assert_allclose(m.jnt_range, profile.joint_limits)
    assert np.all(m.jnt_limited)
    acts = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(m.nu)]
    assert tuple(acts) == profile.joint_names
    assert np.all(m.actuator_trnid[:, 0] == hand.joint_ids)
    caps = profile.pwm_caps_all[list(profile.active_joint_indices)] / DEFAULT_PRESET.pwm_per_nm
    np.testing.assert_allclose(m.actuator_forcerange, np.stack([-caps, caps], axis=1))
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], DEFAULT_PRESET.kp_nm_per_rad)
    np.testing.assert_allclose(m.actuator_biasprm[:, 1], -DEFAULT_PRESET.kp_nm_per_rad)
    np.testing.assert_allclose(m.actuator_biasprm[:, 2], -DEFAULT_PRESET.damping_nms_per_rad)
    np.testing.assert_allclose(m.actuator_ctrlrange, profile.joint_limits)
    np.testing.assert_allclose(hand.torque_cap, caps)


def test_torque_mode_has_motors_capped_by_the_profile() -> None:
    hand = HandModel(mode="torque")
    m = hand.model
    caps = DEFAULT_PROFILE.pwm_caps_all[list(DEFAULT_PROFILE.active_joint_indices)] / DEFAULT_PRESET.pwm_per_nm
    np.testing.assert_allclose(m.actuator_ctrlrange, np.stack([-caps, caps], axis=1))
    np.testing.assert_allclose(m.actuator_biasprm[:, :3], 0.0)  # a pure torque source
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], 1.0)


@pytest.mark.parametrize("profile", [DEFAULT_PROFILE, FOUR_FINGER_PROFILE], ids=["default", "four_finger"])
def test_tip_frames_equal_the_kinematic_fk(profile: HandProfile) -> None:
    hand = HandModel(profile)
    m, d = hand.model, hand.make_data()
    kin = HandKinematics(profile)
    lim = profile.joint_limits
    rng = np.random.default_rng(7)
    poses = [profile.home_pose, lim[:, 0], lim[:, 1], *rng.uniform(lim[:, 0], lim[:, 1], size=(8, profile.n_joints))]
    for q in poses:
        d.qpos[hand.qpos_adr] = q
        mujoco.mj_kinematics(m, d)
        st = kin.fk(q)
        np.testing.assert_allclose(d.site_xpos[hand.tip_site_ids], st.tip_pos[0], atol=TOL_M)
        np.testing.assert_allclose(d.site_xmat[hand.tip_site_ids].reshape(-1, 3, 3), st.tip_rot[0], atol=1e-6)
        # The tip capsule ends at the tip centre with the kinematic world's radius and length.
        for f, finger in enumerate(profile.active_fingers):
            g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, tip_geom_name(finger))
            assert m.geom_size[g, 0] == pytest.approx(TIP_RADIUS_M)
            assert 2 * m.geom_size[g, 1] == pytest.approx(DEFAULT_PRESET.capsule_length_m)
            axis = d.geom_xmat[g].reshape(3, 3)[:, 2]
            end = d.geom_xpos[g] + m.geom_size[g, 1] * np.sign(axis @ st.tip_rot[0, f, :, 2]) * axis
            np.testing.assert_allclose(end, st.tip_pos[0, f], atol=TOL_M)


def test_inactive_fingers_fixed_at_the_hold_pose() -> None:
    params = dataclasses.replace(DEFAULT_PARAMS, inactive_fingers="fixed")
    hand = HandModel(DEFAULT_PROFILE, params=params)
    m, d = hand.model, hand.make_data()
    assert m.njnt == DEFAULT_PROFILE.n_joints  # the fixed fingers add bodies, not joints
    mujoco.mj_kinematics(m, d)
    four = HandKinematics(FOUR_FINGER_PROFILE)
    st = four.fk(DEFAULT_PROFILE.hold_pose_all[list(FOUR_FINGER_PROFILE.active_joint_indices)])
    for f, finger in enumerate(FOUR_FINGER_PROFILE.active_fingers):
        if finger in DEFAULT_PROFILE.active_fingers:
            continue
        site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, tip_site_name(finger))
        np.testing.assert_allclose(d.site_xpos[site], st.tip_pos[0, f], atol=TOL_M)


def test_bad_configurations_say_why() -> None:
    with pytest.raises(ValueError, match="left"):
        build_mjcf(HandProfile(handedness="right"))
    with pytest.raises(ValueError, match="whole number"):
        build_mjcf(params=dataclasses.replace(DEFAULT_PARAMS, timestep_s=0.003))
    with pytest.raises(ValueError, match="mode"):
        build_mjcf(mode="velocity")  # type: ignore[arg-type]


def test_link_collisions_when_enabled_leave_the_home_pose_free() -> None:
    params = dataclasses.replace(DEFAULT_PARAMS, link_self_collision=True)
    for profile in (DEFAULT_PROFILE, FOUR_FINGER_PROFILE):
        hand = HandModel(profile, params=params)
        d = hand.make_data()
        d.qpos[hand.qpos_adr] = profile.home_pose
        mujoco.mj_forward(hand.model, d)
        assert d.ncon == 0


def test_four_finger_world_pinches_every_finger_with_the_thumb() -> None:
    from tasa_data.sim.mujoco.world import MujocoWorld
    from tasa_data.sim.operator import pinch_library, project_to_separation

    world = MujocoWorld(profile=FOUR_FINGER_PROFILE)
    thumb = FOUR_FINGER_PROFILE.active_fingers.index("thumb")
    for (a, b), poses in pinch_library(FOUR_FINGER_PROFILE, DEFAULT_PRESET).items():
        q_cmd, _ = project_to_separation(world.kin, poses[0][None], a, b, -0.02)
        world.reset(poses[0])
        world.run(q_cmd[0], 0.5)
        ob = world.observe()
        assert ob.raw.shape == FOUR_FINGER_PROFILE.tactile_shape
        touching = np.flatnonzero(ob.taxels.self_contact)
        assert set(touching) == {a, b} and thumb in touching
        assert ob.taxels.self_normal_n[a] > 0.3


@pytest.mark.parametrize("sign", (1.0, -1.0))
def test_joint_stops_are_hard_at_the_torque_caps(sign: float) -> None:
    """A joint driven at its torque cap rests at its stop, as the real hand's do (not 0.06 rad past it)."""
    hand = HandModel(mode="torque")
    model, data = hand.model, mujoco.MjData(hand.model)
    data.ctrl[:] = sign * model.actuator_ctrlrange[:, 1]
    for _ in range(3000):
        mujoco.mj_step(model, data)
    q = data.qpos[: model.njnt]
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    assert np.max(np.maximum(q - hi, lo - q)) < 0.01
