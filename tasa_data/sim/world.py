"""One simulated world step: follower targets -> joint settle under contact -> taxel loads and ground truth.

The follower is a compliant PD settle (quasi-static, first order): b qdot = sat(kp (q_cmd - q)) +
tau_contact, so under contact the measured joints lag the command and q_cmd - q carries the contact
force, as on the torque-controlled Allegro. Stepped semi-implicitly (the contact stiffness's diagonal
goes into the denominator) so a 5 ms step stays stable against stiff tips. Everything is batched over
B episodes; the batch generator steps many episodes at once, the rig steps one.

`tasa_data.sim.policy_rollout.rollout(world, policy_fn, steps)` runs a policy at the dataset rate in
this world (no wire).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tasa_data.hand import DEFAULT_PROFILE, HandProfile
from tasa_data.sim.contact import ContactModel
from tasa_data.sim.kinematics import HandKinematics
from tasa_data.sim.presets import SimPreset, get_preset
from tasa_data.sim.sensor import TactileSensor

STREAMS = ("sensor", "operator", "object", "timing")


def episode_rng(seed: int, stream: str) -> np.random.Generator:
    """The random stream `stream` of the episode with this seed (independent of every other stream)."""
    return np.random.default_rng([int(seed), STREAMS.index(stream)])


@dataclass
class Observation:
    """What the rig's sensors would report at one instant, plus the simulator's ground truth (batched)."""

    q: np.ndarray  # (B, n_joints) measured joints (rad)
    qdot: np.ndarray  # (B, n_joints)
    raw: np.ndarray  # (B, tips, taxels, 3) raw counts
    self_counts: np.ndarray  # (B, tips, taxels, 3) noiseless self-touch signal (counts above baseline)
    external_counts: np.ndarray  # (B, tips, taxels, 3) noiseless external (object) signal
    contact: np.ndarray  # (B, tips) bool: tip-tip (or palm) self-contact
    external_contact: np.ndarray  # (B, tips) bool: the tip touches the object
    self_force_n: np.ndarray  # (B, tips) summed self-contact normal load (N)


class World:
    """B parallel simulated rigs: follower joints, self-contact, an optional object task, a tactile sensor."""

    def __init__(
        self,
        batch: int = 1,
        profile: HandProfile = DEFAULT_PROFILE,
        preset: str | SimPreset = "default",
        seeds: Sequence[int] | int = 0,
        task: str = "self_touch",
        conditions: Sequence[dict | None] | None = None,
    ):
        self.profile = profile
        self.preset = get_preset(preset)
        self.seeds = [int(seeds) + i for i in range(batch)] if isinstance(seeds, int) else [int(s) for s in seeds]
        if len(self.seeds) != batch:
            raise ValueError(f"World got {len(self.seeds)} seeds for a batch of {batch}")
        self.batch = batch
        self.kin = HandKinematics(profile, self.preset)
        self.contact = ContactModel(self.kin, self.preset)
        # Independent streams per episode and purpose: an episode never depends on its batch neighbours.
        self.rngs = {name: [episode_rng(s, name) for s in self.seeds] for name in STREAMS}
        self.sensor = TactileSensor(self.rngs["sensor"], profile, self.preset)
        caps = profile.pwm_caps_all[list(profile.active_joint_indices)] / self.preset.pwm_per_nm
        self.torque_cap = caps  # (n_joints,) N m
        self.q = np.tile(profile.home_pose, (batch, 1))
        self.qdot = np.zeros_like(self.q)
        self.q_cmd = self.q.copy()
        self.t = 0.0
        self.task_name = task
        self.objects = None
        if task != "self_touch":
            from tasa_data.sim.objects import ObjectTask

            conds = list(conditions) if conditions is not None else [None] * batch
            if len(conds) != batch:
                raise ValueError(f"World got {len(conds)} conditions for a batch of {batch}")
            self.objects = ObjectTask(task, conds, self.kin, self.contact, self.preset, self.rngs["object"])

    # ----- state -----
    def reset(self, q0: np.ndarray | None = None) -> None:
        """Put every episode at rest at q0 (B, n) or (n,) (default: home, or the task's grasp pose)."""
        if q0 is None:
            q0 = self.objects.initial_pose() if self.objects is not None else self.profile.home_pose
        q0 = np.broadcast_to(np.asarray(q0, dtype=np.float64), self.q.shape)
        self.q = self.profile.clip_to_limits(q0.copy())
        self.qdot = np.zeros_like(self.q)
        self.q_cmd = self.q.copy()
        self.t = 0.0
        if self.objects is not None:
            self.objects.reset(self.kin.fk(self.q))

    def contact_torque(self, q: np.ndarray, qdot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Contact joint torque (B, n) and its stiffness diagonal at joints q moving at qdot (no state change)."""
        st = self.kin.fk(q)
        c = self.contact.evaluate(st, qdot, with_taxels=False)
        tau, kd = c.tau, c.stiffness_diag
        if self.objects is not None:
            t_o, k_o = self.objects.joint_load(st)
            tau, kd = tau + t_o, kd + k_o
        return tau, kd

    def step(self, q_cmd: np.ndarray | None = None, dt: float | None = None) -> None:
        """Advance every episode by one step toward the follower target q_cmd (B, n) or (n,)."""
        p = self.preset
        dt = p.dt_s if dt is None else dt
        if q_cmd is not None:
            self.q_cmd = self.profile.clip_to_limits(np.broadcast_to(q_cmd, self.q.shape))
        st = self.kin.fk(self.q)
        c = self.contact.evaluate(st, self.qdot, with_taxels=False)
        tau_c, kd = c.tau, c.stiffness_diag
        if self.objects is not None:
            self.objects.update(st, dt)
            t_o, k_o = self.objects.joint_load(st)
            tau_c, kd = tau_c + t_o, kd + k_o
        raw_pd = p.kp_nm_per_rad * (self.q_cmd - self.q)
        tau_pd = np.clip(raw_pd, -self.torque_cap, self.torque_cap)
        kp_eff = np.where(np.abs(raw_pd) < self.torque_cap, p.kp_nm_per_rad, 0.0)
        dq = dt * (tau_pd + tau_c) / (p.damping_nms_per_rad + dt * (kp_eff + kd))
        q_new = self.profile.clip_to_limits(self.q + dq)
        self.qdot = (q_new - self.q) / dt
        self.q = q_new
        self.t += dt

    def run(self, q_cmd: np.ndarray, duration_s: float) -> None:
        """Hold target q_cmd for duration_s (whole steps)."""
        for _ in range(max(1, round(duration_s / self.preset.dt_s))):
            self.step(q_cmd)

    def observe(self, sensor_dt: float = 0.0) -> Observation:
        """Sensor readings and ground truth at the current state; advances the sensor drift by sensor_dt."""
        st = self.kin.fk(self.q)
        c = self.contact.evaluate(st, self.qdot, with_taxels=True)
        taxel_force = c.taxel_force
        assert taxel_force is not None  # evaluated with_taxels
        self_counts = self.sensor.noiseless(taxel_force)
        ext_force = np.zeros_like(taxel_force)
        ext_contact = np.zeros_like(c.in_contact)
        if self.objects is not None:
            ext_force, ext_contact = self.objects.taxel_load(st)
        ext_counts = self.sensor.noiseless(ext_force)
        if sensor_dt > 0.0:
            self.sensor.advance(sensor_dt)
        raw = self.sensor.read(taxel_force + ext_force)
        return Observation(
            self.q.copy(), self.qdot.copy(), raw, self_counts, ext_counts, c.in_contact, ext_contact, c.normal_force
        )

    def success(self) -> np.ndarray | None:
        """(B,) bool: the object task's success predicate so far (None for self-touch)."""
        return None if self.objects is None else self.objects.success.copy()
