"""The synthetic benchmark's semantic keypoints: on each shape's surface, mirrored left /
right, moved with the instance, projected with z-buffer visibility, stored in the data."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from nemopose.data import PreparedDataset, read_records
from nemopose.data.keypoints import read_category_keypoints
from nemopose.data.synthetic.generate import SynthConfig, benchmark_instance, generate_synthetic
from nemopose.data.synthetic.keypoints import category_keypoints, project_keypoints
from nemopose.data.synthetic.shapes import CATEGORIES, sample_instance, subtype_mesh
from nemopose.geometry import PascalCamera

ALL_SUBTYPES = [(c, s) for c, spec in CATEGORIES.items() for s in range(1, spec.num_subtypes + 1)]


def surface_distance(points: np.ndarray, verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(K,) exact distance of each point to the nearest triangle (plane inside, else an edge)."""
    a, b, c = (verts[faces[:, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    nn = np.maximum((n * n).sum(1), 1e-30)
    out = []
    for p in points:
        q = p - ((p - a) * n).sum(1, keepdims=True) / nn[:, None] * n  # projection on each plane
        inside = np.ones(len(a), dtype=bool)
        for u, v in ((a, b), (b, c), (c, a)):
            inside &= (np.cross(v - u, q - u) * n).sum(1) >= 0
        d = np.where(inside, np.linalg.norm(p - q, axis=1), np.inf)
        for u, v in ((a, b), (b, c), (c, a)):
            e = v - u
            t = np.clip(((p - u) * e).sum(1) / np.maximum((e * e).sum(1), 1e-30), 0, 1)
            d = np.minimum(d, np.linalg.norm(p - (u + t[:, None] * e), axis=1))
        out.append(d.min())
    return np.array(out)


def test_surface_distance_by_hand():
    verts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    faces = np.array([[0, 1, 2]])
    d = surface_distance(np.array([[0.2, 0.2, 0.5], [2.0, 0, 0], [-1.0, -1.0, 0]]), verts, faces)
    assert np.allclose(d, [0.5, 1.0, math.sqrt(2)])


def test_every_category_names_8_to_16_keypoints():
    for name, spec in CATEGORIES.items():
        assert 8 <= len(spec.keypoint_names) <= 16, name
        assert len(set(spec.keypoint_names)) == len(spec.keypoint_names)


@pytest.mark.parametrize("category,subtype", ALL_SUBTYPES)
def test_keypoints_lie_on_the_surface_of_prototypes_and_instances(category, subtype):
    rng = np.random.default_rng(subtype)
    for inst in (subtype_mesh(category, subtype), sample_instance(category, subtype, rng)):
        names = list(inst.keypoints)
        assert len(names) >= 6 and names == [n for n in CATEGORIES[category].keypoint_names if n in names]
        verts, faces = inst.mesh.vertices.double().numpy(), inst.mesh.faces.numpy()
        points = np.stack([inst.keypoints[n] for n in names])
        diagonal = np.linalg.norm(verts.max(0) - verts.min(0))
        assert surface_distance(points, verts, faces).max() < 0.005 * diagonal


@pytest.mark.parametrize("category", ["car", "aeroplane", "chair", "bottle"])
def test_left_and_right_keypoints_mirror_each_other(category):
    for subtype in range(1, CATEGORIES[category].num_subtypes + 1):
        kp = subtype_mesh(category, subtype).keypoints
        pairs = [(n, n.replace("left", "right")) for n in kp if "left" in n]
        assert pairs or category == "bottle"
        for left, right in pairs:
            assert kp[left][0] > 0  # CAD +X is the object's own left
            assert np.allclose(kp[left] * [-1, 1, 1], kp[right], atol=1e-9), (subtype, left)


def test_benchmark_instances_scale_their_keypoints_with_the_mesh():
    inst = subtype_mesh("aeroplane", 1)
    scaled = benchmark_instance(inst, "aeroplane")
    factor = float(scaled.mesh.vertices.abs().max() / inst.mesh.vertices.abs().max())
    assert factor != pytest.approx(1.0)
    for name, q in inst.keypoints.items():
        assert np.allclose(scaled.keypoints[name], q * factor, rtol=1e-6)


def side_camera(azimuth: float, elevation: float = 0.0, size=(256, 672)) -> PascalCamera:
    t = lambda v: torch.tensor([float(v)], dtype=torch.float64)  # noqa: E731
    return PascalCamera(
        azimuth=t(azimuth),
        elevation=t(elevation),
        theta=t(0.0),
        distance=t(5.0),
        principal=torch.tensor([[size[1] / 2, size[0] / 2]], dtype=torch.float64),
        focal=t(1.0),
        viewport=t(3000.0),
    )


def test_visibility_comes_from_the_z_buffer():
    car = benchmark_instance(subtype_mesh("car", 1), "car")
    seen = lambda az, el=0.0: {k.name for k in project_keypoints(car, side_camera(az, el), (256, 672)) if k.visible}  # noqa: E731
    left = seen(math.pi / 2)  # the camera on CAD +X: the car's left side
    assert {"left_front_wheel", "left_back_wheel"} <= left and not {"right_front_wheel", "right_back_wheel"} & left
    front = seen(0.0, 0.2)
    assert {"left_front_light", "right_front_light", "upper_left_windshield"} <= front
    assert not {"left_back_light", "right_back_light"} & front
    back = seen(math.pi, 0.2)
    assert {"left_back_light", "right_back_light"} <= back and not {"left_front_light"} & back
    # the projection is the camera's: the same pixels as PascalCamera.to_pixels
    kp = project_keypoints(car, side_camera(0.3), (256, 672))
    pix = side_camera(0.3).to_pixels(torch.from_numpy(np.stack([car.keypoints[k.name] for k in kp])))[0]
    assert np.allclose([[k.x, k.y] for k in kp], pix[:, :2].numpy())
    # outside the crop a keypoint is never visible
    tiny = project_keypoints(car, side_camera(math.pi / 2, size=(256, 8)), (256, 8))
    assert all(not k.visible for k in tiny if not 0 <= k.x < 8)


def test_the_benchmark_stores_keypoints_of_each_subtype_and_image(tmp_path):
    out = tmp_path / "synth"
    config = SynthConfig(categories=("car",), n_train=3, n_test=2, seed=3, image_scale=0.25, cuboid_vertices=60)
    generate_synthetic(out, config, workers=1, progress=False)
    stored = read_category_keypoints(out, "car", CATEGORIES["car"].num_subtypes)
    assert stored == category_keypoints("car") and stored.names == CATEGORIES["car"].keypoint_names
    test = read_records(out / "car" / "test" / "records.jsonl")
    for level in (1, 2, 3):  # the occluded copies share the clean image's keypoints, like its pose
        assert [r.keypoints for r in read_records(out / "car" / f"test_L{level}" / "records.jsonl")] == [
            r.keypoints for r in test
        ]
    ds = PreparedDataset(out, "car", "train", mesh_type=None, keypoints=True)
    near = total = 0
    for k in range(len(ds)):
        s = ds[k]
        assert s["keypoints_has_3d"].all() and s["keypoints_visible"].any()
        mask = s["object_mask"]
        for x, y in s["keypoints_2d"][s["keypoints_visible"]].tolist():  # visible keypoints lie on the object
            i, j = int(y), int(x)
            near += bool(mask[max(i - 1, 0) : i + 2, max(j - 1, 0) : j + 2].any())
            total += 1
    assert total >= 12 and near == total
    # a log written before keypoints existed: its images are made again, the same bytes, now with keypoints
    images = {p: p.read_bytes() for p in (out / "car").rglob("*.jpg")}
    log = out / "car" / ".synth_progress.jsonl"
    entries = [json.loads(line) for line in log.read_text().splitlines()]
    for entry in entries:
        for record in entry["records"].values():
            record.pop("keypoints")
    log.write_text("".join(json.dumps(e) + "\n" for e in entries))
    generate_synthetic(out, config, workers=1, progress=False)
    assert {p: p.read_bytes() for p in images} == images
    assert read_records(out / "car" / "test" / "records.jsonl") == test
