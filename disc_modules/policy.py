"""DISCPolicy: instruction + observation TensorDict in, action chunk out (TorchRL-ready)."""

from __future__ import annotations

import json
import os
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
from disc_modules.language import FrozenTextEncoder, TextEncoderConfig, default_text_model_path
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
        from safetensors.torch import save_model

        from disc_modules import policy_file
        from disc_modules.guards import _file_mode, atomic_write_text

        if self.config is None:
            raise ValueError(
                "This policy has no DISCConfig (it was assembled from parts, e.g. a "
                "HyperZero / HyPoGen baseline); save it with disc_modules.io.save_policy."
            )
        policy_file._refuse_parametrized(self)
        config_text = self.config.to_json()
        with torch.device("meta"), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="ObservationEncoder: no pretrained")
            skeleton = type(self).from_config(self.config, self.text_encoder)
        mine = {k: tuple(v.shape) for k, v in self.state_dict().items()}
        problems = policy_file._shape_problems(skeleton.state_dict(keep_vars=True), mine)
        if problems:
            raise ConfigError(
                f"config: it no longer describes this policy's modules ({problems}); "
                "was policy.config edited after the build?"
            )
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        # one metadata entry: safetensors writes several in a random order, and a release
        # rewritten from the same tensors should be the same bytes
        record = {
            "version": PRETRAINED_FORMAT_VERSION,
            "policy_revision": policy_file.policy_revision("disc"),
            "text_encoder": self.text_encoder.fingerprint,
        }
        metadata = {PRETRAINED_FORMAT_KEY: json.dumps(record, sort_keys=True)}
        tmp, target = directory / f".{WEIGHTS_NAME}.tmp", directory / WEIGHTS_NAME
        try:
            save_model(self, str(tmp), metadata=metadata)
            os.chmod(tmp, _file_mode(target))  # safetensors writes 0600; weights are for all
            os.replace(tmp, target)
        finally:
            tmp.unlink(missing_ok=True)
        atomic_write_text(directory / CONFIG_NAME, config_text)
        return directory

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
                  (the format of earlier revisions; loaded by
                  :func:`~disc_modules.io.load_policy`, and :meth:`save_pretrained`
                  migrates it);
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
        from disc_modules.release import RELEASES, release_dir

        path = Path(path_or_name)
        if not path.exists() and str(path_or_name) in RELEASES:
            path = release_dir(str(path_or_name))
        if path.is_dir():
            policy = cls._from_directory(path, text_encoder)
        elif path.is_file():
            policy = cls._from_policy_file(path, text_encoder)
        else:
            raise FileNotFoundError(
                f"No policy at {path_or_name}: give a directory written by save_pretrained, "
                "a .safetensors file written by disc_modules.io.save_policy, or a release "
                f"name ({', '.join(RELEASES)})."
            )
        return policy.eval()

    @classmethod
    def _from_policy_file(cls, path: Path, text_encoder: FrozenTextEncoder | None) -> DISCPolicy:
        from disc_modules import policy_file as pf

        if PRETRAINED_FORMAT_KEY in pf._read_metadata(path):
            raise pf.PolicyFileError(
                f"{path} is the weights file of a save_pretrained directory; pass the "
                f"directory ({path.parent}), which holds its {CONFIG_NAME}."
            )
        build = pf.read_build(path)
        name = build.get("policy", "disc")
        if name != "disc":
            raise pf.PolicyFileError(
                f"{path} holds a {name!r} policy; DISCPolicy.from_pretrained loads DISC "
                "policies: use disc_modules.io.load_policy."
            )
        # meta build, shape and encoder checks, as disc_modules.io.load_policy
        policy = pf.load_checked(path, build, text_encoder, cls._from_build)
        if not isinstance(policy, cls) or policy.config is None:  # pragma: no cover
            raise pf.PolicyFileError(f"{path} did not rebuild into a DISCPolicy.")
        return policy

    @classmethod
    def _from_build(cls, build: dict, text_encoder: FrozenTextEncoder) -> DISCPolicy:
        """A new policy of a :func:`disc_modules.io.save_policy` build record (``"disc"``):
        its preset's sizes with the recorded ``hyper_overrides``, as
        :func:`disc_modules.presets.build_disc_policy` builds them."""
        from disc_modules.configuration import preset_sizes
        from disc_modules.policy_file import _obs_config

        hyper, target = preset_sizes(build["preset"])
        hyper = HyperConfig(**{**hyper.__dict__, **build.get("hyper_overrides", {})})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # random-init backbones are overwritten by the file
            return cls.build(
                text_encoder,
                _obs_config(build),
                build["action_dim"],
                build["horizon"],
                target,
                hyper,
            )

    @classmethod
    def _from_directory(cls, path: Path, text_encoder: FrozenTextEncoder | None) -> DISCPolicy:
        from safetensors.torch import load_model

        from disc_modules import policy_file as pf

        config_path, weights = path / CONFIG_NAME, path / WEIGHTS_NAME
        for needed in (config_path, weights):
            if not needed.is_file():
                raise pf.PolicyFileError(
                    f"{path} holds no {needed.name}: not a save_pretrained directory."
                )
        if config_path.stat().st_size > _MAX_CONFIG_BYTES:
            raise pf.PolicyFileError(
                f"{config_path} is {config_path.stat().st_size:,} bytes; a config is a few "
                "KB: the file is corrupt or crafted."
            )
        try:
            config = DISCConfig.from_json(config_path.read_text(encoding="utf-8"))
        except (ConfigError, UnicodeDecodeError) as err:
            raise pf.PolicyFileError(f"{config_path}: {err}") from None
        record = _pretrained_record(weights)
        fingerprint = record["text_encoder"]
        if text_encoder is None:
            if config.text.model is not None:
                raise pf.PolicyFileError(
                    f"{path} was trained with the text encoder {config.text.model!r}; pass it "
                    "(DISCPolicy.from_pretrained(path, FrozenTextEncoder.from_config("
                    "TextEncoderConfig(model=...)))): a path or name stored in a file is never "
                    "opened."
                )
            text_encoder = FrozenTextEncoder.from_config(config.text)
        pf._check_fingerprint(fingerprint, text_encoder, weights, config.text.model)
        # a path inside a file is never followed: every weight is in the weights file
        build = replace(config, obs=replace(config.obs, pretrained_weights=None))
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="ObservationEncoder: no pretrained")
            try:
                with torch.device("meta"):  # shapes only: a crafted size allocates nothing
                    skeleton = cls.from_config(build, text_encoder)
            except ConfigError as err:
                raise pf.PolicyFileError(f"{config_path}: {err}") from None
            pf._check_shapes(skeleton, weights, f"{config_path} describes", f"{CONFIG_NAME}")
            del skeleton
            policy = cls.from_config(build, text_encoder)
        load_model(policy, str(weights))
        policy.config = config
        return policy


#: file names of a :meth:`DISCPolicy.save_pretrained` directory (as Hugging Face's)
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
#: metadata entry marking a save_pretrained weights file, and its format version
PRETRAINED_FORMAT_KEY = "disc_pretrained"
PRETRAINED_FORMAT_VERSION = 1
_MAX_CONFIG_BYTES = 1 << 20


def _pretrained_record(path: Path) -> dict:
    """The validated ``disc_pretrained`` metadata of a save_pretrained weights file.

    Raises:
        PolicyFileError: not a save_pretrained file, an unreadable record, or weights
            trained under another definition of DISC (``policies.POLICY_REVISIONS``).
    """
    from disc_modules.policy_file import PolicyFileError, _read_metadata, policy_revision

    raw = _read_metadata(path).get(PRETRAINED_FORMAT_KEY)
    if raw is None:
        raise PolicyFileError(
            f"{path} was not written by DISCPolicy.save_pretrained "
            f"(no '{PRETRAINED_FORMAT_KEY}' metadata)."
        )
    try:
        record = json.loads(raw)
    except json.JSONDecodeError:
        record = None
    if not isinstance(record, dict) or not isinstance(record.get("text_encoder"), dict):
        raise PolicyFileError(f"{path}: its '{PRETRAINED_FORMAT_KEY}' metadata is unreadable.")
    if record.get("version") != PRETRAINED_FORMAT_VERSION:
        raise PolicyFileError(
            f"{path}: save_pretrained format {record.get('version')!r}; this library reads "
            f"{PRETRAINED_FORMAT_VERSION!r}."
        )
    recorded, current = record.get("policy_revision"), policy_revision("disc")
    if recorded != current:
        raise PolicyFileError(
            f"{path} was trained under revision {recorded!r} of the DISC policy; this "
            f"library builds revision {current} (disc_modules.policies.POLICY_REVISIONS)."
        )
    return record


def text_config_of(text_encoder: FrozenTextEncoder) -> TextEncoderConfig:
    """The :class:`~disc_modules.language.TextEncoderConfig` naming a loaded encoder:
    ``model=None`` for the packaged MiniLM, else where it was loaded from."""
    name = getattr(text_encoder, "name", None)
    try:
        packaged = name == default_text_model_path()
    except ImportError:  # pragma: no cover - the package is a dependency
        packaged = False
    return TextEncoderConfig(
        model=None if packaged else (name or "custom"),
        max_length=getattr(text_encoder, "max_length", TextEncoderConfig.max_length),
        pooling=getattr(text_encoder, "pooling", "tokens"),
    )
