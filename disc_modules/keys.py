"""TensorDict keys used across the library.

Data and environment keys reuse TorchRL's VLA schema (``torchrl.data.vla.schema``)
so that replay buffers, envs and losses from TorchRL read the same entries. The
library's own intermediates live under the ``"disc"`` namespace.
"""

from __future__ import annotations

from torchrl.data.vla.schema import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    OBSERVATION_KEY,
    STATE_KEY,
)

__all__ = [
    # TorchRL VLA schema (data / env keys)
    "ACTION_CHUNK_KEY",
    "ACTION_IS_PAD_KEY",
    "ACTION_KEY",
    "IMAGE_KEY",
    "INSTRUCTION_KEY",
    "OBSERVATION_KEY",
    "STATE_KEY",
    # extra observation keys
    "WRIST_IMAGE_KEY",
    "TASK_ID_KEY",
    "EPISODE_KEY",
    "STEP_KEY",
    "EXPERT_STATE_KEY",
    "DONE_KEYS",
    # disc namespace
    "DISC",
    "TASK_TOKENS_KEY",
    "TASK_MASK_KEY",
    "TASK_EMBED_KEY",
    "TASK_INDEX_KEY",
    "PARAMS_KEY",
    "PARAM_TOKENS_KEY",
    "ACTIVATIONS_KEY",
    "PSEUDO_GRADS_KEY",
    "OBS_FEATURES_KEY",
    "STEP_SIZE_KEY",
]

#: Second camera (wrist / eye-in-hand), stored beside ``IMAGE_KEY``.
WRIST_IMAGE_KEY = ("observation", "wrist_image")
#: Integer task id of a transition (index into the data set's task list).
TASK_ID_KEY = "task_id"
#: Integer episode id of a transition (unique over the whole storage).
EPISODE_KEY = "episode"
#: Time step of a transition inside its episode.
STEP_KEY = "step"
#: The simulator's own (float64) state, written by demo-collection envs for the
#: scripted expert only (never stored, never read by a policy): Meta-World's experts
#: computed on the float32 observation give other actions on most steps.
EXPERT_STATE_KEY = "expert_state"
#: TorchRL's end-of-step flags ``(N, 1)`` bool each: done, terminated, truncated.
#: Every stored task holds them (older stores and imports get them on read).
DONE_KEYS = (("next", "done"), ("next", "terminated"), ("next", "truncated"))

DISC = "disc"
#: Frozen text-encoder token features, ``(B, L, task_dim)``.
TASK_TOKENS_KEY = (DISC, "task_tokens")
#: Boolean mask of valid text tokens (``True`` = real token), ``(B, L)``.
TASK_MASK_KEY = (DISC, "task_mask")
#: Task tokens projected to the hypernetwork width, ``(B, L, d)``.
TASK_EMBED_KEY = (DISC, "task_embed")
#: For each observation row, the row of the task batch whose parameters it uses, ``(N,)``.
TASK_INDEX_KEY = (DISC, "task_index")
#: Generated target parameters: a TensorDict laid out as ``TensorDict.from_module(target)``.
PARAMS_KEY = (DISC, "params")
#: One token per output neuron (row) of each target layer: ``{layer: (B, out_i, d)}``.
PARAM_TOKENS_KEY = (DISC, "param_tokens")
#: Pseudo-activations, one token per neuron: ``{"0": (B, in_0, d), layer: (B, out_i, d)}``.
ACTIVATIONS_KEY = (DISC, "activations")
#: Pseudo-gradients with respect to each layer's rows: ``{layer: (B, out_i, d)}``.
PSEUDO_GRADS_KEY = (DISC, "pseudo_grads")
#: Shared observation-encoder features fed to the target policy, ``(N, D_in)``.
OBS_FEATURES_KEY = (DISC, "obs_features")
#: Refinement step size ``eta_t`` of the step being run, one value per task, ``(B,)``.
STEP_SIZE_KEY = (DISC, "step_size")
