"""Action chunks and task-grouped batches against TorchRL's own pieces."""

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import PromptGroupSampler
from torchrl.envs.transforms import ActionChunkTransform

from disc_modules.experiments.data.chunks import add_action_chunks
from disc_modules.experiments.data.sampler import TaskGroupedSampler
from disc_modules.keys import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    EPISODE_KEY,
    TASK_ID_KEY,
)


def test_chunks_equal_torchrls_action_chunk_transform_per_episode():
    lengths = [5, 1, 9, 3]
    actions = torch.randn(sum(lengths), 4)
    episode = torch.repeat_interleave(torch.arange(len(lengths)), torch.tensor(lengths))
    ours = add_action_chunks(
        TensorDict({ACTION_KEY: actions, EPISODE_KEY: episode}, [len(episode)]), 4
    )
    transform = ActionChunkTransform(chunk_size=4)
    start = 0
    for n in lengths:
        window = TensorDict({ACTION_KEY: actions[start : start + n].unsqueeze(0)}, [1, n])
        theirs = transform(window)
        assert torch.equal(ours[ACTION_CHUNK_KEY][start : start + n], theirs[ACTION_CHUNK_KEY][0])
        assert torch.equal(ours[ACTION_IS_PAD_KEY][start : start + n], theirs[ACTION_IS_PAD_KEY][0])
        start += n


def test_grouped_batches_have_the_layout_of_torchrls_prompt_group_sampler():
    task_ids = torch.arange(6).repeat_interleave(50)
    data = TensorDict({TASK_ID_KEY: task_ids, ACTION_KEY: torch.randn(300, 2)}, [300])
    layouts = []
    for sampler in (
        TaskGroupedSampler(task_ids, 3),
        PromptGroupSampler(num_groups=3, group_key=TASK_ID_KEY),
    ):
        buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(300), sampler=sampler, batch_size=12
        )
        buffer.extend(data)
        batch = buffer.sample()[TASK_ID_KEY].view(3, 4)  # rows: groups
        layouts.append((batch == batch[:, :1]).all().item() and batch[:, 0].unique().numel() == 3)
    assert layouts == [True, True]
