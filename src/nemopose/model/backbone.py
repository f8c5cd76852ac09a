"""The NeMo feature extractor: a ResNet with a UNet-like decoder back to stride 8.

``FeatureExtractor`` maps an RGB image to a map of unit-length feature vectors, one per
8 x 8 pixel cell::

    image (B, 3, H, W) in [0, 1]
      -> ImageNet mean/std normalisation (done here, inside the module)
      -> ResNet stem + layer1, layer2 (stride 8), layer3 (stride 16), layer4 (stride 32)
      -> stage 1: bilinear x2 of layer4, concatenate layer3, 2 x (conv3x3-BN-ReLU)
      -> stage 2: bilinear x2 of stage 1, concatenate layer2, 2 x (conv3x3-BN-ReLU)
      -> 1x1 conv with bias (the same layer at training and test) to ``feature_dim``
      -> L2 normalisation over the channels at every location
      -> features (B, feature_dim, H / 8, W / 8)

Feature cell ``(i, j)`` covers crop pixels ``[8 j, 8 j + 8) x [8 i, 8 i + 8)`` (x, y), so
crop pixel ``(x, y)`` belongs to cell ``(floor(y / 8), floor(x / 8))``.

The published release applies the final linear layer with its bias while training and
without it at test time; here one layer (with bias) is used everywhere.

``UpsampledResNet`` is the network of the paper's ablation "NeMo w/o contrastive": the
trunk alone, without trained layers after it (backbones ``resnet50-upsample``,
``resnet18-upsample``)::

    image (B, 3, H, W) in [0, 1] -> ImageNet mean/std normalisation
      -> ResNet stem + layer1, layer2 (stride 8, C2 ch), layer3 (stride 16, C3 ch)
      -> layer3 bilinearly upsampled x2 to layer2's size
      -> each of the two L2-normalised per location, concatenated, L2-normalised again
      -> features (B, C2 + C3, H / 8, W / 8): 512 + 1024 = 1536 for ResNet50
"""

from __future__ import annotations

import pickle
import urllib.error
import zipfile
from typing import Literal, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from ..backbones import BACKBONE_SPECS, TRUNK_NAMES, backbone_spec

__all__ = [
    "FeatureExtractor",
    "UpsampledResNet",
    "InputSizeError",
    "PretrainedWeightsUnavailable",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "BACKBONES",
    "torchvision_resnet",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

#: name -> (output channels of layer2, layer3, layer4; default decoder widths of stage 1, 2),
#: from the backbone registry (:mod:`nemopose.backbones`, where a backbone is added).
BACKBONES: dict[str, tuple[tuple[int, int, int], tuple[int, int]]] = {
    name: (BACKBONE_SPECS[name].stage_channels, BACKBONE_SPECS[name].decoder_channels) for name in TRUNK_NAMES
}


class PretrainedWeightsUnavailable(ValueError):
    """ImageNet weights were requested but could not be loaded (no network, bad file)."""


class InputSizeError(ValueError):
    """The image tensor does not have the shape the feature extractor needs."""


def torchvision_resnet(backbone: str, pretrained: str, progress: bool) -> nn.Module:
    """Build the torchvision ResNet of a registry backbone (:mod:`nemopose.backbones`),
    with its ImageNet weights unless ``pretrained == "none"`` (:func:`load_torchvision_weights`)."""
    import torchvision.models as tvm

    spec = backbone_spec(backbone)
    net = getattr(tvm, spec.torchvision_model)(weights=None)
    if pretrained == "none":
        return net
    enum_name, member = spec.imagenet_weights.split(".")
    weights = getattr(getattr(tvm, enum_name), member)
    return load_torchvision_weights(
        net, weights, f"the ImageNet weights of {backbone}", "or train from scratch with --pretrained none.", progress
    )


def load_torchvision_weights(net: nn.Module, weights, what: str, alternative: str, progress: bool = True) -> nn.Module:
    """Load torchvision's ``weights`` (a ``WeightsEnum`` member) into ``net`` through
    ``torch.hub``, which reads ``<torch.hub.get_dir()>/checkpoints/<file>`` when it is
    already there (a machine without network needs the file put there).

    Raises:
        PretrainedWeightsUnavailable: no network and no cached file, or a cached file that
            is corrupt or holds other weights; the message names the cache file, the URL
            and ``alternative`` (what to do without them). ``what`` names the weights.
    """
    url = weights.url
    cache_file = f"{torch.hub.get_dir()}/checkpoints/{url.rsplit('/', 1)[-1]}"
    advice = (
        f"Download that file on a machine with network access and place it at "
        f"{cache_file} (the torch hub cache, see torch.hub.get_dir() / $TORCH_HOME), {alternative}"
    )
    try:
        state = torch.hub.load_state_dict_from_url(url, map_location="cpu", progress=progress, check_hash=True)
    except (urllib.error.URLError, OSError) as err:  # no network, or an unwritable cache
        raise PretrainedWeightsUnavailable(f"could not load {what} ({weights}) from {url}: {err}. {advice}") from err
    except (RuntimeError, ValueError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile) as err:
        # a hash mismatch, or a corrupt / foreign cached file that fails to unpickle
        raise PretrainedWeightsUnavailable(
            f"{cache_file}: not readable as {what} ({weights}; "
            f"{type(err).__name__}: {err}). Delete it, or replace it with the file from {url}. {advice}"
        ) from err
    try:
        net.load_state_dict(state)
    except RuntimeError as err:  # the file holds other weights (missing keys, other shapes)
        raise PretrainedWeightsUnavailable(
            f"{cache_file}: does not hold {what} ({weights}; {err}). Delete it, or replace it with the file from {url}."
        ) from err
    return net


def check_images(images: torch.Tensor) -> None:
    """Raise :class:`InputSizeError` unless ``images`` is (B, 3, H, W), H, W % 32 == 0."""
    if images.dim() != 4 or images.shape[1] != 3:
        raise InputSizeError(f"expected images of shape (B, 3, H, W); got {tuple(images.shape)}")
    h, w = images.shape[-2:]
    if h % 32 or w % 32 or h == 0 or w == 0:
        raise InputSizeError(
            f"image height and width must be positive multiples of 32 (the ResNet's coarsest stride); got H={h}, W={w}"
        )


def _conv_bn_relu(in_ch: int, out_ch: int) -> list[nn.Module]:
    return [nn.Conv2d(in_ch, out_ch, 3, padding=1, bias=False), nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True)]


class UpStage(nn.Module):
    """Bilinear upsampling to the skip's size (x2 in a ResNet), concatenation of the skip, two
    conv3x3-BN-ReLU (NeMo's decoder, and StarMap's head in :mod:`nemopose.baseline.starmap`)."""

    def __init__(self, in_ch: int, skip_ch: int, out_ch: int):
        super().__init__()
        self.convs = nn.Sequential(*_conv_bn_relu(in_ch + skip_ch, out_ch), *_conv_bn_relu(out_ch, out_ch))

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.convs(torch.cat([x, skip], dim=1))


class FeatureExtractor(nn.Module):
    """ResNet + two-stage decoder + linear map + L2 norm; stride 8.

    Args:
        backbone: a registry name (:mod:`nemopose.backbones`): ``'resnet50'`` (the
            paper's) or ``'resnet18'`` (small, for CPU work).
        pretrained: ``'imagenet'`` loads torchvision's ImageNet weights (ResNet50:
            ``IMAGENET1K_V1`` each, as the release's ``pretrained=True``) from the torch hub cache or the
            network, raising :class:`PretrainedWeightsUnavailable` when neither works;
            ``'none'`` starts from random weights.
        feature_dim: length of the output feature vectors (128 in the paper).
        decoder_channels: output widths of the two decoder stages (stride 16, stride 8);
            default the registry's, ``(512, 256)`` for ResNet50 and ``(256, 128)`` for ResNet18.
        progress: show a download progress bar.

    Input: (B, 3, H, W) RGB in [0, 1], H and W multiples of 32. The ImageNet mean/std
    normalisation is applied inside ``forward``; do not normalise beforehand.
    Output: (B, feature_dim, H / 8, W / 8), unit L2 norm along dim 1 at every location.
    """

    stride: int = 8

    def __init__(
        self,
        backbone: str = "resnet50",
        pretrained: Literal["imagenet", "none"] = "imagenet",
        feature_dim: int = 128,
        decoder_channels: Sequence[int] | None = None,
        progress: bool = True,
    ):
        super().__init__()
        spec = backbone_spec(backbone)  # ValueError naming the known backbones
        if spec.network != "nemopose":
            builder = {"release": "nemopose.model.release.ReleaseFeatureExtractor", "upsample": "UpsampledResNet"}
            raise ValueError(
                f"backbone {backbone!r} is the {spec.network} network: build it with "
                f"{builder[spec.network]} (TrainConfig.build_extractor does)"
            )
        if pretrained not in ("imagenet", "none"):
            raise ValueError(f"pretrained must be 'imagenet' or 'none'; got {pretrained!r}")
        if feature_dim < 1:
            raise ValueError(f"feature_dim must be positive; got {feature_dim}")
        c2, c3, c4 = spec.stage_channels
        dec = tuple(spec.decoder_channels if decoder_channels is None else decoder_channels)
        if len(dec) != 2 or min(dec) < 1:
            raise ValueError(f"decoder_channels must be two positive widths; got {decoder_channels!r}")
        self.backbone_name = backbone
        self.feature_dim = feature_dim

        net = torchvision_resnet(backbone, pretrained, progress)
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1)  # stride 4
        self.layer2, self.layer3, self.layer4 = net.layer2, net.layer3, net.layer4  # 8, 16, 32
        self.up1 = UpStage(c4, c3, dec[0])  # -> stride 16
        self.up2 = UpStage(dec[0], c2, dec[1])  # -> stride 8
        self.head = nn.Conv2d(dec[1], feature_dim, 1, bias=True)

        # Constants, not parameters: non-persistent so checkpoints stay independent of them,
        # but still moved by .to().
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def check_input(self, images: torch.Tensor) -> None:
        """Raise :class:`InputSizeError` unless ``images`` is (B, 3, H, W), H, W % 32 == 0."""
        check_images(images)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) RGB in [0, 1] -> (B, feature_dim, H / 8, W / 8) unit features."""
        self.check_input(images)
        x = (images - self.pixel_mean) / self.pixel_std
        x4 = self.stem(x)
        x8 = self.layer2(x4)
        x16 = self.layer3(x8)
        x32 = self.layer4(x16)
        y = self.up2(self.up1(x32, x16), x8)
        return F.normalize(self.head(y), dim=1)


class UpsampledResNet(nn.Module):
    """The ResNet trunk's own features at stride 8, without any layer after the trunk (see
    the module docstring): the features of the paper's ablation "NeMo w/o contrastive".

    Its stages: ``layer2`` (stride 8, the solver's resolution: no upsampling) and
    ``layer3`` (stride 16, bilinearly upsampled x2), the mid-level stages whose cells
    describe object parts. ``layer4`` is left out: at stride 32 one feature spans 4 x 4
    cells, so neighbouring vertices would get nearly the same upsampled feature, and its
    ImageNet features are the most class-level (least position-specific) of the trunk;
    ``layer1`` (stride 4) is edge and colour detail that varies between instances. Each
    stage is L2-normalised on its own before they are concatenated, so that both weigh the
    same (``layer3``'s activations are larger).

    Args:
        backbone: an ``upsample`` row of the registry (:mod:`nemopose.backbones`):
            ``'resnet50-upsample'`` (the paper's) or ``'resnet18-upsample'``.
        pretrained: ``'imagenet'`` (torchvision's ImageNet weights, as
            :class:`FeatureExtractor`; :class:`PretrainedWeightsUnavailable` when they
            cannot be loaded) or ``'none'`` (random weights, for tests).
        progress: show a download progress bar.

    Input: (B, 3, H, W) RGB in [0, 1], H and W multiples of 32.
    Output: (B, feature_dim, H / 8, W / 8), ``feature_dim`` = the channels of ``layer2``
    and ``layer3`` (1536 for ResNet50, 384 for ResNet18), unit L2 norm along dim 1.
    """

    stride: int = 8

    def __init__(self, backbone: str = "resnet50-upsample", pretrained: str = "imagenet", progress: bool = True):
        super().__init__()
        spec = backbone_spec(backbone)
        if spec.network != "upsample":
            raise ValueError(f"UpsampledResNet builds the upsample backbones; {backbone!r} is a {spec.network} network")
        if pretrained not in ("imagenet", "none"):
            raise ValueError(f"pretrained must be 'imagenet' or 'none'; got {pretrained!r}")
        self.backbone_name = backbone
        self.feature_dim = spec.upsampled_dim
        net = torchvision_resnet(backbone, pretrained, progress)
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1)  # stride 4
        self.layer2, self.layer3 = net.layer2, net.layer3  # strides 8 and 16; layer4 and fc are dropped
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) RGB in [0, 1] -> (B, feature_dim, H / 8, W / 8) unit features."""
        check_images(images)
        x8 = self.layer2(self.stem((images - self.pixel_mean) / self.pixel_std))
        x16 = F.interpolate(self.layer3(x8), size=x8.shape[-2:], mode="bilinear", align_corners=False)
        return F.normalize(torch.cat([F.normalize(x8, dim=1), F.normalize(x16, dim=1)], dim=1), dim=1)
