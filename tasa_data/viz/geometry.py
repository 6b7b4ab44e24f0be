"""Where the taxels are in 3-D: the seam through which forward kinematics reaches the Rerun logger.

viz/ imports no kinematics: the CLI layer passes a `TaxelFrames` function (built from
tasa_data.sim.kinematics, or from precomputed tip frames) that maps measured joints to each taxel's
position and orientation. Without one the logger uses `flat_taxel_frames`: each fingertip's layout laid
flat in its own patch, normals up, so the force arrows still show direction and size.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from tasa_data.hand import HandProfile

# q (n_joints,) -> (positions (tips, taxels, 3) in m, rotations (tips, taxels, 3, 3) taxel frame -> world)
TaxelFrames = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
# q (n_joints,) -> {finger: (points, 3)}: joint origins from base to tip, drawn as line strips
FingerChains = Callable[[np.ndarray], dict[str, np.ndarray]]


def flat_taxel_frames(profile: HandProfile, pitch_m: float = 0.003, gap_m: float = 0.01) -> TaxelFrames:
    """A stand-in for FK: the tips' taxel layouts side by side in the x-y plane, taxel z along world z."""
    layout = profile.fingertips[0].layout_array() * pitch_m
    width = float(np.ptp(layout[:, 0])) + gap_m
    pos = np.zeros((profile.n_tips, profile.taxels_per_tip, 3))
    for i in range(profile.n_tips):
        pos[i, :, 0] = layout[:, 0] + i * width
        pos[i, :, 1] = layout[:, 1]
    rot = np.broadcast_to(np.eye(3), (profile.n_tips, profile.taxels_per_tip, 3, 3)).copy()

    def frames(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return pos, rot

    return frames
