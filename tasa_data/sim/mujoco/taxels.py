"""Taxel loads from MuJoCo's contacts: every contact on a fingertip spread over the profile's taxel layout.

For each contact that involves an active fingertip geom, `mj_contactForce` gives the normal and friction
force in the contact frame; rotated to world and signed for the tip (MuJoCo's contact normal points from
geom1 to geom2 and the force acts on geom2), it is spread over that tip's taxels with the same Gaussian,
facing-weighted kernel (`contact.TaxelKernel.taxel_load`, sigma from the preset), at the
taxel positions and sensor axes of `kinematics.taxel_surface` (the profile's layout wrapped around the tip
at the preset's pitch, relative to the distal frame), placed by the tip site's pose. The patch is centred
per finger where index-thumb pinches land in this model (`MujocoParams.taxel_patch_centres_deg`): the
layout is wrapped about the polar centre and turned about the tip axis by the azimuth. Output per tip and
taxel: (x lateral, y toward the tip, z compression) in N.

Ground truth is split by what the tip touches: self-touch (another fingertip, or the palm) and external
(an object or a fixture). The uSkin-like counts model (`tasa_data.sim.sensor.TactileSensor`) goes on top.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from tasa_data.sim.contact import TaxelKernel
from tasa_data.sim.kinematics import TIP_RADIUS_M, HandKinematics, taxel_surface
from tasa_data.sim.mujoco.model import HandModel, patch_centre_deg


def tip_taxel_geometry(hand: HandModel) -> np.ndarray:
    """(tips, 4, taxels, 3): taxel centres, normals, x and y axes in each tip frame (origin: tip centre)."""
    layout = hand.profile.fingertips[0].layout_array()
    out = []
    for finger in hand.profile.active_fingers:
        polar, azimuth = patch_centre_deg(hand.params, finger)
        parts = taxel_surface(layout, hand.preset.taxel_pitch_m, polar, TIP_RADIUS_M)
        c, s = np.cos(np.deg2rad(azimuth)), np.sin(np.deg2rad(azimuth))
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        out.append(np.stack([a @ Rz.T for a in parts]))
    return np.stack(out)


@dataclass
class TaxelFrame:
    """Noiseless taxel loads and contact ground truth at one instant (tips in profile order)."""

    self_force: np.ndarray  # (tips, taxels, 3) N, sensor axes, from tip-tip (and tip-palm) contact
    external_force: np.ndarray  # (tips, taxels, 3) N, from objects and fixtures
    self_contact: np.ndarray  # (tips,) bool
    external_contact: np.ndarray  # (tips,) bool
    self_normal_n: np.ndarray  # (tips,) summed self-contact normal load (N)
    external_normal_n: np.ndarray  # (tips,) summed external normal load (N)

    @property
    def total_force(self) -> np.ndarray:
        return self.self_force + self.external_force


class TaxelReadout:
    """Reads a `TaxelFrame` from an `MjData` of a `HandModel` (call after mj_step / mj_forward)."""

    def __init__(self, hand: HandModel):
        self.hand = hand
        self.kin = HandKinematics(hand.profile, hand.preset)
        self.contact = TaxelKernel(hand.preset)
        self.n_tips = hand.profile.n_tips
        self.n_taxels = hand.profile.taxels_per_tip
        self._local = tip_taxel_geometry(hand)  # (tips, 4, taxels, 3) in the tip frames
        self._f6 = np.zeros(6)

    def taxels_world(self, data: mujoco.MjData) -> np.ndarray:
        """(4, tips, taxels, 3): world taxel centres, normals, x and y axes from the tip sites' poses."""
        ids = self.hand.tip_site_ids
        R = data.site_xmat[ids].reshape(-1, 3, 3)
        out = np.einsum("tij,takj->atki", R, self._local)
        out[0] += data.site_xpos[ids][:, None, :]
        return out

    def tip_contacts(self, data: mujoco.MjData) -> tuple[np.ndarray, ...]:
        """Per fingertip-contact side: tip (n,), is_self (n,), point (n, 3), force on the tip (n, 3), the tip's
        outward normal (n, 3), world frame."""
        n = data.ncon
        empty = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool), *(np.zeros((0, 3)) for _ in range(3)))
        if n == 0:
            return empty
        geom = np.asarray(data.contact.geom[:n])
        tip = self.hand.geom_tip[geom]  # (n, 2)
        rows = np.flatnonzero((tip >= 0).any(axis=1))
        if rows.size == 0:
            return empty
        force_local = np.zeros((rows.size, 3))
        for k, i in enumerate(rows):
            mujoco.mj_contactForce(self.hand.model, data, int(i), self._f6)
            force_local[k] = self._f6[:3]
        frame = np.asarray(data.contact.frame[rows]).reshape(-1, 3, 3)  # rows: normal, tangent 1, tangent 2
        f_on_2 = np.einsum("nji,nj->ni", frame, force_local)  # world force on geom2 (normal: geom1 -> geom2)
        normal = frame[:, 0]
        is_self = ~self.hand.geom_is_scene[geom[rows]].any(axis=1)  # the other geom is part of the hand
        point = np.asarray(data.contact.pos[rows])
        sides = [(0, -1.0), (1, 1.0)]  # geom1 gets -F and faces +n; geom2 gets +F and faces -n
        keep = [tip[rows, side] >= 0 for side, _ in sides]
        return (
            np.concatenate([tip[rows, side][k] for (side, _), k in zip(sides, keep)]),
            np.concatenate([is_self[k] for k in keep]),
            np.concatenate([point[k] for k in keep]),
            np.concatenate([sign * f_on_2[k] for (_, sign), k in zip(sides, keep)]),
            np.concatenate([-sign * normal[k] for (_, sign), k in zip(sides, keep)]),
        )

    def read(self, data: mujoco.MjData) -> TaxelFrame:
        """Taxel loads (N) and contact ground truth from the current contacts of `data`."""
        T, K = self.n_tips, self.n_taxels
        self_f = np.zeros((T, K, 3))
        ext_f = np.zeros((T, K, 3))
        self_c = np.zeros(T, dtype=bool)
        ext_c = np.zeros(T, dtype=bool)
        self_n = np.zeros(T)
        ext_n = np.zeros(T)
        tips, selfs, points, forces, outwards = self.tip_contacts(data)
        if tips.size:
            world = self.taxels_world(data)  # (4, tips, taxels, 3)
            per = tuple(world[a][tips][:, None] for a in range(4))  # each (n, 1, taxels, 3)
            load = self.contact.taxel_load(per, 0, points, forces, outwards)  # (n, taxels, 3)
            fn = np.clip(-np.einsum("ni,ni->n", forces, outwards), 0.0, None)  # compression along the normal
            for mask, f, n, c in ((selfs, self_f, self_n, self_c), (~selfs, ext_f, ext_n, ext_c)):
                np.add.at(f, tips[mask], load[mask])
                np.add.at(n, tips[mask], fn[mask])
                c[tips[mask & (fn > 0.0)]] = True
        return TaxelFrame(self_f, ext_f, self_c, ext_c, self_n, ext_n)
