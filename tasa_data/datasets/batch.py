"""Per-episode statistics for batch writes: for a group of episodes at once, what lerobot's
`compute_episode_stats` gives each of them, without its per-call cost.

`DatasetWriter.write_episodes` (used by `tasa-sim generate`) commits many finished episodes as groups
(`LeRobotAppender.append_group`: one journal file, one data file, one episodes-metadata file, one stats/info
update); each episodes-metadata row still carries its episode's own statistics, as lerobot's writer leaves
them. lerobot's `compute_episode_stats` was most of a short episode's commit time.

`episodes_stats` gives, value for value, what `compute_episode_stats` gives for numeric features (min, max,
mean, std, count and the q01..q99 quantiles of its 5,000-bin histogram). lerobot fills a 5,000-bin histogram
per column and sums it once per quantile; here each quantile is read off the sorted column, which gives the same
bins and the same interpolation, for all episodes of equal length together (tests/test_batch_writer.py compares
the two). Image and video features are left to lerobot."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

# lerobot's RunningQuantileStats: its histogram bins and the padding of their range.
_BINS = 5000
_PAD = 1e-10


class _Edges:
    """The bin edges lerobot's histogram of each column has (`np.linspace(min - 1e-10, max + 1e-10, 5001)`),
    computed only where they are needed, with linspace's own arithmetic (so every edge is the same float).
    Columns are (episode, dimension) pairs: `lo` and `hi` are (B, D)."""

    def __init__(self, lo: NDArray[Any], hi: NDArray[Any]) -> None:
        self.start, self.stop = lo - _PAD, hi + _PAD  # in the column's dtype, as lerobot pads each column
        self.dtype = self.start.dtype
        self.delta = np.subtract(self.stop, self.start, dtype=self.dtype)
        self.step = self.delta / _BINS
        # np.linspace divides before it multiplies when the step is zero (a constant or denormal-range column).
        self.zero = self.step == 0

    def at(self, j: NDArray[np.int64]) -> NDArray[Any]:
        """Edge j (0..5000) of each column; j is (B, N, D), N values per column."""
        jj = j.astype(self.dtype)
        start, stop, step = self.start[:, None, :], self.stop[:, None, :], self.step[:, None, :]
        e = jj * step + start
        if self.zero.any():
            e = np.where(self.zero[:, None, :], (jj / _BINS) * self.delta[:, None, :] + start, e)
        return np.where(j == _BINS, stop, e)

    def _search(self, b: NDArray[np.int64], ordered: NDArray[Any], cols: Any) -> None:
        """np.histogram's bins of the columns `cols` through an explicit linspace and a search."""
        for e_i, d_i in zip(*cols, strict=True):
            e = np.linspace(self.start[e_i, d_i], self.stop[e_i, d_i], _BINS + 1)
            b[e_i, :, d_i] = np.minimum(np.searchsorted(e, ordered[e_i, :, d_i], side="right") - 1, _BINS - 1)

    def bins(self, ordered: NDArray[Any]) -> NDArray[np.int64]:
        """np.histogram's bin of each value (B, N, D): the last edge at or below it, the last bin closed."""
        step = np.where(self.zero, 1.0, self.step)[:, None, :]
        guess = np.floor((ordered.astype(np.float64) - self.start[:, None, :]) / step)
        b: NDArray[np.int64] = np.clip(guess, 0, _BINS - 1).astype(np.int64)
        for _ in range(8):  # the guess is off by a rounding at most: a step or two settles it
            down = self.at(b) > ordered
            up = (b < _BINS - 1) & (self.at(np.minimum(b + 1, _BINS)) <= ordered)
            if not (down.any() or up.any()):
                break
            b = b - down.astype(np.int64) + up.astype(np.int64)
        else:  # never seen: search the explicit edges of the columns that did not settle
            self._search(b, ordered, np.nonzero((down | up).any(axis=1)))
        self._search(b, ordered, np.nonzero(self.zero))  # zero step: edges not spread evenly
        return b


def _column_stats(batch: NDArray[Any], quantiles: Sequence[float]) -> dict[str, NDArray[Any]]:
    """lerobot's RunningQuantileStats of each episode's (N, D) frames (a single update each), without the
    histograms; `batch` is (B, N, D): B episodes of N frames, every statistic comes back with a leading B."""
    batch = batch.astype(np.result_type(batch.dtype, np.float32), copy=False)
    n_ep, n = batch.shape[:2]
    lo, hi = np.min(batch, axis=1), np.max(batch, axis=1)
    # lerobot's mean of one episode's (N, D) array; taken per episode, so the sums run exactly as there.
    mean = np.stack([np.mean(x, axis=0) for x in batch])
    mean_sq = np.stack([np.mean(x**2, axis=0) for x in batch])
    edges = _Edges(lo, hi)
    bins = edges.bins(np.sort(batch, axis=1))  # sorted values: bins ascending down each column
    out: dict[str, NDArray[Any]] = {
        "min": lo,
        "max": hi,
        "mean": mean,
        "std": np.sqrt(np.maximum(0, mean_sq - mean**2)),
        "count": np.full((n_ep, 1), n),
    }
    for q in quantiles:
        target = q * n
        # lerobot: the first bin whose running count reaches the target; counts are whole numbers, so that is the
        # bin of the ceil(target)-th smallest value.
        k = min(max(math.ceil(target), 1), n)
        idx = bins[:, k - 1 : k, :]  # (B, 1, D)
        before = (bins < idx).sum(axis=1).astype(np.float64)  # values in the bins below idx
        inside = (bins == idx).sum(axis=1).astype(np.float64)
        left = edges.at(idx)[:, 0, :]
        right = edges.at(np.minimum(idx + 1, _BINS))[:, 0, :]
        value = left.astype(np.float64) + ((target - before) / inside) * (right - left).astype(np.float64)
        out[f"q{int(q * 100):02d}"] = np.where(idx[:, 0, :] == 0, left.astype(np.float64), value)
    return out


def episodes_stats(
    bufs: Sequence[Mapping[str, NDArray[Any]]],
    features: Mapping[str, Mapping[str, Any]],
    quantiles: Sequence[float] | None = None,
) -> list[dict[str, dict[str, NDArray[Any]]]]:
    """For each episode's columns, the statistics lerobot's `compute_episode_stats(buf, features)` gives
    (numeric features; episodes of equal length are computed together; one-frame episodes through lerobot).
    Image and video features are refused: their statistics come from lerobot's own sampling of the frames."""
    from lerobot.datasets.compute_stats import DEFAULT_QUANTILES, get_feature_stats

    qs = list(DEFAULT_QUANTILES if quantiles is None else quantiles)
    out: list[dict[str, dict[str, NDArray[Any]]]] = [{} for _ in bufs]
    by_length: dict[int, list[int]] = {}
    for i, buf in enumerate(bufs):
        by_length.setdefault(len(next(iter(buf.values()))), []).append(i)
    for length, members in by_length.items():
        for key, data in bufs[members[0]].items():
            dtype = features[key]["dtype"]
            if dtype in {"string", "language"}:
                continue
            if dtype in {"image", "video"}:
                raise ValueError(f"episodes_stats: {key} is a {dtype} feature; use lerobot's compute_episode_stats")
            if np.ndim(data) not in (1, 2) or length < 2:
                for i in members:
                    arr = np.asarray(bufs[i][key])
                    out[i][key] = get_feature_stats(arr, axis=0, keepdims=arr.ndim == 1, quantile_list=qs)
                continue
            stacked = np.stack([np.asarray(bufs[i][key]) for i in members])
            one_d = stacked.ndim == 2
            stats = _column_stats(stacked[..., None] if one_d else stacked, qs)
            for pos, i in enumerate(members):
                # lerobot keeps the reduced axis of a 1-D feature: shape (1,)
                out[i][key] = {k: v[pos].reshape(1) if one_d else v[pos] for k, v in stats.items()}
    return out


def episode_stats(
    buf: Mapping[str, NDArray[Any]], features: Mapping[str, Mapping[str, Any]], quantiles: Sequence[float] | None = None
) -> dict[str, dict[str, NDArray[Any]]]:
    """`episodes_stats` of one episode: what lerobot's `compute_episode_stats(buf, features)` gives."""
    return episodes_stats([buf], features, quantiles)[0]
