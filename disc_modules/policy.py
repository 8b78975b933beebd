"""DISCPolicy: instruction + observation TensorDict in, action chunk out (TorchRL-ready)."""

from __future__ import annotations

import warnings
from dataclasses import replace
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from disc_modules.configuration import ACTIVATIONS as _ACTIVATIONS
from disc_modules.configuration import ConfigError, DISCConfig, TargetMLPConfig
from disc_modules.hyper.policy import HyperConfig, HyperPolicy
from disc_modules.keys import (
    ACTION_CHUNK_KEY,
    ACTION_KEY,
    INSTRUCTION_KEY,
    PARAMS_KEY,
    TASK_MASK_KEY,
    TASK_TOKENS_KEY,
)
from disc_modules.language import FrozenTextEncoder, text_config_of
from disc_modules.target import TargetApply, TargetSpec
from disc_modules.vision import ObsEncoderConfig, ObservationEncoder

__all__ = [
    "DISCPolicy",
    "TargetMLPConfig",
    "make_target_mlp",
    "read_instructions",
    "unique_instructions",
]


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

    Examples:
        >>> import tempfile
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from disc_modules import DISCConfig, DISCPolicy, TargetMLPConfig
        >>> from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY, INSTRUCTION_KEY, STATE_KEY
        >>> config = DISCConfig.from_preset(  # a tiny cpu preset on Meta-World states
        ...     "cpu", action_dim=4, horizon=2, target=TargetMLPConfig(hidden=16, depth=2),
        ...     d_model=16, num_heads=2, win_layers=1,
        ... )
        >>> policy = DISCPolicy.from_config(config).eval()  # loads the packaged MiniLM
        >>> obs = TensorDict(
        ...     {
        ...         INSTRUCTION_KEY: ["open the drawer", "close the drawer", "open the drawer"],
        ...         STATE_KEY: torch.randn(3, 39),
        ...     },
        ...     batch_size=[3],
        ... )
        >>> with torch.no_grad():
        ...     out = policy(obs)  # parameters generated for the 2 distinct instructions
        >>> out[ACTION_CHUNK_KEY].shape, out[ACTION_KEY].shape
        (torch.Size([3, 2, 4]), torch.Size([3, 4]))
        >>> torch.equal(out[ACTION_KEY], out[ACTION_CHUNK_KEY][:, 0])  # the chunk's first action
        True
        >>> with tempfile.TemporaryDirectory() as tmp, torch.no_grad():
        ...     loaded = DISCPolicy.from_pretrained(policy.save_pretrained(tmp))
        ...     again = loaded(obs.clone())
        >>> loaded.config == config, torch.equal(again[ACTION_KEY], out[ACTION_KEY])
        (True, True)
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
        #: the :class:`~disc_modules.configuration.DISCConfig` this policy was built from
        #: (set by :meth:`from_config` and :meth:`build`; ``None`` for a policy assembled
        #: from parts, e.g. the HyperZero / HyPoGen baselines)
        self.config: DISCConfig | None = None
        self._policy_config = None  # a HyperZero / HyPoGen config (see policy_config)

    @property
    def policy_config(self):
        """The registered config that rebuilds this policy: :attr:`config` for DISC, a
        HyperZero / HyPoGen config (:mod:`disc_modules.policy_configs`) for those
        baselines, ``None`` when assembled from parts."""
        return self._policy_config if self._policy_config is not None else self.config

    @policy_config.setter
    def policy_config(self, value) -> None:
        if isinstance(value, DISCConfig):
            self.config, self._policy_config = value, None
        else:
            self._policy_config = value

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
        """Assemble a policy from configs (the presets call this).

        ``hyper.task_dim`` is taken from ``text_encoder``; the policy's :attr:`config`
        names the encoder by where it was loaded from (``text.model=None`` for the
        packaged MiniLM).
        """
        hyper_cfg = replace(hyper or HyperConfig(), task_dim=text_encoder.feature_dim)
        config = DISCConfig(
            text=text_config_of(text_encoder),
            obs=obs_config,
            hyper=hyper_cfg,
            target=target or TargetMLPConfig(),
            action_dim=action_dim,
            horizon=horizon,
        )
        return cls.from_config(config, text_encoder)

    @classmethod
    def from_config(
        cls, config: DISCConfig, text_encoder: FrozenTextEncoder | None = None
    ) -> DISCPolicy:
        """A new (randomly initialised) policy of ``config``.

        Args:
            config: the :class:`~disc_modules.configuration.DISCConfig`.
            text_encoder: the frozen encoder; ``None`` loads the one ``config.text``
                names (the packaged MiniLM by default).

        Raises:
            ConfigError: an invalid config, or an encoder whose token width is not
                ``config.hyper.task_dim`` or whose ``max_length`` is not
                ``config.text.max_length``.
        """
        config = DISCConfig.from_dict(config.to_dict())  # validated, and a copy of its own
        if text_encoder is None:
            text_encoder = FrozenTextEncoder.from_config(config.text)
        if text_encoder.feature_dim != config.hyper.task_dim:
            raise ConfigError(
                f"hyper.task_dim: {config.hyper.task_dim} but the text encoder "
                f"({text_encoder.name}) gives {text_encoder.feature_dim}-dim tokens; set "
                f"hyper.task_dim={text_encoder.feature_dim} (from_preset(..., "
                f"task_dim={text_encoder.feature_dim})) or pass the encoder the config names."
            )
        pooling = getattr(text_encoder, "pooling", "tokens")
        if pooling != config.text.pooling:
            raise ConfigError(
                f"text.pooling: {config.text.pooling!r} but the text encoder gives {pooling!r} "
                f"features; set text.pooling={pooling!r} or load the encoder from the config."
            )
        length = getattr(text_encoder, "max_length", config.text.max_length)
        if length != config.text.max_length:
            raise ConfigError(
                f"text.max_length: {config.text.max_length} but the text encoder reads "
                f"{length} tokens; set text.max_length={length} or load the encoder with "
                f"FrozenTextEncoder.from_config(config.text)."
            )
        obs_encoder = ObservationEncoder(config.obs)
        mlp = make_target_mlp(
            obs_encoder.feature_dim, config.action_dim * config.horizon, config.target
        )
        hp = HyperPolicy.from_config(TargetSpec.from_module(mlp), config.hyper)
        policy = cls(hp, obs_encoder, text_encoder, config.action_dim, config.horizon)
        policy.config = config
        return policy

    # ------------------------------------------------------ save / load
    def save_pretrained(self, directory: str | Path) -> Path:
        """Write ``config.json`` and ``model.safetensors`` into ``directory``.

        Each file is written under a temporary name and moved into place
        (``os.replace``), so a reader sees an old or a new file, never a partial one;
        the weights are replaced first, the config last. The weights file's metadata
        records the text encoder's fingerprint (checked by :meth:`from_pretrained`);
        the text encoder's own weights are not saved.

        Returns:
            ``directory``.

        Raises:
            ValueError: the policy has no :attr:`config` (assembled from parts: use
                :func:`disc_modules.io.save_policy`), or LoRA-parametrized weights.
            ConfigError: its config no longer describes its modules (edited after
                the build).
        """
        from disc_modules.pretrained import write_pretrained

        if self.policy_config is None:
            raise ValueError(
                "This policy has no DISCConfig (it was assembled from parts); build it with "
                "DISCPolicy.from_config, or save it with disc_modules.io.save_policy."
            )
        return write_pretrained(self, directory, _build_any)

    @classmethod
    def from_pretrained(
        cls, path_or_name: str | Path, text_encoder: FrozenTextEncoder | None = None
    ) -> DISCPolicy:
        """Load a trained policy, in eval mode; no code from the files is executed.

        Args:
            path_or_name: one of

                * a directory written by :meth:`save_pretrained` (``config.json`` +
                  ``model.safetensors``);
                * a ``.safetensors`` file written by :func:`disc_modules.io.save_policy`
                  (what the recipes write; a file of an earlier revision is converted by
                  :mod:`disc_modules.experiments.migrate`);
                * a release name (:data:`disc_modules.release.RELEASES`, e.g.
                  ``"metaworld-ml45-state"``), when no such path exists.
            text_encoder: the frozen encoder the policy was trained with. ``None``: the
                packaged MiniLM, allowed only when the policy was trained with it (a
                path or Hub name stored in a file is never opened).

        The config is parsed with ``json`` and validated
        (:meth:`DISCConfig.from_dict`), the policy is built on the ``meta`` device and
        its shapes compared with the weights file's before anything is allocated, any
        ``obs.pretrained_weights`` path is ignored (every weight is in the file), and a
        text encoder other than the one recorded in the weights is refused.

        Raises:
            FileNotFoundError: nothing at ``path_or_name`` and no such release.
            disc_modules.io.PolicyFileError: an invalid config or weights file, another
                text encoder than the trained one, or tensors that do not fit the config.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from disc_modules import DISCPolicy
            >>> from disc_modules.keys import ACTION_CHUNK_KEY, INSTRUCTION_KEY, STATE_KEY
            >>> policy = DISCPolicy.from_pretrained("metaworld-ml45-state")
            >>> policy.config.hyper.rows_per_token, policy.config.ensemble_decay
            (4, -0.5)
            >>> obs = TensorDict(
            ...     {INSTRUCTION_KEY: ["open the drawer"], STATE_KEY: torch.zeros(1, 39)},
            ...     batch_size=[1],
            ... )
            >>> with torch.no_grad():
            ...     policy(obs)[ACTION_CHUNK_KEY].shape
            torch.Size([1, 8, 4])
        """
        from disc_modules.pretrained import read_pretrained, resolve_pretrained

        path = resolve_pretrained(path_or_name)
        if path.is_dir():
            policy = read_pretrained(path, text_encoder, _build_any)
            if not isinstance(policy, cls):
                from disc_modules.policy_file import PolicyFileError

                raise PolicyFileError(
                    f"{path} holds a {type(policy).__name__} ({policy.policy_config.policy!r}), "
                    f"not a {cls.__name__}; load it with disc_modules.load_pretrained."
                )
        else:
            policy = cls._from_policy_file(path, text_encoder)
        return policy.eval()

    @classmethod
    def _from_policy_file(cls, path: Path, text_encoder: FrozenTextEncoder | None) -> DISCPolicy:
        from disc_modules import policy_file as pf
        from disc_modules.pretrained import read_file_build

        build = read_file_build(path)
        name = build["policy"]
        if name not in ("disc", "hyperzero", "hypogen"):
            raise pf.PolicyFileError(
                f"{path} holds a {name!r} policy; DISCPolicy.from_pretrained loads DISC "
                "(and HyperZero, HyPoGen) policies: use disc_modules.load_pretrained."
            )
        # meta build, shape and encoder checks, as disc_modules.io.load_policy
        policy = pf.load_checked(path, build, text_encoder, _build_from_record)
        if not isinstance(policy, cls):  # pragma: no cover
            raise pf.PolicyFileError(f"{path} did not rebuild into a DISCPolicy.")
        return policy


def _build_from_record(build: dict, text_encoder: FrozenTextEncoder) -> DISCPolicy:
    from disc_modules.policy_file import recorded_config

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # random-init backbones are overwritten by the file
        return _build_any(recorded_config(build), text_encoder)


def _build_any(config, text_encoder: FrozenTextEncoder) -> nn.Module:
    """A new policy of a DISC config, or of a baseline config that runs in a
    :class:`DISCPolicy` (HyperZero, HyPoGen; :mod:`disc_modules.policy_configs`)."""
    if isinstance(config, DISCConfig):
        return DISCPolicy.from_config(config, text_encoder)
    return config.build(text_encoder)
