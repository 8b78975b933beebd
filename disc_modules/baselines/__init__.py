"""Baselines under the same harness: HyperZero, HyPoGen (hypernetworks) and FiLM, Octo-style, DP (entangled)."""

from disc_modules.baselines.diffusion import DiffusionChunkLoss, DiffusionConfig, DiffusionPolicy
from disc_modules.baselines.film import FiLMConfig, FiLMPolicy
from disc_modules.baselines.hyperzero import HyperZero, HyperZeroConfig
from disc_modules.baselines.hypogen import HyPoGen, HyPoGenConfig
from disc_modules.baselines.lora import LoRAConfig, LoRAReport, add_lora, merge_lora
from disc_modules.baselines.octo import OctoConfig, OctoStylePolicy

__all__ = [
    "HyperZero",
    "HyperZeroConfig",
    "HyPoGen",
    "HyPoGenConfig",
    "FiLMPolicy",
    "FiLMConfig",
    "OctoStylePolicy",
    "OctoConfig",
    "DiffusionPolicy",
    "DiffusionConfig",
    "DiffusionChunkLoss",
    "LoRAConfig",
    "LoRAReport",
    "add_lora",
    "merge_lora",
]
