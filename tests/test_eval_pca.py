"""PCA, silhouette and cross-validated LDA accuracy on small generated inputs."""

import numpy as np
import pytest

from tasa_data.evaluation.pca import analyse_case, cv_accuracy, initial_features, pca, silhouette, standardize


def test_silhouette_hand_computed():
    X = np.array([[0.0], [1.0], [10.0], [11.0]])
    expected = np.mean([9.5 / 10.5, 8.5 / 9.5, 8.5 / 9.5, 9.5 / 10.5])
    assert silhouette(X, ["a", "a", "b", "b"]) == pytest.approx(expected)
    assert np.isnan(silhouette(X, ["a"] * 4))


def test_pca_of_points_on_a_line_has_one_component():
    t = np.linspace(-1, 1, 9)
    X = np.stack([t, 2 * t, -t], axis=1)
    res = pca(X, 2)
    assert res.explained_variance_ratio[0] == pytest.approx(1.0)
    assert res.explained_variance_ratio[1] == pytest.approx(0.0, abs=1e-12)
    assert np.allclose(np.abs(res.points[:, 0]), np.abs(t) * np.sqrt(6))


def test_separated_clusters_score_high_and_shuffled_labels_do_not():
    rng = np.random.default_rng(0)
    d = 40
    centres = rng.normal(scale=4.0, size=(3, d))
    X = np.concatenate([c + rng.normal(size=(12, d)) for c in centres])
    labels = [f"c{i}" for i in range(3) for _ in range(12)]
    case = analyse_case("A", X, labels)
    assert case.cv_accuracy == 1.0
    assert case.silhouette_pca > 0.5
    assert set(case.spread) == {"c0", "c1", "c2"} and case.spread["c0"]["n"] == 12
    shuffled = list(rng.permutation(labels))
    assert cv_accuracy(X, shuffled) < 0.7


def test_standardize_drops_constant_columns_and_features_concatenate():
    X = np.array([[1.0, 5.0, 2.0], [3.0, 5.0, 4.0], [5.0, 5.0, 0.0]])
    Z = standardize(X)
    assert Z.shape == (3, 2) and np.allclose(Z.mean(0), 0) and np.allclose(Z.std(0), 1)
    q, T, s = np.ones((4, 2)), np.full((4, 3), 2.0), np.full((4, 3), 3.0)
    assert initial_features(q, T).tolist() == [1, 1, 2, 2, 2]
    assert initial_features(q, T, s).tolist() == [1, 1, 3, 3, 3, 2, 2, 2]


def test_grip_statistics_tell_whether_s_hat_follows_the_trial_to_trial_grip():
    from tasa_data.evaluation.grip_nuisance import grip_statistics

    rng = np.random.default_rng(0)
    labels = ["a"] * 50 + ["b"] * 50
    cell = np.repeat([100.0, 200.0], 50)
    grip = rng.normal(0.0, 10.0, 100)  # the trial's own grip, the same spread in both cells
    tactile = np.stack([cell + grip, cell + grip], axis=1)
    follows = np.stack([0.5 * grip, np.full(100, 3.0)], axis=1)  # tip 0: s_hat follows the grip; tip 1: constant
    f = grip_statistics(tactile, follows, labels, ["index", "thumb"])
    assert f["index"]["s_hat_tracks_grip_r"] == pytest.approx(1.0)
    assert f["index"]["s_hat_within_std_ratio"] == pytest.approx(0.5)
    assert np.isnan(f["thumb"]["s_hat_tracks_grip_r"]) and f["thumb"]["s_hat_within_std_ratio"] == 0.0
    # Between-cell variance 2500 against about 100 within: the condition holds about 96 % of it.
    assert 0.9 < f["index"]["condition_share"] < 0.99
    assert f["index"]["grip_cv"] == pytest.approx(np.mean([10 / 100, 10 / 200]), rel=0.3)
