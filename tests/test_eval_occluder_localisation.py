"""Occluder localisation through ``evaluate``: the rows' counts, metrics.json, table.md and
``nemopose table``, on toy images whose occluders the oracle model's features mark as clutter."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from nemopose.data.format import load_mask, read_records, save_image, save_mask, write_records
from nemopose.engine.toydata import write_toy_dataset
from nemopose.eval import combined_tables, evaluate, read_predictions
from nemopose.eval.occluders import pooled_occluder_metrics
from nemopose.pose import PoseConfig
from pose_oracle import _key, add_test_splits, oracle_model


@pytest.fixture(scope="module")
def occluded(tmp_path_factory):
    """The toy images at L1 with their object's left half occluded by a grey patch (its
    mask stored as the record's occluder mask), and an oracle model whose features are the
    mesh's at the true pose, but the clutter model's in the cells the patch mostly covers."""
    root = write_toy_dataset(
        tmp_path_factory.mktemp("toy"), 4, crop_size=(128, 128), num_subtypes=2, target_vertices=120
    )
    add_test_splits(root, levels=(("test", 0), ("test_L1", 1)))
    model = oracle_model(root)
    clutter = model.mesh_model.clutter_features[0]
    records = []
    for r in read_records(root / "box" / "test_L1" / "records.jsonl"):
        image = np.asarray(
            __import__("PIL.Image", fromlist=["Image"]).open(root / "box" / r.image).convert("RGB")
        ).copy()
        obj = load_mask(root / "box" / r.object_mask)
        occluder = np.zeros_like(obj)
        occluder[:, : int((r.box[0] + r.box[2]) / 2)] = True  # the left half of the crop, over the object and off it
        original = torch.from_numpy(image).permute(2, 0, 1).float() / 255.0
        image[occluder] = 128
        name, mask_name = f"test_L1/images/{r.id}.png", f"test_L1/masks/{r.id}_occluder.png"
        save_image(root / "box" / name, image)
        save_mask(root / "box" / mask_name, occluder)
        features = model.extractor.table[_key(original)].clone()
        share = torch.nn.functional.avg_pool2d(torch.from_numpy(occluder & obj)[None, None].float(), 8)[0, 0]
        features[:, share >= 0.5] = clutter[:, None]  # the occluder's cells look like clutter
        model.extractor.table[_key(torch.from_numpy(image).permute(2, 0, 1).float() / 255.0)] = features
        records.append(
            replace(r, image=name, occluder_mask=mask_name, occlusion=float((occluder & obj).sum() / obj.sum()))
        )
    write_records(root / "box" / "test_L1" / "records.jsonl", records)
    out = tmp_path_factory.mktemp("eval")
    evaluate(
        model,
        root,
        out,
        splits=("test", "test_L1"),
        pose_config=PoseConfig(steps=40),
        batch_size=4,
        num_workers=0,
        device="cpu",
        progress=False,
    )
    return root, out


def test_rows_of_occluded_images_count_the_occluder_map_against_the_masks(occluded):
    root, out = occluded
    rows = read_predictions(out / "predictions" / "box" / "test_L1.given.jsonl")
    clean = read_predictions(out / "predictions" / "box" / "test.given.jsonl")
    assert rows and all("occluder_true_px" in r for r in rows)
    assert not any("occluder_true_px" in r for r in clean)  # an unoccluded image has nothing to measure
    for r, record in zip(rows, read_records(root / "box" / "test_L1" / "records.jsonl")):
        obj = load_mask(root / "box" / record.object_mask)
        occ = load_mask(root / "box" / record.occluder_mask)
        assert r["occluder_true_px"] == int((obj & occ).sum())
        assert 0 <= r["occluder_hit_px"] <= min(r["occluder_pred_px"], r["occluder_true_px"])
        assert r["error_deg"] < 5.0  # the visible half is enough for the pose
    pooled = pooled_occluder_metrics(rows)
    # clutter features fill the cells the occluder mostly covers: the map finds them, at the true pose and the found one
    assert pooled["iou"] > 0.6 and pooled["recall"] > 0.7 and pooled["clutter_wins_gt"] > 0.7
    metrics = json.loads((out / "metrics.json").read_text())["NeMo-MultiCuboid"]
    assert metrics["test_L1"]["mean"]["occluder"] == pytest.approx(pooled)
    assert metrics["test_L1"]["box"]["occluder"] == pytest.approx(pooled)
    assert "occluder" not in metrics["test"]["mean"]


def test_the_tables_show_occluder_localisation(occluded):
    _, out = occluded
    text = (out / "table.md").read_text()
    assert "Occluder localisation" in text and "| IoU L1 |" in text
    line = next(line for line in text.splitlines() if line.startswith("| NeMo-MultiCuboid |") and "IoU" not in line)
    assert line  # Table 1's row
    combined = combined_tables([out])
    assert "Occluder localisation" in combined
    row = [line for line in combined.splitlines() if line.startswith("| NeMo-MultiCuboid |")][-1]
    iou = json.loads((out / "metrics.json").read_text())["NeMo-MultiCuboid"]["test_L1"]["mean"]["occluder"]["iou"]
    assert row.split(" | ")[1] == f"{100 * iou:.1f}"  # the first cell: IoU at L1, in percent
