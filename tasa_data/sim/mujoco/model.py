"""The left Allegro hand as an MJCF model, written from the hand profile and the public kinematics tables.

Bodies, joints and tip positions come from `tasa_data.sim.kinematics.LEFT_HAND_CHAINS` (so a tip site sits
exactly where `HandKinematics.fk` puts the tip centre, thumb_0 about -x included) and names, order, limits
and torque caps from the `HandProfile`. Collision shapes are primitives only: a palm box, a capsule per
link and a 12 mm capsule per fingertip (axis along the distal link, ending at the tip centre).

Actuation (`mode`): "position" gives position servos (kp, kv from the preset's PD gain and damping, force
limited by the profile's torque caps), as a batch generator needs; "torque" gives motor actuators whose
controls are joint torques (clipped to the caps), as the simulated rig needs when the driver's PD loop
runs host-side and its torques arrive over the fake CAN bus.

Contact: the fingertips' silicone is a linear spring per pad (`pad_stiffness_n_per_m`). MuJoCo's soft
constraints are mass-normalised (their static compliance scales with the bodies' inverse weight), so each
fingertip contact is an explicit `<pair>` whose solref is set after compiling from the pair's inverse
weight, giving the same compression per newton whatever the finger or the object. Elliptic friction cones
with a high impratio and a few noslip iterations make a held pinch stick until the load exceeds mu Fn.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import mujoco
import numpy as np

from tasa_data.hand import ALLEGRO_FINGERS, DEFAULT_PROFILE, JOINTS_PER_FINGER, HandProfile
from tasa_data.sim.kinematics import LEFT_HAND_CHAINS, PALM_CENTER, PALM_HALF_EXTENTS, FingerChain
from tasa_data.sim.presets import DEFAULT_PRESET, SimPreset

Mode = Literal["position", "torque"]
MODES: tuple[str, ...] = ("position", "torque")

# Collision bits. Tips collide only through explicit pairs; objects collide with every static shape
# (palm, links, fixtures) by contype/conaffinity; static shapes never collide with each other.
COLLIDE_STATIC = 1
COLLIDE_OBJECT = 2
# solimp's (width, midpoint, power): with dmin = dmax they do not matter; MuJoCo's defaults.
_SOLIMP_SHAPE = "0.001 0.5 2"
PALM_EXCLUDED_LINKS = 2  # with link collisions on: the base and proximal links never touch the palm
_SITE_SIZE_M = 0.002  # drawing size of the tip sites (no physics)
_LINK_RGBA = "0.2 0.2 0.2 1"
_TIP_RGBA = "0.9 0.9 0.9 1"


@dataclass(frozen=True)
class MujocoParams:
    """Every constant of the MuJoCo rig that the hand profile and the sim preset do not already fix.

    Physical values follow the public MuJoCo Menagerie Allegro model where it has them (link density,
    link collision widths) and otherwise are stated estimates. The Menagerie's joint damping (0.1) stands
    in for its servo's missing kv; here the servo's kv is the preset's PD damping and the joints keep only
    a small passive loss. SI units.
    """

    # ----- stepping -----
    timestep_s: float = 0.001  # physics step; a world step (preset.dt_s) is a whole number of these
    integrator: str = "implicitfast"  # implicit in velocity: actuator kv and joint damping stay stable
    solver_iterations: int = 50
    # ----- finger links -----
    link_radius_m: float = 0.0098  # capsule radius of each link (Menagerie collision box half-thickness)
    link_density_kg_m3: float = 800.0  # Menagerie's geom density for the Allegro links
    tip_density_kg_m3: float = 1100.0  # silicone-covered fingertip
    armature_kgm2: float = 1.0e-4  # reflected rotor inertia per joint (small DC motor through the gearhead)
    joint_damping_nms_per_rad: float = 0.01  # passive viscous loss of a geared joint (both modes)
    joint_frictionloss_nm: float = 0.0  # dry joint friction; 0 keeps q_cmd - q an exact load measure
    # The hand's joint stops are hard: MuJoCo's default limit (solref 0.02) let a joint at its torque cap sink
    # 0.066 rad past its range; this keeps it under 0.01 rad (timeconst >= 2 physics steps of 2.5 ms).
    joint_limit_solref: tuple[float, float] = (0.005, 1.0)
    joint_limit_solimp: tuple[float, float, float] = (0.99, 0.999, 0.001)
    # ----- fingertip contact (silicone pads) -----
    pad_stiffness_n_per_m: float = 1000.0  # one pad: 1 N compresses it 1 mm; tip-tip is two pads in series
    contact_impedance: float = 0.95  # solimp d (constant over depth): share of the push the constraint takes
    contact_damping_ratio: float = 1.0  # damping ratio of the contact's own spring-mass dynamics
    tip_friction: float = 0.8  # sliding friction of silicone on skin-like, plastic or metal surfaces
    tip_torsional_friction_m: float = 0.002  # torsional friction (about the normal): ~ contact patch radius
    tip_condim: int = 4  # normal, two sliding directions, torsion
    impratio: float = 100.0  # friction-to-normal impedance ratio (elliptic cones): high = stiff stick, little creep
    noslip_iterations: int = 10  # MuJoCo's post-solve against the soft friction's residual creep
    # Taxel patch centre per finger, (polar angle from the tip axis, azimuth from the pad +x toward +y) in
    # degrees of the distal frame: the mean contact direction of the operator's pinches in this model
    # (index-thumb for index and thumb, thumb pinches for middle and ring; tests/test_mujoco_contact.py).
    taxel_patch_centres_deg: tuple[tuple[str, float, float], ...] = (
        ("index", 40.0, -25.0),
        ("middle", 42.0, -39.0),
        ("ring", 45.0, -55.0),
        ("thumb", 26.0, 23.0),
    )
    # ----- other contacts -----
    hard_solref: tuple[float, float] = (0.004, 1.0)  # object vs palm, links, fixtures (timeconst >= 2 steps)
    hard_solimp: tuple[float, float, float] = (0.95, 0.99, 0.0005)
    object_friction: float = 0.3  # object against fixtures, palm and links (metal, plastic, paper)
    object_torsional_friction_m: float = 0.005  # MuJoCo's default torsional friction (only with condim >= 4)
    object_rolling_friction_m: float = 0.0001  # MuJoCo's default rolling friction (only with condim 6)
    # ----- scene -----
    gravity_hand_m_s2: tuple[float, float, float] = (0.0, 0.0, 9.81)  # in the hand frame: fingers point down
    inactive_fingers: Literal["omit", "fixed"] = "omit"  # "fixed": rigid at the profile's hold pose
    link_self_collision: bool = False  # link-link contact between fingers (the kinematic world has none)
    tip_palm_contact: bool | None = None  # None: follow the preset's palm_contact


DEFAULT_PARAMS = MujocoParams()


def patch_centre_deg(params: MujocoParams, finger: str) -> tuple[float, float]:
    """(polar, azimuth) in degrees of `finger`'s taxel patch centre (see MujocoParams)."""
    for name, polar, azimuth in params.taxel_patch_centres_deg:
        if name == finger:
            return polar, azimuth
    raise ValueError(f"MujocoParams.taxel_patch_centres_deg has no entry for finger {finger!r}")


@dataclass(frozen=True)
class SceneSpec:
    """Extra world content (objects, fixtures) as MJCF worldbody XML plus the names of its geoms.

    object_geoms: geoms of free bodies the fingertips may grasp (tip-object pairs, pad stiffness).
    fixture_geoms: geoms of static bodies (tip-fixture pairs; objects collide with them by contype).
    """

    worldbody_xml: str = ""
    object_geoms: tuple[str, ...] = ()
    fixture_geoms: tuple[str, ...] = ()
    object_bodies: tuple[str, ...] = field(default=())


def _fmt(v: np.ndarray | tuple[float, ...] | list[float]) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.asarray(v, dtype=np.float64).ravel())


def _rot_to_quat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).ravel())
    return q


def _axis_angle_quat(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, dtype=np.float64), float(angle))
    return q


def joint_body_name(finger: str, j: int) -> str:
    """Name of the body that carries joint j of `finger` (j = JOINTS_PER_FINGER - 1 is the distal link)."""
    return f"{finger}_link_{j}"


def tip_geom_name(finger: str) -> str:
    return f"{finger}_tip_geom"


def tip_site_name(finger: str) -> str:
    """Site at the tip centre with the distal frame's axes: the frame of kinematics.py's taxel layout."""
    return f"{finger}_tip"


def _finger_xml(
    finger: str,
    chain: FingerChain,
    limits: np.ndarray,
    fixed_q: np.ndarray | None,
    preset: SimPreset,
    params: MujocoParams,
) -> str:
    """Nested bodies of one finger; with fixed_q the joints are baked into the body orientations."""
    p = params
    offsets = [np.asarray(o, dtype=np.float64) for o in chain.joint_offsets]
    tip_offset = np.asarray(chain.tip_offset, dtype=np.float64)
    tip_axis_start = tip_offset - preset.capsule_length_m * np.array([0.0, 0.0, 1.0])
    n = len(offsets)
    lines: list[str] = []
    indent = "    "
    link_contype = COLLIDE_STATIC
    link_conaffinity = COLLIDE_STATIC if p.link_self_collision else 0
    for j in range(n):
        pos = np.asarray(chain.base_pos) if j == 0 else offsets[j]
        rot = chain.base_rot @ np.eye(3) if j == 0 else np.eye(3)
        quat = _rot_to_quat(rot)
        if fixed_q is not None:
            mujoco.mju_mulQuat(quat, quat.copy(), _axis_angle_quat(chain.joint_axes[j], fixed_q[j]))
        pad = indent * (j + 1)
        lines.append(f'{pad}<body name="{joint_body_name(finger, j)}" pos="{_fmt(pos)}" quat="{_fmt(quat)}">')
        if fixed_q is None:
            lo, hi = limits[j]
            lines.append(
                f'{pad}  <joint name="{finger}_{j}" type="hinge" axis="{_fmt(chain.joint_axes[j])}" '
                f'range="{lo:.9g} {hi:.9g}" limited="true" armature="{p.armature_kgm2:.9g}" '
                f'solreflimit="{_fmt(p.joint_limit_solref)}" solimplimit="{_fmt(p.joint_limit_solimp)}" '
                f'damping="{p.joint_damping_nms_per_rad:.9g}" frictionloss="{p.joint_frictionloss_nm:.9g}"/>'
            )
        # The link runs from this joint to the next one (the distal link: to where the tip capsule starts).
        end = offsets[j + 1] if j + 1 < n else tip_axis_start
        if np.linalg.norm(end) > 1e-9:
            lines.append(
                f'{pad}  <geom name="{finger}_link_{j}_geom" type="capsule" fromto="0 0 0 {_fmt(end)}" '
                f'size="{p.link_radius_m:.9g}" density="{p.link_density_kg_m3:.9g}" '
                f'contype="{link_contype}" conaffinity="{link_conaffinity}" rgba="{_LINK_RGBA}"/>'
            )
        else:
            lines.append(
                f'{pad}  <geom name="{finger}_link_{j}_geom" type="sphere" size="{p.link_radius_m:.9g}" '
                f'density="{p.link_density_kg_m3:.9g}" contype="{link_contype}" '
                f'conaffinity="{link_conaffinity}" rgba="{_LINK_RGBA}"/>'
            )
    pad = indent * (n + 1)
    lines.append(
        f'{pad}  <geom name="{tip_geom_name(finger)}" type="capsule" fromto="{_fmt(tip_axis_start)} '
        f'{_fmt(tip_offset)}" size="{chain.tip_radius:.9g}" density="{p.tip_density_kg_m3:.9g}" '
        f'contype="0" conaffinity="0" rgba="{_TIP_RGBA}"/>'
    )
    lines.append(f'{pad}  <site name="{tip_site_name(finger)}" pos="{_fmt(tip_offset)}" size="{_SITE_SIZE_M}"/>')
    for j in reversed(range(n)):
        lines.append(f"{indent * (j + 1)}</body>")
    return "\n".join(lines)


def _modelled_fingers(profile: HandProfile, params: MujocoParams) -> list[tuple[str, bool]]:
    """(finger, active) in bus order for every finger the model contains."""
    out = []
    for finger in ALLEGRO_FINGERS:
        active = finger in profile.active_fingers
        if active or params.inactive_fingers == "fixed":
            out.append((finger, active))
    return out


def build_mjcf(
    profile: HandProfile = DEFAULT_PROFILE,
    preset: SimPreset = DEFAULT_PRESET,
    params: MujocoParams = DEFAULT_PARAMS,
    mode: Mode = "position",
    scene: SceneSpec | None = None,
) -> str:
    """MJCF text of the left Allegro (profile's fingers) with optional scene content; see the module doc."""
    if profile.handedness != "left":
        raise ValueError(f"the MuJoCo rig models the left Allegro hand; profile handedness is {profile.handedness!r}")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    substeps = preset.dt_s / params.timestep_s
    if abs(substeps - round(substeps)) > 1e-6 or round(substeps) < 1:
        raise ValueError(f"preset dt_s {preset.dt_s} must be a whole number of timestep_s {params.timestep_s}")
    scene = scene or SceneSpec()
    p = params
    limits_all = profile.joint_limits_all
    hold = profile.hold_pose_all
    fingers = _modelled_fingers(profile, p)
    body_xml = []
    for finger, active in fingers:
        base = ALLEGRO_FINGERS.index(finger) * JOINTS_PER_FINGER
        cols = slice(base, base + JOINTS_PER_FINGER)
        body_xml.append(
            _finger_xml(finger, LEFT_HAND_CHAINS[finger], limits_all[cols], None if active else hold[cols], preset, p)
        )
    # Actuators in the profile's active-joint order.
    caps = profile.pwm_caps_all / preset.pwm_per_nm
    act_xml = []
    for i in profile.active_joint_indices:
        name = profile.all_joint_names[i]
        lo, hi = limits_all[i]
        if mode == "position":
            act_xml.append(
                f'    <position name="{name}" joint="{name}" kp="{preset.kp_nm_per_rad:.9g}" '
                f'kv="{preset.damping_nms_per_rad:.9g}" ctrlrange="{lo:.9g} {hi:.9g}" ctrllimited="true" '
                f'forcerange="{-caps[i]:.9g} {caps[i]:.9g}" forcelimited="true"/>'
            )
        else:
            act_xml.append(
                f'    <motor name="{name}" joint="{name}" ctrlrange="{-caps[i]:.9g} {caps[i]:.9g}" ctrllimited="true"/>'
            )
    # Explicit fingertip pairs (solref set after compiling, see tune_pad_contacts).
    tips = [tip_geom_name(f) for f, active in fingers if active]
    others = [tip_geom_name(f) for f, active in fingers if not active]
    pair_xml = []

    def pair(g1: str, g2: str, kind: str) -> None:
        pair_xml.append(
            f'    <pair name="{kind}:{g1}:{g2}" geom1="{g1}" geom2="{g2}" condim="{p.tip_condim}" '
            f'friction="{p.tip_friction:.9g} {p.tip_friction:.9g} {p.tip_torsional_friction_m:.9g} 0 0" '
            f'solimp="{p.contact_impedance:.9g} {p.contact_impedance:.9g} {_SOLIMP_SHAPE}"/>'
        )

    all_tips = tips + others
    for a in range(len(all_tips)):
        for b in range(a + 1, len(all_tips)):
            if all_tips[a] in tips or all_tips[b] in tips:
                pair(all_tips[a], all_tips[b], "self")
    if p.link_self_collision:
        # As in the public model: no contact between the palm and a finger's base links (they overlap at
        # the knuckle), nor between the links of one finger.
        for finger, _active in fingers:
            links = [joint_body_name(finger, j) for j in range(JOINTS_PER_FINGER)]
            for j in range(PALM_EXCLUDED_LINKS):
                pair_xml.append(f'    <exclude body1="palm" body2="{links[j]}"/>')
            for a in range(len(links)):
                for b in range(a + 2, len(links)):  # adjacent links are parent and child: excluded anyway
                    pair_xml.append(f'    <exclude body1="{links[a]}" body2="{links[b]}"/>')
    palm_contact = preset.palm_contact if p.tip_palm_contact is None else p.tip_palm_contact
    for t in tips:
        if palm_contact:
            pair("palm_geom", t, "palm")
        for g in scene.object_geoms:
            pair(t, g, "object")
        for g in scene.fixture_geoms:
            pair(t, g, "fixture")
    solref = _fmt(p.hard_solref)
    solimp = _fmt(p.hard_solimp)
    obj_friction = _fmt((p.object_friction, p.object_torsional_friction_m, p.object_rolling_friction_m))
    return f"""<mujoco model="allegro_left_{"_".join(profile.active_fingers)}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{p.timestep_s:.9g}" integrator="{p.integrator}" cone="elliptic" impratio="{p.impratio:.9g}"
          iterations="{p.solver_iterations}" noslip_iterations="{p.noslip_iterations}"
          gravity="{_fmt(p.gravity_hand_m_s2)}"/>
  <default>
    <geom solref="{solref}" solimp="{solimp}" friction="{obj_friction}"/>
  </default>
  <worldbody>
    <body name="palm">
      <geom name="palm_geom" type="box" pos="{_fmt(PALM_CENTER)}" size="{_fmt(PALM_HALF_EXTENTS)}"
            contype="{COLLIDE_STATIC}" conaffinity="0" rgba="{_LINK_RGBA}"/>
{chr(10).join(body_xml)}
    </body>
{scene.worldbody_xml}
  </worldbody>
  <contact>
{chr(10).join(pair_xml)}
  </contact>
  <actuator>
{chr(10).join(act_xml)}
  </actuator>
</mujoco>
"""


def pad_stiffness(kind: str, params: MujocoParams) -> float:
    """Contact stiffness (N/m) of a fingertip pair: two pads in series for tip-tip, one pad otherwise."""
    return params.pad_stiffness_n_per_m / (2.0 if kind == "self" else 1.0)


def tune_pad_contacts(model: mujoco.MjModel, params: MujocoParams) -> None:
    """Set each fingertip pair's solref so its static compression is force / stiffness, any masses.

    MuJoCo's constraint regulariser scales with A0, the pair's inverse weight at qpos0 (body_invweight0
    of both bodies), so with a direct stiffness k (solref = (-k, -b)) and a constant impedance d the
    penetration at rest is r = (1 - d) A0 f / k (checked in tests/test_mujoco_contact.py): the stiffness
    K (N/m) needs k = K (1 - d) A0. Its damping is b = 2 zeta sqrt(k) (zeta: contact_damping_ratio),
    critical for the constraint's own reference dynamics r'' = -(k r + b r').
    """
    d = params.contact_impedance
    for i in range(model.npair):
        kind = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_PAIR, i).split(":", 1)[0]
        bodies = [model.body_weldid[model.geom_bodyid[g]] for g in (model.pair_geom1[i], model.pair_geom2[i])]
        a0 = float(sum(model.body_invweight0[b, 0] for b in bodies))
        k = pad_stiffness(kind, params) * (1.0 - d) * a0
        b = 2.0 * params.contact_damping_ratio * np.sqrt(k)
        model.pair_solref[i] = (-k, -b)


class HandModel:
    """A compiled MuJoCo hand (plus scene) and the index maps other modules need, in profile order."""

    def __init__(
        self,
        profile: HandProfile = DEFAULT_PROFILE,
        preset: SimPreset = DEFAULT_PRESET,
        params: MujocoParams = DEFAULT_PARAMS,
        mode: Mode = "position",
        scene: SceneSpec | None = None,
    ):
        self.profile, self.preset, self.params, self.mode = profile, preset, params, mode
        self.scene = scene or SceneSpec()
        self.xml = build_mjcf(profile, preset, params, mode, self.scene)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        tune_pad_contacts(self.model, params)
        m = self.model
        self.substeps = round(preset.dt_s / params.timestep_s)
        names = profile.joint_names
        self.joint_ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names])
        self.qpos_adr = m.jnt_qposadr[self.joint_ids].copy()
        self.dof_adr = m.jnt_dofadr[self.joint_ids].copy()
        self.actuator_ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in names])
        fingers = profile.active_fingers
        self.tip_geom_ids = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, tip_geom_name(f)) for f in fingers]
        )
        self.tip_site_ids = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, tip_site_name(f)) for f in fingers]
        )
        # geom id -> active tip index (-1: not a tip of an active finger)
        self.geom_tip = np.full(m.ngeom, -1, dtype=np.int64)
        self.geom_tip[self.tip_geom_ids] = np.arange(len(fingers))
        self.object_geom_ids = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in self.scene.object_geoms], dtype=np.int64
        )
        self.fixture_geom_ids = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in self.scene.fixture_geoms], dtype=np.int64
        )
        self.is_object_geom = np.zeros(m.ngeom, dtype=bool)  # geoms of free objects
        self.is_object_geom[self.object_geom_ids] = True
        self.geom_is_scene = np.zeros(m.ngeom, dtype=bool)  # geoms of objects and fixtures (not the hand)
        self.geom_is_scene[self.object_geom_ids] = True
        self.geom_is_scene[self.fixture_geom_ids] = True
        caps = profile.pwm_caps_all[list(profile.active_joint_indices)] / preset.pwm_per_nm
        self.torque_cap = caps  # (n_joints,) N m

    def make_data(self) -> mujoco.MjData:
        return mujoco.MjData(self.model)
