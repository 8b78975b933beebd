"""The DISC hypernetwork, block by block."""

from disc_modules.hyper.backward_sim import BackwardSimulator
from disc_modules.hyper.forward_sim import ForwardSimulator
from disc_modules.hyper.layers import CrossAttention, RowDecoder, RowEncoder
from disc_modules.hyper.meta_update import MetaUpdate
from disc_modules.hyper.policy import HyperConfig, HyperPolicy, TaskInputCheck, TaskProjection
from disc_modules.hyper.refine import ParamTokenizer, RefinementStep, StepSize, cosine_step_sizes
from disc_modules.hyper.win import WeightInitNetwork

__all__ = [
    # composition
    "HyperConfig",
    "HyperPolicy",
    "RefinementStep",
    "StepSize",
    "TaskInputCheck",
    # blocks
    "TaskProjection",
    "WeightInitNetwork",
    "ParamTokenizer",
    "ForwardSimulator",
    "BackwardSimulator",
    "MetaUpdate",
    # pieces
    "CrossAttention",
    "RowEncoder",
    "RowDecoder",
    "cosine_step_sizes",
]
