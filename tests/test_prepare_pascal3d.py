"""``nemopose prepare pascal3d`` end to end on a tiny PASCAL3D+ / OccludedPASCAL3D+ tree.

The fixture draws the CAD mesh at known poses into 160x120 images, writes the
annotations with those poses (degrees, px/py, distance, viewport 3000, focal 1) in the
real ``record`` nesting, plus one item per annotation quirk; the tests run the command
and check the crops, the poses, the counts and the skip reasons.
"""

from __future__ import annotations

import json
import math
import os
import shutil

import numpy as np
import pytest
import scipy.io
import torch
from click.testing import CliRunner
from PIL import Image

from nemopose.cli import main
from nemopose.data import PreparedDataset, read_manifest, read_records
from nemopose.data.format import load_image, load_mask, records_path
from nemopose.geometry import PascalCamera
from nemopose.mesh import multi_cuboid, read_off, single_cuboid
from prepare_fixtures import (
    EMPTY,
    OBJECT_RGB,
    OCCLUDER_RGB,
    anchors_at,
    asymmetric_mesh,
    blue_pixels,
    camera,
    iou,
    mask_box,
    mesh_keypoints,
    paint,
    pascal_object,
    red_pixels,
    silhouette,
    write_cad,
    write_jpeg,
    write_occlusion_npz,
    write_record,
    write_truncated_jpeg,
)

IMAGE = (120, 160)  # (H, W) of the originals
CROP = (96, 128)
CAD_VERTICES = 300

CAR_MESHES = [asymmetric_mesh(), asymmetric_mesh(scale=(0.05, 0.035, 0.03), nose=0.015)]
BUS_MESHES = [asymmetric_mesh(scale=(0.07, 0.03, 0.03), nose=0.01, subdivisions=2)]
# the CAD models' 3D keypoints, as write_cad puts them into CAD/car.mat (subtype 2 has no "top")
CAR_KEYPOINTS = [mesh_keypoints(CAR_MESHES[0]), {k: v for k, v in mesh_keypoints(CAR_MESHES[1]).items() if k != "top"}]

TRAIN = {
    "n0_good1": dict(azimuth=30, elevation=15, theta=5, distance=5.0, px=80, py=60, cad=1),
    # annotated past a full turn: the records hold azimuth 200 and theta -10, the same rotation
    "n0_good2": dict(azimuth=560, elevation=10, theta=350, distance=4.5, px=50, py=55, cad=2),
    "n0_good3": dict(azimuth=100, elevation=20, theta=EMPTY, distance=5.5, px=95, py=65, cad=1),
    "n0_coarse": dict(
        azimuth=0, elevation=0, theta=0, distance=0.0, px=0, py=0, cad=1, azimuth_coarse=45, elevation_coarse=10
    ),
    "n0_noaz": dict(azimuth=EMPTY, elevation=10, theta=0, distance=5.0, px=80, py=60, cad=1),
    "n0_nocad": dict(azimuth=40, elevation=10, theta=0, distance=5.0, px=80, py=60, cad=EMPTY),
    "n0_noimg": dict(azimuth=50, elevation=10, theta=0, distance=5.0, px=80, py=60, cad=1),
    "n0_badjpg": dict(azimuth=60, elevation=10, theta=0, distance=5.0, px=80, py=60, cad=1),
    "n0_other": dict(azimuth=70, elevation=10, theta=0, distance=5.0, px=80, py=60, cad=1, cls="bus"),
    "n0_noann": None,
    "n0_noobj": None,
}
TEST = {
    "v_a": dict(azimuth=60, elevation=10, theta=0, distance=5.0, px=80, py=60, cad=1),
    "v_b": dict(azimuth=330, elevation=5, theta=15, distance=5.2, px=75, py=58, cad=2),
    "v_c": dict(azimuth=170, elevation=12, theta=-5, distance=4.8, px=85, py=62, cad=1),
    "v_trunc": dict(azimuth=10, elevation=10, theta=0, distance=5.0, px=80, py=60, cad=1),
}
BUS = {"train": {"b_t": dict(azimuth=90, elevation=10, theta=0, distance=5.0, px=80, py=60, cad=1)},
       "val": {"b_v": dict(azimuth=270, elevation=10, theta=0, distance=5.0, px=80, py=60, cad=1)}}  # fmt: skip
# (rows, cols) of the rectangular occluder pasted per level and id.
OCCLUDERS = {
    1: {"v_a": (slice(40, 80), slice(60, 80)), "v_b": (slice(30, 70), slice(70, 90))},
    2: {"v_a": (slice(30, 90), slice(55, 95))},
}


def drawn_pose(spec: dict) -> dict:
    """The pose the fixture draws with (degrees): empty theta draws with 0."""
    pose = {k: spec[k] for k in ("azimuth", "elevation", "distance", "px", "py")}
    pose["theta"] = 0.0 if spec["theta"] is EMPTY else spec["theta"]
    return pose


def _viewpoint(spec: dict) -> dict:
    vp = {k: spec[k] for k in ("azimuth", "elevation", "theta", "distance", "px", "py")}
    vp.update(
        focal=1.0,
        viewport=3000.0,
        azimuth_coarse=spec.get("azimuth_coarse", 0.0),
        elevation_coarse=spec.get("elevation_coarse", 0.0),
    )
    return vp


def _write_item(root, cls, rid, spec, meshes, image=True):
    """Annotation + image of one listed item; returns the object's full-resolution mask."""
    mask = None
    if spec is not None and spec["distance"] > 0 and spec["azimuth"] is not EMPTY:
        mesh = meshes[0 if spec["cad"] is EMPTY else spec["cad"] - 1]
        mask = silhouette(mesh, camera(drawn_pose(spec)), IMAGE)
        bbox = mask_box(mask)
    else:
        bbox = (60.0, 40.0, 110.0, 80.0)
        mask = np.zeros(IMAGE, dtype=bool)
        mask[40:80, 60:110] = True
    if spec is not None:
        anchors = None
        if cls == "car" and spec["distance"] > 0 and spec["azimuth"] is not EMPTY and spec["cad"] is not EMPTY:
            anchors = anchors_at(mesh, camera(drawn_pose(spec)), IMAGE, CAR_KEYPOINTS[spec["cad"] - 1])
        obj = pascal_object(spec.get("cls", cls), bbox, spec["cad"], _viewpoint(spec), anchors=anchors)
        # A second object that must be ignored (only object 0 is used).
        extra = pascal_object(cls, (0.0, 0.0, 5.0, 5.0), EMPTY, {"azimuth": EMPTY})
        write_record(root / "Annotations" / f"{cls}_imagenet" / f"{rid}.mat", f"{rid}.JPEG", IMAGE, [obj, extra])
    if image:
        write_jpeg(root / "Images" / f"{cls}_imagenet" / f"{rid}.JPEG", paint([(mask, OBJECT_RGB)], IMAGE))
    return mask


def build_tree(base):
    """PASCAL3D+_release1.1 and OccludedPASCAL3D under ``base``; returns facts for the checks."""
    root = base / "PASCAL3D+_release1.1"
    occ = base / "OccludedPASCAL3D"
    masks = {}
    for rid, spec in TRAIN.items():
        if rid == "n0_noann":
            _write_item(root, "car", rid, None, CAR_MESHES)
        elif rid == "n0_noobj":
            write_record(root / "Annotations" / "car_imagenet" / f"{rid}.mat", f"{rid}.JPEG", IMAGE, None)
            _write_item(root, "car", rid, None, CAR_MESHES)
        else:
            masks[rid] = _write_item(root, "car", rid, spec, CAR_MESHES, image=rid != "n0_noimg")
    write_truncated_jpeg(root / "Images" / "car_imagenet" / "n0_badjpg.JPEG")
    for rid, spec in TEST.items():
        masks[rid] = _write_item(root, "car", rid, spec, CAR_MESHES)
    write_truncated_jpeg(root / "Images" / "car_imagenet" / "v_trunc.JPEG")
    for split, items in BUS.items():
        for rid, spec in items.items():
            masks[rid] = _write_item(root, "bus", rid, spec, BUS_MESHES)
    sets = root / "Image_sets"
    sets.mkdir(parents=True)
    (sets / "car_imagenet_train.txt").write_text("\n".join(list(TRAIN) + ["n0_good1", ""]) + "\n")
    (sets / "car_imagenet_val.txt").write_text("\n".join(TEST) + "\n")
    (sets / "bus_imagenet_train.txt").write_text("b_t\n")
    (sets / "bus_imagenet_val.txt").write_text("b_v\n")
    write_cad(root / "CAD" / "car", root / "CAD" / "car.mat", "car", CAR_MESHES)
    write_cad(None, root / "CAD" / "bus.mat", "bus", BUS_MESHES)  # only the .mat: read_pascal_cad_mat

    occluders = {}
    (occ / "lists").mkdir(parents=True)
    for level, items in OCCLUDERS.items():
        folder = f"carFGL{level}_BGL{level}"
        names = list(items) + ["v_c"] + (["v_b"] if level == 2 else [])
        (occ / "lists" / f"{folder}.txt").write_text("".join(f"{rid}.JPEG\n" for rid in names))
        for rid, (rows, cols) in items.items():
            occluder = np.zeros(IMAGE, dtype=bool)
            occluder[rows, cols] = True
            occluders[(level, rid)] = occluder
            write_jpeg(
                occ / "images" / folder / f"{rid}.JPEG",
                paint([(masks[rid], OBJECT_RGB), (occluder, OCCLUDER_RGB)], IMAGE),
            )
            write_occlusion_npz(
                occ / "annotations" / folder / f"{rid}.npz",
                occluder,
                masks[rid] if rid != "v_b" else None,
                source=f"car_imagenet/{rid}.JPEG",
            )
    # v_c: level 1 without its .npz; level 2 an occluded image of another size.
    write_jpeg(occ / "images" / "carFGL1_BGL1" / "v_c.JPEG", paint([(masks["v_c"], OBJECT_RGB)], IMAGE))
    small = np.zeros((100, 150), dtype=bool)
    small[10:20, 10:20] = True
    write_jpeg(occ / "images" / "carFGL2_BGL2" / "v_c.JPEG", paint([(small, OCCLUDER_RGB)], (100, 150)))
    write_occlusion_npz(occ / "annotations" / "carFGL2_BGL2" / "v_c.npz", small)
    # v_b at level 2: a corrupt .npz.
    write_jpeg(occ / "images" / "carFGL2_BGL2" / "v_b.JPEG", paint([(masks["v_b"], OBJECT_RGB)], IMAGE))
    (occ / "annotations" / "carFGL2_BGL2" / "v_b.npz").write_bytes(b"PK\x03\x04 not a zip archive")
    # No level-3 list for car, no lists at all for bus.
    return root, occ, masks, occluders


def run_cli(args):
    result = CliRunner().invoke(main, ["prepare", "pascal3d", *args, "--no-progress"], catch_exceptions=False)
    return result


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    base = tmp_path_factory.mktemp("pascal")
    root, occ, masks, occluders = build_tree(base)
    out = base / "prepared"
    args = ["--root", str(root), "--out", str(out), "--occluded-root", str(occ), "--categories", "car,bus"]
    args += [
        "--crop-size",
        f"{CROP[0]}x{CROP[1]}",
        "--cad-vertices",
        str(CAD_VERTICES),
        "--workers",
        "1",
        "--skip-coarse",
    ]
    result = run_cli(args)
    assert result.exit_code == 0, result.output
    return {
        "root": root,
        "occ": occ,
        "out": out,
        "masks": masks,
        "occluders": occluders,
        "args": args,
        "output": result.output,
    }


def record_camera(r) -> PascalCamera:
    return PascalCamera(
        azimuth=torch.tensor([r.azimuth], dtype=torch.float64),
        elevation=torch.tensor([r.elevation], dtype=torch.float64),
        theta=torch.tensor([r.theta], dtype=torch.float64),
        distance=torch.tensor([r.distance], dtype=torch.float64),
        principal=torch.tensor([r.principal], dtype=torch.float64),
        focal=torch.tensor([r.focal], dtype=torch.float64),
        viewport=torch.tensor([r.viewport], dtype=torch.float64),
    )


def records(prepared, category, split):
    return {r.id: r for r in read_records(records_path(prepared["out"], category, split))}


# -- the fixture itself ------------------------------------------------------------------------


def test_fixture_annotation_has_the_documented_nesting(prepared):
    mat = scipy.io.loadmat(prepared["root"] / "Annotations" / "car_imagenet" / "n0_good1.mat")
    rec = mat["record"][0, 0]
    objs = rec["objects"]
    assert mat["record"].shape == (1, 1) and objs.shape == (1, 2)
    assert rec["filename"][0] == "n0_good1.JPEG"
    assert list(rec["imgsize"][0]) == [160, 120, 3]
    assert objs["class"][0, 0][0] == "car"
    assert objs["bbox"][0, 0][0].shape == (4,)
    assert objs["cad_index"][0, 0][0, 0] == 1
    vp = objs["viewpoint"][0, 0][0, 0]
    assert vp["azimuth"][0, 0] == 30 and vp["distance"][0, 0] == 5.0 and vp["viewport"][0, 0] == 3000
    good3 = scipy.io.loadmat(prepared["root"] / "Annotations" / "car_imagenet" / "n0_good3.mat")["record"][0, 0]
    assert good3["objects"]["viewpoint"][0, 0][0, 0]["theta"].shape == (0, 0)  # an empty field
    assert good3["objects"]["cad_index"][0, 1].shape == (0, 0)


# -- counts and reasons ------------------------------------------------------------------------


EXPECTED_CAR = {
    "train": {
        "kept": 3,
        "skipped": {
            "bad_image": 1,
            "coarse_only": 1,
            "missing_annotation": 1,
            "missing_cad_index": 1,
            "missing_field": 1,
            "missing_image": 1,
            "no_objects": 1,
            "other_class": 1,
        },
        "fallbacks": {"theta": 1},
        "ignored": {"repeated_list_line": 1},
    },
    "test": {"kept": 3, "skipped": {"bad_image": 1}, "fallbacks": {}, "ignored": {}},
    "test_L1": {
        "kept": 2,
        "skipped": {"missing_occlusion_annotation": 1},
        "fallbacks": {"object_mask": 1},
        "ignored": {},
    },
    "test_L2": {
        "kept": 1,
        "skipped": {"bad_occlusion_annotation": 1, "size_mismatch": 1},
        "fallbacks": {},
        "ignored": {},
    },
    "test_L3": {"kept": 0, "skipped": {"missing_list": 1}, "fallbacks": {}, "ignored": {}},
    "train_seen": {"kept": 2, "skipped": {}, "fallbacks": {}, "ignored": {}},
    "test_seen": {"kept": 2, "skipped": {}, "fallbacks": {}, "ignored": {}},
    "test_unseen": {"kept": 1, "skipped": {}, "fallbacks": {}, "ignored": {}},
}


def test_counts_and_skip_reasons(prepared):
    manifest = read_manifest(prepared["out"])
    summary = manifest.created["summary"]
    assert summary["car"] == EXPECTED_CAR
    assert summary["bus"]["train"]["kept"] == 1 and summary["bus"]["test"]["kept"] == 1
    assert all(summary["bus"][f"test_L{k}"]["skipped"] == {"missing_list": 1} for k in (1, 2, 3))
    info = manifest.categories["car"]
    assert info.crop_size == CROP and info.num_subtypes == 2
    assert info.splits == {s: v["kept"] for s, v in EXPECTED_CAR.items()}
    assert set(records(prepared, "car", "train")) == {"n0_good1", "n0_good2", "n0_good3"}
    # The printed summary names every reason.
    out = prepared["output"]
    assert "car/train: 3 kept; skipped 8 (bad_image 1, coarse_only 1" in out
    assert "car/test_L2: 1 kept; skipped 2 (bad_occlusion_annotation 1, size_mismatch 1)" in out
    # splits left empty (missing occlusion lists) are pointed out at the end
    empty = [f"{c}/{s}" for c in ("bus", "car") for s, v in summary[c].items() if not v["kept"]]
    assert "bus/test_L1" in empty and "car/test_L3" in empty
    assert f"warning: {len(empty)} splits hold no images: {', '.join(sorted(empty))}" in out


def test_each_skipped_item_is_listed_with_file_and_field(prepared):
    lines = [json.loads(t) for t in (prepared["out"] / "prepare_problems.jsonl").read_text().splitlines()]
    by_id = {(p["split"], p.get("id")): p for p in lines}
    bad = by_id[("train", "n0_badjpg")]
    assert bad["reason"] == "bad_image" and bad["path"].endswith("car_imagenet/n0_badjpg.JPEG")
    coarse = by_id[("train", "n0_coarse")]
    assert coarse["reason"] == "coarse_only" and coarse["field"] == "objects(1).viewpoint.distance"
    assert coarse["path"].endswith("car_imagenet/n0_coarse.mat")
    assert by_id[("train", "n0_noaz")]["field"] == "objects(1).viewpoint.azimuth"
    assert by_id[("train", "n0_nocad")]["field"] == "objects(1).cad_index"
    assert by_id[("train", "n0_other")]["field"] == "objects(1).class"
    assert by_id[("test_L2", "v_c")]["field"] == "record.imgsize"
    assert by_id[("test_L1", "v_c")]["path"].endswith("carFGL1_BGL1/v_c.npz")
    assert by_id[("test_L2", "v_b")]["reason"] == "bad_occlusion_annotation"
    assert by_id[("test_L2", "v_b")]["path"].endswith("carFGL2_BGL2/v_b.npz")
    assert len(lines) == 8 + 1 + 1 + 2 + 1 + 3  # car train, test, L1, L2, L3; bus L1-L3
    examples = read_manifest(prepared["out"]).created["problem_examples"]
    assert examples["bad_image"][0]["path"] in {p["path"] for p in lines if p["reason"] == "bad_image"}


# -- crops and poses ---------------------------------------------------------------------------


@pytest.mark.parametrize("split", ["train", "test"])
def test_crop_is_centred_on_the_principal_point_and_the_pose_projects_onto_the_object(prepared, split):
    dataset = PreparedDataset(prepared["out"], "car", split, mesh_type="cad", cache=False)
    cad = dataset.meshes("cad")
    H, W = CROP
    specs = TRAIN if split == "train" else TEST
    assert len(dataset) == 3
    for i in range(len(dataset)):
        sample = dataset[i]
        r = dataset.records[i]
        spec = specs[r.id]
        assert tuple(sample["principal"].tolist()) == (W / 2, H / 2)
        # degrees -> radians at the edge, the annotated pose kept (azimuth in [0, 360),
        # theta in (-180, 180])
        assert r.azimuth == pytest.approx(math.radians(spec["azimuth"] % 360))
        assert r.elevation == pytest.approx(math.radians(spec["elevation"]))
        assert r.theta == pytest.approx(math.radians(180 - (180 - drawn_pose(spec)["theta"]) % 360))
        assert r.distance == spec["distance"] and r.viewport == 3000.0
        rate = spec["distance"] / 5.0
        assert r.focal == pytest.approx(rate) and r.extra["resize_rate"] == pytest.approx(rate)
        assert r.cad_index == spec["cad"]
        image = (sample["image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        drawn = red_pixels(image)
        rendered = silhouette(cad[r.cad_index - 1], record_camera(r), CROP)
        assert drawn.sum() > 300
        assert iou(drawn, rendered) > 0.85, (r.id, iou(drawn, rendered))
        # The original principal point is the crop centre: the box maps by x * rate - origin.
        x1, y1, x2, y2 = r.box
        ox, oy = spec["px"] * rate - W / 2, spec["py"] * rate - H / 2
        mx1, my1, mx2, my2 = mask_box(prepared["masks"][r.id])
        assert (x1, y1, x2, y2) == pytest.approx((mx1 * rate - ox, my1 * rate - oy, mx2 * rate - ox, my2 * rate - oy))
        # The projected visible vertices fall on the drawn object.
        vis = sample["visible"]
        assert vis.sum() > 20
        cols = sample["vertices_2d"][vis, 0].long().clamp(0, W - 1)
        rows = sample["vertices_2d"][vis, 1].long().clamp(0, H - 1)
        near = torch.from_numpy(np.pad(drawn, 1))  # allow one pixel at the silhouette edge
        hits = [near[y : y + 3, x : x + 3].any() for x, y in zip(cols.tolist(), rows.tolist())]
        assert np.mean(hits) > 0.95


def test_crop_outside_the_image_is_zero_padded(prepared):
    r = records(prepared, "car", "train")["n0_good2"]  # px 50 at rate 0.9: the crop starts 19 px left of the image
    image = load_image(prepared["out"] / "car" / r.image)
    first_inside = math.ceil(CROP[1] / 2 - 50 * 0.9)
    assert first_inside == 19
    # Zeros left of the image edge, the background (20, 20, 20) right of it (JPEG: +-a few).
    assert image[:, :first_inside].max() <= 6
    assert image[:, first_inside + 1 :].max(axis=2).min() >= 14


def test_occluded_splits_keep_the_pose_and_crop_the_masks_alike(prepared):
    test = records(prepared, "car", "test")
    occluders = prepared["occluders"]
    for level, ids in ((1, {"v_a", "v_b"}), (2, {"v_a"})):
        split = records(prepared, "car", f"test_L{level}")
        assert set(split) == ids
        for rid, r in split.items():
            base = test[rid]
            for name in (
                "azimuth",
                "elevation",
                "theta",
                "distance",
                "principal",
                "focal",
                "viewport",
                "cad_index",
                "box",
            ):
                assert getattr(r, name) == getattr(base, name)
            assert r.level == level and r.image == f"test_L{level}/images/{rid}.jpg"
            occluder = load_mask(prepared["out"] / "car" / r.occluder_mask)
            image = load_image(prepared["out"] / "car" / r.image)
            assert iou(occluder, blue_pixels(image)) > 0.9
            full_occluder = occluders[(level, rid)]
            if rid == "v_b":  # its .npz has no object mask: occlusion unknown, counted as a fallback
                assert r.occlusion is None and r.object_mask is None and r.extra["fallbacks"] == ["object_mask"]
                continue
            mask = prepared["masks"][rid]
            assert r.occlusion == pytest.approx((mask & full_occluder).sum() / mask.sum())
            obj = load_mask(prepared["out"] / "car" / r.object_mask)
            rendered = silhouette(
                read_off(prepared["out"] / "car" / "meshes" / "cad" / "01.off"), record_camera(r), CROP
            )
            assert iou(obj, rendered) > 0.85
    l1, l2 = records(prepared, "car", "test_L1")["v_a"], records(prepared, "car", "test_L2")["v_a"]
    assert 0 < l1.occlusion < l2.occlusion < 1


def test_unseen_pose_splits_follow_the_azimuth_bins(prepared):
    assert set(records(prepared, "car", "train_seen")) == {"n0_good1", "n0_good2"}  # 30, 200 degrees
    assert set(records(prepared, "car", "test_seen")) == {"v_b", "v_c"}  # 330, 170
    assert set(records(prepared, "car", "test_unseen")) == {"v_a"}  # 60


def test_meshes_cad_decimated_cuboids_from_the_full_models(prepared):
    out = prepared["out"]
    cad = [read_off(out / "car" / "meshes" / "cad" / f"{k:02d}.off") for k in (1, 2)]
    for mesh, original in zip(cad, CAR_MESHES):
        assert original.num_vertices == 642
        assert abs(mesh.num_vertices - CAD_VERTICES) <= 0.1 * CAD_VERTICES
    expected_multi = multi_cuboid(CAR_MESHES, 1000)
    for k, expected in enumerate(expected_multi, start=1):
        got = read_off(out / "car" / "meshes" / "multi_cuboid" / f"{k:02d}.off")
        assert torch.allclose(got.vertices, expected.vertices, atol=1e-6) and torch.equal(got.faces, expected.faces)
    single = read_off(out / "car" / "meshes" / "single_cuboid" / "01.off")
    assert torch.allclose(single.vertices, single_cuboid(CAR_MESHES, 1000).vertices, atol=1e-6)
    # bus has only CAD/bus.mat: read through read_pascal_cad_mat.
    bus = read_off(out / "bus" / "meshes" / "cad" / "01.off")
    assert bus.num_vertices == BUS_MESHES[0].num_vertices
    assert torch.allclose(bus.vertices, BUS_MESHES[0].vertices, atol=1e-6)
    assert read_manifest(out).categories["car"].meshes == {"cad": 2, "multi_cuboid": 2, "single_cuboid": 1}


def test_keypoints_are_kept_mapped_into_the_crop(prepared):
    """The CAD models' 3D keypoints go to keypoints.json; each record's anchors, mapped like
    its crop, are where the record's camera projects the 3D keypoints of its subtype."""
    from nemopose.data.keypoints import read_category_keypoints

    out = prepared["out"]
    stored = read_category_keypoints(out, "car", 2)
    assert stored.names == ("nose", "tail", "top", "left", "right")
    for got, want in ((stored.points[1], CAR_KEYPOINTS[0]), (stored.points[2], CAR_KEYPOINTS[1])):
        assert got.keys() == want.keys() and all(np.allclose(got[n], want[n]) for n in want)
    bus = read_category_keypoints(out, "bus", 1).points[1]
    assert all(np.allclose(bus[n], q) for n, q in mesh_keypoints(BUS_MESHES[0]).items())
    H, W = CROP
    seen = hidden = 0
    for split in ("train", "test", "test_L1"):
        for r in read_records(records_path(out, "car", split)):
            if r.extra.get("pose_source") == "coarse":
                continue  # the coarse fallback's camera is not the one the anchors were drawn with
            assert r.keypoints, r.id
            for kp in r.keypoints:
                point = torch.tensor([stored.points[r.cad_index][kp.name]], dtype=torch.float64)
                x, y = record_camera(r).to_pixels(point)[0, 0, :2].tolist()
                assert (kp.x, kp.y) == pytest.approx((x, y), abs=1e-3), (split, r.id, kp.name)
                assert not kp.visible or (0 <= kp.x < W and 0 <= kp.y < H)
                seen += kp.visible
                hidden += not kp.visible
            # self-occluded anchors without a location are left out; those with one stay, not visible
            names = {kp.name for kp in r.keypoints}
            assert "right" in names and (r.cad_index == 1 or "top" not in names)
    assert seen >= 10 and hidden >= 3
    dataset = PreparedDataset(out, "car", "test", mesh_type=None, keypoints=True)
    assert dataset[0]["keypoints_visible"].any()


# -- reruns, strict mode, parallel -----------------------------------------------------------


def test_rerun_resumes_without_redoing_finished_crops(prepared):
    out = prepared["out"]
    before = {s: (records_path(out, "car", s)).read_text() for s in EXPECTED_CAR}
    kept = out / "car" / "train" / "images" / "n0_good1.jpg"
    removed = out / "car" / "test" / "images" / "v_a.jpg"
    broken = out / "car" / "train" / "images" / "n0_good3.jpg"
    stamp = kept.stat().st_mtime_ns
    old_removed = removed.read_bytes()
    removed.unlink()
    broken.write_bytes(b"not a jpeg")
    stale = out / "car" / "train" / "images" / ".n0_good2.jpg.abc123.tmp"
    stale.write_bytes(b"left by a killed run")
    result = run_cli(prepared["args"])
    assert result.exit_code == 0, result.output
    assert kept.stat().st_mtime_ns == stamp  # not rewritten
    assert removed.read_bytes() == old_removed  # recomputed, identically
    assert load_image(broken).shape == (*CROP, 3)
    assert not stale.exists()
    after = {s: (records_path(out, "car", s)).read_text() for s in EXPECTED_CAR}
    assert after == before


def test_rerun_with_other_settings_redoes_the_affected_outputs(prepared, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(prepared["out"], out)
    image = out / "car" / "test_L1" / "images" / "v_a.jpg"
    mask = out / "car" / "test_L1" / "masks" / "v_a_occluder.png"
    foreign = out / "car" / "test" / "images" / "v_b.jpg"
    Image.new("RGB", (CROP[1], CROP[0])).save(foreign)  # right size, but not made by prepare
    stamps = {p: p.stat().st_mtime_ns for p in (image, mask)}
    args = [out if a == str(prepared["out"]) else a for a in prepared["args"]]
    result = run_cli([str(a) for a in args] + ["--jpeg-quality", "80"])
    assert result.exit_code == 0, result.output
    assert image.stat().st_mtime_ns != stamps[image]  # the JPEG quality changed: re-encoded
    assert mask.stat().st_mtime_ns == stamps[mask]  # masks do not depend on it
    assert red_pixels(load_image(foreign)).sum() > 300  # replaced by the real crop
    for split in EXPECTED_CAR:
        assert records_path(out, "car", split).read_text() == records_path(prepared["out"], "car", split).read_text()


def test_a_rerun_that_would_drop_splits_is_refused_and_other_settings_are_named(prepared, tmp_path, caplog):
    out = tmp_path / "copy"
    shutil.copytree(prepared["out"], out)
    args = [str(out) if a == str(prepared["out"]) else a for a in prepared["args"]]
    k = args.index("--occluded-root")
    without_occluded = args[:k] + args[k + 2 :]
    # a resumed run that forgets --occluded-root would drop test_L1..L3 from the manifest
    result = CliRunner().invoke(main, ["prepare", "pascal3d", *without_occluded, "--no-progress"])
    assert result.exit_code == 1
    assert (
        "an earlier run prepared car's splits test_L1, test_L2, test_L3, which this run would not make" in result.output
    )
    assert "--occluded-root" in result.output and "Traceback" not in result.output
    assert "test_L3" in read_manifest(out).categories["car"].splits
    # the same options resume quietly; another setting is allowed, named, and recorded per category
    caplog.set_level("WARNING", logger="nemopose")
    assert run_cli(args).exit_code == 0 and "made again" not in caplog.text
    assert run_cli(args + ["--jpeg-quality", "80"]).exit_code == 0
    assert (
        "car was prepared with settings.jpeg_quality 95 before and is prepared again with 80: what depends on it"
        in caplog.text
    )
    # the same dataset under another spelling of its path changes nothing made
    caplog.clear()
    k = args.index("--root")
    relative = args[: k + 1] + [os.path.relpath(args[k + 1])] + args[k + 2 :]
    assert run_cli(relative + ["--jpeg-quality", "80"]).exit_code == 0 and "prepared again" not in caplog.text
    k = args.index("--categories")
    car_only = args[: k + 1] + ["car"] + args[k + 2 :]
    assert run_cli(car_only + ["--jpeg-quality", "70"]).exit_code == 0
    by_category = read_manifest(out).created["by_category"]
    assert by_category["car"]["settings"]["jpeg_quality"] == 70 and by_category["bus"]["settings"]["jpeg_quality"] == 80
    assert by_category["car"]["source"]["occluded_root"] == str(prepared["occ"])
    assert set(read_manifest(out).categories) == {"car", "bus"}


def test_a_wrong_root_or_class_says_what_to_give(prepared, tmp_path):
    root, occ = prepared["root"].resolve(), prepared["occ"].resolve()
    out = str(tmp_path / "o")

    def error(*args):
        result = CliRunner().invoke(main, ["prepare", *args, "--out", out, "--no-progress"])
        assert result.exit_code == 1 and "Traceback" not in result.output
        return result.output

    assert f"{root} is one: give --root {root}" in error("pascal3d", "--root", str(root.parent), "--categories", "car")
    assert f"the folder above it is one: give --occluded-root {occ}" in error(
        "pascal3d", "--root", str(root), "--occluded-root", str(occ / "images"), "--categories", "car"
    )
    assert "this is a PASCAL3D+ folder: give it to nemopose prepare pascal3d --root" in error(
        "objectnet3d", "--root", str(root)
    )
    assert "this is an OccludedPASCAL3D+ folder: give it to nemopose prepare pascal3d --occluded-root" in error(
        "pascal3d", "--root", str(occ), "--categories", "car"
    )
    assert "'carr' is not a PASCAL3D+ class (did you mean 'car'?)" in error(
        "pascal3d", "--root", str(root), "--categories", "carr"
    )


def test_strict_stops_at_the_first_problem_and_writes_no_records(prepared, tmp_path):
    out = tmp_path / "strict"
    args = [
        "--root",
        str(prepared["root"]),
        "--out",
        str(out),
        "--categories",
        "car",
        "--crop-size",
        "96x128",
        "--workers",
        "1",
    ]
    args += ["--strict", "--skip-coarse"]
    result = CliRunner().invoke(main, ["prepare", "pascal3d", *args, "--no-progress"])
    assert result.exit_code == 1
    assert "n0_coarse.mat, field 'objects(1).viewpoint.distance'" in result.output
    assert "Traceback" not in result.output
    assert not (out / "manifest.json").exists()
    assert not list(out.rglob("records.jsonl"))
    assert not list(out.rglob("*.tmp"))


def test_distance_zero_objects_are_kept_with_their_coarse_viewpoint_by_default(prepared, tmp_path):
    out = tmp_path / "coarse"
    args = [
        "--root",
        str(prepared["root"]),
        "--out",
        str(out),
        "--categories",
        "car",
        "--crop-size",
        "96x128",
        "--workers",
        "1",
    ]
    result = run_cli(args)  # the published preparation: no --skip-coarse
    assert result.exit_code == 0, result.output
    r = records({"out": out}, "car", "train")["n0_coarse"]
    assert (
        r.azimuth == pytest.approx(math.radians(45)) and r.elevation == pytest.approx(math.radians(10)) and r.theta == 0
    )
    assert r.extra["pose_source"] == "coarse" and r.extra["fallbacks"] == ["coarse_viewpoint"]
    # Scale fallback: the shorter box side (40 px) becomes 224 px; the box centre is the crop centre.
    x1, y1, x2, y2 = r.box
    assert min(x2 - x1, y2 - y1) == pytest.approx(224.0)
    assert ((x1 + x2) / 2, (y1 + y2) / 2) == pytest.approx((CROP[1] / 2, CROP[0] / 2))
    assert r.distance == 5.0 and r.focal == pytest.approx(1.0)
    summary = read_manifest(out).created["summary"]["car"]["train"]
    assert "coarse_only" not in summary["skipped"] and summary["fallbacks"]["coarse_viewpoint"] == 1


def test_parallel_workers_give_the_same_records(prepared, tmp_path):
    out = tmp_path / "parallel"
    args = [
        "--root",
        str(prepared["root"]),
        "--out",
        str(out),
        "--occluded-root",
        str(prepared["occ"]),
        "--categories",
        "car,bus",
    ]
    args += [
        "--crop-size",
        f"{CROP[0]}x{CROP[1]}",
        "--cad-vertices",
        str(CAD_VERTICES),
        "--workers",
        "2",
        "--skip-coarse",
    ]
    result = run_cli(args)
    assert result.exit_code == 0, result.output
    for split in EXPECTED_CAR:
        assert records_path(out, "car", split).read_text() == records_path(prepared["out"], "car", split).read_text()
    assert read_manifest(out).created["summary"]["car"] == EXPECTED_CAR


def test_refuses_a_folder_it_did_not_make(prepared, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "other.txt").write_text("someone else's\n")
    base = ["prepare", "pascal3d", "--root", str(prepared["root"]), "--categories", "car", "--no-progress"]
    result = CliRunner().invoke(main, base + ["--out", str(tmp_path / "a")])
    assert result.exit_code == 1 and "not empty and not made by 'nemopose prepare pascal3d'" in result.output
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "prepare.json").write_text('{"kind": "objectnet3d"}')
    result = CliRunner().invoke(main, base + ["--out", str(tmp_path / "b")])
    assert result.exit_code == 1 and "prepared from 'objectnet3d', not 'pascal3d'" in result.output
    assert "Traceback" not in result.output


def test_missing_list_of_a_requested_class_is_an_error(prepared, tmp_path):
    result = CliRunner().invoke(
        main,
        ["prepare", "pascal3d", "--root", str(prepared["root"]), "--out", str(tmp_path / "x"), "--categories", "boat"],
    )
    assert result.exit_code == 1 and "boat_imagenet_train.txt: image list does not exist" in result.output


def test_no_temporary_files_are_left(prepared):
    assert not [p for p in prepared["out"].rglob("*") if p.name.endswith(".tmp")]
    assert os.path.isfile(prepared["out"] / "prepare.json")
