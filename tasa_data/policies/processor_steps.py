"""lerobot's min-max (un)normaliser steps with the per-call arithmetic precomputed (the TaSA processors use them).

lerobot's `NormalizerProcessorStep` rebuilds the min-max denominator (a `torch.where` and a new scalar tensor)
for every key of every call; at 10 Hz on one CPU thread that is a fair share of select_action's budget.
These subclasses keep lerobot's statistics, state dict, serialisation and every other mode, and apply
MIN_MAX as one `addcmul` (one new tensor per key; a feature with a constant statistic keeps lerobot's
subtraction, so it still maps exactly to -1) with a (scale, shift) cached per key, direction, device and
dtype (cleared when the statistics move, are loaded or are swapped); the observation keys to transform are listed once.
Same arithmetic as lerobot's to float32 rounding (tested in tests/test_policy_motion.py).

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
_KEYS = "_tasa_obs_keys"


class _CachedMinMax:
    """Mixin over lerobot's normalisation steps: MIN_MAX as one cached `addcmul`, observation keys listed once."""

    features: dict[str, Any]
    norm_map: dict[FeatureType, NormalizationMode]
    normalize_observation_keys: set[str] | None
    eps: float
    _tensor_stats: dict[str, dict[str, Tensor]]

    def _apply_transform(self, tensor: Tensor, key: str, feature_type: FeatureType, *, inverse: bool = False) -> Tensor:
        d = self.__dict__
        held = d.get(_CACHE)
        stats = self._tensor_stats
        # the cache belongs to one statistics dict: lerobot's hotswap_stats replaces it on a copy of the step
        if held is None or held[0] is not stats:
            held = d[_CACHE] = (stats, {})
        cache: dict[tuple[Any, ...], tuple[Tensor, Tensor, Tensor | None]] = held[1]
        ck = (key, inverse, tensor.device, tensor.dtype)
        affine = cache.get(ck)
        if affine is None:
            if self.norm_map.get(feature_type) != NormalizationMode.MIN_MAX or key not in stats:
                return super()._apply_transform(tensor, key, feature_type, inverse=inverse)  # type: ignore[misc]
            st = stats[key]
            lo = st["min"].to(tensor.device, tensor.dtype)
            span = st["max"].to(tensor.device, tensor.dtype) - lo
            constant = span == 0
            span = torch.where(constant, torch.full_like(span, self.eps), span)
            if inverse:  # (x + 1) * span / 2 + min
                affine = (span / 2, span / 2 + lo, None)
            elif bool(constant.any()):
                # (x - min) * (2 / span) - 1: a constant feature (span = eps) at its value maps exactly to -1
                affine = (2 / span, torch.full_like(lo, -1.0), lo)
            else:  # one op: x * (2 / span) - (1 + min * 2 / span)
                scale = 2 / span
                affine = (scale, -(1 + lo * scale), None)
            cache[ck] = affine
        scale, shift, offset = affine
        return torch.addcmul(shift, tensor if offset is None else tensor - offset, scale)

    def _normalize_observation(self, observation: dict[str, Any], inverse: bool) -> dict[str, Tensor]:
        """lerobot's loop over the features, with the list of keys to transform made once."""
        d = self.__dict__
        keys: list[tuple[str, FeatureType]] | None = d.get(_KEYS)
        if keys is None:
            only = self.normalize_observation_keys
            keys = d[_KEYS] = [
                (k, f.type)
                for k, f in self.features.items()
                if f.type != FeatureType.ACTION and (only is None or k in only)
            ]
        new = dict(observation)
        for key, ftype in keys:
            if key in new:
                v = new[key]
                new[key] = self._apply_transform(
                    v if isinstance(v, Tensor) else torch.as_tensor(v), key, ftype, inverse=inverse
                )
        return new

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
