"""The classifier network and how each category's crops become its input.

:class:`PoseClassifier`: a torchvision ResNet trunk (``resnet50`` as in the paper, or
``resnet18`` for CPU runs; ImageNet weights through the same loader as NeMo's backbone),
global average pooling, and three linear heads scoring the azimuth, elevation and
theta bins (:mod:`nemopose.baseline.binning`).

:class:`InputLayout`: the network sees exactly the crops NeMo sees (the prepared
dataset's, object centred on the crop centre at the distance-5 scale). A
category-specific network takes its category's crop as it is. The general network
(one for all categories) needs one input size although categories have different crop
sizes (car 256 x 672, chair 544 x 384, ...), so every crop is *letterboxed* into a
common canvas: the canvas is the element-wise largest crop size ``(max H, max W)`` of
the categories, and each crop is pasted at its centre with zero (black) padding, the
same fill the dataset preparation uses outside the image. Nothing is stretched, so an
object keeps the pixel scale (and the aspect ratio) it has for NeMo. An optional
``input_scale`` then resizes every crop by one common factor (canvas included) to trade
resolution for speed; 1 keeps the crops' own resolution.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from ..backbones import BACKBONE_SPECS, backbone_spec
from ..model.backbone import IMAGENET_MEAN, IMAGENET_STD, torchvision_resnet

__all__ = ["PoseClassifier", "InputLayout", "BaselineInputError", "TRUNK_CHANNELS"]

#: Channels of the pooled trunk feature per backbone (the registry's, :mod:`nemopose.backbones`).
TRUNK_CHANNELS = {name: spec.trunk_channels for name, spec in BACKBONE_SPECS.items()}


class BaselineInputError(ValueError):
    """An image does not fit the baseline's input layout (wrong category or size), or
    the layout is too small for the network."""


@dataclass(frozen=True)
class InputLayout:
    """Where each category's crop lies in the network input (see the module docstring).

    Attributes:
        crop_sizes: category -> ``(H, W)`` of its crops (the manifest's ``crop_size``).
        scale: one resize factor for every crop (> 0).
        canvas: ``(H, W)`` of the network input: ``round(scale * max H)``,
            ``round(scale * max W)`` over the categories.
    """

    crop_sizes: dict = field(default_factory=dict)
    scale: float = 1.0
    canvas: tuple[int, int] = (0, 0)

    @classmethod
    def build(cls, crop_sizes: dict, scale: float = 1.0) -> "InputLayout":
        if not crop_sizes:
            raise ValueError("an input layout needs at least one category")
        if not scale > 0:
            raise ValueError(f"input scale must be positive; got {scale}")
        sizes = {str(c): (int(h), int(w)) for c, (h, w) in crop_sizes.items()}
        if min(min(s) for s in sizes.values()) < 1:
            raise ValueError(f"crop sizes must be positive; got {sizes}")
        canvas = (round(scale * max(h for h, _ in sizes.values())), round(scale * max(w for _, w in sizes.values())))
        if min(canvas) < 32:
            raise BaselineInputError(
                f"the network input {canvas[0]}x{canvas[1]} is smaller than 32 pixels (raise --input-scale)"
            )
        return cls(crop_sizes=sizes, scale=float(scale), canvas=canvas)

    def placement(self, category: str) -> tuple[int, int, int, int]:
        """``(top, left, height, width)`` of the category's (resized) crop in the canvas."""
        if category not in self.crop_sizes:
            raise BaselineInputError(
                f"the model was not trained on category {category!r} (it knows {sorted(self.crop_sizes)})"
            )
        h, w = self.crop_sizes[category]
        h, w = round(self.scale * h), round(self.scale * w)
        return (self.canvas[0] - h) // 2, (self.canvas[1] - w) // 2, h, w

    def to_canvas(self, category: str, xy: torch.Tensor) -> torch.Tensor:
        """Crop pixels (..., 2) ``(x, y)`` of ``category`` -> the same points in the canvas."""
        top, left, h, w = self.placement(category)
        H, W = self.crop_sizes[category]
        return xy * xy.new_tensor([w / W, h / H]) + xy.new_tensor([left, top])

    def from_canvas(self, category: str, xy: torch.Tensor) -> torch.Tensor:
        """Canvas pixels (..., 2) -> crop pixels of ``category`` (the inverse of :meth:`to_canvas`)."""
        top, left, h, w = self.placement(category)
        H, W = self.crop_sizes[category]
        return (xy - xy.new_tensor([left, top])) * xy.new_tensor([W / w, H / h])

    def apply(self, images: torch.Tensor, category: str) -> torch.Tensor:
        """Crops (3, H, W) or (B, 3, H, W) of ``category`` -> network inputs of the canvas size."""
        single = images.dim() == 3
        x = images[None] if single else images
        if x.dim() != 4 or x.shape[1] != 3:
            raise BaselineInputError(f"expected images of shape (3, H, W) or (B, 3, H, W); got {tuple(images.shape)}")
        top, left, h, w = self.placement(category)
        if tuple(x.shape[-2:]) != tuple(self.crop_sizes[category]):
            ch, cw = self.crop_sizes[category]
            raise BaselineInputError(
                f"{category} crops are {ch}x{cw} for this model; got an image of {x.shape[-2]}x{x.shape[-1]}"
            )
        if (h, w) != tuple(x.shape[-2:]):
            x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
        out = x.new_zeros((x.shape[0], 3, *self.canvas))
        out[:, :, top : top + h, left : left + w] = x
        return out[0] if single else out

    def to_json(self) -> dict:
        return {
            "crop_sizes": {c: list(s) for c, s in sorted(self.crop_sizes.items())},
            "scale": self.scale,
            "canvas": list(self.canvas),
        }

    @classmethod
    def from_json(cls, obj, where: str = "<layout>") -> "InputLayout":
        try:
            layout = cls.build({c: tuple(s) for c, s in obj["crop_sizes"].items()}, float(obj["scale"]))
        except (KeyError, TypeError, ValueError, AttributeError) as err:
            raise ValueError(f"{where}: malformed input layout ({err})") from None
        if list(layout.canvas) != list(obj.get("canvas", [])):
            raise ValueError(f"{where}: canvas {obj.get('canvas')} does not match its crop sizes and scale")
        return layout


class PoseClassifier(nn.Module):
    """ResNet trunk + global average pool + one linear head per angle.

    Args:
        backbone: a registry name (:mod:`nemopose.backbones`): ``'resnet50'`` or ``'resnet18'``.
        pretrained: ``'imagenet'`` (torchvision weights via the torch hub cache; raises
            :class:`~nemopose.model.PretrainedWeightsUnavailable` when they cannot be
            loaded) or ``'none'``.
        counts: bins of ``(azimuth, elevation, theta)``.

    Input: (B, 3, H, W) RGB in [0, 1] (ImageNet normalisation happens inside), H, W >= 32.
    Output: ``{'azimuth': (B, n_a), 'elevation': (B, n_e), 'theta': (B, n_t)}`` logits.
    """

    def __init__(
        self, backbone: str = "resnet50", pretrained: str = "imagenet", counts=(24, 12, 24), progress: bool = True
    ):
        super().__init__()
        spec = backbone_spec(backbone)  # ValueError naming the known backbones
        if pretrained not in ("imagenet", "none"):
            raise ValueError(f"pretrained must be 'imagenet' or 'none'; got {pretrained!r}")
        if len(counts) != 3 or min(counts) < 1:
            raise ValueError(f"counts must be three positive bin counts; got {counts!r}")
        net = torchvision_resnet(backbone, pretrained, progress)
        self.trunk = nn.Sequential(
            net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2, net.layer3, net.layer4
        )
        channels = spec.trunk_channels
        self.azimuth = nn.Linear(channels, int(counts[0]))
        self.elevation = nn.Linear(channels, int(counts[1]))
        self.theta = nn.Linear(channels, int(counts[2]))
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> dict:
        if images.dim() != 4 or images.shape[1] != 3 or min(images.shape[-2:]) < 32:
            raise BaselineInputError(
                f"expected images of shape (B, 3, H, W) with H, W >= 32; got {tuple(images.shape)}"
            )
        x = (images - self.pixel_mean) / self.pixel_std
        pooled = self.trunk(x).mean(dim=(2, 3))  # (B, C) global average pool
        return {"azimuth": self.azimuth(pooled), "elevation": self.elevation(pooled), "theta": self.theta(pooled)}
