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
