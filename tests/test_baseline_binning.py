"""Angle bins of the classification baselines: round trips, wrap-around, soft refinement."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from nemopose.baseline.binning import AngleBins, PoseBins, wrap_angle
from nemopose.eval.metrics import pose_errors

DEG = math.pi / 180


def circular_distance(a, b):
    d = torch.remainder(torch.as_tensor(a, dtype=torch.float64) - b, 2 * math.pi)
    return torch.minimum(d, 2 * math.pi - d)


BINS = PoseBins.default()


def test_default_bins_are_15_degrees_with_documented_centres():
    assert BINS.counts == (24, 12, 24)
    for _, bins in BINS.items():
        assert bins.width == pytest.approx(15 * DEG)
    az = BINS.azimuth.centres() / DEG
    assert az[:3].tolist() == pytest.approx([0, 15, 30]) and az[-1] == pytest.approx(345)
    el = BINS.elevation.centres() / DEG
    assert el[0] == pytest.approx(-82.5) and el[-1] == pytest.approx(82.5)
    th = BINS.theta.centres() / DEG
    assert th[0] == pytest.approx(0) and th[12] == pytest.approx(180) and th[13] == pytest.approx(-165)


def test_centres_are_in_the_geometry_ranges():
    az, el, th = BINS.azimuth.centres(), BINS.elevation.centres(), BINS.theta.centres()
    assert ((az >= 0) & (az < 2 * math.pi)).all()
    assert ((el > -math.pi / 2) & (el < math.pi / 2)).all()
    assert ((th > -math.pi) & (th <= math.pi)).all()


def test_hand_worked_bin_indices_and_wrap_around():
    az = BINS.azimuth
    cases = {
        0.0: 0,
        7.4: 0,
        7.6: 1,
        22.4: 1,
        352.6: 0,
        352.4: 23,
        359.99: 0,
        360.0: 0,
        -0.01: 0,
        -7.6: 23,
        720.0 + 16: 1,
    }
    for deg, k in cases.items():
        assert int(az.index(torch.tensor(deg * DEG))) == k, deg
    th = BINS.theta
    for deg, k in {0.0: 0, -7.4: 0, 180.0: 12, -180.0: 12, -172.4: 13, -7.6: 23}.items():
        assert int(th.index(torch.tensor(deg * DEG))) == k, deg
    el = BINS.elevation
    for deg, k in {-90.0: 0, -75.01: 0, -74.99: 1, 0.0: 6, -0.01: 5, 89.9: 11, 90.0: 11, 120.0: 11, -100.0: 0}.items():
        assert int(el.index(torch.tensor(deg * DEG))) == k, deg


@settings(max_examples=200, deadline=None)
@given(
    angle=st.floats(-20.0, 20.0, allow_nan=False),
    count=st.integers(1, 72),
    wrap=st.sampled_from(["0,2pi", "-pi,pi"]),
)
def test_circular_round_trip_lands_within_half_a_bin(angle, count, wrap):
    bins = AngleBins(count, circular=True, wrap=wrap)
    k = bins.index(torch.tensor(angle))
    assert 0 <= int(k) < count
    centre = bins.centre(k)
    assert float(circular_distance(angle, centre)) <= bins.width / 2 + 1e-9
    # the centre is its own bin, and lies in the requested range
    assert int(bins.index(centre)) == int(k)
    lo = 0.0 if wrap == "0,2pi" else -math.pi
    assert (lo <= float(centre) < lo + 2 * math.pi) if wrap == "0,2pi" else (lo < float(centre) <= lo + 2 * math.pi)


@settings(max_examples=200, deadline=None)
@given(angle=st.floats(-math.pi / 2, math.pi / 2), count=st.integers(1, 36))
def test_linear_round_trip_lands_within_half_a_bin(angle, count):
    bins = AngleBins(count, circular=False, low=-math.pi / 2, high=math.pi / 2)
    k = bins.index(torch.tensor(angle))
    assert abs(float(bins.centre(k)) - angle) <= bins.width / 2 + 1e-9
    assert int(bins.index(bins.centre(k))) == int(k)


def test_wrap_angle_ranges_and_edges():
    x = torch.tensor([-1e-20, 0.0, math.pi, -math.pi, 2 * math.pi, 3 * math.pi, -3 * math.pi, 7.0], dtype=torch.float64)
    a = wrap_angle(x, "0,2pi")
    assert ((a >= 0) & (a < 2 * math.pi)).all()
    t = wrap_angle(x, "-pi,pi")
    assert ((t > -math.pi) & (t <= math.pi)).all()
    assert t[2] == pytest.approx(math.pi) and t[3] == pytest.approx(math.pi)
    assert float(circular_distance(a, x).max()) < 1e-12 and float(circular_distance(t, x).max()) < 1e-12


def one_hot_logits(count, k, scale=50.0):
    logits = torch.zeros(1, count)
    logits[0, k] = scale
    return logits


def test_decode_none_gives_the_argmax_centre():
    logits = torch.tensor([[0.1, 3.0, 0.2, -1.0]])
    bins = AngleBins(4, circular=True)
    assert float(bins.decode(logits, "none")[0]) == pytest.approx(math.pi / 2)


def test_soft_refinement_hand_worked():
    bins = AngleBins(24, circular=True)
    w = bins.width
    # probabilities over the neighbourhood of bin 5: p4 = 0.2, p5 = 0.5, p6 = 0.3 (rest ~0)
    probs = torch.full((1, 24), 1e-12, dtype=torch.float64)
    probs[0, 4], probs[0, 5], probs[0, 6] = 0.2, 0.5, 0.3
    logits = probs.log()
    expected = 5 * w + w * (0.3 - 0.2) / 1.0
    assert float(bins.decode(logits, "soft")[0]) == pytest.approx(expected, abs=1e-9)
    # equal neighbours: the centre
    probs[0, 4] = probs[0, 6] = 0.25
    assert float(bins.decode(probs.log(), "soft")[0]) == pytest.approx(5 * w, abs=1e-9)
    # a peaked distribution: the centre
    assert float(bins.decode(one_hot_logits(24, 7), "soft")[0]) == pytest.approx(7 * w, abs=1e-9)


def test_soft_refinement_wraps_around_zero():
    bins = AngleBins(24, circular=True, wrap="0,2pi")
    probs = torch.full((1, 24), 1e-12, dtype=torch.float64)
    probs[0, 0], probs[0, 23], probs[0, 1] = 0.5, 0.4, 0.1  # mass leans below 0
    angle = float(bins.decode(probs.log(), "soft")[0])
    expected = 2 * math.pi - bins.width * 0.3
    assert angle == pytest.approx(expected, abs=1e-9)
    assert 0 <= angle < 2 * math.pi
    theta = AngleBins(24, circular=True, wrap="-pi,pi")
    probs = torch.full((1, 24), 1e-12, dtype=torch.float64)
    probs[0, 12], probs[0, 13], probs[0, 11] = 0.5, 0.4, 0.1  # around +-180, leaning to -165
    t = float(theta.decode(probs.log(), "soft")[0])
    assert t == pytest.approx(-math.pi + theta.width * 0.3, abs=1e-9)


def test_soft_refinement_at_the_ends_of_the_elevation_line():
    el = BINS.elevation
    probs = torch.full((1, 12), 1e-12, dtype=torch.float64)
    probs[0, 0], probs[0, 1] = 0.6, 0.4  # no neighbour below bin 0
    expected = float(el.centre(torch.tensor(0))) + el.width * 0.4 / 1.0
    assert float(el.decode(probs.log(), "soft")[0]) == pytest.approx(expected, abs=1e-6)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 10_000), count=st.integers(3, 40), circular=st.booleans(), scale=st.floats(0.1, 10.0))
def test_soft_refinement_stays_inside_the_predicted_bin(seed, count, circular, scale):
    g = torch.Generator().manual_seed(seed)
    bins = AngleBins(count, circular=circular, low=-1.0, high=2.0)
    logits = torch.randn(16, count, generator=g, dtype=torch.float64) * scale
    k = logits.argmax(1)
    soft = bins.decode(logits, "soft")
    centre = bins.centre(k)
    dist = circular_distance(soft, centre) if circular else (soft - centre).abs()
    assert float(dist.max()) <= bins.width / 2 + 1e-9
    # and the soft angle falls into the arg-max bin (up to the boundary itself)
    inside = bins.index(soft) == k
    assert bool((inside | (dist >= bins.width / 2 - 1e-9)).all())


def test_pose_labels_and_decoded_poses_agree_with_the_rotation_metric():
    g = torch.Generator().manual_seed(0)
    n = 64
    az = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi
    el = (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 1.2
    th = (torch.rand(n, generator=g, dtype=torch.float64) - 0.5) * 0.8
    labels = BINS.labels(az, el, th)
    assert labels.shape == (n, 3) and labels.dtype == torch.int64
    logits = {
        name: torch.nn.functional.one_hot(labels[:, i], bins.count).double() * 30
        for i, (name, bins) in enumerate(BINS.items())
    }
    decoded = BINS.decode(logits, "none")
    # each angle is off by at most half a bin (7.5 deg), so the rotation is off by at most ~3 x 7.5 deg
    errors = pose_errors(decoded, (az, el, th))
    assert float(errors.max()) < math.radians(3 * 7.5)
    assert float(errors.median()) < math.radians(10.0)


def test_json_round_trip_and_bad_values():
    again = PoseBins.from_json(BINS.to_json())
    assert again == BINS
    with pytest.raises(ValueError, match="positive integer"):
        AngleBins(0, circular=True)
    with pytest.raises(ValueError, match="low < high"):
        AngleBins(3, circular=False, low=1.0, high=1.0)
    with pytest.raises(ValueError, match="field|elevation"):
        PoseBins.from_json({**BINS.to_json(), "elevation": {"count": 3}}, "field")
    with pytest.raises(ValueError, match=r"shape \(N, 24\)"):
        BINS.azimuth.decode(torch.zeros(2, 5))
    with pytest.raises(ValueError, match="refine"):
        BINS.azimuth.decode(torch.zeros(2, 24), "hard")
    with pytest.raises(ValueError, match="finite"):
        BINS.azimuth.index(torch.tensor([float("nan")]))
