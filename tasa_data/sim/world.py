"""The simulated world: B independent MuJoCo rigs (`tasa_data.sim.mujoco.MujocoWorld`) stepped side by side.

One world for every user of the simulator: the batch generator (`tasa_data.sim.generate`), the policy
rollouts (`tasa_data.sim.policy_rollout`, `tasa_data.evaluation.rollout`) and, one rig in torque mode, the
simulated rig behind the wire-level fakes (`tasa_data.sim.rig.SimRig`). `World` keeps the batched interface
the generator and the rollouts use (arrays (B, ...)); every episode is its own MuJoCo model and data, so
an episode depends only on its seed, never on its batch neighbours.

In "position" mode (the default, the batch generator's and the rollouts' case) the follower target goes to
MuJoCo's position servos, the stand-in for the hand's host PD loop; in "torque" mode the joint torques come
from outside (the rig: the driver's PD torques over the fake CAN bus).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tasa_data.hand import DEFAULT_PROFILE, HandProfile
from tasa_data.sim.presets import SimPreset, get_preset
from tasa_data.sim.streams import STREAMS, episode_rng

__all__ = ["STREAMS", "Observation", "World", "episode_rng"]


@dataclass
class Observation:
    """What the rig's sensors would report at one instant, plus the simulator's ground truth (batched)."""

    q: np.ndarray  # (B, n_joints) measured joints (rad)
    qdot: np.ndarray  # (B, n_joints)
    raw: np.ndarray  # (B, tips, taxels, 3) raw counts
    self_counts: np.ndarray  # (B, tips, taxels, 3) noiseless self-touch signal (counts above baseline)
    external_counts: np.ndarray  # (B, tips, taxels, 3) noiseless external (object) signal
    contact: np.ndarray  # (B, tips) bool: tip-tip (or palm) self-contact
    external_contact: np.ndarray  # (B, tips) bool: the tip touches the object or its fixture
    self_force_n: np.ndarray  # (B, tips) summed self-contact normal load (N)


class World:
    """B parallel simulated rigs on MuJoCo: follower joints, fingertip contact, an optional object task, taxels."""

    def __init__(
        self,
        batch: int = 1,
        profile: HandProfile = DEFAULT_PROFILE,
        preset: str | SimPreset = "default",
        seeds: Sequence[int] | int = 0,
        task: str = "self_touch",
        conditions: Sequence[dict | None] | None = None,
        mode: str = "position",
        params=None,
    ):
        from tasa_data.sim.mujoco.model import DEFAULT_PARAMS
        from tasa_data.sim.mujoco.world import MujocoWorld

        self.profile = profile
        self.preset = get_preset(preset)
        self.seeds = [int(seeds) + i for i in range(batch)] if isinstance(seeds, int) else [int(s) for s in seeds]
        if len(self.seeds) != batch:
            raise ValueError(f"World got {len(self.seeds)} seeds for a batch of {batch}")
        self.batch = batch
        self.task_name = task
        conds = list(conditions) if conditions is not None else [None] * batch
        if len(conds) != batch:
            raise ValueError(f"World got {len(conds)} conditions for a batch of {batch}")
        self.conditions = conds
        self.rngs = {name: [episode_rng(s, name) for s in self.seeds] for name in STREAMS}
        self.worlds = [
            MujocoWorld(task, c, profile, self.preset, params or DEFAULT_PARAMS, mode=mode, seed=s)  # type: ignore[arg-type]
            for c, s in zip(conds, self.seeds)
        ]
        self.kin = self.worlds[0].kin
        self.has_objects = task != "self_touch"

    # ----- state -----
    @property
    def q(self) -> np.ndarray:
        return np.stack([w.q for w in self.worlds])

    @property
    def qdot(self) -> np.ndarray:
        return np.stack([w.qdot for w in self.worlds])

    @property
    def q_cmd(self) -> np.ndarray:
        """(B, n) the follower target in force."""
        return np.stack([w.q_cmd for w in self.worlds])

    @property
    def t(self) -> float:
        return self.worlds[0].t

    def grasp_command(self) -> np.ndarray:
        """(B, n) the grip's follower target at reset (object tasks): the pinch closed onto the object."""
        return np.stack([w.q_grip for w in self.worlds])

    def reset(self, q0: np.ndarray | None = None) -> None:
        """Put every episode at rest at q0 (B, n) or (n,); default: home, or (object tasks) gripped and settled."""
        for i, w in enumerate(self.worlds):
            w.reset(None if q0 is None else np.broadcast_to(q0, (self.batch, self.profile.n_joints))[i])

    def step(self, q_cmd: np.ndarray | None = None, world_steps: int = 1) -> None:
        """Advance every episode by `world_steps` world steps (preset.dt_s each) toward the follower target q_cmd
        (B, n) or (n,); None keeps the target in force. Object tasks update their state every world step."""
        if q_cmd is not None:
            q_cmd = np.broadcast_to(np.asarray(q_cmd, dtype=np.float64), (self.batch, self.profile.n_joints))
        for i, w in enumerate(self.worlds):
            target = None if q_cmd is None else q_cmd[i]
            if w.spec is None:
                w.step(target, physics_steps=world_steps * w.hand.substeps)
            else:
                for k in range(world_steps):
                    w.step(target if k == 0 else None)

    def run(self, q_cmd: np.ndarray, duration_s: float) -> None:
        """Hold target q_cmd for duration_s (whole steps)."""
        for _ in range(max(1, round(duration_s / self.preset.dt_s))):
            self.step(q_cmd)

    # ----- readout -----
    def free_raw(self) -> np.ndarray:
        """(B, tips, taxels, 3) one raw sensor sample with nothing touching (for the driver's baseline)."""
        zeros = np.zeros((1, *self.profile.tactile_shape))
        return np.stack([w.sensor.read(zeros)[0] for w in self.worlds])

    def observe(self) -> Observation:
        """Sensor readings and ground truth at the current state (the sensor's drift follows simulated time)."""
        obs = [w.observe() for w in self.worlds]
        return Observation(
            np.stack([o.q for o in obs]),
            np.stack([o.qdot for o in obs]),
            np.stack([o.raw for o in obs]),
            np.stack([o.self_counts for o in obs]),
            np.stack([o.external_counts for o in obs]),
            np.stack([o.taxels.self_contact for o in obs]),
            np.stack([o.taxels.external_contact for o in obs]),
            np.stack([o.taxels.self_normal_n for o in obs]),
        )

    def success(self) -> np.ndarray | None:
        """(B,) bool: the object task's success predicate so far (None for self-touch)."""
        return None if not self.has_objects else np.array([w.success for w in self.worlds])
