"""Small TorchRL transforms the envs of this library share."""

from __future__ import annotations

from tensordict import NonTensorData, TensorDictBase
from torchrl.data import NonTensor
from torchrl.envs.transforms import Transform

from disc_modules.keys import INSTRUCTION_KEY

__all__ = ["InstructionTransform"]


class InstructionTransform(Transform):
    """Writes the episode's language instruction into every reset and step output.

    TorchRL has no transform that attaches a constant string to an env's
    observations, so this small one does (policies read it at
    ``"language_instruction"``, the VLA schema key).

    Args:
        instruction: the task's instruction, or a list: episode ``k`` (counted
            from the first reset) uses ``instruction[k % len]`` (e.g. held-out
            paraphrases cycled over the evaluation episodes).
        key: where to write it.
    """

    def __init__(self, instruction: str | list[str], key=INSTRUCTION_KEY):
        super().__init__(in_keys=[], out_keys=[key])
        self.instructions = [instruction] if isinstance(instruction, str) else list(instruction)
        if not self.instructions or not all(isinstance(t, str) for t in self.instructions):
            raise ValueError("InstructionTransform needs a string or a non-empty list of strings.")
        self.instruction = self.instructions[0]
        self._episode = 0

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(
            self.out_keys[0], NonTensorData(self.instruction, batch_size=next_tensordict.batch_size)
        )
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        self.instruction = self.instructions[self._episode % len(self.instructions)]
        self._episode += 1
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        observation_spec[self.out_keys[0]] = NonTensor(
            shape=observation_spec.shape,
            device=observation_spec.device,
            example_data=self.instruction,
        )
        return observation_spec
