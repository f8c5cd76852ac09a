"""The backbone registry: every ResNet trunk nemopose builds, one row each.

A row names the torchvision constructor and ImageNet weights (strings, looked up only
when a network is built, so that this module, the configs and ``nemopose --help`` need no
torch), the output channels of the trunk's stages, the default widths of NeMo's decoder
and the label the tables use. Everything else is derived from :data:`BACKBONE_SPECS`:

* the ``backbone`` choices of :class:`~nemopose.engine.config.TrainConfig`,
  :class:`~nemopose.baseline.config.BaselineConfig` and their CLI options
  (:data:`BACKBONE_NAMES`);
* NeMo's decoder (:class:`nemopose.model.FeatureExtractor`, the channels and default
  widths; ``nemopose.model.BACKBONES``) and the trunk it is built on
  (:func:`nemopose.model.backbone.torchvision_resnet`);
* the classification baseline's pooled width (``nemopose.baseline.model.TRUNK_CHANNELS``);
* the model names of the tables (``Res18-Specific``: :func:`backbone_label`);
* the width of the ``upsample`` network's features (:attr:`BackboneSpec.upsampled_dim`),
  which the configs check ``feature_dim`` against.

Adding a backbone is adding a row (a torchvision ResNet: the networks use its ``conv1``,
``bn1``, ``relu``, ``maxpool`` and ``layer1`` .. ``layer4``).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["BackboneSpec", "BACKBONE_SPECS", "BACKBONE_NAMES", "TRUNK_NAMES", "backbone_spec", "backbone_label"]


@dataclass(frozen=True)
class BackboneSpec:
    """One backbone of the registry.

    Attributes:
        name: the ``--backbone`` value (``resnet50``).
        label: its short name in model names (``Res50``: ``Res50-Specific``).
        torchvision_model: the constructor in ``torchvision.models`` (``resnet50``).
        imagenet_weights: its ImageNet weights in ``torchvision.models``, as
            ``<WeightsEnum>.<member>`` (``ResNet50_Weights.IMAGENET1K_V1``).
        stage_channels: output channels of ``layer2``, ``layer3``, ``layer4`` (strides
            8, 16, 32); the last is the width of the pooled trunk feature.
        decoder_channels: default widths of NeMo's two decoder stages (strides 16, 8);
            ``(0, 0)`` for the ``upsample`` network, which has no decoder.
        network: the feature network on the trunk: ``nemopose`` (NeMo's decoder,
            :class:`nemopose.model.FeatureExtractor`; also the classification baselines'
            trunk), ``release`` (the published release's network, layer for layer,
            :class:`nemopose.model.release.ReleaseFeatureExtractor`, whose trained models
            ``nemopose import release`` reads; its decoder widths are fixed) or
            ``upsample`` (no layer after the trunk: ``layer2`` and ``layer3`` bilinearly
            upsampled to stride 8, each L2-normalised, concatenated;
            :class:`nemopose.model.UpsampledResNet`, the paper's "w/o contrastive" features).
    """

    name: str
    label: str
    torchvision_model: str
    imagenet_weights: str
    stage_channels: tuple[int, int, int]
    decoder_channels: tuple[int, int]
    network: str = "nemopose"

    @property
    def trunk_channels(self) -> int:
        """Channels of the trunk's last stage (stride 32), what global pooling gives."""
        return self.stage_channels[-1]

    @property
    def upsampled_dim(self) -> int | None:
        """Feature width of the ``upsample`` network (``layer2`` + ``layer3`` channels:
        1536 for ResNet50); None for the networks with a head of ``feature_dim`` rows."""
        return self.stage_channels[0] + self.stage_channels[1] if self.network == "upsample" else None


#: The backbones, the default (the paper's) first. ResNet50 follows the paper (V1 weights:
#: torchvision's old ``pretrained=True``, which the published release used; 256 channels
#: at stride 8); ResNet18 (for CPU work) halves the decoder as its layers are 4x narrower.
#: The ``-upsample`` rows are the same trunks without trained layers after them (the ablation
#: "NeMo w/o contrastive", ``nemopose train --preset no-contrastive``).
BACKBONE_SPECS: dict[str, BackboneSpec] = {
    spec.name: spec
    for spec in (
        BackboneSpec("resnet50", "Res50", "resnet50", "ResNet50_Weights.IMAGENET1K_V1", (512, 1024, 2048), (512, 256)),
        BackboneSpec("resnet18", "Res18", "resnet18", "ResNet18_Weights.IMAGENET1K_V1", (128, 256, 512), (256, 128)),
        BackboneSpec(
            "resnet50-release",
            "Res50",
            "resnet50",
            "ResNet50_Weights.IMAGENET1K_V1",
            (512, 1024, 2048),
            (512, 256),
            network="release",
        ),
        BackboneSpec(
            "resnet50-upsample",
            "Res50",
            "resnet50",
            "ResNet50_Weights.IMAGENET1K_V1",
            (512, 1024, 2048),
            (0, 0),
            network="upsample",
        ),
        BackboneSpec(
            "resnet18-upsample",
            "Res18",
            "resnet18",
            "ResNet18_Weights.IMAGENET1K_V1",
            (128, 256, 512),
            (0, 0),
            network="upsample",
        ),
    )
}

#: The backbone names, in registry order (the choices of ``nemopose train --backbone``).
BACKBONE_NAMES: tuple[str, ...] = tuple(BACKBONE_SPECS)
#: The backbones of nemopose's own network (NeMo's decoder on the trunk): those that
#: :class:`nemopose.model.FeatureExtractor` builds and the baselines' choices.
TRUNK_NAMES: tuple[str, ...] = tuple(name for name, spec in BACKBONE_SPECS.items() if spec.network == "nemopose")


def backbone_spec(name: str) -> BackboneSpec:
    """The registry row of ``name``; ValueError naming the known backbones otherwise."""
    if name not in BACKBONE_SPECS:
        raise ValueError(f"backbone must be one of {sorted(BACKBONE_SPECS)}; got {name!r}")
    return BACKBONE_SPECS[name]


def backbone_label(name: str) -> str:
    """The label of a backbone in model names: ``resnet18`` -> ``Res18``."""
    return backbone_spec(name).label
