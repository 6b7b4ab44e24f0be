"""The expert operator of the object tasks: it acts on the world's state, and DART noise for its demonstrations.

`Expert(world)` steers one `MujocoWorld` from what the simulator knows: the object's pose (its leading
point and axes, as it sits in the grasp right now, slip included), the fixture's pose and the grip. It
closes the loop on the object, not on the fingers: each control tick it reads where the object's leading
point and axes are, and moves the follower target by a damped least-squares step of the grasp's task
Jacobian toward

- phase 1 (align, `preset.expert_align_s`): the leading point on the fixture's axis, before the entrance,
  the lead's leading direction along the insertion axis, the coin's and the clip's face square to the slot
  and the sheet (a lead is round: its roll is free; a coin is a disc: its turn in its own plane is free; the
  clip goes on where it is along the sheet's edge);
- phase 2 (insert): once aligned inside the fixture's clearance, the target depth grows at
  `preset.expert_speed_m_s` up to the task's depth (lead end 4 mm deep, 60 % of the coin through the slot,
  30 % of the clip on the sheet) plus a margin; blocked on the rim, or caught at the entrance out of line,
  it backs off and realigns; inside the fixture it only pushes along the axis (slowly where the pads ride on
  the fixture); then it holds there.

The coin's expert feels first (`_FEEL_FIRST`): it goes in where the coin is, and slides along the slot toward its
middle only once the rim has met one of the slot's ends, since nothing its students sense tells the slot's side
before that contact.

The coin's grip also keeps where the pads sit on it: the round tips roll on its faces as the fingers turn, and a
contact rolled toward the coin's centre puts the pads on the slot's rails before the coin is in (`_HOLD_ROLL`).

The grip is kept by a separation target on the fingertips (the object's thickness less the trial's squeeze,
`world.grip_squeeze_m`), so the PD lag carries the grip force as in the recordings (the clip: the settled
grip force). The Jacobian maps joint motion to motion of the object as if it stuck in the pads: the lead
in the pinch frame, a flat object (coin, clip) at the pads' material points with the tips' centre line
square to its face (`Expert._grasp_jacobian`). The object's pose is re-read every tick, so a slip is seen
and corrected, not assumed away.

DART (Laskey et al. 2017): a demonstration executes the expert's command plus noise (`DartNoise`, an
Ornstein-Uhlenbeck process per joint, `preset.dart_sigma_rad`, `preset.dart_tau_s`) and records the
expert's clean command as the action. The expert then corrects the disturbance it meets, so the data holds
corrective examples, and the labels stay what the expert wanted.
"""

from __future__ import annotations

import mujoco
import numpy as np

from tasa_data.sim.mujoco.objects import leading_point, object_axes
from tasa_data.sim.mujoco.world import MujocoWorld

_FD_STEP_RAD = 1e-4
# How the object moves with the joints, per task. The lead (round, it rolls between the pads) is taken as stuck in
# the pinch frame of the measured joints. The coin and the clip (flat, pressed between the pads) are taken as
# stuck to the pads' material points at the two contacts, with the tips' centre line held square to their face
# (`Expert._grasp_jacobian`): turning the pinch frame alone shears a flat grasp, which the pads' friction resists
# (the joints then lag the command and the face does not turn: a coin moved to the right slot tilted 3 deg and
# stayed there).
_GRASP_MODEL = {"pencil": False, "coin": True, "clip": True}
# How a flat object's grip is held: the coin by the commanded tip separation (the object's thickness less the
# trial's squeeze, `world.grip_squeeze_m`, as the lead); the clip as the settled grip force (the sheet drags on its
# plates while it slides on, and a separation target then let the grip fade below the hold force in the big clip's
# longer moves).
_GRIP_AS_FORCE = {"pencil": False, "coin": False, "clip": True}
# A flat grasp: the loop gain is this many times `preset.expert_gain` (DART's noise moves the rim by about the
# slot's clearance; a faster loop holds it in line).
_FLAT_GAIN_SCALE = 2.5
# The lateral and the orientation error the expert acts on are capped here (every task): the coin's 6 mm to a side
# slot goes as a steady slide, not a jerk that turns it in the grip, and a 2.0 mm lead knocked off line by DART in
# front of the bore is brought back without the lunge that turned it 5-25 deg in the grip (7/10 at -20 deg before).
_MAX_ERR_M = 0.0005
_STUCK_S = 0.25  # a flat object at the entrance, out of line this long: the rim has caught; lift off, realign
_MAX_STEP_RAD = 0.02  # largest change of the target in one control tick (norm over the joints)
_DEPTH_MARGIN_M = 0.002  # the lead goes this much deeper than the predicate needs
_SHARE_MARGIN = 0.08
_GUIDED_DEPTH_M = 0.001  # past the entrance by this much, the fixture guides the object
_ENTRY_ZONE_M = 0.002  # within this of the entrance the expert slows down (tight fixtures)
_BLOCKED_M = 0.0015  # the object lags the wanted depth by this much: blocked on the rim, back off and realign
_BACKOFF_M = 0.002  # how far before the entrance it backs off to
_TIGHT_LEAD_M = 0.0005  # a tight fixture: the wanted depth leads the object by at most this before it is in
# Where the pads sit on the coin is held (one-sided): the 12 mm-radius tips roll on the coin's faces as the fingers
# turn, and the joints that carry a coin to the right slot turned them so that the contact rolled about 1.6 mm toward
# the coin's centre (to the left slot it rolled about 2 mm back toward the trailing rim). Rolled forward, the pads
# met the slot's rails before 60 % of a 1 yen coin was through; the rails then took the squeeze, the grip fell below
# the hold force and the coin dropped (1 yen right: 5/10). The expert lets the contact roll back freely but
# steers it back when it rolls ahead of where it sat at reset, or (a coin gripped further back) ahead of where the
# pads still clear the rails at success (`Expert.roll0`; `Expert._grasp_jacobian`'s last row).
_HOLD_ROLL = {"pencil": False, "coin": True, "clip": False}
# The coin's slot sits left, middle or right of the coin (its position along the slot's length is the cell), and
# nothing the policy senses tells which before the coin touches the fixture (the first-frame slot probe is at
# chance). An expert that slid toward the slot from the first tick acted on what its students cannot know:
# behaviour cloning averaged left and right into the middle. So the coin's expert feels first, as a person
# who cannot see the slot would: it goes in where the coin is, and slides along the slot only once the coin's
# rim has met one of the slot's ends (the end pushes it toward the slot's middle; from then on touch tells the side:
# docs/simulation.md, the slot probe). A coin that clears both ends goes straight in. Across the slot it is the
# same: the slot plate lands `place_sigma_m` (0.4 mm) off, more than the 0.10-0.25 mm clearance, and nothing tells
# the students where before the coin touches (docs/evaluation.md, point 7). So the expert aims at where the plate
# is put (`MujocoWorld.fixture_nominal_pos`). Touch hardly tells the side either once the rim rests on a rail (a
# probe on 1.5-4 s of tactile: 0.55 for the sign), so the expert does not read the plate's place after the touch
# either: it searches, as a person feels for a slot they cannot see. Each time the rim is blocked on the plate it
# lifts off and tries again a step further out, alternating sides (`search_offset`); once the rim dips into the
# slot it holds the coin there across the slot and the walls guide it.
_SEARCH_STEP_M = 0.0002  # each try lands this much further out than the one before it on that side
_SEARCH_MAX_M = 0.0012  # tries go out to this (three times the plate's jitter), then start again
_DIP_M = 0.0002  # the rim this far past the plate's top: it is in the slot
_RIM_BLOCK_S = 0.2  # the rim at the plate this long without dipping in: blocked, lift off, next try
_FEEL_FIRST = {"pencil": False, "coin": True, "clip": False}
_SLIDE_TOL_M = 0.001  # felt: slid along the slot to within this of its middle, the coin goes on in


class TipKinematics:
    """Fingertip frames of a `MujocoWorld`'s hand at any joints, from MuJoCo's own kinematics (a scratch MjData)."""

    def __init__(self, world: MujocoWorld):
        self.model, self.hand = world.model, world.hand
        self.data = mujoco.MjData(world.model)
        # The scratch data's arrays once (each MjData attribute read makes a new view), indexed by slices where the
        # joints and the tip sites are runs: the expert calls this 3 times a command, 9 poses each.
        d = self.data
        self._qpos, self._site_xpos, self._site_xmat = d.qpos, d.site_xpos, d.site_xmat
        self._q_at = _as_slice(self.hand.qpos_adr)
        self._sites = _as_slice(self.hand.tip_site_ids)
        self._n_sites = len(self.hand.tip_site_ids)

    def __call__(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tip_pos (B, tips, 3), tip_rot (B, tips, 3, 3)) at joints q (B, n)."""
        m, d, q_at, sites = self.model, self.data, self._q_at, self._sites
        qpos, xpos, xmat = self._qpos, self._site_xpos, self._site_xmat
        n, k = len(q), self._n_sites
        pos = np.empty((n, k, 3))
        rot = np.empty((n, k, 9))
        for b in range(n):
            qpos[q_at] = q[b]
            mujoco.mj_kinematics(m, d)
            pos[b] = xpos[sites]
            rot[b] = xmat[sites]
        return pos, rot.reshape(n, k, 3, 3)


def _as_slice(idx: np.ndarray) -> slice | np.ndarray:
    """A run of consecutive indices as a slice (a view to read or write), anything else as it is."""
    idx = np.asarray(idx)
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        return slice(int(idx[0]), int(idx[0]) + idx.size)
    return idx


def pinch_frames(
    world: MujocoWorld, q: np.ndarray, fk: TipKinematics | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(m (B, 3), R (B, 3, 3), separation (B,)) of the index-thumb pinch at joints q (B, n).

    m is mid-gap between the pads, R's columns are u (thumb -> index), w (the index link axis square to u)
    and v = u x w; separation is the gap between the tip surfaces.
    """
    kin, i, j = world.kin, world.i_idx, world.i_thb
    if fk is None:
        st = kin.fk(q)
        tip_pos, tip_rot = st.tip_pos, st.tip_rot
    else:
        tip_pos, tip_rot = fk(q)
    cI, cT = tip_pos[:, i], tip_pos[:, j]
    d = np.linalg.norm(cI - cT, axis=-1)
    u = (cI - cT) / np.maximum(d, 1e-12)[:, None]
    rI, rT = kin.tip_radius[i], kin.tip_radius[j]
    m = cT + (rT + 0.5 * (d - rI - rT))[:, None] * u
    z = tip_rot[:, i, :, 2]
    w = z - np.einsum("bi,bi->b", z, u)[:, None] * u
    w /= np.maximum(np.linalg.norm(w, axis=-1, keepdims=True), 1e-12)
    return m, np.stack([u, w, np.cross(u, w)], axis=-1), d - rI - rT


def insertion_axes(task: str, fixture_rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(e, n): the fixture's insertion axis and the normal the object's face must be square to."""
    if task == "clip":  # the sheet has the clip's axes: x along the insertion, z through the sheet
        return fixture_rot[:, 0], fixture_rot[:, 2]
    return fixture_rot[:, 2], fixture_rot[:, 1]  # pencil bore and coin slot: z in, y the grip normal


class Expert:
    """Acts on one object-task `MujocoWorld`'s state: align on the fixture's axis, insert, hold."""

    def __init__(self, world: MujocoWorld):
        if world.spec is None:
            raise ValueError("the expert demonstrates object tasks; self-touch has the operator")
        self.world = world
        self.spec = world.spec
        p, op = world.preset, world.object_params
        self.preset = p
        self.q_cmd = world.q_cmd.copy()  # the expert's clean command (the grip at reset)
        self.sep_star = self.spec.thickness - world.grip_squeeze_m  # this trial's grasp
        # Orientation rows: the leading axis (the lead) or the face normal (coin, clip). A lead is round (its roll
        # is free); a coin is a disc (a turn in its own plane changes nothing: its rim's foremost point is steered);
        # the clip's turn in the sheet's plane is left to the grasp (the predicate takes any place on the edge).
        self.flat = _GRASP_MODEL[self.spec.task]
        self.use_axis = not self.flat
        self.use_face = self.flat
        self.rows = [0, 1, 2, *([3, 4, 5] if self.use_axis else []), *([6, 7, 8] if self.use_face else []), 9]
        if self.spec.task == "pencil":
            self.depth_goal = op.insert_depth_m + _DEPTH_MARGIN_M
        elif self.spec.task == "coin":
            self.depth_goal = (op.coin_inside_frac + _SHARE_MARGIN) * 2 * self.spec.dims["radius"]
        else:
            self.depth_goal = (op.clip_on_frac + _SHARE_MARGIN) * self.spec.dims["length"]
        self.start_depth = -0.7 * op.approach_gap_m
        self.goal = self.start_depth  # the wanted depth of the leading point past the entrance (m)
        self.hold_depth: float | None = None
        self.retries = 0
        self.stuck_s = 0.0
        # Feel-first (the coin): hold the coin where it is along the slot until it touches the fixture.
        self.feel_first = _FEEL_FIRST[self.spec.task]
        self.felt = not self.feel_first
        self.try_k = 0  # the feel-first search's try across the slot (`search_offset`)
        self.rim_s = 0.0  # how long the rim has been at the plate without dipping in
        self.across_hold: float | None = None  # where across the slot the coin dipped in (held there)
        self.hold_along: float | None = None
        self._end_geoms = np.array(
            [mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in ("slot_end_pos", "slot_end_neg")]
            if self.feel_first
            else [],
            dtype=int,
        )
        # Alignment the expert waits for before entering: the lateral error across the tight direction and
        # the tilt, both well inside the fixture's clearance.
        if self.spec.task == "pencil":
            clearance = (self.spec.dims["opening"] - self.spec.thickness) / 2
            self.tilt_tol = np.deg2rad(4.0)
        elif self.spec.task == "coin":
            clearance = (self.spec.dims["slot"][1] - self.spec.thickness) / 2
            self.tilt_tol = np.deg2rad(3.0)  # a coin tilted 3 deg still passes the 2 mm slot in its 2 mm plate
        else:
            clearance = op.clip_gap_m / 2 - op.sheet_thickness_m / 2
            self.tilt_tol = np.deg2rad(3.0)
        self.lateral_tol = 0.6 * clearance
        # A tight fixture (the coin's 0.25 mm) is entered at a third of the speed.
        self.entry_slowdown = 3.0 if clearance < 0.0005 else 1.0
        self.fk = TipKinematics(world)
        # Where the pads sit on the object at reset, along its leading direction (object frame; the roll hold's goal).
        gp0 = world.grip_points()[[world.i_idx, world.i_thb], 0]
        self.roll0 = float(np.mean(gp0[np.isfinite(gp0)])) if np.isfinite(gp0).any() else np.inf
        if self.spec.task == "coin":
            # A contact this far behind the coin's centre keeps the pads off the rails until the coin is in: the
            # coin's centre is then (2 frac - 1) r past the entrance, and a tip of radius R clears the rail's outer
            # edge (h beyond the coin's face) from sqrt(R^2 - (R - h)^2) ahead of its contact on. A coin gripped
            # further back (the big ones) is held only once it has rolled ahead of that.
            r, R = self.spec.dims["radius"], float(world.kin.tip_radius[world.i_idx])
            h = self.spec.dims["slot"][1] / 2 + op.slot_rail_m - self.spec.thickness / 2
            clear = (2 * op.coin_inside_frac - 1) * r + np.sqrt(max(R * R - (R - h) ** 2, 0.0))
            self.roll0 = max(self.roll0, -clear)
        # The grip of a flat object is held as a force: the settled grip at reset, through the PD loop's stiffness
        # as the pads see it (the grip force per metre of commanded squeeze).
        f0 = world.grip_force()
        self.grip0 = float(0.5 * (f0[world.i_idx] + f0[world.i_thb]))
        self.grip_stiffness = max(self.grip0, p.hold_force_n) / world.grip_squeeze_m
        n = len(self.q_cmd)
        self._probe = np.vstack([np.zeros(n), _FD_STEP_RAD * np.eye(n)])

    def _touching(self, fixture_ids: np.ndarray, other: np.ndarray) -> bool:
        """Whether a contact now pairs one of the geoms `fixture_ids` with a geom where the mask `other` is set."""
        d = self.world.data
        if d.ncon == 0:
            return False
        geom = np.asarray(d.contact.geom[: d.ncon])
        return bool((np.isin(geom, fixture_ids).any(axis=1) & other[geom].any(axis=1)).any())

    def pads_on_fixture(self) -> bool:
        """Whether a fingertip touches the fixture (the pads reach the slot's rails as the coin goes in)."""
        h = self.world.hand
        return self._touching(h.fixture_geom_ids, h.geom_tip >= 0)

    def coin_on_fixture(self) -> bool:
        """Whether the coin touches the fixture anywhere (the feel-first expert's cue to align across the slot)."""
        h = self.world.hand
        return self._touching(h.fixture_geom_ids, h.is_object_geom)

    def coin_on_slot_end(self) -> bool:
        """Whether the coin's rim touches one of the slot's ends (the feel-first expert's cue to slide)."""
        return self._touching(self._end_geoms, self.world.hand.is_object_geom)

    def lift_off(self, depth: float) -> None:
        """Back off to `_BACKOFF_M` before the entrance (or before where the object is) to try again."""
        self.goal = min(depth, 0.0) - _BACKOFF_M
        self.retries += 1

    def advance_goal(self, t: float, depth: float, lateral: float, tilt: float) -> float:
        """Move the wanted depth on: hold while aligning, slow near the entrance, back off when blocked."""
        p = self.preset
        dt = 1.0 / p.command_hz
        if self.goal - depth > _BLOCKED_M and -_ENTRY_ZONE_M / 2 < depth < _GUIDED_DEPTH_M:
            self.lift_off(depth)  # stuck on the rim: back off, realign, try again
        aligned = lateral <= self.lateral_tol and tilt <= self.tilt_tol
        at_rim = self.flat and -_ENTRY_ZONE_M / 4 < depth < _GUIDED_DEPTH_M
        self.stuck_s = self.stuck_s + dt if at_rim and not aligned else 0.0
        if self.stuck_s > _STUCK_S:
            # At the entrance, out of line, for a while: the rim has caught. Lift off, realign, try again.
            self.lift_off(depth)
            self.stuck_s = 0.0
        if t >= p.expert_align_s and (aligned or depth > _GUIDED_DEPTH_M):
            speed = p.expert_speed_m_s / (self.entry_slowdown if abs(depth) < _ENTRY_ZONE_M else 1.0)
            if self.flat and depth > _GUIDED_DEPTH_M and self.pads_on_fixture():
                # The pads ride on the fixture: go on slowly, never far ahead of the object.
                speed = min(speed, p.expert_speed_m_s / 3.0)
                self.goal = min(self.goal, depth + _TIGHT_LEAD_M)
            self.goal = min(self.goal + speed * dt, self.depth_goal)
        if self.entry_slowdown > 1.0 and -_ENTRY_ZONE_M / 2 < depth < _GUIDED_DEPTH_M:
            # A tight fixture is never pressed hard before the object is in: the wanted depth stays close to
            # where the object is, so a rim contact does not pry it out of the grip while it realigns.
            self.goal = min(self.goal, depth + _TIGHT_LEAD_M)
        return self.goal

    def _task(self, q: np.ndarray, lead_local: np.ndarray, axes_local: np.ndarray) -> np.ndarray:
        """(B, 10): leading point, scaled leading axis, scaled face normal and tip separation for joints q."""
        m, R, sep = pinch_frames(self.world, q, self.fk)
        lead = m + np.einsum("bij,j->bi", R, lead_local)
        ax = np.einsum("bij,kj->bki", R, axes_local).reshape(len(q), -1) * self.preset.expert_orient_scale_m
        return np.hstack([lead, ax, sep[:, None]])

    def _separation(self, q: np.ndarray) -> np.ndarray:
        """(B,) the gap between the index and thumb tip surfaces at joints q (B, n): the grip's row of `_task`."""
        pos, _ = self.fk(q)
        i, j = self.world.i_idx, self.world.i_thb
        r = self.world.kin.tip_radius
        return np.linalg.norm(pos[:, i] - pos[:, j], axis=-1) - r[i] - r[j]

    def _grasp_jacobian(self, q: np.ndarray, lead: np.ndarray, a: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(13, n): the object's motion per joint motion with the object stuck to the pads' material points.

        Rows: leading point (3), scaled leading axis (3), scaled face normal (3), the squeeze of the pads' material
        points toward each other (1: the grip held as a force; the caller puts the commanded separation there
        where the grip is a separation target), the scaled turn of the tips' centre line against the face
        normal (3, held at zero: the tips turn with the object, they do not shear it), and the roll (1): how the
        tips' mid-point moves along the leading axis a relative to the object, which moves the contacts of the
        round tips along the object's faces as the tips turn (the material points stay stuck).
        """
        i, j = self.world.i_idx, self.world.i_thb
        pos, rot = self.fk(q[None] + self._probe)
        cI, cT = pos[:, i], pos[:, j]
        RI, RT = rot[:, i], rot[:, j]
        rI, rT = self.world.kin.tip_radius[i], self.world.kin.tip_radius[j]
        n = u * np.sign(u @ (cI[0] - cT[0]) or 1.0)
        PI0, PT0 = cI[0] - rI * n, cT[0] + rT * n
        locI, locT = RI[0].T @ (PI0 - cI[0]), RT[0].T @ (PT0 - cT[0])
        PI = cI + RI @ locI
        PT = cT + RT @ locT
        d0 = PI0 - PT0
        dd = (PI[1:] - PT[1:]) - d0
        w_perp = np.cross(d0, dd) / float(d0 @ d0)

        def spin(Rk: np.ndarray) -> np.ndarray:
            A = Rk[1:] @ Rk[0].T
            return 0.5 * np.stack([A[:, 2, 1] - A[:, 1, 2], A[:, 0, 2] - A[:, 2, 0], A[:, 1, 0] - A[:, 0, 1]], axis=-1)

        w_par = 0.5 * ((spin(RI) + spin(RT)) @ n)[:, None] * n
        om = w_perp - (w_perp @ n)[:, None] * n + w_par
        M0 = 0.5 * (PI0 + PT0)
        dM = 0.5 * ((PI[1:] + PT[1:]) - (PI0 + PT0))
        dlead = dM + np.cross(om, lead - M0)
        s = self.preset.expert_orient_scale_m
        da = s * np.cross(om, a)
        du = s * np.cross(om, u)
        line = (cI - cT) / np.linalg.norm(cI - cT, axis=-1, keepdims=True)
        dline = s * (line[1:] - line[0]) - s * np.cross(om, line[0])
        squeeze = -(dd @ n)[:, None]  # the pads' material points pressed toward each other (grip)
        mid = 0.5 * (cI + cT)
        droll = ((mid[1:] - mid[0]) - dM - np.cross(om, mid[0] - M0)) @ a
        cols = np.hstack([dlead, da, du, squeeze, dline, droll[:, None]])
        return (cols / _FD_STEP_RAD).T

    def command(self) -> np.ndarray:
        """The expert's next follower target (n,) from the world's state now (call at the command rate)."""
        w, p = self.world, self.preset
        st = w.object_state()
        a, u, _ = object_axes(self.spec, st.object_rot)
        e, n_face = insertion_axes(self.spec.task, st.fixture_rot)
        # The steered point: the leading point; for the coin (a disc: its turn in its own plane changes
        # nothing) the point of its rim foremost along the insertion axis, whatever the turn.
        if self.spec.task == "coin":
            in_face = e - (e @ u) * u
            lead = st.object_pos + self.spec.dims["radius"] * in_face / max(float(np.linalg.norm(in_face)), 1e-9)
        else:
            lead = leading_point(self.spec, st.object_pos, st.object_rot)
        # The object's pose in the pinch frame of the measured joints: it moves with the pads while it sticks.
        m, R, _ = pinch_frames(w, w.q[None], self.fk)
        lead_local = R[0].T @ (lead - m[0])
        axes_local = np.stack([R[0].T @ a, R[0].T @ u])
        # The depth past the entrance (the aim across the slot below moves the fixture square to e: same depth).
        depth = float(e @ (lead - st.fixture_pos))
        fixture = st.fixture_pos
        if self.feel_first:
            # Across the slot the expert never reads where the plate is: it aims where the plate was put, and
            # after the coin's first touch tries further out each time the rim is blocked, until it dips in.
            dipped = depth > _DIP_M
            if dipped and self.across_hold is None:
                self.across_hold = float(n_face @ lead)
            blocked = not dipped and self.coin_on_fixture()
            self.rim_s = self.rim_s + 1.0 / p.command_hz if blocked else 0.0
            if self.rim_s > _RIM_BLOCK_S:
                # Blocked on the plate: lift off; the next try goes in a step further out.
                self.lift_off(depth)
                self.try_k += 1
                self.rim_s = 0.0
                self.across_hold = None
            nominal = float(n_face @ w.fixture_nominal_pos)
            aim = self.across_hold if self.across_hold is not None else nominal + search_offset(self.try_k)
            fixture = fixture + (aim - float(n_face @ fixture)) * n_face
        rel = lead - fixture
        if self.spec.task == "pencil":
            lateral = float(np.linalg.norm(rel - (e @ rel) * e))
            tilt = float(np.arccos(np.clip(a @ e, -1.0, 1.0)))
        else:
            lateral = abs(float(n_face @ rel))
            tilt = float(np.arccos(np.clip(abs(n_face @ u), -1.0, 1.0)))
        slide = 0.0
        if self.feel_first:
            s_dir = st.fixture_rot[:, 0]  # along the slot's length
            if self.hold_along is None:
                self.hold_along = float(s_dir @ lead)
            self.felt = self.felt or self.coin_on_slot_end()
            slide = float(s_dir @ (st.fixture_pos - lead))
        goal = self.advance_goal(w.t, depth, lateral, tilt)
        if self.feel_first and self.felt and abs(slide) > _SLIDE_TOL_M:
            # Felt, not yet slid to the slot's middle: no deeper (the rim would only press on the slot's end).
            self.goal = goal = min(goal, depth)
        if w.success or self.hold_depth is not None:
            # Done: hold where the object is (never push a seated object further).
            self.hold_depth = min(goal, depth) if self.hold_depth is None else self.hold_depth
            goal = self.hold_depth
        lead_star = fixture + goal * e
        if not self.felt and self.hold_along is not None:
            # Not felt yet: along the slot the coin stays where it was at the start.
            lead_star = lead_star + (self.hold_along - s_dir @ lead_star) * s_dir
        s = p.expert_orient_scale_m
        u_star = n_face * np.sign(n_face @ u or 1.0)
        if self.flat:
            J = self._grasp_jacobian(w.q, lead, a, u)
            sep_c = self._separation(self.q_cmd[None] + self._probe)
        else:
            # The object's motion per joint motion (the object taken as stuck in the pinch frame) about the measured
            # joints; the grip's separation about the command (what the PD loop squeezes toward).
            sep_c = self._separation(self.q_cmd[None] + self._probe)
            X = self._task(w.q[None] + self._probe, lead_local, axes_local)
            J = ((X[1:] - X[0]) / _FD_STEP_RAD).T  # (10, n)
            J[-1] = (sep_c[1:] - sep_c[0]) / _FD_STEP_RAD
        err = np.hstack([lead_star - lead, s * (e - a), s * (u_star - u), self.sep_star - sep_c[0]])
        if self.spec.task == "clip":
            # Along the sheet's edge the clip goes on where it is (as a person clips a sheet): it is steered along
            # the edge only to keep the whole clip on the sheet. Sliding it there turns it in the grip.
            s_edge = st.fixture_rot[:, 1]
            along = float(s_edge @ rel)
            reach = 0.5 * (self.world.object_params.sheet_size_m - self.spec.dims["width"])
            err[:3] += (np.clip(along, -reach, reach) - along - s_edge @ err[:3]) * s_edge
        # The error across the axis and the orientation error are acted on up to _MAX_ERR_M: a far move goes as a
        # steady slide, and a disturbance near the entrance is taken out without a jerk that turns the object.
        along = (e @ err[:3]) * e
        across = err[:3] - along
        nrm = float(np.linalg.norm(across))
        if nrm > _MAX_ERR_M:
            across *= _MAX_ERR_M / nrm
        err[:3] = across + along
        nrm = float(np.linalg.norm(err[3:9]))
        if nrm > _MAX_ERR_M:
            err[3:9] *= _MAX_ERR_M / nrm
        if depth > _GUIDED_DEPTH_M:
            # In the fixture: it guides the object. Push along the axis only; correcting the pose against the
            # fixture's walls would pry the object out of the grasp. Along the slot's length nothing guides the
            # coin: there it slides on toward the middle once felt.
            keep = (e @ err[:3]) * e
            if self.feel_first and self.felt:
                keep = keep + (s_dir @ err[:3]) * s_dir
            err[:3] = keep
            err[3:9] = 0.0
        if self.flat:
            # The roll: the pads' contacts (object frame) steered back once they have rolled ahead of where they sat
            # at reset; behind it (toward the trailing rim) they roll freely (the row is left out).
            gp = w.grip_points()[[w.i_idx, w.i_thb], 0]
            roll = float(np.nanmean(gp)) if np.isfinite(gp).any() else self.roll0
            hold_roll = _HOLD_ROLL[self.spec.task] and roll > self.roll0
            err = np.hstack([err, np.zeros(3), np.clip(self.roll0 - roll, -_MAX_ERR_M, _MAX_ERR_M)])
            rows = [*self.rows, 10, 11, 12, *([13] if hold_roll else [])]
            if _GRIP_AS_FORCE[self.spec.task]:
                f = w.grip_force()
                err[9] = (self.grip0 - 0.5 * (f[w.i_idx] + f[w.i_thb])) / self.grip_stiffness
            else:
                J[9] = (sep_c[1:] - sep_c[0]) / _FD_STEP_RAD
        else:
            rows = self.rows
        err, J = err[rows], J[rows]
        step = J.T @ np.linalg.solve(J @ J.T + p.expert_damping * np.eye(len(err)), err)
        step *= p.expert_gain * (_FLAT_GAIN_SCALE if self.flat else 1.0)
        norm = float(np.linalg.norm(step))
        if norm > _MAX_STEP_RAD:
            step *= _MAX_STEP_RAD / norm
        self.q_cmd = w.profile.clip_to_limits(self.q_cmd + step)
        return self.q_cmd.copy()


def search_offset(k: int) -> float:
    """Where across the slot the feel-first coin's k-th try goes in (m from where the plate was put).

    0, +d, -d, +2d, -2d, ... (d `_SEARCH_STEP_M`) out to `_SEARCH_MAX_M`, then again from 0."""
    n = int(_SEARCH_MAX_M / _SEARCH_STEP_M + 1e-9)
    k = k % (2 * n + 1)
    return 0.0 if k == 0 else (1 if k % 2 else -1) * _SEARCH_STEP_M * ((k + 1) // 2)


class DartNoise:
    """DART's disturbance: a per-joint Ornstein-Uhlenbeck process (stationary sigma, time constant tau)."""

    def __init__(self, rng: np.random.Generator, n_joints: int, sigma_rad: float, tau_s: float, dt_s: float):
        self.rng, self.sigma = rng, float(sigma_rad)
        self.a = float(np.exp(-dt_s / max(tau_s, 1e-9)))
        self.x = rng.normal(0.0, self.sigma, n_joints) if self.sigma > 0 else np.zeros(n_joints)

    def sample(self) -> np.ndarray:
        """The next disturbance (n_joints,) rad, one call per command tick."""
        if self.sigma > 0:
            self.x = self.a * self.x + np.sqrt(1.0 - self.a**2) * self.rng.normal(0.0, self.sigma, self.x.shape)
        return self.x.copy()
