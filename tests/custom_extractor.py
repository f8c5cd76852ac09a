"""Feature extractors of a user's own, for ``TrainConfig.extractor`` ('custom_extractor:...')."""

import torch
import torch.nn as nn
import torch.nn.functional as F


class TinyNet(nn.Module):
    """Three stride-2 convolutions: (B, 3, H, W) -> (B, D, H / 8, W / 8) unit features."""

    def __init__(self, feature_dim: int, normalize: bool = True, stride: int = 8):
        super().__init__()
        layers, width = [], 3
        for _ in range({8: 3, 4: 2}[stride]):
            layers += [nn.Conv2d(width, 16, 3, stride=2, padding=1), nn.BatchNorm2d(16), nn.ReLU()]
            width = 16
        self.body = nn.Sequential(*layers, nn.Conv2d(16, feature_dim, 1))
        self.normalize = normalize

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        out = self.body(images)
        return F.normalize(out, dim=1) if self.normalize else out


def tiny(config, pretrained):
    return TinyNet(config.feature_dim)


def unnormalized(config, pretrained):
    return TinyNet(config.feature_dim, normalize=False)


def stride_four(config, pretrained):
    return TinyNet(config.feature_dim, stride=4)


def not_a_module(config, pretrained):
    return 3


class _ZeroFirstColumn(TinyNet):
    def forward(self, images):
        out = super().forward(images).clone()
        out[..., 0] = 0.0  # masked cells: zero vectors, which the contract allows
        return out


def zero_column(config, pretrained):
    return _ZeroFirstColumn(config.feature_dim)


def unnormalized_on_rank1(config, pretrained):
    """Normalised everywhere but on rank 1 (as if one node ran another version of the module)."""
    import os

    return TinyNet(config.feature_dim, normalize=os.environ.get("RANK") != "1")
