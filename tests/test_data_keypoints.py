"""Keypoints in the prepared format: a record's 2D keypoints, a category's 3D keypoints
(``keypoints.json``), the loader's ``keypoints_*`` tensors, and clear errors."""

import json

import numpy as np
import pytest
import torch

from nemopose.data import PreparedDataset, collate
from nemopose.data.format import (
    CategoryInfo,
    Keypoint,
    Manifest,
    PreparedFormatError,
    read_records,
    save_image,
    write_manifest,
    write_records,
)
from nemopose.data.keypoints import (
    CategoryKeypoints,
    keypoints_path,
    read_category_keypoints,
    record_keypoint_arrays,
    write_category_keypoints,
)
from test_data_format import make_record

KEYPOINTS = (Keypoint("nose", 12.5, 40.0, True), Keypoint("tail", -3.0, 41.0, False))


def test_record_keypoints_round_trip_and_are_left_out_when_absent(tmp_path):
    path = tmp_path / "records.jsonl"
    records = [make_record(keypoints=KEYPOINTS), make_record(id="b"), make_record(id="c", keypoints=())]
    write_records(path, records)
    assert read_records(path) == records
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    assert lines[0]["keypoints"][0] == {"name": "nose", "x": 12.5, "y": 40.0, "visible": True}
    assert "keypoints" not in lines[1]  # a record without keypoints is written as before
    assert lines[2]["keypoints"] == []


@pytest.mark.parametrize(
    "value, field, message",
    [
        ({"name": "nose"}, "keypoints", "a list"),
        ([{"name": "nose", "x": 1.0, "y": 2.0}], "keypoints[0]", "keys name, x, y, visible"),
        ([{"name": "", "x": 1.0, "y": 2.0, "visible": True}], "keypoints[0].name", "non-empty"),
        ([{"name": "nose", "x": "1", "y": 2.0, "visible": True}], "keypoints[0].x", "finite number"),
        ([{"name": "nose", "x": 1.0, "y": float("nan"), "visible": True}], "keypoints[0].y", "finite number"),
        ([{"name": "nose", "x": 10**400, "y": 2.0, "visible": True}], "keypoints[0].x", "finite number"),
        ([{"name": "nose", "x": 1.0, "y": 2.0, "visible": 1}], "keypoints[0].visible", "true or false"),
        (
            [{"name": "nose", "x": 1.0, "y": 2.0, "visible": True}, {"name": "nose", "x": 1, "y": 2, "visible": False}],
            "keypoints[1].name",
            "listed twice",
        ),
    ],
)
def test_malformed_record_keypoints_name_file_line_and_field(tmp_path, value, field, message):
    path = tmp_path / "records.jsonl"
    good = make_record().to_json()
    path.write_text(json.dumps(good) + "\n" + json.dumps(dict(good, id="b", keypoints=value)) + "\n")
    with pytest.raises(PreparedFormatError, match=message) as info:
        read_records(path)
    assert info.value.line == 2 and info.value.field == field and str(path) in str(info.value)


def category_keypoints() -> CategoryKeypoints:
    return CategoryKeypoints(
        names=("nose", "tail", "left_wing"),
        points={1: {"nose": (0.0, -1.0, 0.1), "tail": (0.0, 1.0, 0.3)}, 2: {"nose": (0.0, -2.0, 0.0)}},
    )


def test_category_keypoints_round_trip_and_arrays(tmp_path):
    assert read_category_keypoints(tmp_path, "plane") is None  # older folders have none
    kp = category_keypoints()
    write_category_keypoints(tmp_path, "plane", kp)
    back = read_category_keypoints(tmp_path, "plane", num_subtypes=2)
    assert back == kp
    array = back.array(1)
    assert array.shape == (3, 3) and np.allclose(array[:2], [[0, -1, 0.1], [0, 1, 0.3]])
    assert np.isnan(array[2]).all()  # subtype 1 has no left_wing
    assert np.isnan(back.array(3)).all()  # a subtype it does not list has none
    record = make_record(keypoints=(Keypoint("tail", 5.0, 6.0, True), Keypoint("nose", 1.0, 2.0, False)))
    xy, visible = record_keypoint_arrays(record, kp.names)
    assert np.allclose(xy[:2], [[1, 2], [5, 6]]) and np.isnan(xy[2]).all()
    assert visible.tolist() == [False, True, False]


@pytest.mark.parametrize(
    "edit, field, message",
    [
        (lambda o: o.update(names=["a", "a"]), "names", "listed twice"),
        (lambda o: o.update(names="nose"), "names", "list of non-empty strings"),
        (lambda o: o["subtypes"].update({"0": {}}), "subtypes.0", "1-based cad_index"),
        (lambda o: o["subtypes"].update({"3": {}}), "subtypes.3", "num_subtypes 2"),
        (lambda o: o["subtypes"].update({"01": {}}), "subtypes.01", "1-based cad_index"),
        (lambda o: o["subtypes"].update({"\u00b2": {}}), "subtypes.\u00b2", "1-based cad_index"),
        (lambda o: o["subtypes"]["1"].update(wheel=[0, 0, 0]), "subtypes.1.wheel", "not one of the names"),
        (lambda o: o["subtypes"]["1"].update(nose=[0, 0]), "subtypes.1.nose", r"\[x, y, z\]"),
        (lambda o: o["subtypes"]["1"].update(nose=[0, 0, True]), "subtypes.1.nose", "finite numbers"),
        (lambda o: o["subtypes"]["1"].update(nose=[0, 0, 10**400]), "subtypes.1.nose", "finite numbers"),
    ],
)
def test_malformed_category_keypoints_name_file_and_field(tmp_path, edit, field, message):
    obj = category_keypoints().to_json()
    edit(obj)
    path = keypoints_path(tmp_path, "plane")
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(obj))
    with pytest.raises(PreparedFormatError, match=message) as info:
        read_category_keypoints(tmp_path, "plane", num_subtypes=2)
    assert info.value.field == field and str(path) in str(info.value)
    path.write_text("{not json")
    with pytest.raises(PreparedFormatError, match="not valid JSON"):
        read_category_keypoints(tmp_path, "plane")


def tiny_dataset(root, keypoints=True, record_keypoints=KEYPOINTS):
    """A one-split, two-record prepared folder (images only; no meshes are needed with mesh_type=None)."""
    image = np.zeros((32, 64, 3), dtype=np.uint8)
    records = []
    for rid, cad in (("a", 1), ("b", 2)):
        save_image(root / "plane" / "train" / "images" / f"{rid}.jpg", image)
        records.append(
            make_record(
                id=rid, image=f"train/images/{rid}.jpg", object_mask=None, cad_index=cad, keypoints=record_keypoints
            )
        )
    write_records(root / "plane" / "train" / "records.jsonl", records)
    info = CategoryInfo(crop_size=(32, 64), num_subtypes=2, meshes={}, splits={"train": 2})
    write_manifest(root, Manifest(categories={"plane": info}))
    if keypoints:
        write_category_keypoints(root, "plane", category_keypoints())


def test_the_loader_gives_keypoint_tensors_in_the_categorys_order(tmp_path):
    tiny_dataset(tmp_path)
    plain = PreparedDataset(tmp_path, "plane", "train", mesh_type=None)
    assert not any(k.startswith("keypoints") for k in plain[0])  # only when asked for
    ds = PreparedDataset(tmp_path, "plane", "train", mesh_type=None, keypoints=True)
    a, b = ds[0], ds[1]
    assert torch.allclose(a["keypoints_2d"], torch.tensor([[12.5, 40.0], [-3.0, 41.0], [0.0, 0.0]]))
    assert a["keypoints_visible"].tolist() == [True, False, False]
    assert a["keypoints_has_3d"].tolist() == [True, True, False]
    assert b["keypoints_has_3d"].tolist() == [True, False, False]  # subtype 2 has only its nose
    assert torch.allclose(b["keypoints_3d"][0], torch.tensor([0.0, -2.0, 0.0]))
    batch = collate([a, b])
    assert batch["keypoints_2d"].shape == (2, 3, 2) and batch["keypoints_visible"].dtype == torch.bool


def test_the_loader_refuses_data_without_keypoints_or_with_unknown_names(tmp_path):
    tiny_dataset(tmp_path / "none", keypoints=False)
    PreparedDataset(tmp_path / "none", "plane", "train", mesh_type=None)  # older folders load as before
    with pytest.raises(PreparedFormatError, match="no 3D keypoints") as info:
        PreparedDataset(tmp_path / "none", "plane", "train", mesh_type=None, keypoints=True)
    assert "keypoints.json" in str(info.value)
    tiny_dataset(tmp_path / "bare", record_keypoints=None)
    with pytest.raises(PreparedFormatError, match="no record has 2D keypoints"):
        PreparedDataset(tmp_path / "bare", "plane", "train", mesh_type=None, keypoints=True)
    tiny_dataset(tmp_path / "odd", record_keypoints=(Keypoint("wheel", 1.0, 2.0, True),))
    with pytest.raises(PreparedFormatError, match="'wheel' is not one of the category's") as info:
        PreparedDataset(tmp_path / "odd", "plane", "train", mesh_type=None, keypoints=True)
    assert info.value.line == 1 and info.value.field == "keypoints[0].name"
