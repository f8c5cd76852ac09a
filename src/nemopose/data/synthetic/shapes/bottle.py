"""Bottles: wine, water (grooves), jug (spout and handle), flask (flat body). Natural
units: metres; Z up.

Real bottles are nearly rotationally symmetric; to make their pose defined, every bottle
carries a part that breaks the symmetry: a label patch on the front (-Y) side (wine,
water bottle, flask) or a handle at the back (+Y) with a spout at the front (jug).
"""

from __future__ import annotations

import numpy as np

from .primitives import Parts, Prim, ShapeFamily, arc_slab, cylinder, loft, tube

BOTTLE_PARTS = ("body", "neck", "cap", "label", "handle")
#: The bottle's keypoints (front: -Y, "left": the bottle's own left, +X): the mouth, four
#: points around the shoulder and around the bottom, the label's centre (not on the jug)
#: and the handle's outermost point (the jug only).
BOTTLE_KEYPOINTS = (
    "mouth", "shoulder_front", "shoulder_back", "shoulder_left", "shoulder_right",
    "bottom_front", "bottom_back", "bottom_left", "bottom_right", "label", "handle",
)  # fmt: skip
_BOTTLE_K = 24
_SIDES = (("front", 0.0), ("left", 0.5 * np.pi), ("back", np.pi), ("right", 1.5 * np.pi))  # phi from -Y towards +X


def _ring_keypoints(P: Parts, where: str, radius, zs, i: int) -> None:
    """``<where>_front|left|back|right``: the points of ring ``i`` of a :func:`_revolve` body
    (vertices of it, ``K`` being a multiple of 4) at heights ``zs``."""
    for side, phi in _SIDES:
        r = float(np.asarray(radius(np.array([phi]), i)).reshape(-1)[0])
        P.keypoint(f"{where}_{side}", (r * np.sin(phi), -r * np.cos(phi), zs[i]))


def _revolve(zs, radius_fn, K=_BOTTLE_K) -> Prim:
    """Loft along Z of rings ``radius_fn(phi, i) * (sin phi, -cos phi)`` at heights ``zs``."""
    phi = 2 * np.pi * np.arange(K) / K
    d = np.stack([np.sin(phi), -np.cos(phi)], -1)
    rings = [np.c_[np.asarray(radius_fn(phi, i))[:, None] * d, np.full(K, z)] for i, z in enumerate(zs)]
    return loft(np.stack(rings))


def _bottle_body(P: Parts, zs, rs, neck_from, radius_shape=None):
    """Revolved body; faces above height ``neck_from`` are the neck part."""
    zs, rs = np.asarray(zs, float), np.asarray(rs, float)

    def radius(phi, i):
        base = np.full_like(phi, rs[i])
        return base if radius_shape is None else radius_shape(phi, i, base)

    prim = _revolve(zs, radius)
    S = len(zs)
    names = []
    for st in prim.station:
        z = zs[0] if st < 0 else zs[S - 1] if st >= S - 1 else 0.5 * (zs[st] + zs[st + 1])
        names.append("neck" if z > neck_from else "body")
    P.add(None, prim, names)
    return radius


def _label(P: Parts, radius_at_z, z0, z1, half_angle, n=10):
    """Label patch centred on the front (-Y) between heights z0 and z1."""
    P.add("label", arc_slab(radius_at_z, -half_angle, half_angle, np.linspace(z0, z1, 3), 0.002, 0.0012, n=n))


def _wine_bottle(p: dict) -> Parts:
    P = Parts(BOTTLE_PARTS)
    r, h, nr = p["radius"], p["height"], p["neck_r"]
    zb = p["body_h"] * h
    zn = zb + p["shoulder"] * h
    zs = [
        0.0,
        0.006,
        zb,
        zb + 0.25 * (zn - zb),
        zb + 0.55 * (zn - zb),
        zn,
        zn + 0.15 * (h - zn),
        h - 0.012,
        h - 0.011,
        h,
    ]
    rs = [0.93 * r, r, r, 0.93 * r, 0.7 * r, nr * 1.08, nr, nr, 1.12 * nr, 1.08 * nr]
    radius = _bottle_body(P, zs, rs, zn)
    P.add("cap", cylinder([0, 0, h - p["capsule"] * h], [0, 0, h + 0.002], 1.14 * nr, K=_BOTTLE_K))
    _label(
        P, lambda phi, z: np.full_like(phi, r), p["label_z"] * zb, (p["label_z"] + p["label_h"]) * zb, p["label_angle"]
    )
    P.keypoint("mouth", (0.0, 0.0, h + 0.002))
    _ring_keypoints(P, "shoulder", radius, zs, 3)
    _ring_keypoints(P, "bottom", radius, zs, 1)
    P.keypoint("label", (0.0, -(r + 0.0012), (p["label_z"] + 0.5 * p["label_h"]) * zb))
    return P


def _water_bottle(p: dict) -> Parts:
    P = Parts(BOTTLE_PARTS)
    r, h, nr = p["radius"], p["height"], p["neck_r"]
    zb = p["body_h"] * h
    zn = h - 0.03 * h
    g = p["groove_z"] * zb
    zs = [0.0, 0.005, 0.012, g - 0.006, g, g + 0.006, zb, zb + 0.35 * (zn - zb), zb + 0.75 * (zn - zb), zn, h]
    rs = [0.85 * r, 0.97 * r, r, r, 0.9 * r, r, r, 0.8 * r, 0.5 * r, nr, nr]
    radius = _bottle_body(P, zs, rs, zb + 0.6 * (zn - zb))
    P.add("cap", cylinder([0, 0, h - 0.02 * h], [0, 0, h + p["cap_h"] * h], 1.12 * nr, K=_BOTTLE_K))
    _label(P, lambda phi, z: np.full_like(phi, r), g + 0.02 * h, zb - 0.02 * h, p["label_angle"])
    P.keypoint("mouth", (0.0, 0.0, h + p["cap_h"] * h))
    _ring_keypoints(P, "shoulder", radius, zs, 7)
    _ring_keypoints(P, "bottom", radius, zs, 1)
    P.keypoint("label", (0.0, -(r + 0.0012), 0.5 * (g + zb)))
    return P


def _jug(p: dict) -> Parts:
    P = Parts(BOTTLE_PARTS)
    r, h = p["radius"], p["height"]
    zs = [0.0, 0.006, 0.25 * h, 0.5 * h, 0.78 * h, 0.9 * h, h - 0.004, h]
    rs = [0.85 * r, 0.88 * r, r, 0.96 * r, p["waist"] * r, p["waist"] * r * 1.04, p["rim"] * r, p["rim"] * r * 0.97]
    spout = p["spout"]

    def shape(phi, i, base):
        # the spout: the top rings bulge towards the front (-Y, phi = 0)
        w = (0.0, 0.0, 0.0, 0.0, 0.0, 0.25, 1.0, 1.0)[i]
        return base * (1.0 + w * spout * np.clip(np.cos(phi), 0.0, None) ** 6)

    radius = _bottle_body(P, zs, rs, 0.86 * h, shape)
    P.keypoint("mouth", (0.0, 0.0, h))
    _ring_keypoints(P, "shoulder", radius, zs, 4)
    _ring_keypoints(P, "bottom", radius, zs, 1)
    P.keypoint("handle", (0.0, 0.82 * r + p["handle_reach"] * r + p["handle_t"] * r, p["handle_z"] * h))
    # handle at the back (+Y): a C-shaped tube whose ends sink into the body
    ang = np.linspace(-1.35, 1.35, 12)
    zc = p["handle_z"] * h
    hy, hz = p["handle_reach"] * r, p["handle_h"] * h / 2
    path = np.c_[np.zeros_like(ang), 0.82 * r + hy * np.cos(ang), zc + hz * np.sin(ang)]
    P.add("handle", tube(path, p["handle_t"] * r, K=8))
    return P


def _flask(p: dict) -> Parts:
    P = Parts(BOTTLE_PARTS)
    a, b, h, nr = p["half_w"], p["half_d"], p["height"], p["neck_r"]
    zb = p["body_h"] * h
    ex = 2.6

    def flat(phi, aa, bb):  # polar radius of a superellipse (X half aa, Y half bb)
        return (np.abs(np.sin(phi) / aa) ** ex + np.abs(np.cos(phi) / bb) ** ex) ** (-1.0 / ex)

    zs = [0.0, 0.005, zb - 0.03 * h, zb, zb + 0.05 * h, zb + 0.08 * h, h - 0.002, h]
    scale = [0.94, 1.0, 1.0, 0.85, 0.45, 0.0, 0.0, 0.0]
    neck_w = [0.0, 0.0, 0.0, 0.0, 0.3, 1.0, 1.0, 1.0]

    def radius(phi, i, base):
        # morph the flat section into the round neck
        return (1 - neck_w[i]) * scale[i] * flat(phi, a, b) + neck_w[i] * nr * (1.0 + 0.0 * phi)

    ring_radius = _bottle_body(P, zs, np.zeros(len(zs)), zb + 0.06 * h, radius)
    P.add("cap", cylinder([0, 0, h - 0.25 * (h - zb)], [0, 0, h + p["cap_h"] * h], 1.25 * nr, K=_BOTTLE_K))
    P.keypoint("mouth", (0.0, 0.0, h + p["cap_h"] * h))
    _ring_keypoints(P, "shoulder", ring_radius, zs, 3)
    _ring_keypoints(P, "bottom", ring_radius, zs, 1)
    P.keypoint("label", (0.0, -(b + 0.0012), 0.5 * zb))
    P.add(
        "label",
        arc_slab(
            lambda phi, z: flat(phi, a, b),
            -p["label_angle"],
            p["label_angle"],
            np.linspace(0.2 * zb, 0.8 * zb, 3),
            0.002,
            0.0012,
            n=10,
        ),
    )
    return P


_BOTTLE_SUBTYPES = (
    (
        "wine",
        dict(
            radius=(0.038, 0.1),
            height=(0.31, 0.08),
            neck_r=(0.0145, 0.1),
            body_h=(0.6, 0.08),
            shoulder=(0.14, 0.15),
            capsule=(0.15, 0.15),
            label_z=(0.28, 0.15),
            label_h=(0.45, 0.15),
            label_angle=(0.95, 0.15),
        ),
    ),
    (
        "water",
        dict(
            radius=(0.034, 0.1),
            height=(0.23, 0.1),
            neck_r=(0.014, 0.1),
            body_h=(0.7, 0.06),
            groove_z=(0.3, 0.15),
            cap_h=(0.08, 0.15),
            label_angle=(1.4, 0.12),
        ),
    ),
    (
        "jug",
        dict(
            radius=(0.07, 0.1),
            height=(0.22, 0.1),
            waist=(0.72, 0.08),
            rim=(0.8, 0.06),
            spout=(0.35, 0.2),
            handle_z=(0.55, 0.08),
            handle_reach=(0.7, 0.12),
            handle_h=(0.55, 0.1),
            handle_t=(0.1, 0.15),
        ),
    ),
    (
        "flask",
        dict(
            half_w=(0.055, 0.1),
            half_d=(0.018, 0.12),
            height=(0.16, 0.08),
            neck_r=(0.011, 0.1),
            body_h=(0.78, 0.05),
            cap_h=(0.1, 0.15),
            label_angle=(1.1, 0.1),
        ),
    ),
)
_BOTTLE_BUILDERS = {"wine": _wine_bottle, "water": _water_bottle, "jug": _jug, "flask": _flask}


FAMILY = ShapeFamily(
    part_names=BOTTLE_PARTS,
    subtypes=_BOTTLE_SUBTYPES,
    builders=_BOTTLE_BUILDERS,
    palette={
        "body": ((0.1, 0.35, 0.15), (0.0, 1.0), (0.2, 0.9), (0.15, 0.8)),
        "neck": ((0.1, 0.33, 0.14), (0.0, 1.0), (0.2, 0.9), (0.15, 0.8)),
        "cap": ((0.6, 0.1, 0.1), (0.0, 1.0), (0.3, 1.0), (0.3, 0.95)),
        "label": ((0.93, 0.9, 0.8), (0.0, 1.0), (0.0, 0.5), (0.7, 1.0)),
        "handle": ((0.12, 0.36, 0.16), (0.0, 1.0), (0.2, 0.9), (0.15, 0.8)),
    },
    shared_colour={"neck": ("body", 0.8), "handle": ("body", 0.8)},
    keypoint_names=BOTTLE_KEYPOINTS,
)
