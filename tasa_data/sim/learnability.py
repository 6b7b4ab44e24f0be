"""How predictable is simulated self-touch from (q, q_cmd), and can touch tell an object task's conditions apart?

Self-touch (`learnability`): two different ceilings, reported side by side under their own names.

- The predictability ceiling (`ceiling_<tip>`): a strong regressor fitted on held-in episodes predicts the
  simulator's noiseless self-touch (each tip's summed normal force, the sum of z over its taxels) from the
  measured joints q and the command in force q_cmd, and is scored by Pearson r on held-out episodes, on
  the frames where that tip is in self-contact (`r` on self-contact segments, as the paper reports). The
  regressor is ridge regression on features of (q, q_cmd - q): the PD lag (q_cmd - q) and its products with
  [1, q, q^2] (the lag carries the contact force through the pose-dependent Jacobian), plus a k-nearest-
  neighbour correction of its residual. With enough data this approaches what any model of (q, q_cmd)
  can reach; it is a lower bound on the true ceiling, never an upper one.
- The sensor-noise ceiling (`noise_ceiling_<tip>`): r between the noiseless truth and the measured trace
  (baseline, gain, drift and noise). It says how much the sensor model alone costs; it is not a
  predictability ceiling.

Also reported: the same regressor scored on the measured trace (`r_measured_<tip>`), r over all frames
(`ceiling_all_<tip>`), the share of frames in contact, and chance (the model against shuffled targets).

Object tasks (`perceivability`): a multinomial logistic regression on the first seconds of tactile and
joints classifies one condition axis (e.g. the pencil angle), scored by leave-one-group-out accuracy.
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


def lag_features(q: np.ndarray, q_cmd: np.ndarray) -> np.ndarray:
    """(T, F): the lag d = q_cmd - q, d * q_j, d * q_j^2 (all pairs) and q, q^2: the pose-dependent lag map."""
    q = np.asarray(q, dtype=np.float64)
    d = np.asarray(q_cmd, dtype=np.float64) - q
    prod = (d[:, :, None] * q[:, None, :]).reshape(len(q), -1)
    prod2 = (d[:, :, None] * (q**2)[:, None, :]).reshape(len(q), -1)
    return np.hstack([d, prod, prod2, q, q**2, np.ones((len(q), 1))])


class LagRegressor:
    """Ridge regression on `lag_features`, plus a k-NN correction of its residual on [q, w d] (deterministic)."""

    def __init__(self, ridge: float = 1e-3, k: int = 8, command_weight: float = 3.0, chunk: int = 2048):
        self.ridge, self.k, self.command_weight, self.chunk = ridge, k, command_weight, chunk

    def _knn_x(self, q: np.ndarray, q_cmd: np.ndarray) -> np.ndarray:
        return np.hstack([q, self.command_weight * (q_cmd - q)]) / np.concatenate([self.sd, self.sd])

    def fit(self, q: np.ndarray, q_cmd: np.ndarray, y: np.ndarray) -> LagRegressor:
        X = lag_features(q, q_cmd)
        self.mu, self.scale = X.mean(axis=0), X.std(axis=0) + 1e-9
        self.mu[-1], self.scale[-1] = 0.0, 1.0
        Xs = (X - self.mu) / self.scale
        y = np.asarray(y, dtype=np.float64)
        A = Xs.T @ Xs + self.ridge * len(Xs) * np.eye(Xs.shape[1])
        self.w = np.linalg.solve(A, Xs.T @ y)
        self.sd = q.std(axis=0) + 1e-9
        self.xk = self._knn_x(q, q_cmd)
        self.xk2 = np.sum(self.xk**2, axis=1)
        self.resid = y - Xs @ self.w
        return self

    def predict(self, q: np.ndarray, q_cmd: np.ndarray) -> np.ndarray:
        Xs = (lag_features(q, q_cmd) - self.mu) / self.scale
        out = Xs @ self.w
        if self.k > 0:
            x = self._knn_x(q, q_cmd)
            for i in range(0, len(x), self.chunk):
                xc = x[i : i + self.chunk]
                d = np.sum(xc**2, axis=1)[:, None] - 2.0 * xc @ self.xk.T + self.xk2[None]
                nn = np.argpartition(d, self.k, axis=1)[:, : self.k]
                out[i : i + self.chunk] += self.resid[nn].mean(axis=1)
        return out


def _stack(eps: Sequence[tuple[dict, dict]], key: str, src: int) -> np.ndarray:
    return np.concatenate([np.asarray(e[src][key]) for e in eps])


def learnability(
    train: Sequence[tuple[dict, dict]],
    test: Sequence[tuple[dict, dict]],
    profile: HandProfile = DEFAULT_PROFILE,
    **regressor_kwargs,
) -> dict[str, float]:
    """Held-out predictability of self-touch from (q, q_cmd), beside the sensor-noise ceiling (see the module).

    `train` / `test` hold (frames, ground_truth) pairs as `generate_episode` returns them. Keys per tip:
    `ceiling_<tip>` (regressor vs noiseless truth, self-contact frames of that tip), `ceiling_all_<tip>` (all
    frames), `r_measured_<tip>` (regressor vs the measured trace, self-contact frames), `noise_ceiling_<tip>`
    (noiseless truth vs measured, self-contact frames); and `chance`, `contact_share`, `train_frames`.
    """
    q_tr, c_tr = _stack(train, "observation.state", 0), _stack(train, "action", 0)
    q_te, c_te = _stack(test, "observation.state", 0), _stack(test, "action", 0)
    y_tr = tip_force_traces(_stack(train, "self_force", 1), profile)
    truth = tip_force_traces(_stack(test, "self_force", 1), profile)
    measured = tip_force_traces(_stack(test, "observation.tactile", 0), profile)
    contact = _stack(test, "contact", 1).astype(bool)  # (T, tips)
    model = LagRegressor(**regressor_kwargs).fit(q_tr, c_tr, y_tr)
    pred = model.predict(q_te, c_te)
    out: dict[str, float] = {}
    shuffled = np.random.default_rng(1).permutation(len(truth))
    chance = []
    for i, tip in enumerate(profile.tip_names):
        seg = contact[:, i]
        out[f"ceiling_{tip}"] = pearson(pred[seg, i], truth[seg, i]) if seg.sum() > 2 else float("nan")
        out[f"ceiling_all_{tip}"] = pearson(pred[:, i], truth[:, i])
        out[f"r_measured_{tip}"] = pearson(pred[seg, i], measured[seg, i]) if seg.sum() > 2 else float("nan")
        out[f"noise_ceiling_{tip}"] = pearson(truth[seg, i], measured[seg, i]) if seg.sum() > 2 else float("nan")
        chance.append(abs(pearson(pred[:, i], truth[shuffled, i])))
    out["chance"] = float(max(chance))
    out["contact_share"] = float(contact.any(axis=1).mean())
    out["train_frames"] = float(len(q_tr))
    return out


# ----- perceivability of an object task's conditions -----


def early_features(frames: dict, seconds: float = 2.0, fps: float = 10.0, tactile: bool = True, joints: bool = True):
    """(F,) the first `seconds` of an episode: tactile and/or joints, flattened frame by frame."""
    n = max(1, round(seconds * fps))
    parts = []
    if tactile:
        parts.append(np.asarray(frames["observation.tactile"][:n], dtype=np.float64).ravel())
    if joints:
        parts.append(np.asarray(frames["observation.state"][:n], dtype=np.float64).ravel())
    return np.concatenate(parts)


def fit_logistic(
    X: np.ndarray, y: np.ndarray, classes: int, l2: float = 1.0, iters: int = 300
) -> tuple[np.ndarray, np.ndarray]:
    """Multinomial logistic regression on standardised X (full-batch gradient descent with L2): (W, b)."""
    Y = np.eye(classes)[y]
    W = np.zeros((X.shape[1], classes))
    b = np.zeros(classes)
    lr = 0.5
    for _ in range(iters):
        Z = X @ W + b
        Z -= Z.max(axis=1, keepdims=True)
        P = np.exp(Z)
        P /= P.sum(axis=1, keepdims=True)
        G = (P - Y) / len(X)
        W -= lr * (X.T @ G + l2 * W / len(X))
        b -= lr * G.sum(axis=0)
    return W, b


def perceivability(
    episodes: Sequence[tuple[dict, dict]],
    labels: Sequence,
    groups: Sequence | None = None,
    seconds: float = 2.0,
    fps: float = 10.0,
    tactile: bool = True,
    joints: bool = True,
    l2: float = 1.0,
) -> float:
    """Accuracy of a logistic-regression probe on the first `seconds` of (frames, gt) episodes for `labels`.

    Cross-validated: leave one group out (`groups`, e.g. the seed or another condition axis), or, without
    groups, five folds over the episodes. Features are standardised on each training fold.
    """
    X = np.stack([early_features(f, seconds, fps, tactile, joints) for f, _ in episodes])
    names = sorted(set(labels), key=str)
    y = np.array([names.index(v) for v in labels])
    g = np.asarray(groups) if groups is not None else np.arange(len(y)) % 5
    correct = 0
    for held in np.unique(g):
        te, tr = g == held, g != held
        mu, sd = X[tr].mean(axis=0), X[tr].std(axis=0) + 1e-6
        W, b = fit_logistic((X[tr] - mu) / sd, y[tr], len(names), l2)
        pred = np.argmax(((X[te] - mu) / sd) @ W + b, axis=1)
        correct += int(np.sum(pred == y[te]))
    return correct / len(y)
