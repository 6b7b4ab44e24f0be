"""The simulated TaSA rig on MuJoCo: the left Allegro from the hand profile, taxels from contacts, objects.

- `model`: the MJCF (palm box, link and fingertip capsules, joints and limits from the profile, position
  servos or torque motors) and `MujocoParams`, every constant the profile and the preset do not fix;
  silicone pads as a calibrated contact stiffness (N/m), elliptic friction cones.
- `taxels`: per-taxel (x, y, z) loads from MuJoCo's contact forces on the fingertips, split into self-touch
  and external ground truth; the uSkin counts model of `tasa_data.sim.sensor` goes on top.
- `objects`: pencil lead + pencil, coin + slot, clip + sheet as free bodies held only by friction; placement
  per condition; success predicates on the world's state.
- `world`: `MujocoWorld`, one rig stepped at the preset's world rate, position or torque mode.

Not yet wired into `SimRig` or `tasa-sim generate` (which still run the kinematic world of `tasa_data.sim`).
Importing this package needs the `mujoco` wheel; `import tasa_data.sim` does not import it.
"""

from tasa_data.sim.mujoco.model import DEFAULT_PARAMS, HandModel, MujocoParams, build_mjcf
from tasa_data.sim.mujoco.objects import DEFAULT_OBJECT_PARAMS, ObjectParams
from tasa_data.sim.mujoco.taxels import TaxelFrame, TaxelReadout
from tasa_data.sim.mujoco.world import MjObservation, MujocoWorld

__all__ = [
    "DEFAULT_OBJECT_PARAMS",
    "DEFAULT_PARAMS",
    "HandModel",
    "MjObservation",
    "MujocoParams",
    "MujocoWorld",
    "ObjectParams",
    "TaxelFrame",
    "TaxelReadout",
    "build_mjcf",
]
