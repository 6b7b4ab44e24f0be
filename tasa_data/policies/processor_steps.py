"""lerobot's min-max (un)normaliser steps with the per-call arithmetic precomputed (the TaSA processors use them).

lerobot's `NormalizerProcessorStep` rebuilds the min-max denominator (a `torch.where` and a new scalar tensor)
for every key of every call; at 10 Hz on one CPU thread that is a fair share of select_action's budget.
These subclasses keep lerobot's statistics, state dict, serialisation and every other mode, and apply
MIN_MAX as one `addcmul` (and a subtraction) with a (scale, shift) cached per key, direction, device and
dtype (cleared when the statistics move or are loaded). Same arithmetic as lerobot's to float rounding.

Saved processor files name them by registry name; importing a TaSA modeling or processor module
registers them (lerobot's `from_pretrained` of a TaSA policy does).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.configs.types import FeatureType, NormalizationMode
from lerobot.processor import NormalizerProcessorStep, ProcessorStepRegistry, UnnormalizerProcessorStep
from torch import Tensor

_CACHE = "_tasa_affine"


class _CachedMinMax:
    """Mixin over lerobot's normalisation steps: MIN_MAX as a cached affine map."""

    norm_map: dict[FeatureType, NormalizationMode]
    eps: float
    _tensor_stats: dict[str, dict[str, Tensor]]

    def _apply_transform(self, tensor: Tensor, key: str, feature_type: FeatureType, *, inverse: bool = False) -> Tensor:
        if self.norm_map.get(feature_type) == NormalizationMode.MIN_MAX and key in self._tensor_stats:
            cache: dict[tuple[Any, ...], tuple[Tensor, Tensor, Tensor | None]] = self.__dict__.setdefault(_CACHE, {})
            ck = (key, inverse, tensor.device, tensor.dtype)
            affine = cache.get(ck)
            if affine is None:
                st = self._tensor_stats[key]
                lo = st["min"].to(tensor.device, tensor.dtype)
                span = st["max"].to(tensor.device, tensor.dtype) - lo
                span = torch.where(span == 0, torch.full_like(span, self.eps), span)
                # normalise as (x - min) * (2 / span) - 1: a constant feature (span = eps) maps exactly to -1
                affine = (span / 2, span / 2 + lo, None) if inverse else (2 / span, torch.full_like(lo, -1.0), lo)
                cache[ck] = affine
            scale, shift, offset = affine
            return torch.addcmul(shift, tensor if offset is None else tensor - offset, scale)
        return super()._apply_transform(tensor, key, feature_type, inverse=inverse)  # type: ignore[misc]

    def to(self, device: Any = None, dtype: Any = None) -> Any:
        self.__dict__.pop(_CACHE, None)
        return super().to(device=device, dtype=dtype)  # type: ignore[misc]

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        self.__dict__.pop(_CACHE, None)
        super().load_state_dict(state)  # type: ignore[misc]


@dataclass
@ProcessorStepRegistry.register(name="tasa_normalizer_processor")
class TasaNormalizerProcessorStep(_CachedMinMax, NormalizerProcessorStep):
    """lerobot's normaliser, MIN_MAX precomputed."""


@dataclass
@ProcessorStepRegistry.register(name="tasa_unnormalizer_processor")
class TasaUnnormalizerProcessorStep(_CachedMinMax, UnnormalizerProcessorStep):
    """lerobot's unnormaliser, MIN_MAX precomputed."""


def fast_steps(normalize: NormalizerProcessorStep, unnormalize: UnnormalizerProcessorStep) -> tuple[Any, Any]:
    """The cached versions of lerobot's default normalise / unnormalise steps, with the same settings."""
    norm = TasaNormalizerProcessorStep(
        features=normalize.features,
        norm_map=normalize.norm_map,
        stats=normalize.stats,
        device=normalize.device,
        normalize_observation_keys=normalize.normalize_observation_keys,
        eps=normalize.eps,
    )
    unnorm = TasaUnnormalizerProcessorStep(
        features=unnormalize.features, norm_map=unnormalize.norm_map, stats=unnormalize.stats, eps=unnormalize.eps
    )
    return norm, unnorm
