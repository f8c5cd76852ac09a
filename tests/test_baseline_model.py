"""The baseline classifier network, the letterbox input layout, configs and checkpoint errors."""

import json
import urllib.error

import pytest
import torch

from nemopose.baseline.checkpoint import find_runs, load_baseline, load_baseline_checkpoint
from nemopose.baseline.config import BaselineConfig, config_from_json, load_baseline_config, save_baseline_config
from nemopose.baseline.model import BaselineInputError, InputLayout, PoseClassifier
from nemopose.engine.checkpoint import CheckpointError, checkpoint_path, save_checkpoint
from nemopose.engine.config import ConfigError
from nemopose.model import PretrainedWeightsUnavailable


def test_layout_of_one_category_is_the_crop_itself():
    layout = InputLayout.build({"car": (64, 96)})
    assert layout.canvas == (64, 96) and layout.placement("car") == (0, 0, 64, 96)
    image = torch.rand(3, 64, 96)
    assert torch.equal(layout.apply(image, "car"), image)


def test_general_layout_letterboxes_each_crop_at_the_canvas_centre():
    layout = InputLayout.build({"car": (32, 96), "chair": (64, 32)})
    assert layout.canvas == (64, 96)
    assert layout.placement("car") == (16, 0, 32, 96)
    assert layout.placement("chair") == (0, 32, 64, 32)
    chair = torch.rand(2, 3, 64, 32) + 0.1  # strictly positive so the padding shows
    out = layout.apply(chair, "chair")
    assert out.shape == (2, 3, 64, 96)
    assert torch.equal(out[..., 32:64], chair)  # the crop itself, not resampled
    assert (out[..., :32] == 0).all() and (out[..., 64:] == 0).all()
    car = torch.rand(3, 32, 96)
    out = layout.apply(car, "car")
    assert torch.equal(out[:, 16:48], car) and (out[:, :16] == 0).all() and (out[:, 48:] == 0).all()


def test_input_scale_resizes_every_crop_by_one_factor():
    layout = InputLayout.build({"car": (64, 192), "chair": (128, 64)}, scale=0.5)
    assert layout.canvas == (64, 96)
    assert layout.placement("car") == (16, 0, 32, 96) and layout.placement("chair") == (0, 32, 64, 32)
    flat = torch.full((3, 128, 64), 0.7)
    out = layout.apply(flat, "chair")
    assert torch.allclose(out[:, :, 32:64], torch.full((3, 64, 32), 0.7), atol=1e-6)
    assert InputLayout.from_json(json.loads(json.dumps(layout.to_json()))) == layout


def test_layout_errors_name_the_problem():
    layout = InputLayout.build({"car": (32, 64)})
    with pytest.raises(BaselineInputError, match="not trained on category 'bus'"):
        layout.apply(torch.rand(3, 32, 64), "bus")
    with pytest.raises(BaselineInputError, match="car crops are 32x64"):
        layout.apply(torch.rand(3, 32, 32), "car")
    with pytest.raises(ValueError, match="smaller than 32"):
        InputLayout.build({"car": (32, 64)}, scale=0.5)
    with pytest.raises(ValueError, match="canvas"):
        InputLayout.from_json({**layout.to_json(), "canvas": [1, 2]})


def test_classifier_scores_three_heads_and_normalises_inside():
    torch.manual_seed(0)
    net = PoseClassifier("resnet18", "none", (24, 12, 6)).eval()
    images = torch.rand(2, 3, 32, 64)
    out = net(images)
    assert {k: tuple(v.shape) for k, v in out.items()} == {"azimuth": (2, 24), "elevation": (2, 12), "theta": (2, 6)}
    assert all(torch.isfinite(v).all() for v in out.values())
    # the ImageNet normalisation is inside: feeding the normalised image through the trunk directly
    x = (images - torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)) / torch.tensor([0.229, 0.224, 0.225]).view(
        1, 3, 1, 1
    )
    pooled = net.trunk(x).mean(dim=(2, 3))
    assert torch.allclose(net.azimuth(pooled), out["azimuth"], atol=1e-5)
    # each sample is scored independently in eval mode (no batch coupling)
    assert torch.allclose(net(images[:1])["theta"], out["theta"][:1], atol=1e-5)
    with pytest.raises(BaselineInputError, match="H, W >= 32"):
        net(torch.rand(1, 3, 16, 64))


def test_missing_imagenet_weights_raise_a_clear_error(monkeypatch):
    def offline(*args, **kwargs):
        raise urllib.error.URLError("no network")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", offline)
    with pytest.raises(PretrainedWeightsUnavailable, match="--pretrained none"):
        PoseClassifier("resnet18", "imagenet")


def test_config_validation_and_json_round_trip(tmp_path):
    cfg = BaselineConfig(
        data="d", mode="general", categories=("a", "b"), backbone="resnet18", lr_milestones=(3, 7), input_scale=1
    )
    assert isinstance(cfg.input_scale, float)
    save_baseline_config(cfg, tmp_path)
    assert load_baseline_config(tmp_path) == cfg
    with pytest.raises(ConfigError, match="one category"):
        BaselineConfig(mode="specific", categories=("a", "b"))
    with pytest.raises(ConfigError, match="backbone"):
        BaselineConfig(backbone="vgg")
    with pytest.raises(ConfigError, match="azimuth_bins"):
        BaselineConfig(azimuth_bins=0)
    with pytest.raises(ConfigError, match="increasing"):
        BaselineConfig(lr_milestones=(5, 2))
    with pytest.raises(ConfigError, match="x.json: unknown key 'bogus'"):
        config_from_json({"bogus": 1}, "x.json")
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(ConfigError, match="config.json: not valid JSON"):
        load_baseline_config(tmp_path)


def test_checkpoint_errors_name_the_file(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_baseline_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        find_runs(tmp_path)
    nemo = save_checkpoint(checkpoint_path(tmp_path / "nemo", 1), {"format": "nemopose-checkpoint", "version": 1})
    with pytest.raises(CheckpointError, match="it is a NeMo checkpoint, which nemopose evaluate"):
        load_baseline(nemo)
    torn = tmp_path / "torn.pt"
    torn.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="torn.pt: not a checkpoint file"):
        load_baseline(torn)
    partial = save_checkpoint(
        tmp_path / "partial.pt", {"format": "nemopose-baseline-checkpoint", "version": 1, "config": {}}
    )
    with pytest.raises(CheckpointError, match="lacks field 'mode'"):
        load_baseline(partial)
    # find_runs: run folders inside an output folder, in name order
    for name in ("b", "a"):
        save_checkpoint(checkpoint_path(tmp_path / "out" / name, 3), {})
    assert [p.parent.parent.name for p in find_runs(tmp_path / "out")] == ["a", "b"]
