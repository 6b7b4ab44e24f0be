"""The loss-trend verdict that tells a user whether a shortened training run had flattened out."""

import logging

from tasa_data.policies.convergence import loss_trend, trend_message
from tasa_data.policies.training import _convergence


def _history(losses):
    return [{"epoch": i + 1, "train_loss": v} for i, v in enumerate(losses)]


def test_a_loss_still_falling_at_the_end_is_flagged_with_the_drop():
    losses = [1.0 / (1 + 0.05 * i) for i in range(100)]  # still falling about 5 % per tenth at the end
    t = loss_trend(_history(losses))
    assert t["tail_epochs"] == 10 and t["still_improving"] is True
    before, last = sum(losses[80:90]) / 10, sum(losses[90:]) / 10
    assert abs(t["relative_drop"] - (before - last) / before) < 1e-12
    assert "more --epochs" in trend_message(t, 100)


def test_a_flat_or_noisy_loss_is_not_flagged():
    flat = [0.5 + (0.001 if i % 2 else -0.001) for i in range(300)]
    t = loss_trend(_history(flat))
    assert t["still_improving"] is False and abs(t["relative_drop"]) < 0.01
    assert trend_message(t, 300) is None
    rising = [0.1 + 0.001 * i for i in range(50)]  # over-fitting or diverging: not "still improving"
    assert loss_trend(_history(rising))["still_improving"] is False


def test_too_short_or_broken_runs_get_no_verdict():
    assert loss_trend(_history([0.3, 0.2, 0.1]))["still_improving"] is None
    assert loss_trend(_history([0.3] * 10 + [float("nan")]))["still_improving"] is None
    assert trend_message(loss_trend([]), 0) is None


def test_training_logs_a_warning_when_cut_while_learning(caplog):
    with caplog.at_level(logging.WARNING, logger="tasa_data.policies.training"):
        t = _convergence(_history([1.0 / (1 + i) for i in range(40)]), 40)
    assert t["still_improving"] and "still falling at the end" in caplog.text


def test_the_report_names_each_trend():
    from tasa_data.evaluation.reproduce.report import _trend_cell

    assert _trend_cell({"relative_drop": 0.05, "still_improving": True}) == "+5.0 % (still falling)"
    assert _trend_cell({"relative_drop": 0.01, "still_improving": False}) == "+1.0 % (flat)"
    assert _trend_cell({"relative_drop": -0.1, "still_improving": False}) == "-10.0 % (rising)"
    assert _trend_cell(None) == "–" and _trend_cell({"relative_drop": None}) == "–"
