"""The published release's feature extractor, layer for layer (backbone ``resnet50-release``).

The release's trained models (``NeMo_Single_799.zip``, ``NeMo_Multi_799.zip``) hold the
weights of this network; its module names are theirs, so that a release state dict (its
``module.`` prefix removed) loads one to one (``docs/release-models.md``)::

    image (B, 3, H, W) RGB in [0, 1], H and W multiples of 32
      -> ImageNet mean/std normalisation (inside the module, as FeatureExtractor does)
      -> net.extractor  = ResNet50 conv1, bn1, relu, maxpool, layer1, layer2   x1: stride 8, 512 ch
      -> net.extractor1 = layer3                                                x2: stride 16, 1024 ch
      -> net.extractor2 = layer4                                                x3: stride 32, 2048 ch
      -> net.upsample0: 2 x (conv3x3 with bias, BN, ReLU) 2048 -> 1024 -> 1024   y0: stride 32
      -> net.upsample1: bilinear x2 of y0 (align_corners=True), zero-padded to x2, [x2, up]
                        -> 2 x (conv3x3 with bias, BN, ReLU) 2048 -> 1024 -> 512  y1: stride 16
      -> net.upsample2: the same with x1: [x1, up(y1)] 1024 -> 512 -> 256      y2: stride 8
      -> out_layer.weight (128, 256) as a 1x1 convolution WITHOUT its bias, then L2 norm

The release applied ``out_layer`` with its bias while training and without it at test
time, where its published accuracies were measured. Here the test-time rule holds
everywhere, training included (one consistent layer): the bias is kept as a buffer so that
the release's weights still map one to one, and it is never used.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .backbone import IMAGENET_MEAN, IMAGENET_STD, InputSizeError

__all__ = ["ReleaseFeatureExtractor", "RELEASE_BACKBONE"]

#: The backbone name of this extractor in :class:`~nemopose.engine.config.TrainConfig`.
RELEASE_BACKBONE = "resnet50-release"


class _DoubleConv(nn.Module):
    """``doubleconv``: (conv3x3 with bias, BN, ReLU) twice (keys 0, 1, 3, 4)."""

    def __init__(self, in_ch: int, mid_ch: int, out_ch: int):
        super().__init__()
        self.doubleconv = nn.Sequential(
            nn.Conv2d(in_ch, mid_ch, 3, padding=1), nn.BatchNorm2d(mid_ch), nn.ReLU(inplace=True),
            nn.Conv2d(mid_ch, out_ch, 3, padding=1), nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True),
        )  # fmt: skip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.doubleconv(x)


class _Up(_DoubleConv):
    """Bilinear x2 (align_corners=True) of the coarse map, zero-padded to the skip's size
    (half of the difference on each side, the odd pixel at the end), ``[skip, up]``
    concatenated, then the double convolution."""

    def forward(self, coarse: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        up = F.interpolate(coarse, scale_factor=2, mode="bilinear", align_corners=True)
        dy, dx = skip.shape[-2] - up.shape[-2], skip.shape[-1] - up.shape[-1]
        if dy or dx:
            up = F.pad(up, [dx // 2, dx - dx // 2, dy // 2, dy - dy // 2])
        return self.doubleconv(torch.cat([skip, up], dim=1))


class _ReleaseNet(nn.Module):
    def __init__(self, resnet: nn.Module):
        super().__init__()
        r = resnet
        self.extractor = nn.Sequential(r.conv1, r.bn1, r.relu, r.maxpool, r.layer1, r.layer2)
        self.extractor1 = r.layer3
        self.extractor2 = r.layer4
        self.upsample0 = _DoubleConv(2048, 1024, 1024)
        self.upsample1 = _Up(2048, 1024, 512)
        self.upsample2 = _Up(1024, 512, 256)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x1 = self.extractor(x)
        x2 = self.extractor1(x1)
        x3 = self.extractor2(x2)
        return self.upsample2(self.upsample1(self.upsample0(x3), x2), x1)


class ReleaseFeatureExtractor(nn.Module):
    """The release's network: (B, 3, H, W) RGB in [0, 1] -> (B, feature_dim, H/8, W/8) unit features.

    Args:
        pretrained: ``'imagenet'`` starts the ResNet50 trunk from torchvision's
            ``IMAGENET1K_V1`` weights (the release's ``pretrained=True``), ``'none'`` from random.
        feature_dim: rows of ``out_layer`` (128 in the release).
        progress: show a download progress bar.
    """

    stride: int = 8

    def __init__(self, pretrained: str = "imagenet", feature_dim: int = 128, progress: bool = True):
        super().__init__()
        from .backbone import torchvision_resnet

        if feature_dim < 1:
            raise ValueError(f"feature_dim must be positive; got {feature_dim}")
        self.backbone_name = RELEASE_BACKBONE
        self.feature_dim = feature_dim
        self.net = _ReleaseNet(torchvision_resnet("resnet50", pretrained, progress))
        self.out_layer = nn.Module()
        self.out_layer.weight = nn.Parameter(torch.empty(feature_dim, 256))
        nn.init.kaiming_uniform_(self.out_layer.weight, a=5**0.5)  # nn.Linear's initialisation
        # the release's bias: loaded with its weights, never applied (the test-time rule)
        self.out_layer.register_buffer("bias", torch.zeros(feature_dim))
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) RGB in [0, 1] -> (B, feature_dim, H / 8, W / 8) unit features."""
        if images.dim() != 4 or images.shape[1] != 3:
            raise InputSizeError(f"expected images of shape (B, 3, H, W); got {tuple(images.shape)}")
        h, w = images.shape[-2:]
        if h % 32 or w % 32 or h == 0 or w == 0:
            raise InputSizeError(f"image height and width must be positive multiples of 32; got H={h}, W={w}")
        y = self.net((images - self.pixel_mean) / self.pixel_std)
        return F.normalize(F.conv2d(y, self.out_layer.weight[:, :, None, None]), dim=1)
