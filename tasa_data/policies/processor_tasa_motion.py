"""Pre/post-processors of the motion LSTM: min-max normalisation from dataset statistics, device moves.

The preprocessor normalises q_t, T_t and commands (lerobot's MIN_MAX, [-1, 1]); the postprocessor turns the
predicted next command back into radians (the action sent to the hand's PD loop).
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from tasa_data.policies.configuration_tasa_motion import TasaMotionConfig


def make_tasa_motion_pre_post_processors(
    config: TasaMotionConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]
]:
    """(preprocessor, postprocessor): normalise inputs, unnormalise the action."""
    return make_default_pre_post_processors(config, dataset_stats)
