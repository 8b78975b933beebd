"""disc_modules: DISC hypernetworks as TorchRL / TensorDict components."""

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
from disc_modules.target import LinearLayout, TargetSpec, UnsupportedTargetError

__version__ = "0.1.0"

__all__ = [
    "TargetSpec",
    "LinearLayout",
    "UnsupportedTargetError",
    "HyperConfig",
    "HyperPolicy",
    "RefinementStep",
    "WeightInitNetwork",
    "ParamTokenizer",
    "ForwardSimulator",
    "BackwardSimulator",
    "MetaUpdate",
]
