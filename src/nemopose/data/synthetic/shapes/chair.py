"""Chairs: four_legged (back posts, panel, stretchers), office (five-star base, casters,
gas column, armrests), stool_with_back (tall splayed legs, foot ring, curved back band),
armchair (boxy upholstered). Natural units: metres; the seat's front edge faces -Y, the
back is at +Y, Z up.
"""

from __future__ import annotations

import math

import numpy as np

from .primitives import Parts, ShapeFamily, arc_slab, beam, box, cylinder, ellipsoid, loft, rot_x, superellipse, tube

CHAIR_PARTS = ("seat", "back", "leg", "arm", "base", "caster")
#: The chair's keypoints ("left" is its own left, CAD +X; the front at -Y): the back's top
#: corners, the seat's corners on its top surface and the legs' feet (an office chair has
#: no legs).
CHAIR_KEYPOINTS = (
    "back_upper_left", "back_upper_right", "seat_back_left", "seat_back_right", "seat_front_left", "seat_front_right",
    "leg_back_left", "leg_back_right", "leg_front_left", "leg_front_right",
)  # fmt: skip


def _seat_and_feet(P: Parts, half_x: float, back_y: float, front_y: float, z: float, feet=None) -> None:
    """The seat's four top corners at ``(+-half_x, back_y | front_y, z)``, and the feet
    ``((x, y_back, y_front), ...)`` as ``(+-x, y, 0)`` when given."""
    for end, y in (("back", back_y), ("front", front_y)):
        P.keypoint_pair(f"seat_{end}_left", f"seat_{end}_right", lambda s: (s * half_x, y, z))
    if feet is not None:
        x, y_back, y_front = feet
        for end, y in (("back", y_back), ("front", y_front)):
            P.keypoint_pair(f"leg_{end}_left", f"leg_{end}_right", lambda s: (s * x, y, 0.0))


def _four_leg_chair(p: dict) -> Parts:
    P = Parts(CHAIR_PARTS)
    sw, sd, sh, stk, lg = p["seat_w"] / 2, p["seat_d"] / 2, p["seat_h"], p["seat_t"], p["leg"] / 2
    P.add("seat", box([0.0, 0.0, sh - stk / 2], [sw, sd, stk / 2], bevel=0.01))
    for x in (sw - lg, -(sw - lg)):
        P.add("leg", beam([x, -(sd - lg) - 0.01, 0.0], [x, -(sd - lg), sh - stk], lg, lg, up=(1, 0, 0)))
        P.add("leg", beam([x, sd - lg + 0.015, 0.0], [x, sd - lg, sh - stk], lg, lg, up=(1, 0, 0)))
        # side stretcher
        P.add("leg", beam([x, -(sd - lg), 0.16], [x, sd - lg, 0.16], 0.6 * lg, 0.6 * lg, up=(0, 0, 1)))
    P.add("leg", beam([sw - lg, -(sd - lg), 0.2], [-(sw - lg), -(sd - lg), 0.2], 0.6 * lg, 0.6 * lg, up=(0, 0, 1)))
    # back: two posts leaning backwards, a panel and a rail
    tilt, top = p["back_tilt"], p["back_top"]
    dy = (top - sh) * math.tan(tilt)
    _seat_and_feet(P, sw - 0.01, sd - 0.01, -(sd - 0.01), sh, (sw - lg, sd - lg + 0.015, -(sd - lg) - 0.01))
    P.keypoint_pair("back_upper_left", "back_upper_right", lambda s: (s * (sw - lg), sd - lg + dy, top))
    for x in (sw - lg, -(sw - lg)):
        P.add("back", beam([x, sd - lg, sh - stk], [x, sd - lg + dy, top], lg, lg, up=(1, 0, 0)))
    ph = p["panel_h"]
    zc = top - 0.5 * ph - 0.02
    yc = sd - lg + (zc - sh) * math.tan(tilt)
    P.add("back", box([0.0, yc, zc], [sw - 1.5 * lg, 0.012, 0.5 * ph], bevel=0.005, rotation=rot_x(-tilt)))
    zr = sh + 0.35 * (top - sh)
    P.add(
        "back",
        beam(
            [sw - lg, sd - lg + (zr - sh) * math.tan(tilt), zr],
            [-(sw - lg), sd - lg + (zr - sh) * math.tan(tilt), zr],
            0.5 * lg,
            0.01,
            up=(0, 0, 1),
        ),
    )
    return P


def _office_chair(p: dict) -> Parts:
    P = Parts(CHAIR_PARTS)
    sh, br = p["seat_h"], p["base_r"]
    # five-star base; the first arm points to the front (-Y), so front and back differ
    hub_z = 0.09
    P.add("base", cylinder([0, 0, hub_z - 0.035], [0, 0, hub_z + 0.03], 0.05, K=12))
    for i in range(5):
        a = 2 * math.pi * i / 5
        d = np.array([math.sin(a), -math.cos(a), 0.0])
        end = d * br + [0, 0, 0.055]
        P.add("base", beam([0, 0, hub_z], end, 0.022, 0.02, up=(0, 0, 1)))
        P.add("caster", ellipsoid(end + [0, 0, -0.03], [0.022, 0.03, 0.028], n_lat=5, K=8))
    # gas column
    P.add("base", cylinder([0, 0, hub_z], [0, 0, sh - 0.12], 0.032, K=12))
    P.add("base", cylinder([0, 0, sh - 0.2], [0, 0, sh - 0.06], 0.022, K=10))
    P.add("base", box([0.0, 0.02, sh - 0.07], [0.12, 0.14, 0.02]))
    # cushion seat
    sw, sd, stk = p["seat_w"] / 2, p["seat_d"] / 2, p["seat_t"]
    P.add("seat", box([0.0, 0.0, sh], [sw, sd, stk / 2], bevel=0.03))
    # back: support bar and a tall rounded, tilted panel
    tilt = p["back_tilt"]
    bz0, bz1 = sh + 0.1, sh + 0.1 + p["back_h"]
    by = sd + 0.03
    P.add("back", beam([0.0, sd - 0.1, sh - 0.06], [0.0, by + 0.03, sh - 0.06], 0.03, 0.012, up=(0, 0, 1)))
    P.add(
        "back",
        beam(
            [0.0, by + 0.03, sh - 0.06],
            [0.0, by + 0.01 + (0.3 * (bz1 - bz0)) * math.tan(tilt), bz0 + 0.3 * (bz1 - bz0)],
            0.03,
            0.012,
            up=(0, 1, 0),
        ),
    )
    _seat_and_feet(P, sw - 0.03, sd - 0.03, -(sd - 0.03), sh + stk / 2)  # a five-star base, no legs
    back_top_y = by + 0.04 + (bz1 - bz0) * math.tan(tilt)  # the panel's top ring (width factor 0.85)
    P.keypoint_pair("back_upper_left", "back_upper_right", lambda s: (s * 0.85 * p["back_w"] / 2, back_top_y, bz1))
    ring = superellipse(p["back_w"] / 2, 0.03, 3.0, 16)
    rings = []
    for t in np.linspace(0.0, 1.0, 6):
        z = bz0 + t * (bz1 - bz0)
        width = 0.85 + 0.3 * math.sin(math.pi * t)  # wider in the middle, rounded top
        rings.append(np.c_[ring[:, 0] * width, by + 0.04 + ring[:, 1] + (z - bz0) * math.tan(tilt), np.full(16, z)])
    P.add("back", loft(np.stack(rings)))
    # armrests
    ax = sw + 0.01
    for s in (1.0, -1.0):
        P.add(
            "arm",
            beam([s * (ax - 0.04), 0.05, sh - 0.03], [s * ax, 0.05, sh + p["arm_h"]], 0.015, 0.025, up=(0, 1, 0)),
        )
        P.add("arm", box([s * ax, 0.02, sh + p["arm_h"] + 0.015], [0.035, 0.13, 0.018], bevel=0.01))
    return P


def _bar_stool(p: dict) -> Parts:
    P = Parts(CHAIR_PARTS)
    sh, sr = p["seat_h"], p["seat_r"]
    P.add("seat", cylinder([0, 0, sh - p["seat_t"]], [0, 0, sh], sr, K=20))
    top_r, foot_r = p["leg_top"], p["leg_foot"]
    c = math.sqrt(0.5)  # the round seat's points and the legs at the diagonals
    _seat_and_feet(P, c * sr, c * sr, -c * sr, sh, (c * foot_r, c * foot_r, -c * foot_r))
    for i in range(4):  # splayed legs at the diagonals
        a = math.pi / 4 + i * math.pi / 2
        d = np.array([math.cos(a), math.sin(a), 0.0])
        P.add("leg", tube([d * foot_r, d * top_r + [0, 0, sh - p["seat_t"]]], p["leg_t"], K=8))
    # foot-rest ring at the legs' radius
    fz = p["foot_z"]
    # the ring meets each leg where the leg's radial distance is the ring's radius
    rr = foot_r + (top_r - foot_r) * fz / (sh - p["seat_t"])
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    P.add("leg", tube(np.c_[rr * np.cos(ang), rr * np.sin(ang), np.full(24, fz)], 0.011, K=6, closed=True))
    # low back: two posts and a curved band at the rear (+Y)
    bt = p["back_top"]
    for s in (1.0, -1.0):
        P.add("back", tube([[s * 0.1, 0.75 * sr, sh - 0.01], [s * 0.11, 0.95 * sr, bt - 0.02]], 0.012, K=6))
    half = p["band_half_angle"]
    band_r = 0.95 * sr + 0.012 + (bt - sh) * 0.25 + 0.022  # the band's outer face at its top
    P.keypoint_pair(
        "back_upper_left", "back_upper_right", lambda s: (s * band_r * math.sin(half), band_r * math.cos(half), bt)
    )
    P.add(
        "back",
        arc_slab(
            lambda phi, z: np.full_like(phi, 0.95 * sr + 0.012 + (z - sh) * 0.25),
            math.pi - half,
            math.pi + half,
            np.linspace(bt - p["band_h"], bt, 3),
            0.0,
            0.022,
            n=9,
        ),
    )
    return P


def _armchair(p: dict) -> Parts:
    P = Parts(CHAIR_PARTS)
    W, D = p["width"] / 2, p["depth"] / 2
    lh, fh = p["leg_h"], p["frame_h"]
    for x in (W - 0.05, -(W - 0.05)):
        for y in (D - 0.05, -(D - 0.05)):
            P.add("leg", cylinder([x, y, 0.0], [x, y, lh + 0.01], 0.022, 0.03, K=10))
    seat_y, seat_hx, seat_hy = -0.5 * p["back_d"] + 0.02, W - p["arm_w"] - 0.005 - 0.04, D - 0.5 * p["back_d"] - 0.055
    seat_z = lh + fh + p["cushion_t"]  # the cushion's top corners, inside its bevel
    _seat_and_feet(P, seat_hx, seat_y + seat_hy, seat_y - seat_hy, seat_z, (W - 0.05, D - 0.05, -(D - 0.05)))
    P.add("seat", box([0.0, 0.0, lh + fh / 2], [W, D, fh / 2], bevel=0.03))
    at = p["arm_w"]
    bd = p["back_d"]
    ct = p["cushion_t"]
    P.add(
        "seat",
        box([0.0, -0.5 * bd + 0.02, lh + fh + ct / 2], [W - at - 0.005, D - 0.5 * bd - 0.015, ct / 2], bevel=0.04),
    )
    top = p["back_top"]
    tilt = p["back_tilt"]
    zc = 0.5 * (lh + fh + top)
    back_c = np.array([0.0, D - bd / 2 + 0.5 * (top - lh - fh) * math.tan(tilt) * 0.5, zc])
    P.keypoint_pair(  # on the back's front face, near its top corners (inside the bevel)
        "back_upper_left",
        "back_upper_right",
        lambda s: back_c + rot_x(-tilt) @ np.array([s * (W - 0.06), -bd / 2, 0.5 * (top - lh - fh) - 0.06]),
    )
    P.add(
        "back",
        box(
            [0.0, D - bd / 2 + 0.5 * (top - lh - fh) * math.tan(tilt) * 0.5, zc],
            [W - 0.005, bd / 2, 0.5 * (top - lh - fh)],
            bevel=0.05,
            rotation=rot_x(-tilt),
        ),
    )
    ah = p["arm_h"]
    for s in (1.0, -1.0):
        P.add("arm", box([s * (W - at / 2), -0.02, lh + fh + ah / 2], [at / 2, D - 0.03, ah / 2], bevel=0.04))
    return P


_CHAIR_SUBTYPES = (
    (
        "four_legged",
        dict(
            seat_w=(0.44, 0.1),
            seat_d=(0.42, 0.1),
            seat_h=(0.46, 0.08),
            seat_t=(0.035, 0.15),
            leg=(0.036, 0.15),
            back_tilt=(0.14, 0.3),
            back_top=(0.9, 0.08),
            panel_h=(0.2, 0.2),
        ),
    ),
    (
        "office",
        dict(
            seat_h=(0.48, 0.08),
            base_r=(0.32, 0.1),
            seat_w=(0.5, 0.08),
            seat_d=(0.48, 0.08),
            seat_t=(0.08, 0.15),
            back_tilt=(0.18, 0.3),
            back_h=(0.5, 0.12),
            back_w=(0.42, 0.1),
            arm_h=(0.2, 0.15),
        ),
    ),
    (
        "stool_with_back",
        dict(
            seat_h=(0.74, 0.08),
            seat_r=(0.19, 0.1),
            seat_t=(0.05, 0.15),
            leg_top=(0.13, 0.1),
            leg_foot=(0.25, 0.1),
            leg_t=(0.016, 0.15),
            foot_z=(0.27, 0.1),
            back_top=(1.0, 0.06),
            band_h=(0.11, 0.15),
            band_half_angle=(0.8, 0.15),
        ),
    ),
    (
        "armchair",
        dict(
            width=(0.82, 0.1),
            depth=(0.8, 0.08),
            leg_h=(0.1, 0.2),
            frame_h=(0.22, 0.12),
            cushion_t=(0.12, 0.15),
            back_d=(0.18, 0.15),
            back_top=(0.86, 0.08),
            back_tilt=(0.12, 0.3),
            arm_w=(0.13, 0.15),
            arm_h=(0.26, 0.12),
        ),
    ),
)
_CHAIR_BUILDERS = {
    "four_legged": _four_leg_chair,
    "office": _office_chair,
    "stool_with_back": _bar_stool,
    "armchair": _armchair,
}


FAMILY = ShapeFamily(
    part_names=CHAIR_PARTS,
    subtypes=_CHAIR_SUBTYPES,
    builders=_CHAIR_BUILDERS,
    palette={
        "seat": ((0.55, 0.35, 0.2), (0.0, 1.0), (0.1, 0.8), (0.25, 0.9)),
        "back": ((0.5, 0.32, 0.18), (0.0, 1.0), (0.1, 0.8), (0.25, 0.9)),
        "leg": ((0.4, 0.25, 0.12), (0.0, 0.15), (0.2, 0.7), (0.15, 0.7)),
        "arm": ((0.45, 0.3, 0.15), (0.0, 1.0), (0.1, 0.7), (0.2, 0.8)),
        "base": ((0.2, 0.2, 0.22), (0.0, 1.0), (0.0, 0.15), (0.08, 0.7)),
        "caster": ((0.05, 0.05, 0.05), (0.0, 1.0), (0.0, 0.1), (0.02, 0.2)),
    },
    shared_colour={"back": ("seat", 0.6), "arm": ("seat", 0.6)},
    keypoint_names=CHAIR_KEYPOINTS,
)
