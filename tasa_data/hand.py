"""The hand profile: the one source of every joint, taxel, dimension and feature name in tasa-data.

Every other module asks a `HandProfile` for its sizes and names; none writes them as literals. The
default profile is the TaSA rig (left Allegro Hand V4, index and thumb active, a 30-taxel XELA uSCu
fingertip on each); `HandProfile(active_fingers=ALLEGRO_FINGERS)` is the four-finger future-work rig.
This module imports nothing of the package (and no torch or lerobot), so anything may import it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Literal

import numpy as np

Handedness = Literal["left", "right"]

# Allegro Hand V4 bus order: CAN finger id 0..3 is index, middle, ring, thumb; 4 joints each.
ALLEGRO_FINGERS: tuple[str, ...] = ("index", "middle", "ring", "thumb")
JOINTS_PER_FINGER = 4
N_ALLEGRO_JOINTS = len(ALLEGRO_FINGERS) * JOINTS_PER_FINGER
ALLEGRO_JOINT_NAMES: tuple[str, ...] = tuple(
    f"{finger}_{j}" for finger in ALLEGRO_FINGERS for j in range(JOINTS_PER_FINGER)
)

# Right-hand joint limits (rad) per finger joint j0..j3 (hardware.md section 1).
_LIMITS_RIGHT_FINGER = ((-0.47, 0.47), (-0.196, 1.61), (-0.174, 1.709), (-0.227, 1.618))
_LIMITS_RIGHT_THUMB = ((0.263, 1.396), (-0.105, 1.163), (-0.189, 1.644), (-0.162, 1.719))
# Home pose in degrees, bus order, as published for the right hand.
_HOME_DEG_RIGHT = (0, -10, 45, 45, 0, -10, 45, 45, 5, -5, 50, 45, 60, 25, 15, 45)
# The left hand mirrors the thumb's rotation joint (thumb j0), limits and home alike.
_MIRRORED_ON_LEFT = (ALLEGRO_JOINT_NAMES.index("thumb_0"),)

# Per-joint PWM caps for V4 at 12 V (hardware.md): fingers j0..j3, thumb j0..j3; global max 1200.
_PWM_CAP_FINGER = (375, 675, 450, 285)
_PWM_CAP_THUMB = (525, 405, 270, 270)
PWM_GLOBAL_MAX = 1200

AXES: tuple[str, ...] = ("x", "y", "z")
TAXELS_PER_TIP = 30
DEFAULT_TAXEL_ROWS: tuple[int, ...] = (4, 5, 6, 6, 5, 4)

# Timing columns of the dataset contract (int64 ns, outside `observation.*` so policies never see them):
# the tick, and the timestamp of each stream's sample used for the tick.
TIMING_STREAMS: tuple[str, ...] = ("tick", "follower", "tactile", "action", "leader")
MOTION_VARIANTS: tuple[str, ...] = ("rt_self", "rt_only", "rt_ext")


def taxel_layout_from_rows(rows: tuple[int, ...], pitch: float = 1.0) -> np.ndarray:
    """2-D taxel centres (n, 2) for a layout given as taxels per row, rows centred, first row on top."""
    points: list[tuple[float, float]] = []
    n_rows = len(rows)
    for r, count in enumerate(rows):
        y = ((n_rows - 1) / 2.0 - r) * pitch
        for c in range(count):
            x = (c - (count - 1) / 2.0) * pitch
            points.append((x, y))
    return np.asarray(points, dtype=np.float64)


@dataclass(frozen=True)
class Fingertip:
    """One fingertip tactile sensor: its name, its finger, and its taxel layout (2-D, for plots)."""

    name: str
    finger: str
    layout: tuple[tuple[float, float], ...]

    @property
    def n_taxels(self) -> int:
        return len(self.layout)

    @property
    def n_values(self) -> int:
        return self.n_taxels * len(AXES)

    def layout_array(self) -> np.ndarray:
        return np.asarray(self.layout, dtype=np.float64)


@dataclass(frozen=True)
class HandProfile:
    """Which Allegro fingers are active and which fingertip sensors they carry; everything else derives.

    handedness: the Allegro hand's side (the TaSA rig is a left hand); it mirrors the thumb rotation.
    active_fingers: fingers moved by the leader and recorded, in bus order (index + thumb by default).
    hold_pose_deg: pose (16, degrees, bus order) for the inactive fingers; None means the home pose.
    taxel_rows: taxels per row of each fingertip's layout (4-5-6-6-5-4 for a uSCu tip, 30 taxels).
    """

    handedness: Handedness = "left"
    active_fingers: tuple[str, ...] = ("index", "thumb")
    hold_pose_deg: tuple[float, ...] | None = None
    taxel_rows: tuple[int, ...] = DEFAULT_TAXEL_ROWS
    _layout: tuple[tuple[float, float], ...] = field(default=(), repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.handedness not in ("left", "right"):
            raise ValueError(f"handedness must be 'left' or 'right', got {self.handedness!r}")
        unknown = [f for f in self.active_fingers if f not in ALLEGRO_FINGERS]
        if unknown or not self.active_fingers:
            raise ValueError(
                f"active_fingers {self.active_fingers!r}: each must be one of {ALLEGRO_FINGERS}, at least one"
            )
        if len(set(self.active_fingers)) != len(self.active_fingers):
            raise ValueError(f"active_fingers {self.active_fingers!r} lists a finger twice")
        # Keep bus order whatever order the user wrote.
        ordered = tuple(f for f in ALLEGRO_FINGERS if f in self.active_fingers)
        object.__setattr__(self, "active_fingers", ordered)
        if self.hold_pose_deg is not None and len(self.hold_pose_deg) != N_ALLEGRO_JOINTS:
            raise ValueError(
                f"hold_pose_deg has {len(self.hold_pose_deg)} values, expected {N_ALLEGRO_JOINTS} (bus order)"
            )
        if any(r <= 0 for r in self.taxel_rows):
            raise ValueError(f"taxel_rows {self.taxel_rows!r} must be positive counts")
        layout = tuple(map(tuple, taxel_layout_from_rows(tuple(self.taxel_rows)).tolist()))
        object.__setattr__(self, "_layout", layout)

    # ----- Allegro joints (all 16, bus order) -----
    @property
    def all_joint_names(self) -> tuple[str, ...]:
        return ALLEGRO_JOINT_NAMES

    @cached_property
    def joint_limits_all(self) -> np.ndarray:
        """(16, 2) lower/upper limits in rad for this handedness, bus order."""
        rows: list[tuple[float, float]] = []
        for finger in ALLEGRO_FINGERS:
            rows.extend(_LIMITS_RIGHT_THUMB if finger == "thumb" else _LIMITS_RIGHT_FINGER)
        limits = np.asarray(rows, dtype=np.float64)
        if self.handedness == "left":
            for i in _MIRRORED_ON_LEFT:
                lo, hi = limits[i]
                limits[i] = (-hi, -lo)
        return limits

    @cached_property
    def home_pose_all(self) -> np.ndarray:
        """(16,) home pose in rad for this handedness, bus order."""
        deg = np.asarray(_HOME_DEG_RIGHT, dtype=np.float64)
        if self.handedness == "left":
            deg[list(_MIRRORED_ON_LEFT)] *= -1.0
        return np.deg2rad(deg)

    @cached_property
    def hold_pose_all(self) -> np.ndarray:
        """(16,) pose in rad held by the inactive fingers (the home pose unless configured)."""
        if self.hold_pose_deg is None:
            return self.home_pose_all.copy()
        return np.clip(np.deg2rad(np.asarray(self.hold_pose_deg, dtype=np.float64)), *self.joint_limits_all.T)

    @cached_property
    def pwm_caps_all(self) -> np.ndarray:
        """(16,) per-joint PWM caps (V4 at 12 V), bus order."""
        caps: list[int] = []
        for finger in ALLEGRO_FINGERS:
            caps.extend(_PWM_CAP_THUMB if finger == "thumb" else _PWM_CAP_FINGER)
        return np.minimum(np.asarray(caps, dtype=np.float64), PWM_GLOBAL_MAX)

    # ----- active joints -----
    @cached_property
    def active_joint_indices(self) -> tuple[int, ...]:
        """Bus indices of the active joints, e.g. (0, 1, 2, 3, 12, 13, 14, 15) for index + thumb."""
        return tuple(
            ALLEGRO_FINGERS.index(f) * JOINTS_PER_FINGER + j
            for f in self.active_fingers
            for j in range(JOINTS_PER_FINGER)
        )

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(ALLEGRO_JOINT_NAMES[i] for i in self.active_joint_indices)

    @property
    def n_joints(self) -> int:
        return len(self.active_joint_indices)

    @property
    def joint_limits(self) -> np.ndarray:
        """(n_joints, 2) limits in rad of the active joints."""
        return self.joint_limits_all[list(self.active_joint_indices)]

    @property
    def home_pose(self) -> np.ndarray:
        return self.home_pose_all[list(self.active_joint_indices)]

    def expand_targets(self, active_q: np.ndarray) -> np.ndarray:
        """Full 16-joint target from the active subset, the other fingers at the hold pose."""
        active_q = np.asarray(active_q, dtype=np.float64)
        if active_q.shape != (self.n_joints,):
            raise ValueError(f"expected {self.n_joints} active joint values, got shape {active_q.shape}")
        full = self.hold_pose_all.copy()
        full[list(self.active_joint_indices)] = active_q
        return full

    def clip_to_limits(self, q: np.ndarray) -> np.ndarray:
        """Clip active (n_joints) or full (16) joint values to this hand's limits."""
        q = np.asarray(q, dtype=np.float64)
        limits = self.joint_limits if q.shape[-1] == self.n_joints else self.joint_limits_all
        return np.clip(q, limits[:, 0], limits[:, 1])

    # ----- fingertips and tactile -----
    @cached_property
    def fingertips(self) -> tuple[Fingertip, ...]:
        return tuple(Fingertip(name=f"{f}_tip", finger=f, layout=self._layout) for f in self.active_fingers)

    @property
    def tip_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.fingertips)

    @property
    def n_tips(self) -> int:
        return len(self.fingertips)

    @property
    def taxels_per_tip(self) -> int:
        return len(self._layout)

    @property
    def n_axes(self) -> int:
        return len(AXES)

    @property
    def tactile_shape(self) -> tuple[int, int, int]:
        """(tips, taxels, axes): the shape of one tactile sample before flattening."""
        return (self.n_tips, self.taxels_per_tip, self.n_axes)

    @property
    def n_tactile(self) -> int:
        return math.prod(self.tactile_shape)

    @property
    def tactile_names(self) -> tuple[str, ...]:
        """Flattened tactile names: tips in profile order, then taxel, then axis (x, y, z)."""
        return tuple(
            f"{tip.name}_t{k:02d}_{axis}" for tip in self.fingertips for k in range(tip.n_taxels) for axis in AXES
        )

    def tip_slice(self, tip: int | str) -> slice:
        """Slice of the flattened tactile vector that holds one fingertip."""
        i = self.tip_names.index(tip) if isinstance(tip, str) else int(tip)
        per_tip = self.taxels_per_tip * self.n_axes
        return slice(i * per_tip, (i + 1) * per_tip)

    # ----- TaSA model sizes -----
    @property
    def selftouch_input_dim(self) -> int:
        """[q_t, q_cmd]: measured and commanded active joints."""
        return 2 * self.n_joints

    @property
    def selftouch_output_dim(self) -> int:
        """Predicted self-touch tactile plus the auxiliary joint-state target."""
        return self.n_tactile + self.n_joints

    def motion_input_dim(self, variant: str) -> int:
        """LSTM input size: rt_self [q, s_hat, T]; rt_only [q, T]; rt_ext [q, T, T - s_hat]."""
        if variant == "rt_only":
            return self.n_joints + self.n_tactile
        if variant in ("rt_self", "rt_ext"):
            return self.n_joints + 2 * self.n_tactile
        raise ValueError(f"unknown motion variant {variant!r}; expected one of {MOTION_VARIANTS}")

    @property
    def motion_output_dim(self) -> int:
        """Next tactile, next measured joints, next commanded joints."""
        return self.n_tactile + 2 * self.n_joints

    # ----- dataset contract -----
    def feature_spec(self, include_timing: bool = True) -> dict[str, dict]:
        """LeRobot `features` for `LeRobotDataset.create`: the dataset contract of DESIGN.md."""
        features: dict[str, dict] = {
            "observation.state": {
                "dtype": "float32",
                "shape": (self.n_joints,),
                "names": list(self.joint_names),
            },
            "observation.tactile": {
                "dtype": "float32",
                "shape": (self.n_tactile,),
                "names": list(self.tactile_names),
            },
            "action": {"dtype": "float32", "shape": (self.n_joints,), "names": list(self.joint_names)},
        }
        if include_timing:
            for stream in TIMING_STREAMS:
                features[timing_key(stream)] = {"dtype": "int64", "shape": (1,), "names": None}
        return features

    def to_dict(self) -> dict:
        """JSON-safe description, stored with datasets and checkpoints."""
        return {
            "handedness": self.handedness,
            "active_fingers": list(self.active_fingers),
            "hold_pose_deg": None if self.hold_pose_deg is None else list(self.hold_pose_deg),
            "taxel_rows": list(self.taxel_rows),
        }

    @classmethod
    def from_dict(cls, d: dict) -> HandProfile:
        known = {"handedness", "active_fingers", "hold_pose_deg", "taxel_rows"}
        extra = set(d) - known
        if extra:
            raise ValueError(f"unknown hand profile keys {sorted(extra)}; known: {sorted(known)}")
        kwargs = dict(d)
        for key in ("active_fingers", "taxel_rows", "hold_pose_deg"):
            if kwargs.get(key) is not None:
                kwargs[key] = tuple(kwargs[key])
        return cls(**kwargs)


def timing_key(stream: str) -> str:
    """Dataset column holding a stream's sample time (int64 ns) for each tick, e.g. `timing.tactile_ns`."""
    if stream not in TIMING_STREAMS:
        raise ValueError(f"unknown timing stream {stream!r}; expected one of {TIMING_STREAMS}")
    return f"timing.{stream}_ns"


DEFAULT_PROFILE = HandProfile()
FOUR_FINGER_PROFILE = HandProfile(active_fingers=ALLEGRO_FINGERS)

PROFILES: dict[str, HandProfile] = {"default": DEFAULT_PROFILE, "four_finger": FOUR_FINGER_PROFILE}


def get_profile(name: str = "default") -> HandProfile:
    """A named profile ("default": index + thumb; "four_finger": all four fingers)."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown hand profile {name!r}; known: {sorted(PROFILES)}") from None
