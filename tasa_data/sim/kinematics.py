"""Kinematics of the left Allegro Hand's fingers: forward kinematics, point Jacobians, tip capsules, taxels.

Numbers are the public left-hand model's (method.md section 6), in metres, in the hand base frame (the
palm faces +x, fingers point +z). Everything is batched: joint arrays are (B, n_joints) in the hand
profile's active-joint order, results carry the batch axis first, so one call steps many episodes.

One deviation from method.md: the thumb's rotation joint (thumb_0) turns about -x here. The hand
profile mirrors thumb_0's limits on the left hand ([-1.396, -0.263] rad); with axis -x those limits
put the thumb in front of the palm and give the published ~1.5 % tip-tip contact rate for uniform
random joints (axis +x with these limits puts the thumb behind the palm: 0.01 %).

Each fingertip is a capsule (axis along the distal link's +z, ending at the tip centre) carrying the
profile's taxel layout: the 2-D layout is wrapped onto the tip's sphere (and the cylinder below it)
around the pad direction (+x of the distal frame, the side that faces the palm when the finger flexes).
Sensor axes per taxel: z along the outward normal, x lateral (layout columns), y toward the tip (rows).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tasa_data.hand import DEFAULT_PROFILE, JOINTS_PER_FINGER, HandProfile
from tasa_data.sim.presets import DEFAULT_PRESET, SimPreset

TIP_RADIUS_M = 0.012


def _quat_to_rot(w: float, x: float, y: float, z: float) -> np.ndarray:
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _axis_angle(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    k = _skew(np.asarray(axis, dtype=np.float64))
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (3), broadcast; a faster np.cross for small batched arrays."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


@dataclass(frozen=True)
class FingerChain:
    """One finger of the left hand: base pose in the hand frame, joints (offset, axis), tip centre offset."""

    base_pos: tuple[float, float, float]
    base_rot: np.ndarray  # (3, 3)
    joint_offsets: tuple[tuple[float, float, float], ...]  # each in the previous joint's frame
    joint_axes: tuple[tuple[float, float, float], ...]
    tip_offset: tuple[float, float, float]  # tip centre in the distal frame
    tip_radius: float = TIP_RADIUS_M


_FINGER_JOINTS = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0164), (0.0, 0.0, 0.054), (0.0, 0.0, 0.0384))
_FINGER_AXES = ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0))

# Index from method.md; middle and ring mirror the public right-hand model (assumed for the 4-finger profile).
LEFT_HAND_CHAINS: dict[str, FingerChain] = {
    "index": FingerChain(
        (0.0, -0.0435, -0.001542),
        _axis_angle((1, 0, 0), np.deg2rad(5.0)),
        _FINGER_JOINTS,
        _FINGER_AXES,
        (0.0, 0.0, 0.0267),
    ),
    "middle": FingerChain((0.0, 0.0, 0.0007), np.eye(3), _FINGER_JOINTS, _FINGER_AXES, (0.0, 0.0, 0.0267)),
    "ring": FingerChain(
        (0.0, 0.0435, -0.001542),
        _axis_angle((1, 0, 0), np.deg2rad(-5.0)),
        _FINGER_JOINTS,
        _FINGER_AXES,
        (0.0, 0.0, 0.0267),
    ),
    "thumb": FingerChain(
        (-0.0182, -0.019333, -0.045987),
        _quat_to_rot(0.477714, 0.521334, -0.521334, 0.477714),
        ((0.0, 0.0, 0.0), (-0.027, -0.005, 0.0399), (0.0, 0.0, 0.0177), (0.0, 0.0, 0.0514)),
        ((-1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0)),
        (0.0, 0.0, 0.0423),
    ),
}

# Palm box (hand frame): centre and half extents.
PALM_CENTER = np.array([-0.0093, 0.0, -0.0475])
PALM_HALF_EXTENTS = np.array([0.0408, 0.1130, 0.095]) / 2.0


@dataclass
class KinState:
    """Forward kinematics of a batch: joint frames, tip frames and capsules (hand frame, metres)."""

    q: np.ndarray  # (B, n_joints)
    joint_pos: np.ndarray  # (B, n_joints, 3) origin of each joint
    joint_axis: np.ndarray  # (B, n_joints, 3) world axis of each joint
    tip_pos: np.ndarray  # (B, tips, 3) tip sphere centre
    tip_rot: np.ndarray  # (B, tips, 3, 3) distal frame (columns: x pad, y, z along the link)
    cap_a: np.ndarray  # (B, tips, 3) capsule axis start (inside the distal link)
    cap_b: np.ndarray  # (B, tips, 3) capsule axis end (= tip centre)


def taxel_surface(layout: np.ndarray, pitch_m: float, center_deg: float, radius: float) -> tuple[np.ndarray, ...]:
    """Taxel centres, outward normals, lateral (x) and toward-tip (y) axes in the tip frame (origin: tip centre).

    The layout (n, 2) in pitch units is wrapped around the pad direction: rows move along the meridian
    (toward the tip for the first row), columns along great circles sideways. Points that fall below the
    sphere's equator continue on the capsule's cylinder.
    """
    layout = np.asarray(layout, dtype=np.float64)
    lateral = layout[:, 0] * pitch_m / radius
    theta = np.deg2rad(center_deg) - layout[:, 1] * pitch_m / radius  # polar angle from +z toward +x
    d0 = np.stack([np.sin(theta), np.zeros_like(theta), np.cos(theta)], axis=-1)
    side = np.array([0.0, 1.0, 0.0])
    d = np.cos(lateral)[:, None] * d0 + np.sin(lateral)[:, None] * side
    pos = radius * d
    normal = d.copy()
    below = d[:, 2] < 0.0
    if np.any(below):
        radial = d[below].copy()
        radial[:, 2] = 0.0
        radial /= np.linalg.norm(radial, axis=-1, keepdims=True)
        elevation = np.arcsin(np.clip(d[below, 2], -1.0, 1.0))
        pos[below] = radius * radial + np.stack(
            [np.zeros_like(elevation), np.zeros_like(elevation), elevation * radius], axis=-1
        )
        normal[below] = radial
    # y: toward the tip along the surface (minus d(pos)/d(theta) direction), x = y cross z.
    up = np.array([0.0, 0.0, 1.0])
    ty = up - (normal @ up)[:, None] * normal
    norm = np.linalg.norm(ty, axis=-1, keepdims=True)
    ty = np.where(norm > 1e-9, ty / np.maximum(norm, 1e-12), np.array([-1.0, 0.0, 0.0]))
    tx = cross(ty, normal)
    return pos, normal, tx, ty


class HandKinematics:
    """Batched FK and Jacobians of the profile's active fingers (left hand), plus the taxel geometry."""

    def __init__(self, profile: HandProfile = DEFAULT_PROFILE, preset: SimPreset = DEFAULT_PRESET):
        if profile.handedness != "left":
            raise ValueError(
                "the simulator models the left Allegro hand (the TaSA rig); "
                f"profile handedness is {profile.handedness!r}"
            )
        self.profile = profile
        self.preset = preset
        self.fingers = profile.active_fingers
        self.chains = [LEFT_HAND_CHAINS[f] for f in self.fingers]
        self.n_joints = profile.n_joints
        self.n_tips = profile.n_tips
        # Joint columns of each finger in the active-joint vector (profile order is finger by finger).
        self.finger_cols = [
            list(range(i * JOINTS_PER_FINGER, (i + 1) * JOINTS_PER_FINGER)) for i in range(len(self.fingers))
        ]
        self._skews = [np.stack([_skew(np.asarray(a, dtype=np.float64)) for a in c.joint_axes]) for c in self.chains]
        self._skews2 = [k @ k for k in self._skews]
        self._offsets = [np.asarray(c.joint_offsets, dtype=np.float64) for c in self.chains]
        self._tip_offsets = [np.asarray(c.tip_offset, dtype=np.float64) for c in self.chains]
        self._axes_local = [np.asarray(c.joint_axes, dtype=np.float64) for c in self.chains]
        self.tip_radius = np.array([c.tip_radius for c in self.chains])
        layout = profile.fingertips[0].layout_array()
        pos, normal, tx, ty = taxel_surface(layout, preset.taxel_pitch_m, preset.taxel_patch_center_deg, TIP_RADIUS_M)
        self.taxel_local = pos  # (taxels, 3), same for every tip (tip frame, origin at the tip centre)
        self.taxel_normal_local = normal
        self.taxel_tx_local = tx
        self.taxel_ty_local = ty
        self.capsule_length = preset.capsule_length_m

    def fk(self, q: np.ndarray) -> KinState:
        """Forward kinematics for joints q (B, n_joints) or (n_joints,) in rad (profile order)."""
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        B = q.shape[0]
        joint_pos = np.empty((B, self.n_joints, 3))
        joint_axis = np.empty((B, self.n_joints, 3))
        tip_pos = np.empty((B, self.n_tips, 3))
        tip_rot = np.empty((B, self.n_tips, 3, 3))
        eye = np.eye(3)
        sin, cos = np.sin(q), np.cos(q)
        for f, chain in enumerate(self.chains):
            R = chain.base_rot
            p = np.asarray(chain.base_pos, dtype=np.float64)
            for j, col in enumerate(self.finger_cols[f]):
                p = p + R @ self._offsets[f][j]
                joint_pos[:, col] = p
                joint_axis[:, col] = R @ self._axes_local[f][j]
                Rj = (
                    eye
                    + sin[:, col, None, None] * self._skews[f][j]
                    + (1.0 - cos[:, col, None, None]) * self._skews2[f][j]
                )
                R = R @ Rj
            tip_rot[:, f] = R
            tip_pos[:, f] = p + R @ self._tip_offsets[f]
        z = tip_rot[..., :, 2]
        cap_a = tip_pos - self.capsule_length * z
        return KinState(q, joint_pos, joint_axis, tip_pos, tip_rot, cap_a, tip_pos.copy())

    def taxels(self, state: KinState) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """World taxel centres, normals, x and y axes, each (B, tips, taxels, 3)."""
        R = state.tip_rot
        pos = np.einsum("btij,kj->btki", R, self.taxel_local) + state.tip_pos[:, :, None, :]
        normal = np.einsum("btij,kj->btki", R, self.taxel_normal_local)
        tx = np.einsum("btij,kj->btki", R, self.taxel_tx_local)
        ty = np.einsum("btij,kj->btki", R, self.taxel_ty_local)
        return pos, normal, tx, ty

    def point_jacobian(self, state: KinState, tip: int, points: np.ndarray) -> np.ndarray:
        """(B, 3, n_joints): d(point)/dq for points (B, 3) rigidly attached to `tip`'s distal link."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        B = state.q.shape[0]
        J = np.zeros((B, 3, self.n_joints))
        cols = self.finger_cols[tip]
        r = points[:, None, :] - state.joint_pos[:, cols]
        J[:, :, cols] = cross(state.joint_axis[:, cols], r).transpose(0, 2, 1)
        return J
