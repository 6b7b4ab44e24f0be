"""Sampling a simulated `World` at the dataset rate into the dataset contract's frames and the ground truth.

Shared by the batch generator (`tasa_data.sim.generate`, the operator drives the world) and the policy
rollout (`tasa_data.sim.policy_rollout`, a policy drives it). Each tick records the measured joints, the
baseline-subtracted taxels, the action (by default the follower target in force, `world.q_cmd`; a DART
demonstration records the expert's clean command instead, and the executed target goes to the ground truth
as `executed_action`) and the timing columns.
"""

from __future__ import annotations

import numpy as np

from tasa_data.hand import timing_key
from tasa_data.sim.world import Observation, World

# Simulated sample ages at a tick (ns, uniform 0..max): a stamp model only, values are taken at the tick.
_SAMPLE_AGE_MAX_NS = {"follower": 3_000_000, "tactile": 10_000_000, "action": 10_000_000, "leader": 2_000_000}
_BASELINE_SAMPLES = 20


class EpisodeRecorder:
    """Samples a `World` at the dataset rate into per-episode frame and ground-truth arrays."""

    def __init__(self, world: World, fps: float):
        self.world = world
        self.fps = fps
        self.period_ns = round(1e9 / fps)
        prof = world.profile
        # The XELA driver's baseline: an average of raw samples with the fingers free.
        self.baseline = np.mean([world.free_raw() for _ in range(_BASELINE_SAMPLES)], axis=0)
        self._rows: dict[str, list[np.ndarray]] = {}
        self.k = 0
        self.last_tactile = np.zeros((world.batch, prof.n_tactile), dtype=np.float32)

    def _put(self, key: str, value: np.ndarray) -> None:
        self._rows.setdefault(key, []).append(value)

    def tick(self, action: np.ndarray | None = None) -> Observation:
        """Record one frame at the current world state; returns the world's observation.

        action (B, n): the label to record as `action` (a DART demonstration's clean expert command); the
        target in force is then kept as ground truth `executed_action`. Default: the target in force.
        """
        w, B = self.world, self.world.batch
        obs = w.observe()
        tactile = (obs.raw - self.baseline).reshape(B, -1).astype(np.float32)
        self.last_tactile = tactile
        self._put("observation.state", obs.q.astype(np.float32))
        self._put("observation.tactile", tactile)
        in_force = w.q_cmd.astype(np.float32)
        if action is None:
            self._put("action", in_force)
        else:
            self._put("action", np.asarray(action, dtype=np.float32).reshape(B, -1))
            self._put("executed_action", in_force)
        tick_ns = self.k * self.period_ns
        self._put(timing_key("tick"), np.full((B, 1), tick_ns, dtype=np.int64))
        for stream, age in _SAMPLE_AGE_MAX_NS.items():
            ages = np.array([int(r.integers(0, age)) for r in w.rngs["timing"]], dtype=np.int64)
            self._put(timing_key(stream), (tick_ns - ages)[:, None])
        self._put("contact", obs.contact.copy())
        self._put("external_contact", obs.external_contact.copy())
        self._put("self_force", obs.self_counts.reshape(B, -1).astype(np.float32))
        self._put("external_force", obs.external_counts.reshape(B, -1).astype(np.float32))
        self._put("self_force_n", obs.self_force_n.astype(np.float32))
        self.k += 1
        return obs

    def finish(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Frames and ground truth, each key (B, T, ...); ground truth also holds `baseline` (B, n_tactile)."""
        timing = tuple(timing_key(s) for s in ("tick", *_SAMPLE_AGE_MAX_NS))
        frame_keys = ("observation.state", "observation.tactile", "action", *timing)
        stacked = {k: np.stack(v, axis=1) for k, v in self._rows.items()}
        frames = {k: stacked[k] for k in frame_keys}
        gt = {k: v for k, v in stacked.items() if k not in frames}
        gt["baseline"] = self.baseline.reshape(self.world.batch, -1).astype(np.float32)
        return frames, gt
