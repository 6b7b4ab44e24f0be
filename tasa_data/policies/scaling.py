"""Per-dimension min-max scaling of joints and tactile, the same arithmetic as lerobot's MIN_MAX normaliser.

Both TaSA policies keep the statistics they were trained with as buffers (saved in model.safetensors), so a
policy can turn its normalised outputs back into radians and tactile counts by itself, and the motion
policy can move joints and tactile between its own scale and the frozen self-touch FCN's scale.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

# lerobot's NormalizerProcessorStep uses this when a dimension never varies (min == max).
MINMAX_EPS = 1e-8


def _as_tensor(value: Any, dim: int, what: str) -> Tensor:
    t = torch.as_tensor(np.asarray(value, dtype=np.float32)).reshape(-1)
    if t.numel() != dim:
        raise ValueError(f"{what} has {t.numel()} values, expected {dim}: check the dataset statistics")
    return t


class MinMaxScaler(nn.Module):
    """x <-> 2 (x - min) / (max - min) - 1, per dimension; a constant dimension maps to -1 as in lerobot."""

    # Buffers (registered in __init__, saved with the model), declared so they type as tensors.
    min: Tensor
    max: Tensor

    def __init__(self, dim: int, stats: Mapping[str, Any] | None = None, name: str = "feature") -> None:
        super().__init__()
        self.dim = dim
        lo = torch.zeros(dim)
        hi = torch.ones(dim)
        if stats is not None:
            lo = _as_tensor(stats["min"], dim, f"{name} min")
            hi = _as_tensor(stats["max"], dim, f"{name} max")
        self.register_buffer("min", lo.clone())
        self.register_buffer("max", hi.clone())

    def _denom(self) -> Tensor:
        span = self.max - self.min
        return torch.where(span == 0, torch.full_like(span, MINMAX_EPS), span)

    def normalize(self, x: Tensor) -> Tensor:
        return 2 * (x - self.min) / self._denom() - 1

    def unnormalize(self, x: Tensor) -> Tensor:
        return (x + 1) / 2 * self._denom() + self.min

    def stats(self) -> dict[str, Tensor]:
        return {"min": self.min.detach().cpu().clone(), "max": self.max.detach().cpu().clone()}


def to_unit(x_normalized: Tensor) -> Tensor:
    """[-1, 1] (lerobot MIN_MAX) -> [0, 1]: the range a GELU output can reach (its minimum is about -0.17)."""
    return (x_normalized + 1) * 0.5


def from_unit(x_unit: Tensor) -> Tensor:
    """[0, 1] -> [-1, 1]."""
    return x_unit * 2 - 1


def minmax_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """min / max / mean / std of a (N, dim) array, the subset of lerobot's stats the TaSA policies use."""
    v = np.asarray(values, dtype=np.float64)
    return {
        "min": v.min(axis=0).astype(np.float32),
        "max": v.max(axis=0).astype(np.float32),
        "mean": v.mean(axis=0).astype(np.float32),
        "std": v.std(axis=0).astype(np.float32),
    }
