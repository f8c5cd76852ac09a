"""The ablation "NeMo w/o contrastive": the trunk's own upsampled features (no layer after the
trunk) and training that only accumulates the feature banks (``--objective accumulate``)."""

import json
import math
import os
import subprocess
import sys
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F
from click.testing import CliRunner

from ddp_checks import free_port
from nemopose.cli import main
from nemopose.data import PreparedDataset
from nemopose.engine import ConfigError, TrainConfig
from nemopose.engine.accumulate import AccumulatingTrainer, pass_batches
from nemopose.engine.checkpoint import latest_checkpoint, load_checkpoint, load_for_inference
from nemopose.engine.config import PRESETS
from nemopose.engine.toydata import write_toy_dataset
from nemopose.engine.trainer import NonFiniteLossError, Trainer, train
from nemopose.model import FeatureExtractor, InputSizeError, UpsampledResNet
from nemopose.model.backbone import torchvision_resnet
from pose_oracle import add_test_splits


@pytest.fixture(scope="module")
def toy_root(tmp_path_factory):
    """7 coloured-box images of 64 x 64, two subtypes: 7 is no multiple of the batches below."""
    return write_toy_dataset(tmp_path_factory.mktemp("toy"), 7, num_subtypes=2)


def tiny(root, **over) -> TrainConfig:
    values = dict(
        data=str(root),
        category="box",
        objective="accumulate",
        backbone="resnet18-upsample",
        pretrained="none",
        feature_dim=384,
        batch_size=3,
        epochs=2,
        num_workers=0,
        num_clutter=32,
        background_cells="no_vertex",
        device="cpu",
        progress=False,
        log_every=1,
        checkpoint_every=0,
    )
    values.update(over)
    return TrainConfig(**values)


# -- the extractor ---------------------------------------------------------------------------


@pytest.mark.parametrize("backbone, width", [("resnet18-upsample", 128 + 256), ("resnet50-upsample", 512 + 1024)])
def test_the_upsampled_trunk_gives_unit_features_of_layer2_and_layer3_at_stride_8(backbone, width):
    torch.manual_seed(0)
    net = UpsampledResNet(backbone, pretrained="none").eval()
    assert net.feature_dim == width
    # nothing after the trunk: every weight is one of torchvision's ResNet stages
    assert {name.split(".")[0] for name in net.state_dict()} == {"stem", "layer2", "layer3"}
    images = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        out = net(images)
    assert out.shape == (2, width, 8, 12)
    assert torch.allclose(out.norm(dim=1), torch.ones(2, 8, 12), atol=1e-5)

    # the same composition written out on a torchvision ResNet with the same weights
    ref = torchvision_resnet(backbone, "none", progress=False).eval()
    ref.load_state_dict({**ref.state_dict(), **_as_torchvision(net.state_dict())})
    x = (images - torch.tensor([0.485, 0.456, 0.406])[:, None, None]) / torch.tensor([0.229, 0.224, 0.225])[
        :, None, None
    ]
    with torch.no_grad():
        x8 = ref.layer2(ref.layer1(ref.maxpool(ref.relu(ref.bn1(ref.conv1(x))))))
        x16 = ref.layer3(x8)
    c2 = x8.shape[1]
    up = F.interpolate(x16, scale_factor=2, mode="bilinear", align_corners=False)
    assert torch.allclose(out[:, :c2] * math.sqrt(2), F.normalize(x8, dim=1), atol=1e-5)
    assert torch.allclose(out[:, c2:] * math.sqrt(2), F.normalize(up, dim=1), atol=1e-5)

    with pytest.raises(InputSizeError, match="multiples of 32"):
        net(torch.rand(1, 3, 64, 40))
    with pytest.raises(ValueError, match="is the upsample network: build it with UpsampledResNet"):
        FeatureExtractor(backbone, pretrained="none")
    with pytest.raises(ValueError, match="builds the upsample backbones"):
        UpsampledResNet("resnet18", pretrained="none")


def _as_torchvision(state: dict) -> dict:
    """UpsampledResNet's keys as torchvision's: stem.0 conv1, stem.1 bn1, stem.4 layer1."""
    names = {"stem.0": "conv1", "stem.1": "bn1", "stem.4": "layer1"}
    out = {}
    for key, value in state.items():
        head, _, rest = key.partition(".")
        if head == "stem":
            index, _, rest = rest.partition(".")
            key = f"{names[f'stem.{index}']}.{rest}"
        out[key] = value
    return out


# -- settings ------------------------------------------------------------------------------------


def test_the_upsample_backbones_need_their_own_width_and_no_decoder():
    with pytest.raises(
        ConfigError, match=r"feature_dim must be 1536 with backbone resnet50-upsample.*--feature-dim 1536"
    ):
        TrainConfig(backbone="resnet50-upsample")
    with pytest.raises(ConfigError, match=r"decoder_channels must be empty with backbone resnet18-upsample"):
        TrainConfig(backbone="resnet18-upsample", feature_dim=384, decoder_channels=(32, 16))
    with pytest.raises(ConfigError, match="objective"):
        TrainConfig(objective="ml")
    preset = PRESETS["no-contrastive"]
    assert (preset.objective, preset.backbone, preset.pretrained, preset.feature_dim, preset.epochs) == (
        "accumulate",
        "resnet50-upsample",
        "imagenet",
        1536,
        1,
    )
    assert preset.background_cells == PRESETS["paper"].background_cells == "no_vertex"


@pytest.mark.parametrize("num_samples, batch_size", [(1, 1), (7, 3), (10, 5), (11, 4), (3, 8), (1001, 100)])
def test_a_pass_is_cut_into_batches_of_at_most_the_batch_that_cover_every_image_once(num_samples, batch_size):
    bounds = pass_batches(num_samples, batch_size)
    assert len(bounds) == math.ceil(num_samples / batch_size)
    covered = [i for start, end in bounds for i in range(start, end)]
    assert covered == list(range(num_samples))
    sizes = [end - start for start, end in bounds]
    assert max(sizes) <= batch_size and max(sizes) - min(sizes) <= 1


# -- the accumulate mode ---------------------------------------------------------------------------


def _state(module) -> dict:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _independent_means(extractor, dataset, stride=8):
    """Per subtype and vertex, the sum and count of the extractor's features at the visible
    vertices' cells, image by image and vertex by vertex."""
    S, V, D = 2, max(m.num_vertices for m in dataset.meshes()), extractor.feature_dim
    sums, counts = torch.zeros(S, V, D, dtype=torch.float64), torch.zeros(S, V, dtype=torch.float64)
    with torch.no_grad():
        for i in range(len(dataset)):
            sample = dataset[i]
            fmap = extractor(sample["image"][None])[0].double()
            h, w = fmap.shape[-2:]
            s = int(sample["mesh_index"])
            for v, ((x, y), seen) in enumerate(zip(sample["vertices_2d"].tolist(), sample["visible"].tolist())):
                row, col = math.floor(y / stride), math.floor(x / stride)
                if seen and 0 <= row < h and 0 <= col < w:
                    sums[s, v] += fmap[:, row, col]
                    counts[s, v] += 1
    return sums, counts


def test_accumulating_changes_only_the_banks_to_the_visible_vertex_means(toy_root, tmp_path):
    config = tiny(toy_root)
    trainer = AccumulatingTrainer(config, tmp_path / "run")
    before, banks_before = _state(trainer.extractor), _state(trainer.bank)
    try:
        result = trainer.fit()
    finally:
        trainer.close()
    assert result.step == 2 * 3  # two passes of 7 images in batches of 2, 2 and 3
    after = _state(trainer.extractor)
    assert after.keys() == before.keys()
    for name in before:  # weights and BatchNorm statistics bit for bit
        assert torch.equal(after[name], before[name]), name
    assert all(p.grad is None for p in trainer.extractor.parameters())
    state = load_checkpoint(result.checkpoint)
    assert state["optimizer"] is None
    assert all(torch.equal(state["extractor"][k], before[k]) for k in before)

    # the rows: normalised means of the features over every image (twice: two passes) where visible
    dataset = PreparedDataset(toy_root, "box", "train", mesh_type="multi_cuboid")
    sums, counts = _independent_means(trainer.extractor, dataset)
    assert torch.equal(state["accumulator"]["vertex_counts"], 2 * counts)
    assert torch.allclose(state["accumulator"]["vertex_sums"], 2 * sums, atol=1e-6)
    rows, seen = state["banks"]["vertex_features"], counts > 0
    assert 0 < int(seen.sum()) < int(trainer.bank.vertex_valid().sum())  # some vertices are never seen
    assert torch.allclose(rows[seen].double(), F.normalize(sums, dim=-1)[seen], atol=1e-5)
    assert torch.equal(rows[~seen], banks_before["vertex_features"][~seen])  # unseen rows kept their start

    # the clutter ring: the features of background cells (cells without a projected vertex), unit
    model = load_for_inference(result.checkpoint)
    clutter = state["banks"]["clutter_features"]
    assert int(state["banks"]["clutter_pointer"]) == (2 * 7 * 5) % 32
    background = []
    with torch.no_grad():
        for i in range(len(dataset)):
            sample = dataset[i]
            fmap = model.extractor(sample["image"][None])[0]
            occupied = torch.zeros(fmap.shape[-2:], dtype=torch.bool)
            for x, y in sample["vertices_2d"].tolist():
                if 0 <= y < 64 and 0 <= x < 64:
                    occupied[int(y // 8), int(x // 8)] = True
            background.append(fmap[:, ~occupied].T)
    best = (clutter @ torch.cat(background).T).amax(dim=1)
    assert torch.allclose(best, torch.ones_like(best), atol=1e-5)

    lines = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines] == list(range(1, 7)) and lines[-1]["epoch"] == 1
    assert all(0 <= m["loss"] <= 2 and 0 < m["seen"] <= 1 for m in lines)
    assert (
        lines[2]["seen"]
        == lines[-1]["seen"]
        == pytest.approx(float(seen.sum()) / int(trainer.bank.vertex_valid().sum()))
    )


def test_an_accumulating_run_resumes_exactly(toy_root, tmp_path):
    config = tiny(toy_root, augment="photometric", occluder_patches=0.5)  # randomness, from (seed, epoch, index)
    train(config, tmp_path / "whole")
    train(replace(config, max_steps=4), tmp_path / "split")
    resumed = train(config, tmp_path / "split", resume=True)
    assert resumed.step == 6
    a, b = load_checkpoint(tmp_path / "whole"), load_checkpoint(tmp_path / "split")
    for group in ("banks", "accumulator", "extractor"):
        assert a[group].keys() == b[group].keys()
        for name in a[group]:
            assert torch.equal(a[group][name], b[group][name]), f"{group}.{name}"
    # the objective is no runtime field: a resume cannot switch it
    with pytest.raises(ConfigError, match="objective"):
        train(replace(config, objective="contrastive", epochs=3), tmp_path / "split", resume=True)


def test_the_contrastive_trainer_refuses_an_accumulate_config_and_nan_features_stop_the_run(toy_root, tmp_path, caplog):
    with pytest.raises(ConfigError, match="nemopose.engine.train picks the trainer"):
        Trainer(tiny(toy_root), tmp_path / "a")
    # a network with layers after the trunk: they would stay random, which the run says
    AccumulatingTrainer(
        tiny(toy_root, backbone="resnet18", feature_dim=16, decoder_channels=(32, 16)), tmp_path / "c"
    ).close()
    assert "the layers of resnet18 after its trunk keep their random start" in caplog.text
    trainer = AccumulatingTrainer(tiny(toy_root, epochs=1), tmp_path / "b")
    banks = _state(trainer.bank)
    trainer.model = lambda images: torch.full((images.shape[0], 384, 8, 8), float("nan"))
    try:
        with pytest.raises(NonFiniteLossError, match="non-finite features at step 1 .*before the banks change"):
            trainer.fit()
    finally:
        trainer.close()
    assert all(torch.equal(v, banks[k]) for k, v in trainer.bank.state_dict().items())


def test_the_cli_trains_the_ablation_and_evaluate_visualize_and_table_read_it(tmp_path):
    """The documented recipe (``--preset no-contrastive``), random weights standing in for ImageNet's
    (and ResNet18's trunk for ResNet50's, for speed: the test above builds both)."""
    root = add_test_splits(write_toy_dataset(tmp_path / "toy", 4, num_subtypes=2), levels=(("test", 0),))
    run, out = tmp_path / "run", tmp_path / "eval"
    args = ["train", "--preset", "no-contrastive", "--pretrained", "none", "--data", str(root), "--category", "box"]
    args += ["--backbone", "resnet18-upsample", "--feature-dim", "384", "--out", str(run), "--num-workers", "0"]
    args += ["--num-clutter", "64", "--no-progress", "--device", "cpu"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "finished at step 1;" in result.output  # one pass; the split is smaller than the batch
    state = load_checkpoint(run)
    assert state["config"]["objective"] == "accumulate" and state["banks"]["vertex_features"].shape[-1] == 384

    common = ["--init-samples", "6", "--steps", "3", "--no-progress", "--device", "cpu"]
    result = CliRunner().invoke(
        main,
        ["evaluate", "--checkpoint", str(run), "--data", str(root), "--splits", "test", "--out", str(out)]
        + ["--batch-size", "4", "--num-workers", "0", *common],
    )
    assert result.exit_code == 0, result.output
    settings = json.loads((out / "predictions" / "box" / "settings.json").read_text())
    assert settings["model"] == "NeMo-MultiCuboid w/o contrastive"
    result = CliRunner().invoke(main, ["table", str(out)])
    assert result.exit_code == 0, result.output
    assert "| NeMo-MultiCuboid w/o contrastive |" in result.output

    result = CliRunner().invoke(
        main,
        ["visualize", "--checkpoint", str(run), "--data", str(root), "--split", "test", "--count", "1"]
        + ["--out", str(tmp_path / "v"), "--no-landscape", *common],
    )
    assert result.exit_code == 0, result.output
    assert list((tmp_path / "v").glob("test-*_input.png"))
    photo = root / "box" / "train" / "images" / "toy_00000.png"
    result = CliRunner().invoke(
        main, ["infer", "--checkpoint", str(run), str(photo), "--out", str(tmp_path / "i")] + common
    )
    assert result.exit_code == 0, result.output
    assert len((tmp_path / "i" / "poses.jsonl").read_text().splitlines()) == 1


def test_two_gloo_processes_accumulate_what_one_does(toy_root, tmp_path):
    config = tiny(toy_root, epochs=1, accumulation_steps=1, num_clutter=12)  # batches of 2, 2, 3 images
    flags = []
    for name, value in config.to_json().items():
        flag = "--" + ("mesh" if name == "mesh_type" else name).replace("_", "-")
        if isinstance(value, bool):
            flags.append(flag if value else f"--no-{flag[2:]}")
        elif isinstance(value, list):
            flags += [flag, ",".join(str(v) for v in value)] if value else []
        else:
            flags += [flag, str(value)]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node", "2"]
    cmd += ["--master_addr", "127.0.0.1", "--master_port", str(free_port()), "-m", "nemopose", "train"]
    cmd += ["--out", str(tmp_path / "ddp"), *flags]
    proc = subprocess.run(cmd, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert proc.stdout.count("finished at step 3;") == 1
    train(config, tmp_path / "single")
    a, b = load_checkpoint(latest_checkpoint(tmp_path / "ddp")), load_checkpoint(tmp_path / "single")
    assert torch.equal(a["accumulator"]["vertex_counts"], b["accumulator"]["vertex_counts"])
    assert torch.allclose(a["accumulator"]["vertex_sums"], b["accumulator"]["vertex_sums"], atol=1e-5)
    for name in ("vertex_features", "clutter_features", "clutter_pointer"):
        assert torch.allclose(a["banks"][name].double(), b["banks"][name].double(), atol=1e-6), name
