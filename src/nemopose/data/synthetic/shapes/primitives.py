"""Building blocks of the category modules: closed primitives, the part accumulator, and
the :class:`ShapeFamily` that each category module fills in for the registry.

Primitives are numpy float64; each returns a :class:`Prim`, a closed, outward-oriented
surface. :class:`Parts` concatenates them into one mesh and gives every face its part.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass
class Prim:
    """verts (N, 3); faces (M, 3); station (M,) loft segment of each face (-1: start cap,
    S - 1: end cap); ring (M,) index of the ring edge a side face spans (caps: 0..)."""

    verts: np.ndarray
    faces: np.ndarray
    station: np.ndarray
    ring: np.ndarray


def signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def loft(rings, start_cap=None, end_cap=None, closed=False, cap="fan") -> Prim:
    """Skin a sequence of S closed rings of K points each into a closed surface.

    Args:
        rings: (S, K, 3) ring points; ring ``s`` point ``k`` joins ``k + 1`` (cyclic).
        start_cap, end_cap: apex (3,) of the fan closing the first / last ring; default:
            the ring's centroid (flat cap).
        closed: join the last ring back to the first (a torus); no caps.
        cap: "fan" or "strip"; "strip" caps a ring made of two parallel polylines
            (points ``0..K/2-1`` one side, ``K/2..K-1`` the other side backwards), as
            for thin curved slabs whose centroid is not inside the ring.
    """
    rings = np.asarray(rings, dtype=np.float64)
    S, K, _ = rings.shape
    idx = np.arange(S * K).reshape(S, K)
    k0 = np.arange(K)
    k1 = (k0 + 1) % K
    verts = [rings.reshape(-1, 3)]
    faces, station, ring = [], [], []
    for s in range(S if closed else S - 1):
        s1 = (s + 1) % S
        a, b, c, d = idx[s, k0], idx[s, k1], idx[s1, k1], idx[s1, k0]
        faces += [np.stack([a, b, c], 1), np.stack([a, c, d], 1)]
        station += [np.full(K, s), np.full(K, s)]
        ring += [k0, k0]
    if not closed:
        if cap == "fan":
            n = S * K
            p0 = rings[0].mean(0) if start_cap is None else np.asarray(start_cap, dtype=np.float64)
            p1 = rings[-1].mean(0) if end_cap is None else np.asarray(end_cap, dtype=np.float64)
            verts += [p0[None], p1[None]]
            # start cap traverses every ring edge backwards (k+1 -> k), end cap forwards
            faces.append(np.stack([np.full(K, n), idx[0, k1], idx[0, k0]], 1))
            faces.append(np.stack([np.full(K, n + 1), idx[-1, k0], idx[-1, k1]], 1))
            station += [np.full(K, -1), np.full(K, S - 1)]
            ring += [k0, k0]
        elif cap == "strip":
            if K % 2:
                raise ValueError("strip caps need an even ring size")
            n = K // 2
            i = np.arange(n - 1)
            for s, sign, st in ((0, 1, -1), (S - 1, -1, S - 1)):
                o, inner = idx[s, i], idx[s, K - 1 - i]
                o1, inner1 = idx[s, i + 1], idx[s, K - 2 - i]
                f = np.concatenate([np.stack([o1, o, inner], 1), np.stack([o1, inner, inner1], 1)])
                faces.append(f if sign > 0 else f[:, ::-1])
                station.append(np.full(len(f), st))
                ring.append(np.concatenate([i, i]))
        else:
            raise ValueError(f"unknown cap {cap!r}")
    v = np.concatenate(verts)
    f = np.concatenate(faces).astype(np.int64)
    if signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()
    return Prim(v, np.ascontiguousarray(f), np.concatenate(station), np.concatenate(ring))


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def perp_frame(axis) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors u, w with (u, w, axis) right-handed and orthonormal."""
    a = unit(axis)
    helper = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = unit(np.cross(helper, a))
    return u, np.cross(a, u)


def superellipse(a, b, n, K, phase=0.0) -> np.ndarray:
    """(K, 2) points of ``|u / a|^n + |v / b|^n = 1`` (n = 2: ellipse; large n: rounded box)."""
    phi = phase + 2.0 * np.pi * np.arange(K) / K
    c, s = np.cos(phi), np.sin(phi)
    e = 2.0 / n
    return np.stack([a * np.sign(c) * np.abs(c) ** e, b * np.sign(s) * np.abs(s) ** e], -1)


def octagon(hx, hy, chamfer) -> np.ndarray:
    """(8, 2) rectangle of half sizes (hx, hy) with corners cut by ``chamfer``."""
    c = min(chamfer, 0.9 * min(hx, hy))
    return np.array(
        [
            [hx, -hy + c],
            [hx, hy - c],
            [hx - c, hy],
            [-hx + c, hy],
            [-hx, hy - c],
            [-hx, -hy + c],
            [-hx + c, -hy],
            [hx - c, -hy],
        ]
    )


def box(center, half, bevel=0.0, rotation=None) -> Prim:
    """Box of half sizes ``half`` (x, y, z); ``bevel`` rounds its edges; optional 3x3 rotation."""
    hx, hy, hz = (float(h) for h in half)
    if bevel <= 0:
        r = np.array([[hx, -hy], [hx, hy], [-hx, hy], [-hx, -hy]])
        rings = [np.c_[r, np.full(4, z)] for z in (-hz, hz)]
    else:
        b = min(bevel, 0.45 * min(hx, hy, hz))
        inner = octagon(hx - 0.6 * b, hy - 0.6 * b, 0.8 * b)
        outer = octagon(hx, hy, b)
        rings = [np.c_[inner, np.full(8, -hz)], np.c_[outer, np.full(8, -hz + b)]]
        rings += [np.c_[outer, np.full(8, hz - b)], np.c_[inner, np.full(8, hz)]]
    p = loft(np.stack(rings))
    if rotation is not None:
        p.verts = p.verts @ np.asarray(rotation, dtype=np.float64).T
    p.verts = p.verts + np.asarray(center, dtype=np.float64)
    return p


def beam(p0, p1, half_w, half_h, up=(0.0, 0.0, 1.0)) -> Prim:
    """Rectangular bar from p0 to p1, section 2 half_w x 2 half_h (half_h along ``up``)."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    a = unit(p1 - p0)
    w = np.asarray(up, dtype=np.float64)
    w = w - a * (w @ a)
    if np.linalg.norm(w) < 1e-9:
        w, _ = perp_frame(a)
    w = unit(w)
    u = np.cross(w, a)
    sq = np.array([[1, -1], [1, 1], [-1, 1], [-1, -1]], dtype=np.float64) * [half_w, half_h]
    rings = [p + sq[:, :1] * u + sq[:, 1:] * w for p in (p0, p1)]
    return loft(np.stack(rings))


def cylinder(p0, p1, r0, r1=None, K=16) -> Prim:
    """Frustum (cylinder when r1 is None) along the segment p0 -> p1, K sides."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    u, w = perp_frame(p1 - p0)
    ring = superellipse(1.0, 1.0, 2.0, K)
    rings = [p + r * (ring[:, :1] * u + ring[:, 1:] * w) for p, r in ((p0, r0), (p1, r0 if r1 is None else r1))]
    return loft(np.stack(rings))


def ellipsoid(center, radii, n_lat=8, K=12, rotation=None) -> Prim:
    """Ellipsoid with semi-axes ``radii`` (x, y, z) (before the optional rotation)."""
    lat = -np.pi / 2 + np.pi * np.arange(1, n_lat) / n_lat
    ring = superellipse(1.0, 1.0, 2.0, K)
    rad = np.asarray(radii, dtype=np.float64)
    rings = np.stack([np.c_[np.cos(t) * ring, np.full(K, np.sin(t))] for t in lat]) * rad
    p = loft(rings, start_cap=[0, 0, -rad[2]], end_cap=[0, 0, rad[2]])
    if rotation is not None:
        p.verts = p.verts @ np.asarray(rotation, dtype=np.float64).T
    p.verts = p.verts + np.asarray(center, dtype=np.float64)
    return p


def tube(path, radius, K=8, closed=False) -> Prim:
    """Circular tube swept along a polyline (S, 3), radius scalar or (S,); parallel-transport frames."""
    path = np.asarray(path, dtype=np.float64)
    S = len(path)
    radius = np.broadcast_to(np.asarray(radius, dtype=np.float64), (S,))
    if closed:
        tang = np.roll(path, -1, 0) - np.roll(path, 1, 0)
    else:
        tang = np.gradient(path, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    n, _ = perp_frame(tang[0])
    ring = superellipse(1.0, 1.0, 2.0, K)
    rings = []
    for s in range(S):
        n = n - tang[s] * (n @ tang[s])
        n /= np.linalg.norm(n)
        b = np.cross(tang[s], n)
        rings.append(path[s] + radius[s] * (ring[:, :1] * n + ring[:, 1:] * b))
    return loft(np.stack(rings), closed=closed)


def arc_slab(radius_fn, phi0, phi1, zs, inner, outer, n=8, center=(0.0, 0.0)) -> Prim:
    """Thin curved slab hugging a vertical body: a label patch or a chair's back band.

    Angles ``phi`` are measured from -Y towards +X (direction ``(sin phi, -cos phi)``).
    ``radius_fn(phi, z)`` gives the body's radius; the slab spans radii
    ``[r - inner, r + outer]`` for ``phi`` in ``[phi0, phi1]`` and heights ``zs``.
    """
    phi = np.linspace(phi0, phi1, n)
    d = np.stack([np.sin(phi), -np.cos(phi)], -1)
    rings = []
    for z in zs:
        r = np.asarray(radius_fn(phi, z), dtype=np.float64)
        ro = (r + outer)[:, None] * d + center
        ri = ((r - inner)[:, None] * d + center)[::-1]
        pts = np.concatenate([ro, ri])
        rings.append(np.c_[pts, np.full(2 * n, z)])
    return loft(np.stack(rings), cap="strip")


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


class Parts:
    """Accumulates primitives with their part ids into one mesh, and the shape's named
    3D keypoints (:attr:`keypoints`: name -> (3,) point on or at the surface, in the
    builder's frame)."""

    def __init__(self, part_names: tuple[str, ...]):
        self.part_names = part_names
        self.verts: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.parts: list[np.ndarray] = []
        self.keypoints: dict[str, np.ndarray] = {}
        self.n = 0

    def keypoint(self, name: str, point) -> None:
        """Name a point of the shape (a semantic keypoint: a wheel centre, a wing tip)."""
        self.keypoints[name] = np.asarray(point, dtype=np.float64).reshape(3)

    def keypoint_pair(self, left: str, right: str, make: Callable[[float], object]) -> None:
        """``left`` at ``make(+1)`` and ``right`` at ``make(-1)``: CAD +X is the object's own left."""
        self.keypoint(left, make(1.0))
        self.keypoint(right, make(-1.0))

    def add(self, part, prim: Prim, face_parts: np.ndarray | None = None):
        """Add ``prim``; all faces get ``part`` unless ``face_parts`` (names per face) is given."""
        if face_parts is None:
            ids = np.full(len(prim.faces), self.part_names.index(part), dtype=np.int64)
        else:
            lookup = {name: i for i, name in enumerate(self.part_names)}
            ids = np.array([lookup[name] for name in face_parts], dtype=np.int64)
        self.verts.append(prim.verts)
        self.faces.append(prim.faces + self.n)
        self.parts.append(ids)
        self.n += len(prim.verts)

    def add_mirrored(self, part, make: Callable[[float], Prim]):
        """Add ``make(+1)`` and ``make(-1)``: a left/right pair (sign of X)."""
        for sign in (1.0, -1.0):
            self.add(part, make(sign))

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.concatenate(self.verts), np.concatenate(self.faces), np.concatenate(self.parts)


#: A part's colours: (prototype RGB, hue range, saturation range, value range).
Swatch = tuple[tuple[float, float, float], tuple[float, float], tuple[float, float], tuple[float, float]]


@dataclass(frozen=True)
class ShapeFamily:
    """How the shapes of one category are built and coloured (what a category module such
    as :mod:`.car` hands the registry).

    Attributes:
        part_names: the category's part names; ``Instance.face_part`` indexes them.
        subtypes: ``(name, table)`` per subtype in subtype order (subtype ``s`` is
            ``subtypes[s - 1]``); ``table`` maps each shape parameter to ``(prototype
            value, relative variation v)``: instances draw it times ``1 + U(-v, v)``.
        builders: subtype name -> ``build(params) -> Parts``, params holding one value
            per parameter of the subtype's table.
        palette: part name -> its :data:`Swatch`.
        shared_colour: part -> ``(source part, probability)``: parts that usually share
            another part's material.
        keypoint_names: the category's semantic keypoints (8-16), in their fixed order;
            each builder names those its subtype has (:meth:`Parts.keypoint`).
    """

    part_names: tuple[str, ...]
    subtypes: tuple[tuple[str, dict], ...]
    builders: dict[str, Callable[[dict], Parts]]
    palette: dict[str, Swatch]
    shared_colour: dict[str, tuple[str, float]]
    keypoint_names: tuple[str, ...] = ()
