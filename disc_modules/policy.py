"""DISCPolicy: instruction + observation TensorDict in, action chunk out (TorchRL-ready)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from disc_modules.hyper.policy import HyperConfig, HyperPolicy
from disc_modules.keys import (
    ACTION_CHUNK_KEY,
    ACTION_KEY,
    INSTRUCTION_KEY,
    PARAMS_KEY,
    TASK_MASK_KEY,
    TASK_TOKENS_KEY,
)
from disc_modules.language import FrozenTextEncoder
from disc_modules.target import TargetApply, TargetSpec
from disc_modules.vision import ObsEncoderConfig, ObservationEncoder

__all__ = [
    "DISCPolicy",
    "TargetMLPConfig",
    "make_target_mlp",
    "read_instructions",
    "unique_instructions",
]


@dataclass
class TargetMLPConfig:
    """The generated target policy: a plain MLP.

    Attributes:
        hidden: width of every hidden layer (paper: 320).
        depth: number of Linear layers (paper: 5, i.e. 4 hidden layers).
        activation: ``"relu"`` (paper), ``"gelu"`` or ``"silu"``.
    """

    hidden: int = 320
    depth: int = 5
    activation: str = "relu"


_ACTIVATIONS = {"relu": nn.ReLU, "gelu": nn.GELU, "silu": nn.SiLU}


def make_target_mlp(
    in_dim: int, out_dim: int, config: TargetMLPConfig | None = None
) -> nn.Sequential:
    """``in_dim -> hidden x (depth-1) -> out_dim`` MLP, no output squashing (as the authors)."""
    config = config or TargetMLPConfig()
    if config.depth < 1:
        raise ValueError(f"depth must be >= 1, got {config.depth}.")
    if config.activation not in _ACTIVATIONS:
        raise ValueError(
            f"activation must be one of {sorted(_ACTIVATIONS)}, got {config.activation!r}."
        )
    dims = [in_dim] + [config.hidden] * (config.depth - 1) + [out_dim]
    layers: list[nn.Module] = []
    for i in range(config.depth):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < config.depth - 1:
            layers.append(_ACTIVATIONS[config.activation]())
    return nn.Sequential(*layers)


def read_instructions(tensordict: TensorDictBase, key: NestedKey, n: int) -> list[str]:
    """The ``n`` instruction strings of a flattened batch (one shared string is broadcast)."""
    value = tensordict.get(key)
    if hasattr(value, "tolist"):
        value = value.tolist()
    elif hasattr(value, "data") and not isinstance(value, torch.Tensor):
        value = value.data
    if isinstance(value, str):
        return [value] * n
    flat: list = []

    def walk(v):
        if isinstance(v, (list, tuple)):
            for x in v:
                walk(x)
        else:
            flat.append(v)

    walk(value)
    if len(flat) == 1 and n > 1:
        flat = flat * n
    if len(flat) != n:
        raise ValueError(f"Got {len(flat)} instructions at {key!r} for a batch of {n}.")
    return flat


def unique_instructions(instructions: list[str]) -> tuple[list[str], torch.Tensor]:
    """Distinct instructions in first-seen order and each row's index into them."""
    index: dict[str, int] = {}
    inverse = [index.setdefault(text, len(index)) for text in instructions]
    return list(index), torch.tensor(inverse, dtype=torch.long)


class DISCPolicy(TensorDictModuleBase):
    """Encoders + :class:`HyperPolicy` + generated target, as one TorchRL actor.

    Reads the TorchRL VLA keys (instruction string, images, state) and writes
    an action chunk ``(*B, H, A)`` plus its first action. Parameters are
    generated once per *distinct* instruction in the batch; in eval mode they
    are cached and reused while the instructions stay the same ("generate
    once, act many"); in train mode they are regenerated on every call so the
    hypernetwork receives gradients.

    The two halves are keyed modules of their own: ``hyper`` (a
    ``TensorDictSequential`` on a ``[K]`` tensordict of distinct instructions) and
    ``target`` (:class:`~disc_modules.target.TargetApply`) after the observation
    encoder on the ``[N]`` observations. They are joined here in code rather than
    in one ``TensorDictSequential`` because a tensordict cannot hold the ``[K]``
    parameters beside ``[N]`` observations (nested batch sizes must share a
    prefix), and ``K`` is known only after the instructions are de-duplicated.

    Args:
        hyper: the hypernetwork (its spec's output must be ``horizon * action_dim``).
        obs_encoder: shared observation encoder (its ``feature_dim`` must equal
            the target's input width).
        text_encoder: frozen text encoder (kept outside the module tree).
        action_dim: A.
        horizon: H, the action chunk length (paper: 8).

    Keyword Args:
        instruction_key, action_chunk_key, action_key: TensorDict keys.
    """

    def __init__(
        self,
        hyper: HyperPolicy,
        obs_encoder: ObservationEncoder,
        text_encoder: FrozenTextEncoder,
        action_dim: int,
        horizon: int = 8,
        *,
        instruction_key: NestedKey = INSTRUCTION_KEY,
        action_chunk_key: NestedKey = ACTION_CHUNK_KEY,
        action_key: NestedKey = ACTION_KEY,
    ):
        super().__init__()
        spec = hyper.spec
        if spec.out_features != action_dim * horizon:
            raise ValueError(
                f"Target outputs {spec.out_features} values; expected action_dim*horizon = "
                f"{action_dim}*{horizon} = {action_dim * horizon}."
            )
        if spec.in_features != obs_encoder.feature_dim:
            raise ValueError(
                f"Target input width {spec.in_features} != observation features {obs_encoder.feature_dim}."
            )
        if hyper.task_dim != text_encoder.feature_dim:
            raise ValueError(
                f"HyperPolicy task_dim={hyper.task_dim} but the text encoder gives {text_encoder.feature_dim}."
            )
        self.hyper = hyper
        self.obs_encoder = obs_encoder
        self.target = TargetApply(spec)
        self.__dict__["text_encoder"] = text_encoder  # frozen, outside the module tree on purpose
        self.action_dim = action_dim
        self.horizon = horizon
        self.instruction_key = instruction_key
        self.in_keys = [instruction_key, *obs_encoder.in_keys]
        self.out_keys = [action_chunk_key, action_key]
        self._cached: tuple[tuple, TensorDictBase] | None = None
        #: generate one parameter set per *row* instead of per distinct instruction
        #: (what the authors' trainer does; only useful to measure what dedupe saves)
        self.per_sample_generation = False
        #: instructions generated per call when gradients are off (see :meth:`generate`)
        self.generation_chunk = 8

    @property
    def spec(self) -> TargetSpec:
        return self.hyper.spec

    @property
    def device(self) -> torch.device:
        return next(self.hyper.parameters()).device

    def train(self, mode: bool = True) -> DISCPolicy:
        self._cached = None
        return super().train(mode)

    def generate(self, instructions: list[str]) -> TensorDictBase:
        """Target parameters for each instruction: TensorDict with batch ``[K]``.

        Without gradients, many instructions are generated ``generation_chunk``
        at a time: a whole batch's activations (90 x 1,336 row tokens in the paper
        preset) fall out of cache, and one batch of 90 cost more per instruction
        than chunks of 8 (``results/latency_cpu_generation.md``). Training
        batches (K <= 16) are one call.
        """
        chunk = self.generation_chunk
        if not torch.is_grad_enabled() and len(instructions) > chunk:
            parts = [
                self.generate(instructions[i : i + chunk])
                for i in range(0, len(instructions), chunk)
            ]
            return torch.cat(parts, 0)
        tokens, mask = self.text_encoder.encode(instructions)
        device = self.device
        td = TensorDict(
            {TASK_TOKENS_KEY: tokens.to(device), TASK_MASK_KEY: mask.to(device)},
            batch_size=[len(instructions)],
        )
        return self.hyper(td).get(PARAMS_KEY)

    def _cache_key(self, instructions: list[str]) -> tuple:
        """What the cached parameters depend on: the instructions, the device and
        every hypernetwork parameter's storage and in-place version counter
        (``load_state_dict`` and an optimizer step bump the version; ``.to()``
        swaps the storage without bumping it) and the parameters' device and dtype."""
        first = next(self.hyper.parameters())
        versions = tuple((p.data_ptr(), p._version) for p in self.hyper.parameters())
        return (tuple(instructions), first.device, first.dtype, versions)

    def params_for(self, instructions: list[str]) -> TensorDictBase:
        """Generated parameters for distinct ``instructions``, from the eval cache when valid.

        The cache is used only in eval mode with gradients off ("generate once,
        act many") and is keyed on :meth:`_cache_key`, so new weights, a new
        device or new instructions regenerate.
        """
        use_cache = not self.training and not torch.is_grad_enabled()
        key = self._cache_key(instructions) if use_cache else None
        if use_cache and self._cached is not None and self._cached[0] == key:
            return self._cached[1]
        params = self.generate(instructions)
        self._cached = (key, params.detach()) if use_cache else None
        return params

    def act(
        self, params: TensorDictBase, obs: TensorDictBase, task_index: torch.Tensor
    ) -> torch.Tensor:
        """Action chunks ``(N, H, A)`` for a flat batch of observations."""
        features = self.obs_encoder(obs)  # (N, D_in)
        out = self.target.run(params, features, task_index)  # (N, H*A) fp32
        return out.unflatten(-1, (self.horizon, self.action_dim))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch) != 1 else tensordict
        n = flat.batch_size[0]
        instructions = read_instructions(flat, self.instruction_key, n)
        if self.per_sample_generation:  # the authors' scheme, kept as a reference for benchmarks
            distinct, inverse = instructions, torch.arange(n)
        else:
            distinct, inverse = unique_instructions(instructions)
        params = self.params_for(distinct)
        chunk = self.act(params, flat.select(*self.obs_encoder.in_keys), inverse.to(self.device))
        chunk = chunk.reshape(*batch, self.horizon, self.action_dim)
        tensordict.set(self.out_keys[0], chunk)
        tensordict.set(self.out_keys[1], chunk[..., 0, :])
        return tensordict

    # --------------------------------------------------------------- build
    @classmethod
    def build(
        cls,
        text_encoder: FrozenTextEncoder,
        obs_config: ObsEncoderConfig,
        action_dim: int,
        horizon: int = 8,
        target: TargetMLPConfig | None = None,
        hyper: HyperConfig | None = None,
    ) -> DISCPolicy:
        """Assemble a policy from configs (the presets call this)."""
        obs_encoder = ObservationEncoder(obs_config)
        mlp = make_target_mlp(obs_encoder.feature_dim, action_dim * horizon, target)
        hyper_cfg = hyper or HyperConfig()
        hyper_cfg = HyperConfig(**{**hyper_cfg.__dict__, "task_dim": text_encoder.feature_dim})
        hp = HyperPolicy.from_config(TargetSpec.from_module(mlp), hyper_cfg)
        return cls(hp, obs_encoder, text_encoder, action_dim, horizon)
