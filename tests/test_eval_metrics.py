"""Self-touch metrics on synthetic arrays with hand-computed answers."""

import numpy as np
import pytest

from tasa_data.evaluation.metrics import (
    MetricsInputError,
    SelfTouchEpisode,
    average_force,
    clean_mask,
    contact_mask_from_data,
    contact_mask_from_ground_truth,
    error_statistics,
    pearson_r,
    segment_bootstrap_r,
    segments_from_mask,
    selftouch_metrics,
)
from tasa_data.hand import DEFAULT_PROFILE as P

# r([1,2,3], [2,4,7]) by hand: centred x (-1,0,1), y (-7/3,-1/3,8/3); sxy = 5, sxx = 2, syy = 114/9.
R_HAND = 5 / np.sqrt(2 * 114 / 9)


def _tactile_with_fz(fz_per_frame: np.ndarray, tip: int) -> np.ndarray:
    """(T, n_tactile) with every taxel of `tip` pressing straight in with Fz = fz_per_frame[t]."""
    arr = np.zeros((len(fz_per_frame), *P.tactile_shape))
    arr[:, tip, :, 2] = np.asarray(fz_per_frame)[:, None]
    return arr.reshape(len(fz_per_frame), -1)


def test_pearson_matches_hand_value_and_handles_constants():
    assert pearson_r([1, 2, 3], [2, 4, 7]) == pytest.approx(R_HAND)
    assert np.isnan(pearson_r([1, 1, 1], [1, 2, 3]))


def test_average_force_is_mean_taxel_magnitude():
    arr = np.zeros((1, *P.tactile_shape))
    arr[0, 1, 0] = (3.0, 4.0, 0.0)  # one taxel of the second tip with |F| = 5
    trace = average_force(arr.reshape(1, -1), P)
    assert trace[0, 0] == 0.0
    assert trace[0, 1] == pytest.approx(5.0 / P.taxels_per_tip)


def test_segments_and_cleaning():
    m = np.array([0, 1, 1, 0, 1, 1, 1, 0, 0, 1, 0], bool)
    assert segments_from_mask(m) == [(1, 3), (4, 7), (9, 10)]
    cleaned = clean_mask(m, min_len=3, max_gap=1)
    # the one-frame gap at 3 is closed, the lone frame at 9 dropped
    assert segments_from_mask(cleaned) == [(1, 7)]


def test_contact_from_data_finds_the_pinch_under_noise():
    rng = np.random.default_rng(0)
    T = 120
    fz = np.zeros(T)
    fz[40:80] = 50.0
    arr = _tactile_with_fz(fz, tip=0) + rng.normal(0, 0.5, (T, P.n_tactile))
    mask = contact_mask_from_data(arr, P)
    assert mask.shape == (T, P.n_tips)
    assert segments_from_mask(mask[:, 0]) == [(40, 80)]
    assert not mask[:, 1].any()


def test_contact_from_ground_truth_shapes():
    flags = np.array([0, 1, 1, 0], bool)
    m = contact_mask_from_ground_truth({"contact": flags}, P, 4)
    assert m.shape == (4, P.n_tips) and (m[:, 0] == flags).all() and (m[:, -1] == flags).all()
    with pytest.raises(MetricsInputError, match="covers 4 frames but the episode has 5"):
        contact_mask_from_ground_truth({"contact": flags}, P, 5)
    sf = _tactile_with_fz(np.array([0.0, 2.0, 0.0, 0.0]), tip=1)
    m2 = contact_mask_from_ground_truth({"self_force": sf}, P, 4)
    assert m2[:, 1].tolist() == [False, True, False, False] and not m2[:, 0].any()


def test_selftouch_metrics_hand_computed():
    # Contact frames 2..4 on tip 0 with RT Fz (1,2,3) and prediction (2,4,7); zero elsewhere.
    rt_fz = np.array([0, 0, 1, 2, 3, 0, 0], float)
    pr_fz = np.array([0, 0, 2, 4, 7, 0, 0], float)
    contact = np.zeros((7, P.n_tips), bool)
    contact[2:5, 0] = True
    ep = SelfTouchEpisode(0, _tactile_with_fz(rt_fz, 0), _tactile_with_fz(pr_fz, 0), contact)
    out = selftouch_metrics([ep], P, n_boot=0)
    tip = out[P.tip_names[0]]
    assert tip["r_sum"]["r"] == pytest.approx(R_HAND)
    assert tip["r_fz"]["r"] == pytest.approx(R_HAND)
    for key in ("r_sum", "r_all", "r_fz"):
        assert tip[key]["n_frames"] == 3 and tip[key]["n_segments"] == 1
    # All channels pooled: Fx, Fy are zero in both, so r is that of the padded vectors.
    ch_rt = np.stack([np.zeros(3), np.zeros(3), rt_fz[2:5]], axis=-1)
    ch_pr = np.stack([np.zeros(3), np.zeros(3), pr_fz[2:5]], axis=-1)
    assert tip["r_all"]["r"] == pytest.approx(pearson_r(ch_rt, ch_pr))
    err = tip["error"]
    # error trace |RT - Self| per frame: 0,0,1,2,4,0,0; RT trace 0,0,1,2,3,0,0
    assert err["typical_error"] == pytest.approx(2.0)
    assert err["peak_error"] == pytest.approx(4.0)
    assert err["typical_contact"] == pytest.approx(2.0)
    assert err["peak_contact"] == pytest.approx(3.0)
    assert err["error_to_contact"] == pytest.approx(1.0)
    assert np.isnan(out[P.tip_names[1]]["r_sum"]["r"])  # no contact on the other tip


def test_bootstrap_interval_resamples_segments():
    rng = np.random.default_rng(1)
    pairs = []
    for _ in range(12):
        x = rng.normal(size=20)
        pairs.append((x, x + rng.normal(scale=0.3, size=20)))
    est = segment_bootstrap_r(pairs, n_boot=500, seed=3)
    assert est.low < est.value < est.high
    assert est.n_segments == 12 and est.n_frames == 240
    full = pearson_r(np.concatenate([p[0] for p in pairs]), np.concatenate([p[1] for p in pairs]))
    assert est.value == pytest.approx(full)
    # identical segments leave no doubt: the interval collapses onto the value
    same = segment_bootstrap_r([pairs[0]] * 5, n_boot=200)
    assert same.low == pytest.approx(same.value) and same.high == pytest.approx(same.value)


def test_error_statistics_separate_transitions_from_sustained_contact():
    contact = np.zeros(30, bool)
    contact[5:25] = True
    err = np.zeros(30)
    err[[4, 5, 6, 24, 25]] = 10.0  # spikes at onset and offset only
    stats = error_statistics(np.where(contact, 40.0, 0.0), err, contact, transition_frames=2)
    assert stats["sustained_error"] == 0.0
    assert stats["transition_error"] > 0.0
    assert stats["peak_error"] == 10.0 and stats["typical_contact"] == 40.0


def test_wrong_width_names_the_profile():
    with pytest.raises(MetricsInputError, match="expected \\(frames, "):
        average_force(np.zeros((3, 5)), P)
