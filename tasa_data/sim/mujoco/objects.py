"""Task objects as free MuJoCo bodies held by friction, their fixtures, placement per condition, success.

- pencil: a lead (capsule of the condition's diameter) and a pencil whose bore (the catalogue's 3.0 mm
  opening) is a ring of boxes around the bore axis;
- coin: a cylinder of the coin's diameter and thickness (catalogue sizes) and a 32 x 2 mm slot between two
  narrow rails, at left / middle / right;
- clip: a rigid U of two wire plates (the catalogue's clip length) and a paper sheet whose edge it slides on.

Placement is physical. At the grasp pose (the operator's most central index-thumb pinch, opened to the
object's thickness) the pinch frame is: m, the middle of the gap between the pads; u, from the thumb tip
toward the index tip (the thumb pad's normal at the contact); w, the index's link axis made square to u;
v = u x w. The object lies against the thumb pad in the pad plane (square to u) with its leading direction
a = cos(angle + angle_centre) w + sin(angle + angle_centre) v, the pencil's condition angle being that
in-grasp angle. The world then closes the grip and lets it settle (nothing holds the object but the
pads' friction, so it can slip, rotate and drop) and puts the fixture's entrance ahead of the settled
object's leading point, on its axis (`fixture_pose`).

Success predicates read the world's state (`ObjectState`): the lead's end is inside the bore to depth while
held; 60 % of the coin's diameter is through the slot, inside its outline; the clip covers 30 % of its
length of the sheet with the sheet between its plates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from tasa_data.datasets.tasks import get_task
from tasa_data.hand import HandProfile
from tasa_data.sim.kinematics import HandKinematics
from tasa_data.sim.mujoco.model import COLLIDE_OBJECT, COLLIDE_STATIC, SceneSpec
from tasa_data.sim.operator import pinch_library, project_to_separation
from tasa_data.sim.presets import SimPreset
from tasa_data.sim.streams import episode_rng

MM = 1e-3
OBJECT_TASKS: tuple[str, ...] = ("pencil", "coin", "clip")
OBJECT_BODY = "object"
FIXTURE_BODY = "fixture"
_FIXTURE_RGBA = "0.6 0.5 0.3 1"


@dataclass(frozen=True)
class ObjectParams:
    """Object and fixture geometry beyond the task catalogue's sizes, placement and success thresholds (SI)."""

    min_object_mass_kg: float = 0.002  # lighter bodies creep in MuJoCo's soft grip; a lead is raised to this
    approach_gap_m: float = 0.006  # fixture entrance ahead of the object's leading point at the grasp pose
    angle_centre_deg: float = 8.0  # the 0 deg in-grasp axis is turned this much from w (centres +-20 in reach)
    grip_pre_squeeze_m: float = 0.0003  # the pads start this far into the object (no free fall before grip)
    settle_s: float = 0.4  # the grip closes and settles for this long at reset
    # pencil
    lead_length_m: float = 0.06
    lead_density_kg_m3: float = 2000.0  # polymer-graphite lead
    lead_protrusion_m: float = 0.014  # leading end ahead of the pinch centre
    bore_depth_m: float = 0.02
    bore_wall_m: float = 0.002
    bore_segments: int = 12  # boxes around the bore (closed at the bottom: the lead stops at bore_depth_m)
    insert_depth_m: float = 0.004  # success: the lead's end this deep inside the opening
    # coin
    coin_mass_kg: tuple[tuple[str, float], ...] = (("1yen", 0.001), ("100yen", 0.0048), ("500yen", 0.0071))
    # Leading edge ahead of the pinch centre, share of the diameter: the coin is pinched near its trailing
    # rim, as people do, so the 12 mm fingertips stay clear of the slot's rails until most of it is in.
    coin_protrusion_frac: float = 0.9
    slot_offset_m: tuple[tuple[str, float], ...] = (("left", -0.006), ("middle", 0.0), ("right", 0.006))
    slot_plate_thickness_m: float = 0.002
    slot_plate_border_m: float = 0.01  # plate beyond the slot's ends (along its length)
    slot_rail_m: float = 0.0015  # the rails beside the slot's long sides (narrow: the pads pass beside them)
    coin_inside_frac: float = 0.6  # success: share of the diameter through the slot
    # clip
    clip_width_frac: float = 0.3  # clip width / length
    clip_wire_m: float = 0.0008  # plate thickness (wire diameter)
    clip_gap_m: float = 0.0008  # inner gap between the plates (the sheet slides in here)
    clip_density_kg_m3: float = 7850.0  # steel wire
    clip_wire_per_length: float = 3.2  # wire length / clip length of a two-loop (Gem) paper clip
    clip_protrusion_frac: float = 0.45  # mouth ahead of the pinch centre, share of the length
    clip_offset_m: tuple[tuple[str, float, float], ...] = (  # (along the edge, outward) per position
        ("front", 0.006, 0.002),
        ("middle", 0.0, 0.0),
        ("back", -0.006, -0.002),
    )
    sheet_thickness_m: float = 0.0001
    sheet_size_m: float = 0.1
    clip_on_frac: float = 0.3  # success: share of the clip length on the sheet


DEFAULT_OBJECT_PARAMS = ObjectParams()


def _lookup(table: tuple, key: str) -> tuple:
    for row in table:
        if row[0] == key:
            return row[1:]
    raise ValueError(f"no entry for {key!r} in {table!r}")


def _unit(x: np.ndarray) -> np.ndarray:
    return x / max(float(np.linalg.norm(x)), 1e-12)


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).ravel())
    return q


def _fmt(v: np.ndarray | tuple[float, ...]) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.asarray(v, dtype=np.float64).ravel())


@dataclass(frozen=True)
class ObjectSpec:
    """One trial's object: sizes, mass and the thickness the pinch closes on (SI)."""

    task: str
    condition: dict
    thickness: float  # extent along u (what the pads close on)
    protrusion: float  # leading point ahead of the pinch centre along a
    angle: float  # in-grasp angle (rad) of the leading direction in the pad plane
    dims: dict = field(default_factory=dict)


def object_spec(task: str, condition: dict | None, params: ObjectParams = DEFAULT_OBJECT_PARAMS) -> ObjectSpec:
    """Sizes of the object and its fixture for one condition of an object task (catalogue sizes)."""
    if task not in OBJECT_TASKS:
        raise ValueError(f"task {task!r} has no object (object tasks: {', '.join(OBJECT_TASKS)})")
    spec = get_task(task)
    cond = spec.validate(condition)
    p = params
    if task == "pencil":
        d = float(cond["diameter"]) * MM
        dims = {"radius": d / 2, "length": p.lead_length_m, "opening": spec.extra["opening_mm"] * MM}
        return ObjectSpec(task, cond, d, p.lead_protrusion_m, np.deg2rad(float(cond["angle"])), dims)
    if task == "coin":
        dia, thick = (v * MM for v in spec.extra["coins_mm"][cond["coin"]])
        slot_len, slot_w = (v * MM for v in spec.extra["slot_mm"])
        (mass,) = _lookup(p.coin_mass_kg, cond["coin"])
        (offset,) = _lookup(p.slot_offset_m, cond["slot"])
        dims = {"radius": dia / 2, "thickness": thick, "mass": mass, "slot": (slot_len, slot_w), "offset": offset}
        return ObjectSpec(task, cond, thick, p.coin_protrusion_frac * dia, 0.0, dims)
    length = spec.extra["clip_length_mm"][cond["size"]] * MM
    along, outward = _lookup(p.clip_offset_m, cond["position"])
    dims = {"length": length, "width": p.clip_width_frac * length, "offset": (along, outward)}
    return ObjectSpec(task, cond, p.clip_gap_m + 2 * p.clip_wire_m, p.clip_protrusion_frac * length, 0.0, dims)


def slide_axes(spec: ObjectSpec) -> np.ndarray:
    """(k, 3) object-frame axes along which a pad slides on the object's gripped faces (not into them).

    The lead: its axis (a roll about it is rolling, not sliding); the coin and the clip: their face plane.
    """
    if spec.task == "pencil":
        return np.array([[0.0, 0.0, 1.0]])
    return np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@dataclass
class PinchFrame:
    """The pinch frame at a pose (hand frame): m mid-gap, u thumb -> index, w index axis square to u, v = u x w."""

    m: np.ndarray
    u: np.ndarray
    w: np.ndarray
    v: np.ndarray

    def axis(self, angle: float) -> np.ndarray:
        return np.cos(angle) * self.w + np.sin(angle) * self.v


def pinch_frame(kin: HandKinematics, q: np.ndarray, i_idx: int, i_thb: int) -> PinchFrame:
    """Pinch frame of the index (tip i_idx) and thumb (tip i_thb) at joints q (n_joints,)."""
    st = kin.fk(q)
    cI, cT = st.tip_pos[0, i_idx], st.tip_pos[0, i_thb]
    dist = float(np.linalg.norm(cI - cT))
    u = (cI - cT) / dist
    rI, rT = kin.tip_radius[i_idx], kin.tip_radius[i_thb]
    m = cT + (rT + 0.5 * (dist - rI - rT)) * u
    z = st.tip_rot[0, i_idx, :, 2]
    w = _unit(z - (z @ u) * u)
    return PinchFrame(m, u, w, np.cross(u, w))


def trial_squeeze(preset: SimPreset, seed: int) -> float:
    """The commanded squeeze (m) of the grasp of the episode with this seed: `grip_squeeze_m`, spread from trial
    to trial by `grip_squeeze_spread` (uniform, from the episode's "grip" stream)."""
    if preset.grip_squeeze_spread <= 0:
        return float(preset.grip_squeeze_m)
    u = float(episode_rng(seed, "grip").uniform(-1.0, 1.0))
    return float(preset.grip_squeeze_m * (1.0 + preset.grip_squeeze_spread * u))


def grasp_pose(profile: HandProfile, preset: SimPreset, thickness: float, squeeze: float) -> tuple[np.ndarray, ...]:
    """(q_open, q_cmd): the central index-thumb pinch opened to `thickness` and commanded `squeeze` closer."""
    kin = HandKinematics(profile, preset)
    names = profile.active_fingers
    if "index" not in names or "thumb" not in names:
        raise ValueError(f"object tasks need the index and thumb active; the profile has {names}")
    i_idx, i_thb = names.index("index"), names.index("thumb")
    lib = pinch_library(profile, preset)[(i_idx, i_thb)]
    lim = profile.joint_limits
    mid = lim.mean(axis=1)
    q_touch = lib[np.argmin(np.sum(((lib - mid) / (lim[:, 1] - lim[:, 0])) ** 2, axis=1))]
    q_open, _ = project_to_separation(kin, q_touch[None], i_idx, i_thb, thickness)
    q_cmd, _ = project_to_separation(kin, q_open, i_idx, i_thb, thickness - squeeze)
    return q_open[0], q_cmd[0]


@dataclass
class Placement:
    """Where a trial's object starts (body pose) and where its fixture is (entrance pose), hand frame."""

    object_pos: np.ndarray
    object_rot: np.ndarray  # columns: the object's local axes
    fixture_pos: np.ndarray
    fixture_rot: np.ndarray


def object_axes(spec: ObjectSpec, object_rot: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(a, u, s) of an object pose: its leading direction, its grip normal and s = u x a, from its axes."""
    if spec.task == "pencil":  # capsule along local z (+z leads); local y is the grip normal
        return object_rot[:, 2], object_rot[:, 1], object_rot[:, 0]
    # coin and clip: local x leads, local z is the face normal (the grip direction), local y across
    return object_rot[:, 0], object_rot[:, 2], object_rot[:, 1]


def leading_point(spec: ObjectSpec, object_pos: np.ndarray, object_rot: np.ndarray) -> np.ndarray:
    """The object's foremost point along its leading direction (lead tip, coin rim, clip mouth)."""
    a = object_axes(spec, object_rot)[0]
    reach = spec.dims["radius"] if spec.task == "coin" else 0.5 * spec.dims["length"]
    return object_pos + reach * a


def fixture_pose(
    spec: ObjectSpec, object_pos: np.ndarray, object_rot: np.ndarray, params: ObjectParams = DEFAULT_OBJECT_PARAMS
) -> tuple[np.ndarray, np.ndarray]:
    """(position, axes) of the fixture's entrance for an object pose: ahead of its leading point, on its axis.

    Pencil: the bore's local z is the lead's axis. Coin: the slot's local x along s, y along the grip
    normal, z through the plate, offset along s by the slot position. Clip: the sheet has the clip's
    axes, its edge ahead of the mouth, offset along the edge and outward by the clip position.
    """
    a, u, s = object_axes(spec, object_rot)
    entrance = leading_point(spec, object_pos, object_rot) + params.approach_gap_m * a
    if spec.task == "pencil":
        return entrance, np.column_stack([s, u, a])
    if spec.task == "coin":
        return entrance + spec.dims["offset"] * s, np.column_stack([s, u, a])
    along, outward = spec.dims["offset"]
    return entrance + along * s + outward * a, object_rot.copy()


def place(spec: ObjectSpec, frame: PinchFrame, params: ObjectParams = DEFAULT_OBJECT_PARAMS) -> Placement:
    """The object against the thumb pad at its in-grasp angle, and its fixture ahead along the object's axis."""
    a = frame.axis(spec.angle + np.deg2rad(params.angle_centre_deg))
    u = frame.u
    s = np.cross(u, a)  # across the object in the pad plane; (s, u, a) is right-handed
    lead = frame.m + spec.protrusion * a  # the object's leading point
    if spec.task == "pencil":
        R = np.column_stack([s, u, a])  # capsule along local z, +z the leading end
        pos = lead - 0.5 * spec.dims["length"] * a
    elif spec.task == "coin":
        R = np.column_stack([a, s, u])  # cylinder axis (local z) along u
        pos = lead - spec.dims["radius"] * a
    else:
        R = np.column_stack([a, s, u])  # clip: mouth at +x, plates square to local z (u)
        pos = lead - 0.5 * spec.dims["length"] * a
    return Placement(pos, R, *fixture_pose(spec, pos, R, params))


def scene_xml(spec: ObjectSpec, placement: Placement, params: ObjectParams = DEFAULT_OBJECT_PARAMS) -> SceneSpec:
    """MJCF of the object (a free body) and its fixture (a static body) for `HandModel(scene=...)`."""
    p = params
    obj_geoms: list[str] = []
    fix_geoms: list[str] = []
    obj: list[str] = []
    fix: list[str] = []
    geom_common = f'contype="{COLLIDE_OBJECT}" conaffinity="{COLLIDE_STATIC}"'
    fix_common = f'contype="{COLLIDE_STATIC}" conaffinity="0" rgba="{_FIXTURE_RGBA}"'
    if spec.task == "pencil":
        r, L = spec.dims["radius"], spec.dims["length"]
        vol = np.pi * r * r * L
        mass = max(p.lead_density_kg_m3 * vol, p.min_object_mass_kg)
        obj.append(
            f'<geom name="lead" type="capsule" fromto="0 0 {-L / 2 + r:.9g} 0 0 {L / 2 - r:.9g}" '
            f'size="{r:.9g}" mass="{mass:.9g}" {geom_common} rgba="0.1 0.1 0.1 1"/>'
        )
        obj_geoms.append("lead")
        r_open = spec.dims["opening"] / 2
        n = p.bore_segments
        half_w = (r_open + p.bore_wall_m) * np.tan(np.pi / n)
        for k in range(n):
            phi = 2 * np.pi * k / n
            radial = np.array([np.cos(phi), np.sin(phi), 0.0])
            centre = (r_open + p.bore_wall_m / 2) * radial + np.array([0, 0, p.bore_depth_m / 2])
            R = np.column_stack([radial, np.cross([0.0, 0.0, 1.0], radial), [0.0, 0.0, 1.0]])
            name = f"bore_{k}"
            fix.append(
                f'<geom name="{name}" type="box" pos="{_fmt(centre)}" quat="{_fmt(_quat(R))}" '
                f'size="{p.bore_wall_m / 2:.9g} {half_w:.9g} {p.bore_depth_m / 2:.9g}" {fix_common}/>'
            )
            fix_geoms.append(name)
        outer = r_open + p.bore_wall_m
        fix.append(
            f'<geom name="bore_bottom" type="box" pos="0 0 {p.bore_depth_m + p.bore_wall_m / 2:.9g}" '
            f'size="{outer:.9g} {outer:.9g} {p.bore_wall_m / 2:.9g}" {fix_common}/>'
        )
        fix_geoms.append("bore_bottom")
    elif spec.task == "coin":
        r, t = spec.dims["radius"], spec.dims["thickness"]
        obj.append(
            f'<geom name="coin" type="cylinder" size="{r:.9g} {t / 2:.9g}" '
            f'mass="{max(spec.dims["mass"], p.min_object_mass_kg):.9g}" {geom_common} rgba="0.8 0.7 0.4 1"/>'
        )
        obj_geoms.append("coin")
        slot_len, slot_w = spec.dims["slot"]
        b, rail, th = p.slot_plate_border_m, p.slot_rail_m, p.slot_plate_thickness_m
        bars = {
            "slot_side_pos": ((0.0, (slot_w + rail) / 2, th / 2), (slot_len / 2 + b, rail / 2, th / 2)),
            "slot_side_neg": ((0.0, -(slot_w + rail) / 2, th / 2), (slot_len / 2 + b, rail / 2, th / 2)),
            "slot_end_pos": (((slot_len + b) / 2, 0.0, th / 2), (b / 2, slot_w / 2, th / 2)),
            "slot_end_neg": ((-(slot_len + b) / 2, 0.0, th / 2), (b / 2, slot_w / 2, th / 2)),
        }
        for name, (pos, size) in bars.items():
            fix.append(f'<geom name="{name}" type="box" pos="{_fmt(pos)}" size="{_fmt(size)}" {fix_common}/>')
            fix_geoms.append(name)
    else:
        L, W = spec.dims["length"], spec.dims["width"]
        wire, gap = p.clip_wire_m, p.clip_gap_m
        # The plates stand in for the wire loops: the mass is the wire's.
        vol = np.pi * (wire / 2) ** 2 * p.clip_wire_per_length * L
        mass = max(p.clip_density_kg_m3 * vol, p.min_object_mass_kg)
        parts = {
            "clip_plate_pos": ((0.0, 0.0, (gap + wire) / 2), (L / 2, W / 2, wire / 2)),
            "clip_plate_neg": ((0.0, 0.0, -(gap + wire) / 2), (L / 2, W / 2, wire / 2)),
            "clip_back": ((-L / 2 + wire / 2, 0.0, 0.0), (wire / 2, W / 2, gap / 2)),
        }
        for name, (pos, size) in parts.items():
            obj.append(
                f'<geom name="{name}" type="box" pos="{_fmt(pos)}" size="{_fmt(size)}" '
                f'mass="{mass / len(parts):.9g}" {geom_common} rgba="0.7 0.7 0.75 1"/>'
            )
            obj_geoms.append(name)
        S, T = p.sheet_size_m, p.sheet_thickness_m
        fix.append(
            f'<geom name="sheet" type="box" pos="{S / 2:.9g} 0 0" size="{S / 2:.9g} {S / 2:.9g} {T / 2:.9g}" '
            f"{fix_common}/>"
        )
        fix_geoms.append("sheet")

    def body(name: str, pos: np.ndarray, rot: np.ndarray, lines: list[str]) -> str:
        inner = "".join(f"      {g}\n" for g in lines)
        return f'    <body name="{name}" pos="{_fmt(pos)}" quat="{_fmt(_quat(rot))}">\n{inner}    </body>\n'

    free = f'<freejoint name="{OBJECT_BODY}_free"/>'
    xml = body(OBJECT_BODY, placement.object_pos, placement.object_rot, [free, *obj]) + body(
        FIXTURE_BODY, placement.fixture_pos, placement.fixture_rot, fix
    )
    return SceneSpec(xml, tuple(obj_geoms), tuple(fix_geoms), (OBJECT_BODY,))


@dataclass
class ObjectState:
    """What a success predicate reads: object and fixture poses (hand frame) and whether it is held."""

    object_pos: np.ndarray
    object_rot: np.ndarray  # (3, 3), columns the object's local axes
    fixture_pos: np.ndarray
    fixture_rot: np.ndarray
    held: bool


def task_measure(spec: ObjectSpec, state: ObjectState, params: ObjectParams = DEFAULT_OBJECT_PARAMS) -> dict:
    """The task's progress figures in the fixture's frame (depth, shares, offsets) for one state."""
    rel = state.fixture_rot.T @ (state.object_pos - state.fixture_pos)  # object centre in fixture axes
    ax = state.fixture_rot.T @ state.object_rot  # object axes in fixture axes (columns)
    if spec.task == "pencil":
        end = rel + 0.5 * spec.dims["length"] * ax[:, 2]
        return {"depth": float(end[2]), "radial": float(np.hypot(end[0], end[1]))}
    if spec.task == "coin":
        r = spec.dims["radius"]
        n = ax[:, 2]  # coin face normal
        extent = r * np.sqrt(max(0.0, 1.0 - n[2] ** 2))  # how far the rim reaches along the slot's normal
        inside = (rel[2] + extent) / max(2.0 * extent, 1e-12)
        return {"inside_frac": float(inside), "along": float(rel[0]), "across": float(rel[1])}
    mouth = rel + 0.5 * spec.dims["length"] * ax[:, 0]
    return {"on_frac": float(mouth[0] / spec.dims["length"]), "across": float(rel[2]), "along": float(rel[1])}


def success(spec: ObjectSpec, state: ObjectState, params: ObjectParams = DEFAULT_OBJECT_PARAMS) -> bool:
    """The task's success predicate on one state (see the module docstring)."""
    m = task_measure(spec, state, params)
    p = params
    if spec.task == "pencil":
        return bool(state.held and m["depth"] >= p.insert_depth_m and m["radial"] <= spec.dims["opening"] / 2)
    if spec.task == "coin":
        slot_len, slot_w = spec.dims["slot"]
        return bool(
            m["inside_frac"] >= p.coin_inside_frac
            and abs(m["along"]) <= slot_len / 2
            and abs(m["across"]) <= slot_w / 2
        )
    return bool(
        m["on_frac"] >= p.clip_on_frac
        and abs(m["across"]) <= p.clip_gap_m / 2
        and abs(m["along"]) <= p.sheet_size_m / 2
    )
