"""Object tasks on MuJoCo: the expert acts on the world's state, DART labels, failure labels, perceivable conditions.

The world's own physics (held, slipped, dropped; each success predicate) is tested in tests/test_mujoco_objects.py.
"""

import dataclasses

import numpy as np
import pytest

from tasa_data.datasets.tasks import get_task
from tasa_data.hand import DEFAULT_PROFILE
from tasa_data.sim.generate import generate_batch, generate_episode, generator_params
from tasa_data.sim.presets import get_preset

P = DEFAULT_PROFILE


def _train_cells(task: str) -> list[dict]:
    spec = get_task(task)
    return [c for c in spec.conditions() if spec.split(c) == "train"]


def test_dart_labels_are_the_experts_commands():
    """The recorded action is the expert's clean command; the executed target (ground truth) is it plus noise."""
    from tasa_data.sim.expert import DartNoise, Expert
    from tasa_data.sim.world import World

    cond, seed, steps = {"diameter": 1.3, "angle": 0}, 7, 8
    frames, gt = generate_episode("pencil", cond, seed=seed, steps=steps)
    # Replay the same trial by hand: the same world, expert and noise stream.
    world = World(1, task="pencil", conditions=[cond], seeds=[seed], params=generator_params())
    p = world.preset
    expert = Expert(world.worlds[0])
    noise = DartNoise(world.rngs["dart"][0], P.n_joints, p.dart_sigma_rad, p.dart_tau_s, 1.0 / p.command_hz)
    per_cmd = round(1.0 / (p.command_hz * p.dt_s))
    cmds_per_tick = round(p.command_hz / 10.0)
    label = executed = world.q_cmd[0]
    labels, executed_seen = [], []
    for _ in range(steps):
        labels.append(label)
        executed_seen.append(executed)
        for _ in range(cmds_per_tick):
            label = expert.command()
            executed = P.clip_to_limits(label + noise.sample())
            world.step(executed, world_steps=per_cmd)
    np.testing.assert_allclose(frames["action"], np.asarray(labels, dtype=np.float32), atol=1e-6)
    np.testing.assert_allclose(gt["executed_action"], np.asarray(executed_seen, dtype=np.float32), atol=1e-6)
    # The executed targets were perturbed: they are not the labels.
    gap = np.abs(gt["executed_action"][1:] - frames["action"][1:])
    assert gap.max() > 0.3 * p.dart_sigma_rad
    # Without DART the label is the target in force.
    f0, g0 = generate_episode("pencil", cond, seed=seed, steps=steps, dart=False)
    np.testing.assert_array_equal(f0["action"], g0["executed_action"])


def test_failed_demonstrations_are_labelled_failures(tmp_path):
    from tasa_data.datasets.sidecar import read_episodes
    from tasa_data.sim.generate import write_dataset

    idle = dataclasses.replace(get_preset("default"), expert_speed_m_s=0.0)  # an expert that never inserts
    write_dataset(
        tmp_path / "coin", "coin", 1, steps=10, seed=3, preset=idle, condition={"coin": "1yen", "slot": "left"}
    )
    (rec,) = read_episodes(tmp_path / "coin")
    assert rec.outcome == "failure" and rec.split == "train"


@pytest.mark.e2e
@pytest.mark.parametrize("task", ["pencil", "coin", "clip"])
def test_expert_succeeds_on_the_training_cells(task):
    """One DART demonstration per training cell succeeds on at least 80 % of them (the >= 9/10 per cell figure, 10
    trials per cell, is in docs/simulation.md). The coin's expert searches across the slot (a plate 0.6 mm off
    takes it five or six tries, 15 s), so it gets the 20 s that `tasa-eval reproduce` demonstrates for."""
    cells = _train_cells(task)
    eps = generate_batch(task, list(range(500, 500 + len(cells))), cells, steps=200 if task == "coin" else 80)
    wins = [bool(e.success) for e in eps]
    print(
        task,
        f"{sum(wins)}/{len(wins)}",
        [get_task(task).condition_label(e.condition) for e, w in zip(eps, wins) if not w],
    )
    assert sum(wins) >= 0.8 * len(wins)
    for e in eps:
        assert e.ground_truth["external_contact"][0].all()  # the object is pinched from the start
        assert np.abs(e.ground_truth["external_force"]).sum() > 0


@pytest.mark.e2e
def test_coin_expert_keeps_the_pads_off_the_slots_rails():
    """Carried to the right slot, the round tips used to roll toward the 1 yen coin's centre; the pads then met the
    slot's rails before 60 % of the coin was through, the rails took the squeeze and the coin dropped (these seeds
    failed before the fix). The expert holds where the pads sit on the coin: the coin goes in and is not dropped."""
    cond = {"coin": "1yen", "slot": "right"}
    seeds = [2003, 2005, 2006]
    eps = generate_batch("coin", seeds, [cond] * len(seeds), steps=60)
    assert [bool(e.success) for e in eps] == [True] * len(seeds)  # success: through the slot before any drop


@pytest.mark.e2e
def test_coin_expert_feels_for_the_slot_before_it_slides():
    """Nothing the policy senses tells the left slot from the right before the coin touches the fixture, so the
    expert does not act on it either: with the same seed, its commands for the two slots are the same until the rim
    meets a slot end; then it slides toward each slot's middle (opposite ways) and both coins go in."""
    cells = [{"coin": "100yen", "slot": "left"}, {"coin": "100yen", "slot": "right"}]
    left, right = generate_batch("coin", [2001, 2001], cells, steps=60)
    before = 15  # 1.5 s: the coin is still above the slot (the rim meets an end after about 2.3 s)
    np.testing.assert_array_equal(left.frames["action"][:before], right.frames["action"][:before])
    assert np.abs(left.frames["action"][-1] - right.frames["action"][-1]).max() > 0.01
    assert left.success and right.success


def test_coin_search_tries_alternate_sides_a_step_further_out_and_start_again():
    """The searching expert's tries across the slot: where the plate was put, then a step further out each time,
    alternating sides, out to three times the plate's jitter; then the search starts again."""
    from tasa_data.sim.expert import _SEARCH_MAX_M, _SEARCH_STEP_M, search_offset

    tries = [search_offset(k) / _SEARCH_STEP_M for k in range(5)]
    np.testing.assert_allclose(tries, [0, 1, -1, 2, -2])
    n = round(_SEARCH_MAX_M / _SEARCH_STEP_M)
    assert max(abs(search_offset(k)) for k in range(2 * n + 1)) == pytest.approx(_SEARCH_MAX_M)
    assert search_offset(2 * n + 1) == 0.0 and search_offset(2 * n + 2) == search_offset(1)
    assert pytest.approx(3 * get_preset("default").place_sigma_m) == _SEARCH_MAX_M


@pytest.mark.e2e
def test_coin_expert_aims_where_the_slot_is_put_until_the_coin_touches_it():
    """The slot plate lands up to a few tenths of a millimetre off, more than the slot's clearance, and nothing the
    policy senses tells where before the coin touches it. So the expert's commands do not depend on that jitter
    until the coin touches the fixture; then it aligns on the slot where it is, and the coin goes in either way."""
    cond = {"coin": "100yen", "slot": "left"}
    exact = dataclasses.replace(get_preset("default"), place_sigma_m=0.0)
    (jittered,) = generate_batch("coin", [2001], [cond], "default", steps=60)
    (placed,) = generate_batch("coin", [2001], [cond], exact, steps=60)
    before = 15  # 1.5 s: the coin is still above the plate (it touches after about 1.6 s)
    np.testing.assert_array_equal(jittered.frames["action"][:before], placed.frames["action"][:before])
    assert np.abs(jittered.frames["action"][-1] - placed.frames["action"][-1]).max() > 0.01
    assert jittered.success and placed.success


def _angle_probe_data(seeds: range):
    cells = _train_cells("pencil")
    conds = [c for c in cells for _ in seeds]
    all_seeds = [s for _ in cells for s in seeds]
    eps = generate_batch("pencil", all_seeds, conds, steps=20)
    return [(e.frames, e.ground_truth) for e in eps], [c["angle"] for c in conds], all_seeds


@pytest.mark.e2e
def test_pencil_angle_is_perceivable_from_the_first_two_seconds():
    """A logistic-regression probe on 2 s of tactile and joints tells the pencil angle apart (held-out seeds)."""
    from tasa_data.sim.learnability import perceivability

    pairs, angles, seeds = _angle_probe_data(range(4))
    acc = perceivability(pairs, angles, groups=seeds)
    acc_tactile = perceivability(pairs, angles, groups=seeds, joints=False)
    acc_start = perceivability(pairs, angles, groups=seeds, seconds=0.1)  # the first frame only
    print(f"pencil angle probe: tactile+joints {acc:.2f}, tactile only {acc_tactile:.2f}, first frame {acc_start:.2f}")
    assert acc >= 0.8
