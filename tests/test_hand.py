"""The hand profile: sizes, names, limits and the dataset feature spec."""

import subprocess
import sys

import numpy as np
import pytest

from tasa_data.hand import (
    ALLEGRO_FINGERS,
    DEFAULT_PROFILE,
    FOUR_FINGER_PROFILE,
    HandProfile,
    get_profile,
    taxel_layout_from_rows,
    timing_key,
)


def test_default_profile_sizes():
    p = DEFAULT_PROFILE
    assert p.handedness == "left"
    assert p.active_joint_indices == (0, 1, 2, 3, 12, 13, 14, 15)
    assert p.joint_names == (
        "index_0",
        "index_1",
        "index_2",
        "index_3",
        "thumb_0",
        "thumb_1",
        "thumb_2",
        "thumb_3",
    )
    assert p.n_joints == 8
    assert p.tip_names == ("index_tip", "thumb_tip")
    assert p.taxels_per_tip == 30
    assert p.tactile_shape == (2, 30, 3)
    assert p.n_tactile == 180
    assert p.selftouch_input_dim == 16
    assert p.selftouch_output_dim == 188
    assert p.motion_input_dim("rt_self") == 368
    assert p.motion_input_dim("rt_only") == 188
    assert p.motion_input_dim("rt_ext") == 368
    assert p.motion_output_dim == 196
    with pytest.raises(ValueError, match="unknown motion variant"):
        p.motion_input_dim("rt_nope")


def test_four_finger_profile_sizes():
    p = FOUR_FINGER_PROFILE
    assert p.n_joints == 16
    assert p.active_joint_indices == tuple(range(16))
    assert p.n_tactile == 360
    assert p.selftouch_output_dim == 376
    assert p.motion_input_dim("rt_self") == 16 + 720
    assert p.motion_output_dim == 360 + 32
    assert len(p.tactile_names) == 360
    assert p.feature_spec()["observation.tactile"]["shape"] == (360,)


def test_active_fingers_keep_bus_order_and_validate():
    assert HandProfile(active_fingers=("thumb", "index")).active_fingers == ("index", "thumb")
    with pytest.raises(ValueError, match="each must be one of"):
        HandProfile(active_fingers=("pinky",))
    with pytest.raises(ValueError, match="twice"):
        HandProfile(active_fingers=("index", "index"))
    with pytest.raises(ValueError, match="handedness"):
        HandProfile(handedness="middle")  # type: ignore[arg-type]


def test_joint_limits_right_and_left():
    right = HandProfile(handedness="right")
    left = DEFAULT_PROFILE
    assert right.joint_limits_all.shape == (16, 2)
    np.testing.assert_allclose(right.joint_limits_all[0], (-0.47, 0.47))
    np.testing.assert_allclose(right.joint_limits_all[1], (-0.196, 1.61))
    np.testing.assert_allclose(right.joint_limits_all[12], (0.263, 1.396))
    np.testing.assert_allclose(right.joint_limits_all[15], (-0.162, 1.719))
    # The left hand mirrors the thumb rotation only.
    np.testing.assert_allclose(left.joint_limits_all[12], (-1.396, -0.263))
    np.testing.assert_allclose(left.joint_limits_all[13:], right.joint_limits_all[13:])
    np.testing.assert_allclose(left.joint_limits_all[:12], right.joint_limits_all[:12])
    assert np.all(left.joint_limits_all[:, 0] < left.joint_limits_all[:, 1])


def test_home_pose_within_limits_and_mirrored():
    for p in (DEFAULT_PROFILE, HandProfile(handedness="right")):
        lo, hi = p.joint_limits_all.T
        assert np.all((p.home_pose_all >= lo) & (p.home_pose_all <= hi))
    np.testing.assert_allclose(np.rad2deg(HandProfile(handedness="right").home_pose_all[12]), 60)
    np.testing.assert_allclose(np.rad2deg(DEFAULT_PROFILE.home_pose_all[12]), -60)
    np.testing.assert_allclose(np.rad2deg(DEFAULT_PROFILE.home_pose[:4]), (0, -10, 45, 45))


def test_expand_and_clip_targets():
    p = DEFAULT_PROFILE
    q = np.full(p.n_joints, 5.0)
    clipped = p.clip_to_limits(q)
    np.testing.assert_allclose(clipped, p.joint_limits[:, 1])
    full = p.expand_targets(clipped)
    assert full.shape == (16,)
    np.testing.assert_allclose(full[list(p.active_joint_indices)], clipped)
    np.testing.assert_allclose(full[4:8], p.home_pose_all[4:8])
    with pytest.raises(ValueError, match="expected 8"):
        p.expand_targets(np.zeros(3))
    held = HandProfile(hold_pose_deg=tuple([0.0] * 16))
    np.testing.assert_allclose(held.expand_targets(held.home_pose)[4:12], np.clip(0.0, *held.joint_limits_all[4:12].T))


def test_pwm_caps():
    caps = DEFAULT_PROFILE.pwm_caps_all
    np.testing.assert_array_equal(caps[:4], (375, 675, 450, 285))
    np.testing.assert_array_equal(caps[12:], (525, 405, 270, 270))
    assert caps.max() <= 1200


def test_taxel_layout_rows():
    layout = taxel_layout_from_rows((4, 5, 6, 6, 5, 4))
    assert layout.shape == (30, 2)
    assert len({tuple(x) for x in layout}) == 30
    np.testing.assert_allclose(layout.mean(axis=0), 0.0, atol=1e-12)
    other = HandProfile(taxel_rows=(2, 4, 6, 6, 6, 6))
    assert other.taxels_per_tip == 30
    assert DEFAULT_PROFILE.fingertips[0].layout_array().shape == (30, 2)


def test_tactile_names_order_and_tip_slices():
    p = DEFAULT_PROFILE
    names = p.tactile_names
    assert names[0] == "index_tip_t00_x"
    assert names[2] == "index_tip_t00_z"
    assert names[3] == "index_tip_t01_x"
    assert names[90] == "thumb_tip_t00_x"
    assert p.tip_slice("thumb_tip") == slice(90, 180)
    assert len(set(names)) == len(names)


def test_profile_dict_round_trip():
    for p in (
        DEFAULT_PROFILE,
        FOUR_FINGER_PROFILE,
        HandProfile(handedness="right", hold_pose_deg=(1.0,) * 16),
    ):
        assert HandProfile.from_dict(p.to_dict()) == p
    with pytest.raises(ValueError, match="unknown hand profile keys"):
        HandProfile.from_dict({"fingers": ["index"]})
    assert get_profile("four_finger").active_fingers == ALLEGRO_FINGERS
    with pytest.raises(ValueError, match="unknown hand profile"):
        get_profile("six_finger")


def test_feature_spec_contract():
    spec = DEFAULT_PROFILE.feature_spec()
    assert spec["observation.state"] == {
        "dtype": "float32",
        "shape": (8,),
        "names": list(DEFAULT_PROFILE.joint_names),
    }
    assert spec["observation.tactile"]["shape"] == (180,)
    assert spec["action"]["shape"] == (8,)
    assert spec[timing_key("tick")] == {"dtype": "int64", "shape": (1,), "names": None}
    assert not any(k.startswith("observation.") for k in spec if k.startswith("timing."))
    assert set(DEFAULT_PROFILE.feature_spec(include_timing=False)) == {
        "observation.state",
        "observation.tactile",
        "action",
    }


@pytest.mark.parametrize("profile", [DEFAULT_PROFILE, FOUR_FINGER_PROFILE], ids=["default", "four_finger"])
def test_feature_spec_round_trips_through_lerobot(tmp_path, profile):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "ds"
    ds = LeRobotDataset.create("local/hand_test", fps=10, features=profile.feature_spec(), root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for t in range(5):
        frame = {
            "observation.state": rng.normal(size=profile.n_joints).astype(np.float32),
            "observation.tactile": rng.normal(size=profile.n_tactile).astype(np.float32),
            "action": rng.normal(size=profile.n_joints).astype(np.float32),
            "task": "self touch",
        }
        for stream in ("tick", "follower", "tactile", "action", "leader"):
            frame[timing_key(stream)] = np.array([1_768_000_000_000_000_000 + t * 100_000_000], dtype=np.int64)
        ds.add_frame(frame)
    ds.save_episode()
    ds.finalize()
    loaded = LeRobotDataset("local/hand_test", root=root)
    assert loaded.num_episodes == 1 and loaded.num_frames == 5
    for key, ft in profile.feature_spec().items():
        assert tuple(loaded.features[key]["shape"]) == tuple(ft["shape"])
        assert loaded.features[key]["dtype"] == ft["dtype"]
    item = loaded[4]
    assert item["observation.tactile"].shape == (profile.n_tactile,)
    assert int(item[timing_key("tick")]) == 1_768_000_000_000_000_000 + 4 * 100_000_000


def test_import_is_light():
    code = "import sys, tasa_data, tasa_data.hand; print('torch' in sys.modules, 'lerobot' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]
