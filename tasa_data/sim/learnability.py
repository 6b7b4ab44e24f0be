"""Learnability check of simulated self-touch data: can [q, q_cmd] predict the tactile signal, and how well at best?

A small numpy regressor (k-nearest neighbours on [q, q_cmd]) is fitted on some
episodes and scored on held-out ones by Pearson r of each tip's summed normal-force trace (sum of z over
the tip's taxels). The ceiling is the same r for the simulator's noiseless self-touch signal: no model of
[q, q_cmd] can beat the truth by more than chance. Used by the sim tests and benchmark.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tasa_data.hand import DEFAULT_PROFILE, HandProfile


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    a = a - a.mean()
    b = b - b.mean()
    den = np.sqrt((a @ a) * (b @ b))
    return float(a @ b / den) if den > 0 else 0.0


def tip_force_traces(tactile: np.ndarray, profile: HandProfile = DEFAULT_PROFILE) -> np.ndarray:
    """(T, tips) summed z per tip from flattened tactile (T, n_tactile)."""
    x = np.asarray(tactile).reshape(len(tactile), *profile.tactile_shape)
    return x[..., 2].sum(axis=-1)


class KNNRegressor:
    """k-nearest-neighbour regression on [q, w (q_cmd - q)], scaled by the spread of q: fast and deterministic.

    [q, q_cmd - q] is a linear re-coding of [q, q_cmd]; weighting the command error makes neighbours agree on
    how hard the fingers push (the PD lag carries the contact load), not only on where they are.
    """

    def __init__(self, k: int = 5, command_weight: float = 3.0, chunk: int = 2048):
        self.k, self.command_weight, self.chunk = k, command_weight, chunk

    def _features(self, q: np.ndarray, q_cmd: np.ndarray) -> np.ndarray:
        return np.hstack([q, self.command_weight * (q_cmd - q)]) / np.concatenate([self.sd, self.sd])

    def fit(self, q: np.ndarray, q_cmd: np.ndarray, y: np.ndarray) -> KNNRegressor:
        self.sd = q.std(axis=0) + 1e-9
        self.x = self._features(q, q_cmd)
        self.x2 = np.sum(self.x**2, axis=1)
        self.y = np.asarray(y, dtype=np.float64)
        return self

    def predict(self, q: np.ndarray, q_cmd: np.ndarray) -> np.ndarray:
        x = self._features(q, q_cmd)
        out = np.empty((len(x), self.y.shape[1]))
        for i in range(0, len(x), self.chunk):
            xc = x[i : i + self.chunk]
            d = np.sum(xc**2, axis=1)[:, None] - 2.0 * xc @ self.x.T + self.x2[None]
            nn = np.argpartition(d, self.k, axis=1)[:, : self.k]
            out[i : i + self.chunk] = self.y[nn].mean(axis=1)
        return out


def learnability(
    train: Sequence[tuple[dict, dict]],
    test: Sequence[tuple[dict, dict]],
    profile: HandProfile = DEFAULT_PROFILE,
    **regressor_kwargs,
) -> dict[str, float]:
    """Held-out Pearson r per tip of a [q, q_cmd] -> tactile regressor, beside the noiseless ceiling.

    `train` / `test` hold (frames, ground_truth) pairs as `generate_episode` returns them. Keys of the result:
    `r_<tip>` (model vs measured), `ceiling_<tip>` (noiseless truth vs measured), `r_truth_<tip>` (model vs
    noiseless truth), `chance` (model r with the targets of the test episodes shuffled in time), `contact_share`.
    """

    def stack(eps, key, src):
        return np.concatenate([e[src][key] for e in eps])

    q_tr, c_tr = stack(train, "observation.state", 0), stack(train, "action", 0)
    q_te, c_te = stack(test, "observation.state", 0), stack(test, "action", 0)
    y_tr = tip_force_traces(stack(train, "observation.tactile", 0), profile)
    y_te = tip_force_traces(stack(test, "observation.tactile", 0), profile)
    truth = tip_force_traces(stack(test, "self_force", 1), profile)
    model = KNNRegressor(**regressor_kwargs).fit(q_tr, c_tr, y_tr)
    pred = model.predict(q_te, c_te)
    out: dict[str, float] = {}
    shuffled = np.random.default_rng(1).permutation(len(y_te))
    chance = []
    for i, tip in enumerate(profile.tip_names):
        out[f"r_{tip}"] = pearson(pred[:, i], y_te[:, i])
        out[f"ceiling_{tip}"] = pearson(truth[:, i], y_te[:, i])
        out[f"r_truth_{tip}"] = pearson(pred[:, i], truth[:, i])
        chance.append(abs(pearson(pred[:, i], y_te[shuffled, i])))
    out["chance"] = float(max(chance))
    out["contact_share"] = float(np.concatenate([e[1]["contact"].any(-1) for e in test]).mean())
    return out
