"""Units of ``nemopose.data.prepare``: annotation reading, pose resolution, crop sizes, npz files."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.io

from nemopose.data.prepare import (
    AnnotationError,
    OcclusionFileError,
    PrepareError,
    Problem,
    auto_crop_size,
    format_summary,
    parse_crop_size,
    read_annotation,
    read_occlusion_file,
)
from nemopose.data.prepare.annotation import ObjectAnnotation
from nemopose.data.prepare.common import CropPlan, Skip, SourcePose, _box_fraction, check_object, load_cad_folder
from nemopose.data.prepare.objectnet3d import objectnet_pose
from nemopose.data.prepare.occluded import read_occluded_list
from nemopose.data.prepare.pascal3d import PASCAL3D_CROP_SIZES, pascal_pose
from prepare_fixtures import (
    EMPTY,
    asymmetric_mesh,
    corrupt_middle,
    pascal_object,
    struct_array,
    write_cad,
    write_occlusion_npz,
    write_record,
)


def full_vp(**kw):
    vp = dict(
        azimuth=90.0,
        elevation=30.0,
        theta=-45.0,
        distance=6.0,
        focal=1.0,
        px=100.0,
        py=50.0,
        viewport=3000.0,
        azimuth_coarse=90.0,
        elevation_coarse=30.0,
    )
    vp.update(kw)
    return vp


def one_object(tmp_path, **kw):
    obj = pascal_object("car", (10.0, 20.0, 110.0, 60.0), 2, full_vp(), truncated=1)
    obj.update(kw)
    path = write_record(tmp_path / "a.mat", "a.JPEG", (120, 160), [obj])
    return path, read_annotation(path)


def test_read_annotation_values(tmp_path):
    path, ann = one_object(tmp_path)
    assert ann.filename == "a.JPEG" and ann.image_size == (120, 160)  # imgsize is [W, H, depth]
    (o,) = ann.objects
    assert o.error is None and o.class_name == "car" and o.bbox == (10.0, 20.0, 110.0, 60.0) and o.cad_index == 2
    assert o.truncated is True and o.occluded is False
    assert o.viewpoint["azimuth"] == 90.0 and o.viewpoint["px"] == 100.0  # degrees, as annotated


def test_empty_and_missing_fields_read_as_none(tmp_path):
    path, ann = one_object(tmp_path, cad_index=EMPTY, bbox=EMPTY, viewpoint={"azimuth": 10.0, "distance": EMPTY})
    (o,) = ann.objects
    assert o.cad_index is None and o.bbox is None
    assert o.viewpoint["azimuth"] == 10.0 and o.viewpoint["distance"] is None and o.viewpoint["theta"] is None
    path, ann = one_object(tmp_path, viewpoint=EMPTY)
    assert ann.objects[0].has_viewpoint is False
    empty = write_record(tmp_path / "e.mat", "e.JPEG", (10, 10), None)
    assert read_annotation(empty).objects == ()


def test_malformed_field_is_kept_per_object_with_its_name(tmp_path):
    good = pascal_object("car", (1.0, 2.0, 3.0, 4.0), 1, full_vp())
    bad = pascal_object("bus", (1.0, 2.0, 3.0), 1, full_vp())  # three numbers
    worse = pascal_object("car", (1.0, 2.0, 3.0, 4.0), 1.5, full_vp())  # not an integer
    path = write_record(tmp_path / "m.mat", "m.JPEG", (10, 10), [good, bad, worse])
    objects = read_annotation(path).objects
    assert objects[0].error is None
    assert objects[1].error.field == "objects(2).bbox" and objects[1].class_name == "bus"
    assert "expected 4 numbers" in str(objects[1].error) and str(path) in str(objects[1].error)
    assert objects[2].error.field == "objects(3).cad_index"
    with pytest.raises(Skip) as info:
        check_object(objects[1], path, 3)
    assert info.value.reason == "bad_annotation" and info.value.field == "objects(2).bbox"


def test_anchors_are_read_with_location_and_status(tmp_path):
    from nemopose.data.prepare.pascal3d import anchor_keypoints

    anchors = {
        "left_front_wheel": {"location": (30.5, 41.0), "status": 1},
        "right_back_wheel": {"location": EMPTY, "status": 2},  # self-occluded: no location
        "left_back_trunk": {"location": (90.0, 20.0), "status": 3},  # occluded by another object
        "roof": EMPTY,  # not annotated at all
    }
    _, ann = one_object(tmp_path, anchors=anchors)
    (o,) = ann.objects
    assert o.error is None
    assert o.anchors == (
        ("left_front_wheel", (30.5, 41.0), 1),
        ("right_back_wheel", None, 2),
        ("left_back_trunk", (90.0, 20.0), 3),
        ("roof", None, None),
    )
    assert anchor_keypoints(o) == (("left_front_wheel", 30.5, 41.0, True), ("left_back_trunk", 90.0, 20.0, False))
    _, ann = one_object(tmp_path)
    assert ann.objects[0].anchors is None and anchor_keypoints(ann.objects[0]) is None
    _, ann = one_object(tmp_path, anchors={"nose": {"location": (1.0, 2.0, 3.0), "status": 1}})
    assert ann.objects[0].error.field == "objects(1).anchors.nose.location"
    assert "expected 2 numbers" in str(ann.objects[0].error)


def test_cad_mat_keypoints_read_per_model_and_errors_name_the_field(tmp_path):
    from nemopose.mesh import MeshFormatError, read_pascal_cad_keypoints

    mesh = asymmetric_mesh(subdivisions=1)
    path = tmp_path / "car.mat"
    kp = [{"nose": (1.0, 2.0, 3.0), "tail": (-1.0, 0.0, 0.5)}, {"tail": (-2.0, 0.0, 0.5)}]
    write_cad(None, path, "car", [mesh, mesh], keypoints=kp)
    names, per_model = read_pascal_cad_keypoints(path)
    assert names == ("nose", "tail") and per_model == kp  # the second model lacks the nose
    # a keypoint field that is not [x, y, z]
    write_cad(None, path, "car", [mesh], keypoints=[{"nose": (1.0, 2.0)}])
    with pytest.raises(MeshFormatError, match=r"car\(1\)\.nose to be \[x, y, z\]") as info:
        read_pascal_cad_keypoints(path)
    assert str(path) in str(info.value)
    # without pnames, every field but vertices and faces is a keypoint
    array = np.zeros((1, 1), dtype=[("vertices", object), ("faces", object), ("wing", object)])
    array[0, 0] = (mesh.vertices.double().numpy(), mesh.faces.numpy() + 1.0, np.array([[0.0, 1.0, 2.0]]))
    scipy.io.savemat(path, {"plane": array})
    assert read_pascal_cad_keypoints(path) == (("wing",), [{"wing": (0.0, 1.0, 2.0)}])


def test_unreadable_annotation_files_name_the_file(tmp_path):
    junk = tmp_path / "junk.mat"
    junk.write_bytes(b"not a matlab file at all" * 10)
    with pytest.raises(AnnotationError, match="junk.mat"):
        read_annotation(junk)
    truncated = tmp_path / "t.mat"
    data = one_object(tmp_path)[0].read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(AnnotationError, match="t.mat"):
        read_annotation(truncated)
    # a compressed file (as the real annotations are) with a corrupt stream: zlib's error
    compressed = tmp_path / "z.mat"
    variables = {k: v for k, v in scipy.io.loadmat(one_object(tmp_path)[0]).items() if not k.startswith("__")}
    scipy.io.savemat(compressed, variables, do_compression=True)
    assert read_annotation(compressed).filename == read_annotation(one_object(tmp_path)[0]).filename
    with pytest.raises(AnnotationError, match=r"z\.mat: cannot read the MATLAB"):
        read_annotation(corrupt_middle(compressed))
    other = tmp_path / "other.mat"
    scipy.io.savemat(other, {"something": np.ones((2, 2))})
    with pytest.raises(AnnotationError) as info:
        read_annotation(other)
    assert info.value.field == "record" and "something" in str(info.value)
    with pytest.raises(AnnotationError, match="does not exist"):
        read_annotation(tmp_path / "absent.mat")


def test_check_object_reasons():
    base = dict(index=0, class_name="car", bbox=(0.0, 0.0, 10.0, 10.0), cad_index=2)
    assert check_object(ObjectAnnotation(**base), "p", 2) == ((0.0, 0.0, 10.0, 10.0), 2)
    cases = {
        "missing_bbox": dict(base, bbox=None),
        "bad_bbox": dict(base, bbox=(5.0, 0.0, 5.0, 10.0)),
        "missing_cad_index": dict(base, cad_index=None),
        "bad_cad_index": dict(base, cad_index=3),
    }
    for reason, values in cases.items():
        with pytest.raises(Skip) as info:
            check_object(ObjectAnnotation(**values), "p", 2)
        assert info.value.reason == reason


def _obj(vp, bbox=(10.0, 20.0, 110.0, 60.0)):
    return ObjectAnnotation(
        index=0,
        class_name="car",
        bbox=bbox,
        cad_index=1,
        viewpoint={**{k: None for k in full_vp()}, **vp},
        has_viewpoint=True,
    )


def test_pascal_pose_converts_degrees_and_scales_by_distance():
    pose, fallbacks, extra = pascal_pose(_obj(full_vp()), "p", (10.0, 20.0, 110.0, 60.0))
    assert (pose.azimuth, pose.elevation, pose.theta) == pytest.approx((math.pi / 2, math.pi / 6, -math.pi / 4))
    assert pose.distance == 6.0 and pose.rate == pytest.approx(1.2) and pose.principal == (100.0, 50.0)
    assert pose.focal == 1.0 and pose.viewport == 3000.0 and fallbacks == () and extra == {}
    pose, fallbacks, _ = pascal_pose(_obj(full_vp(theta=None, focal=None, viewport=None)), "p", (0, 0, 1, 1))
    assert pose.theta == 0.0 and pose.focal == 1.0 and pose.viewport == 3000.0
    assert sorted(fallbacks) == ["focal", "theta", "viewport"]


def test_pascal_pose_skips_coarse_only_and_missing_fields():
    with pytest.raises(Skip) as info:
        pascal_pose(_obj(full_vp(distance=0.0)), "p", (0, 0, 1, 1), coarse_fallback=False)
    assert info.value.reason == "coarse_only" and info.value.field == "objects(1).viewpoint.distance"
    for name in ("azimuth", "elevation", "distance", "px", "py"):
        with pytest.raises(Skip) as info:
            pascal_pose(_obj(full_vp(**{name: None})), "p", (0, 0, 1, 1))
        assert info.value.reason == "missing_field" and info.value.field == f"objects(1).viewpoint.{name}"
    with pytest.raises(Skip) as info:
        pascal_pose(ObjectAnnotation(index=3, bbox=(0, 0, 1, 1)), "p", (0, 0, 1, 1))
    assert info.value.reason == "missing_viewpoint" and info.value.field == "objects(4).viewpoint"


def test_pascal_coarse_fallback():
    bbox = (10.0, 20.0, 110.0, 76.0)  # shorter side 56 px -> rate 224 / 56 = 4
    pose, fallbacks, extra = pascal_pose(
        _obj(full_vp(distance=0.0, azimuth_coarse=45.0, elevation_coarse=15.0)), "p", bbox
    )
    assert pose.rate == pytest.approx(4.0) and pose.principal == (60.0, 48.0)
    assert (pose.azimuth, pose.elevation, pose.theta) == pytest.approx((math.pi / 4, math.pi / 12, 0.0))
    assert pose.distance == 5.0 and pose.focal * pose.rate == pytest.approx(
        1.0
    )  # the crop's camera: distance 5, focal 1
    assert fallbacks == ("coarse_viewpoint",) and extra == {"pose_source": "coarse"}
    # with distance 0 only the coarse fields are valid: a focal or viewport of 0 there is
    # no reason to skip the object (it is where a fine fit's camera would be)
    pose, fallbacks, _ = pascal_pose(_obj(full_vp(distance=0.0, focal=0.0, viewport=0.0)), "p", bbox)
    assert pose.focal * pose.rate == pytest.approx(1.0) and pose.viewport == 3000.0
    assert set(fallbacks) == {"focal", "viewport", "coarse_viewpoint"}
    for name in ("focal", "viewport"):  # a fine fit still needs both
        with pytest.raises(Skip) as info:
            pascal_pose(_obj(full_vp(**{name: 0.0})), "p", bbox)
        assert info.value.reason == "missing_field" and info.value.field == f"objects(1).viewpoint.{name}"


def test_objectnet_pose_fallbacks():
    vp = {"azimuth_coarse": 30.0, "elevation_coarse": -10.0}
    pose, fallbacks, _ = objectnet_pose(_obj(vp, bbox=(10.0, 20.0, 50.0, 40.0)), "p", (10.0, 20.0, 50.0, 40.0))
    assert pose.azimuth == pytest.approx(math.radians(30)) and pose.elevation == pytest.approx(math.radians(-10))
    assert (pose.theta, pose.distance, pose.focal, pose.viewport, pose.rate) == (0.0, 5.0, 1.0, 2000.0, 1.0)
    assert pose.principal == (30.0, 30.0)
    assert sorted(fallbacks) == ["azimuth", "distance", "elevation", "focal", "principal", "theta", "viewport"]
    pose, fallbacks, _ = objectnet_pose(_obj(dict(full_vp(), distance=None)), "p", (0, 0, 1, 1))
    assert fallbacks == ("distance",) and pose.distance == 5.0 and pose.principal == (100.0, 50.0)
    assert pose.theta == pytest.approx(math.radians(-45))
    # distance 0: only the coarse viewpoint is valid (as in PASCAL3D+); the fine angles,
    # theta and the principal point are not used
    coarse_only = full_vp(distance=0.0, azimuth=0.0, elevation=0.0, azimuth_coarse=135.0, elevation_coarse=15.0)
    pose, fallbacks, extra = objectnet_pose(_obj(coarse_only), "p", (10.0, 20.0, 50.0, 40.0))
    assert (pose.azimuth, pose.elevation, pose.theta) == pytest.approx((math.radians(135), math.radians(15), 0.0))
    # ... and, as in PASCAL3D+, the box sets the scale: 224 px on its shorter side (20 px)
    assert pose.distance == 5.0 and pose.principal == (30.0, 30.0) and pose.rate == pytest.approx(224 / 20)
    assert pose.focal * pose.rate == pytest.approx(1.0)  # the crop's camera: distance 5, focal 1
    assert set(fallbacks) == {"distance", "principal", "coarse_viewpoint"} and extra == {"pose_source": "coarse"}
    pose, _, _ = objectnet_pose(_obj(dict(coarse_only, azimuth_coarse=None)), "p", (10.0, 20.0, 50.0, 40.0))
    assert pose.azimuth == 0.0 and pose.elevation == pytest.approx(math.radians(15))  # no coarse azimuth: the fine one
    with pytest.raises(Skip) as info:
        objectnet_pose(_obj({"elevation": 3.0}), "p", (0, 0, 1, 1))
    assert info.value.reason == "missing_field" and info.value.field == "objects(1).viewpoint.azimuth"


def _plan(principal, bbox, rate):
    pose = SourcePose(0.0, 0.0, 0.0, 5.0, 1.0, 3000.0, principal, rate)
    return CropPlan("c", "train", "x", (0,), "img", pose, bbox, 1)


def test_auto_crop_size_hand_worked():
    # Needs: widths 2 * max(50-10, 70-50) * 1 = 80 and 2 * 30 * 2 = 120; heights 2 * 25 = 50 and 2 * 12 * 2 = 48.
    plans = [_plan((50.0, 50.0), (10.0, 25.0, 70.0, 75.0), 1.0), _plan((40.0, 40.0), (10.0, 28.0, 60.0, 50.0), 2.0)]
    assert auto_crop_size(plans, quantile=1.0) == (64, 128)  # heights 50 -> 64 (the minimum), widths 120 -> 128
    assert auto_crop_size(plans, quantile=0.0) == (64, 96)  # the smallest needs: 48 -> 64, 80 -> 96
    assert auto_crop_size([]) == (256, 256)
    assert auto_crop_size([_plan((0.0, 0.0), (-3000.0, -10.0, 10.0, 10.0), 1.0)]) == (64, 1024)  # clipped


def test_published_crop_sizes_are_multiples_of_32():
    assert len(PASCAL3D_CROP_SIZES) == 12 and PASCAL3D_CROP_SIZES["car"] == (256, 672)
    assert all(h % 32 == 0 and w % 32 == 0 for h, w in PASCAL3D_CROP_SIZES.values())


def test_parse_crop_size():
    assert parse_crop_size("256x672") == (256, 672) and parse_crop_size(" 96 X 128 ") == (96, 128)
    assert parse_crop_size("32,64") == (32, 64)
    for bad in ("256", "0x10", "axb", "-1x5"):
        with pytest.raises(ValueError, match="crop size"):
            parse_crop_size(bad)


def test_prepare_warns_of_a_crop_size_nemo_cannot_train_on(tmp_path):
    from click.testing import CliRunner

    from nemopose.cli import main

    for size, warned in (("100x100", True), ("96x128", False)):
        result = CliRunner().invoke(
            main, ["prepare", "pascal3d", "--root", str(tmp_path), "--out", str(tmp_path / "o"), "--crop-size", size]
        )
        assert result.exit_code != 0  # an empty root: the warning comes first, when the option is read
        assert (f"warning: --crop-size {size} is not a multiple of 32" in result.output) == warned, result.output


class _RunsACommand:
    """Unpickled, it runs a shell command (``__reduce__``): what a crafted file can hold."""

    def __init__(self, command: str):
        self.command = command

    def __reduce__(self):
        import os

        return (os.system, (self.command,))


def test_a_crafted_occlusion_file_with_a_pickle_is_refused_and_never_unpickled(tmp_path):
    occluder = np.zeros((12, 16), dtype=bool)
    occluder[2:5, 3:9] = True
    witness = tmp_path / "it_ran"
    payload = np.array([_RunsACommand(f"touch {witness}")], dtype=object)
    crafted = tmp_path / "crafted.npz"
    np.savez(crafted, occluder_mask=occluder, mask=payload, box=np.array([0, 12, 0, 16, 12, 16], np.float32))
    with pytest.raises(OcclusionFileError, match=r"crafted\.npz, field 'mask': holds pickled Python objects") as info:
        read_occlusion_file(crafted)
    assert info.value.field == "mask" and not witness.exists()
    # a key preparation does not use is not even read
    np.savez(tmp_path / "other.npz", occluder_mask=occluder, occluder_box=payload)
    assert read_occlusion_file(tmp_path / "other.npz").object_mask is None and not witness.exists()
    # the file is a real attack: loading it as the release's own code did runs the command
    with np.load(crafted, allow_pickle=True) as data:
        data["mask"]
    assert witness.exists()


def test_read_occlusion_file(tmp_path):
    occluder = np.zeros((12, 16), dtype=bool)
    occluder[2:5, 3:9] = True
    obj = np.zeros((12, 16), dtype=bool)
    obj[4:10, 4:12] = True
    path = write_occlusion_npz(tmp_path / "a.npz", occluder, obj, source="car_imagenet/a.JPEG")
    occ = read_occlusion_file(path)
    assert np.array_equal(occ.occluder_mask, occluder) and np.array_equal(occ.object_mask, obj)
    assert occ.image_size == (12, 16) and occ.source == "car_imagenet/a.JPEG" and occ.category == "car"
    assert read_occlusion_file(write_occlusion_npz(tmp_path / "b.npz", occluder)).object_mask is None
    # a grey uint8 object mask (anti-aliased rim) is cut at half its range; 0/1 reads as is
    grey = obj.astype(np.uint8) * 255
    grey[3, 4:12] = 60  # a soft rim row above the object
    grey[0, 0] = 2  # noise
    assert np.array_equal(read_occlusion_file(write_occlusion_npz(tmp_path / "g.npz", occluder, grey)).object_mask, obj)
    assert np.array_equal(
        read_occlusion_file(write_occlusion_npz(tmp_path / "h.npz", occluder, obj.astype(np.uint8))).object_mask, obj
    )
    soft = obj * 0.9
    soft[3, 4:12] = 0.2  # a soft float mask: cut at 0.5
    assert np.array_equal(read_occlusion_file(write_occlusion_npz(tmp_path / "s.npz", occluder, soft)).object_mask, obj)
    for labels in (obj.astype(np.uint8) * 2, obj * 0.4):  # label values, a faint mask: nonzero counts
        assert np.array_equal(
            read_occlusion_file(write_occlusion_npz(tmp_path / "l.npz", occluder, labels)).object_mask, obj
        )
    np.savez(tmp_path / "c.npz", mask=obj)
    with pytest.raises(OcclusionFileError) as info:
        read_occlusion_file(tmp_path / "c.npz")
    assert info.value.field == "occluder_mask" and "c.npz" in str(info.value)
    np.savez(tmp_path / "d.npz", occluder_mask=np.zeros(5))
    with pytest.raises(OcclusionFileError, match="2-D"):
        read_occlusion_file(tmp_path / "d.npz")
    (tmp_path / "e.npz").write_bytes(b"PK\x03\x04 broken zip")
    with pytest.raises(OcclusionFileError, match="e.npz"):
        read_occlusion_file(tmp_path / "e.npz")
    # np.savez_compressed with a corrupt stream: zlib's error or a bad CRC, named
    big = np.random.default_rng(0).random((64, 64)) > 0.5
    np.savez_compressed(tmp_path / "f.npz", occluder_mask=big, mask=big)
    with pytest.raises(OcclusionFileError, match=r"f\.npz: cannot read"):
        read_occlusion_file(corrupt_middle(tmp_path / "f.npz"))


def test_box_fraction_reads_the_box_as_1_based_inclusive_pixels():
    mask = np.zeros((10, 20), dtype=bool)
    mask[:, 0] = True  # 0-based column 0 = MATLAB column 1
    assert _box_fraction(mask, (1, 1, 2, 10)) == pytest.approx(0.5)  # columns 1-2, all 10 rows
    assert _box_fraction(mask, (1, 1, 1, 5)) == pytest.approx(1.0)  # a one-pixel-wide box
    assert _box_fraction(mask, (2, 1, 20, 10)) == 0.0
    assert _box_fraction(mask, (1.4, 1, 2.6, 10)) == 0.0  # only the pixel centred at 2 is inside
    assert _box_fraction(mask, (-5, -5, 40, 40)) == pytest.approx(0.05)  # clipped to the image
    assert _box_fraction(mask, (30, 1, 40, 10)) == 0.0  # outside


def test_read_occluded_list(tmp_path):
    (tmp_path / "l.txt").write_text("n01_1.JPEG\n\n  n01_2.JPEG \nn01_3\n")
    # a line without an extension is an id (the list's own lines name <id>.JPEG)
    assert read_occluded_list(tmp_path / "l.txt") == [
        ("n01_1", "n01_1.JPEG"),
        ("n01_2", "n01_2.JPEG"),
        ("n01_3", "n01_3.JPEG"),
    ]


@pytest.mark.parametrize("line", ["../../../../home/u/n01_1.JPEG", "sub/n01_1.JPEG", "..\\n01_1.JPEG", ".."])
def test_an_occluded_list_line_that_is_a_path_is_refused_naming_file_and_line(tmp_path, line):
    # the id part alone would pass, and the image would be read from outside the release
    (tmp_path / "l.txt").write_text(f"n01_0.JPEG\n{line}\n")
    with pytest.raises(ValueError, match=r"l.txt, line 2: expected a plain image file name"):
        read_occluded_list(tmp_path / "l.txt")


def test_cad_folder_rules(tmp_path):
    mesh = asymmetric_mesh(subdivisions=1)
    write_cad(tmp_path / "ok", None, "car", [mesh, mesh])
    assert len(load_cad_folder(tmp_path / "ok")) == 2
    write_cad(tmp_path / "gap", None, "car", [mesh, mesh, mesh])
    (tmp_path / "gap" / "02.off").unlink()
    with pytest.raises(PrepareError, match="02.off is missing"):
        load_cad_folder(tmp_path / "gap")
    (tmp_path / "empty").mkdir()
    with pytest.raises(PrepareError, match="found none"):
        load_cad_folder(tmp_path / "empty")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "01.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n")
    with pytest.raises(PrepareError, match="01.off"):
        load_cad_folder(tmp_path / "bad")


def test_problem_and_summary_formatting():
    with pytest.raises(ValueError, match="unknown skip reason"):
        Problem("because", "p", "m")
    error = Problem("bad_image", "/d/a.JPEG", "cannot decode", None, "car", "train", "a").error()
    assert isinstance(error, ValueError) and str(error) == "/d/a.JPEG: car/train a: cannot decode [bad_image]"
    text = format_summary(
        {
            "car": {
                "train": {
                    "kept": 3,
                    "skipped": {"bad_image": 1, "coarse_only": 2},
                    "fallbacks": {"theta": 1},
                    "ignored": {},
                }
            }
        }
    )
    assert text == "car/train: 3 kept; skipped 3 (bad_image 1, coarse_only 2); fallbacks 1 (theta 1)"


def test_objectnet_first_object_mode_takes_the_first_usable_object(tmp_path):
    from nemopose.data.prepare.objectnet3d import ObjectNetTask

    vp = full_vp(viewport=2000.0)
    objects = [
        pascal_object("pen", (10.0, 20.0, 50.0, 40.0), EMPTY, vp),  # no cad_index: skipped
        pascal_object("pen", (60.0, 20.0, 90.0, 40.0), 1, vp),
        pascal_object("pen", (60.0, 50.0, 90.0, 70.0), 1, vp),  # a further object
    ]
    write_record(tmp_path / "Annotations" / "n1.mat", "n1.JPEG", (120, 160), objects)
    batch = ObjectNetTask(str(tmp_path), "test", "n1", 0, (("pen", 1),), objects="first").run()
    assert [(p.id, p.order) for p in batch.plans] == [("n1", (0, 1))]  # the second object stands in
    assert [(p.reason, p.field) for p in batch.problems] == [("missing_cad_index", "objects(1).cad_index")]
    assert batch.ignored == [("pen", "test", "further_object")]


def test_image_size_from_a_voc_style_size_struct(tmp_path):
    record = {
        "filename": "a.JPEG",
        "size": {"width": 160.0, "height": 120.0, "depth": 3.0},
        "objects": struct_array([pascal_object("car", (1.0, 2.0, 3.0, 4.0), 1, full_vp())]),
    }
    scipy.io.savemat(tmp_path / "a.mat", {"record": record})
    assert read_annotation(tmp_path / "a.mat").image_size == (120, 160)  # (H, W)
