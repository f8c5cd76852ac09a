"""FeatureExtractor: shapes, stride, unit features, input normalisation, pretrained loading."""

import urllib.error

import pytest
import torch
import torch.nn.functional as F
import torchvision

from nemopose.model import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    FeatureExtractor,
    InputSizeError,
    PretrainedWeightsUnavailable,
)


@pytest.fixture(scope="module")
def resnet18():
    torch.manual_seed(0)
    return FeatureExtractor("resnet18", "none")


def test_resnet18_output_shape_stride_and_unit_norm(resnet18):
    images = torch.rand(2, 3, 64, 96)
    resnet18.eval()
    with torch.no_grad():
        out = resnet18(images)
    assert resnet18.stride == 8
    assert out.shape == (2, 128, 64 // 8, 96 // 8)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(2, 8, 12))
    # Images are processed independently in eval mode (no cross-talk through batch stats).
    with torch.no_grad():
        single = resnet18(images[1:])
    torch.testing.assert_close(single[0], out[1], atol=1e-5, rtol=1e-4)


def test_feature_dim_and_decoder_widths_are_configurable():
    m = FeatureExtractor("resnet18", "none", feature_dim=16, decoder_channels=(32, 24))
    assert m.head.in_channels == 24 and m.head.out_channels == 16
    out = m(torch.rand(1, 3, 32, 64))
    assert out.shape == (1, 16, 4, 8)


def test_resnet50_wiring_gives_256_channels_at_stride_8():
    m = FeatureExtractor("resnet50", "none")
    assert m.head.in_channels == 256 and m.head.bias is not None
    m.eval()
    with torch.no_grad():
        out = m(torch.rand(1, 3, 32, 64))
    assert out.shape == (1, 128, 4, 8)


def test_forward_normalises_input_with_imagenet_statistics_and_uses_one_head(resnet18):
    """The module's output equals the pipeline applied by hand to mean/std-normalised RGB."""
    resnet18.eval()
    images = torch.rand(1, 3, 64, 64)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        x = (images - mean) / std
        x8 = resnet18.layer2(resnet18.stem(x))
        x16 = resnet18.layer3(x8)
        y = resnet18.up2(resnet18.up1(resnet18.layer4(x16), x16), x8)
        expected = F.normalize(F.conv2d(y, resnet18.head.weight, resnet18.head.bias), dim=1)
        got = resnet18(images)
        # The bias matters: dropping it (the release's test-time quirk) changes the output.
        no_bias = F.normalize(F.conv2d(y, resnet18.head.weight), dim=1)
    torch.testing.assert_close(got, expected)
    assert (got - no_bias).abs().max() > 1e-4


@pytest.mark.parametrize("shape", [(1, 3, 60, 64), (1, 3, 64, 72), (3, 64, 64), (1, 1, 64, 64)])
def test_bad_input_shape_raises_clear_error(resnet18, shape):
    with pytest.raises(InputSizeError, match="multiples of 32|shape"):
        resnet18(torch.rand(shape))


def test_unknown_backbone_or_pretrained_choice():
    with pytest.raises(ValueError, match="backbone"):
        FeatureExtractor("vgg16", "none")
    with pytest.raises(ValueError, match="pretrained"):
        FeatureExtractor("resnet18", "yes")


@pytest.mark.parametrize(
    "error",
    [urllib.error.URLError("no route to host"), OSError("read-only file system"), RuntimeError("invalid hash value")],
)
def test_pretrained_unavailable_gives_actionable_error(monkeypatch, error):
    def fail(url, *args, **kwargs):
        raise error

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", fail)
    with pytest.raises(PretrainedWeightsUnavailable) as info:
        FeatureExtractor("resnet18", "imagenet")
    msg = str(info.value)
    url = torchvision.models.ResNet18_Weights.IMAGENET1K_V1.url
    assert url in msg
    assert torch.hub.get_dir() in msg and url.rsplit("/", 1)[-1] in msg  # where to put the file
    assert "--pretrained none" in msg
    assert isinstance(info.value.__cause__, type(error))


def test_unrelated_errors_are_not_swallowed(monkeypatch):
    def fail(url, *args, **kwargs):
        raise TypeError("a bug, not a download problem")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", fail)
    with pytest.raises(TypeError, match="a bug"):
        FeatureExtractor("resnet18", "imagenet")


def test_pretrained_weights_are_loaded_from_torch_hub(monkeypatch):
    torch.manual_seed(123)
    reference = torchvision.models.resnet18(weights=None).state_dict()
    requested = []

    def fake_download(url, *args, **kwargs):
        requested.append(url)
        return reference

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", fake_download)
    m = FeatureExtractor("resnet18", "imagenet")
    assert requested == [torchvision.models.ResNet18_Weights.IMAGENET1K_V1.url]
    torch.testing.assert_close(m.stem[0].weight, reference["conv1.weight"], rtol=0, atol=0)
    torch.testing.assert_close(m.layer4[1].conv2.weight, reference["layer4.1.conv2.weight"], rtol=0, atol=0)

    requested.clear()
    # resnet50 asks for its own (V1) file; a file holding resnet18's weights is named as such
    with pytest.raises(
        PretrainedWeightsUnavailable, match=r"resnet50-.*\.pth: does not hold the ImageNet weights of resnet50"
    ):
        FeatureExtractor("resnet50", "imagenet")
    assert requested == [torchvision.models.ResNet50_Weights.IMAGENET1K_V1.url]  # the release's weights


def test_a_corrupt_cached_weights_file_is_named(monkeypatch, tmp_path):
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    name = torchvision.models.ResNet18_Weights.IMAGENET1K_V1.url.rsplit("/", 1)[-1]
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / name).write_text("garbage\n")  # read from the cache: no download, no hash check
    with pytest.raises(
        PretrainedWeightsUnavailable, match=rf"checkpoints/{name}: not readable as the ImageNet weights"
    ):
        FeatureExtractor("resnet18", "imagenet")


# -- the backbone registry -------------------------------------------------------------------


def test_every_registry_backbone_has_the_channels_its_row_states():
    """Each row's stage widths are those of the torchvision network it names, and every
    table derived from the registry (NeMo's, the baseline's, the configs' choices) agrees."""
    import typing

    from nemopose.backbones import BACKBONE_NAMES, BACKBONE_SPECS, TRUNK_NAMES, backbone_label
    from nemopose.baseline.config import BaselineConfig
    from nemopose.baseline.model import TRUNK_CHANNELS
    from nemopose.engine.config import TrainConfig
    from nemopose.model import BACKBONES
    from nemopose.model.backbone import torchvision_resnet

    assert BACKBONE_NAMES[0] == "resnet50"  # the paper's, the configs' default
    for name, spec in BACKBONE_SPECS.items():
        net = torchvision_resnet(name, "none", progress=False).eval()
        with torch.no_grad():
            x = net.layer1(net.maxpool(net.relu(net.bn1(net.conv1(torch.rand(1, 3, 64, 64))))))
            widths = []
            for stage in (net.layer2, net.layer3, net.layer4):
                x = stage(x)
                widths.append(x.shape[1])
        assert tuple(widths) == spec.stage_channels, name
        assert TRUNK_CHANNELS[name] == spec.trunk_channels == net.fc.in_features
        assert backbone_label(name) == spec.label
        if spec.network == "nemopose":  # NeMo's decoder on the trunk (the release's network has its own)
            assert BACKBONES[name] == (spec.stage_channels, spec.decoder_channels)
        # only the upsample network's width is fixed by its stages (layer2 + layer3)
        assert spec.upsampled_dim == (sum(widths[:2]) if spec.network == "upsample" else None), name
    assert set(BACKBONES) == set(TRUNK_NAMES) == {n for n, s in BACKBONE_SPECS.items() if s.network == "nemopose"}
    assert typing.get_args(typing.get_type_hints(TrainConfig)["backbone"]) == BACKBONE_NAMES
    assert typing.get_args(typing.get_type_hints(BaselineConfig)["backbone"]) == TRUNK_NAMES
    assert (backbone_label("resnet50"), backbone_label("resnet18")) == ("Res50", "Res18")
    with pytest.raises(
        ValueError,
        match=r"backbone must be one of \['resnet18', 'resnet18-upsample', 'resnet50', 'resnet50-release', "
        r"'resnet50-upsample'\]; got 'vgg16'",
    ):
        backbone_label("vgg16")


def test_the_registry_and_the_configs_import_without_torch():
    """``nemopose --help`` needs the backbone choices; the registry holds strings only."""
    import subprocess
    import sys

    code = (
        "import sys, nemopose.backbones, nemopose.engine.config, nemopose.baseline.config; "
        "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
