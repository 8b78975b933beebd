"""Action-chunk targets for behaviour cloning."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, ACTION_KEY, EPISODE_KEY

__all__ = ["add_action_chunks"]


def add_action_chunks(data: TensorDictBase, horizon: int = 8) -> TensorDictBase:
    """Add the next ``horizon`` actions of each transition and their pad mask.

    Transitions of an episode must be contiguous and in time order (as
    collected / imported). Steps past the episode end repeat its last action
    and are marked ``True`` in ``"action_is_pad"``, so the loss ignores them.

    The same targets as TorchRL's ``ActionChunkTransform(horizon)`` applied to each
    episode as one ``[1, T, A]`` window (tested in ``tests/test_data_chunks.py``).
    Why not that transform itself (TorchRL 0.15 source,
    ``envs/transforms/_action.py``): it works on time-structured ``[B, T, A]``
    windows, while the store holds flat transitions of episodes of different
    lengths; using it means one call per episode (thousands per store) or padding
    every episode to the longest, where this is one gather over the whole store.

    Args:
        data: TensorDict ``[N]`` with ``"action"`` ``(N, A)`` and ``"episode"`` ``(N,)``.
        horizon: H.

    Returns:
        ``data`` with ``("vla_action","chunk")`` ``(N, H, A)`` and ``"action_is_pad"`` ``(N, H)``.
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}.")
    actions, episode = data.get(ACTION_KEY), data.get(EPISODE_KEY)
    n = actions.shape[0]
    if n and not _contiguous(episode):
        raise ValueError("Transitions of each episode must be contiguous to build action chunks.")
    index = torch.arange(n).unsqueeze(1) + torch.arange(horizon)  # (N, H)
    clipped = index.clamp_max(n - 1)
    is_pad = (index >= n) | (episode[clipped] != episode.unsqueeze(1))
    # last valid index of each row's episode: the first padded step repeats it
    last = torch.where(is_pad, torch.full_like(index, -1), index).amax(1, keepdim=True)  # (N, 1)
    source = torch.where(is_pad, last, index)
    data.set(ACTION_CHUNK_KEY, actions[source])  # (N, H, A)
    data.set(ACTION_IS_PAD_KEY, is_pad)
    return data


def _contiguous(episode: torch.Tensor) -> bool:
    changes = torch.nonzero(episode[1:] != episode[:-1]).numel()
    return changes + 1 == torch.unique(episode).numel()
