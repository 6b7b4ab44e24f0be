"""Fingertip contact: capsule penetration, Hertz-like normal load, friction shear, and the load on each taxel.

Tip-tip contact between every pair of active fingertips (and, optionally, tips against the palm box).
The normal load is F = k pen^1.5 with Hunt-Crossley damping; shear is regularised Coulomb friction from
the relative tangential velocity at the contact point. A load at a point is spread over the taxels of
the tip by a Gaussian of the distance (sigma from the preset) weighted by how squarely each taxel faces
the contact, scaled so a load over a dense field of taxels sums to the load; a contact away from the
taxel patch (the back of the finger) therefore reads little. Batched over episodes like the kinematics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tasa_data.sim.kinematics import PALM_CENTER, PALM_HALF_EXTENTS, HandKinematics, KinState
from tasa_data.sim.presets import SimPreset


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", a, b)


def closest_points_segments(
    p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Closest points (c1, c2) between segments p1-q1 and p2-q2, batched over leading axes."""
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    a = _dot(d1, d1)
    e = _dot(d2, d2)
    f = _dot(d2, r)
    c = _dot(d1, r)
    b = _dot(d1, d2)
    denom = a * e - b * b
    eps = 1e-14
    s = np.where(denom > eps, np.clip((b * f - c * e) / np.maximum(denom, eps), 0.0, 1.0), 0.0)
    t = (b * s + f) / np.maximum(e, eps)
    # Re-clamp t and recompute s where t left [0, 1].
    t_cl = np.clip(t, 0.0, 1.0)
    s = np.where(t != t_cl, np.clip((b * t_cl - c) / np.maximum(a, eps), 0.0, 1.0), s)
    t = t_cl
    return p1 + s[..., None] * d1, p2 + t[..., None] * d2


@dataclass
class ContactResult:
    """Contact of one world step (batched)."""

    tau: np.ndarray  # (B, n_joints) joint torque from contact (N m)
    stiffness_diag: np.ndarray  # (B, n_joints) diagonal of the contact's joint-space stiffness (N m / rad)
    in_contact: np.ndarray  # (B, tips) bool: the tip touches another tip (or the palm)
    normal_force: np.ndarray  # (B, tips) summed normal load on each tip (N)
    taxel_force: np.ndarray | None  # (B, tips, taxels, 3) load per taxel in sensor axes (x, y, z) (N)
    constraints: list[tuple[np.ndarray, np.ndarray]]  # per contact: (penetrating (B,), d(separation)/dq (B, n))


class ContactModel:
    """Self-contact of the fingertips (tip-tip, optionally tip-palm) and the taxel loads it produces."""

    def __init__(self, kin: HandKinematics, preset: SimPreset):
        self.kin = kin
        self.preset = preset
        n = kin.n_tips
        self.pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
        pitch = preset.taxel_pitch_m
        self._area_factor = pitch * pitch / (2.0 * np.pi * preset.sigma_taxel_m**2)

    def taxel_load(
        self,
        taxels: tuple[np.ndarray, ...],
        tip: int,
        point: np.ndarray,
        force: np.ndarray,
        outward: np.ndarray,
    ) -> np.ndarray:
        """Load per taxel (B, taxels, 3) in sensor axes from `force` (B, 3) on `tip` applied at `point` (B, 3).

        `outward` (B, 3) is the tip's outward surface normal at the contact: taxels facing away read nothing.
        """
        pos, normal, tx, ty = (a[:, tip] for a in taxels)
        d2 = np.sum((pos - point[:, None, :]) ** 2, axis=-1)
        facing = np.clip(_dot(normal, outward[:, None, :]), 0.0, None)
        w = np.exp(-d2 / (2.0 * self.preset.sigma_taxel_m**2)) * facing * self._area_factor  # (B, taxels)
        f = w[..., None] * force[:, None, :]  # (B, taxels, 3) world
        # Compression reads positive on z: the force on the tip points into it, against the normal.
        return np.stack([_dot(f, tx), _dot(f, ty), -_dot(f, normal)], axis=-1)

    def evaluate(self, state: KinState, qdot: np.ndarray, with_taxels: bool = True) -> ContactResult:
        """Contact torques, stiffness and (optionally) taxel loads for joints `state.q` moving at `qdot`."""
        kin, p = self.kin, self.preset
        B = state.q.shape[0]
        qdot = np.atleast_2d(qdot)
        tau = np.zeros((B, kin.n_joints))
        kdiag = np.zeros((B, kin.n_joints))
        in_contact = np.zeros((B, kin.n_tips), dtype=bool)
        normal_force = np.zeros((B, kin.n_tips))
        taxels = kin.taxels(state) if with_taxels else None
        taxel_force = np.zeros((B, kin.n_tips, kin.taxel_local.shape[0], 3)) if with_taxels else None
        constraints: list[tuple[np.ndarray, np.ndarray]] = []
        reach = kin.capsule_length + np.max(kin.tip_radius) * 2.0
        for a, b in self.pairs:
            # Cheap reject: tip centres farther apart than any capsule contact allows.
            if np.all(np.sum((state.tip_pos[:, a] - state.tip_pos[:, b]) ** 2, axis=-1) > reach * reach):
                continue
            ca, cb = closest_points_segments(state.cap_a[:, a], state.cap_b[:, a], state.cap_a[:, b], state.cap_b[:, b])
            delta = cb - ca
            dist = np.linalg.norm(delta, axis=-1)
            pen = kin.tip_radius[a] + kin.tip_radius[b] - dist
            hit = pen > 0.0
            if not np.any(hit):
                continue
            n = delta / np.maximum(dist, 1e-9)[:, None]
            point = ca + (kin.tip_radius[a] - 0.5 * np.clip(pen, 0.0, None))[:, None] * n
            force_a, tau_ab, k_ab, fn, grad = self._pair_force(state, qdot, a, b, point, n, pen, hit, p.k_hertz)
            constraints.append((hit, grad))
            tau += tau_ab
            kdiag += k_ab
            in_contact[:, a] |= hit
            in_contact[:, b] |= hit
            normal_force[:, a] += fn
            normal_force[:, b] += fn
            if taxels is not None and taxel_force is not None:  # with_taxels
                taxel_force[:, a] += self.taxel_load(taxels, a, point, force_a, n)
                taxel_force[:, b] += self.taxel_load(taxels, b, point, -force_a, -n)
        if p.palm_contact:
            self._palm(state, qdot, tau, kdiag, in_contact, normal_force, taxels, taxel_force, constraints)
        return ContactResult(tau, kdiag, in_contact, normal_force, taxel_force, constraints)

    def _pair_force(
        self,
        state: KinState,
        qdot: np.ndarray,
        a: int,
        b: int | None,
        point: np.ndarray,
        n: np.ndarray,
        pen: np.ndarray,
        hit: np.ndarray,
        k: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Force on tip a (B, 3), joint torque, stiffness diagonal, normal load and d(separation)/dq;
        b None is the fixed palm."""
        p = self.preset
        Ja = self.kin.point_jacobian(state, a, point)
        Jrel = -Ja if b is None else self.kin.point_jacobian(state, b, point) - Ja
        v_rel = np.einsum("bij,bj->bi", Jrel, qdot)
        pen_pos = np.where(hit, pen, 0.0)
        pen_dot = -_dot(v_rel, n)
        fn = k * pen_pos**1.5 * np.clip(1.0 + 1.5 * p.hunt_crossley_s_per_m * pen_dot, 0.0, None)
        v_t = v_rel - _dot(v_rel, n)[:, None] * n
        speed = np.linalg.norm(v_t, axis=-1)
        shear = (p.mu * fn * np.tanh(speed / p.slip_velocity_mps) / np.maximum(speed, 1e-9))[:, None] * v_t
        force_a = -fn[:, None] * n + shear
        # Equal and opposite on b: tau = Ja^T Fa + Jb^T Fb = -Jrel^T Fa.
        tau = -np.einsum("bij,bi->bj", Jrel, force_a)
        grad = np.einsum("bi,bij->bj", n, Jrel)  # d(separation)/dq
        kdiag = (1.5 * k * np.sqrt(pen_pos))[:, None] * grad**2
        return force_a, tau, kdiag, fn, grad

    def _palm(self, state, qdot, tau, kdiag, in_contact, normal_force, taxels, taxel_force, constraints) -> None:
        kin = self.kin
        lo, hi = PALM_CENTER - PALM_HALF_EXTENTS, PALM_CENTER + PALM_HALF_EXTENTS
        for a in range(kin.n_tips):
            centre = state.tip_pos[:, a]
            closest = np.clip(centre, lo, hi)
            delta = closest - centre
            dist = np.linalg.norm(delta, axis=-1)
            pen = kin.tip_radius[a] - dist
            hit = (pen > 0.0) & (dist > 1e-9)  # a centre inside the box is left to the joint limits
            if not np.any(hit):
                continue
            n = delta / np.maximum(dist, 1e-9)[:, None]
            force_a, tau_p, k_p, fn, grad = self._pair_force(
                state, qdot, a, None, closest, n, pen, hit, self.preset.k_palm
            )
            constraints.append((hit, grad))
            tau += tau_p
            kdiag += k_p
            in_contact[:, a] |= hit
            normal_force[:, a] += fn
            if taxel_force is not None:
                taxel_force[:, a] += self.taxel_load(taxels, a, closest, force_a, n)
