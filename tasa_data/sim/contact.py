"""Fingertip geometry helpers of the simulated rig: closest points of capsule axes, and the taxel kernel.

The contact itself is MuJoCo's (`tasa_data.sim.mujoco`): this module keeps what the MuJoCo world and the
operator share. `closest_points_segments` gives the closest points of two segments (the operator's
separation of two fingertip capsules). `TaxelKernel.taxel_load` spreads a load at a point over the taxels of
a tip by a Gaussian of the distance (sigma from the preset) weighted by how squarely each taxel faces the
contact, scaled so a load over a dense field of taxels sums to the load; a contact away from the taxel
patch (the back of the finger) therefore reads little. Batched over leading axes.
"""

from __future__ import annotations

import numpy as np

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


class TaxelKernel:
    """Spreads contact loads over a fingertip's taxels (Gaussian in distance, weighted by facing)."""

    def __init__(self, preset: SimPreset):
        self.preset = preset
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
