"""Simulated rig geometry: forward kinematics, Jacobians, taxels and the taxel kernel (the contact is MuJoCo's)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tasa_data.hand import DEFAULT_PROFILE, FOUR_FINGER_PROFILE, HandProfile
from tasa_data.sim.contact import TaxelKernel, closest_points_segments
from tasa_data.sim.kinematics import TIP_RADIUS_M, HandKinematics
from tasa_data.sim.operator import pinch_library, project_to_separation, separation
from tasa_data.sim.presets import DEFAULT_PRESET

KIN = HandKinematics(DEFAULT_PROFILE)
IDX, THB = 0, 1


def test_index_fk_matches_hand_computed_poses():
    q = np.zeros(DEFAULT_PROFILE.n_joints)
    length = 0.0164 + 0.054 + 0.0384 + 0.0267
    s, c = np.sin(np.deg2rad(5.0)), np.cos(np.deg2rad(5.0))
    expected = np.array([0.0, -0.0435 - length * s, -0.001542 + length * c])
    np.testing.assert_allclose(KIN.fk(q).tip_pos[0, IDX], expected, atol=1e-9)
    # Proximal joint (index_1, axis y) at 90 deg: the rest of the finger points along +x (toward the palm side).
    q[1] = np.pi / 2
    rest = 0.054 + 0.0384 + 0.0267
    local = np.array([rest, 0.0, 0.0164])  # in the rotated base frame
    expected = np.array([0.0, -0.0435, -0.001542]) + np.array([local[0], -local[2] * s, local[2] * c])
    np.testing.assert_allclose(KIN.fk(q).tip_pos[0, IDX], expected, atol=1e-9)


def test_thumb_fk_matches_an_independent_rotation_chain():
    rng = np.random.default_rng(0)
    lim = DEFAULT_PROFILE.joint_limits
    q = rng.uniform(lim[:, 0], lim[:, 1])
    qt = q[4:]
    # Independent: scipy rotations, method.md numbers, thumb_0 about -x (see the kinematics docstring).
    R = Rotation.from_quat([0.521334, -0.521334, 0.477714, 0.477714])  # scipy takes (x, y, z, w)
    p = np.array([-0.0182, -0.019333, -0.045987])
    R = R * Rotation.from_rotvec(qt[0] * np.array([-1.0, 0, 0]))
    p = p + R.apply([-0.027, -0.005, 0.0399])
    R = R * Rotation.from_rotvec(qt[1] * np.array([0, 0, -1.0]))
    p = p + R.apply([0, 0, 0.0177])
    R = R * Rotation.from_rotvec(qt[2] * np.array([0, 1.0, 0]))
    p = p + R.apply([0, 0, 0.0514])
    R = R * Rotation.from_rotvec(qt[3] * np.array([0, 1.0, 0]))
    p = p + R.apply([0, 0, 0.0423])
    st = KIN.fk(q)
    np.testing.assert_allclose(st.tip_pos[0, THB], p, atol=1e-6)  # the published quaternion is not quite unit
    np.testing.assert_allclose(st.tip_rot[0, THB], R.as_matrix(), atol=1e-5)


def test_random_poses_touch_rarely_like_the_published_model():
    lim = DEFAULT_PROFILE.joint_limits
    q = np.random.default_rng(1).uniform(lim[:, 0], lim[:, 1], size=(20000, DEFAULT_PROFILE.n_joints))
    d = np.linalg.norm(KIN.fk(q).tip_pos[:, IDX] - KIN.fk(q).tip_pos[:, THB], axis=-1)
    assert 0.008 < np.mean(d < 2 * TIP_RADIUS_M) < 0.025  # method.md: about 1.5 %


def test_point_jacobian_matches_finite_differences():
    rng = np.random.default_rng(2)
    lim = DEFAULT_PROFILE.joint_limits
    q = rng.uniform(lim[:, 0], lim[:, 1], size=(5, DEFAULT_PROFILE.n_joints))
    st = KIN.fk(q)
    local = np.array([0.004, -0.003, 0.01])  # a point fixed in each distal frame
    for tip in (IDX, THB):
        pts = st.tip_pos[:, tip] + np.einsum("bij,j->bi", st.tip_rot[:, tip], local)
        J = KIN.point_jacobian(st, tip, pts)
        h = 1e-6
        for j in range(DEFAULT_PROFILE.n_joints):
            dq = q.copy()
            dq[:, j] += h
            s2 = KIN.fk(dq)
            p2 = s2.tip_pos[:, tip] + np.einsum("bij,j->bi", s2.tip_rot[:, tip], local)
            np.testing.assert_allclose(J[:, :, j], (p2 - pts) / h, atol=1e-5)


def test_contact_jacobian_matches_finite_differences_of_the_separation():
    q = pinch_library(DEFAULT_PROFILE, DEFAULT_PRESET)[(IDX, THB)][:6]
    q, _ = project_to_separation(KIN, q, IDX, THB, 0.002)
    sep, grad = separation(KIN, q, IDX, THB)
    h = 1e-6
    for j in range(DEFAULT_PROFILE.n_joints):
        dq = q.copy()
        dq[:, j] += h
        s2, _ = separation(KIN, dq, IDX, THB)
        np.testing.assert_allclose(grad[:, j], (s2 - sep) / h, atol=2e-4)


def test_segment_closest_points_cases():
    a0, a1 = np.array([0.0, 0, 0]), np.array([1.0, 0, 0])
    c1, c2 = closest_points_segments(a0, a1, np.array([0.5, 1.0, -1.0]), np.array([0.5, 1.0, 1.0]))
    np.testing.assert_allclose(c1, [0.5, 0, 0])
    np.testing.assert_allclose(c2, [0.5, 1.0, 0])
    c1, c2 = closest_points_segments(a0, a1, np.array([2.0, 1.0, 0]), np.array([3.0, 1.0, 0]))  # parallel, apart
    np.testing.assert_allclose(c1, [1.0, 0, 0])
    np.testing.assert_allclose(c2, [2.0, 1.0, 0])


def test_taxels_follow_the_profile_layout_on_the_tip_surface():
    n = DEFAULT_PROFILE.taxels_per_tip
    assert KIN.taxel_local.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(KIN.taxel_normal_local, axis=1), 1.0)
    on_sphere = KIN.taxel_local[:, 2] >= 0
    np.testing.assert_allclose(np.linalg.norm(KIN.taxel_local[on_sphere], axis=1), TIP_RADIUS_M)
    assert np.mean(KIN.taxel_normal_local[:, 0]) > 0.4  # the pad faces +x of the distal frame
    # Neighbouring taxels sit about one pitch apart.
    d = np.linalg.norm(KIN.taxel_local[:, None] - KIN.taxel_local[None], axis=-1) + np.eye(n)
    assert np.median(d.min(axis=1)) == pytest.approx(DEFAULT_PRESET.taxel_pitch_m, rel=0.15)
    other = HandKinematics(HandProfile(taxel_rows=(2, 4, 6, 6, 6, 6)))
    assert other.taxel_local.shape == (30, 3)


def test_taxel_kernel_reads_a_pad_load_as_compression_and_ignores_the_back():
    # The world's contact is MuJoCo's now (tests/test_mujoco_contact.py); what stays here is the kernel that
    # spreads a contact load over the taxels.
    kernel = TaxelKernel(DEFAULT_PRESET)
    st = KIN.fk(DEFAULT_PROFILE.home_pose)
    taxels = KIN.taxels(st)
    pos, normal = taxels[0][:, IDX], taxels[1][:, IDX]
    centre = pos.mean(axis=1)
    outward = normal.mean(axis=1)
    outward /= np.linalg.norm(outward, axis=-1, keepdims=True)
    force = -1.0 * outward  # 1 N pressing into the pad
    load = kernel.taxel_load(taxels, IDX, centre, force, outward)
    assert load.shape == (1, DEFAULT_PROFILE.taxels_per_tip, 3)
    assert np.all(load[..., 2] >= -1e-12) and load[..., 2].sum() == pytest.approx(1.0, rel=0.5)
    back = kernel.taxel_load(taxels, IDX, st.tip_pos[:, IDX] - TIP_RADIUS_M * outward, force, -outward)
    assert np.abs(back).sum() < 1e-3 * np.abs(load).sum()


def test_four_finger_profile_has_every_tip():
    kin = HandKinematics(FOUR_FINGER_PROFILE)
    st = kin.fk(FOUR_FINGER_PROFILE.home_pose)
    assert st.tip_pos.shape == (1, 4, 3)
    assert kin.taxels(st)[0].shape == (1, 4, FOUR_FINGER_PROFILE.taxels_per_tip, 3)
    with pytest.raises(ValueError, match="left Allegro"):
        HandKinematics(HandProfile(handedness="right"))
