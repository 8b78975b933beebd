"""``DISCPolicy``: the library's DISC policy behind LeRobot's ``PreTrainedPolicy`` interface.

No model code lives here: the hypernetwork, the observation encoder, the
generated target and the temporal ensembling are :mod:`disc_modules`'. This
module turns LeRobot batches (flat ``"observation.*"`` keys, a ``"task"`` list of
instruction strings, ``"action"`` chunks with ``"action_is_pad"``) into the
library's calls, and back.

Normalisation is LeRobot's (see :mod:`lerobot_policy_disc.processor_disc`): the
library's in-model state statistics stay at identity in this policy.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from disc_modules import DISCConfig as LibraryConfig
from disc_modules.augment import AugmentConfig
from disc_modules.configuration import PACKAGED_TEXT_DIM, preset_sizes
from disc_modules.ensemble import TemporalEnsemble
from disc_modules.keys import ACTION_CHUNK_KEY, ACTION_KEY, IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY
from disc_modules.language import FrozenTextEncoder, TextEncoderConfig
from disc_modules.optim import param_groups
from disc_modules.policy import DISCPolicy as LibraryDISCPolicy
from disc_modules.policy import unique_instructions
from disc_modules.vision import ObsEncoderConfig
from lerobot.configs import NormalizationMode
from lerobot.policies.pretrained import PreTrainedPolicy
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor

from .configuration_disc import ACTION_FEATURE, STATE_FEATURE, DISCConfig

__all__ = [
    "LEROBOT_EPS",
    "DISCPolicy",
    "build_library_policy",
    "library_config",
    "camera_key",
    "load_text_encoder",
]

#: Padding flags of the action chunk, as LeRobot's dataset names them.
ACTION_IS_PAD = "action_is_pad"
#: The instruction strings of a batch, as LeRobot's dataset and envs name them.
TASK = "task"

#: The ``eps`` LeRobot's normaliser adds to the std (``(x - mean) / (std + eps)``).
LEROBOT_EPS = 1e-8

_TEXT_ENCODERS: dict[tuple[str | None, int], FrozenTextEncoder] = {}


def load_text_encoder(path: str | None = None, max_length: int = 32) -> FrozenTextEncoder:
    """The library's frozen text encoder, loaded once per process and shared.

    Args:
        path: a local encoder directory; ``None`` = the packaged all-MiniLM-L6-v2.
        max_length: tokens per instruction.
    """
    key = (path, max_length)
    if key not in _TEXT_ENCODERS:
        _TEXT_ENCODERS[key] = FrozenTextEncoder.from_config(TextEncoderConfig(path, max_length))
    return _TEXT_ENCODERS[key]


def camera_key(name: str) -> NestedKey:
    """The library's TensorDict key of a camera (:func:`~.configuration_disc.camera_name`).

    ``image`` and ``wrist_image`` (the exporter's and LeRobot's LIBERO names) map
    to the library's own keys; any other camera to ``("observation", "images", name)``.
    """
    return {"image": IMAGE_KEY, "wrist_image": WRIST_IMAGE_KEY}.get(
        name, ("observation", "images", name)
    )


def library_config(config: DISCConfig, task_dim: int = PACKAGED_TEXT_DIM) -> LibraryConfig:
    """The library's :class:`disc_modules.DISCConfig` this plugin config describes.

    Either the library config the plugin wraps (``config.library``, from
    ``--policy.library_config``), with its observation keys and action width set from the
    features, or the one the command-line shortcuts describe: the preset
    (``DISCConfig.from_preset``), the hypernetwork
    overrides (``hyper.d_model``, ...), the target (``target.hidden``, ...), the text
    encoder (``text.model``, ``text.max_length``), the ensembling decay, and an
    observation encoder read from the features. The library validates the result, so a
    bad value is refused with the library field's name.

    Args:
        config: a plugin config whose features are set (``validate_features`` passed).
        task_dim: the text encoder's token width (384 for the packaged MiniLM).

    Raises:
        disc_modules.ConfigError: a value the library refuses (named by its field).
    """
    state_dim = config.state_dim
    if config.library is not None:  # the whole model given as a library config
        library = LibraryConfig.from_dict(config.library)
        obs = dataclasses.replace(
            library.obs,
            image_keys=tuple(camera_key(name) for name in config.cameras.values()),
            state_key=STATE_KEY if state_dim is not None else None,
            state_dim=state_dim or 1,
        )
        return dataclasses.replace(library, obs=obs, action_dim=config.action_dim)
    base_target = preset_sizes(config.preset)[1]
    target = dataclasses.replace(
        base_target,
        **{
            field: value
            for field, value in (
                ("hidden", config.target_hidden),
                ("depth", config.target_depth),
                ("activation", config.target_activation),
            )
            if value is not None
        },
    )
    hyper = {
        field: getattr(config, field)
        for field in ("d_model", "num_heads", "win_layers", "num_steps", "win_self_attention")
        if getattr(config, field) is not None
    }
    obs = ObsEncoderConfig(
        image_keys=tuple(camera_key(name) for name in config.cameras.values()),
        state_key=STATE_KEY if state_dim is not None else None,
        state_dim=state_dim or 1,
        state_proj_dim=config.state_proj_dim,
        pretrained_weights=config.pretrained_backbone_weights,
        augment=AugmentConfig() if config.image_augment else None,
    )
    return LibraryConfig.from_preset(
        config.preset,
        action_dim=config.action_dim,
        obs=obs,
        horizon=config.horizon,
        text=TextEncoderConfig(model=config.text_encoder_path, max_length=config.text_max_length),
        target=target,
        ensemble_decay=config.ensemble_decay,
        task_dim=task_dim,
        **hyper,
    )


def build_library_policy(config: DISCConfig, text_encoder: FrozenTextEncoder) -> LibraryDISCPolicy:
    """The :class:`disc_modules.policy.DISCPolicy` a config describes: built from
    :func:`library_config` by ``DISCPolicy.from_config``.

    Args:
        config: a :class:`DISCConfig` whose features are set (``validate_features`` passed).
        text_encoder: the frozen text encoder.
    """
    return LibraryDISCPolicy.from_config(
        library_config(config, text_encoder.feature_dim), text_encoder
    )


class _ChunkPassthrough(TensorDictModuleBase):
    """Hands an already predicted chunk to :class:`TemporalEnsemble` (which calls a policy first)."""

    def __init__(self) -> None:
        super().__init__()
        self.in_keys = [ACTION_CHUNK_KEY]
        self.out_keys = [ACTION_CHUNK_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


class DISCPolicy(PreTrainedPolicy):
    """DISC as a LeRobot policy: instruction (``batch["task"]``) + observation -> action chunk.

    The hypernetwork generates the target MLP's weights once per *distinct*
    instruction of a batch; in eval mode without gradients they are cached and
    reused while the instructions stay the same (the library's "generate once,
    act many").

    Args:
        config: a :class:`DISCConfig` with ``input_features`` / ``output_features`` set.
        **kwargs: ignored (LeRobot's factory passes ``dataset_stats`` and
            ``dataset_meta``; normalisation happens in the processors).

    Attributes:
        model: the library's :class:`disc_modules.policy.DISCPolicy`.
    """

    config_class = DISCConfig
    name = "disc"

    def __init__(self, config: DISCConfig, **kwargs) -> None:
        super().__init__(config)
        config.validate_features()
        self.config = config
        text_encoder = load_text_encoder(config.text_encoder_path, config.text_max_length)
        self.model = build_library_policy(config, text_encoder)
        ensemble = TemporalEnsemble(_ChunkPassthrough(), config.ensemble_decay)
        self.__dict__["_ensemble"] = ensemble  # holds no weights: outside the module tree

    @property
    def text_encoder(self) -> FrozenTextEncoder:
        """The frozen text encoder (not part of the checkpoint)."""
        return self.model.text_encoder

    # ------------------------------------------------------------ batch -> library
    def _observations(self, batch: dict[str, Tensor]) -> TensorDict:
        """The library's flat ``[B]`` observation TensorDict of a LeRobot batch."""
        fields: dict[NestedKey, Tensor] = {}
        if self.config.state_dim is not None:
            fields[STATE_KEY] = batch[STATE_FEATURE]
        for feature, name in self.config.cameras.items():
            fields[camera_key(name)] = batch[feature]
        first = next(iter(fields.values()))
        return TensorDict(fields, batch_size=first.shape[:1])

    @staticmethod
    def _instructions(batch: dict, n: int) -> list[str]:
        """The ``n`` instruction strings of a batch (one shared string is broadcast)."""
        if TASK not in batch:
            raise KeyError(
                f"DISC is conditioned on the instruction: the batch needs {TASK!r} (a list of "
                "strings, as LeRobot's datasets and envs provide); got keys "
                f"{sorted(batch)}."
            )
        tasks = batch[TASK]
        tasks = [tasks] * n if isinstance(tasks, str) else list(tasks)
        if len(tasks) == 1 and n > 1:
            tasks = tasks * n
        if len(tasks) != n:
            raise ValueError(f"Got {len(tasks)} instructions in {TASK!r} for a batch of {n}.")
        return tasks

    def _chunk(self, batch: dict[str, Tensor]) -> Tensor:
        """Action chunks ``(B, H, A)`` (normalised action space) of a LeRobot batch."""
        obs = self._observations(batch)
        distinct, inverse = unique_instructions(self._instructions(batch, obs.batch_size[0]))
        params = self.model.params_for(distinct)
        return self.model.act(params, obs, inverse.to(self.model.device))

    # ------------------------------------------------------------ LeRobot API
    def get_optim_params(self) -> list[dict]:
        """The library's AdamW groups: weight matrices decay; biases, norms, embeddings do not."""
        return param_groups(self, self.config.optimizer_weight_decay)

    def reset(self) -> None:
        """Forget the temporal-ensembling history (call at every environment reset)."""
        self._ensemble.reset_history()

    def forward(
        self, batch: dict[str, Tensor], reduction: str = "mean"
    ) -> tuple[Tensor, dict[str, float]]:
        """Behaviour-cloning loss on the action chunk, padded steps masked.

        The loss is the library's: the mean squared error over every valid
        (step, action dimension) entry of the batch.

        Args:
            batch: ``"observation.state"`` ``(B, D)`` and/or ``"observation.images.*"``
                ``(B, 3, H, W)``, ``"task"`` (B strings), ``"action"`` ``(B, H, A)``
                and optionally ``"action_is_pad"`` ``(B, H)`` (``True`` = padded).
            reduction: ``"mean"`` (a scalar) or ``"none"`` (one loss per sample, ``(B,)``).

        Returns:
            ``(loss, {"loss_bc": float, "valid_fraction": float})``.
        """
        if reduction not in ("mean", "none"):
            raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}.")
        target = batch[ACTION_FEATURE]
        if target.dim() == 2:  # horizon 1 read without a time axis
            target = target.unsqueeze(1)
        pred = self._chunk(batch)
        if target.shape != pred.shape:
            raise ValueError(
                f"{ACTION_FEATURE!r} has shape {tuple(target.shape)}; the policy predicts "
                f"{tuple(pred.shape)} (horizon {self.config.horizon}). Train with the "
                "config's action_delta_indices."
            )
        pad = batch.get(ACTION_IS_PAD)
        if pad is None:
            pad = torch.zeros(target.shape[:2], dtype=torch.bool, device=target.device)
        valid = (~pad.bool()).unsqueeze(-1).expand_as(pred)
        err = F.mse_loss(pred, target.to(pred.dtype), reduction="none")
        err = torch.where(valid, err, torch.zeros_like(err))  # padded entries may be anything
        info = {"valid_fraction": float(valid.float().mean())}
        if reduction == "none":
            per_sample = err.sum((1, 2)) / valid.sum((1, 2)).clamp_min(1)
            info["loss_bc"] = float(per_sample.detach().mean())
            return per_sample, info
        loss = err.sum() / valid.sum().clamp_min(1)
        info["loss_bc"] = float(loss.detach())
        return loss, info

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Action chunks ``(B, H, A)`` of normalised observations (the postprocessor unnormalises).

        Args:
            batch: observations as in :meth:`forward`, and ``"task"``.
        """
        return self._chunk(batch)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One action per batch row ``(B, A)``: a new chunk every call, then executed.

        ``chunk_mode="ensemble"``: the library's temporal ensembling over the last
        ``horizon`` chunks (:class:`disc_modules.ensemble.TemporalEnsemble`, weights
        ``exp(-ensemble_decay * i)``, ``i = 0`` the oldest); ``"first"``: the new
        chunk's first action. :meth:`reset` clears the history.
        """
        chunk = self.predict_action_chunk(batch)
        if self.config.chunk_mode == "first":
            return chunk[:, 0]
        td = TensorDict({ACTION_CHUNK_KEY: chunk}, batch_size=chunk.shape[:1])
        return self._ensemble(td).get(ACTION_KEY)

    # ------------------------------------------------------------ library interop
    @classmethod
    def from_library(
        cls, library_policy: LibraryDISCPolicy, config: DISCConfig
    ) -> tuple[DISCPolicy, dict[str, dict[str, Tensor]]]:
        """This plugin around the weights of a policy trained by :mod:`disc_modules`.

        The library keeps its state statistics inside the model; the plugin
        normalises in LeRobot's processors, so they are returned as dataset
        statistics for :func:`~lerobot_policy_disc.processor_disc.make_disc_pre_post_processors`
        and the plugin's own copy is left at identity.

        Args:
            library_policy: a library DISC policy of the same sizes as ``config``
                (e.g. from ``disc_modules.io.load_policy``).
            config: the matching :class:`DISCConfig` (features set).

        Returns:
            ``(policy, dataset_stats)`` with ``{"observation.state": {"mean", "std"}}``
            when the policy reads a state (empty otherwise).
        """
        policy = cls(config)
        state = {k: v.detach().clone() for k, v in library_policy.state_dict().items()}
        stats: dict[str, dict[str, Tensor]] = {}
        mean_key, std_key = "obs_encoder.state_mean", "obs_encoder.state_std"
        if config.state_dim is not None:
            stats[STATE_FEATURE] = {"mean": state[mean_key].clone(), "std": state[std_key].clone()}
        state[mean_key] = torch.zeros_like(state[mean_key])
        state[std_key] = torch.ones_like(state[std_key])
        policy.model.load_state_dict(state)
        return policy, stats

    def to_library(
        self,
        dataset_stats: dict[str, dict[str, Tensor]] | None = None,
        eps: float = LEROBOT_EPS,
    ) -> LibraryDISCPolicy:
        """The library policy of this plugin's weights, LeRobot's normalisation folded in.

        The inverse of :meth:`from_library`: a new :class:`disc_modules.policy.DISCPolicy`
        (same text encoder, a copy of the weights) whose in-model state statistics
        are the ones LeRobot's preprocessor normalised with, so raw observations
        into the library policy give the actions that the preprocessor, this
        policy and the postprocessor give.

        The library divides by its ``state_std`` buffer; it is set to
        ``std + eps`` exactly as LeRobot's denominator (the library's own training
        floors the std at ``1e-3`` instead; here the floor is ``eps``, so
        near-constant state dimensions normalise as in LeRobot, not as in a
        library-trained policy).

        Args:
            dataset_stats: ``{"observation.state": {"mean", "std"}}`` (LeRobot's
                ``dataset.meta.stats`` or the saved preprocessor's, see
                :func:`lerobot_policy_disc.export_library.preprocessor_stats`); may be
                ``None`` only for a policy without a state or with identity state
                normalisation.
            eps: the normaliser's ``eps`` (LeRobot's default ``1e-8``).

        Returns:
            The library policy, in eval mode, on this policy's device.

        Raises:
            ValueError: a normalisation the library cannot hold in the model
                (actions or images other than identity, a state mode other than
                ``MEAN_STD`` / ``IDENTITY``), missing state statistics, or in-model
                statistics of this policy that are not at identity.
        """
        mapping = {
            str(getattr(k, "value", k)): v for k, v in self.config.normalization_mapping.items()
        }
        for kind in ("VISUAL", "ACTION"):
            mode = NormalizationMode(mapping.get(kind, NormalizationMode.IDENTITY))
            if mode is not NormalizationMode.IDENTITY:
                raise ValueError(
                    f"to_library: the policy was trained with {kind} normalisation {mode.value}; "
                    "the library normalises only states inside the model (images by the "
                    "encoder's ImageNet statistics, actions not at all), so it cannot hold it."
                )
        encoder = self.model.obs_encoder
        if not (
            torch.equal(encoder.state_mean, torch.zeros_like(encoder.state_mean))
            and torch.equal(encoder.state_std, torch.ones_like(encoder.state_std))
        ):
            raise ValueError(
                "to_library: this policy's in-model state statistics are not at identity; "
                "the plugin normalises in LeRobot's processors only."
            )
        library = build_library_policy(self.config, self.text_encoder).to(self.model.device)
        library.load_state_dict(self.model.state_dict())
        state_mode = NormalizationMode(mapping.get("STATE", NormalizationMode.IDENTITY))
        if self.config.state_dim is not None and state_mode is NormalizationMode.MEAN_STD:
            stats = (dataset_stats or {}).get(STATE_FEATURE) or {}
            if "mean" not in stats or "std" not in stats:
                raise ValueError(
                    f"to_library: the policy normalises {STATE_FEATURE!r} by mean/std; pass "
                    f"dataset_stats with {{{STATE_FEATURE!r}: {{'mean', 'std'}}}} (the "
                    "preprocessor's statistics)."
                )
            mean = torch.as_tensor(stats["mean"], dtype=torch.float32).reshape(-1)
            std = torch.as_tensor(stats["std"], dtype=torch.float32).reshape(-1)
            if mean.numel() != self.config.state_dim or std.numel() != self.config.state_dim:
                raise ValueError(
                    f"to_library: state statistics of width {mean.numel()}/{std.numel()}; the "
                    f"policy reads a {self.config.state_dim}-dim state."
                )
            library.obs_encoder.set_state_stats(mean, std + eps, eps=eps)
        elif self.config.state_dim is not None and state_mode is not NormalizationMode.IDENTITY:
            raise ValueError(
                f"to_library: state normalisation {state_mode.value} has no library "
                "equivalent (the library standardises by mean/std)."
            )
        return library.eval()
