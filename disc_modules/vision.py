"""Shared observation encoder: ResNet-18 (GroupNorm) per camera + proprio / state features."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from disc_modules.augment import AugmentConfig, ImageAugmentation
from disc_modules.keys import STATE_KEY

__all__ = ["ObsEncoderConfig", "ObservationEncoder", "resnet18_groupnorm"]

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class ObsEncoderConfig:
    """Observation encoder settings.

    Attributes:
        image_keys: camera entries to encode, each with its own ResNet-18
            (the authors use agentview + wrist on LIBERO, one camera on
            Meta-World). Empty = state observations only.
        state_key: proprio / low-dimensional state entry (``None`` to ignore).
        state_dim: width of that entry (39 on Meta-World, 8 on LIBERO proprio).
        state_proj_dim: project the state with a shared Linear to this width
            (authors: 8 -> 256 on LIBERO). ``None`` passes the normalised state
            through unchanged, so that only generated weights see it.
        pretrained_weights: path of ImageNet ResNet-18 weights (torchvision
            state dict, ``.pth`` or ``.safetensors``) to start each camera's
            backbone from; BatchNorm affine weights map onto GroupNorm. ``None``
            = random init (a warning says so when cameras are used).
        groups: GroupNorm groups replacing each BatchNorm.
        augment: random resized crop + colour jitter of the camera images in
            train mode (:mod:`disc_modules.augment`); ``None`` = no augmentation.
            On for LIBERO by default (as the paper), off for states.

    Examples:
        >>> from disc_modules import DISCConfig
        >>> from disc_modules.augment import AugmentConfig
        >>> from disc_modules.keys import IMAGE_KEY, STATE_KEY
        >>> from disc_modules.vision import ObsEncoderConfig
        >>> states = ObsEncoderConfig(state_key=STATE_KEY, state_dim=39)  # Meta-World states
        >>> states.image_keys, states.state_proj_dim, states.augment
        ((), None, None)
        >>> camera = ObsEncoderConfig(  # a camera + an 8-wide proprio state projected to 256
        ...     image_keys=(IMAGE_KEY,), state_dim=8, state_proj_dim=256, augment=AugmentConfig()
        ... )
        >>> DISCConfig.from_preset("paper", action_dim=7, obs=camera).obs.image_keys
        (('observation', 'image'),)
        >>> DISCConfig.from_preset("cpu", action_dim=4, obs=ObsEncoderConfig(state_key=None))
        Traceback (most recent call last):
          ...
        disc_modules.configuration.ConfigError: obs: selects no input (no image_keys and no state_key); give camera keys and/or a state_key.
    """

    image_keys: tuple[NestedKey, ...] = ()
    state_key: NestedKey | None = STATE_KEY
    state_dim: int = 39
    state_proj_dim: int | None = None
    pretrained_weights: str | None = None
    groups: int = 16
    augment: AugmentConfig | None = None


def resnet18_groupnorm(groups: int = 16, weights_path: str | None = None) -> nn.Module:
    """torchvision ResNet-18 with GroupNorm, the classifier removed (512-dim output).

    Args:
        groups: GroupNorm groups.
        weights_path: optional ImageNet weights file; loaded without executing
            code (``weights_only`` / safetensors), running statistics dropped.
    """
    from torchvision.models import resnet18

    net = resnet18(weights=None, norm_layer=lambda c: nn.GroupNorm(groups, c))
    net.fc = nn.Identity()
    if weights_path is not None:
        if weights_path.endswith(".safetensors"):
            from safetensors.torch import load_file

            state = load_file(weights_path)
        else:
            state = torch.load(weights_path, map_location="cpu", weights_only=True)
        state = {
            k: v
            for k, v in state.items()
            if not k.startswith("fc.") and "running_" not in k and "num_batches_tracked" not in k
        }
        missing, unexpected = net.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ValueError(
                f"{weights_path} is not a ResNet-18 state dict: missing {missing[:4]}, unexpected {unexpected[:4]}."
            )
    return net


class ObservationEncoder(nn.Module):
    """Encodes observations into the target policy's input features.

    ``[ResNet18(cam_1) (512), ..., state (state_dim or state_proj_dim)] -> (N, feature_dim)``.
    Images are uint8 ``(N, H, W, 3)`` or ``(N, 3, H, W)``; states are normalised
    with statistics set by :meth:`set_state_stats` (identity until then).

    Args:
        config: :class:`ObsEncoderConfig`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from disc_modules.keys import STATE_KEY
        >>> from disc_modules.vision import ObsEncoderConfig, ObservationEncoder
        >>> encoder = ObservationEncoder(ObsEncoderConfig(state_key=STATE_KEY, state_dim=4))
        >>> encoder.feature_dim, encoder.in_keys  # the state, passed through
        (4, [('observation', 'state')])
        >>> mean, std = torch.tensor([1.0, 1.0, 0.0, 0.0]), torch.tensor([2.0, 2.0, 1.0, 1.0])
        >>> encoder.set_state_stats(mean, std)  # the training data's statistics
        >>> obs = TensorDict({STATE_KEY: torch.tensor([[3.0, 1.0, 0.5, -1.0]])}, batch_size=[1])
        >>> encoder(obs)  # (state - mean) / std
        tensor([[ 1.0000,  0.0000,  0.5000, -1.0000]])
        >>> ObservationEncoder(ObsEncoderConfig(state_dim=4, state_proj_dim=16))(obs).shape
        torch.Size([1, 16])
        >>> obs[STATE_KEY][0, 0] = float("nan")
        >>> encoder(obs)
        Traceback (most recent call last):
          ...
        ValueError: Observation ('observation', 'state') holds NaN or inf; check the environment or the data.
    """

    def __init__(self, config: ObsEncoderConfig | None = None):
        super().__init__()
        self.config = config = config or ObsEncoderConfig()
        if config.image_keys and config.pretrained_weights is None:
            warnings.warn(
                "ObservationEncoder: no pretrained_weights given, the ResNet-18 backbones start from "
                "random init (the paper fine-tunes ImageNet weights).",
                stacklevel=2,
            )
        self.backbones = nn.ModuleList(
            [
                resnet18_groupnorm(config.groups, config.pretrained_weights)
                for _ in config.image_keys
            ]
        )
        augment = config.augment
        if isinstance(augment, dict):  # a config read back from a checkpoint's JSON metadata
            augment = AugmentConfig(
                **{k: tuple(v) if isinstance(v, list) else v for k, v in augment.items()}
            )
        self.augment = (
            ImageAugmentation(augment) if augment is not None and config.image_keys else None
        )
        self.register_buffer(
            "image_mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer(
            "image_std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False
        )
        self.register_buffer("state_mean", torch.zeros(config.state_dim))
        self.register_buffer("state_std", torch.ones(config.state_dim))
        use_state = config.state_key is not None
        self.state_proj = (
            nn.Linear(config.state_dim, config.state_proj_dim)
            if use_state and config.state_proj_dim
            else None
        )
        state_out = (config.state_proj_dim or config.state_dim) if use_state else 0
        self.feature_dim = 512 * len(config.image_keys) + state_out
        if self.feature_dim == 0:
            raise ValueError(
                "ObsEncoderConfig selects no input: give image_keys and/or a state_key."
            )

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = list(self.config.image_keys)
        return keys + ([self.config.state_key] if self.config.state_key is not None else [])

    @torch.no_grad()
    def set_state_stats(self, mean: torch.Tensor, std: torch.Tensor, eps: float = 1e-3) -> None:
        """Normalise states as ``(s - mean) / max(std, eps)`` (statistics of the training data)."""
        self.state_mean.copy_(mean.to(self.state_mean))
        self.state_std.copy_(std.to(self.state_std).clamp_min(eps))

    def encode_image(self, index: int, image: torch.Tensor) -> torch.Tensor:
        """``(N, H, W, 3)`` / ``(N, 3, H, W)`` uint8 or float in [0, 1] -> ``(N, 512)``."""
        if image.shape[-1] == 3 and image.shape[-3] != 3:
            image = image.movedim(-1, -3)
        image = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
        if self.augment is not None:
            image = self.augment(image)  # identity in eval mode
        return self.backbones[index]((image - self.image_mean) / self.image_std)

    def forward(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Features of a flat ``[N]`` TensorDict -> ``(N, feature_dim)``.

        Raises:
            ValueError: an observation holds NaN or inf (naming its key); a policy
                would otherwise turn it into NaN actions without a word.
        """
        for key in self.in_keys:
            value = tensordict.get(key)
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                raise ValueError(
                    f"Observation {key} holds NaN or inf; check the environment or the data."
                )
        feats = [
            self.encode_image(i, tensordict.get(k)) for i, k in enumerate(self.config.image_keys)
        ]
        if self.config.state_key is not None:
            state = tensordict.get(self.config.state_key).float()
            if state.shape[-1] != self.config.state_dim:
                raise ValueError(
                    f"{self.config.state_key} has width {state.shape[-1]}, the encoder expects "
                    f"state_dim={self.config.state_dim}."
                )
            state = (state - self.state_mean) / self.state_std
            feats.append(self.state_proj(state) if self.state_proj is not None else state)
        return torch.cat(feats, -1)
