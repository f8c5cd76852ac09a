"""PreparedDataset: loader round trip, projected vertices and visibility, cache, errors, collate."""

import json
import logging

import numpy as np
import pytest
import torch

import nemopose.data.dataset as dataset_module
from nemopose.data import PreparedDataset, PreparedFormatError, collate
from nemopose.data.format import (
    CategoryInfo,
    Manifest,
    Record,
    read_category_meshes,
    save_image,
    save_mask,
    write_category_meshes,
    write_manifest,
    write_records,
)
from nemopose.geometry import project_points
from nemopose.mesh import cuboid_mesh

H, W = 64, 96
VIEWPORT = 100.0  # 20 pixels per CAD unit at distance 5: the boxes fit the small crop


def record(rid, cad_index=1, azimuth=0.0, elevation=0.0, box=(0.0, 0.0, W, H), **over):
    values = dict(
        id=rid,
        image=f"train/images/{rid}.png",
        azimuth=azimuth,
        elevation=elevation,
        theta=0.0,
        distance=5.0,
        principal=(W / 2, H / 2),
        focal=1.0,
        viewport=VIEWPORT,
        cad_index=cad_index,
        box=box,
        object_mask=f"train/masks/{rid}_object.png",
    )
    values.update(over)
    return Record(**values)


@pytest.fixture
def root(tmp_path):
    """A tiny prepared dataset: category 'box', subtypes a unit cube and a 2x1x1 bar."""
    cad = [
        cuboid_mesh(torch.tensor([-0.5, -0.5, -0.5]), torch.tensor([0.5, 0.5, 0.5]), 300),
        cuboid_mesh(torch.tensor([-1.0, -0.5, -0.5]), torch.tensor([1.0, 0.5, 0.5]), 300),
    ]
    counts = write_category_meshes(tmp_path, "box", cad, target_vertices=200)
    rng = np.random.default_rng(0)
    records = [
        record("r0"),
        record("r1", cad_index=2, azimuth=0.4, elevation=0.3),
        record("r2", box=(0.0, 0.0, W / 2, H)),  # left half only
    ]
    for r in records:
        save_image(tmp_path / "box" / r.image, rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8))
        save_mask(tmp_path / "box" / r.object_mask, rng.random((H, W)) < 0.3)
    write_records(tmp_path / "box" / "train" / "records.jsonl", records)
    write_manifest(
        tmp_path,
        Manifest(
            categories={"box": CategoryInfo(crop_size=(H, W), num_subtypes=2, meshes=counts, splits={"train": 3})}
        ),
    )
    return tmp_path


def test_samples_carry_the_record_fields_and_files(root):
    ds = PreparedDataset(root, "box", "train", mesh_type="cad")
    assert len(ds) == 3
    s = ds[1]
    assert s["id"] == "r1" and s["category"] == "box"
    assert s["image"].shape == (3, H, W) and s["image"].dtype == torch.float32
    assert 0.0 <= float(s["image"].min()) and float(s["image"].max()) <= 1.0
    from PIL import Image

    raw = np.asarray(Image.open(root / "box" / "train" / "images" / "r1.png"))
    np.testing.assert_allclose(s["image"].permute(1, 2, 0).numpy() * 255.0, raw, atol=1e-3)
    mask = np.asarray(Image.open(root / "box" / "train" / "masks" / "r1_object.png")) > 0
    assert s["has_object_mask"] is True and torch.equal(s["object_mask"], torch.from_numpy(mask))
    assert s["occluder_mask"].dtype == torch.bool and not s["occluder_mask"].any()
    assert (s["azimuth"], s["elevation"], s["viewport"], s["cad_index"], s["level"], s["occlusion"]) == (
        0.4,
        0.3,
        VIEWPORT,
        2,
        0,
        0.0,
    )
    assert s["principal"].tolist() == [W / 2, H / 2] and s["box"].tolist() == [0.0, 0.0, W, H]
    assert s["mesh_index"] == 1
    assert len(ds.meshes("cad")) == 2 and len(ds.meshes("single_cuboid")) == 1


def test_vertices_2d_match_the_toolkit_projection(root):
    for mesh_type in ("cad", "multi_cuboid", "single_cuboid"):
        ds = PreparedDataset(root, "box", "train", mesh_type=mesh_type)
        for i in range(len(ds)):
            s = ds[i]
            mesh = ds.meshes()[s["mesh_index"]]
            expected = project_points(
                mesh.vertices.double(),
                s["azimuth"],
                s["elevation"],
                s["theta"],
                s["distance"],
                s["principal"].double(),
                s["focal"],
                s["viewport"],
            )
            np.testing.assert_allclose(s["vertices_2d"].numpy(), expected.numpy(), atol=1e-3)
        assert ds[1]["mesh_index"] == (0 if mesh_type == "single_cuboid" else 1)


def test_visibility_front_view_and_box(root):
    ds = PreparedDataset(root, "box", "train", mesh_type="cad")
    verts = ds.meshes()[0].vertices
    x, y, z = verts.unbind(-1)
    interior = (x.abs() < 0.45) & (z.abs() < 0.45)
    front = interior & (y < -0.49)  # faces the camera at azimuth 0, elevation 0
    back = interior & (y > 0.49)
    s = ds[0]
    assert s["visible"][front].all() and not s["visible"][back].any()
    # The same view with the object box on the left half: only the left half stays visible.
    s2 = ds[2]
    left = s2["vertices_2d"][:, 0] <= W / 2
    assert torch.equal(s2["visible"], s["visible"] & left)
    assert s2["visible"].any() and not s2["visible"][front & ~left].any()


def test_projection_is_cached_and_invalidated_when_records_change(root, monkeypatch):
    first = PreparedDataset(root, "box", "train", mesh_type="multi_cuboid")
    cache = root / "box" / "train" / "vertices_multi_cuboid.npz"
    assert cache.is_file()

    def fail(*args, **kwargs):
        raise AssertionError("recomputed although the cache is valid")

    monkeypatch.setattr(dataset_module, "project_records", fail)
    second = PreparedDataset(root, "box", "train", mesh_type="multi_cuboid")
    for i in range(3):
        assert torch.equal(first[i]["vertices_2d"], second[i]["vertices_2d"])
        assert torch.equal(first[i]["visible"], second[i]["visible"])
    # Changing a record invalidates the cache.
    path = root / "box" / "train" / "records.jsonl"
    lines = path.read_text().splitlines()
    obj = json.loads(lines[0])
    obj["azimuth"] = 1.0
    lines[0] = json.dumps(obj)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(AssertionError, match="recomputed"):
        PreparedDataset(root, "box", "train", mesh_type="multi_cuboid")


def test_a_cache_whose_arrays_do_not_fit_is_recomputed(root, caplog, tmp_path):
    import shutil

    import numpy as np

    copy = shutil.copytree(root, tmp_path / "copy")
    first = PreparedDataset(copy, "box", "train", mesh_type="multi_cuboid")
    cache = copy / "box" / "train" / "vertices_multi_cuboid.npz"
    with np.load(cache) as data:
        arrays = dict(data)
    arrays["vertices_2d"] = arrays["vertices_2d"][:, :2]  # the right signature, cut arrays
    np.savez_compressed(cache, **arrays)
    caplog.set_level("WARNING", logger="nemopose")
    again = PreparedDataset(copy, "box", "train", mesh_type="multi_cuboid")
    assert "ignoring unreadable vertex cache" in caplog.text and "do not fit the records and meshes" in caplog.text
    assert torch.equal(again[0]["vertices_2d"], first[0]["vertices_2d"])


def test_mesh_type_none_skips_vertices(root):
    s = PreparedDataset(root, "box", "train", mesh_type=None)[0]
    assert "vertices_2d" not in s and "visible" not in s and "mesh_index" not in s


def test_collate_pads_vertices_and_works_with_a_dataloader(root):
    ds = PreparedDataset(root, "box", "train", mesh_type="cad")
    counts = [ds[i]["vertices_2d"].shape[0] for i in range(3)]
    assert counts[0] != counts[1]
    loader = torch.utils.data.DataLoader(ds, batch_size=3, collate_fn=collate)
    batch = next(iter(loader))
    vmax = max(counts)
    assert batch["image"].shape == (3, 3, H, W)
    assert batch["vertices_2d"].shape == (3, vmax, 2) and batch["visible"].shape == (3, vmax)
    assert batch["num_vertices"].tolist() == counts
    for k in range(3):
        assert not batch["visible"][k, counts[k] :].any()
        assert torch.equal(batch["vertices_2d"][k, : counts[k]], ds[k]["vertices_2d"])
    assert batch["id"] == ["r0", "r1", "r2"] and batch["cad_index"].tolist() == [1, 2, 1]
    assert batch["azimuth"].dtype == torch.float32 and batch["has_object_mask"].dtype == torch.bool


def test_errors_name_the_file_and_field(root, caplog):
    with pytest.raises(PreparedFormatError, match="no split 'test'"):
        PreparedDataset(root, "box", "test")
    with pytest.raises(PreparedFormatError, match="no category 'car'"):
        PreparedDataset(root, "car", "train")
    ds = PreparedDataset(root, "box", "train", mesh_type=None)
    (root / "box" / "train" / "images" / "r1.png").unlink()
    with pytest.raises(PreparedFormatError, match=r"records.jsonl.*field 'image'.*does not exist"):
        ds[1]
    save_image(root / "box" / "train" / "images" / "r1.png", np.zeros((H + 1, W, 3), dtype=np.uint8))
    with pytest.raises(PreparedFormatError, match=f"is {H + 1}x{W}, expected {H}x{W}"):
        ds[1]
    # a split whose files are missing is refused when it is opened, naming the first
    (root / "box" / "train" / "images" / "r1.png").unlink()
    (root / "box" / "train" / "images" / "r2.png").unlink()
    with pytest.raises(
        PreparedFormatError, match=r"records.jsonl, line 2, field 'image'.*r1.png does not exist \(and 1 more"
    ):
        PreparedDataset(root, "box", "train", mesh_type=None)
    write_records(root / "box" / "train" / "records.jsonl", [record("r0", cad_index=3)])
    with pytest.raises(PreparedFormatError, match="cad_index 3 > num_subtypes 2"):
        PreparedDataset(root, "box", "train", mesh_type=None)
    # records the manifest does not count: the records file is what is used, with a warning
    write_records(root / "box" / "train" / "records.jsonl", [record("r0")])
    listed = json.loads((root / "manifest.json").read_text())["categories"]["box"]["splits"]["train"]
    with caplog.at_level(logging.WARNING, logger="nemopose.data.dataset"):
        assert len(PreparedDataset(root, "box", "train", mesh_type=None)) == 1
    assert "holds 1 records but" in caplog.text and f"lists {listed} for split 'train'" in caplog.text
    (root / "box" / "meshes" / "cad" / "02.off").unlink()
    with pytest.raises(PreparedFormatError, match="02.off.*does not exist"):
        read_category_meshes(root, "box", "cad", 2)
    obj = json.loads((root / "manifest.json").read_text())
    obj["version"] = 99
    (root / "manifest.json").write_text(json.dumps(obj))
    with pytest.raises(PreparedFormatError, match="manifest.json, field 'version': unsupported format version 99"):
        PreparedDataset(root, "box", "train")


def test_a_bad_file_read_in_a_loader_worker_gives_the_same_one_line_error(root):
    ds = PreparedDataset(root, "box", "train", mesh_type=None)
    (root / "box" / "train" / "images" / "r1.png").write_text("not an image")
    with pytest.raises(PreparedFormatError) as direct:
        ds[1]
    loader = torch.utils.data.DataLoader(ds, batch_size=3, num_workers=1, collate_fn=collate)
    with pytest.raises(PreparedFormatError) as in_worker:
        next(iter(loader))
    # torch re-raises a worker's error as type(err)(traceback text): only its message is kept
    assert str(in_worker.value) == str(direct.value) and "r1.png" in str(direct.value)
    assert "Traceback" not in str(in_worker.value)


def test_file_errors_survive_pickling():
    import pickle

    from nemopose.data.prepare.annotation import AnnotationError
    from nemopose.data.prepare.common import PrepareError

    for err in (
        PreparedFormatError("a/records.jsonl", "bad", "box", line=3),
        AnnotationError("x.mat", "no field", "objects(1).bbox"),
        PrepareError("root/Images", "missing", reason="missing_image"),
    ):
        back = pickle.loads(pickle.dumps(err))
        assert type(back) is type(err) and str(back) == str(err)


def test_boxes_outside_the_crop_are_warned_of(root, tmp_path, caplog):
    import shutil
    from dataclasses import replace

    from nemopose.data.format import read_records, write_records

    copy = shutil.copytree(root, tmp_path / "copy")
    path = copy / "box" / "train" / "records.jsonl"
    records = read_records(path)
    shifted = replace(records[1], box=tuple(v + 1000 for v in records[1].box))  # written in the photo's pixels, say
    far = replace(records[2], principal=(records[2].principal[0], 5000.0))
    write_records(path, [records[0], shifted, far, *records[3:]])
    caplog.set_level("WARNING", logger="nemopose")
    PreparedDataset(copy, "box", "train", mesh_type=None)
    assert f"1 of {len(records)} records have an object box outside the" in caplog.text and "line 2" in caplog.text
    assert f"1 of {len(records)} records have a principal point more than a crop size outside" in caplog.text
    assert "line 3, principal" in caplog.text
    caplog.clear()
    PreparedDataset(root, "box", "train", mesh_type=None)
    assert "outside the" not in caplog.text


def test_meshes_in_other_units_than_the_distance_are_warned_of(root, tmp_path, caplog):
    """A mesh projected with most records' cameras far larger (or smaller) than their
    boxes: CAD in millimetres, or a wrong focal; a few cut-off objects are not reported."""
    import shutil
    from dataclasses import replace

    from nemopose.data.format import read_records, write_records

    caplog.set_level("WARNING", logger="nemopose")
    PreparedDataset(root, "box", "train", mesh_type="multi_cuboid", cache=False)
    assert "unlike the object box" not in caplog.text  # the real thing projects onto its boxes
    path_of = lambda copy: copy / "box" / "train" / "records.jsonl"  # noqa: E731
    records = read_records(path_of(root))
    for name, change in (
        ("mm", lambda r: replace(r, distance=r.distance / 1000)),  # the mesh 1000 times too large
        ("focal", lambda r: replace(r, focal=1e-300)),
    ):
        copy = shutil.copytree(root, tmp_path / name)
        write_records(path_of(copy), [change(r) for r in records])
        caplog.clear()
        PreparedDataset(copy, "box", "train", mesh_type="multi_cuboid", cache=False)
        assert (
            f"for {len(records)} of {len(records)} records the multi_cuboid mesh, projected with the record's "
            f"camera, is "
            "unlike the object box (median size ratio" in caplog.text
        ), caplog.text
        assert "is the mesh in other units than the distance" in caplog.text
    # a minority (objects cut off by the image edge) is normal
    copy = shutil.copytree(root, tmp_path / "few")
    write_records(path_of(copy), [replace(records[0], distance=records[0].distance / 1000), *records[1:]])
    caplog.clear()
    PreparedDataset(copy, "box", "train", mesh_type="multi_cuboid", cache=False)
    assert "unlike the object box" not in caplog.text
