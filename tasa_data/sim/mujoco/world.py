"""One simulated rig on MuJoCo: the hand, an optional task object and fixture, taxels and the uSkin model.

`MujocoWorld(task, condition, mode=...)` builds the model for one trial and steps it at the preset's world
rate (`preset.dt_s`, a whole number of physics steps). In "position" mode the follower target goes to
MuJoCo's position servos (the batch generator's case); in "torque" mode joint torques come from outside
(the simulated rig, where the driver's PD loop runs host-side and its torques arrive over the fake CAN
bus), and `step(q_cmd=...)` runs the same PD law host-side at every physics step.

`observe()` reads the taxels from the contacts (`taxels.TaxelReadout`), adds the uSkin-like counts model
(`tasa_data.sim.sensor.TactileSensor`) and returns ground truth beside it. For object tasks the world
tracks `held` (both pads grip the object with at least the preset's hold force), `dropped` (not held for
`DROP_AFTER_S`) and latches `success` (the task predicate of `objects.success`).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from tasa_data.hand import DEFAULT_PROFILE, HandProfile
from tasa_data.sim.kinematics import HandKinematics
from tasa_data.sim.mujoco.model import DEFAULT_PARAMS, HandModel, Mode, MujocoParams
from tasa_data.sim.mujoco.objects import (
    DEFAULT_OBJECT_PARAMS,
    FIXTURE_BODY,
    OBJECT_BODY,
    ObjectParams,
    ObjectSpec,
    ObjectState,
    fixture_pose,
    grasp_pose,
    object_spec,
    pinch_frame,
    place,
    scene_xml,
    slide_axes,
    success,
    trial_squeeze,
)
from tasa_data.sim.mujoco.taxels import TaxelFrame, TaxelReadout
from tasa_data.sim.presets import SimPreset, get_preset
from tasa_data.sim.sensor import TactileSensor
from tasa_data.sim.streams import episode_rng

DROP_AFTER_S = 0.15  # an object not held this long counts as dropped (as in the kinematic world)


@dataclass
class MjObservation:
    """Sensors and ground truth at one instant (one rig; tips in profile order)."""

    t: float
    q: np.ndarray  # (n_joints,) measured joints (rad)
    qdot: np.ndarray  # (n_joints,)
    q_cmd: np.ndarray  # (n_joints,) follower target in force (position mode; last PD target in torque mode)
    taxels: TaxelFrame  # noiseless loads (N) and contact flags, split self / external
    raw: np.ndarray  # (tips, taxels, 3) raw uSkin counts
    self_counts: np.ndarray  # (tips, taxels, 3) noiseless self-touch counts above baseline
    external_counts: np.ndarray  # (tips, taxels, 3) noiseless external counts above baseline


class MujocoWorld:
    """One rig on MuJoCo: follower joints, fingertip contact, a task object held by friction, taxels."""

    def __init__(
        self,
        task: str = "self_touch",
        condition: dict | None = None,
        profile: HandProfile = DEFAULT_PROFILE,
        preset: str | SimPreset = "default",
        params: MujocoParams = DEFAULT_PARAMS,
        object_params: ObjectParams = DEFAULT_OBJECT_PARAMS,
        mode: Mode = "position",
        seed: int = 0,
    ):
        self.profile, self.preset, self.params, self.object_params = profile, get_preset(preset), params, object_params
        self.task, self.mode, self.seed = task, mode, int(seed)
        self.kin = HandKinematics(profile, self.preset)
        self.spec: ObjectSpec | None = None
        scene = None
        if task != "self_touch":
            self.spec = object_spec(task, condition, object_params)
            self._grasp_for(self.seed)
            names = profile.active_fingers
            self.i_idx, self.i_thb = names.index("index"), names.index("thumb")
            self.pinch = pinch_frame(self.kin, self.q_open, self.i_idx, self.i_thb)  # at the grasp pose
            self.placement = place(self.spec, self.pinch, object_params)
            scene = scene_xml(self.spec, self.placement, object_params)
        self.hand = HandModel(profile, self.preset, params, mode, scene)
        self.model = self.hand.model
        self.data = self.hand.make_data()
        self.readout = TaxelReadout(self.hand)
        if self.spec is not None:
            m = self.model
            self.object_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, OBJECT_BODY)
            self.fixture_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, FIXTURE_BODY)
            jnt = m.body_jntadr[self.object_body]
            self.object_qpos = slice(m.jnt_qposadr[jnt], m.jnt_qposadr[jnt] + 7)
            self.object_dof = slice(m.jnt_dofadr[jnt], m.jnt_dofadr[jnt] + 6)
        self.reset(seed=self.seed)

    def _grasp_for(self, seed: int) -> None:
        """The open and gripping poses of the grasp of the episode with this seed (its squeeze: `trial_squeeze`)."""
        self.grip_squeeze_m = trial_squeeze(self.preset, seed)
        self.q_open, self.q_grip = grasp_pose(
            self.profile,
            self.preset,
            self._object_spec().thickness - self.object_params.grip_pre_squeeze_m,
            self.grip_squeeze_m,
        )

    # ----- state -----
    def reset(self, q0: np.ndarray | None = None, seed: int | None = None) -> None:
        """Rest at q0, or by default at home (self-touch) or in the grasp (object tasks).

        Object tasks always place the object at its grasp location. With q0 None the fingers start at the
        grasp, the grip closes and settles for `ObjectParams.settle_s`, and the fixture is then put ahead
        of where the settled object points; with q0 given the fingers rest at q0, nothing holds the
        object and the fixture stays at the nominal placement. The fixture is jittered by the preset's
        `place_sigma_m` from the episode's "object" stream.
        """
        if seed is not None:
            self.seed = int(seed)
            if self.spec is not None and trial_squeeze(self.preset, self.seed) != self.grip_squeeze_m:
                self._grasp_for(self.seed)  # the new trial's grasp (the open pose, so the placement, is the same)
        m, d, p = self.model, self.data, self.preset
        self.sensor = TactileSensor([episode_rng(self.seed, "sensor")], self.profile, p)
        self._sensor_dt = 0.0  # drift time owed to the sensor (its OU update is exact over any interval)
        mujoco.mj_resetData(m, d)
        grasp = self.spec is not None and q0 is None
        if q0 is None:
            q0 = self.q_open if grasp else self.profile.home_pose
        q0 = self.profile.clip_to_limits(np.asarray(q0, dtype=np.float64))
        d.qpos[self.hand.qpos_adr] = q0
        self.q_cmd = q0.copy()
        self.t = 0.0
        self.success = False
        self.dropped = False
        self._release_timer = 0.0
        self._task_dt = 0.0  # world time since the task's state was last judged
        if self.spec is not None:
            quat = np.empty(4)
            mujoco.mju_mat2Quat(quat, np.ascontiguousarray(self.placement.object_rot).ravel())
            d.qpos[self.object_qpos] = np.concatenate([self.placement.object_pos, quat])
            self._place_fixture(self.placement.fixture_pos, self.placement.fixture_rot)
        if grasp:
            self.q_cmd = self.q_grip.copy()
        self._set_targets(self.q_cmd)
        mujoco.mj_forward(m, d)
        if grasp:
            self.run(self.q_cmd, self.object_params.settle_s)
            # The fixture goes where the settled object points (the grip shifts and turns it a little).
            st = self.object_state()
            self._place_fixture(*fixture_pose(self._object_spec(), st.object_pos, st.object_rot, self.object_params))
            mujoco.mj_forward(m, d)
            self.t = 0.0
            self.success = False
            self.dropped = False
            self._release_timer = 0.0
            self._task_dt = 0.0

    def _place_fixture(self, pos: np.ndarray, rot: np.ndarray) -> None:
        """Put the (static) fixture at pos with axes rot, jittered in its local x and y by the preset."""
        jitter = episode_rng(self.seed, "object").normal(0.0, self.preset.place_sigma_m, size=2)
        # Where the fixture would be without the jitter: where the person puts it, and all the students know.
        self.fixture_nominal_pos = np.asarray(pos, dtype=np.float64).copy()
        m = self.model
        m.body_pos[self.fixture_body] = pos + jitter[0] * rot[:, 0] + jitter[1] * rot[:, 1]
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot).ravel())
        m.body_quat[self.fixture_body] = quat

    def _set_targets(self, q_cmd: np.ndarray) -> None:
        self.q_cmd = self.profile.clip_to_limits(np.asarray(q_cmd, dtype=np.float64))
        if self.mode == "position":
            self.data.ctrl[self.hand.actuator_ids] = self.q_cmd

    def pd_torque(self, q_cmd: np.ndarray) -> np.ndarray:
        """The position servo's law host-side: kp (q_cmd - q) - kv qdot, clipped to the torque caps."""
        p, d = self.preset, self.data
        tau = p.kp_nm_per_rad * (q_cmd - d.qpos[self.hand.qpos_adr]) - p.damping_nms_per_rad * d.qvel[self.hand.dof_adr]
        return np.clip(tau, -self.hand.torque_cap, self.hand.torque_cap)

    def step(
        self, q_cmd: np.ndarray | None = None, torque: np.ndarray | None = None, physics_steps: int | None = None
    ) -> None:
        """Advance one world step (preset.dt_s) toward q_cmd, or (torque mode) under joint torques held.

        physics_steps: advance this many physics steps instead (e.g. one driver period in the rig).
        """
        m, d = self.model, self.data
        n = self.hand.substeps if physics_steps is None else int(physics_steps)
        if torque is not None:
            if self.mode != "torque":
                raise ValueError("torques drive the world only in torque mode (MujocoWorld(mode='torque'))")
            d.ctrl[self.hand.actuator_ids] = torque
            mujoco.mj_step(m, d, nstep=n)
        else:
            if q_cmd is not None:
                self._set_targets(q_cmd)
            if self.mode == "position":
                mujoco.mj_step(m, d, nstep=n)
            else:
                for _ in range(n):
                    d.ctrl[self.hand.actuator_ids] = self.pd_torque(self.q_cmd)
                    mujoco.mj_step(m, d)
        dt = n * self.params.timestep_s
        self.t += dt
        self._sensor_dt += dt
        if self.spec is not None:
            # The task's state (held, success, the drop timer) once per world step at most: the rig steps a driver
            # period (3 ms) at a time, and reading the grip's contact forces costs as much as the physics does.
            self._task_dt += dt
            if self._task_dt >= self.preset.dt_s - 1e-9:
                self._update_task(self._task_dt)
                self._task_dt = 0.0

    def run(self, q_cmd: np.ndarray, duration_s: float) -> None:
        """Hold the target q_cmd for duration_s (whole world steps)."""
        for _ in range(max(1, round(duration_s / self.preset.dt_s))):
            self.step(q_cmd)

    # ----- readout -----
    @property
    def q(self) -> np.ndarray:
        return self.data.qpos[self.hand.qpos_adr].copy()

    @property
    def qdot(self) -> np.ndarray:
        return self.data.qvel[self.hand.dof_adr].copy()

    def observe(self) -> MjObservation:
        """Taxels from the current contacts, the uSkin counts on top, joints and ground truth."""
        fr = self.readout.read(self.data)
        if self._sensor_dt > 0.0:
            self.sensor.advance(self._sensor_dt)
            self._sensor_dt = 0.0
        self_counts = self.sensor.noiseless(fr.self_force[None])[0]
        ext_counts = self.sensor.noiseless(fr.external_force[None])[0]
        raw = self.sensor.read(fr.total_force[None])[0]
        return MjObservation(self.t, self.q, self.qdot, self.q_cmd.copy(), fr, raw, self_counts, ext_counts)

    def grip_force(self) -> np.ndarray:
        """(tips,) normal force (N) each fingertip exerts on the object (not on fixtures)."""
        out = np.zeros(self.profile.n_tips)
        d, h = self.data, self.hand
        n = d.ncon
        if n == 0 or self.spec is None:
            return out
        geom = np.asarray(d.contact.geom[:n])
        f6 = np.zeros(6)
        for i in np.flatnonzero(h.is_object_geom[geom].any(axis=1) & (h.geom_tip[geom] >= 0).any(axis=1)):
            mujoco.mj_contactForce(self.model, d, int(i), f6)
            out[h.geom_tip[geom[i]].max()] += f6[0]
        return out

    def grip_points(self) -> np.ndarray:
        """(tips, 3) where each fingertip touches the object, in the object's frame (nan: no contact).

        Under stick these stay put on the object; when the object slips in the grasp they travel along it.
        """
        out = np.full((self.profile.n_tips, 3), np.nan)
        d, h = self.data, self.hand
        n = d.ncon
        if n == 0 or self.spec is None:
            return out
        geom = np.asarray(d.contact.geom[:n])
        R = d.xmat[self.object_body].reshape(3, 3)
        x = d.xpos[self.object_body]
        sums = np.zeros((self.profile.n_tips, 3))
        counts = np.zeros(self.profile.n_tips)
        for i in np.flatnonzero(h.is_object_geom[geom].any(axis=1) & (h.geom_tip[geom] >= 0).any(axis=1)):
            t = h.geom_tip[geom[i]].max()
            sums[t] += R.T @ (d.contact.pos[i] - x)
            counts[t] += 1
        hit = counts > 0
        out[hit] = sums[hit] / counts[hit, None]
        return out

    def grip_slide(self, before: np.ndarray, after: np.ndarray) -> np.ndarray:
        """(tips,) how far each pad slid on the object between two `grip_points` readings (nan: no contact).

        Only the travel along the gripped faces counts (`objects.slide_axes`): a pad pressing deeper moves
        the contact point along the normal, a lead rolling between the pads moves it round the lead.
        """
        axes = slide_axes(self._object_spec())
        return np.linalg.norm((after - before) @ axes.T, axis=1)

    def slip_speed(self) -> np.ndarray:
        """(tips,) the largest tangential sliding speed (m/s) between each pad and the object (nan: no contact).

        The relative velocity of the two bodies at each contact point, less its normal part: zero when the
        pad sticks (rolling and pressing included), the sliding speed when the object slips in the grasp.
        """
        out = np.full(self.profile.n_tips, np.nan)
        d, h, m = self.data, self.hand, self.model
        n = d.ncon
        if n == 0 or self.spec is None:
            return out
        geom = np.asarray(d.contact.geom[:n])
        vel = np.zeros(6)

        def point_velocity(body: int, point: np.ndarray) -> np.ndarray:
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, body, vel, 0)  # (angular, linear) at xpos
            return vel[3:] + np.cross(vel[:3], point - d.xpos[body])

        for i in np.flatnonzero(h.is_object_geom[geom].any(axis=1) & (h.geom_tip[geom] >= 0).any(axis=1)):
            t = h.geom_tip[geom[i]].max()
            point = d.contact.pos[i]
            tip_body = m.geom_bodyid[h.tip_geom_ids[t]]
            rel = point_velocity(self.object_body, point) - point_velocity(tip_body, point)
            normal = d.contact.frame[i, :3]
            speed = float(np.linalg.norm(rel - (rel @ normal) * normal))
            out[t] = speed if np.isnan(out[t]) else max(out[t], speed)
        return out

    def held(self) -> bool:
        """Both the index and the thumb grip the object with at least the preset's hold force."""
        if self.spec is None:
            return False
        f = self.grip_force()
        return bool(min(f[self.i_idx], f[self.i_thb]) >= self.preset.hold_force_n)

    def object_state(self) -> ObjectState:
        """Object and fixture poses (hand frame) and the held flag, for the success predicate."""
        self._object_spec()
        d = self.data
        return ObjectState(
            d.xpos[self.object_body].copy(),
            d.xmat[self.object_body].reshape(3, 3).copy(),
            d.xpos[self.fixture_body].copy(),
            d.xmat[self.fixture_body].reshape(3, 3).copy(),
            self.held(),
        )

    def object_velocity(self) -> np.ndarray:
        """(6,) the object's free-joint velocity (linear in the world frame, angular in the body frame)."""
        return self.data.qvel[self.object_dof].copy()

    def _object_spec(self) -> ObjectSpec:
        if self.spec is None:
            raise ValueError("self_touch has no object")
        return self.spec

    def _update_task(self, dt: float) -> None:
        state = self.object_state()
        self._release_timer = 0.0 if state.held else self._release_timer + dt
        if not self.success:
            self.success = success(self._object_spec(), state, self.object_params) and not self.dropped
            self.dropped |= self._release_timer > DROP_AFTER_S and not self.success
