"""``nemopose detect``: COCO detections -> a boxes file that ``infer --boxes`` takes.

A fake detector with torchvision's interface stands in for the COCO weights (which
cannot be downloaded here); one test runs torchvision's real detector architecture with
random weights through the real weight-loading path."""

import json
import math
import urllib.error
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from PIL import Image

from nemopose.cli import main
from nemopose.data.format import read_records
from nemopose.engine.toydata import write_toy_dataset
from nemopose.eval import EvalError, infer, read_boxes
from nemopose.eval.detect import COCO_CLASSES, DETECTORS, coco_classes_for, detect_boxes
from nemopose.model import PretrainedWeightsUnavailable
from nemopose.pose import PoseConfig
from pose_oracle import oracle_model

HALF = 30.0  # the boxes are 60 x 60 around a pasted crop's centre: framed at scale 1, the crop itself


def _coco_id(name: str) -> int:
    import torchvision.models.detection as tvd

    return tvd.FasterRCNN_ResNet50_FPN_V2_Weights.COCO_V1.meta["categories"].index(name)


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """Toy training crops pasted into larger black photos, each at its own place; the
    true object box of each photo (by file name); and an empty photo."""
    root = write_toy_dataset(
        tmp_path_factory.mktemp("toy"), 3, crop_size=(128, 128), num_subtypes=1, target_vertices=120, seed=3
    )
    folder = tmp_path_factory.mktemp("photos")
    records = read_records(root / "box" / "train" / "records.jsonl")
    truth = {}
    for k, record in enumerate(records):
        crop = np.asarray(Image.open(root / "box" / "train" / "images" / f"{record.id}.png").convert("RGB"))
        H, W = crop.shape[:2]
        dx, dy = 10 + 20 * k, 5 + 7 * k
        photo = np.zeros((H + 40, W + 80, 3), dtype=np.uint8)
        photo[dy : dy + H, dx : dx + W] = crop
        Image.fromarray(photo).save(folder / f"p{k}.png")
        cx, cy = dx + W / 2, dy + H / 2
        truth[f"p{k}.png"] = [cx - HALF, cy - HALF, cx + HALF, cy + HALF]
    Image.fromarray(np.zeros((50, 60, 3), dtype=np.uint8)).save(folder / "empty.png")
    return root, folder, records, truth


class FakeDetector:
    """torchvision's detection interface: per image the true car box (0.9), the same
    object as a truck (0.8, overlapping), a weak car (0.3), a person (0.95) and a second
    car (0.6) far away; nothing in an all-black image. Records the batch sizes it got."""

    __name__ = "fake"

    def __init__(self, truth_by_size):
        self.truth_by_size = truth_by_size  # (H, W, first pixel sum) -> true box
        self.batches = []

    def __call__(self, images):
        self.batches.append(len(images))
        outputs = []
        for image in images:
            assert image.dtype == torch.float32 and 0 <= float(image.min()) and float(image.max()) <= 1
            box = self.truth_by_size.get(_signature(image))
            if box is None:
                outputs.append(
                    dict(boxes=torch.zeros(0, 4), scores=torch.zeros(0), labels=torch.zeros(0, dtype=torch.int64))
                )
                continue
            x1, y1, x2, y2 = box
            boxes = torch.tensor([[x1 + 1, y1, x2 + 1, y2], box, [x1, y1, x2, y2 + 2], [0, 0, 9, 9], [1, 1, 20, 30]])
            scores = torch.tensor([0.8, 0.9, 0.3, 0.95, 0.6])
            labels = torch.tensor(
                [_coco_id("truck"), _coco_id("car"), _coco_id("car"), _coco_id("person"), _coco_id("car")]
            )
            outputs.append(dict(boxes=boxes, scores=scores, labels=labels))
        return outputs


def _signature(image: torch.Tensor) -> tuple:
    return (*image.shape[1:], round(float(image.sum()), 2))


def _fake(folder, truth) -> FakeDetector:
    from nemopose.eval.inference import _read_rgb

    by_signature = {}
    for name, box in truth.items():
        rgb = torch.from_numpy(_read_rgb(folder / name)).permute(2, 0, 1).float().div(255)
        by_signature[_signature(rgb)] = box
    return FakeDetector(by_signature)


def test_detections_become_a_boxes_file_that_infer_solves(photos, tmp_path, caplog):
    root, folder, records, truth = photos
    fake = _fake(folder, truth)
    out = tmp_path / "det" / "boxes.jsonl"
    boxes = detect_boxes(folder, out, "car", detector=fake, batch_size=3)
    assert fake.batches == [3, 1]
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(lines) == 4  # one line per image
    by_file = {line["file"]: line for line in lines}
    # relative to the boxes file's folder, so that read_boxes finds the images
    assert all(not Path(name).is_absolute() for name in by_file)
    empty = next(line for name, line in by_file.items() if name.endswith("empty.png"))
    assert empty["boxes"] == [] and empty["scores"] == []
    for k in range(3):
        line = next(v for name, v in by_file.items() if name.endswith(f"p{k}.png"))
        # the person and the weak car are dropped, the truck is the same object as the car: car (0.9), car (0.6)
        assert line["scores"] == pytest.approx([0.9, 0.6]) and line["labels"] == ["car", "car"]
        assert line["boxes"][0] == pytest.approx(truth[f"p{k}.png"])
    assert boxes == read_boxes(out)
    assert boxes[str((folder / "empty.png").resolve())] == []
    # infer on it: one pose per box, none for the empty photo; the true box gives the crop's pose
    model = replace(oracle_model(root), object_size=2 * HALF)
    model = replace(model, extractor=_KnownOrNoise(model.extractor))  # the second "car" is no training crop
    rows = infer(
        model,
        folder,
        tmp_path / "poses",
        boxes=out,
        pose_config=PoseConfig(translation=True, steps=100),
        viewport=records[0].viewport,
        device="cpu",
        overlays=False,
    )
    assert [(Path(r["file"]).name, r["object"]) for r in rows] == [(f"p{k}.png", j) for k in range(3) for j in (0, 1)]
    for k, record in enumerate(records):
        assert _error_deg(rows[2 * k], record) < 8.0
    # the car class widened to trucks: the truck box overlaps the car (IoU > 0.7), the same object seen twice,
    # and is dropped, as is the weak car over it; the far car stays
    wide = tmp_path / "wide.jsonl"
    detect_boxes(folder, wide, "car", coco_classes=["car", "truck"], detector=_fake(folder, truth), min_score=0.1)
    for line in map(json.loads, wide.read_text().splitlines()):
        if line["boxes"]:
            assert line["labels"] == ["car", "car"] and line["scores"] == pytest.approx([0.9, 0.6])
    # at most --max-objects per image, the best
    top = detect_boxes(folder, tmp_path / "top.jsonl", "car", detector=_fake(folder, truth), max_objects=1)
    assert all(b == [tuple(truth[Path(name).name])] for name, b in top.items() if not name.endswith("empty.png"))


class _KnownOrNoise(torch.nn.Module):
    """The oracle's features for the images it knows, unit noise for any other crop."""

    def __init__(self, oracle):
        super().__init__()
        self.oracle = oracle

    def forward(self, images):
        from pose_oracle import _key

        known = [self.oracle.table.get(_key(im)) for im in images]
        shape = next(f for f in known if f is not None).shape
        noise = lambda: torch.nn.functional.normalize(torch.randn(shape), dim=0)  # noqa: E731
        return torch.stack([f if f is not None else noise() for f in known])


def _error_deg(row, record) -> float:
    from nemopose.eval.metrics import pose_errors

    err = pose_errors(
        ([row["azimuth"]], [row["elevation"]], [row["theta"]]), ([record.azimuth], [record.elevation], [record.theta])
    )
    return math.degrees(err.item())


def test_detect_resumes_repairs_a_torn_line_and_refuses_other_settings(photos, tmp_path):
    root, folder, records, truth = photos
    out = tmp_path / "boxes.jsonl"
    fake = _fake(folder, truth)
    detect_boxes([folder / "p0.png", folder / "p1.png"], out, "car", detector=fake)
    assert fake.batches == [2]
    # a run killed mid-write leaves a torn last line: that image is detected again, the line cut
    out.write_text(out.read_text() + '{"file": "p2.pn')
    boxes = detect_boxes(folder, out, "car", detector=fake)
    assert fake.batches == [2, 2]  # p2 and empty only
    assert len(out.read_text().splitlines()) == 4 and len(boxes) == 4
    detect_boxes(folder, out, "car", detector=fake)
    assert fake.batches == [2, 2]  # nothing left
    assert json.loads((tmp_path / "boxes.settings.json").read_text())["min_score"] == 0.5
    with pytest.raises(EvalError, match=r"boxes.settings.json.*'min_score': 0.5 there, 0.7 now"):
        detect_boxes(folder, out, "car", detector=fake, min_score=0.7)
    with pytest.raises(EvalError, match=r"writes JSON lines"):
        detect_boxes(folder, tmp_path / "boxes.csv", "car", detector=fake)
    with pytest.raises(
        EvalError, match=r"detector must be one of fasterrcnn_mobilenet_v3_large_320_fpn, .*; got 'yolo'"
    ):
        detect_boxes(folder, tmp_path / "other.jsonl", "car", detector="yolo")


def test_detect_refuses_a_boxes_file_another_process_writes(photos, tmp_path):
    from lock_holder import hold_in_another_process, stop

    root, folder, records, truth = photos
    out = tmp_path / "boxes.jsonl"
    holder = hold_in_another_process(out, file=True)
    try:
        with pytest.raises(EvalError, match=rf"boxes.jsonl is being written by process {holder.pid} on "):
            detect_boxes(folder, out, "car", detector=_fake(folder, truth))
        assert not out.exists()
    finally:
        stop(holder)
    assert len(detect_boxes(folder, out, "car", detector=_fake(folder, truth))) == 4


def test_categories_map_to_coco_classes():
    assert coco_classes_for("car") == ("car",) and coco_classes_for("sofa") == ("couch",)
    assert coco_classes_for("truck") == ("truck",)  # a COCO class is its own name
    assert coco_classes_for("speaker", ["tv", "laptop"]) == ("tv", "laptop")
    with pytest.raises(EvalError, match=r"category 'speaker' has no COCO class .*--coco-class"):
        coco_classes_for("speaker")
    with pytest.raises(EvalError, match=r"--coco-class: 'lorry' is not a COCO class; the classes are: .*truck"):
        coco_classes_for("car", ["lorry"])
    # every PASCAL3D+ category, and so the synthetic benchmark's, has its COCO class
    pascal = {
        "aeroplane",
        "bicycle",
        "boat",
        "bottle",
        "bus",
        "car",
        "chair",
        "diningtable",
        "motorbike",
        "sofa",
        "train",
        "tvmonitor",
    }
    assert set(COCO_CLASSES) == pascal
    for category in pascal:
        coco_classes_for(category)  # each a real COCO name


def test_the_command_offers_exactly_the_known_detectors():
    # the CLI lists them itself (it does not import torch for --help)
    option = next(p for p in main.commands["detect"].params if p.name == "detector")
    assert sorted(option.type.choices) == sorted(DETECTORS)


def test_torchvisions_detector_runs_through_the_real_loading_path(photos, tmp_path, monkeypatch):
    """The 320 mobilenet detector with random weights served as if from the hub cache:
    the builder, the weight loading and the output format are torchvision's own."""
    import torchvision.models.detection as tvd

    from nemopose.cli import main as cli

    _, folder, _, _ = photos
    builder, weights_enum = DETECTORS["fasterrcnn_mobilenet_v3_large_320_fpn"]
    torch.manual_seed(0)
    random_state = getattr(tvd, builder)(weights=None, weights_backbone=None, num_classes=91).state_dict()
    # random weights find nothing; biased towards "car" (0.72) over "truck" (0.27) they find boxes anywhere
    random_state["roi_heads.box_predictor.cls_score.bias"][_coco_id("car")] = 10.0
    random_state["roi_heads.box_predictor.cls_score.bias"][_coco_id("truck")] = 9.0
    served = []

    def from_cache(url, **kwargs):
        served.append(url)
        return random_state

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", from_cache)
    out = tmp_path / "boxes.jsonl"
    result = CliRunner().invoke(
        cli,
        [
            "detect",
            str(folder),
            "--category",
            "car",
            "--out",
            str(out),
            "--detector",
            "fasterrcnn_mobilenet_v3_large_320_fpn",
            "--max-objects",
            "3",
            "--device",
            "cpu",
            "--no-progress",
        ],
    )
    assert result.exit_code == 0, result.output
    assert served == [getattr(tvd, weights_enum).COCO_V1.url]
    assert f"wrote {out}: " in result.output and "next: nemopose infer --checkpoint RUN" in result.output
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(lines) == 4 and all(set(line) == {"file", "boxes", "scores", "labels"} for line in lines)
    assert sum(len(line["boxes"]) for line in lines) > 0 and all(len(line["boxes"]) <= 3 for line in lines)
    assert all(set(line["labels"]) == {"car"} and min(line["scores"]) >= 0.5 for line in lines if line["boxes"])
    assert all(s1 >= s2 for line in lines for s1, s2 in zip(line["scores"], line["scores"][1:]))  # best first
    read_boxes(out)  # infer --boxes takes it


def test_missing_detector_weights_name_the_cache_file(photos, tmp_path, monkeypatch):
    _, folder, _, _ = photos

    def offline(url, **kwargs):
        raise urllib.error.URLError("no network")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", offline)
    with pytest.raises(
        PretrainedWeightsUnavailable,
        match=r"COCO weights of fasterrcnn_resnet50_fpn_v2 .*checkpoints/"
        r"fasterrcnn_resnet50_fpn_v2_coco-.*\.pth .*infer --boxes",
    ):
        detect_boxes(folder, tmp_path / "b.jsonl", "car", device="cpu")
    result = CliRunner().invoke(
        main, ["detect", str(folder), "--category", "speaker", "--out", str(tmp_path / "c.jsonl")]
    )
    assert result.exit_code == 1 and "Error: category 'speaker' has no COCO class" in result.output
    assert "Traceback" not in result.output


def test_boxes_lines_with_a_boxes_list_are_read(tmp_path):
    path = tmp_path / "b.jsonl"
    path.write_text(
        '{"file": "a.png", "boxes": [[1, 2, 3, 4], [5, 6, 7, 8]], "scores": [0.9, 0.8]}\n'
        '{"file": "b.png", "boxes": []}\n{"file": "c.png", "box": [0, 0, 2, 2]}\n'
    )
    boxes = read_boxes(path)
    assert boxes == {
        str((tmp_path / "a.png").resolve()): [(1, 2, 3, 4), (5, 6, 7, 8)],
        str((tmp_path / "b.png").resolve()): [],
        str((tmp_path / "c.png").resolve()): [(0, 0, 2, 2)],
    }
    for text, needle in (
        ('{"file": "a.png", "boxes": [[1, 2, 3]]}\n', r"line 1: field 'boxes'\[0\]: expected a box"),
        ('{"file": "a.png", "boxes": 5}\n', r"line 1: field 'boxes': expected a list of boxes"),
        ('{"file": "a.png", "box": [1, 2, 3, 4], "boxes": []}\n', r"line 1: expected an object with fields"),
    ):
        path.write_text(text)
        with pytest.raises(EvalError, match=needle):
            read_boxes(path)


def test_infer_detect_finds_the_boxes_then_solves_them(photos, tmp_path, monkeypatch):
    import nemopose.engine.checkpoint as checkpoint_module
    import nemopose.eval.detect as detect_module

    root, folder, records, truth = photos
    model = replace(oracle_model(root), object_size=2 * HALF)
    model = replace(model, extractor=_KnownOrNoise(model.extractor))
    monkeypatch.setattr(checkpoint_module, "load_for_inference", lambda path, device, **trust: model)
    monkeypatch.setattr(detect_module, "build_detector", lambda name, device, progress=False: _fake(folder, truth))
    out = tmp_path / "poses"
    args = [
        "infer",
        "--checkpoint",
        str(folder / "p0.png"),
        str(folder),
        "--out",
        str(out),
        "--detect",
        "--coco-class",
        "car",
        "--steps",
        "0",
        "--no-overlays",
        "--no-progress",
        "--device",
        "cpu",
    ]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    detections = read_boxes(out / "detections.jsonl")
    assert detections[str((folder / "p1.png").resolve())][0] == pytest.approx(tuple(truth["p1.png"]))
    rows = [json.loads(line) for line in (out / "poses.jsonl").read_text().splitlines()]
    assert sorted((Path(r["file"]).name, r["object"]) for r in rows) == [
        (f"p{k}.png", j) for k in range(3) for j in (0, 1)
    ]
    assert "p0.png object 1: azimuth" in result.output
    for bad, needle in ((["--boxes", str(out / "detections.jsonl")], "--detect finds the boxes that --boxes gives"),):
        result = CliRunner().invoke(main, args + bad)
        assert result.exit_code == 2 and needle in result.output
    result = CliRunner().invoke(main, [a for a in args if a != "--detect"])
    assert result.exit_code == 2 and "--coco-class chooses what --detect finds" in result.output
