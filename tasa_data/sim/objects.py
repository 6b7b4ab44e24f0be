"""Object tasks in simulation: a held lead, coin or clip, its target, a scripted demonstration, a success predicate.

Each task's object is held in the index-thumb pinch (the episode starts with it grasped) and adds
external contact on top of self-touch: the grip load on both pads, and the push of the target back
through the object (shear on the pads, torque on the joints). The object's pose follows the pinch
frame (origin mid-gap, u from thumb to index, w the index's link axis across u), with an in-hand angle
and a protrusion sampled per trial. The target is an opening (pencil: 3.0 mm, tilted by the condition's
angle in the pad plane), a 32 x 2 mm slot (coin; left / middle / right) or a paper edge (clip; front /
middle / back). When the object's leading point reaches the entrance it enters if it is inside the
clearance (a small miss inside the chamfer centres in, unless the push needed breaks a thin lead),
else it is blocked by the rim and is pushed back in the grasp. Inside, the task's resistance (clip
spring, slot friction) must stay below the grip's friction or the object slips in the hand.

Success predicate: the object entered and reached the required depth while still held (a later release
is fine); a dropped or broken object fails. Difficulty follows the paper: thin leads rotate in the grasp
(angle error ~ 1/d) and break on the rim (strength ~ d^3); large pencil angles add orientation error
and stretch the reach; big coins have less clearance; the clip's front position sits at the edge of
the fingers' reach. This is a test bed for the pipeline, not a claim about the real tasks.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tasa_data.datasets.tasks import get_task
from tasa_data.sim.contact import ContactModel
from tasa_data.sim.kinematics import HandKinematics, KinState, cross
from tasa_data.sim.operator import pinch_library, project_to_separation
from tasa_data.sim.presets import SimPreset

MM = 1e-3
_ORIENT_SCALE_M = 0.03  # weight of orientation against position in the demonstration's control
_SLOT_OFFSET_M = {"left": -0.006, "middle": 0.0, "right": 0.006}
_CLIP_OFFSET_M = {"front": (0.006, 0.002), "middle": (0.0, 0.0), "back": (-0.006, -0.002)}  # (along edge, outward)
# Operator error multiplier by position: the paper's failures concentrate at the left slot (edges grazed) and
# the clip's front position (pushed only partway); the simulator puts that difficulty in the operator's aim.
_POSITION_DIFFICULTY = {"left": 1.6, "right": 1.1, "front": 1.8, "middle": 1.0, "back": 1.0}
_APPROACH_GAP_M = 0.006
_SLOT_CHAMFER_SCALE = 2.0  # a vending-machine coin slot has a wider lead-in than a pencil's opening
PadLoad = tuple[np.ndarray, np.ndarray]  # one fingertip pad on the object: (contact point, force), each (B, 3)
# The pencil's 0 deg axis is turned this much from the grasp's link axis, centring +-20 deg in the reach.
_ANGLE_CENTRE_RAD = float(np.deg2rad(8.0))  # nominal gap between the leading point and the entrance at the grasp pose


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", a, b)


def trial_parameters(task: str, condition: dict, preset: SimPreset) -> dict[str, float]:
    """Geometry and physics of one trial from its condition (metres, newtons, radians)."""
    spec = get_task(task)
    cond = spec.validate(condition)
    inf = float("inf")
    if task == "pencil":
        d = float(cond["diameter"]) * MM
        clearance = (spec.extra["opening_mm"] * MM - d) / 2.0
        return dict(
            thickness=d, protrusion=0.014, c_s=clearance, c_n=clearance, pitch_tol=np.deg2rad(8.0), roll_tol=inf,
            depth_req=0.004, f0=0.05, k_in=0.0, f_break=preset.lead_break_n * (d / MM) ** 3,
            angle=np.deg2rad(float(cond["angle"])), off_s=0.0, off_a=0.0,
            grasp_sigma=np.deg2rad(preset.grasp_ang_sigma_deg) / (d / MM),
            aim=1.0, chamfer=preset.chamfer_m,
        )  # fmt: skip
    if task == "coin":
        dia, thick = (v * MM for v in spec.extra["coins_mm"][cond["coin"]])
        slot_len, slot_w = (v * MM for v in spec.extra["slot_mm"])
        slot_chamfer = _SLOT_CHAMFER_SCALE * preset.chamfer_m
        return dict(
            thickness=thick, protrusion=0.7 * dia, c_s=(slot_len - dia) / 2.0, c_n=(slot_w - thick) / 2.0,
            pitch_tol=np.deg2rad(15.0),
            roll_tol=float(np.arcsin(min(1.0, (slot_w - thick + 2 * slot_chamfer) / (dia / 2)))),
            depth_req=0.6 * dia, f0=0.1, k_in=0.0, f_break=inf, angle=0.0,
            off_s=_SLOT_OFFSET_M[cond["slot"]], off_a=0.0, grasp_sigma=np.deg2rad(preset.grasp_ang_sigma_deg) * 0.5,
            aim=_POSITION_DIFFICULTY[cond["slot"]], chamfer=slot_chamfer,
        )  # fmt: skip
    if task == "clip":
        length = spec.extra["clip_length_mm"][cond["size"]] * MM
        off_s, off_a = _CLIP_OFFSET_M[cond["position"]]
        return dict(
            thickness=0.002, protrusion=0.45 * length, c_s=0.02, c_n=0.0009, pitch_tol=np.deg2rad(12.0),
            roll_tol=np.deg2rad(10.0), depth_req=0.3 * length, f0=0.2, k_in=25.0 if length < 0.04 else 18.0,
            f_break=inf, angle=0.0, off_s=off_s, off_a=off_a, grasp_sigma=np.deg2rad(preset.grasp_ang_sigma_deg) * 0.5,
            aim=_POSITION_DIFFICULTY[cond["position"]], chamfer=preset.chamfer_m,
        )  # fmt: skip
    raise ValueError(f"task {task!r} has no object in the simulator (object tasks: pencil, coin, clip)")


class ObjectTask:
    """The held objects and targets of B trials, their contact with the pads, and the success predicate."""

    def __init__(
        self,
        task: str,
        conditions: Sequence[dict | None],
        kin: HandKinematics,
        contact: ContactModel,
        preset: SimPreset,
        rngs: Sequence[np.random.Generator],
    ):
        names = kin.profile.active_fingers
        if "index" not in names or "thumb" not in names:
            raise ValueError(f"object tasks need the index and thumb active; the profile has {names}")
        self.task = task
        self.kin, self.contact, self.preset, self.rngs = kin, contact, preset, list(rngs)
        self.i_idx, self.i_thb = names.index("index"), names.index("thumb")
        self.B = len(conditions)
        rows = [trial_parameters(task, c or {}, preset) for c in conditions]
        self.par = {k: np.array([r[k] for r in rows], dtype=np.float64) for k in rows[0]}
        # Grasp pose: the operator's most central index-thumb pinch, opened to the object's thickness.
        lib = pinch_library(kin.profile, preset)[(self.i_idx, self.i_thb)]
        lim = kin.profile.joint_limits
        mid = lim.mean(axis=1)
        q_touch = lib[np.argmin(np.sum(((lib - mid) / (lim[:, 1] - lim[:, 0])) ** 2, axis=1))]
        q_touch = np.tile(q_touch, (self.B, 1))
        self.q_grasp, _ = project_to_separation(kin, q_touch, self.i_idx, self.i_thb, self.par["thickness"])
        self.q_grasp_cmd, _ = project_to_separation(
            kin, self.q_grasp, self.i_idx, self.i_thb, self.par["thickness"] - preset.grip_squeeze_m
        )
        # Nominal target from the grasp pose: the axis turned by the condition's angle about u, offsets applied.
        fr = self.frame(kin.fk(self.q_grasp))
        ang = self.par["angle"][:, None] + _ANGLE_CENTRE_RAD
        self.a = _unit(np.cos(ang) * fr["w"] + np.sin(ang) * fr["v"])
        self.n_t = fr["u"]
        self.s = _unit(cross(self.a, self.n_t))
        self.P_nominal = (
            fr["m"]
            + (self.par["protrusion"] + _APPROACH_GAP_M + self.par["off_a"])[:, None] * self.a
            + self.par["off_s"][:, None] * self.s
        )
        self.P = self.P_nominal.copy()
        self._zero_state()

    # ----- geometry -----
    def frame(self, st: KinState) -> dict[str, np.ndarray]:
        """Pinch frame: m mid-gap, u thumb->index, w index axis across u, v = u x w, d centre distance."""
        cI, cT = st.tip_pos[:, self.i_idx], st.tip_pos[:, self.i_thb]
        delta = cI - cT
        d = np.linalg.norm(delta, axis=-1)
        u = delta / np.maximum(d, 1e-12)[:, None]
        rI, rT = self.kin.tip_radius[self.i_idx], self.kin.tip_radius[self.i_thb]
        m = cT + (rT + 0.5 * (d - rI - rT))[:, None] * u
        z = st.tip_rot[:, self.i_idx, :, 2]
        w = _unit(z - _dot(z, u)[:, None] * u)
        v = cross(u, w)
        return {"m": m, "u": u, "w": w, "v": v, "d": d, "cI": cI, "cT": cT}

    def axis(self, fr: dict, gamma: np.ndarray) -> np.ndarray:
        return np.cos(gamma)[:, None] * fr["w"] + np.sin(gamma)[:, None] * fr["v"]

    def leading_point(self, fr: dict, gamma: np.ndarray, protrusion: np.ndarray) -> np.ndarray:
        return fr["m"] + protrusion[:, None] * self.axis(fr, gamma)

    # ----- state -----
    def _zero_state(self) -> None:
        B = self.B
        # (B,) per episode, typed np.ndarray: the np.where updates in update() have no fixed shape type.
        self.gamma: np.ndarray = np.zeros(B)
        self.protrusion: np.ndarray = self.par["protrusion"].copy()
        self.entered = np.zeros(B, dtype=bool)
        self.blocked = np.zeros(B, dtype=bool)
        self.dropped = np.zeros(B, dtype=bool)
        self.broken = np.zeros(B, dtype=bool)
        self.success = np.zeros(B, dtype=bool)
        self.depth: np.ndarray = np.zeros(B)
        self.push: np.ndarray = np.zeros(B)
        self.release_timer: np.ndarray = np.zeros(B)
        self.prev_depth: np.ndarray = np.full(B, -1.0)

    def initial_pose(self) -> np.ndarray:
        return self.q_grasp.copy()

    def reset(self, st: KinState) -> None:
        """New trials: in-hand angle and protrusion, target placement jitter (from each trial's stream)."""
        self._zero_state()
        p = self.preset
        for i, rng in enumerate(self.rngs):
            self.gamma[i] = rng.normal(0.0, self.par["grasp_sigma"][i])
            self.protrusion[i] = self.par["protrusion"][i] + rng.normal(0.0, 0.001)
            jitter = rng.normal(0.0, p.place_sigma_m, size=2)
            self.P[i] = self.P_nominal[i] + jitter[0] * self.s[i] + jitter[1] * self.n_t[i]
        fr = self.frame(st)
        self.prev_depth = _dot(self.leading_point(fr, self.gamma, self.protrusion) - self.P, self.a)

    @property
    def present(self) -> np.ndarray:
        return ~(self.dropped | self.broken)

    def grip(self, fr: dict) -> tuple[np.ndarray, np.ndarray]:
        """Grip penetration per pad (B,) and normal load (B,) at frame fr."""
        rI, rT = self.kin.tip_radius[self.i_idx], self.kin.tip_radius[self.i_thb]
        pen = np.clip((rI + rT + self.par["thickness"] - fr["d"]) / 2.0, 0.0, None)
        pen = np.where(self.present, pen, 0.0)
        return pen, self.preset.k_hertz * pen**1.5

    def update(self, st: KinState, dt: float) -> None:
        """Advance the object state machine one step at the measured joints."""
        p, par = self.preset, self.par
        fr = self.frame(st)
        _, fn = self.grip(fr)
        held = self.present & (fn >= p.hold_force_n)
        self.release_timer = np.where(held, 0.0, self.release_timer + dt)
        self.dropped |= self.present & ~self.success & (self.release_timer > 0.15)
        o = self.axis(fr, self.gamma)
        rel = self.leading_point(fr, self.gamma, self.protrusion) - self.P
        depth = _dot(rel, self.a)
        e_s, e_n = np.abs(_dot(rel, self.s)), np.abs(_dot(rel, self.n_t))
        pitch = np.arccos(np.clip(_dot(o, self.a), -1.0, 1.0))
        roll = np.arcsin(np.clip(np.abs(_dot(fr["u"], self.s)), 0.0, 1.0))
        angles_ok = (pitch <= par["pitch_tol"]) & (roll <= par["roll_tol"])
        aligned = (e_s <= par["c_s"]) & (e_n <= par["c_n"]) & angles_ok
        ch = par["chamfer"]
        near = (e_s <= par["c_s"] + ch) & (e_n <= par["c_n"] + ch) & angles_ok
        arriving = self.present & ~self.entered & ~self.blocked & (depth >= 0.0) & (self.prev_depth < 0.0)
        excess = np.maximum(e_s - par["c_s"], e_n - par["c_n"]).clip(0.0, None)
        centring_force = 0.3 * excess / ch
        self.broken |= arriving & ~aligned & near & (centring_force > par["f_break"])
        self.entered |= arriving & (aligned | (near & (centring_force <= par["f_break"])))
        self.blocked |= arriving & ~self.entered & ~self.broken
        self.blocked &= depth >= 0.0  # backing off frees it
        limit = p.grip_mu * 2.0 * fn
        # Blocked by the rim: the push grows with the overshoot; beyond the grip's friction the object slips back.
        f_rim = p.k_block_n_per_m * np.clip(depth, 0.0, None)
        self.broken |= self.blocked & (f_rim > par["f_break"])
        slip_rim = self.blocked & (f_rim > limit)
        self.protrusion -= np.where(slip_rim, (f_rim - limit) / p.k_block_n_per_m, 0.0)
        # Inside: resistance f0 + k_in depth; when it beats the grip, the fingers slide along the object.
        f_in = par["f0"] + par["k_in"] * np.clip(depth, 0.0, None)
        advance = depth - self.depth
        slip_in = self.entered & (f_in > limit) & (advance > 0.0)
        self.protrusion -= np.where(slip_in, advance, 0.0)
        depth = np.where(slip_in, self.depth, depth)
        self.entered &= depth > -0.0005  # pulled back out
        self.push = np.where(self.present & self.blocked, np.minimum(f_rim, limit), 0.0)
        self.push = np.where(self.present & self.entered, np.minimum(f_in, limit), self.push)
        self.depth = np.where(self.entered, depth, 0.0)
        self.success |= self.entered & held & (self.depth >= par["depth_req"]) & ~self.broken
        self.prev_depth = depth

    def _pad_forces(self, st: KinState) -> tuple[dict[str, np.ndarray], np.ndarray, PadLoad, PadLoad, np.ndarray]:
        fr = self.frame(st)
        pen, fn = self.grip(fr)
        u = fr["u"]
        rI, rT = self.kin.tip_radius[self.i_idx], self.kin.tip_radius[self.i_thb]
        pI = fr["cI"] - rI * u
        pT = fr["cT"] + rT * u
        shear = -0.5 * self.push[:, None] * self.a
        FI = fn[:, None] * u + shear
        FT = -fn[:, None] * u + shear
        return fr, pen, (pI, FI), (pT, FT), fn

    def grip_constraint(self, st: KinState) -> tuple[np.ndarray, np.ndarray]:
        """(gripping (B,), d(grip gap)/dq (B, n)): the object's contact as a constraint direction."""
        fr = self.frame(st)
        pen, _ = self.grip(fr)
        JI = self.kin.point_jacobian(st, self.i_idx, fr["cI"])
        JT = self.kin.point_jacobian(st, self.i_thb, fr["cT"])
        return pen > 0.0, np.einsum("bi,bij->bj", fr["u"], JI - JT)

    def joint_load(self, st: KinState) -> tuple[np.ndarray, np.ndarray]:
        """Joint torque (B, n) of the object on the pads, and the grip's stiffness diagonal."""
        fr, pen, (pI, FI), (pT, FT), _ = self._pad_forces(st)
        JI = self.kin.point_jacobian(st, self.i_idx, pI)
        JT = self.kin.point_jacobian(st, self.i_thb, pT)
        tau = np.einsum("bij,bi->bj", JI, FI) + np.einsum("bij,bi->bj", JT, FT)
        grad = 0.5 * np.einsum("bi,bij->bj", fr["u"], JI - JT)
        kdiag = (1.5 * self.preset.k_hertz * np.sqrt(pen))[:, None] * grad**2
        return tau, kdiag

    def taxel_load(self, st: KinState) -> tuple[np.ndarray, np.ndarray]:
        """External load per taxel (B, tips, taxels, 3) in N and the external-contact flags (B, tips)."""
        fr, _, (pI, FI), (pT, FT), fn = self._pad_forces(st)
        taxels = self.kin.taxels(st)
        out = np.zeros((self.B, self.kin.n_tips, self.kin.taxel_local.shape[0], 3))
        out[:, self.i_idx] = self.contact.taxel_load(taxels, self.i_idx, pI, FI, -fr["u"])
        out[:, self.i_thb] = self.contact.taxel_load(taxels, self.i_thb, pT, FT, fr["u"])
        flags = np.zeros((self.B, self.kin.n_tips), dtype=bool)
        flags[:, self.i_idx] = fn > 0.0
        flags[:, self.i_thb] = fn > 0.0
        return out, flags


class ScriptedDemo:
    """A scripted operator demonstrating an object task: align, insert along the target axis, hold, release.

    It steers by what a person sees (the fingers and the object, with the preset's perception errors) with a
    damped least-squares resolved-rate loop on the follower target, so the PD lag under the grip is
    corrected as a person would; what it cannot see (part of the in-hand error) stays.
    """

    def __init__(self, world, duration_s: float, every: int = 4):
        self.world = world
        obj: ObjectTask = world.objects
        self.obj = obj
        p = world.preset
        self.T = duration_s * np.array([0.075, 0.25, 0.55, 0.72])  # hold, align, insert, hold; then release
        self.every = every
        self.calls = 0
        B = obj.B
        self.gamma_seen = np.empty(B)
        self.P_seen = np.empty((B, 3))
        self.a_seen = np.empty((B, 3))
        self.roll_seen = np.zeros(B)  # the roll (u . s) the operator believes is zero
        self.roll_weight = np.where(np.isfinite(obj.par["roll_tol"]), _ORIENT_SCALE_M, 0.0)  # leads are round
        ang_sigma = obj.par["aim"] * np.deg2rad(
            p.operator_ang_sigma_deg + p.operator_ang_per_20deg * np.abs(np.rad2deg(obj.par["angle"])) / 20.0
        )
        for i, rng in enumerate(obj.rngs):
            self.gamma_seen[i] = obj.gamma[i] * p.perceive_frac
            e = rng.normal(0.0, p.operator_pos_sigma_m * obj.par["aim"][i], size=2)
            self.P_seen[i] = obj.P[i] + e[0] * obj.s[i] + e[1] * obj.n_t[i]
            tilt = rng.normal(0.0, ang_sigma[i], size=2)
            self.a_seen[i] = _unit(obj.a[i] + tilt[0] * obj.s[i] + tilt[1] * obj.n_t[i])
            self.roll_seen[i] = np.sin(rng.normal(0.0, ang_sigma[i]))
        self.q_cmd = obj.q_grasp_cmd.copy()
        self.start: dict | None = None
        self.sep_target = obj.par["thickness"] - p.grip_squeeze_m

    def _task_space(self, q: np.ndarray) -> np.ndarray:
        """[leading point (3), scaled axis (3), tip separation (1), scaled roll (1)] as the operator sees them."""
        obj = self.obj
        fr = obj.frame(obj.kin.fk(q))
        L = obj.leading_point(fr, self.gamma_seen, obj.protrusion)
        o = obj.axis(fr, self.gamma_seen)
        rI, rT = obj.kin.tip_radius[obj.i_idx], obj.kin.tip_radius[obj.i_thb]
        roll = self.roll_weight * _dot(fr["u"], obj.s)
        return np.hstack([L, _ORIENT_SCALE_M * o, (fr["d"] - rI - rT)[:, None], roll[:, None]])

    def command(self, world, t: float) -> np.ndarray:
        self.calls += 1
        if t < self.T[0] or (self.calls - 1) % self.every:
            return self.q_cmd
        obj, B = self.obj, self.obj.B
        x_meas = self._task_space(world.q)
        if self.start is None:
            self.start = {"L": x_meas[:, :3].copy(), "o": x_meas[:, 3:6] / _ORIENT_SCALE_M}
        pre = self.P_seen - 0.004 * self.a_seen
        end = self.P_seen + (obj.par["depth_req"] + 0.003)[:, None] * self.a_seen
        T = self.T
        if t < T[1]:
            s = _smooth((t - T[0]) / (T[1] - T[0]))
            L_star = self.start["L"] + s * (pre - self.start["L"])
            o_star = _unit(self.start["o"] + s * (self.a_seen - self.start["o"]))
        else:
            s = _smooth((t - T[1]) / (T[2] - T[1]))
            L_star = pre + s * (end - pre)
            o_star = self.a_seen
        sep_star = self.sep_target + (0.012 if t >= T[3] else 0.0)
        x_cmd = self._task_space(self.q_cmd)
        err = np.hstack(
            [
                L_star - x_meas[:, :3],
                _ORIENT_SCALE_M * o_star - x_meas[:, 3:6],
                (sep_star - x_cmd[:, 6])[:, None],
                (self.roll_weight * self.roll_seen - x_meas[:, 7])[:, None],
            ]
        )
        if t >= T[3]:
            err[:, :6] = 0.0  # releasing: only open the pinch
            err[:, 7] = 0.0
        n = self.q_cmd.shape[1]
        h = 1e-4
        J = np.empty((B, x_cmd.shape[1], n))
        for j in range(n):
            dq = self.q_cmd.copy()
            dq[:, j] += h
            J[:, :, j] = (self._task_space(dq) - x_cmd) / h
        lam = 1e-5
        JJt = J @ J.transpose(0, 2, 1) + lam * np.eye(x_cmd.shape[1])
        step = np.einsum("bji,bj->bi", J, np.linalg.solve(JJt, err[..., None])[..., 0])
        step *= 0.6
        norm = np.linalg.norm(step, axis=-1, keepdims=True)
        step *= np.minimum(1.0, 0.03 / np.maximum(norm, 1e-12))
        self.q_cmd = obj.kin.profile.clip_to_limits(self.q_cmd + step)
        return self.q_cmd


def _smooth(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
