"""Aeroplanes: airliner (low swept wing, two engines), fighter (delta wing, canopy),
propeller (high straight wing with struts, propeller, fixed gear), glider (long thin wing,
T-tail). Natural units: metres; the nose at -Y, Z up.

Wings, stabilisers and fins are airfoil sections lofted through their leading edges
(:func:`_surface`); fuselages are lofted superellipse sections along Y.
"""

from __future__ import annotations

import math

import numpy as np

from .primitives import Parts, Prim, ShapeFamily, box, cylinder, ellipsoid, loft, rot_x, rot_y, superellipse, tube

AEROPLANE_PARTS = ("fuselage", "wing", "tail", "engine", "window", "propeller", "gear")
#: The aeroplane's keypoints ("left" is its own left, CAD +X): the nose and tail tips, the
#: leading edges of the wing, stabiliser (elevator) and fin (rudder) tips, and the
#: engines' intakes (the airliner only).
AEROPLANE_KEYPOINTS = (
    "nose", "tail", "left_wing", "right_wing", "left_elevator", "right_elevator", "rudder_upper",
    "left_engine", "right_engine",
)  # fmt: skip


def _airfoil(K=16, thickness=0.12) -> np.ndarray:
    """(K, 2) symmetric NACA-like section: (chordwise 0..1 from the leading edge, thickness)."""
    phi = 2.0 * np.pi * np.arange(K) / K
    xi = 0.5 * (1.0 + np.cos(phi))  # k = 0: trailing edge, k = K/2: leading edge
    yt = 5 * thickness * (0.2969 * np.sqrt(xi) - 0.1260 * xi - 0.3516 * xi**2 + 0.2843 * xi**3 - 0.1015 * xi**4)
    return np.stack([xi, np.sign(np.sin(phi)) * yt], -1)


def _surface(leading_edges, chords, thickness, chord_dir=(0, 1, 0), thick_dir=(0, 0, 1), K=16) -> Prim:
    """A wing, stabiliser or fin: airfoil sections lofted through the leading-edge points.

    Args:
        leading_edges: (S, 3) leading-edge point of each section.
        chords: (S,) chord lengths; thickness: relative thickness (scalar).
        chord_dir: unit direction from leading to trailing edge; thick_dir: thickness axis.
    """
    foil = _airfoil(K, thickness)
    cd, td = np.asarray(chord_dir, dtype=np.float64), np.asarray(thick_dir, dtype=np.float64)
    rings = [le + c * (foil[:, :1] * cd + foil[:, 1:] * td) for le, c in zip(np.asarray(leading_edges, float), chords)]
    return loft(np.stack(rings))


def _wing(root_le, half_span, root_chord, tip_chord, sweep, dihedral, thickness, root_half=0.0, n=3, K=16) -> Prim:
    """A symmetric pair of lifting surfaces spanning X in [-half_span, half_span].

    ``root_le``: (3,) leading edge at x = 0; the chord is constant for |x| <= root_half
    (inside the fuselage) and tapers linearly to the tip; ``sweep`` / ``dihedral`` are
    the leading-edge angles (radians).
    """
    outer = root_half + (half_span - root_half) * np.linspace(0.0, 1.0, n + 1)
    if root_half > 0:
        outer = np.concatenate([[0.0], outer])
    xs = np.concatenate([-outer[::-1], outer[1:]])  # left tip .. root .. right tip
    les, chords = [], []
    for x in xs:
        t = max(abs(x) - root_half, 0.0) / max(half_span - root_half, 1e-9)
        les.append(np.asarray(root_le, float) + [x, abs(x) * math.tan(sweep), abs(x) * math.tan(dihedral)])
        chords.append(root_chord + (tip_chord - root_chord) * t)
    return _surface(les, chords, thickness, K=K)


def _tips(P: Parts, left: str, right: str, root_le, half_span, sweep, dihedral) -> None:
    """Keypoints at the tip leading edges of a :func:`_wing` with these arguments."""
    x, y, z = np.asarray(root_le, dtype=np.float64)
    dy, dz = half_span * math.tan(sweep), half_span * math.tan(dihedral)
    P.keypoint_pair(left, right, lambda s: (x + s * half_span, y + dy, z + dz))


def _fin_top(P: Parts, root_le, height, sweep) -> None:
    """The ``rudder_upper`` keypoint: the top leading edge of a :func:`_fin`."""
    P.keypoint("rudder_upper", np.asarray(root_le, dtype=np.float64) + [0.0, height * math.tan(sweep), height])


def _fuselage(stations, nose_tip, tail_tip, K=20) -> Prim:
    """Loft along Y of superellipse sections ``(y, z_centre, half_width, half_height, exponent)``."""
    rings = []
    for y, zc, hw, hh, ex in stations:
        r = superellipse(hw, hh, ex, K)
        rings.append(np.c_[r[:, 0], np.full(K, y), zc + r[:, 1]])
    return loft(np.stack(rings), start_cap=nose_tip, end_cap=tail_tip)


def _fin(root_le, height, root_chord, tip_chord, sweep, thickness, root_below=0.0, K=12) -> Prim:
    """Vertical fin from z = root_le.z - root_below up to root_le.z + height."""
    les, chords = [], []
    for z in ((-root_below,) if root_below > 0 else ()) + (0.0, height):
        t = max(z, 0.0) / height
        les.append(np.asarray(root_le, float) + [0.0, max(z, 0.0) * math.tan(sweep), z])
        chords.append(root_chord + (tip_chord - root_chord) * t)
    return _surface(les, chords, thickness, chord_dir=(0, 1, 0), thick_dir=(1, 0, 0), K=K)


def _airliner(p: dict) -> Parts:
    """Airliner: a long round fuselage, a low swept wing with an engine under each half,
    a swept fin and stabilisers, window strips and a belly fairing."""
    P = Parts(AEROPLANE_PARTS)
    L, R = p["length"], p["radius"]
    y0, y1 = -L / 2, L / 2
    tail = p["tail_len"] * L
    st = [
        (y0 + 0.3, -0.15 * R, 0.35 * R, 0.33 * R, 2),
        (y0 + 1.0, -0.08 * R, 0.65 * R, 0.62 * R, 2),
        (y0 + 2.2, -0.03 * R, 0.88 * R, 0.86 * R, 2),
        (y0 + 3.8, 0.0, 0.98 * R, 0.98 * R, 2),
        (y0 + 5.5, 0.0, R, R, 2),
        (y1 - tail, 0.0, R, R, 2),
        (y1 - 0.65 * tail, 0.2 * R, 0.8 * R, 0.8 * R, 2),
        (y1 - 0.32 * tail, 0.45 * R, 0.5 * R, 0.52 * R, 2),
        (y1 - 0.08 * tail, 0.62 * R, 0.22 * R, 0.26 * R, 2),
    ]
    P.add("fuselage", _fuselage(st, [0, y0, -0.2 * R], [0, y1, 0.65 * R]))
    P.keypoint("nose", [0, y0, -0.2 * R])
    P.keypoint("tail", [0, y1, 0.65 * R])
    hs = p["span"] / 2
    wle = np.array([0.0, p["wing_y"] * L, -0.55 * R])
    _tips(P, "left_wing", "right_wing", wle, hs, p["sweep"], p["dihedral"])
    P.add(
        "wing",
        _wing(wle, hs, p["root_chord"] * L, p["tip_chord"] * L, p["sweep"], p["dihedral"], 0.12, root_half=0.8 * R),
    )
    _airliner_engines(P, p, wle, hs)
    _airliner_tail(P, p, y1, tail)
    # windows: cockpit windscreen and passenger window strips
    P.add("window", ellipsoid([0.0, y0 + 2.0, 0.5 * R], [0.55 * R, 0.75 * R, 0.33 * R], n_lat=6, K=12))
    wl = 0.5 * (L - 8.0 - tail)
    P.add_mirrored(
        "window",
        lambda s: ellipsoid([s * 0.955 * R, y0 + 6.0 + wl, 0.28 * R], [0.07 * R, wl, 0.08 * R], n_lat=4, K=10),
    )
    # landing gear (retracted look: small fairing bumps under the belly)
    P.add(
        "gear",
        ellipsoid(
            [0.0, wle[1] + 0.5 * p["root_chord"] * L, -0.9 * R],
            [0.7 * R, 0.5 * p["root_chord"] * L, 0.25 * R],
            n_lat=4,
            K=10,
        ),
    )
    return P


def _airliner_engines(P: Parts, p: dict, wle: np.ndarray, hs: float) -> None:
    """Engines under the wings, ahead of the leading edge (``wle``: the wing's root
    leading edge; ``hs``: its half span), each with its pylon."""
    L = p["length"]
    ex = p["engine_x"] * hs
    ey = wle[1] + ex * math.tan(p["sweep"])
    ez = wle[2] + ex * math.tan(p["dihedral"]) - 1.1 * p["engine_r"]
    el = p["engine_len"] * L
    P.keypoint_pair("left_engine", "right_engine", lambda s: (s * ex, ey - 0.55 * el, ez))  # the intakes
    for s in (1.0, -1.0):
        P.add(
            "engine",
            cylinder(
                [s * ex, ey - 0.55 * el, ez], [s * ex, ey + 0.45 * el, ez], p["engine_r"], 0.75 * p["engine_r"], K=14
            ),
        )
        P.add(
            "engine",
            box(
                [s * ex, ey + 0.1 * el, ez + 0.75 * p["engine_r"]],
                [0.12 * p["engine_r"], 0.3 * el, 0.45 * p["engine_r"]],
            ),
        )


def _airliner_tail(P: Parts, p: dict, y1: float, tail: float) -> None:
    """The fin and the stabilisers on the tail cone (``y1``: the tail's Y; ``tail``: the
    cone's length)."""
    L, R = p["length"], p["radius"]
    fy = y1 - p["fin_root"] * L * 1.05
    _fin_top(P, [0.0, fy, 0.45 * R], p["fin_h"] * L, p["fin_sweep"])
    P.add(
        "tail",
        _fin(
            [0.0, fy, 0.45 * R],
            p["fin_h"] * L,
            p["fin_root"] * L,
            0.4 * p["fin_root"] * L,
            p["fin_sweep"],
            0.11,
            root_below=0.4 * R,
        ),
    )
    sy = y1 - 0.2 * tail - p["stab_root"] * L
    _tips(P, "left_elevator", "right_elevator", [0.0, sy, 0.35 * R], p["stab_span"] * L / 2, p["fin_sweep"] * 0.8, 0.07)
    P.add(
        "tail",
        _wing(
            [0.0, sy, 0.35 * R],
            p["stab_span"] * L / 2,
            p["stab_root"] * L,
            0.4 * p["stab_root"] * L,
            p["fin_sweep"] * 0.8,
            0.07,
            0.10,
            root_half=0.3 * R,
            n=2,
            K=12,
        ),
    )


def _fighter(p: dict) -> Parts:
    P = Parts(AEROPLANE_PARTS)
    L, R = p["length"], p["radius"]
    y0, y1 = -L / 2, L / 2
    nose = p["nose_len"] * L
    st = [
        (y0 + 0.06 * nose, -0.05 * R, 0.12 * R, 0.12 * R, 2),
        (y0 + 0.35 * nose, -0.05 * R, 0.45 * R, 0.48 * R, 2),
        (y0 + 0.7 * nose, 0.0, 0.8 * R, 0.85 * R, 2.3),
        (y0 + nose, 0.0, R, 1.05 * R, 2.6),
        (y1 - 0.3 * L, 0.0, 1.1 * R, R, 3.0),
        (y1 - 0.08 * L, 0.0, 0.85 * R, 0.85 * R, 2.4),
        (y1 - 0.02 * L, 0.0, 0.7 * R, 0.7 * R, 2),
    ]
    P.add("fuselage", _fuselage(st, [0, y0, -0.05 * R], None))
    P.keypoint("nose", [0, y0, -0.05 * R])
    P.keypoint("tail", [0.0, y1 + 0.04 * L, 0.0])  # the nozzle's end
    # delta wing: long root chord, sharply swept leading edge, tiny tip chord
    hs = p["span"] / 2
    root = p["root_chord"] * L
    le = np.array([0.0, p["wing_y"] * L, -0.1 * R])
    _tips(P, "left_wing", "right_wing", le, hs, p["sweep"], -0.03)
    P.add("wing", _wing(le, hs, root, p["tip_chord"] * L, p["sweep"], -0.03, 0.05, root_half=0.9 * R, n=2))
    # tail fin and small all-moving stabilisers
    fr = p["fin_root"] * L
    P.add(
        "tail",
        _fin([0.0, y1 - 1.1 * fr, 0.7 * R], p["fin_h"] * L, fr, 0.3 * fr, p["fin_sweep"], 0.06, root_below=0.5 * R),
    )
    _fin_top(P, [0.0, y1 - 1.1 * fr, 0.7 * R], p["fin_h"] * L, p["fin_sweep"])
    _tips(P, "left_elevator", "right_elevator", [0.0, y1 - 0.2 * L, -0.1 * R], p["stab_span"] * L / 2, 0.7, 0.0)
    P.add(
        "tail",
        _wing(
            [0.0, y1 - 0.2 * L, -0.1 * R],
            p["stab_span"] * L / 2,
            0.17 * L,
            0.06 * L,
            0.7,
            0.0,
            0.05,
            root_half=R,
            n=1,
            K=12,
        ),
    )
    # canopy, chin intake, nozzle
    P.add("window", ellipsoid([0.0, y0 + 1.05 * nose, 0.85 * R], [0.55 * R, 0.12 * L, 0.6 * R], n_lat=6, K=12))
    P.add("engine", box([0.0, y0 + nose + 0.1 * L, -0.95 * R], [0.6 * R, 0.12 * L, 0.4 * R], bevel=0.15 * R))
    P.add("engine", cylinder([0.0, y1 - 0.05 * L, 0.0], [0.0, y1 + 0.04 * L, 0.0], 0.72 * R, 0.6 * R, K=14))
    P.add("gear", box([0.0, y1 - 0.35 * L, -1.05 * R], [0.5 * R, 0.08 * L, 0.12 * R]))
    return P


def _prop_plane(p: dict) -> Parts:
    P = Parts(AEROPLANE_PARTS)
    L, R = p["length"], p["radius"]
    y0, y1 = -L / 2, L / 2
    hh = 1.3 * R
    st = [
        (y0 + 0.05, -0.05 * R, 0.6 * R, 0.7 * R, 3),
        (y0 + 0.5, 0.0, 0.92 * R, 0.95 * hh * 0.8, 3),
        (y0 + 0.28 * L, 0.05 * R, R, hh, 3),
        (y0 + 0.48 * L, 0.1 * R, 0.95 * R, 0.95 * hh, 3),
        (y1 - 0.25 * L, 0.25 * R, 0.55 * R, 0.6 * hh, 2.5),
        (y1 - 0.03 * L, 0.45 * R, 0.22 * R, 0.35 * hh, 2.2),
    ]
    P.add("fuselage", _fuselage(st, None, [0, y1, 0.45 * R]))
    P.keypoint("nose", [0.0, y0 - 0.1 - 0.35 * R, 0.0])  # the spinner's tip
    P.keypoint("tail", [0, y1, 0.45 * R])
    # high, straight wing on top of the cabin, with struts
    hs = p["span"] / 2
    chord = p["root_chord"] * L
    wz = 0.05 * R + hh
    wy = y0 + p["wing_y"] * L
    _tips(P, "left_wing", "right_wing", [0.0, wy, wz], hs, 0.0, p["dihedral"])
    P.add("wing", _wing([0.0, wy, wz], hs, chord, 0.8 * chord, 0.0, p["dihedral"], 0.13, root_half=R, n=2))
    P.add_mirrored(
        "wing",
        lambda s: tube(
            [[s * 0.9 * R, wy + 0.5 * chord, -0.5 * hh], [s * 0.45 * hs, wy + 0.3 * chord, wz]], 0.1 * R, K=6
        ),
    )
    # tail
    fr = p["fin_root"] * L
    _fin_top(P, [0.0, y1 - 1.05 * fr, 0.45 * R + 0.25 * hh], p["fin_h"] * L, p["fin_sweep"])
    _tips(P, "left_elevator", "right_elevator", [0.0, y1 - 0.9 * fr, 0.4 * R], p["stab_span"] * L / 2, 0.1, 0.0)
    P.add(
        "tail",
        _fin(
            [0.0, y1 - 1.05 * fr, 0.45 * R + 0.25 * hh],
            p["fin_h"] * L,
            fr,
            0.55 * fr,
            p["fin_sweep"],
            0.1,
            root_below=0.3 * R,
        ),
    )
    P.add(
        "tail",
        _wing(
            [0.0, y1 - 0.9 * fr, 0.4 * R],
            p["stab_span"] * L / 2,
            0.13 * L,
            0.09 * L,
            0.1,
            0.0,
            0.1,
            root_half=0.3 * R,
            n=1,
            K=12,
        ),
    )
    # propeller: spinner and a two-blade propeller in the XZ plane
    P.add("propeller", ellipsoid([0.0, y0 - 0.1, 0.0], [0.28 * R, 0.35 * R, 0.28 * R], n_lat=5, K=10))
    blade = p["prop_r"]
    P.add("propeller", box([0.0, y0 - 0.22 * R, 0.0], [0.09 * R, 0.03 * R, blade], rotation=rot_y(0.35)))
    # windscreen and side windows
    P.add(
        "window",
        ellipsoid([0.0, y0 + 0.23 * L, 0.6 * hh], [0.85 * R, 0.12 * L, 0.42 * hh], n_lat=6, K=12, rotation=rot_x(-0.5)),
    )
    P.add_mirrored(
        "window",
        lambda s: ellipsoid([s * 0.93 * R, y0 + 0.38 * L, 0.45 * hh], [0.1 * R, 0.09 * L, 0.3 * hh], n_lat=4, K=10),
    )
    # fixed tricycle landing gear
    gz = -hh - 0.8 * p["wheel_r"]
    for x, y in ((1.5 * R, y0 + 0.45 * L), (-1.5 * R, y0 + 0.45 * L), (0.0, y0 + 0.1 * L)):
        P.add("gear", cylinder([x - 0.3 * p["wheel_r"], y, gz], [x + 0.3 * p["wheel_r"], y, gz], p["wheel_r"], K=12))
        P.add("gear", tube([[x, y, gz], [0.5 * x, y, -0.6 * hh]], 0.25 * p["wheel_r"], K=6))
    return P


def _glider(p: dict) -> Parts:
    P = Parts(AEROPLANE_PARTS)
    L, R = p["length"], p["radius"]
    y0, y1 = -L / 2, L / 2
    boom = p["boom_r"] * R
    st = [
        (y0 + 0.08, -0.1 * R, 0.35 * R, 0.4 * R, 2),
        (y0 + 0.5, -0.05 * R, 0.8 * R, 0.85 * R, 2),
        (y0 + 0.22 * L, 0.0, R, 1.1 * R, 2),
        (y0 + 0.42 * L, 0.05 * R, 0.85 * R, 0.95 * R, 2),
        (y0 + 0.62 * L, 0.15 * R, 1.1 * boom, 1.3 * boom, 2),
        (y1 - 0.03 * L, 0.25 * R, boom, boom, 2),
    ]
    P.add("fuselage", _fuselage(st, [0, y0, -0.12 * R], [0, y1, 0.25 * R]))
    P.keypoint("nose", [0, y0, -0.12 * R])
    P.keypoint("tail", [0, y1, 0.25 * R])
    hs = p["span"] / 2
    wy = y0 + p["wing_y"] * L
    _tips(P, "left_wing", "right_wing", [0.0, wy, 0.45 * R], hs, -0.02, p["dihedral"])
    P.add(
        "wing",
        _wing(
            [0.0, wy, 0.45 * R],
            hs,
            p["root_chord"] * L,
            p["tip_chord"] * L,
            -0.02,
            p["dihedral"],
            0.14,
            root_half=0.5 * R,
            n=3,
        ),
    )
    # T-tail: the stabiliser sits on top of the fin
    fr = p["fin_root"] * L
    fh = p["fin_h"] * L
    fy = y1 - 1.05 * fr
    P.add("tail", _fin([0.0, fy, 0.25 * R + 0.5 * boom], fh, fr, 0.6 * fr, p["fin_sweep"], 0.1, root_below=0.5 * boom))
    top = 0.25 * R + 0.5 * boom + fh
    _fin_top(P, [0.0, fy, 0.25 * R + 0.5 * boom], fh, p["fin_sweep"])
    stab_le = [0.0, fy + fh * math.tan(p["fin_sweep"]) - 0.05 * fr, top - 0.02 * fr]
    _tips(P, "left_elevator", "right_elevator", stab_le, p["stab_span"] * L / 2, 0.05, 0.0)
    P.add(
        "tail",
        _wing(
            [0.0, fy + fh * math.tan(p["fin_sweep"]) - 0.05 * fr, top - 0.02 * fr],
            p["stab_span"] * L / 2,
            0.7 * fr,
            0.4 * fr,
            0.05,
            0.0,
            0.09,
            root_half=0.0,
            n=1,
            K=12,
        ),
    )
    # big canopy, single main wheel
    P.add("window", ellipsoid([0.0, y0 + 0.24 * L, 0.75 * R], [0.7 * R, 0.17 * L, 0.6 * R], n_lat=6, K=12))
    P.add("gear", cylinder([-0.15 * R, wy + 0.2, -1.05 * R], [0.15 * R, wy + 0.2, -1.05 * R], 0.5 * R, K=12))
    return P


_AEROPLANE_SUBTYPES = (
    (
        "airliner",
        dict(
            length=(38.0, 0.12),
            radius=(2.0, 0.12),
            tail_len=(0.27, 0.1),
            span=(34.0, 0.12),
            wing_y=(-0.12, 0.15),
            root_chord=(0.19, 0.12),
            tip_chord=(0.045, 0.15),
            sweep=(0.45, 0.15),
            dihedral=(0.09, 0.2),
            engine_x=(0.35, 0.12),
            engine_r=(1.05, 0.12),
            engine_len=(0.11, 0.1),
            fin_h=(0.2, 0.12),
            fin_root=(0.15, 0.1),
            fin_sweep=(0.65, 0.1),
            stab_span=(0.34, 0.1),
            stab_root=(0.1, 0.1),
        ),
    ),
    (
        "fighter",
        dict(
            length=(15.0, 0.1),
            radius=(0.75, 0.12),
            nose_len=(0.3, 0.12),
            span=(9.5, 0.12),
            wing_y=(-0.12, 0.2),
            root_chord=(0.48, 0.1),
            tip_chord=(0.04, 0.2),
            sweep=(0.95, 0.1),
            fin_h=(0.22, 0.12),
            fin_root=(0.22, 0.1),
            fin_sweep=(0.8, 0.1),
            stab_span=(0.42, 0.12),
        ),
    ),
    (
        "propeller",
        dict(
            length=(8.3, 0.1),
            radius=(0.55, 0.1),
            span=(11.0, 0.12),
            root_chord=(0.18, 0.1),
            wing_y=(0.24, 0.08),
            dihedral=(0.03, 0.3),
            fin_root=(0.17, 0.1),
            fin_h=(0.16, 0.12),
            fin_sweep=(0.6, 0.15),
            stab_span=(0.42, 0.12),
            prop_r=(0.95, 0.1),
            wheel_r=(0.22, 0.12),
        ),
    ),
    (
        "glider",
        dict(
            length=(8.3, 0.1),
            radius=(0.4, 0.1),
            boom_r=(0.28, 0.12),
            span=(17.0, 0.12),
            wing_y=(0.34, 0.06),
            root_chord=(0.13, 0.1),
            tip_chord=(0.05, 0.12),
            dihedral=(0.05, 0.3),
            fin_root=(0.13, 0.1),
            fin_h=(0.14, 0.12),
            fin_sweep=(0.35, 0.15),
            stab_span=(0.36, 0.12),
        ),
    ),
)
_AEROPLANE_BUILDERS = {"airliner": _airliner, "fighter": _fighter, "propeller": _prop_plane, "glider": _glider}


FAMILY = ShapeFamily(
    part_names=AEROPLANE_PARTS,
    subtypes=_AEROPLANE_SUBTYPES,
    builders=_AEROPLANE_BUILDERS,
    palette={
        "fuselage": ((0.92, 0.92, 0.94), (0.0, 1.0), (0.0, 0.3), (0.55, 0.98)),
        "wing": ((0.8, 0.82, 0.85), (0.0, 1.0), (0.0, 0.3), (0.45, 0.95)),
        "tail": ((0.1, 0.2, 0.6), (0.0, 1.0), (0.3, 0.9), (0.3, 0.9)),
        "engine": ((0.55, 0.55, 0.6), (0.0, 1.0), (0.0, 0.2), (0.25, 0.75)),
        "window": ((0.1, 0.12, 0.18), (0.5, 0.7), (0.1, 0.5), (0.05, 0.25)),
        "propeller": ((0.15, 0.15, 0.15), (0.0, 1.0), (0.0, 0.2), (0.05, 0.4)),
        "gear": ((0.3, 0.3, 0.3), (0.0, 1.0), (0.0, 0.1), (0.1, 0.5)),
    },
    shared_colour={},
    keypoint_names=AEROPLANE_KEYPOINTS,
)
