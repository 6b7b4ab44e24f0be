"""Fingertip contact on MuJoCo: silicone compliance, a static held pinch, the PD lag carrying the force, taxels."""

import dataclasses

import mujoco
import numpy as np
import pytest

from tasa_data.hand import DEFAULT_PROFILE
from tasa_data.sim.kinematics import HandKinematics
from tasa_data.sim.mujoco.model import DEFAULT_PARAMS, pad_stiffness, patch_centre_deg
from tasa_data.sim.mujoco.taxels import tip_taxel_geometry
from tasa_data.sim.mujoco.world import MujocoWorld
from tasa_data.sim.operator import Operator, pinch_library, project_to_separation
from tasa_data.sim.presets import DEFAULT_PRESET

HOLD_S = 0.6  # long enough for the PD settle (60 ms) and the contact's own dynamics


@pytest.fixture(scope="module")
def pinches() -> np.ndarray:
    return pinch_library(DEFAULT_PROFILE, DEFAULT_PRESET)[(0, 1)]


def _pinch(world: MujocoWorld, q_touch: np.ndarray, depth: float) -> np.ndarray:
    """Start touching at q_touch, command `depth` beyond touching, hold; returns the command."""
    q_cmd, _ = project_to_separation(world.kin, q_touch[None], 0, 1, -depth)
    world.reset(q_touch)
    world.run(q_cmd[0], HOLD_S)
    return q_cmd[0]


def test_compression_is_a_few_mm_at_pinch_forces(pinches: np.ndarray) -> None:
    world = MujocoWorld()
    for depth in (0.01, 0.02, 0.03):
        _pinch(world, pinches[0], depth)
        ob = world.observe()
        fn = ob.taxels.self_normal_n[0]
        compression = -world.data.contact.dist[0]
        assert world.data.ncon == 1
        assert fn == pytest.approx(pad_stiffness("self", DEFAULT_PARAMS) * compression, rel=0.02)
    assert 1.0 < fn < 3.0 and 0.002 < compression < 0.006  # ~2 N at the deepest press: millimetres, not sub-mm


def test_held_pinch_is_static(pinches: np.ndarray) -> None:
    world = MujocoWorld()
    _pinch(world, pinches[1], 0.02)
    sites = world.hand.tip_site_ids
    tips0 = world.data.site_xpos[sites].copy()
    R_thumb = world.data.site_xmat[sites[1]].reshape(3, 3).copy()
    point0 = R_thumb.T @ (world.data.contact.pos[0] - tips0[1])
    world.run(world.q_cmd, 0.5)
    d = world.data
    assert np.abs(world.qdot).max() < 1e-3
    assert np.abs(d.site_xpos[sites] - tips0).max() < 2e-5  # tips still to 0.02 mm
    point1 = d.site_xmat[sites[1]].reshape(3, 3).T @ (d.contact.pos[0] - d.site_xpos[sites[1]])
    assert np.linalg.norm(point1 - point0) < 2e-5  # the contact does not wander on the pad
    assert world.observe().taxels.self_normal_n[0] > 0.5


def test_pd_lag_carries_the_contact_force(pinches: np.ndarray) -> None:
    """A least-squares map from q_cmd - q to the normal force, fitted on half the trials, predicts the rest."""
    world = MujocoWorld()
    lags, forces = [], []
    for q_touch in pinches[:3]:
        for depth in np.linspace(0.0, 0.03, 8):
            _pinch(world, q_touch, depth)
            ob = world.observe()
            lags.append(ob.q_cmd - ob.q)
            forces.append(ob.taxels.self_normal_n[0])
    A = np.hstack([np.asarray(lags), np.ones((len(lags), 1))])
    F = np.asarray(forces)
    train = np.arange(len(F)) % 2 == 0
    w, *_ = np.linalg.lstsq(A[train], F[train], rcond=None)
    r = np.corrcoef(A[~train] @ w, F[~train])[0, 1]
    assert F.max() > 1.0
    assert r >= 0.9, r


def test_torque_mode_with_host_pd_matches_position_servos(pinches: np.ndarray) -> None:
    forces = []
    for mode in ("position", "torque"):
        world = MujocoWorld(mode=mode)
        _pinch(world, pinches[0], 0.02)
        forces.append(world.observe().taxels.self_normal_n[0])
    assert forces[1] == pytest.approx(forces[0], rel=0.03)
    world = MujocoWorld(mode="torque")
    world.step(torque=np.zeros(DEFAULT_PROFILE.n_joints), physics_steps=3)  # one 3 ms driver period
    assert world.t == pytest.approx(3 * world.params.timestep_s)
    with pytest.raises(ValueError, match="torque mode"):
        MujocoWorld().step(torque=np.zeros(DEFAULT_PROFILE.n_joints))


def test_taxels_read_compression_on_the_pads_as_self_touch(pinches: np.ndarray) -> None:
    world = MujocoWorld()
    _pinch(world, pinches[2], 0.02)
    ob = world.observe()
    fr = ob.taxels
    assert fr.self_contact.all() and not fr.external_contact.any()
    np.testing.assert_allclose(fr.self_normal_n[0], fr.self_normal_n[1])
    assert np.all(fr.external_force == 0.0)
    z = fr.self_force[..., 2].sum(axis=1)
    assert np.all(z > 0.5 * fr.self_normal_n) and np.all(z < 1.5 * fr.self_normal_n)  # the patch takes the load
    assert fr.self_force.shape == DEFAULT_PROFILE.tactile_shape
    assert ob.raw.shape == DEFAULT_PROFILE.tactile_shape
    np.testing.assert_allclose(ob.self_counts, world.sensor.noiseless(fr.self_force[None])[0])
    world.reset()  # home pose: no contact, nothing on the taxels
    assert not world.observe().taxels.self_contact.any()
    assert np.all(world.observe().self_counts == 0.0)


def test_taxel_patches_sit_where_pinches_land(pinches: np.ndarray) -> None:
    """Each tip's patch centre is within 15 deg of the mean contact direction of the operator's pinches."""
    world = MujocoWorld()
    m, d, sites = world.model, world.data, world.hand.tip_site_ids
    kin = HandKinematics(DEFAULT_PROFILE)
    dirs: list[list[np.ndarray]] = [[] for _ in sites]
    for q_touch in pinches:
        q_cmd, _ = project_to_separation(kin, q_touch[None], 0, 1, -0.01)
        mujoco.mj_resetData(m, d)
        d.qpos[world.hand.qpos_adr] = q_touch
        d.ctrl[world.hand.actuator_ids] = q_cmd[0]
        mujoco.mj_step(m, d, nstep=300)
        for i in range(d.ncon):
            for t, s in enumerate(sites):
                local = d.site_xmat[s].reshape(3, 3).T @ (d.contact.pos[i] - d.site_xpos[s])
                dirs[t].append(local / np.linalg.norm(local))
    geometry = tip_taxel_geometry(world.hand)
    for t, finger in enumerate(DEFAULT_PROFILE.active_fingers):
        mean = np.mean(dirs[t], axis=0)
        mean /= np.linalg.norm(mean)
        polar, azimuth = np.deg2rad(patch_centre_deg(DEFAULT_PARAMS, finger))
        centre = np.array([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)])
        assert np.degrees(np.arccos(mean @ centre)) < 15.0, finger
        # The wrapped layout keeps the profile's taxel count and unit normals.
        assert geometry[t].shape == (4, DEFAULT_PROFILE.taxels_per_tip, 3)
        np.testing.assert_allclose(np.linalg.norm(geometry[t, 1], axis=-1), 1.0)


def test_pad_stiffness_is_a_parameter(pinches: np.ndarray) -> None:
    soft = dataclasses.replace(DEFAULT_PARAMS, pad_stiffness_n_per_m=DEFAULT_PARAMS.pad_stiffness_n_per_m / 2)
    world = MujocoWorld(params=soft)
    _pinch(world, pinches[0], 0.02)
    fn = world.observe().taxels.self_normal_n[0]
    assert fn == pytest.approx(pad_stiffness("self", soft) * -world.data.contact.dist[0], rel=0.02)


def test_lag_predicts_force_on_a_held_out_operator_episode() -> None:
    """The simulated operator's self-touch episodes: one linear map from q_cmd - q to each tip's normal force,
    fitted on some episodes, follows the force on another (the signal phase 1 of TaSA learns from)."""
    duration_s, fps = 20.0, 10.0
    lags, forces = [], []
    for seed in range(4):
        world = MujocoWorld(seed=seed)
        op = Operator(world.profile, world.preset, seed)
        traj = op.plan(duration_s)
        world.reset(traj[0])
        every = round(1.0 / (fps * world.preset.dt_s))
        lag, force = [], []
        for k in range(round(duration_s / world.preset.dt_s)):
            world.step(op.command(k * world.preset.dt_s))
            if k % every == every - 1:
                ob = world.observe()
                lag.append(ob.q_cmd - ob.q)
                force.append(ob.taxels.self_normal_n)
        lags.append(np.asarray(lag))
        forces.append(np.asarray(force))
    A = np.hstack([np.concatenate(lags[:-1]), np.ones((sum(map(len, lags[:-1])), 1))])
    W, *_ = np.linalg.lstsq(A, np.concatenate(forces[:-1]), rcond=None)
    pred = np.hstack([lags[-1], np.ones((len(lags[-1]), 1))]) @ W
    assert (forces[-1] > 0.0).mean() > 0.2  # the operator pinches
    for tip in range(DEFAULT_PROFILE.n_tips):
        assert np.corrcoef(pred[:, tip], forces[-1][:, tip])[0, 1] >= 0.9
