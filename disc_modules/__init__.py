"""disc_modules: DISC hypernetworks as TorchRL / TensorDict components.

Examples:
    >>> from disc_modules import DISCConfig, DISCPolicy
    >>> cfg = DISCConfig.from_preset("cpu_g4", action_dim=4)  # Meta-World states by default
    >>> cfg.name, cfg.obs.state_dim
    ('cpu_g4', 39)
"""

from disc_modules.augment import AugmentConfig
from disc_modules.configuration import ConfigError, DISCConfig, TargetMLPConfig
from disc_modules.hyper import (
    BackwardSimulator,
    ForwardSimulator,
    HyperConfig,
    HyperPolicy,
    MetaUpdate,
    ParamTokenizer,
    RefinementStep,
    WeightInitNetwork,
)
from disc_modules.language import TextEncoderConfig
from disc_modules.policy import DISCPolicy
from disc_modules.policy_configs import (
    POLICY_CONFIGS,
    DiffusionPolicyConfig,
    FiLMPolicyConfig,
    HyperZeroPolicyConfig,
    HyPoGenPolicyConfig,
    OctoPolicyConfig,
    load_pretrained,
    policy_config,
    policy_from_config,
    save_pretrained,
)
from disc_modules.target import LinearLayout, TargetSpec, UnsupportedTargetError
from disc_modules.vision import ObsEncoderConfig

__version__ = "0.1.0"

__all__ = [
    # one config per policy, and save / load (DISCPolicy.from_pretrained, .save_pretrained)
    "DISCConfig",
    "DISCPolicy",
    "ConfigError",
    "TextEncoderConfig",
    "ObsEncoderConfig",
    "AugmentConfig",
    "HyperConfig",
    "TargetMLPConfig",
    # every baseline's registered config, and building / saving / loading any policy
    "POLICY_CONFIGS",
    "FiLMPolicyConfig",
    "OctoPolicyConfig",
    "DiffusionPolicyConfig",
    "HyperZeroPolicyConfig",
    "HyPoGenPolicyConfig",
    "policy_config",
    "policy_from_config",
    "save_pretrained",
    "load_pretrained",
    # the hypernetwork and its blocks
    "HyperPolicy",
    "RefinementStep",
    "WeightInitNetwork",
    "ParamTokenizer",
    "ForwardSimulator",
    "BackwardSimulator",
    "MetaUpdate",
    # the generated target
    "TargetSpec",
    "LinearLayout",
    "UnsupportedTargetError",
]
