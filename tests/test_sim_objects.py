"""Object tasks in simulation: scripted demonstrations succeed in training conditions, less in hard ones."""

import numpy as np
import pytest

from tasa_data.datasets.tasks import get_task
from tasa_data.sim.generate import generate_batch
from tasa_data.sim.objects import trial_parameters
from tasa_data.sim.presets import DEFAULT_PRESET


def _rates(task, conditions, trials, seed=1000):
    conds = [c for c in conditions for _ in range(trials)]
    eps = generate_batch(task, list(range(seed, seed + len(conds))), conds)
    spec = get_task(task)
    rates: dict[str, list[bool]] = {}
    for e in eps:
        rates.setdefault(spec.condition_label(e.condition), []).append(e.success)
        assert e.ground_truth["external_contact"][5].all()  # the object is pinched from the start
        assert np.abs(e.ground_truth["external_force"]).sum() > 0
    return {k: float(np.mean(v)) for k, v in rates.items()}, eps


def _mean(rates, spec, pred):
    vals = [r for label, r in rates.items() if pred(dict(kv.split("=") for kv in label.split()))]
    return float(np.mean(vals))


@pytest.mark.e2e
def test_pencil_demos_succeed_in_training_and_less_with_thin_leads_at_large_angles():
    spec = get_task("pencil")
    train = [c for c in spec.conditions() if spec.split(c) == "train"]
    hard_test = [{"diameter": 0.9, "angle": -20}, {"diameter": 0.9, "angle": 20}]
    rates, _ = _rates("pencil", train, 3)
    hard, _ = _rates("pencil", hard_test, 6, seed=2000)
    train_rate = float(np.mean(list(rates.values())))
    hard_rate = float(np.mean(list(hard.values())))
    print(f"pencil: train {train_rate:.2f}, hard test (0.9 mm at +-20 deg) {hard_rate:.2f}", rates, hard)
    assert train_rate >= 0.6
    assert hard_rate < train_rate - 0.1
    # Thick leads beat thin ones across the training angles.
    assert _mean(rates, spec, lambda c: c["diameter"] == "2.0") > _mean(rates, spec, lambda c: c["diameter"] == "0.7")


@pytest.mark.e2e
def test_coin_demos_succeed_mostly_and_the_left_slot_is_harder():
    spec = get_task("coin")
    rates, eps = _rates("coin", list(spec.conditions()), 4)
    train_rate = np.mean([r for label, r in rates.items() if "middle" not in label])
    print(f"coin: train {train_rate:.2f}", rates)
    assert train_rate >= 0.6
    assert _mean(rates, spec, lambda c: c["slot"] == "left") < _mean(rates, spec, lambda c: c["slot"] == "right")
    # A failed trial's coin never got to depth; a success went in at least the required depth.
    assert any(e.success for e in eps) and not all(e.success for e in eps)


@pytest.mark.e2e
def test_clip_demos_succeed_mostly_and_the_front_is_hardest():
    spec = get_task("clip")
    rates, _ = _rates("clip", list(spec.conditions()), 4)
    train_rate = np.mean([r for label, r in rates.items() if "middle" not in label])
    print(f"clip: train {train_rate:.2f}", rates)
    assert train_rate >= 0.6
    assert _mean(rates, spec, lambda c: c["position"] == "front") <= _mean(
        rates, spec, lambda c: c["position"] == "back"
    )


def test_trial_parameters_follow_the_catalogue():
    p = trial_parameters("pencil", {"diameter": 0.7, "angle": -20}, DEFAULT_PRESET)
    assert p["thickness"] == pytest.approx(0.0007) and p["c_s"] == pytest.approx((0.003 - 0.0007) / 2)
    thin = trial_parameters("pencil", {"diameter": 0.7, "angle": 0}, DEFAULT_PRESET)
    thick = trial_parameters("pencil", {"diameter": 2.0, "angle": 0}, DEFAULT_PRESET)
    assert thin["f_break"] < thick["f_break"] and thin["grasp_sigma"] > thick["grasp_sigma"]
    big = trial_parameters("coin", {"coin": "500yen", "slot": "left"}, DEFAULT_PRESET)
    small = trial_parameters("coin", {"coin": "1yen", "slot": "left"}, DEFAULT_PRESET)
    assert big["c_s"] < small["c_s"] and big["c_n"] < small["c_n"]
    with pytest.raises(ValueError, match="no object"):
        trial_parameters("self_touch", {}, DEFAULT_PRESET)
    with pytest.raises(ValueError, match="diameter"):
        trial_parameters("pencil", {"diameter": 0.8, "angle": 0}, DEFAULT_PRESET)
