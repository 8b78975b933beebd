"""Training-time image augmentation: random resized crop and colour jitter, per sample.

The paper trains pixel policies with random resized crops and colour jitter
(the authors' code applies the jitter with probability 0.8). Both come from
``torchvision.transforms.v2`` and run on the batch where it already lives (the
GPU in training). A v2 transform called on a batched tensor draws *one* set of
parameters for the whole batch, so each sample is transformed on its own to
get independent crops and colours.

Example:
    >>> aug = ImageAugmentation(AugmentConfig())
    >>> images = torch.rand(4, 3, 32, 32)       # float in [0, 1], (N, 3, H, W)
    >>> aug(images).shape
    torch.Size([4, 3, 32, 32])
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

__all__ = ["AugmentConfig", "ImageAugmentation"]


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation settings (applied in train mode only).

    Attributes:
        crop_scale: area fraction range of the random resized crop (the crop is
            resized back to the input size). ``(1.0, 1.0)`` disables cropping.
        crop_ratio: aspect-ratio range of the crop.
        brightness, contrast, saturation, hue: ``torchvision.transforms.v2.ColorJitter``
            strengths.
        jitter_p: probability that a sample is colour-jittered (authors: 0.8).

    Examples:
        >>> from disc_modules.augment import AugmentConfig
        >>> AugmentConfig().crop_scale, AugmentConfig().jitter_p
        ((0.8, 1.0), 0.8)
        >>> colour_only = AugmentConfig(crop_scale=(1.0, 1.0))  # no cropping
        >>> colour_only.crop_scale, colour_only.hue
        ((1.0, 1.0), 0.05)
        >>> colour_only.hue = 0.1
        Traceback (most recent call last):
          ...
        dataclasses.FrozenInstanceError: cannot assign to field 'hue'
    """

    crop_scale: tuple[float, float] = (0.8, 1.0)
    crop_ratio: tuple[float, float] = (0.9, 1.1)
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    hue: float = 0.05
    jitter_p: float = 0.8


class ImageAugmentation(nn.Module):
    """``(N, 3, H, W)`` float images in [0, 1] -> augmented images, same shape.

    Identity in eval mode.

    Args:
        config: :class:`AugmentConfig`.

    Examples:
        >>> import torch
        >>> from disc_modules.augment import AugmentConfig, ImageAugmentation
        >>> aug = ImageAugmentation(AugmentConfig(crop_scale=(0.5, 1.0)))
        >>> images = torch.rand(2, 3, 16, 16)  # (N, 3, H, W) floats in [0, 1]
        >>> out = aug(images)  # train mode: each image gets its own crop and colours
        >>> out.shape, bool(out.min() >= 0 and out.max() <= 1), torch.equal(out, images)
        (torch.Size([2, 3, 16, 16]), True, False)
        >>> torch.equal(aug.eval()(images), images)  # identity in eval mode
        True
    """

    def __init__(self, config: AugmentConfig | None = None):
        super().__init__()
        from torchvision.transforms import v2

        self.config = c = config or AugmentConfig()
        self._jitter = v2.RandomApply(
            [v2.ColorJitter(c.brightness, c.contrast, c.saturation, c.hue)], p=c.jitter_p
        )
        self._crop_args = (c.crop_scale, c.crop_ratio)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if not self.training:
            return images
        from torchvision.transforms import v2

        size = images.shape[-2:]
        crop = v2.RandomResizedCrop(
            size, scale=self._crop_args[0], ratio=self._crop_args[1], antialias=True
        )
        out = [self._jitter(crop(image)).clamp(0, 1) for image in images]  # per-sample parameters
        return torch.stack(out) if out else images
