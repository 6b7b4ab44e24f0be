"""Self-touch prediction metrics: Pearson r on self-contact segments, bootstrap intervals, error channel.

Definitions (the paper leaves them open; docs/evaluation.md restates them):
- the *average force* of a fingertip at a frame is the mean over its taxels of the force magnitude
  |(Fx, Fy, Fz)| in a.u. (baseline-subtracted counts): the trace of the paper's self-touch figure;
- the *error channel* is E = RT - Self per channel; its trace is the average magnitude of E per tip,
  so it is zero exactly when the prediction matches every taxel;
- r is Pearson's correlation between RT and Self over the self-contact frames of all episodes pooled,
  three ways per tip: the summed-force trace (sum of taxel magnitudes), all channels of the tip
  (taxels x axes pooled), and the Fz channels only;
- intervals are percentile bootstraps that resample whole contact segments (frames inside a segment
  are strongly correlated, so resampling frames would make the intervals far too narrow).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tasa_data.hand import AXES, HandProfile

Segment = tuple[int, int]  # [start, stop) frame indices


class MetricsInputError(ValueError):
    """Arrays passed to a metric have the wrong shape for the hand profile."""


def _tip_view(tactile: np.ndarray, profile: HandProfile) -> np.ndarray:
    """(T, n_tactile) -> (T, tips, taxels, axes) without copying."""
    tactile = np.asarray(tactile, dtype=np.float64)
    if tactile.ndim != 2 or tactile.shape[1] != profile.n_tactile:
        raise MetricsInputError(
            f"tactile array has shape {tactile.shape}, expected (frames, {profile.n_tactile}) for fingertips "
            f"{', '.join(profile.tip_names)}: check the dataset's observation.tactile and the hand profile"
        )
    return tactile.reshape(tactile.shape[0], *profile.tactile_shape)


def taxel_magnitudes(tactile: np.ndarray, profile: HandProfile) -> np.ndarray:
    """(T, tips, taxels): force magnitude of every taxel."""
    return np.linalg.norm(_tip_view(tactile, profile), axis=-1)


def average_force(tactile: np.ndarray, profile: HandProfile) -> np.ndarray:
    """(T, tips): mean taxel force magnitude per fingertip, in a.u. (the paper figure's trace)."""
    return taxel_magnitudes(tactile, profile).mean(axis=-1)


def summed_force(tactile: np.ndarray, profile: HandProfile) -> np.ndarray:
    """(T, tips): summed taxel force magnitude per fingertip."""
    return taxel_magnitudes(tactile, profile).sum(axis=-1)


def error_channel(rt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """E = RT - Self, channel by channel (the input of the rt_ext motion variant)."""
    rt = np.asarray(rt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    if rt.shape != pred.shape:
        raise MetricsInputError(f"raw tactile {rt.shape} and prediction {pred.shape} differ in shape")
    return rt - pred


def pearson_r(x: np.ndarray, y: np.ndarray) -> float:
    """Pearson correlation of two equally long arrays (flattened); nan when either is constant or empty."""
    x = np.asarray(x, dtype=np.float64).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    if x.shape != y.shape:
        raise MetricsInputError(f"pearson_r needs equal sizes, got {x.size} and {y.size}")
    if x.size < 2:
        return float("nan")
    xc = x - x.mean()
    yc = y - y.mean()
    den = np.sqrt((xc * xc).sum() * (yc * yc).sum())
    return float((xc * yc).sum() / den) if den > 0 else float("nan")


# ----------------------------------------------------------------------------- segments


def segments_from_mask(mask: np.ndarray) -> list[Segment]:
    """Runs of True in a 1-D boolean mask as [start, stop) pairs."""
    m = np.asarray(mask, dtype=bool).ravel()
    if m.size == 0:
        return []
    edges = np.diff(np.concatenate(([0], m.astype(np.int8), [0])))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1)
    return [(int(a), int(b)) for a, b in zip(starts, stops)]


def clean_mask(mask: np.ndarray, min_len: int = 3, max_gap: int = 1) -> np.ndarray:
    """Close gaps of at most `max_gap` frames inside contact, then drop contact runs shorter than `min_len`.

    One noisy frame below threshold in the middle of a pinch should not split it, and a single frame
    above threshold is noise, not a contact.
    """
    m = np.asarray(mask, dtype=bool).ravel().copy()
    if max_gap > 0:
        for a, b in segments_from_mask(~m):
            if a > 0 and b < m.size and b - a <= max_gap:
                m[a:b] = True
    for a, b in segments_from_mask(m):
        if b - a < min_len:
            m[a:b] = False
    return m


def noise_threshold(trace: np.ndarray, quantile: float = 0.3, k: float = 6.0, floor: float = 0.0) -> float:
    """Contact threshold for an average-force trace: the quiet frames' median plus k robust sigmas.

    The quiet frames are those at or below the `quantile` of the trace; pooling several episodes gives
    more of them. Pass a threshold explicitly when an episode is in contact nearly all the time.
    """
    t = np.asarray(trace, dtype=np.float64).ravel()
    t = t[np.isfinite(t)]
    if t.size == 0:
        return float(floor)
    quiet = t[t <= np.quantile(t, quantile)]
    med = float(np.median(quiet))
    sigma = 1.4826 * float(np.median(np.abs(quiet - med)))
    # A perfectly clean (noise-free) trace has sigma 0: use a small fraction of the range instead.
    if sigma == 0.0:
        sigma = 0.01 * float(t.max() - t.min())
    return max(float(floor), med + k * sigma)


def contact_mask_from_data(
    tactile: np.ndarray,
    profile: HandProfile,
    threshold: float | Sequence[float] | None = None,
    min_len: int = 3,
    max_gap: int = 1,
) -> np.ndarray:
    """(T, tips) self-contact mask from the raw tactile data: average force above a threshold per tip."""
    trace = average_force(tactile, profile)
    if threshold is None:
        thr = np.array([noise_threshold(trace[:, i]) for i in range(profile.n_tips)])
    else:
        thr = np.broadcast_to(np.asarray(threshold, dtype=np.float64), (profile.n_tips,))
    raw = trace > thr[None, :]
    return np.stack([clean_mask(raw[:, i], min_len, max_gap) for i in range(profile.n_tips)], axis=1)


def contact_mask_from_ground_truth(
    ground_truth: dict[str, np.ndarray], profile: HandProfile, n_frames: int, force_eps: float = 1e-6
) -> np.ndarray:
    """(T, tips) self-contact mask from the simulator's ground truth.

    Accepts `self_contact` or `contact` flags shaped (T,) (one flag for the index-thumb contact, shared
    by both tips) or (T, tips), or else the noiseless `self_force` (T, n_tactile), non-zero on contact.
    """
    for key in ("self_contact", "contact"):
        if key in ground_truth:
            flags = np.asarray(ground_truth[key]).astype(bool)
            if flags.ndim == 1:
                flags = np.repeat(flags[:, None], profile.n_tips, axis=1)
            if flags.ndim != 2 or flags.shape[1] != profile.n_tips:
                # Extra columns (e.g. external contact) come after the tips; a mismatch is an error.
                if flags.ndim == 2 and flags.shape[1] > profile.n_tips:
                    flags = flags[:, : profile.n_tips]
                else:
                    raise MetricsInputError(
                        f"ground truth {key!r} has shape {flags.shape}, expected ({n_frames},) or "
                        f"({n_frames}, {profile.n_tips}): check the simulator's ground-truth file"
                    )
            break
    else:
        if "self_force" not in ground_truth:
            raise MetricsInputError(
                f"ground truth has none of self_contact, contact, self_force (keys: {sorted(ground_truth)})"
            )
        flags = average_force(np.asarray(ground_truth["self_force"]), profile) > force_eps
    if flags.shape[0] != n_frames:
        raise MetricsInputError(
            f"ground truth covers {flags.shape[0]} frames but the episode has {n_frames}: "
            "was it saved for another episode?"
        )
    return flags


# ----------------------------------------------------------------------------- r with bootstrap

_STAT_COLUMNS = 6  # n, sum x, sum y, sum x^2, sum y^2, sum xy


def _segment_stats(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    x = x.ravel()
    y = y.ravel()
    return np.array([x.size, x.sum(), y.sum(), (x * x).sum(), (y * y).sum(), (x * y).sum()], dtype=np.float64)


def _r_from_stats(s: np.ndarray) -> np.ndarray:
    """Pearson r from summed sufficient statistics (..., 6)."""
    n, sx, sy, sxx, syy, sxy = np.moveaxis(s, -1, 0)
    cov = n * sxy - sx * sy
    var = (n * sxx - sx * sx) * (n * syy - sy * sy)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(var > 0, cov / np.sqrt(np.where(var > 0, var, 1.0)), np.nan)
    return r


@dataclass(frozen=True)
class Estimate:
    """A statistic with its bootstrap interval over segments."""

    value: float
    low: float
    high: float
    n_frames: int
    n_segments: int

    def to_dict(self) -> dict:
        return {
            "r": self.value,
            "ci_low": self.low,
            "ci_high": self.high,
            "n_frames": self.n_frames,
            "n_segments": self.n_segments,
        }


def segment_bootstrap_r(
    pairs: Sequence[tuple[np.ndarray, np.ndarray]],
    n_boot: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
) -> Estimate:
    """Pearson r over the concatenation of segments, with a percentile interval resampling segments.

    pairs: one (x, y) per contact segment, any shape (flattened); x and y of a pair equally sized.
    """
    if not pairs:
        return Estimate(float("nan"), float("nan"), float("nan"), 0, 0)
    # Shift by the pooled means first: r is shift-invariant and the sums then do not cancel badly.
    mx = np.mean(np.concatenate([np.ravel(x) for x, _ in pairs]))
    my = np.mean(np.concatenate([np.ravel(y) for _, y in pairs]))
    stats = np.stack([_segment_stats(np.asarray(x, float) - mx, np.asarray(y, float) - my) for x, y in pairs])
    value = float(_r_from_stats(stats.sum(axis=0)))
    n_frames = int(sum(np.asarray(x).shape[0] if np.ndim(x) else 1 for x, _ in pairs))
    low = high = float("nan")
    if n_boot > 0 and len(pairs) > 1:
        rng = np.random.default_rng(seed)
        counts = rng.multinomial(len(pairs), np.full(len(pairs), 1.0 / len(pairs)), size=n_boot)
        boot = _r_from_stats(counts.astype(np.float64) @ stats)
        boot = boot[np.isfinite(boot)]
        if boot.size:
            alpha = (1.0 - confidence) / 2.0
            low, high = (float(v) for v in np.quantile(boot, [alpha, 1.0 - alpha]))
    return Estimate(value, low, high, n_frames, len(pairs))


# ----------------------------------------------------------------------------- per-episode input


@dataclass
class SelfTouchEpisode:
    """One evaluated episode: raw tactile, predicted self-touch, and its self-contact mask per tip."""

    episode_index: int
    rt: np.ndarray  # (T, n_tactile)
    pred: np.ndarray  # (T, n_tactile)
    contact: np.ndarray  # (T, tips) bool
    contact_source: str = "data"  # "data" or "ground_truth"


def error_statistics(
    rt_trace: np.ndarray, err_trace: np.ndarray, contact: np.ndarray, transition_frames: int = 2
) -> dict[str, float]:
    """Typical and peak error against typical and peak contact magnitude (a.u.), for one tip.

    typical = median over self-contact frames; peak = maximum over all frames (error) or contact frames
    (contact). The error is split into frames near a contact onset/offset (within `transition_frames`)
    and sustained contact, where the paper sees it near zero.
    """
    rt_trace = np.asarray(rt_trace, dtype=np.float64).ravel()
    err_trace = np.asarray(err_trace, dtype=np.float64).ravel()
    contact = np.asarray(contact, dtype=bool).ravel()
    near = np.zeros_like(contact)
    for a, b in segments_from_mask(contact):
        for edge in (a, b):
            near[max(0, edge - transition_frames) : edge + transition_frames] = True
    sustained = contact & ~near

    def _med(v: np.ndarray) -> float:
        return float(np.median(v)) if v.size else float("nan")

    def _max(v: np.ndarray) -> float:
        return float(np.max(v)) if v.size else float("nan")

    def _p(v: np.ndarray, q: float) -> float:
        return float(np.quantile(v, q)) if v.size else float("nan")

    typical_contact = _med(rt_trace[contact])
    typical_error = _med(err_trace[contact])
    return {
        "typical_error": typical_error,
        "p95_error": _p(err_trace, 0.95),
        "peak_error": _max(err_trace),
        "typical_contact": typical_contact,
        "peak_contact": _max(rt_trace[contact]),
        "error_to_contact": typical_error / typical_contact if typical_contact else float("nan"),
        "sustained_error": _med(err_trace[sustained]),
        "transition_error": _med(err_trace[near]),
        "contact_fraction": float(contact.mean()) if contact.size else float("nan"),
    }


def selftouch_metrics(
    episodes: Sequence[SelfTouchEpisode],
    profile: HandProfile,
    n_boot: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, dict]:
    """Per fingertip: r (summed force, all channels, Fz) with intervals, and the error statistics.

    Returns {tip_name: {"r_sum": {...}, "r_all": {...}, "r_fz": {...}, "error": {...}}}.
    """
    if not episodes:
        raise MetricsInputError("no episodes to evaluate: is the test split empty?")
    z_axis = AXES.index("z")
    out: dict[str, dict] = {}
    for i, tip in enumerate(profile.tip_names):
        seg_sum: list[tuple[np.ndarray, np.ndarray]] = []
        seg_all: list[tuple[np.ndarray, np.ndarray]] = []
        seg_fz: list[tuple[np.ndarray, np.ndarray]] = []
        rt_traces, err_traces, masks = [], [], []
        for ep in episodes:
            rt4 = _tip_view(ep.rt, profile)[:, i]  # (T, taxels, axes)
            pr4 = _tip_view(ep.pred, profile)[:, i]
            if ep.contact.shape != (rt4.shape[0], profile.n_tips):
                raise MetricsInputError(
                    f"episode {ep.episode_index}: contact mask {ep.contact.shape} does not match "
                    f"({rt4.shape[0]}, {profile.n_tips})"
                )
            rt_sum = np.linalg.norm(rt4, axis=-1).sum(axis=-1)
            pr_sum = np.linalg.norm(pr4, axis=-1).sum(axis=-1)
            for a, b in segments_from_mask(ep.contact[:, i]):
                seg_sum.append((rt_sum[a:b], pr_sum[a:b]))
                seg_all.append((rt4[a:b], pr4[a:b]))
                seg_fz.append((rt4[a:b, :, z_axis], pr4[a:b, :, z_axis]))
            rt_traces.append(np.linalg.norm(rt4, axis=-1).mean(axis=-1))
            err_traces.append(np.linalg.norm(rt4 - pr4, axis=-1).mean(axis=-1))
            masks.append(ep.contact[:, i])
        out[tip] = {
            "r_sum": segment_bootstrap_r(seg_sum, n_boot, confidence, seed).to_dict(),
            "r_all": segment_bootstrap_r(seg_all, n_boot, confidence, seed + 1).to_dict(),
            "r_fz": segment_bootstrap_r(seg_fz, n_boot, confidence, seed + 2).to_dict(),
            "error": error_statistics(np.concatenate(rt_traces), np.concatenate(err_traces), np.concatenate(masks)),
        }
    return out
