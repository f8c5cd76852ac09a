"""Rendering of synthetic instances and the prepared sample: masks, pose and scale agree."""

import math

import numpy as np
import pytest
import torch

from nemopose.data.crop import REFERENCE_DISTANCE
from nemopose.data.synthetic.generate import (
    SynthConfig,
    benchmark_instance,
    cad_scale,
    crop_size_for,
    image_rng,
    render_cutout,
    synthesize_sample,
)
from nemopose.data.synthetic.shading import Light, render_instance
from nemopose.data.synthetic.shapes import CATEGORIES, sample_instance, subtype_mesh, view_fill
from nemopose.geometry import PascalCamera
from nemopose.render import rasterize_mesh


def iou(a, b):
    return float((a & b).sum()) / max(float((a | b).sum()), 1.0)


def front_camera(size=(96, 128), distance=5.0, viewport=300.0):
    H, W = size
    return PascalCamera(
        azimuth=torch.tensor([0.6], dtype=torch.float64),
        elevation=torch.tensor([0.2], dtype=torch.float64),
        theta=torch.tensor([0.05], dtype=torch.float64),
        distance=torch.tensor([distance], dtype=torch.float64),
        principal=torch.tensor([[W / 2, H / 2]], dtype=torch.float64),
        focal=1.0,
        viewport=viewport,
    )


def light(direction, specular=0.0):
    d = np.asarray(direction, dtype=np.float64)
    return Light(
        direction=d / np.linalg.norm(d), color=np.ones(3), ambient=0.2, diffuse=0.8, specular=specular, shininess=20.0
    )


def test_render_instance_mask_is_the_rasterizer_coverage_and_light_matters():
    inst = subtype_mesh("chair", 1)
    cam = front_camera()
    lit = render_instance(inst, cam, (96, 128), light([0.0, 0.3, 1.0]))
    frags = rasterize_mesh(inst.mesh.vertices.double(), inst.mesh.faces, cam, (96, 128))
    assert np.array_equal(lit.mask, frags.mask[0].numpy()) and lit.mask.sum() > 200
    assert lit.rgb.dtype == np.float32 and lit.rgb.min() >= 0 and lit.rgb.max() <= 1
    assert not lit.rgb[~lit.mask].any()
    # Light from behind the object (away from the camera): only the ambient term remains.
    dark = render_instance(inst, cam, (96, 128), light([0.0, 0.0, -1.0]))
    assert dark.rgb[dark.mask].mean() < 0.6 * lit.rgb[lit.mask].mean()


def test_benchmark_prototypes_fit_the_crop_at_the_reference_distance():
    """The PASCAL3D+ crop shows objects as at distance 5; scaled by ``cad_scale`` the
    prototypes span most of the crop there, and stay inside it."""
    az = torch.linspace(0, 2 * math.pi, 13)[:-1]
    zeros = torch.zeros_like(az)
    for name, spec in CATEGORIES.items():
        verts = benchmark_instance(subtype_mesh(name, 1), name).mesh.vertices
        fill = view_fill(verts, spec, az, zeros, zeros, distance=REFERENCE_DISTANCE).amax(-1)
        assert float(fill.max()) <= spec.max_fill + 0.02, name
        assert float(fill.max()) >= 0.5, name
        assert cad_scale(name) == pytest.approx(REFERENCE_DISTANCE / spec.init_distance)


@pytest.mark.parametrize("category,image_scale", [("car", 1.0), ("chair", 1.0), ("car", 0.5), ("chair", 0.5)])
def test_annotation_reprojects_the_rendered_instance_onto_the_mask(category, image_scale):
    config = SynthConfig(image_scale=image_scale)
    sample = synthesize_sample(category, image_rng(3, category, "train", 0), config)
    H, W = crop_size_for(CATEGORIES[category], image_scale)
    if image_scale != 1.0:
        assert (H, W) != tuple(CATEGORIES[category].crop_size) and H % 32 == 0 and W % 32 == 0
        assert sample.viewport == pytest.approx(3000 * image_scale)
    assert sample.image.shape == (H, W, 3) and sample.object_mask.shape == (H, W)
    assert sample.principal == (W / 2, H / 2)
    assert sample.focal == pytest.approx(sample.rate) and sample.rate == pytest.approx(sample.viewpoint.distance / 5)
    frags = rasterize_mesh(sample.instance.mesh.vertices.double(), sample.instance.mesh.faces, sample.camera(), (H, W))
    projected = frags.mask[0].numpy()
    assert iou(projected, sample.object_mask) > 0.95
    # The box is the object's tight box (mapped from the original image).
    ys, xs = np.nonzero(projected)
    inside = (xs.min() > 0) and (ys.min() > 0) and (xs.max() < W - 1) and (ys.max() < H - 1)
    if inside:
        np.testing.assert_allclose(sample.box, [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], atol=1.5)
    # The object's pixels differ from the background (it is actually drawn there).
    assert sample.image[sample.object_mask].std() > 3


def test_explicit_instance_and_determinism():
    inst = benchmark_instance(sample_instance("bottle", 2, np.random.default_rng(0)), "bottle")
    a = synthesize_sample("bottle", image_rng(0, "bottle", "test", 4), instance=inst, cad_index=2)
    b = synthesize_sample("bottle", image_rng(0, "bottle", "test", 4), instance=inst, cad_index=2)
    np.testing.assert_array_equal(a.image, b.image)
    assert a.viewpoint == b.viewpoint and a.cad_index == 2
    c = synthesize_sample("bottle", image_rng(0, "bottle", "test", 5), instance=inst, cad_index=2)
    assert not np.array_equal(a.image, c.image)
    with pytest.raises(ValueError, match="cad_index"):
        synthesize_sample("bottle", image_rng(0, "bottle", "test", 4), instance=inst)


def test_cutouts_are_object_shaped_rgba():
    rgba = render_cutout(np.random.default_rng(0), ["car", "chair"], size=64)
    assert rgba.shape == (64, 64, 4) and rgba.dtype == np.uint8
    alpha = rgba[..., 3] > 0
    assert 0.05 < alpha.mean() < 0.9
    assert not alpha[0].any() and not alpha[-1].any()  # fits inside its patch


@pytest.mark.parametrize("seed", range(6))
def test_synthesizing_only_the_crop_footprint_gives_the_same_crop(seed):
    """The generator renders only the part of the original image the crop reads: cropping
    that part must give the crop of the whole original."""
    from nemopose.data.crop import apply_crop, crop_window
    from nemopose.data.synthetic.generate import _footprint

    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(60, 200)), int(rng.integers(60, 200))
    image = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    rate = float(rng.uniform(0.4, 2.0))
    principal = (float(rng.uniform(0.2, 0.8) * w), float(rng.uniform(0.2, 0.8) * h))
    crop_size = (int(rng.integers(20, 90)), int(rng.integers(20, 90)))
    full = crop_window((h, w), principal, rate, crop_size)
    x0, y0, x1, y1 = _footprint(full)
    sub = crop_window((y1 - y0, x1 - x0), (principal[0] - x0, principal[1] - y0), rate, crop_size)
    assert sub.valid_region() == full.valid_region()
    a = apply_crop(image[y0:y1, x0:x1], sub).astype(int)
    b = apply_crop(image, full).astype(int)
    # Equal up to the rounding of the filter weights (the source offsets differ).
    assert np.abs(a - b).max() <= 1
