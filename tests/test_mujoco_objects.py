"""Task objects on MuJoCo: placed in the pinch, held by friction, slipping and dropping; success predicates."""

import dataclasses

import mujoco
import numpy as np
import pytest

from tasa_data.datasets.tasks import get_task
from tasa_data.sim.mujoco.objects import (
    DEFAULT_OBJECT_PARAMS,
    ObjectState,
    leading_point,
    object_axes,
    object_spec,
    success,
    task_measure,
)
from tasa_data.sim.mujoco.world import MujocoWorld
from tasa_data.sim.operator import project_to_separation
from tasa_data.sim.presets import DEFAULT_PRESET, get_preset

P = DEFAULT_OBJECT_PARAMS
STICK_MPS = 1e-3  # a held object's pads slide slower than this (MuJoCo's soft friction creeps a little)
SLIP_MPS = 3e-3  # a slipping object slides faster than this
INSERT_SPEED_M_S = 0.01
MARGIN_M = 0.001  # insert a little beyond what success needs ...
MARGIN_FRAC = 0.02  # ... (as a share of the coin's diameter or the clip's length)
CASES = [
    ("pencil", {"diameter": 0.7, "angle": -20}),
    ("pencil", {"diameter": 2.0, "angle": 20}),
    ("coin", {"coin": "500yen", "slot": "left"}),
    ("coin", {"coin": "1yen", "slot": "right"}),
    ("clip", {"size": "small", "position": "front"}),
    ("clip", {"size": "big", "position": "back"}),
]


@pytest.mark.parametrize(("task", "condition"), CASES, ids=lambda c: str(c))
def test_object_is_held_by_friction_at_reset(task: str, condition: dict) -> None:
    world = MujocoWorld(task, condition, seed=3)
    assert world.held() and not world.dropped and not world.success
    obs = world.observe()
    fr = obs.taxels
    assert fr.external_contact[world.i_idx] and fr.external_contact[world.i_thb]
    assert np.all(fr.external_force[..., 2].sum(axis=1) > 0.0)
    assert np.any(obs.external_counts != 0.0)
    # Stick: where the pads touch the object does not travel while the grip is held.
    before = world.grip_points()
    speeds = []
    for _ in range(round(0.5 / world.preset.dt_s)):
        world.step(world.q_cmd)
        speeds.append(world.slip_speed())
    assert world.held()
    assert np.max(speeds) < STICK_MPS
    assert np.nanmax(world.grip_slide(before, world.grip_points())) < 1e-4  # under 0.1 mm in 0.5 s
    # Not yet at the target: the fixture is ahead of the object.
    assert not success(world.spec, world.object_state(), P)


def test_pencil_angle_is_the_leads_angle_against_the_thumb_pad() -> None:
    for angle in get_task("pencil").axis("angle").values:
        world = MujocoWorld("pencil", {"diameter": 1.3, "angle": angle})
        st = world.object_state()
        lead_axis = st.object_rot[:, 2]
        u, w, v = world.pinch.u, world.pinch.w, world.pinch.v  # thumb -> index, index axis, u x w
        from_w = np.arctan2(lead_axis @ v, lead_axis @ w)
        expected = np.deg2rad(angle + P.angle_centre_deg)
        assert abs(from_w - expected) < np.deg2rad(3.0), (angle, np.rad2deg(from_w))
        assert abs(lead_axis @ u) < np.sin(np.deg2rad(3.0))  # the lead lies in the pad plane


def test_loosening_the_grip_goes_stick_slip_drop() -> None:
    """Opening the pinch slowly: the lead first sticks, then slides between the pads, then falls."""
    world = MujocoWorld("pencil", {"diameter": 2.0, "angle": 0})
    q_far, _ = project_to_separation(
        world.kin, world.q_open[None], world.i_idx, world.i_thb, world.spec.thickness + 0.01
    )
    x0 = world.object_state().object_pos
    ramp = 240
    stick, slip = [], []
    for k in range(300):
        s = min(1.0, k / ramp)
        world.step((1 - s) * world.q_grip + s * q_far[0])
        speed = world.slip_speed()
        if k < ramp // 3:  # still gripping firmly
            assert world.held()
            stick.append(np.max(speed))
        elif np.all(np.isfinite(speed)):  # both pads still on the lead
            slip.append(np.max(speed))
    assert max(stick) < STICK_MPS
    assert max(slip) > SLIP_MPS  # it slid between the pads before it left them
    assert world.dropped and not world.held() and not world.success
    assert np.all(np.isnan(world.grip_points()))
    gravity = np.asarray(world.params.gravity_hand_m_s2)
    fall = (world.object_state().object_pos - x0) @ gravity / np.linalg.norm(gravity)
    assert fall > 0.02


# (task, condition, offset in the fixture frame, spin about the insertion axis, the measure, enters?)
FIXTURE_CASES = [
    ("pencil", {"diameter": 0.7, "angle": 0}, (0.0, 0.0, 0.0), 0.0, "depth", True),
    ("pencil", {"diameter": 0.7, "angle": 0}, (0.002, 0.0, 0.0), 0.0, "depth", False),  # onto the rim
    ("pencil", {"diameter": 2.0, "angle": 20}, (0.0, 0.0, 0.0), 0.0, "depth", True),
    ("pencil", {"diameter": 2.0, "angle": 20}, (0.0012, 0.0, 0.0), 0.0, "depth", False),
    ("coin", {"coin": "500yen", "slot": "left"}, (0.0, 0.0, 0.0), 0.0, "inside_frac", True),
    ("coin", {"coin": "500yen", "slot": "left"}, (0.0, 0.0, 0.0), np.pi / 2, "inside_frac", False),  # across
    ("clip", {"size": "small", "position": "front"}, (0.0, 0.0, 0.0), 0.0, "on_frac", True),
    ("clip", {"size": "small", "position": "front"}, (0.0, 0.0, 0.001), 0.0, "on_frac", False),  # beside
]
PUSH_N = 0.01  # a gentle push along the insertion axis ...
PUSH_DAMPING_NS_PER_M = 0.25  # ... speed-limited (terminal 40 mm/s), as a hand would move it


@pytest.mark.parametrize(("task", "condition", "offset", "spin", "measure", "enters"), FIXTURE_CASES)
def test_fixtures_admit_an_aligned_object_and_block_a_miss(
    task: str, condition: dict, offset: tuple, spin: float, measure: str, enters: bool
) -> None:
    """Free of the hand and of gravity, pushed along the fixture's axis: in when aligned, stopped when not."""
    world = MujocoWorld(task, condition)
    world.reset(q0=world.profile.home_pose)  # the fingers away: only the fixture acts on the object
    world.model.opt.gravity[:] = 0.0
    R = world.object_state().fixture_rot
    axis = R[:, 0] if task == "clip" else R[:, 2]
    qpos = world.data.qpos[world.object_qpos]
    qpos[:3] += R @ np.asarray(offset)
    turned = np.empty(4)
    mujoco.mju_axisAngle2Quat(turned, axis, spin)
    mujoco.mju_mulQuat(qpos[3:], turned, qpos[3:].copy())
    world.data.qpos[world.object_qpos] = qpos
    mujoco.mj_forward(world.model, world.data)
    for _ in range(round(1.0 / world.preset.dt_s)):
        push = PUSH_N * axis - PUSH_DAMPING_NS_PER_M * world.object_velocity()[:3]
        world.data.xfrc_applied[world.object_body, :3] = push
        world.step(world.q_cmd)
    value = task_measure(world.spec, world.object_state(), P)[measure]
    required = {"depth": P.insert_depth_m, "inside_frac": P.coin_inside_frac, "on_frac": P.clip_on_frac}[measure]
    assert (value >= required) is enters, value


def _state(task: str, condition: dict, rel_pos: tuple, rot: np.ndarray, held: bool = True) -> tuple:
    """A state with the fixture at the origin (identity) and the object at rel_pos with axes rot."""
    spec = object_spec(task, condition, P)
    return spec, ObjectState(np.asarray(rel_pos, dtype=float), rot, np.zeros(3), np.eye(3), held)


def test_pencil_success_predicate() -> None:
    cond = {"diameter": 0.9, "angle": 10}
    half = P.lead_length_m / 2
    inside = P.insert_depth_m + 0.001
    spec, st = _state("pencil", cond, (0.0, 0.0, inside - half), np.eye(3))
    assert task_measure(spec, st, P)["depth"] == pytest.approx(inside)
    assert success(spec, st, P)
    assert not success(*_state("pencil", cond, (0.0, 0.0, inside - half), np.eye(3), held=False), P)
    assert not success(*_state("pencil", cond, (0.0, 0.0, 0.5 * P.insert_depth_m - half), np.eye(3)), P)
    opening = get_task("pencil").extra["opening_mm"] * 1e-3
    assert not success(*_state("pencil", cond, (opening, 0.0, inside - half), np.eye(3)), P)


def test_coin_success_predicate() -> None:
    cond = {"coin": "100yen", "slot": "middle"}
    spec = object_spec("coin", cond, P)
    r = spec.dims["radius"]
    # The coin's face normal (local z) across the slot (fixture y); its plane holds the slot's normal (z).
    rot = np.column_stack([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    for frac, ok in ((P.coin_inside_frac + 0.05, True), (P.coin_inside_frac - 0.05, False)):
        _, st = _state("coin", cond, (0.0, 0.0, 2 * r * frac - r), rot)
        assert task_measure(spec, st, P)["inside_frac"] == pytest.approx(frac)
        assert success(spec, st, P) is ok
    slot_len, _ = spec.dims["slot"]
    _, st = _state("coin", cond, (slot_len, 0.0, r), rot)
    assert not success(spec, st, P)  # through the plate's plane but outside the slot


def test_clip_success_predicate() -> None:
    cond = {"size": "big", "position": "middle"}
    spec = object_spec("clip", cond, P)
    L = spec.dims["length"]
    for frac, ok in ((P.clip_on_frac + 0.05, True), (P.clip_on_frac - 0.05, False)):
        _, st = _state("clip", cond, (frac * L - L / 2, 0.0, 0.0), np.eye(3))
        assert task_measure(spec, st, P)["on_frac"] == pytest.approx(frac)
        assert success(spec, st, P) is ok
    _, st = _state("clip", cond, (0.5 * L - L / 2, 0.0, P.clip_gap_m), np.eye(3))
    assert not success(spec, st, P)  # the sheet is not between the plates


@pytest.mark.parametrize(
    ("task", "condition"),
    [
        ("pencil", {"diameter": 0.9, "angle": -10}),
        ("coin", {"coin": "100yen", "slot": "left"}),
        ("clip", {"size": "big", "position": "front"}),
    ],
)
def test_bringing_the_fixture_onto_the_held_object_succeeds(task: str, condition: dict) -> None:
    """The insertion done the other way round (the fixture moved onto the held object at 10 mm/s, aimed):
    the object enters, stays held, and the world latches success from its own state."""
    exact = dataclasses.replace(DEFAULT_PRESET, place_sigma_m=0.0)
    world = MujocoWorld(task, condition, preset=exact)
    spec, st = world.spec, world.object_state()
    a = object_axes(spec, st.object_rot)[0]
    if task == "pencil":
        need = P.insert_depth_m + MARGIN_M
    elif task == "coin":
        need = (P.coin_inside_frac + MARGIN_FRAC) * 2 * spec.dims["radius"]
    else:
        need = (P.clip_on_frac + MARGIN_FRAC) * spec.dims["length"]
    start = world.model.body_pos[world.fixture_body].copy()
    goal = leading_point(spec, st.object_pos, st.object_rot) - need * a
    steps = round(np.linalg.norm(goal - start) / INSERT_SPEED_M_S / world.preset.dt_s)
    for k in range(1, steps + 1):
        world.model.body_pos[world.fixture_body] = start + (goal - start) * k / steps
        world.step(world.q_cmd)
        assert world.held()
    world.run(world.q_cmd, 0.1)
    assert world.success and world.held() and not world.dropped


def test_object_tasks_need_a_known_task() -> None:
    with pytest.raises(ValueError, match="object"):
        object_spec("self_touch", None)


def test_a_varied_grip_squeezes_each_trial_differently_and_the_expert_keeps_it() -> None:
    from tasa_data.sim.expert import Expert

    cond = {"coin": "100yen", "slot": "left"}
    # The default world grips every trial of a cell alike (a trial's seed moves only noise and placement).
    a, b = (MujocoWorld("coin", cond, seed=s) for s in (1, 2))
    assert np.array_equal(a.q_grip, b.q_grip) and a.grip_squeeze_m == b.grip_squeeze_m == DEFAULT_PRESET.grip_squeeze_m
    # varied_grip: each seed its own squeeze (within the spread), the same seed the same grasp.
    vg = get_preset("varied_grip")
    worlds = [MujocoWorld("coin", cond, preset=vg, seed=s) for s in (1, 2, 3, 1)]
    squeezes = np.array([w.grip_squeeze_m for w in worlds])
    assert np.all(np.abs(squeezes / vg.grip_squeeze_m - 1.0) <= vg.grip_squeeze_spread)
    assert len(set(squeezes[:3])) == 3 and squeezes[0] == squeezes[3]
    assert np.array_equal(worlds[0].q_grip, worlds[3].q_grip)
    # A harder squeeze presses harder: the settled grip force follows the trial's squeeze, and holds.
    force = np.array([w.grip_force().sum() for w in worlds[:3]])
    assert all(w.held() for w in worlds)
    assert np.array_equal(np.argsort(force), np.argsort(squeezes[:3]))
    # The expert holds the trial's grip, not the preset's nominal one.
    expert = Expert(worlds[1])
    assert expert.sep_star == pytest.approx(worlds[1].spec.thickness - squeezes[1])
    # A reset to another trial's seed takes that trial's grasp.
    worlds[0].reset(seed=2)
    assert worlds[0].grip_squeeze_m == squeezes[1] and np.array_equal(worlds[0].q_grip, worlds[1].q_grip)
