"""PCA of the initial-step features, case A (RT) vs case B (RT + self-touch), with separation scores.

One point per episode (trial). Case A's feature vector is what the rt_only motion model sees at the
initial step, [q_0, T_0]; case B's is what rt_self sees, [q_0, s_hat_0, T_0]. Features are scaled per
dimension (z-score, constant dimensions dropped) before PCA so that joints in rad and taxels in a.u.
weigh alike. Separation of the conditions is scored two ways, both in numpy (no scikit-learn):
the mean silhouette coefficient and the cross-validated accuracy of a shrinkage LDA classifier.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np


class PcaInputError(ValueError):
    """Too few points or classes for the analysis asked for."""


def standardize(X: np.ndarray) -> np.ndarray:
    """Z-score each column; columns with zero spread are dropped (they carry no information)."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2:
        raise PcaInputError(f"features must be (points, dims), got shape {X.shape}")
    sd = X.std(axis=0)
    keep = sd > 1e-12 * max(1.0, float(np.abs(X).max(initial=0.0)))
    return (X[:, keep] - X[:, keep].mean(axis=0)) / sd[keep]


@dataclass
class PcaResult:
    """Projected points, explained variance ratios and the components (in standardized space)."""

    points: np.ndarray  # (n, k)
    explained_variance_ratio: np.ndarray  # (k,)
    components: np.ndarray  # (k, d)


def pca(X: np.ndarray, n_components: int = 2) -> PcaResult:
    """Principal components of (already scaled) X by SVD; each component signed so its largest loading is > 0."""
    X = np.asarray(X, dtype=np.float64)
    if X.shape[0] < 2:
        raise PcaInputError(f"PCA needs at least 2 points, got {X.shape[0]}")
    Xc = X - X.mean(axis=0)
    _, S, Vt = np.linalg.svd(Xc, full_matrices=False)
    k = min(n_components, Vt.shape[0])
    # Deterministic orientation: the same data gives the same picture on every machine.
    signs = np.sign(Vt[np.arange(k), np.abs(Vt[:k]).argmax(axis=1)])
    signs[signs == 0] = 1.0
    comps = Vt[:k] * signs[:, None]
    total = float((S**2).sum())
    ratio = (S[:k] ** 2) / total if total > 0 else np.zeros(k)
    points = Xc @ comps.T
    if points.shape[1] < n_components:  # fewer dims than asked: pad so plots always get 2-D points
        points = np.pad(points, ((0, 0), (0, n_components - points.shape[1])))
        ratio = np.pad(ratio, (0, n_components - ratio.size))
    return PcaResult(points=points, explained_variance_ratio=ratio, components=comps)


def _encode(labels: Sequence) -> tuple[np.ndarray, list]:
    uniq: list = []
    for lab in labels:
        if lab not in uniq:
            uniq.append(lab)
    return np.array([uniq.index(lab) for lab in labels]), uniq


def silhouette(X: np.ndarray, labels: Sequence) -> float:
    """Mean silhouette coefficient (Euclidean); singletons score 0 as in the usual definition; nan for < 2 classes."""
    X = np.asarray(X, dtype=np.float64)
    y, classes = _encode(labels)
    if len(classes) < 2 or len(classes) >= X.shape[0]:
        return float("nan")
    D = np.sqrt(np.maximum(((X[:, None, :] - X[None, :, :]) ** 2).sum(-1), 0.0))
    s = np.zeros(X.shape[0])
    for i in range(X.shape[0]):
        same = y == y[i]
        same[i] = False
        if not same.any():
            continue
        a = D[i, same].mean()
        b = min(D[i, y == c].mean() for c in range(len(classes)) if c != y[i])
        s[i] = (b - a) / max(a, b) if max(a, b) > 0 else 0.0
    return float(s.mean())


@dataclass
class LdaClassifier:
    """Linear discriminant analysis with covariance shrinkage toward its mean variance (stable for d >> n)."""

    shrinkage: float = 0.5
    means: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    weights: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    bias: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def fit(self, X: np.ndarray, y: np.ndarray) -> LdaClassifier:
        classes = np.unique(y)
        self.classes_ = classes
        self.means = np.stack([X[y == c].mean(axis=0) for c in classes])
        resid = X - self.means[np.searchsorted(classes, y)]
        cov = resid.T @ resid / max(1, X.shape[0] - len(classes))
        mu = float(np.trace(cov)) / cov.shape[0] if cov.shape[0] else 1.0
        cov = (1.0 - self.shrinkage) * cov + self.shrinkage * max(mu, 1e-12) * np.eye(cov.shape[0])
        self.weights = np.linalg.solve(cov, self.means.T).T  # (classes, d)
        priors = np.array([(y == c).mean() for c in classes])
        self.bias = -0.5 * np.einsum("cd,cd->c", self.weights, self.means) + np.log(priors)
        return self

    def predict(self, X: np.ndarray) -> np.ndarray:
        return self.classes_[np.argmax(X @ self.weights.T + self.bias, axis=1)]


def cv_accuracy(X: np.ndarray, labels: Sequence, folds: int = 5, seed: int = 0, shrinkage: float = 0.5) -> float:
    """Stratified k-fold cross-validated accuracy of the LDA classifier; nan with fewer than 2 classes.

    Folds are capped by the smallest class size (at least 2) so every class appears in training.
    Scaling is refitted inside each fold so no test statistics leak into training.
    """
    X = np.asarray(X, dtype=np.float64)
    y, classes = _encode(labels)
    if len(classes) < 2:
        return float("nan")
    counts = np.bincount(y)
    k = int(min(folds, counts.min()))
    if k < 2:
        raise PcaInputError(
            f"cross-validation needs at least 2 points per condition; smallest class has {counts.min()}"
        )
    rng = np.random.default_rng(seed)
    fold_of = np.empty(len(y), dtype=int)
    for c in range(len(classes)):
        idx = np.flatnonzero(y == c)
        rng.shuffle(idx)
        fold_of[idx] = np.arange(idx.size) % k
    correct = 0
    for f in range(k):
        test = fold_of == f
        train = ~test
        mu = X[train].mean(axis=0)
        sd = X[train].std(axis=0)
        sd[sd < 1e-12] = 1.0
        model = LdaClassifier(shrinkage=shrinkage).fit((X[train] - mu) / sd, y[train])
        correct += int((model.predict((X[test] - mu) / sd) == y[test]).sum())
    return correct / len(y)


def within_class_spread(points: np.ndarray, labels: Sequence) -> dict:
    """Per class: centroid and RMS distance of its points to it (the radius of the figure's disks)."""
    points = np.asarray(points, dtype=np.float64)
    y, classes = _encode(labels)
    out = {}
    for c, name in enumerate(classes):
        p = points[y == c]
        centre = p.mean(axis=0)
        out[name] = {
            "centroid": centre.tolist(),
            "spread": float(np.sqrt(((p - centre) ** 2).sum(axis=1).mean())),
            "n": int(p.shape[0]),
        }
    return out


@dataclass
class CaseAnalysis:
    """PCA and separation scores for one feature case."""

    name: str
    labels: list
    pca: PcaResult
    spread: dict
    silhouette_pca: float
    silhouette_full: float
    cv_accuracy: float

    def to_dict(self) -> dict:
        return {
            "case": self.name,
            "n_points": len(self.labels),
            "explained_variance_ratio": self.pca.explained_variance_ratio.tolist(),
            "silhouette_pca": self.silhouette_pca,
            "silhouette_full": self.silhouette_full,
            "cv_accuracy": self.cv_accuracy,
            "classes": self.spread,
        }


def analyse_case(
    name: str, features: np.ndarray, labels: Sequence, n_components: int = 2, folds: int = 5, seed: int = 0
) -> CaseAnalysis:
    """Standardize, project, and score one case (one row of `features` per trial)."""
    features = np.asarray(features, dtype=np.float64)
    if features.shape[0] != len(labels):
        raise PcaInputError(f"{features.shape[0]} feature rows but {len(labels)} labels")
    Z = standardize(features)
    res = pca(Z, n_components)
    _, classes = _encode(labels)
    counts = np.bincount(_encode(labels)[0])
    acc = cv_accuracy(features, labels, folds, seed) if len(classes) > 1 and counts.min() >= 2 else float("nan")
    return CaseAnalysis(
        name=name,
        labels=list(labels),
        pca=res,
        spread=within_class_spread(res.points, labels),
        silhouette_pca=silhouette(res.points, labels),
        silhouette_full=silhouette(Z, labels),
        cv_accuracy=acc,
    )


def initial_features(
    state: np.ndarray, tactile: np.ndarray, selftouch: np.ndarray | None = None, step: int = 0
) -> np.ndarray:
    """The feature vector of one episode at `step`: case A [q, T] or, with selftouch, case B [q, s_hat, T]."""
    parts = [np.asarray(state)[step]]
    if selftouch is not None:
        parts.append(np.asarray(selftouch)[step])
    parts.append(np.asarray(tactile)[step])
    return np.concatenate(parts).astype(np.float64)
