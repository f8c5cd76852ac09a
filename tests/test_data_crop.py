"""The PASCAL3D+ crop rule: rate, centring on the principal point, padding, exact geometry."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nemopose.data.crop import (
    CropWindow,
    apply_crop,
    crop_mask,
    crop_object,
    crop_window,
    resize_rate,
)
from nemopose.geometry import PascalCamera


def test_resize_rate_is_distance_over_five_with_box_fallback():
    assert resize_rate(5.0) == 1.0
    assert resize_rate(7.5) == pytest.approx(1.5)
    # distance <= 0: the shorter box side becomes 224 pixels.
    assert resize_rate(0.0, [10, 20, 122, 76]) == pytest.approx(224 / 56)
    assert resize_rate(-1.0, [0, 0, 448, 1000]) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="no object box"):
        resize_rate(0.0)
    with pytest.raises(ValueError, match="no positive side"):
        resize_rate(0.0, [5, 5, 5, 9])


def test_rate_one_integer_principal_is_a_plain_slice():
    # Hand-worked: 10x12 image, principal (5, 4), crop 4x6 -> top-left corner (2, 2).
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, size=(10, 12, 3), dtype=np.uint8)
    window = crop_window((10, 12), (5.0, 4.0), 1.0, (4, 6))
    assert window.origin == (2.0, 2.0)
    assert window.principal_crop == (3.0, 2.0)
    np.testing.assert_array_equal(apply_crop(image, window), image[2:6, 2:8])


def test_zero_padding_where_the_crop_leaves_the_image():
    image = np.full((20, 30, 3), 200, dtype=np.uint8)
    # Principal point near the top-left corner: the crop's left/top parts are padding.
    window = crop_window((20, 30), (2.0, 3.0), 2.0, (16, 16))  # origin (4-8, 6-8) = (-4, -2)
    out = apply_crop(image, window)
    assert window.valid_region() == (4, 2, 16, 16)
    assert (out[:, :4] == 0).all() and (out[:2, :] == 0).all()
    assert (out[2:, 4:] == 200).all()
    # Entirely outside: all padding.
    far = crop_window((20, 30), (500.0, 500.0), 1.0, (8, 8))
    assert (apply_crop(image, far) == 0).all()


@settings(max_examples=25, deadline=None)
@given(
    rate=st.floats(0.4, 2.5),
    px=st.floats(30.0, 90.0),
    py=st.floats(25.0, 55.0),
    dx=st.floats(-12.0, 12.0),
    dy=st.floats(-8.0, 8.0),
)
def test_a_blob_lands_where_to_crop_says(rate, px, py, dx, dy):
    """Oracle: the intensity centroid of a smooth blob follows ``x * rate - origin``."""
    h, w = 80, 120
    cx, cy = px + dx, py + dy
    y, x = np.mgrid[0:h, 0:w] + 0.5  # pixel centres
    sigma = 4.0
    blob = 255.0 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma**2))
    image = np.clip(blob + 0.5, 0, 255).astype(np.uint8)
    window = crop_window((h, w), (px, py), rate, (128, 160))
    out = apply_crop(image, window).astype(np.float64)
    cy_crop, cx_crop = np.mgrid[0:128, 0:160] + 0.5
    total = out.sum()
    measured = np.array([(out * cx_crop).sum() / total, (out * cy_crop).sum() / total])
    expected = window.to_crop([cx, cy])
    # The principal point itself lands at the crop centre.
    np.testing.assert_allclose(window.to_crop([px, py]), [80.0, 64.0], atol=1e-9)
    np.testing.assert_allclose(measured, expected, atol=0.12 + 0.05 / rate)


def test_crop_camera_projects_like_the_cropped_original():
    """Original camera + crop == camera with principal (W/2, H/2) and focal * rate."""
    points = torch.tensor([[0.3, -0.2, 0.1], [-0.4, 0.25, -0.15], [0.0, 0.0, 0.0]], dtype=torch.float64)
    pose = dict(
        azimuth=torch.tensor([0.7], dtype=torch.float64),
        elevation=torch.tensor([0.2], dtype=torch.float64),
        theta=torch.tensor([-0.1], dtype=torch.float64),
        distance=torch.tensor([6.5], dtype=torch.float64),
    )
    original = PascalCamera(
        **pose, principal=torch.tensor([[210.0, 140.0]], dtype=torch.float64), focal=1.0, viewport=3000.0
    )
    rate = resize_rate(6.5)
    window = crop_window((300, 420), (210.0, 140.0), rate, (256, 672))
    cropped = PascalCamera(
        **pose,
        principal=torch.tensor([window.principal_crop], dtype=torch.float64),
        focal=window.crop_focal(1.0),
        viewport=3000.0,
    )
    expected = window.to_crop(original.to_pixels(points)[0, :, :2].numpy())
    np.testing.assert_allclose(cropped.to_pixels(points)[0, :, :2].numpy(), expected, atol=1e-9)


def test_crop_object_returns_the_annotation_in_crop_pixels():
    image = np.zeros((100, 200, 3), dtype=np.uint8)
    image[40:60, 80:120] = 255
    result = crop_object(image, (100.0, 50.0), distance=10.0, crop_size=(64, 128), focal=1.0, box=[80, 40, 120, 60])
    assert result.window.rate == 2.0
    assert result.principal == (64.0, 32.0)
    assert result.focal == 2.0
    # Box: (80, 40) * 2 - (200 - 64, 100 - 32) = (24, 12); (120, 60) * 2 - (136, 68) = (104, 52).
    assert result.box == pytest.approx((24.0, 12.0, 104.0, 52.0))
    assert result.image.shape == (64, 128, 3)
    assert (result.image[20:44, 32:96] == 255).all()
    assert (result.image[:8] == 0).all() and (result.image[:, :20] == 0).all()


def test_mask_crop_keeps_area_in_proportion():
    mask = np.zeros((100, 100), dtype=bool)
    mask[20:60, 30:70] = True  # 40 x 40
    window = crop_window((100, 100), (50.0, 40.0), 0.5, (40, 40))
    out = crop_mask(mask, window)
    assert out.dtype == bool and out.shape == (40, 40)
    assert abs(int(out.sum()) - 400) <= 40  # 20 x 20 after halving, edges may round
    ys, xs = np.nonzero(out)
    np.testing.assert_allclose([xs.mean() + 0.5, ys.mean() + 0.5], window.to_crop([50.0, 40.0]), atol=0.6)


def test_bad_inputs_are_rejected_with_a_clear_message():
    with pytest.raises(ValueError, match="positive"):
        crop_window((10, 10), (5, 5), 0.0, (4, 4))
    with pytest.raises(ValueError, match="finite"):
        crop_window((10, 10), (math.nan, 5), 1.0, (4, 4))
    window = crop_window((10, 10), (5, 5), 1.0, (4, 4))
    with pytest.raises(ValueError, match="made for 10x10"):
        apply_crop(np.zeros((12, 10, 3), dtype=np.uint8), window)
    with pytest.raises(ValueError, match="uint8"):
        apply_crop(np.zeros((10, 10, 3), dtype=np.float32), window)
    assert isinstance(window, CropWindow)
