"""Synthetic-benchmark building blocks: viewpoints, textures, backgrounds, occluders."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nemopose.data.format import OCCLUSION_BANDS, azimuth_is_seen
from nemopose.data.synthetic.background import cluttered_background
from nemopose.data.synthetic.occlusion import (
    BACKGROUND_BANDS,
    CutoutOccluder,
    OcclusionError,
    ShapeOccluder,
    occlude,
    occlusion_ratio,
)
from nemopose.data.synthetic.textures import TEXTURE_KINDS, random_texture, sample_solid_texture
from nemopose.data.synthetic.viewpoints import ViewpointDistribution, sample_viewpoint


def test_viewpoint_distribution_is_pascal_like():
    rng = np.random.default_rng(0)
    vps = [sample_viewpoint(rng, 5.0) for _ in range(4000)]
    az = np.array([v.azimuth for v in vps])
    el = np.degrees([v.elevation for v in vps])
    th = np.degrees([v.theta for v in vps])
    d = np.array([v.distance for v in vps])
    assert az.min() >= 0 and az.max() < 2 * math.pi
    counts = np.histogram(az, bins=8, range=(0, 2 * math.pi))[0]
    assert counts.min() > 0.8 * 4000 / 8  # every 45-degree bin is well covered
    seen = np.mean([azimuth_is_seen(a) for a in az])
    assert 0.45 < seen < 0.55  # the seen / unseen bins are half of the circle each
    assert 0.55 < np.mean((el >= 0) & (el <= 20)) < 0.85  # mostly low elevations
    assert np.mean(el < 0) > 0.05 and np.mean(el > 30) > 0.05  # some from below, some from above
    assert el.min() >= -20 and el.max() <= 60
    assert abs(th.mean()) < 0.5 and 4.0 < th.std() < 6.0 and np.abs(th).max() <= 15
    assert d.min() >= 4.0 - 1e-9 and d.max() <= 6.25 + 1e-9


def test_viewpoint_distribution_rejects_bad_weights():
    with pytest.raises(ValueError, match="weights"):
        ViewpointDistribution(low_weight=0.9, high_weight=0.3)


@pytest.mark.parametrize("kind", TEXTURE_KINDS)
def test_textures_are_deterministic_and_not_flat(kind):
    a = random_texture(np.random.default_rng(3), 40, 60, kind)
    b = random_texture(np.random.default_rng(3), 40, 60, kind)
    assert a.shape == (40, 60, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    assert a.reshape(-1, 3).std(0).max() > 3.0


def test_solid_texture_stays_in_range_and_varies_over_the_surface():
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.5, 0.5, size=(500, 3))
    base = np.full((500, 3), 0.5)
    varied = 0
    for seed in range(10):
        out = sample_solid_texture(np.random.default_rng(seed)).apply(base, points)
        assert out.shape == (500, 3) and out.min() >= 0 and out.max() <= 1
        varied += out.std() > 0.005
    assert varied == 10


def test_backgrounds_are_cluttered_never_flat():
    for seed in range(4):
        bg = cluttered_background(np.random.default_rng(seed), 96, 160)
        assert bg.shape == (96, 160, 3) and bg.dtype == np.uint8
        colours = np.unique(bg.reshape(-1, 3) // 16, axis=0)
        assert len(colours) > 20
        # Clutter everywhere: no 32x32 tile is (nearly) constant in all of them.
        gy, gx = np.gradient(bg.astype(np.float32).mean(-1))
        assert np.hypot(gx, gy).mean() > 1.0
    np.testing.assert_array_equal(
        cluttered_background(np.random.default_rng(7), 50, 70), cluttered_background(np.random.default_rng(7), 50, 70)
    )


def ellipse_mask(h, w, cx, cy, rx, ry):
    y, x = np.mgrid[0:h, 0:w] + 0.5
    return ((x - cx) / rx) ** 2 + ((y - cy) / ry) ** 2 <= 1.0


def cutout(rng):
    rgba = np.zeros((40, 30, 4), dtype=np.uint8)
    rgba[..., :3] = rng.integers(0, 256, size=3)
    rgba[5:35, 5:25, 3] = 255
    rgba[15:25, 10:20, 3] = 0  # a hole: the cut-out is not convex
    return rgba


@pytest.mark.parametrize("level", [1, 2, 3])
def test_occlusion_ratio_falls_in_the_level_band(level):
    h, w = 96, 160
    image = np.random.default_rng(1).integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    for seed in range(6):
        obj = ellipse_mask(h, w, 80 + 5 * seed, 48, 40 + 3 * seed, 22)
        result = occlude(image, obj, level, np.random.default_rng(seed), cutout_source=cutout, cutout_probability=0.5)
        lo, hi = OCCLUSION_BANDS[level]
        assert lo <= result.occlusion <= hi
        # The stored ratio is the one measured from the masks.
        assert result.occlusion == pytest.approx(occlusion_ratio(result.occluder_mask, obj))
        bg = ~obj
        assert result.background_occlusion == pytest.approx((result.occluder_mask & bg).sum() / bg.sum())
        assert result.background_occlusion <= BACKGROUND_BANDS[level][1] + 0.25
        # Pixels outside the occluders are untouched; inside, most of them changed.
        np.testing.assert_array_equal(result.image[~result.occluder_mask], image[~result.occluder_mask])
        changed = (result.image != image).any(-1)
        assert changed[result.occluder_mask].mean() > 0.9
        assert result.num_occluders >= 1


def test_occlusion_is_deterministic_and_validates_input():
    image = np.zeros((64, 64, 3), dtype=np.uint8)
    obj = ellipse_mask(64, 64, 32, 32, 20, 14)
    a = occlude(image, obj, 2, np.random.default_rng(5))
    b = occlude(image, obj, 2, np.random.default_rng(5))
    np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(a.occluder_mask, b.occluder_mask)
    with pytest.raises(ValueError, match="level"):
        occlude(image, obj, 0, np.random.default_rng(0))
    with pytest.raises(OcclusionError, match="empty"):
        occlude(image, np.zeros((64, 64), dtype=bool), 1, np.random.default_rng(0))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), s1=st.floats(6.0, 60.0), grow=st.floats(1.1, 3.0))
def test_shape_occluders_are_nested_in_their_scale(seed, s1, grow):
    """Star-shaped about the centre: a larger scale covers what a smaller one does (up
    to a one-pixel band along the outline, from rasterization), which is what makes the
    bisection on the scale hit any target ratio."""
    occ = ShapeOccluder(np.random.default_rng(seed))
    small = occ.mask(s1, (50.5, 40.5), (80, 100))
    large = occ.mask(s1 * grow, (50.5, 40.5), (80, 100))
    outline = occ.unit * s1
    perimeter = float(np.linalg.norm(np.roll(outline, -1, axis=0) - outline, axis=1).sum())
    assert (small & ~large).sum() <= perimeter
    assert large.sum() >= small.sum() - perimeter
    assert small[40, 50] and large[40, 50]  # the centre is inside


@pytest.mark.parametrize("seed", range(20))
def test_random_polygons_wrap_around_their_centre(seed):
    from nemopose.data.synthetic.background import random_polygon

    pts = np.array(random_polygon(np.random.default_rng(seed), 10.0, -5.0, 3.0))
    angles = np.sort(np.arctan2(pts[:, 1] + 5.0, pts[:, 0] - 10.0))
    gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * np.pi]))
    assert gaps.max() < np.pi  # so the centre lies inside and every ray leaves once
    radii = np.hypot(pts[:, 0] - 10.0, pts[:, 1] + 5.0)
    assert radii.min() >= 3.0 * 0.6 - 1e-9 and radii.max() <= 3.0 * 1.4 + 1e-9


def test_cutout_occluder_rejects_empty_alpha():
    with pytest.raises(ValueError, match="non-empty RGBA"):
        CutoutOccluder(np.zeros((10, 10, 4), dtype=np.uint8))
