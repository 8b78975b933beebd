"""``make_disc_pre_post_processors``: LeRobot's processor pipelines of a DISC policy.

LeRobot finds this function by convention (``make_<type>_pre_post_processors``
in the ``processor_*`` module beside ``configuration_*``). DISC needs nothing
beyond LeRobot's standard steps, in its standard order:

* pre: rename observations -> add a batch dimension (the ``"task"`` string
  becomes a one-element list) -> move to ``config.device`` -> normalise with the
  dataset statistics and ``config.normalization_mapping``;
* post: unnormalise actions -> move to the CPU.

Because the library's in-model state statistics stay at identity in the plugin
(:mod:`lerobot_policy_disc.modeling_disc`), the normaliser here is the only one.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import (
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from .configuration_disc import DISCConfig

__all__ = ["make_disc_pre_post_processors"]


def make_disc_pre_post_processors(
    config: DISCConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The pre- and post-processor of a DISC policy.

    Args:
        config: the policy config (its features, device and normalisation mapping).
        dataset_stats: per feature ``{"mean", "std", "min", "max", ...}`` tensors
            (LeRobot's ``dataset.meta.stats``); ``None`` leaves every feature as is.

    Returns:
        ``(preprocessor, postprocessor)``; saved and reloaded by LeRobot beside the
        policy (``policy_preprocessor.json`` / ``policy_postprocessor.json``).
    """
    steps = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[
            steps.rename_observations,
            steps.add_batch_dim,
            steps.to_device,
            steps.normalize,
        ],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
