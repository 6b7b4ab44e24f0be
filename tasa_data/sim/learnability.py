"""Learnability check of simulated self-touch data: can [q, q_cmd] predict the tactile signal, and how well at best?

A small numpy regressor (ridge regression on random Fourier features of [q, q_cmd]) is fitted on some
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


class RandomFeatureRidge:
    """Ridge regression on random Fourier features: a fast, deterministic non-linear regressor in numpy."""

    def __init__(self, n_features: int = 600, length_scale: float = 0.35, ridge: float = 1e-2, seed: int = 0):
        self.n_features = n_features
        self.length_scale = length_scale
        self.ridge = ridge
        self.seed = seed

    def _features(self, x: np.ndarray) -> np.ndarray:
        z = (x - self.mu) / self.sd
        return np.sqrt(2.0 / self.n_features) * np.cos(z @ self.W + self.b)

    def fit(self, x: np.ndarray, y: np.ndarray) -> RandomFeatureRidge:
        rng = np.random.default_rng(self.seed)
        self.mu, self.sd = x.mean(0), x.std(0) + 1e-9
        self.W = rng.standard_normal((x.shape[1], self.n_features)) / self.length_scale
        self.b = rng.uniform(0, 2 * np.pi, self.n_features)
        phi = self._features(x)
        self.y_mu = y.mean(0)
        A = phi.T @ phi + self.ridge * len(x) * np.eye(self.n_features) / self.n_features
        self.coef = np.linalg.solve(A, phi.T @ (y - self.y_mu))
        return self

    def predict(self, x: np.ndarray) -> np.ndarray:
        return self._features(x) @ self.coef + self.y_mu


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

    x_tr = np.hstack([stack(train, "observation.state", 0), stack(train, "action", 0)])
    x_te = np.hstack([stack(test, "observation.state", 0), stack(test, "action", 0)])
    y_tr = tip_force_traces(stack(train, "observation.tactile", 0), profile)
    y_te = tip_force_traces(stack(test, "observation.tactile", 0), profile)
    truth = tip_force_traces(stack(test, "self_force", 1), profile)
    model = RandomFeatureRidge(**regressor_kwargs).fit(x_tr, y_tr)
    pred = model.predict(x_te)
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
