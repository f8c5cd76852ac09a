"""``nemopose prepare objectnet3d`` end to end on a tiny ObjectNet3D tree.

Images hold objects of several classes; one pen has only the coarse angles and no
theta / distance / focal / viewport / principal point, so every documented fallback
is exercised, and the fixture draws it with the pose those fallbacks give.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from nemopose.cli import main
from nemopose.data import PreparedDataset, read_manifest, read_records
from nemopose.data.format import records_path
from nemopose.data.prepare import OBJECTNET3D_CLASSES
from nemopose.geometry import PascalCamera
from prepare_fixtures import (
    EMPTY,
    OBJECT_RGB,
    asymmetric_mesh,
    camera,
    iou,
    mask_box,
    paint,
    red_pixels,
    silhouette,
    write_cad,
    write_jpeg,
    write_record,
    write_truncated_jpeg,
)

IMAGE = (120, 160)
CROP = (96, 128)
KNIFE = [asymmetric_mesh(scale=(0.06, 0.02, 0.015), nose=0.02, subdivisions=2)]
PEN = [
    asymmetric_mesh(scale=(0.05, 0.015, 0.015), nose=0.02, subdivisions=2),
    asymmetric_mesh(scale=(0.04, 0.02, 0.02), subdivisions=2),
]
CAR = [asymmetric_mesh(subdivisions=1)]


def full_viewpoint(azimuth, elevation, theta, distance, px, py):
    return {
        "azimuth": azimuth, "elevation": elevation, "theta": theta, "distance": distance, "focal": 1.0,
        "px": px, "py": py, "viewport": 2000.0, "azimuth_coarse": azimuth + 7, "elevation_coarse": elevation + 3,
    }  # fmt: skip


def obj(cls, bbox, cad, viewpoint):
    return {
        "class": cls,
        "bbox": list(bbox),
        "cad_index": cad,
        "truncated": 1,
        "occluded": 1,
        "difficult": 0,
        "viewpoint": viewpoint,
    }


def build_tree(base):
    root = base / "ObjectNet3D"
    facts = {}

    def draw(items):
        """items: (mesh, pose dict in degrees) -> image and per-object masks."""
        masks = [silhouette(mesh, camera(pose), IMAGE) for mesh, pose in items]
        return paint([(m, OBJECT_RGB) for m in masks], IMAGE), masks

    # o1 (train): knife + a car (class not prepared) + a second knife.
    k1 = full_viewpoint(30, 10, 5, 5.0, 50, 60)
    k2 = full_viewpoint(250, 15, -5, 5.5, 115, 60)
    car = full_viewpoint(0, 0, 0, 5.0, 80, 60)
    image, (m1, m2) = draw([(KNIFE[0], k1), (KNIFE[0], k2)])
    write_jpeg(root / "Images" / "o1.JPEG", image)
    write_record(
        root / "Annotations" / "o1.mat",
        "o1.JPEG",
        IMAGE,
        [obj("knife", mask_box(m1), 1, k1), obj("car", (1, 1, 9, 9), 1, car), obj("knife", mask_box(m2), 1, k2)],
    )
    facts["o1"], facts["o1_2"] = (k1, m1), (k2, m2)

    # o2 (train): a pen with only coarse angles, no theta/distance/focal/viewport/px/py.
    # Fallback pose: coarse angles, theta 0, distance 5, focal 1, viewport 2000, principal at the box centre.
    principal = (82.0, 57.0)
    resolved = {
        "azimuth": 120,
        "elevation": 20,
        "theta": 0.0,
        "distance": 5.0,
        "px": principal[0],
        "py": principal[1],
        "viewport": 2000.0,
    }
    image, (mask,) = draw([(PEN[1], resolved)])
    x1, y1, x2, y2 = mask_box(mask)
    half_w, half_h = max(principal[0] - x1, x2 - principal[0]) + 1, max(principal[1] - y1, y2 - principal[1]) + 1
    box = (principal[0] - half_w, principal[1] - half_h, principal[0] + half_w, principal[1] + half_h)
    write_jpeg(root / "Images" / "o2.JPEG", image)
    coarse_only = {
        "azimuth_coarse": 120,
        "elevation_coarse": 20,
        "theta": EMPTY,
        "distance": EMPTY,
        "px": EMPTY,
    }  # no fine fields at all
    write_record(root / "Annotations" / "o2.mat", "o2.JPEG", IMAGE, [obj("pen", box, 2, coarse_only)])
    facts["o2"] = (resolved, mask)

    # o3 (train): knife without its image; o4: listed, no annotation; o5: pen with cad_index 7.
    write_record(root / "Annotations" / "o3.mat", "o3.JPEG", IMAGE, [obj("knife", (10, 10, 50, 50), 1, k1)])
    write_jpeg(root / "Images" / "o5.JPEG", image)
    write_record(root / "Annotations" / "o5.mat", "o5.JPEG", IMAGE, [obj("pen", (10, 10, 50, 50), 7, k1)])

    # val: o6 a good pen, o7 a knife in a corrupt JPEG.
    p6 = full_viewpoint(300, 5, 10, 4.5, 78, 62)
    image, (m6,) = draw([(PEN[0], p6)])
    write_jpeg(root / "Images" / "o6.JPEG", image)
    write_record(root / "Annotations" / "o6.mat", "o6.JPEG", IMAGE, [obj("pen", mask_box(m6), 1, p6)])
    facts["o6"] = (p6, m6)
    write_truncated_jpeg(root / "Images" / "o7.JPEG")
    write_record(root / "Annotations" / "o7.mat", "o7.JPEG", IMAGE, [obj("knife", (10, 10, 50, 50), 1, k1)])

    # val: o8 an annotation file that is not a MATLAB file.
    (root / "Annotations" / "o8.mat").write_bytes(b"garbage" * 20)

    sets = root / "Image_sets"
    sets.mkdir(parents=True)
    (sets / "train.txt").write_text("o1\no2\no3\no4\no5\n")
    (sets / "val.txt").write_text("o6\no7\no8\n")
    (sets / "test.txt").write_text("o6\n")
    (sets / "classes.txt").write_text("\n".join(sorted(set(OBJECTNET3D_CLASSES) | {"car"})) + "\n")
    for name, meshes in (("knife", KNIFE), ("pen", PEN), ("car", CAR)):
        write_cad(root / "CAD" / "off" / name, None, name, meshes)
    return root, facts


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    base = tmp_path_factory.mktemp("objectnet")
    root, facts = build_tree(base)
    return base, root, facts


def run(root, out, *extra):
    args = [
        "prepare",
        "objectnet3d",
        "--root",
        str(root),
        "--out",
        str(out),
        "--categories",
        "knife,pen",
        "--workers",
        "1",
        "--no-progress",
        *extra,
    ]
    return CliRunner().invoke(main, args, catch_exceptions=False)


@pytest.fixture(scope="module")
def prepared(tree):
    base, root, facts = tree
    out = base / "prepared"
    result = run(root, out, "--crop-size", "96x128")
    assert result.exit_code == 0, result.output
    return out


def record_camera(r):
    t = lambda v: torch.tensor([v], dtype=torch.float64)  # noqa: E731
    return PascalCamera(
        t(r.azimuth),
        t(r.elevation),
        t(r.theta),
        t(r.distance),
        torch.tensor([r.principal], dtype=torch.float64),
        t(r.focal),
        t(r.viewport),
    )


def test_default_classes_are_the_18_of_the_paper():
    assert len(OBJECTNET3D_CLASSES) == 18 and len(set(OBJECTNET3D_CLASSES)) == 18
    assert {"bed", "cellphone", "wheelchair", "tub", "iron", "knife", "pen"} <= set(OBJECTNET3D_CLASSES)


def test_counts_fallbacks_and_ignored_objects(prepared):
    summary = read_manifest(prepared).created["summary"]
    assert summary["knife"]["train"] == {
        "kept": 1,
        "skipped": {"missing_image": 1},
        "fallbacks": {},
        "ignored": {"further_object": 1},
    }
    assert summary["pen"]["train"] == {
        "kept": 1,
        "skipped": {"bad_cad_index": 1},
        "fallbacks": {
            "azimuth": 1,
            "distance": 1,
            "elevation": 1,
            "focal": 1,
            "principal": 1,
            "theta": 1,
            "viewport": 1,
        },
        "ignored": {},
    }
    assert summary["knife"]["test"]["skipped"] == {"bad_image": 1}
    assert summary["pen"]["test"]["kept"] == 1
    assert summary["*"]["train"]["skipped"] == {"missing_annotation": 1}
    assert summary["*"]["train"]["ignored"] == {"other_class_object": 1}
    assert summary["*"]["test"]["skipped"] == {"bad_annotation": 1}  # o8: reported, not fatal
    assert set(read_manifest(prepared).categories) == {"knife", "pen"}


def test_fallback_pose_and_principal_at_the_box_centre(tree, prepared):
    _, _, facts = tree
    r = {x.id: x for x in read_records(records_path(prepared, "pen", "train"))}["o2"]
    assert r.azimuth == pytest.approx(math.radians(120)) and r.elevation == pytest.approx(math.radians(20))
    assert r.theta == 0.0 and r.distance == 5.0 and r.viewport == 2000.0 and r.focal == 1.0
    x1, y1, x2, y2 = r.box
    assert ((x1 + x2) / 2, (y1 + y2) / 2) == pytest.approx(r.principal) and r.principal == (64.0, 48.0)
    assert r.extra["fallbacks"] == ["azimuth", "distance", "elevation", "focal", "principal", "theta", "viewport"]
    assert r.extra["truncated"] is True and r.extra["occluded"] is True  # occluded / truncated objects are kept


@pytest.mark.parametrize(
    "category,split,ids", [("knife", "train", ["o1"]), ("pen", "train", ["o2"]), ("pen", "test", ["o6"])]
)
def test_annotated_pose_projects_the_cad_onto_the_drawn_object(prepared, category, split, ids):
    dataset = PreparedDataset(prepared, category, split, mesh_type="cad", cache=False)
    assert [r.id for r in dataset.records] == ids
    cad = dataset.meshes("cad")
    for i, r in enumerate(dataset.records):
        sample = dataset[i]
        assert tuple(sample["principal"].tolist()) == (CROP[1] / 2, CROP[0] / 2)
        image = (sample["image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        rendered = silhouette(cad[r.cad_index - 1], record_camera(r), CROP)
        drawn = red_pixels(image)
        if r.id == "o1":  # the second knife may enter the crop: count only the pixels near this one
            drawn &= _dilate(rendered, 3)
        assert rendered.sum() > 150
        assert iou(drawn, rendered) > 0.8, (r.id, iou(drawn, rendered))


def _dilate(mask, k):
    out = mask.copy()
    for dy in range(-k, k + 1):
        for dx in range(-k, k + 1):
            out |= np.roll(np.roll(mask, dy, 0), dx, 1)
    return out


def test_all_objects_mode_and_test_list(tree, tmp_path):
    _, root, facts = tree
    result = run(root, tmp_path / "all", "--crop-size", "96x128", "--objects", "all", "--test-list", "test")
    assert result.exit_code == 0, result.output
    knives = {r.id: r for r in read_records(records_path(tmp_path / "all", "knife", "train"))}
    assert set(knives) == {"o1_0", "o1_2"}
    assert knives["o1_2"].azimuth == pytest.approx(math.radians(250)) and knives["o1_2"].distance == 5.5
    assert knives["o1_2"].extra["object_index"] == 2
    assert [r.id for r in read_records(records_path(tmp_path / "all", "pen", "test"))] == ["o6_0"]
    assert read_records(records_path(tmp_path / "all", "knife", "test")) == []  # test.txt lists no knife


def test_automatic_crop_size_follows_the_boxes(tree, tmp_path):
    """Without --crop-size: per axis the 95 % quantile of twice the farthest box edge from
    the principal point (crop scale), rounded up to a multiple of 32, at least 64, over
    every annotated object that was planned (also those whose image then failed)."""
    _, root, _ = tree
    result = run(root, tmp_path / "auto")
    assert result.exit_code == 0, result.output
    for category in ("knife", "pen"):
        H, W = read_manifest(tmp_path / "auto").categories[category].crop_size
        recs = [
            r for split in ("train", "test") for r in read_records(records_path(tmp_path / "auto", category, split))
        ]
        need_w = [2 * max(r.principal[0] - r.box[0], r.box[2] - r.principal[0]) for r in recs]
        need_h = [2 * max(r.principal[1] - r.box[1], r.box[3] - r.principal[1]) for r in recs]
        if category == "knife":  # o3 (no image) and o7 (bad JPEG): box (10, 10, 50, 50), principal (50, 60), rate 1
            need_w += [80.0, 80.0]
            need_h += [100.0, 100.0]
        side = lambda need: max(64, 32 * math.ceil(np.quantile(need, 0.95) / 32 - 1e-9))  # noqa: E731
        assert (H, W) == (side(need_h), side(need_w))
        for r in recs:
            assert r.principal == (W / 2, H / 2)


def test_strict_names_the_file(tree, tmp_path):
    _, root, _ = tree
    result = CliRunner().invoke(
        main,
        [
            "prepare",
            "objectnet3d",
            "--root",
            str(root),
            "--out",
            str(tmp_path / "s"),
            "--categories",
            "knife,pen",
            "--workers",
            "1",
            "--strict",
            "--no-progress",
        ],
    )
    assert result.exit_code == 1
    # The first problem in list order: o4 has no annotation (its classes are unknown: "*").
    assert "Annotations/o4.mat: */train o4: annotation file does not exist [missing_annotation]" in result.output
    assert not (tmp_path / "s" / "manifest.json").exists()


def test_unknown_class_is_rejected(tree, tmp_path):
    _, root, _ = tree
    result = CliRunner().invoke(
        main, ["prepare", "objectnet3d", "--root", str(root), "--out", str(tmp_path / "u"), "--categories", "spaceship"]
    )
    assert result.exit_code == 1 and "classes.txt: does not list the class 'spaceship'\n" in result.output
    result = CliRunner().invoke(
        main, ["prepare", "objectnet3d", "--root", str(root), "--out", str(tmp_path / "u"), "--categories", "knif"]
    )
    assert result.exit_code == 1 and "does not list the class 'knif' (did you mean 'knife'?)" in result.output


def test_a_wrong_root_says_which_folder_to_give(tree, tmp_path):
    base, root, _ = tree
    out = str(tmp_path / "o")
    # the folder above the dataset
    result = CliRunner().invoke(
        main, ["prepare", "objectnet3d", "--root", str(base), "--out", out, "--categories", "knife"]
    )
    assert result.exit_code == 1
    assert "given as --root, but not an ObjectNet3D folder: it has no Annotations" in result.output
    assert f"{root.resolve()} is one: give --root {root.resolve()}" in result.output
    # ObjectNet3D has PASCAL3D+'s folders too, but not its lists
    result = CliRunner().invoke(main, ["prepare", "pascal3d", "--root", str(root), "--out", out, "--categories", "car"])
    assert result.exit_code == 1
    assert "this is an ObjectNet3D folder: give it to nemopose prepare objectnet3d --root" in result.output


def test_the_python_api_takes_the_options_object_or_its_fields_as_keywords(tree, prepared, tmp_path):
    """``prepare_objectnet3d(..., options=PrepareOptions(...))`` and the same fields as
    keywords make what the command makes, manifest settings included."""
    from dataclasses import fields

    from nemopose.data.prepare import PrepareOptions, prepare_objectnet3d

    _, root, _ = tree
    options = PrepareOptions(workers=1, crop_size=(96, 128), progress=False)
    by_object = prepare_objectnet3d(root, tmp_path / "a", ["knife", "pen"], options=options)
    by_keywords = prepare_objectnet3d(
        root, tmp_path / "b", ("knife", "pen"), workers=1, crop_size=(96, 128), progress=False
    )
    for out in (by_object.out, by_keywords.out):
        for category in ("knife", "pen"):
            for split in ("train", "test"):
                made = records_path(out, category, split).read_bytes()
                assert made == records_path(prepared, category, split).read_bytes()
        assert read_manifest(out).created["settings"] == read_manifest(prepared).created["settings"]
    assert by_object.summary == by_keywords.summary
    # the keywords override the options object; an unknown one is refused
    expected = PrepareOptions(workers=1, crop_size=(96, 128), progress=False, jpeg_quality=80)
    assert PrepareOptions.of(options, jpeg_quality=80) == expected
    with pytest.raises(TypeError, match="jpeg_qualty"):
        prepare_objectnet3d(root, tmp_path / "c", ["knife"], jpeg_qualty=80)
    # every field is a flag of the prepare commands, with its help
    result = CliRunner().invoke(main, ["prepare", "objectnet3d", "--help"], terminal_width=200)
    for f in fields(PrepareOptions):
        assert "--" + f.name.replace("_", "-") in result.output and f.metadata["help"][:30] in result.output
