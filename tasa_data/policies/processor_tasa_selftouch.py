"""Pre/post-processors of the self-touch FCN: min-max normalisation from dataset statistics, device moves.

The preprocessor normalises q_t, T_t and the command (lerobot's MIN_MAX, [-1, 1]); the postprocessor only
moves results to the CPU, because `select_action` already returns s_hat in tactile counts. The
normaliser is lerobot's with the min-max arithmetic precomputed (processor_steps.py).
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from tasa_data.policies.configuration_tasa_selftouch import TasaSelftouchConfig
from tasa_data.policies.processor_steps import fast_steps


def make_tasa_selftouch_pre_post_processors(
    config: TasaSelftouchConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]], PolicyProcessorPipeline[PolicyAction, PolicyAction]
]:
    """(preprocessor, postprocessor) with the dataset's min/max statistics."""
    s = make_default_policy_processor_steps(config, dataset_stats)
    normalize, _ = fast_steps(s.normalize, s.unnormalize)
    return make_policy_processor_pipelines(
        input_steps=[s.rename_observations, s.add_batch_dim, s.to_device, normalize],
        output_steps=[s.to_cpu],
    )
