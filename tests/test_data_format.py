"""Prepared-format records, manifest and the viewpoint split: round trips and clear errors."""

import json
import math

import numpy as np
import pytest

from nemopose.data.format import (
    FORMAT_NAME,
    CategoryInfo,
    Manifest,
    PreparedFormatError,
    Record,
    azimuth_is_seen,
    load_mask,
    open_for_append,
    read_manifest,
    read_records,
    save_mask,
    split_seen_unseen,
    write_manifest,
    write_records,
)
from prepare_fixtures import corrupt_middle


def make_record(**over) -> Record:
    values = dict(
        id="a",
        image="train/images/a.jpg",
        azimuth=0.5,
        elevation=0.1,
        theta=-0.05,
        distance=5.5,
        principal=(336.0, 128.0),
        focal=1.1,
        viewport=3000.0,
        cad_index=2,
        box=(10.0, 20.0, 300.0, 200.0),
        object_mask="train/masks/a_object.png",
        occluder_mask=None,
        occlusion=0.0,
        level=0,
        extra={"resize_rate": 1.1},
    )
    values.update(over)
    return Record(**values)


def test_records_round_trip_keeps_extra_fields(tmp_path):
    records = [make_record(), make_record(id="b", level=2, occlusion=0.45, occluder_mask="test_L2/masks/b.png")]
    path = tmp_path / "records.jsonl"
    write_records(path, records)
    assert read_records(path) == records
    assert json.loads(path.read_text().splitlines()[0])["resize_rate"] == 1.1


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("azimuth", None, "missing"),
        ("azimuth", "0.5", "finite number"),
        ("azimuth", 10**400, "finite number"),  # too large for a float: no OverflowError
        ("distance", 0.0, "positive"),
        ("distance", math.inf, "finite"),
        ("principal", [1.0], "list of 2"),
        ("box", [5.0, 5.0, 4.0, 9.0], "x2 > x1"),
        ("cad_index", 0, "1-based"),
        ("cad_index", 1.0, "1-based"),
        ("occlusion", 1.5, "fraction"),
        ("level", 4, "0-3"),
        ("image", "", "relative path"),
        ("elevation", 15.0, "radians.*degrees"),  # an angle written in degrees
        ("azimuth", -350.0, "radians"),
        ("theta", 13.0, "at most 4 pi"),
        # paths that lead out of the dataset (the attack of issue 28: they used to be read)
        ("image", "/etc/passwd", "relative to the category folder; got the absolute path '/etc/passwd'"),
        ("image", "../../../secret.png", "inside the category folder; got '../../../secret.png'"),
        ("image", "train/images/../../../x.png", r"leads out of it \('..'\)"),
        ("image", "C:\\photos\\x.jpg", "absolute path"),
        ("image", "..\\..\\x.jpg", "leads out of it"),
        ("object_mask", "/tmp/mask.png", "absolute path"),
        ("occluder_mask", "../x_occluder.png", "leads out of it"),
    ],
)
def test_malformed_records_name_file_line_and_field(tmp_path, field, value, message):
    good = make_record().to_json()
    bad = dict(good, id="b")
    if value is None:
        del bad[field]
    else:
        bad[field] = value
    path = tmp_path / "records.jsonl"
    path.write_text(json.dumps(good) + "\n" + json.dumps(bad) + "\n")
    with pytest.raises(PreparedFormatError, match=message) as info:
        read_records(path)
    text = str(info.value)
    assert str(path) in text and "line 2" in text and f"field '{field}'" in text
    assert isinstance(info.value, ValueError)


def test_invalid_json_duplicate_ids_and_missing_files(tmp_path):
    path = tmp_path / "records.jsonl"
    path.write_text(json.dumps(make_record().to_json()) + "\n{not json\n")
    with pytest.raises(PreparedFormatError, match="line 2.*not valid JSON"):
        read_records(path)
    path.write_bytes(json.dumps(make_record().to_json()).encode() + b"\n\xff\xfe\n")  # not UTF-8
    with pytest.raises(
        PreparedFormatError, match=r"records.jsonl, line 2: not UTF-8 text \(invalid start byte at byte 0\)"
    ):
        read_records(path)
    path.write_bytes(
        b"\xef\xbb\xbf" + json.dumps(make_record().to_json()).encode() + b"\n"
    )  # a BOM, as Windows editors write
    assert [r.id for r in read_records(path)] == ["a"]
    path.write_text(json.dumps(make_record().to_json()) + "\n\n" + json.dumps(make_record().to_json()) + "\n")
    with pytest.raises(PreparedFormatError, match="duplicate id 'a'"):
        read_records(path)
    with pytest.raises(PreparedFormatError, match="does not exist"):
        read_records(tmp_path / "nope.jsonl")


def manifest() -> Manifest:
    return Manifest(
        categories={
            "car": CategoryInfo(
                crop_size=(256, 672), num_subtypes=3, meshes={"cad": 3, "single_cuboid": 1}, splits={"train": 4}
            ),
        },
        created={"tool": "test"},
    )


def test_manifest_round_trip(tmp_path):
    write_manifest(tmp_path, manifest())
    back = read_manifest(tmp_path)
    assert back.categories == manifest().categories
    assert back.created == {"tool": "test"}
    assert back.mesh_types == ["cad", "single_cuboid"] and back.splits == ["train"]


@pytest.mark.parametrize(
    "edit, field, message",
    [
        (lambda m: m.update(version=2), "version", "unsupported format version 2"),
        (lambda m: m.update(version="1"), "version", "unsupported"),
        (lambda m: m.update(format="other"), "format", FORMAT_NAME),
        (lambda m: m["categories"]["car"].update(crop_size=[256]), "categories.car.crop_size", "positive integers"),
        (lambda m: m["categories"]["car"].update(num_subtypes=0), "categories.car.num_subtypes", "positive"),
        (lambda m: m["categories"]["car"]["meshes"].update(sphere=1), "categories.car.meshes", "unknown mesh types"),
        (lambda m: m.update(categories={}), "categories", "non-empty"),
        (
            lambda m: m["categories"]["car"]["meshes"].update(cad=2),
            "categories.car.meshes.cad",
            "2 cad meshes for 3 subtypes",
        ),
        (
            lambda m: m["categories"]["car"]["meshes"].update(single_cuboid=3),
            "categories.car.meshes.single_cuboid",
            "expected 1",
        ),
        # names that become folder names (the attack of issue 28: "../../x" wrote outside --out)
        (
            lambda m: m["categories"].update({"../../x": m["categories"].pop("car")}),
            "categories",
            r"'../../x' is not a category or split name .*it names a folder",
        ),
        (lambda m: m["categories"].update({"a/b": m["categories"].pop("car")}), "categories", "'a/b' is not"),
        (lambda m: m["categories"]["car"]["splits"].update({"../test": 1}), "categories.car.splits", "'../test'"),
        (lambda m: m["categories"]["car"]["splits"].update({".hidden": 1}), "categories.car.splits", "'.hidden'"),
    ],
)
def test_bad_manifests_name_the_field(tmp_path, edit, field, message):
    obj = manifest().to_json()
    edit(obj)
    (tmp_path / "manifest.json").write_text(json.dumps(obj))
    with pytest.raises(PreparedFormatError, match=message) as info:
        read_manifest(tmp_path)
    assert f"field '{field}'" in str(info.value) and "manifest.json" in str(info.value)


def test_missing_or_broken_manifest(tmp_path):
    with pytest.raises(PreparedFormatError, match="does not exist"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("{")
    with pytest.raises(PreparedFormatError, match="not valid JSON"):
        read_manifest(tmp_path)


@pytest.mark.parametrize(
    "degrees, seen",
    [
        (0, True),
        (44.99, True),
        (45, False),
        (90, False),
        (134.99, False),
        (135, True),
        (180, True),
        (224.99, True),
        (225, False),
        (314.99, False),
        (315, True),
        (359.99, True),
        (-10, True),
        (370, True),
        (-90, False),
    ],
)
def test_azimuth_bins_of_the_unseen_pose_split(degrees, seen):
    assert azimuth_is_seen(math.radians(degrees)) is seen


def test_a_tiny_negative_azimuth_is_seen():
    assert math.degrees(-1e-18) % 360.0 == 360.0  # what the wrap alone would give
    assert azimuth_is_seen(-1e-18) is True


def test_split_seen_unseen_partitions_in_order():
    records = [make_record(id=str(k), azimuth=math.radians(d)) for k, d in enumerate([10, 60, 170, 250, 330])]
    seen, unseen = split_seen_unseen(records)
    assert [r.id for r in seen] == ["0", "2", "4"]
    assert [r.id for r in unseen] == ["1", "3"]


def test_open_for_append_cuts_a_torn_last_line_and_keeps_whole_ones(tmp_path):
    log = tmp_path / "new" / "log.jsonl"
    with open_for_append(log) as f:  # a missing file and folder are created
        f.write('{"a": 1}\n')
    log.write_text(log.read_text() + '{"a": 2, "b')  # killed mid-write
    with open_for_append(log) as f:
        f.write('{"a": 3}\n')
    assert [json.loads(line)["a"] for line in log.read_text().splitlines()] == [1, 3]
    with open_for_append(log) as f:  # a whole last line is kept
        f.write('{"a": 4}\n')
    assert log.read_text().count("\n") == 3
    log.write_text('{"only": "torn')
    with open_for_append(log) as f:
        f.write("é\n")
    assert log.read_text(encoding="utf-8") == "é\n"


def test_masks_load_from_png_and_npz_and_bad_files_name_the_record(tmp_path):
    mask = np.random.default_rng(0).random((48, 64)) > 0.5
    save_mask(tmp_path / "m.png", mask)
    np.savez_compressed(tmp_path / "m.npz", mask=mask)
    assert np.array_equal(load_mask(tmp_path / "m.png", (48, 64)), mask)
    assert np.array_equal(load_mask(tmp_path / "m.npz", (48, 64)), mask)
    records = tmp_path / "records.jsonl"
    with pytest.raises(PreparedFormatError, match="shape"):
        load_mask(tmp_path / "m.npz", (48, 60), records)
    # a corrupt compressed stream (zlib's error or a bad CRC) and a truncated PNG
    with pytest.raises(PreparedFormatError) as info:
        load_mask(corrupt_middle(tmp_path / "m.npz"), (48, 64), records, "occluder_mask")
    assert info.value.field == "occluder_mask" and "m.npz" in str(info.value) and "records.jsonl" in str(info.value)
    data = (tmp_path / "m.png").read_bytes()
    (tmp_path / "m.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(PreparedFormatError, match=r"m\.png"):
        load_mask(tmp_path / "m.png", (48, 64), records)
    # a photo named as the mask is refused; a black-and-white mask stored as RGB is a mask
    from PIL import Image

    photo = (np.random.default_rng(1).random((48, 64, 3)) * 255).astype(np.uint8)
    Image.fromarray(photo).save(tmp_path / "photo.jpg")
    with pytest.raises(
        PreparedFormatError,
        match=r"photo\.jpg is a colour image, not a mask .*field 'object_mask'|"
        r"field 'object_mask'.*photo\.jpg is a colour image, not a mask",
    ):
        load_mask(tmp_path / "photo.jpg", (48, 64), records)
    Image.fromarray(np.repeat(mask[:, :, None].astype(np.uint8) * 255, 3, axis=2)).save(tmp_path / "rgb-mask.png")
    assert np.array_equal(load_mask(tmp_path / "rgb-mask.png", (48, 64), records), mask)


def test_load_image_scales_16_bit_grey_and_names_the_record_for_float_images(tmp_path):
    from PIL import Image

    from nemopose.data.format import load_image

    grey = np.array([[0, 257, 65535], [32896, 1000, 514]], dtype=np.uint16)
    Image.fromarray(grey).save(tmp_path / "g.png")
    rgb = load_image(tmp_path / "g.png", expected_size=(2, 3))
    assert rgb.dtype == np.uint8 and rgb[..., 1].tolist() == [[0, 1, 255], [128, 4, 2]]
    Image.fromarray(np.zeros((2, 3), dtype=np.float32)).save(tmp_path / "f.tif")
    with pytest.raises(PreparedFormatError, match=r"records.jsonl.*f.tif: 32-bit float images are not supported"):
        load_image(tmp_path / "f.tif", record_file=tmp_path / "records.jsonl")


def test_a_folder_where_a_file_belongs_is_named_as_such(tmp_path):
    path = tmp_path / "records.jsonl"
    path.mkdir()
    with pytest.raises(PreparedFormatError, match=r"records.jsonl: records file is a folder, not a file"):
        read_records(path)
    (tmp_path / "manifest.json").mkdir()
    with pytest.raises(PreparedFormatError, match=r"manifest.json is a folder, not a file"):
        read_manifest(tmp_path)


def test_names_that_are_folder_names_of_the_format(tmp_path):
    from nemopose.settings import name_problem

    for good in ("car", "test_L1", "train_seen", "diningtable", "fire-extinguisher", "v1.2", "sofa+", "voiture_é"):
        assert name_problem(good) is None, good
    for bad in ("", "..", ".", "../x", "a/b", "a\\b", ".hidden", "-x", "a..b", "a b", "/abs", "x\n", None, 3):
        assert name_problem(bad) is not None, bad
