"""Pre- and post-processing of the SFM policy: LeRobot's standard pipelines.

Pre: rename observations -> add batch dim -> to device -> normalize (STATE, ENV, ACTION min/max,
VISUAL mean/std, as ``SFMConfig.normalization_mapping`` says). Post: unnormalize -> to cpu. The step
names are LeRobot's, so eval and fine-tuning overrides (keyed by step name) apply.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_sfm import SFMConfig


def make_sfm_pre_post_processors(
    config: SFMConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The ``(preprocessor, postprocessor)`` pair for ``config``, normalizing with ``dataset_stats``."""
    return make_default_pre_post_processors(config, dataset_stats)
