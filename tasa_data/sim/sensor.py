"""A uSkin-like tactile sensor: taxel loads (N) to raw counts with baseline, gain, drift, noise and dropouts.

Raw counts are what the XELA server sends (unsigned 16-bit per axis): z rests on a per-taxel baseline
(tens of thousands), x and y near mid-scale. The noiseless part (gain * load, no baseline, drift or
noise) is the ground truth a metric's ceiling is computed against; it is in the same units as the
dataset's baseline-subtracted `observation.tactile`.
"""

from __future__ import annotations

import numpy as np

from tasa_data.hand import DEFAULT_PROFILE, HandProfile
from tasa_data.sim.presets import DEFAULT_PRESET, SimPreset

COUNTS_MAX = 65535.0


class TactileSensor:
    """Per-taxel baseline, gain, drift (Ornstein-Uhlenbeck), white noise and whole-tip dropouts; batched (B)."""

    def __init__(
        self,
        rngs: list[np.random.Generator],
        profile: HandProfile = DEFAULT_PROFILE,
        preset: SimPreset = DEFAULT_PRESET,
    ):
        self.profile = profile
        self.preset = preset
        self.rngs = list(rngs)  # one per episode, so an episode never depends on what it is batched with
        shape = (len(self.rngs), *profile.tactile_shape)
        self.shape = shape
        p = preset
        lo, hi = p.baseline_z_range
        base = np.empty(shape)
        g = np.empty(shape)
        g[..., :2] = p.gain_xy_counts_per_n
        g[..., 2] = p.gain_z_counts_per_n
        for i, rng in enumerate(self.rngs):
            base[i, ..., 2] = rng.uniform(lo, hi, size=shape[1:-1])
            base[i, ..., :2] = p.baseline_xy_center + rng.uniform(
                -p.baseline_xy_spread, p.baseline_xy_spread, (*shape[1:-1], 2)
            )
            g[i] *= 1.0 + rng.uniform(-p.gain_spread, p.gain_spread, shape[1:])
        self.baseline = base  # true rest value per taxel and axis (counts)
        self.gain = g
        self.noise_sigma = np.array([p.noise_xy_counts, p.noise_xy_counts, p.noise_z_counts])
        self.drift = np.zeros(shape)

    def _normal(self) -> np.ndarray:
        return np.stack([rng.standard_normal(self.shape[1:]) for rng in self.rngs])

    def noiseless(self, taxel_force: np.ndarray) -> np.ndarray:
        """Counts above baseline for a load (B, tips, taxels, 3) in N: the ground truth signal."""
        return self.gain * taxel_force

    def advance(self, dt: float) -> None:
        """Advance the slow baseline drift by dt seconds (exact OU update)."""
        p = self.preset
        if p.drift_counts_per_sqrt_s <= 0.0:
            return
        a = np.exp(-dt / p.drift_tau_s)
        stat_sigma = p.drift_counts_per_sqrt_s * np.sqrt(p.drift_tau_s / 2.0)
        self.drift = a * self.drift + stat_sigma * np.sqrt(1.0 - a * a) * self._normal()

    def read(self, taxel_force: np.ndarray) -> np.ndarray:
        """Raw counts (B, tips, taxels, 3), float64 holding integers in [0, 65535], for a load in N."""
        raw = self.baseline + self.drift + self.noiseless(taxel_force)
        raw = raw + self.noise_sigma * self._normal()
        raw = np.clip(np.rint(raw), 0.0, COUNTS_MAX)
        if self.preset.dropout_rate > 0.0:
            drop = np.stack([rng.random(self.shape[1]) for rng in self.rngs]) < self.preset.dropout_rate
            raw[drop] = 0.0
        return raw
