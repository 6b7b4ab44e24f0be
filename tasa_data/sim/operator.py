"""The simulated operator: a person moving the leader, as a follower-joint command trajectory.

Uniformly random joints make the tips touch in only ~1.5 % of poses, so the operator aims for pinches
from a repertoire: free motion between open poses, pinches (approach, press, hold with tremor, an
optional slide or rub along the other tip, release) and grazes (a pass that barely touches). Every
movement is a minimum-jerk blend between key poses; physiological tremor and a slow postural wander are
added on top. Deterministic from a seed. The trajectory is sampled at the teleop rate (`command_hz`):
in the rig it drives the fake leader through the leader calibration's `follower_to_counts`; in the
batch generator it is the follower target directly.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from tasa_data.hand import DEFAULT_PROFILE, HandProfile
from tasa_data.sim.contact import closest_points_segments
from tasa_data.sim.kinematics import HandKinematics
from tasa_data.sim.presets import DEFAULT_PRESET, SimPreset

# Free and pinch poses are drawn from this fraction band of each joint's range (avoids hard stops).
_POSE_BAND = (0.08, 0.85)
_LIBRARY_SEED = 20240917


def separation(kin: HandKinematics, q: np.ndarray, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
    """Surface separation of tips a and b (B,) (negative: interpenetration) and its gradient d/dq (B, n)."""
    st = kin.fk(q)
    ca, cb = closest_points_segments(st.cap_a[:, a], st.cap_b[:, a], st.cap_a[:, b], st.cap_b[:, b])
    delta = cb - ca
    dist = np.linalg.norm(delta, axis=-1)
    n = delta / np.maximum(dist, 1e-9)[:, None]
    Ja = kin.point_jacobian(st, a, ca)
    Jb = kin.point_jacobian(st, b, cb)
    grad = np.einsum("bi,bij->bj", n, Jb - Ja)
    return dist - kin.tip_radius[a] - kin.tip_radius[b], grad


def project_to_separation(
    kin: HandKinematics, q: np.ndarray, a: int, b: int, target: float | np.ndarray, iters: int = 8
) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton: move q (B, n) minimally so tips a, b sit at `target` separation; returns (q, residual)."""
    q = np.atleast_2d(np.array(q, dtype=np.float64))
    lim = kin.profile.joint_limits
    for _ in range(iters):
        sep, g = separation(kin, q, a, b)
        step = ((sep - target) / np.maximum(np.sum(g * g, axis=-1), 1e-9))[:, None] * g
        q = np.clip(q - step, lim[:, 0], lim[:, 1])
    sep, _ = separation(kin, q, a, b)
    return q, sep - target


def _pad_facing(kin: HandKinematics, q: np.ndarray, a: int, b: int) -> np.ndarray:
    """How squarely the contact of tips a, b lands on both taxel patches (0..1, min over the two tips)."""
    st = kin.fk(q)
    ca, cb = closest_points_segments(st.cap_a[:, a], st.cap_b[:, a], st.cap_a[:, b], st.cap_b[:, b])
    n = cb - ca
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-9)
    pad_center = kin.taxel_normal_local.mean(axis=0)
    pad_center /= np.linalg.norm(pad_center)
    fa = np.einsum("bij,j,bi->b", st.tip_rot[:, a], pad_center, n)
    fb = np.einsum("bij,j,bi->b", st.tip_rot[:, b], pad_center, -n)
    return np.minimum(fa, fb)


def tip_pairs(profile: HandProfile) -> list[tuple[int, int]]:
    """Pinch pairs: the thumb with every other active finger (any pair when no thumb is active)."""
    names = profile.active_fingers
    if "thumb" in names and len(names) > 1:
        t = names.index("thumb")
        return [(i, t) for i in range(len(names)) if i != t]
    return [(i, j) for i in range(len(names)) for j in range(i + 1, len(names))]


@lru_cache(maxsize=8)
def pinch_library(profile: HandProfile, preset: SimPreset) -> dict[tuple[int, int], np.ndarray]:
    """Touching pad-to-pad poses per tip pair (K, n_joints), found once by projection from random poses."""
    kin = HandKinematics(profile, preset)
    lim = profile.joint_limits
    rng = np.random.default_rng(_LIBRARY_SEED)
    lo = lim[:, 0] + _POSE_BAND[0] * (lim[:, 1] - lim[:, 0])
    hi = lim[:, 0] + _POSE_BAND[1] * (lim[:, 1] - lim[:, 0])
    out: dict[tuple[int, int], np.ndarray] = {}
    for a, b in tip_pairs(profile):
        found: list[np.ndarray] = []
        for _ in range(20):
            q = rng.uniform(lo, hi, size=(2000, profile.n_joints))
            sep, _ = separation(kin, q, a, b)
            q = q[sep < 0.03]
            if len(q) == 0:
                continue
            q, res = project_to_separation(kin, q, a, b, 0.0, iters=12)
            ok = (np.abs(res) < 2e-4) & (_pad_facing(kin, q, a, b) > 0.55)
            found.extend(q[ok])
            if len(found) >= preset.pinch_poses:
                break
        if not found:
            raise RuntimeError(f"no pinch pose found for tips {a} and {b}: check the kinematics tables")
        out[(a, b)] = np.asarray(found[: preset.pinch_poses])
    return out


def min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def render_keyframes(times: list[float], poses: list[np.ndarray], rate_hz: float, duration_s: float) -> np.ndarray:
    """Sample a minimum-jerk blend through key poses at rate_hz for duration_s: (K, n_joints)."""
    t = np.arange(round(duration_s * rate_hz)) / rate_hz
    times_arr = np.asarray(times)
    poses_arr = np.asarray(poses)
    idx = np.clip(np.searchsorted(times_arr, t, side="right") - 1, 0, len(times_arr) - 1)
    nxt = np.minimum(idx + 1, len(times_arr) - 1)
    span = np.maximum(times_arr[nxt] - times_arr[idx], 1e-9)
    s = min_jerk((t - times_arr[idx]) / span)
    s = np.where(nxt == idx, 0.0, s)
    return poses_arr[idx] + s[:, None] * (poses_arr[nxt] - poses_arr[idx])


def tremor(rng: np.random.Generator, n_samples: int, n_joints: int, rate_hz: float, preset: SimPreset) -> np.ndarray:
    """Tremor (two sinusoids per joint) plus an OU postural wander: (n_samples, n_joints) rad."""
    t = np.arange(n_samples)[:, None] / rate_hz
    out = np.zeros((n_samples, n_joints))
    for _ in range(2):
        f = rng.uniform(*preset.tremor_hz, size=n_joints)
        ph = rng.uniform(0, 2 * np.pi, size=n_joints)
        amp = preset.tremor_amp_rad * rng.uniform(0.3, 1.0, size=n_joints) / np.sqrt(2.0)
        out += amp * np.sin(2 * np.pi * f * t + ph)
    # Wander: white noise low-passed twice (smooth like a hand, unlike a raw OU path), scaled to its sigma.
    a = np.exp(-1.0 / (rate_hz * preset.wander_tau_s))
    x = rng.standard_normal((n_samples, n_joints))
    for _ in range(2):
        x = _lowpass(x, a)
    sd = np.sqrt((1 - a) ** 4 / np.maximum(1e-12, 1 - a * a) ** 3 * (1 + a * a))  # stationary sd of 2x filtered
    return out + preset.wander_sigma_rad * x / max(sd, 1e-12)


def _lowpass(x: np.ndarray, a: float) -> np.ndarray:
    from scipy.signal import lfilter

    return lfilter([1.0 - a], [1.0, -a], x, axis=0)


class Operator:
    """A person at the leader: plans self-touch episodes (pinch / rub / graze / free) from a seed."""

    def __init__(
        self,
        profile: HandProfile = DEFAULT_PROFILE,
        preset: SimPreset = DEFAULT_PRESET,
        seed: int | np.random.Generator = 0,
    ):
        self.profile = profile
        self.preset = preset
        self.kin = HandKinematics(profile, preset)
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.library = pinch_library(profile, preset)
        self.pairs = tip_pairs(profile)
        lim = profile.joint_limits
        self._lo = lim[:, 0] + _POSE_BAND[0] * (lim[:, 1] - lim[:, 0])
        self._hi = lim[:, 0] + _POSE_BAND[1] * (lim[:, 1] - lim[:, 0])
        self.trajectory: np.ndarray | None = None

    # ----- poses -----
    def free_pose(self) -> np.ndarray:
        """A random open pose: every tip pair at least `open_gap_m` apart."""
        for _ in range(50):
            q = self.rng.uniform(self._lo, self._hi, size=(16, self.profile.n_joints))
            ok = np.ones(len(q), dtype=bool)
            for a, b in self.pairs:
                sep, _ = separation(self.kin, q, a, b)
                ok &= sep > self.preset.open_gap_m
            if np.any(ok):
                return q[np.argmax(ok)]
        return self.profile.home_pose.copy()

    def _offset(self, q: np.ndarray, pair: tuple[int, int], delta_sep: float) -> np.ndarray:
        """q moved along the separation gradient by delta_sep metres (negative presses into the other tip)."""
        _sep, g = separation(self.kin, q[None], *pair)
        step = g[0] * delta_sep / max(float(g[0] @ g[0]), 1e-9)
        return self.profile.clip_to_limits(q + step)

    def _slide_target(self, q_touch: np.ndarray, pair: tuple[int, int]) -> np.ndarray:
        _, g = separation(self.kin, q_touch[None], *pair)
        d = self.rng.standard_normal(q_touch.shape)
        g0 = g[0] / max(np.linalg.norm(g[0]), 1e-9)
        d -= (d @ g0) * g0
        d *= self.rng.uniform(0.08, 0.2) / max(float(np.linalg.norm(d)), 1e-9)
        q2, _ = project_to_separation(self.kin, q_touch + d, *pair, 0.0, iters=6)
        return q2[0]

    # ----- episode -----
    def plan(self, duration_s: float, start: np.ndarray | None = None) -> np.ndarray:
        """A self-touch episode: (K, n_joints) follower targets at `command_hz`, starting open and still."""
        p, rng = self.preset, self.rng
        q = self.free_pose() if start is None else np.asarray(start, dtype=np.float64)
        times, poses = [0.0, p.start_open_s], [q, q]
        t = p.start_open_s

        def go(pose: np.ndarray, dur: float) -> None:
            nonlocal t
            t += dur
            times.append(t)
            poses.append(pose)

        while t < duration_s:
            r = rng.random()
            move = lambda: rng.uniform(*p.move_s)  # noqa: E731
            if r < p.pinch_share + p.graze_share:
                pair = self.pairs[rng.integers(len(self.pairs))]
                lib = self.library[pair]
                q_touch = lib[rng.integers(len(lib))].copy()
                others = [c for f in range(self.kin.n_tips) if f not in pair for c in self.kin.finger_cols[f]]
                q_touch[others] = poses[-1][others]
                q_pre = self._offset(q_touch, pair, rng.uniform(0.006, 0.015))
                go(q_pre, move())
                if r < p.pinch_share:
                    depth = rng.uniform(*p.press_depth_m)
                    go(self._offset(q_touch, pair, -depth), rng.uniform(0.25, 0.7))
                    go(poses[-1], rng.uniform(*p.hold_s))
                    if rng.random() < p.slide_prob:
                        q_b = self._offset(self._slide_target(q_touch, pair), pair, -depth)
                        q_a = poses[-1]
                        for k in range(int(rng.integers(1, 4))):
                            go(q_b if k % 2 == 0 else q_a, rng.uniform(0.5, 1.4))
                        go(poses[-1], rng.uniform(0.2, 1.0))
                else:  # graze: a shallow touch that slides on and leaves
                    go(self._offset(q_touch, pair, -rng.uniform(0.0, 0.003)), rng.uniform(0.3, 0.6))
                    go(self._offset(self._slide_target(q_touch, pair), pair, -rng.uniform(0.0, 0.002)), move())
                go(self._offset(poses[-1], pair, rng.uniform(0.01, 0.02)), move())
            else:
                go(self.free_pose(), move())
                go(poses[-1], rng.uniform(*p.free_s))
        base = render_keyframes(times, poses, p.command_hz, duration_s)
        traj = base + tremor(rng, len(base), self.profile.n_joints, p.command_hz, p)
        self.trajectory = self.profile.clip_to_limits(traj)
        return self.trajectory

    def command(self, t_s: float) -> np.ndarray:
        """The planned follower target at time t_s since the episode start (held at the ends)."""
        if self.trajectory is None:
            raise RuntimeError("Operator.command() before plan(): plan an episode first")
        k = int(np.clip(t_s * self.preset.command_hz, 0, len(self.trajectory) - 1))
        return self.trajectory[k]
