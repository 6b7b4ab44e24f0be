"""Self-touch evaluation over a dataset: oracle predictions score r ~ 1; the CLI writes JSON and the figure."""

import json

import numpy as np
import pytest
from test_eval_fixtures import write_dataset

from tasa_data.datasets.sidecar import load_ground_truth
from tasa_data.evaluation.selftouch_eval import SelfTouchEvalError, evaluate_selftouch
from tasa_data.hand import DEFAULT_PROFILE as P


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("st") / "self_touch", n=4, T=40, test_episodes=(1, 3))


def _oracle(root):
    """Predicts the simulator's noiseless self-touch force exactly (found by matching the episode's joints)."""
    truth = {}
    from tasa_data.datasets.loading import load_episodes

    arrays = load_episodes(root, split=None)
    for k in range(arrays.num_episodes):
        e = int(arrays.episode_index[k])
        truth[arrays.state[arrays.episode_slice(k)][0].tobytes()] = load_ground_truth(root, e)["self_force"]

    def predict(state, action):
        return truth[np.asarray(state, np.float32)[0].tobytes()]

    return predict


def test_oracle_prediction_gives_r_near_one_on_ground_truth_segments(dataset):
    report, episodes = evaluate_selftouch(dataset, _oracle(dataset), n_boot=200)
    assert report["n_episodes"] == 2 and report["contact_source"] == ["ground_truth"]
    assert [e.episode_index for e in episodes] == [1, 3]
    tip = report["tips"][P.tip_names[0]]
    assert tip["r_sum"]["r"] > 0.99 and tip["r_fz"]["r"] > 0.99
    assert tip["r_sum"]["n_segments"] == 2 and tip["r_sum"]["n_frames"] == 40
    # noise only: the error is a small fraction of the contact magnitude
    assert tip["error"]["typical_error"] < 0.05 * tip["error"]["typical_contact"]


def test_data_segments_agree_with_ground_truth(dataset):
    report, episodes = evaluate_selftouch(dataset, _oracle(dataset), contact="data", n_boot=0)
    assert report["contact_source"] == ["data"]
    gt = load_ground_truth(dataset, 1)["contact"]
    assert (episodes[0].contact[:, 0] == gt).mean() > 0.95


def test_wrong_prediction_shape_is_named(dataset):
    with pytest.raises(SelfTouchEvalError, match="returned \\(40, 3\\)"):
        evaluate_selftouch(dataset, lambda s, a: np.zeros((len(s), 3)), n_boot=0)


@pytest.mark.e2e
def test_cli_with_a_saved_selftouch_checkpoint(dataset, tmp_path):
    from tasa_data.datasets.loading import load_episodes
    from tasa_data.evaluation.cli import main
    from tasa_data.policies.configuration_tasa_selftouch import TasaSelftouchConfig
    from tasa_data.policies.modeling_tasa_selftouch import TasaSelftouchPolicy
    from tasa_data.policies.scaling import minmax_stats

    arrays = load_episodes(dataset, split=None)
    stats = {
        "observation.state": minmax_stats(arrays.state),
        "observation.tactile": minmax_stats(arrays.tactile),
        "action": minmax_stats(arrays.action),
    }
    policy = TasaSelftouchPolicy(TasaSelftouchConfig(device="cpu"), dataset_stats=stats)
    policy.save_pretrained(tmp_path / "ckpt")
    out = tmp_path / "eval"
    rc = main(["selftouch", f"--root={dataset}", f"--policy.path={tmp_path / 'ckpt'}", f"--out={out}", "--n_boot=50"])
    assert rc == 0
    report = json.loads((out / "selftouch_metrics.json").read_text())
    assert set(report["tips"]) == set(P.tip_names)
    assert (out / "selftouch.png").read_bytes()[:4] == b"\x89PNG"
    assert main(["selftouch", f"--root={dataset}"]) == 2  # missing policy: one-line error
