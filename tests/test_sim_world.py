"""Simulated world (MuJoCo): the operator's self-touch, seeds, the frame contract, learnability, rollouts, datasets."""

import numpy as np
import pytest

from tasa_data.hand import DEFAULT_PROFILE, TIMING_STREAMS, timing_key
from tasa_data.sim.generate import generate_batch, generate_episode
from tasa_data.sim.learnability import learnability
from tasa_data.sim.policy_rollout import rollout
from tasa_data.sim.presets import HARD_PRESET, get_preset
from tasa_data.sim.world import World

P = DEFAULT_PROFILE


@pytest.fixture(scope="module")
def self_touch_episodes():
    return generate_batch("self_touch", list(range(100, 124)), steps=400)


def test_frames_follow_the_dataset_contract():
    frames, gt = generate_episode("self_touch", seed=5, steps=30)
    T = 30
    assert frames["observation.state"].shape == (T, P.n_joints) and frames["observation.state"].dtype == np.float32
    assert frames["observation.tactile"].shape == (T, P.n_tactile) and frames["observation.tactile"].dtype == np.float32
    assert frames["action"].shape == (T, P.n_joints) and frames["action"].dtype == np.float32
    for s in TIMING_STREAMS:
        assert frames[timing_key(s)].shape == (T, 1) and frames[timing_key(s)].dtype == np.int64
    assert np.all(np.diff(frames[timing_key("tick")][:, 0]) == 100_000_000)
    assert np.all(frames[timing_key("tactile")] <= frames[timing_key("tick")])
    assert gt["baseline"].shape == (P.n_tactile,)
    z = gt["baseline"].reshape(P.tactile_shape)[..., 2]
    assert np.all((z > 29_000) & (z < 43_000))
    assert gt["self_force"].shape == (T, P.n_tactile) and gt["contact"].shape == (T, P.n_tips)
    lim = P.joint_limits
    assert np.all(frames["action"] >= lim[:, 0] - 1e-6) and np.all(frames["action"] <= lim[:, 1] + 1e-6)


def test_seeds_reproduce_and_do_not_depend_on_the_batch():
    a, ga = generate_episode("self_touch", seed=7, steps=40)
    b, gb = generate_episode("self_touch", seed=7, steps=40)
    batched = generate_batch("self_touch", [3, 7, 11], steps=40)[1]
    other, _ = generate_episode("self_touch", seed=8, steps=40)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
        np.testing.assert_array_equal(a[k], batched.frames[k])
    np.testing.assert_array_equal(ga["self_force"], gb["self_force"])
    assert not np.array_equal(a["observation.tactile"], other["observation.tactile"])


def test_operator_pinches_give_self_contact_in_a_good_share_of_frames(self_touch_episodes):
    contact = np.concatenate([e.ground_truth["contact"].any(-1) for e in self_touch_episodes])
    share = contact.mean()
    print(f"self-contact share of frames: {share:.2f}")
    assert 0.3 < share < 0.7
    # Every episode has some pinching and some free motion.
    per_ep = [e.ground_truth["contact"].any(-1).mean() for e in self_touch_episodes]
    assert min(per_ep) > 0.05 and max(per_ep) < 0.95


def test_tactile_is_self_touch_plus_noise(self_touch_episodes):
    ep = self_touch_episodes[0]
    tac, sf = ep.frames["observation.tactile"], ep.ground_truth["self_force"]
    free = ~ep.ground_truth["contact"].any(-1)
    assert np.abs(tac[free]).mean() < 20  # baseline-subtracted: noise and drift only
    assert np.all(sf[free] == 0)
    assert np.abs(tac - sf).mean() < 20
    z = sf.reshape(-1, *P.tactile_shape)[..., 2]
    assert z.max() > 100  # pinches load the pads well above the noise


def test_measured_joints_lag_the_command_under_contact(self_touch_episodes):
    lag_c, lag_f = [], []
    for e in self_touch_episodes:
        force = e.ground_truth["self_force_n"].sum(-1)
        lag = np.abs(e.frames["action"] - e.frames["observation.state"]).sum(-1)
        lag_c.append(lag[force > 1.0])
        lag_f.append(lag[force == 0])
    assert np.concatenate(lag_c).mean() > 1.5 * np.concatenate(lag_f).mean()


@pytest.mark.e2e
def test_selftouch_is_predictable_from_joints_and_commands(self_touch_episodes):
    # The predictability ceiling (a regressor of (q, q_cmd) against the noiseless truth, held out, on
    # self-contact segments) beside the sensor-noise ceiling, each under its own name. With 20 training
    # episodes this is a small-data figure; docs/simulation.md gives the 200-episode one.
    pairs = [(e.frames, e.ground_truth) for e in self_touch_episodes]
    out = learnability(pairs[:20], pairs[20:])
    print({k: round(v, 3) for k, v in out.items()})
    for tip in P.tip_names:
        assert out[f"ceiling_{tip}"] > 0.8
        assert out[f"ceiling_{tip}"] > 5 * out["chance"]
        assert out[f"noise_ceiling_{tip}"] > 0.95  # the sensor model alone costs little
        assert out[f"r_measured_{tip}"] <= out[f"noise_ceiling_{tip}"] + 0.02


def test_hard_preset_is_noisier():
    assert get_preset("hard") is HARD_PRESET
    assert HARD_PRESET.noise_z_counts > get_preset("default").noise_z_counts
    with pytest.raises(ValueError, match="unknown simulator preset"):
        get_preset("nope")
    frames, _gt = generate_episode("self_touch", seed=1, steps=20, preset="hard")
    assert np.isfinite(frames["observation.tactile"]).all()


def test_rollout_runs_a_policy_in_the_world():
    world = World(1, task="coin", conditions=[{"coin": "1yen", "slot": "left"}], seeds=[0])
    hold = world.grasp_command()[0].copy()
    seen = []

    def policy(q, tactile):
        seen.append((q.shape, tactile.shape))
        return hold

    out = rollout(world, policy, steps=15, reset=False)
    assert seen[0] == ((P.n_joints,), (P.n_tactile,))
    assert out.frames["action"].shape == (15, P.n_joints)
    np.testing.assert_allclose(out.frames["action"][-1], hold, atol=1e-6)
    assert out.success is False  # holding still never inserts the coin
    assert out.ground_truth["external_contact"].all()  # the coin stays pinched (held by friction alone)
    assert not world.worlds[0].dropped
    st = rollout(World(1), lambda q, t: P.home_pose, steps=5)
    assert st.success is None


@pytest.mark.e2e
def test_write_dataset_reloads_with_stock_lerobot(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tasa_data.datasets.sidecar import load_ground_truth, read_episodes
    from tasa_data.sim.generate import write_dataset

    root = tmp_path / "sim_coin"
    out = write_dataset(root, "coin", 2, steps=20, seed=4, batch_size=2)
    assert out["episodes"] == 2
    ds = LeRobotDataset("local/sim_coin", root=root)
    assert ds.num_episodes == 2 and len(ds) == 40
    recs = read_episodes(root)
    assert [r.rig for r in recs] == ["sim", "sim"]
    dart = get_preset("default").dart_sigma_rad  # object demonstrations carry their DART noise level
    assert recs[0].extra == {"preset": "default", "seed": 4, "dart_sigma_rad": dart} and recs[1].extra["seed"] == 5
    assert recs[0].condition == {"coin": "1yen", "slot": "left"} and recs[0].split == "train"
    assert recs[1].condition["slot"] == "middle" and recs[1].split == "test"
    assert recs[0].outcome in ("success", "failure") and len(recs[0].baseline) == P.n_tactile
    gt = load_ground_truth(root, 1)
    assert gt["external_force"].shape == (20, P.n_tactile)
    assert gt["executed_action"].shape == (20, P.n_joints)


def test_generator_workers_give_the_same_episodes(tmp_path):
    from tasa_data.datasets.sidecar import load_ground_truth
    from tasa_data.sim.generate import write_dataset

    a = write_dataset(tmp_path / "one", "self_touch", 2, steps=10, seed=3, batch_size=1, workers=1)
    b = write_dataset(tmp_path / "two", "self_touch", 2, steps=10, seed=3, batch_size=1, workers=2)
    assert a["episodes"] == b["episodes"] == 2
    for i in range(2):
        np.testing.assert_array_equal(
            load_ground_truth(tmp_path / "one", i)["self_force"], load_ground_truth(tmp_path / "two", i)["self_force"]
        )
