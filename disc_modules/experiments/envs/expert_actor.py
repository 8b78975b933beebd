"""A scripted Meta-World expert as a TorchRL policy (a TensorDict module).

Demo collection rolls it out with TorchRL's ``env.rollout`` on
:func:`~disc_modules.experiments.envs.torchrl_metaworld.make_expert_env`, so the stored
episodes are TorchRL rollouts (``("next", "done")`` and friends included).
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from disc_modules.experiments.envs.metaworld import expert_policy
from disc_modules.keys import ACTION_KEY, EXPERT_STATE_KEY

__all__ = ["ScriptedExpertActor"]


class ScriptedExpertActor(TensorDictModuleBase):
    """Writes the scripted expert's action, clipped to [-1, 1], for each state.

    The expert reads the simulator's float64 state (``"expert_state"``), not the
    float32 observation: Meta-World's experts are computed in float64, and on the
    float32 copy their actions differ on most steps (by rounding), which would
    change every demo.

    Args:
        task: Meta-World or shared-scene task name (its expert is
            :func:`~disc_modules.experiments.envs.metaworld.expert_policy`).
        expert: an object with ``get_action(state) -> (4,)`` to use instead.

    Reads ``"expert_state"`` ``(*B, D)`` float64; writes ``"action"`` ``(*B, 4)`` float32.
    """

    in_keys = [EXPERT_STATE_KEY]
    out_keys = [ACTION_KEY]

    def __init__(self, task: str, expert=None):
        super().__init__()
        self.task = task
        self.expert = expert if expert is not None else expert_policy(task)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        states = td.get(EXPERT_STATE_KEY).cpu().numpy()  # (*B, D) float64
        flat = states.reshape(-1, states.shape[-1])
        actions = np.stack([np.clip(self.expert.get_action(s), -1.0, 1.0) for s in flat])
        actions = actions.astype(np.float32).reshape(*states.shape[:-1], -1)  # (*B, 4)
        td.set(ACTION_KEY, torch.from_numpy(actions).to(td.device or "cpu"))
        return td
