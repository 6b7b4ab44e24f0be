"""Pre/post-processors of the motion LSTM: min-max normalisation from dataset statistics, device moves.

The preprocessor normalises q_t, T_t and commands (lerobot's MIN_MAX, [-1, 1]); the postprocessor turns the
predicted next command back into radians (the action sent to the hand's PD loop). lerobot's default steps,
with the min-max arithmetic precomputed (processor_steps.py).
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from tasa_data.policies.configuration_tasa_motion import TasaMotionConfig
from tasa_data.policies.processor_steps import fast_steps


def make_tasa_motion_pre_post_processors(
    config: TasaMotionConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]
]:
    """(preprocessor, postprocessor): normalise inputs, unnormalise the action."""
    s = make_default_policy_processor_steps(config, dataset_stats)
    normalize, unnormalize = fast_steps(s.normalize, s.unnormalize)
    return make_policy_processor_pipelines(
        input_steps=[s.rename_observations, s.add_batch_dim, s.to_device, normalize],
        output_steps=[unnormalize, s.to_cpu],
    )
