"""Rollouts record labelled evaluation episodes: sim predicate outcomes, the real rig's verdict and safe stop."""

import numpy as np
import pytest

from tasa_data.datasets.loading import load_episodes
from tasa_data.datasets.sidecar import read_episodes
from tasa_data.evaluation.rollout import RigTrialRunner, RolloutError, SimTrialRunner, TrialResult, run_rollouts
from tasa_data.evaluation.rollout import trial_seed as seed_of
from tasa_data.hand import DEFAULT_PROFILE as P
from tasa_data.hand import TIMING_STREAMS, timing_key


class Hold:
    """A controller that keeps the measured joints (counts its resets)."""

    def __init__(self):
        self.resets = 0

    def reset(self):
        self.resets += 1

    def __call__(self, q, tactile):
        return np.asarray(q, dtype=np.float64)


class ScriptedRunner:
    """Trials whose outcome is fixed by the seed's parity: no simulator needed."""

    rig_kind = "sim"

    def run_trial(self, controller, condition, trial, seed):
        controller.reset()
        T = 5
        q = np.tile(P.home_pose, (T, 1)).astype(np.float32)
        frames = {"observation.state": q, "observation.tactile": np.zeros((T, P.n_tactile), np.float32), "action": q}
        for s in TIMING_STREAMS:
            frames[timing_key(s)] = np.arange(T, dtype=np.int64).reshape(T, 1)
        return TrialResult(frames, success=seed % 2 == 0, seed=seed)


def test_run_rollouts_labels_every_trial(tmp_path):
    conds = [{"diameter": 0.7, "angle": -20}, {"diameter": 0.9, "angle": 10}]
    ctrl = Hold()
    summary = run_rollouts(ScriptedRunner(), ctrl, tmp_path / "ev", "pencil", "RT only", conds, trials=3, seed=0)
    assert summary.trials == 6 and len(summary.episodes) == 6 and ctrl.resets == 6
    recs = read_episodes(tmp_path / "ev")
    assert [r.outcome for r in recs[:3]] == ["success", "failure", "success"]  # seeds 0, 1, 2
    assert {r.extra["policy"] for r in recs} == {"RT only"}
    assert recs[3].condition == {"diameter": 0.9, "angle": 10} and recs[3].split == "test"
    assert recs[0].split == "train"
    assert summary.successes == sum(r.outcome == "success" for r in recs)
    assert load_episodes(tmp_path / "ev", split=None).num_episodes == 6
    # the same (condition, trial) gets the same seed whichever policy runs it
    assert recs[4].extra["seed"] == seed_of(0, 8, 1)  # (0.9, +10) is condition 8 in table order


class FakeHand:
    def __init__(self):
        self.q16 = P.hold_pose_all.copy()
        self.sent = []

    def state(self):
        return type("S", (), {"q": self.q16.copy(), "timestamp_ns": 1})()

    def target(self):
        return (self.q16.copy(), 1)

    def set_targets(self, q):
        self.sent.append(np.asarray(q, dtype=np.float64))
        self.q16[list(P.active_joint_indices)] = q


class FakeXela:
    def latest(self):
        return type("T", (), {"values": np.zeros(P.tactile_shape, np.float32), "timestamp_ns": 2})()


def test_rig_runner_asks_verdict_redoes_and_returns_home(tmp_path):
    rig = type("Rig", (), {"hand": FakeHand(), "xela": FakeXela(), "kind": "fake"})()
    answers = iter(["", "maybe", "r", "", "y", "", "n"])
    prompts = []

    def prompt(text):
        prompts.append(text)
        return next(answers)

    def away(q, tactile):
        return np.asarray(q) + 0.1  # drift away from home every tick

    away.reset = lambda: None
    runner = RigTrialRunner(rig, "pencil", P, steps=4, prompt=prompt, return_s=0.5, sleep=lambda s: None)
    summary = run_rollouts(runner, away, tmp_path / "real", "pencil", "RT+Self", [{"diameter": 2.0, "angle": 0}], 2)
    recs = read_episodes(tmp_path / "real")
    assert [r.outcome for r in recs] == ["success", "failure"] and summary.successes == 1
    assert recs[0].rig == "fake" and recs[0].length == 4
    assert sum("set up" in p for p in prompts) == 3  # the redone trial was set up again
    assert np.allclose(rig.hand.sent[-1], P.clip_to_limits(P.home_pose))  # safe stop ends at home


def test_sim_runner_refuses_condition_less_task():
    with pytest.raises(RolloutError, match="no success predicate"):
        SimTrialRunner("self_touch")


@pytest.mark.e2e
def test_sim_rollout_records_predicate_outcomes(tmp_path):
    pytest.importorskip("tasa_data.sim.expert", reason="the simulator's object tasks are not built yet")
    runner = SimTrialRunner("pencil", P, steps=20)
    summary = run_rollouts(runner, Hold(), tmp_path / "sim", "pencil", "hold", [{"diameter": 2.0, "angle": 0}], 2)
    recs = read_episodes(tmp_path / "sim")
    assert len(recs) == 2 and all(r.outcome in ("success", "failure") for r in recs)
    assert summary.trials == 2
    from tasa_data.datasets.sidecar import load_ground_truth

    assert "contact" in load_ground_truth(tmp_path / "sim", recs[0].episode_index)


# ----- batched simulated trials (one World of B trials, one policy call per tick) -----


def test_trial_batches_cover_every_trial_in_order_and_evenly():
    from tasa_data.evaluation.rollout import trial_batches

    assert trial_batches(0, 10) == []
    assert trial_batches(25, 10) == [(0, 8), (8, 16), (16, 25)]  # three batches of 8-9, not 10 + 10 + 5
    assert trial_batches(20, 10) == [(0, 10), (10, 20)]
    assert trial_batches(3, 1) == [(0, 1), (1, 2), (2, 3)]
    assert trial_batches(4, 100) == [(0, 4)]


def motion_checkpoint(root, variant="rt_self"):
    """An untrained tasa_motion checkpoint (with its self-touch FCN for rt_self / rt_ext), as tasa-train writes."""
    import torch
    from policy_data import selftouch_checkpoint

    from tasa_data.policies import checkpoints
    from tasa_data.policies.configuration_tasa_motion import TasaMotionConfig
    from tasa_data.policies.modeling_tasa_motion import TasaMotionPolicy
    from tasa_data.policies.processor_tasa_motion import make_tasa_motion_pre_post_processors
    from tasa_data.policies.training import policy_features

    lo, hi = P.joint_limits[:, 0], P.joint_limits[:, 1]
    stats = {
        "observation.state": {"min": lo, "max": hi},
        "action": {"min": lo, "max": hi},
        "observation.tactile": {"min": np.zeros(P.n_tactile), "max": np.full(P.n_tactile, 300.0)},
    }
    st = None if variant == "rt_only" else str(selftouch_checkpoint(root / "selftouch"))
    cfg = TasaMotionConfig(device="cpu", push_to_hub=False, variant=variant, selftouch_path=st)

    class _Arrays:
        n_joints, n_tactile = P.n_joints, P.n_tactile

    cfg.input_features, cfg.output_features = policy_features(_Arrays())  # type: ignore[arg-type]
    torch.manual_seed(0)
    policy = TasaMotionPolicy(cfg, dataset_stats=stats)
    pre, post = make_tasa_motion_pre_post_processors(cfg, dataset_stats=stats)
    return checkpoints.save_pretrained(root / "motion", policy, pre, post)


@pytest.fixture(scope="module")
def motion_ckpt(tmp_path_factory):
    return motion_checkpoint(tmp_path_factory.mktemp("motion"))


@pytest.mark.parametrize("variant", ["rt_only", "rt_self"])
def test_step_batch_keeps_one_recurrent_state_per_trial(tmp_path, variant):
    from tasa_data.evaluation.policy_io import load_motion_controller

    ctrl = load_motion_controller(motion_checkpoint(tmp_path, variant))
    rng = np.random.default_rng(0)
    B, T = 5, 12
    lo, hi = P.joint_limits[:, 0], P.joint_limits[:, 1]
    q = rng.uniform(lo, hi, (T, B, P.n_joints))
    tac = rng.uniform(0, 300, (T, B, P.n_tactile))
    alone = []
    for b in range(B):  # each trial on its own, through the one-trial call (reset between trials)
        ctrl.reset()
        alone.append([ctrl(q[t, b], tac[t, b]) for t in range(T)])
    alone_arr = np.asarray(alone).transpose(1, 0, 2)  # (T, B, n)

    def batched(rows):
        ctrl.reset()
        return np.stack([ctrl.step_batch(q[t, rows], tac[t, rows]) for t in range(T)])

    together = batched(list(range(B)))
    assert together.shape == (T, B, P.n_joints)
    # float32 rounding apart (a GEMM of one row vs several), each row is its own trial
    np.testing.assert_allclose(together, alone_arr, rtol=0, atol=1e-5)
    assert np.abs(together[:, 0] - together[:, 1]).max() > 1e-3  # the trials do differ
    # a trial's commands do not depend on its batch: a pair (padded) and a single row equal the five
    np.testing.assert_allclose(batched([3, 4]), together[:, 3:], rtol=0, atol=1e-6)
    np.testing.assert_allclose(batched([2]), together[:, 2:3], rtol=0, atol=1e-6)


def _episodes(root):
    from tasa_data.datasets.sidecar import load_ground_truth

    arrays = load_episodes(root, split=None)
    recs = read_episodes(root)
    gts = [load_ground_truth(root, r.episode_index) for r in recs]
    return arrays, recs, gts


def _assert_same_trials(a, b, atol):
    (ea, ra, ga), (eb, rb, gb) = a, b
    assert [(r.condition, r.outcome, r.extra, r.length, r.split) for r in ra] == [
        (r.condition, r.outcome, r.extra, r.length, r.split) for r in rb
    ]
    np.testing.assert_array_equal(ea.lengths, eb.lengths)
    for key in ("state", "tactile", "action"):
        np.testing.assert_allclose(getattr(ea, key), getattr(eb, key), rtol=0, atol=atol, err_msg=key)
    assert ea.timing.keys() == eb.timing.keys()
    for key in ea.timing:
        np.testing.assert_array_equal(ea.timing[key], eb.timing[key])
    for x, y in zip(ga, gb, strict=True):
        assert x.keys() == y.keys()
        for key in x:
            if x[key].dtype == bool:
                np.testing.assert_array_equal(x[key], y[key], err_msg=key)
            else:  # forces (counts, N): the same rounding, scaled
                np.testing.assert_allclose(x[key], y[key], rtol=0, atol=atol * 1e3, err_msg=key)


@pytest.mark.e2e
def test_batched_sim_trials_equal_the_trials_run_one_at_a_time(tmp_path, motion_ckpt):
    pytest.importorskip("tasa_data.sim.expert", reason="the simulator's object tasks are not built yet")
    from tasa_data.evaluation.policy_io import load_motion_controller

    ctrl = load_motion_controller(motion_ckpt)
    runner = SimTrialRunner("pencil", P, steps=15)
    conds = [{"diameter": 0.7, "angle": -20}, {"diameter": 0.9, "angle": 10}]
    runs = {}
    for batch in (1, 4, 6):  # one at a time; batches of 3 (one cell each); one batch over both cells
        out = tmp_path / f"b{batch}"
        summary = run_rollouts(runner, ctrl, out, "pencil", "RT+Self", conds, trials=3, seed=5, batch_size=batch)
        assert summary.trials == 6 and summary.episodes == list(range(6))
        runs[batch] = _episodes(out)
    assert [r.extra["seed"] for r in runs[1][1]] == [seed_of(5, 0, t) for t in range(3)] + [
        seed_of(5, 8, t) for t in range(3)
    ]
    # One at a time vs batched: the policy's float32 GEMMs round differently on one row than on several, a
    # last-bit difference the simulation does not amplify (the tactile counts come out identical).
    _assert_same_trials(runs[1], runs[4], atol=1e-5)
    # Batched runs agree however the trials are grouped (a batch is padded to 4 rows: same GEMM rounding).
    _assert_same_trials(runs[4], runs[6], atol=1e-6)


@pytest.mark.e2e
def test_worker_processes_write_the_same_trials(tmp_path, motion_ckpt):
    pytest.importorskip("tasa_data.sim.expert", reason="the simulator's object tasks are not built yet")
    from functools import partial

    from tasa_data.evaluation.policy_io import load_motion_controller

    ctrl = load_motion_controller(motion_ckpt)
    runner = SimTrialRunner("coin", P, steps=8)
    conds = [{"coin": "1yen", "slot": "left"}]
    kw = dict(trials=4, seed=1, batch_size=2)
    run_rollouts(runner, ctrl, tmp_path / "here", "coin", "RT+Self", conds, **kw)
    factory = partial(load_motion_controller, motion_ckpt)
    run_rollouts(runner, ctrl, tmp_path / "pool", "coin", "RT+Self", conds, **kw, workers=2, controller_factory=factory)
    _assert_same_trials(_episodes(tmp_path / "here"), _episodes(tmp_path / "pool"), atol=1e-6)


def test_rollout_cli_takes_the_documented_conditions_and_checks_batch_size(capsys):
    from tasa_data.cli import CliError
    from tasa_data.evaluation import rollout_cli

    want = [{"diameter": 0.7, "angle": -20}]
    assert rollout_cli._conditions('[{"diameter": 0.7, "angle": -20}]') == want
    # what the config parser hands over for --conditions='[{"diameter": 0.7, "angle": -20}]' (YAML read)
    assert rollout_cli._conditions("[{'diameter': 0.7, 'angle': -20}]") == want
    with pytest.raises(CliError, match="not valid JSON"):
        rollout_cli._conditions("[{diameter")
    assert rollout_cli.main(["--policy.path=ckpt", "--batch_size=0"]) != 0
    assert "--batch_size and --workers must be positive" in capsys.readouterr().err


def test_loading_a_saved_policy_leaves_nothing_in_the_temp_folder(tmp_path, monkeypatch):
    import tempfile

    from tasa_data.evaluation.policy_io import load_pretrained
    from tasa_data.policies import checkpoints

    folder = motion_checkpoint(tmp_path, "rt_self")  # a motion policy that loads its self-touch FCN too
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    policy = load_pretrained(folder, expect=("tasa_motion",))
    assert policy.config.type == "tasa_motion" and policy.config.variant == "rt_self"
    assert list(scratch.iterdir()) == []  # lerobot's own config loader leaves a copy of config.json per load
    with pytest.raises(FileNotFoundError, match="pretrained_model"):
        checkpoints.load_config(tmp_path)
