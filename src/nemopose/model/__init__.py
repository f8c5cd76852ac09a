"""nemopose.model: the backbone feature extractor, neural mesh feature banks, and the
contrastive training loss.

    FeatureExtractor        image (B, 3, H, W) in [0, 1] -> unit features (B, 128, H/8, W/8)
    UpsampledResNet         the trunk's own features at stride 8, no layer after it ("w/o contrastive")
    NeuralMeshModel         per-subtype vertex banks + shared clutter bank (buffers)
    contrastive_loss        the NeMo training loss; returns the features for bank updates
"""

from .backbone import (
    BACKBONES,
    IMAGENET_MEAN,
    IMAGENET_STD,
    FeatureExtractor,
    InputSizeError,
    PretrainedWeightsUnavailable,
    UpsampledResNet,
)
from .feature_bank import BankInputError, NeuralMeshModel
from .loss import (
    BACKGROUND_RULES,
    ContrastiveLossConfig,
    ContrastiveLossOutput,
    contrastive_loss,
    remove_near_mask,
    sample_background_cells,
    vertex_cells,
)

__all__ = [
    "BACKBONES",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "FeatureExtractor",
    "InputSizeError",
    "PretrainedWeightsUnavailable",
    "UpsampledResNet",
    "BankInputError",
    "NeuralMeshModel",
    "BACKGROUND_RULES",
    "ContrastiveLossConfig",
    "ContrastiveLossOutput",
    "contrastive_loss",
    "remove_near_mask",
    "sample_background_cells",
    "vertex_cells",
]
