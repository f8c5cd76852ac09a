"""Procedural object shapes ("CAD models") for the embedded synthetic benchmark.

Each category (car, aeroplane, chair, bottle) has several *subtypes*: genuinely different
procedural shapes, like the CAD subtypes of PASCAL3D+. :func:`subtype_mesh` gives the
deterministic prototype of a subtype; :func:`sample_instance` varies its proportions
(+-10-20 % per parameter), part colours and texture seed, so that a model trained on the
benchmark must learn features that are invariant to instance details.

Frame and conventions (the PASCAL3D+ CAD convention, see ``docs/conventions.md``):

* CAD units, **Z up**; the object's bounding box is centred at the origin.
* The object's **front faces -Y** for every category, so the camera at azimuth 0,
  elevation 0 (on the CAD -Y axis) sees the front: the car's headlights and grille, the
  aeroplane's nose, the front edge of a chair's seat (its back is at +Y), a bottle's
  label (a jug's spout; its handle is at +Y). CAD +X is the object's own left and
  appears on the image right at azimuth 0.
* Shapes are concatenations of closed, outward-oriented primitives (bevelled boxes,
  cylinders, ellipsoids, lofted cross-sections, swept tubes); primitives may overlap
  (no boolean operations), so the whole mesh is closed and consistently oriented, but
  not a single manifold solid.
* Every face belongs to exactly one *part* (``Instance.face_part``); the part names are
  fixed per category (``CategorySpec.part_names``) so that part ids mean the same thing
  for every subtype. Not every subtype uses every part.

Subtypes (1-based, in this order) and parts:

* car: sedan, hatchback, suv (roof rails, spare wheel), pickup (open bed), van (panel
  sides); parts body, window, tyre, rim, headlight, taillight, bumper, grille.
* aeroplane: airliner (low swept wing, two engines), fighter (delta wing, canopy),
  propeller (high straight wing with struts, propeller, fixed gear), glider (long thin
  wing, T-tail); parts fuselage, wing, tail, engine, window, propeller, gear.
* chair: four_legged (back posts, panel, stretchers), office (five-star base, casters,
  gas column, armrests), stool_with_back (tall splayed legs, foot ring, curved back
  band), armchair (boxy upholstered); parts seat, back, leg, arm, base, caster.
* bottle: wine, water (grooves), jug (spout and handle), flask (flat body); parts body,
  neck, cap, label, handle.

Symmetry: cars, aeroplanes and chairs are mirror-symmetric left/right (X -> -X) as the
real objects are, never front/back. Real bottles are nearly rotationally symmetric;
to make their pose defined, every bottle carries a part that breaks the symmetry: a
label patch on the front (-Y) side (wine, water bottle, flask) or a handle at the back
(+Y) with a spout at the front (jug). The flask also has a flat, non-round body.

Sizes: every shape is scaled so that, seen through the category's crop camera
(:meth:`CategorySpec.camera`: viewport 3000, focal 1, principal point at the crop
centre, the category's ``init_distance``), its projection stays inside the crop for
every view in the suggested sampling ranges, with the extreme view spanning
``max_fill`` of the crop (half-extent about the centre). At elevation 0, theta 0 the
prototypes then span 60-90 % of the crop's limiting dimension. Instances are scaled to
between ``instance_fill_range`` times that size.

Example:
    >>> import numpy as np
    >>> inst = sample_instance("car", 1, np.random.default_rng(0))
    >>> inst.part_names[inst.face_part[0]]
    'body'
"""

from __future__ import annotations

import colorsys
import math
import zlib
from dataclasses import dataclass
from functools import lru_cache
from typing import Callable

import numpy as np
import torch
from scipy.spatial import ConvexHull

from nemopose.geometry import PascalCamera
from nemopose.mesh.types import Mesh

__all__ = [
    "CATEGORIES",
    "CategorySpec",
    "Instance",
    "ShapeSpecError",
    "subtype_mesh",
    "sample_instance",
    "view_fill",
]


class ShapeSpecError(ValueError):
    """A category name, subtype index or random generator that the shape library rejects."""


# ----------------------------------------------------------------------------------------
# Public containers
# ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CategorySpec:
    """Per-category constants of the synthetic benchmark (read them from :data:`CATEGORIES`).

    Attributes:
        name: category name (a PASCAL3D+ class name).
        num_subtypes: number of procedural subtypes; subtypes are 1-based.
        subtype_names: ``subtype_names[s - 1]`` names subtype ``s``.
        part_names: part names; ``Instance.face_part`` indexes this tuple.
        crop_size: ``(H, W)`` of the object crop in pixels (the PASCAL3D+ NeMo crop).
        init_distance: camera distance (CAD units) used for sizing the shapes and as the
            pose optimiser's initial distance.
        azimuth_range, elevation_range, theta_range: suggested ``(low, high)`` sampling
            ranges in radians; every prototype lies inside the crop for all views in them.
        max_fill: half-extent of the extreme view in the ranges, as a fraction of the half
            crop, that prototypes are scaled to.
        instance_fill_range: ``(low, high)`` factors on ``max_fill`` for sampled instances.
        focal, viewport: camera intrinsics of the crop camera (PASCAL3D+: 1 and 3000).
    """

    name: str
    num_subtypes: int
    subtype_names: tuple[str, ...]
    part_names: tuple[str, ...]
    crop_size: tuple[int, int]
    init_distance: float
    azimuth_range: tuple[float, float]
    elevation_range: tuple[float, float]
    theta_range: tuple[float, float]
    max_fill: float = 0.92
    instance_fill_range: tuple[float, float] = (0.88, 1.0)
    focal: float = 1.0
    viewport: float = 3000.0

    def __post_init__(self):
        if self.num_subtypes != len(self.subtype_names):
            raise ShapeSpecError(
                f"category {self.name!r}: num_subtypes={self.num_subtypes} but {len(self.subtype_names)} subtype_names"
            )

    def camera(self, azimuth, elevation, theta, distance=None, dtype=None) -> PascalCamera:
        """The crop camera: principal point at the crop centre ``(W / 2, H / 2)``.

        Args:
            azimuth, elevation, theta: (B,) or scalars, radians.
            distance: (B,) or scalar; defaults to ``init_distance``.
            dtype: tensor dtype (default: torch's default dtype).
        Returns:
            PascalCamera of batch B whose pixels are crop pixels.
        """
        dtype = dtype or torch.get_default_dtype()
        az = torch.as_tensor(azimuth, dtype=dtype).reshape(-1)
        B = az.shape[0]

        def batch(x):
            return torch.as_tensor(x, dtype=dtype).reshape(-1).expand(B).clone()

        H, W = self.crop_size
        return PascalCamera(
            azimuth=az,
            elevation=batch(elevation),
            theta=batch(theta),
            distance=batch(self.init_distance if distance is None else distance),
            principal=torch.tensor([W / 2.0, H / 2.0], dtype=dtype).expand(B, 2).clone(),
            focal=batch(self.focal),
            viewport=batch(self.viewport),
        )


@dataclass(frozen=True, eq=False)
class Instance:
    """One object instance in its CAD frame.

    Attributes:
        mesh: triangle mesh (float32 vertices, CAD units), a concatenation of closed parts.
        face_part: (F,) int64; ``face_part[f]`` indexes ``part_names`` (and ``part_colors``).
        part_names: the category's part names (``CategorySpec.part_names``).
        part_colors: (P, 3) float32 RGB in [0, 1], one colour per part name.
        texture_seed: seed for the renderer's procedural texture.
        category: the category name.
        subtype: the 1-based subtype.
    """

    mesh: Mesh
    face_part: torch.Tensor
    part_names: tuple[str, ...]
    part_colors: torch.Tensor
    texture_seed: int
    category: str = ""
    subtype: int = 0


# ----------------------------------------------------------------------------------------
# Primitives (numpy, float64). Each returns a _Prim: a closed, outward-oriented surface.
# ----------------------------------------------------------------------------------------


@dataclass
class _Prim:
    """verts (N, 3); faces (M, 3); station (M,) loft segment of each face (-1: start cap,
    S - 1: end cap); ring (M,) index of the ring edge a side face spans (caps: 0..)."""

    verts: np.ndarray
    faces: np.ndarray
    station: np.ndarray
    ring: np.ndarray


def _signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _loft(rings, start_cap=None, end_cap=None, closed=False, cap="fan") -> _Prim:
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
    if _signed_volume(v, f) < 0:
        f = f[:, ::-1].copy()
    return _Prim(v, np.ascontiguousarray(f), np.concatenate(station), np.concatenate(ring))


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _perp_frame(axis) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors u, w with (u, w, axis) right-handed and orthonormal."""
    a = _unit(axis)
    helper = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = _unit(np.cross(helper, a))
    return u, np.cross(a, u)


def _superellipse(a, b, n, K, phase=0.0) -> np.ndarray:
    """(K, 2) points of ``|u / a|^n + |v / b|^n = 1`` (n = 2: ellipse; large n: rounded box)."""
    phi = phase + 2.0 * np.pi * np.arange(K) / K
    c, s = np.cos(phi), np.sin(phi)
    e = 2.0 / n
    return np.stack([a * np.sign(c) * np.abs(c) ** e, b * np.sign(s) * np.abs(s) ** e], -1)


def _octagon(hx, hy, chamfer) -> np.ndarray:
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


def _box(center, half, bevel=0.0, rotation=None) -> _Prim:
    """Box of half sizes ``half`` (x, y, z); ``bevel`` rounds its edges; optional 3x3 rotation."""
    hx, hy, hz = (float(h) for h in half)
    if bevel <= 0:
        r = np.array([[hx, -hy], [hx, hy], [-hx, hy], [-hx, -hy]])
        rings = [np.c_[r, np.full(4, z)] for z in (-hz, hz)]
    else:
        b = min(bevel, 0.45 * min(hx, hy, hz))
        inner = _octagon(hx - 0.6 * b, hy - 0.6 * b, 0.8 * b)
        outer = _octagon(hx, hy, b)
        rings = [np.c_[inner, np.full(8, -hz)], np.c_[outer, np.full(8, -hz + b)]]
        rings += [np.c_[outer, np.full(8, hz - b)], np.c_[inner, np.full(8, hz)]]
    p = _loft(np.stack(rings))
    if rotation is not None:
        p.verts = p.verts @ np.asarray(rotation, dtype=np.float64).T
    p.verts = p.verts + np.asarray(center, dtype=np.float64)
    return p


def _beam(p0, p1, half_w, half_h, up=(0.0, 0.0, 1.0)) -> _Prim:
    """Rectangular bar from p0 to p1, section 2 half_w x 2 half_h (half_h along ``up``)."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    a = _unit(p1 - p0)
    w = np.asarray(up, dtype=np.float64)
    w = w - a * (w @ a)
    if np.linalg.norm(w) < 1e-9:
        w, _ = _perp_frame(a)
    w = _unit(w)
    u = np.cross(w, a)
    sq = np.array([[1, -1], [1, 1], [-1, 1], [-1, -1]], dtype=np.float64) * [half_w, half_h]
    rings = [p + sq[:, :1] * u + sq[:, 1:] * w for p in (p0, p1)]
    return _loft(np.stack(rings))


def _cylinder(p0, p1, r0, r1=None, K=16) -> _Prim:
    """Frustum (cylinder when r1 is None) along the segment p0 -> p1, K sides."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    u, w = _perp_frame(p1 - p0)
    ring = _superellipse(1.0, 1.0, 2.0, K)
    rings = [p + r * (ring[:, :1] * u + ring[:, 1:] * w) for p, r in ((p0, r0), (p1, r0 if r1 is None else r1))]
    return _loft(np.stack(rings))


def _ellipsoid(center, radii, n_lat=8, K=12, rotation=None) -> _Prim:
    """Ellipsoid with semi-axes ``radii`` (x, y, z) (before the optional rotation)."""
    lat = -np.pi / 2 + np.pi * np.arange(1, n_lat) / n_lat
    ring = _superellipse(1.0, 1.0, 2.0, K)
    rad = np.asarray(radii, dtype=np.float64)
    rings = np.stack([np.c_[np.cos(t) * ring, np.full(K, np.sin(t))] for t in lat]) * rad
    p = _loft(rings, start_cap=[0, 0, -rad[2]], end_cap=[0, 0, rad[2]])
    if rotation is not None:
        p.verts = p.verts @ np.asarray(rotation, dtype=np.float64).T
    p.verts = p.verts + np.asarray(center, dtype=np.float64)
    return p


def _tube(path, radius, K=8, closed=False) -> _Prim:
    """Circular tube swept along a polyline (S, 3), radius scalar or (S,); parallel-transport frames."""
    path = np.asarray(path, dtype=np.float64)
    S = len(path)
    radius = np.broadcast_to(np.asarray(radius, dtype=np.float64), (S,))
    if closed:
        tang = np.roll(path, -1, 0) - np.roll(path, 1, 0)
    else:
        tang = np.gradient(path, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    n, _ = _perp_frame(tang[0])
    ring = _superellipse(1.0, 1.0, 2.0, K)
    rings = []
    for s in range(S):
        n = n - tang[s] * (n @ tang[s])
        n /= np.linalg.norm(n)
        b = np.cross(tang[s], n)
        rings.append(path[s] + radius[s] * (ring[:, :1] * n + ring[:, 1:] * b))
    return _loft(np.stack(rings), closed=closed)


def _airfoil(K=16, thickness=0.12) -> np.ndarray:
    """(K, 2) symmetric NACA-like section: (chordwise 0..1 from the leading edge, thickness)."""
    phi = 2.0 * np.pi * np.arange(K) / K
    xi = 0.5 * (1.0 + np.cos(phi))  # k = 0: trailing edge, k = K/2: leading edge
    yt = 5 * thickness * (0.2969 * np.sqrt(xi) - 0.1260 * xi - 0.3516 * xi**2 + 0.2843 * xi**3 - 0.1015 * xi**4)
    return np.stack([xi, np.sign(np.sin(phi)) * yt], -1)


def _surface(leading_edges, chords, thickness, chord_dir=(0, 1, 0), thick_dir=(0, 0, 1), K=16) -> _Prim:
    """A wing, stabiliser or fin: airfoil sections lofted through the leading-edge points.

    Args:
        leading_edges: (S, 3) leading-edge point of each section.
        chords: (S,) chord lengths; thickness: relative thickness (scalar).
        chord_dir: unit direction from leading to trailing edge; thick_dir: thickness axis.
    """
    foil = _airfoil(K, thickness)
    cd, td = np.asarray(chord_dir, dtype=np.float64), np.asarray(thick_dir, dtype=np.float64)
    rings = [le + c * (foil[:, :1] * cd + foil[:, 1:] * td) for le, c in zip(np.asarray(leading_edges, float), chords)]
    return _loft(np.stack(rings))


def _wing(root_le, half_span, root_chord, tip_chord, sweep, dihedral, thickness, root_half=0.0, n=3, K=16) -> _Prim:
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


def _arc_slab(radius_fn, phi0, phi1, zs, inner, outer, n=8, center=(0.0, 0.0)) -> _Prim:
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
    return _loft(np.stack(rings), cap="strip")


def _rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


class _Parts:
    """Accumulates primitives with their part ids into one mesh."""

    def __init__(self, part_names: tuple[str, ...]):
        self.part_names = part_names
        self.verts: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.parts: list[np.ndarray] = []
        self.n = 0

    def add(self, part, prim: _Prim, face_parts: np.ndarray | None = None):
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

    def add_mirrored(self, part, make: Callable[[float], _Prim]):
        """Add ``make(+1)`` and ``make(-1)``: a left/right pair (sign of X)."""
        for sign in (1.0, -1.0):
            self.add(part, make(sign))

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.concatenate(self.verts), np.concatenate(self.faces), np.concatenate(self.parts)


# ----------------------------------------------------------------------------------------
# Car. Natural units: metres. Front (headlights) at -Y.
# ----------------------------------------------------------------------------------------

CAR_PARTS = ("body", "window", "tyre", "rim", "headlight", "taillight", "bumper", "grille")


def _car(p: dict) -> _Parts:
    """Car from a parameter dict (see the ``_CAR_*`` tables); stations ``t`` run 0 (front) .. 1 (rear)."""
    P = _Parts(CAR_PARTS)
    L, W = p["length"], p["width"]
    zb, hood, belt, deck, roof = p["z_bottom"], p["hood"], p["belt"], p["deck"], p["roof"]
    ca, cb, cc, cd = p["cab_a"], p["cab_b"], p["cab_c"], p["cab_d"]

    def y_at(t):
        return -L / 2 + t * L

    # lower body: rounded-box sections along Y
    prof = [(0.0, hood - 0.18, zb + 0.08, 0.90), (0.025, hood - 0.05, zb + 0.02, 0.97), (0.08, hood, zb, 1.0)]
    prof.append((ca, belt, zb, 1.0))
    if p["step"]:  # pickup: the body stays at the beltline under the cab, then drops to the bed floor
        prof += [(cd, belt, zb, 1.0), (cd + 0.012, deck, zb, 1.0)]
    else:
        prof.append((min(cd, 0.94), deck, zb, 1.0))
    prof += [(0.975, deck - 0.03, zb + 0.02, 0.98), (1.0, deck - 0.15, zb + 0.10, 0.9)]
    ring = _superellipse(1.0, 1.0, 4.0, 20)
    rings = []
    for t, top, bot, hw in prof:
        rings.append(
            np.c_[ring[:, 0] * hw * W / 2, np.full(len(ring), y_at(t)), (top + bot) / 2 + ring[:, 1] * (top - bot) / 2]
        )
    P.add("body", _loft(np.stack(rings)))

    # cabin / greenhouse: trapezoid sections; windshield and rear glass from the slopes
    hb, ht = p["cab_hw_bottom"] * W / 2, p["cab_hw_top"] * W / 2
    crown = 0.03
    cab_top = [belt + 0.04, roof, roof, (belt if p["step"] else deck) + 0.04]
    cab_bot = [belt - 0.08, belt - 0.08, belt - 0.08, (belt if p["step"] else deck) - 0.08]
    rings = []
    for t, z1, z0 in zip((ca, cb, cc, cd), cab_top, cab_bot):
        zm = 0.5 * (z0 + z1)
        pts = [
            (hb, z0),
            (0.5 * (hb + ht), zm),
            (ht, z1),
            (0.35 * ht, z1 + crown),
            (-0.35 * ht, z1 + crown),
            (-ht, z1),
            (-0.5 * (hb + ht), zm),
            (-hb, z0),
        ]
        rings.append(np.array([(x, y_at(t), z) for x, z in pts]))
    cab = _loft(np.stack(rings))
    panel_from = p["panel_from"]
    names = []
    for st, rg in zip(cab.station, cab.ring):
        if rg in (2, 3, 4) and 0 <= st <= 2:  # top strip: glass on the slopes, roof in between
            names.append("body" if st == 1 else "window")
        elif rg in (0, 1, 5, 6) and 0 <= st <= 2:  # sides
            t_mid = (ca, cb, cc, cd)[st] * 0.5 + (ca, cb, cc, cd)[st + 1] * 0.5
            names.append("body" if t_mid > panel_from else "window")
        elif rg == 7:  # bottom, hidden in the body
            names.append("body")
        else:
            names.append("window")
    P.add(None, cab, names)
    if p["pillar"]:  # B-pillar splits the side glass
        t = 0.5 * (cb + cc)
        P.add_mirrored(
            "body",
            lambda s: _box(
                [s * 0.5 * (hb + ht) * 1.01, y_at(t), 0.5 * (belt + roof)],
                [0.5 * (hb - ht) + 0.03, 0.04, 0.5 * (roof - belt)],
            ),
        )

    # wheels: tyre + rim disc on the outside
    r, w = p["wheel_r"], p["wheel_w"]
    for t in (p["axle_f"], p["axle_r"]):
        for s in (1.0, -1.0):
            x_out = s * (W / 2 + 0.02)
            x_in = s * (W / 2 + 0.02 - w)
            P.add("tyre", _cylinder([x_in, y_at(t), r], [x_out, y_at(t), r], r, K=16))
            P.add("rim", _cylinder([x_out - s * 0.01, y_at(t), r], [x_out + s * 0.012, y_at(t), r], 0.62 * r, K=12))

    # front: headlights, grille, bumper; rear: taillights, bumper
    yf, yr = -L / 2, L / 2
    hl_w = p["light_w"]
    P.add_mirrored("headlight", lambda s: _box([s * 0.33 * W, yf + 0.06, hood - 0.11], [hl_w, 0.07, 0.055], bevel=0.02))
    P.add(
        "grille",
        _box([0.0, yf + 0.03, 0.5 * (hood - 0.2 + zb + 0.22)], [0.2 * W, 0.045, 0.5 * (hood - 0.2 - zb - 0.22)]),
    )
    P.add("bumper", _box([0.0, yf + 0.02, zb + 0.13], [0.47 * W, 0.06, 0.09], bevel=0.03))
    P.add("bumper", _box([0.0, yr - 0.02, zb + 0.15], [0.47 * W, 0.06, 0.09], bevel=0.03))
    tl_z = deck - 0.14
    P.add_mirrored("taillight", lambda s: _box([s * 0.38 * W, yr - 0.05, tl_z], [0.12, 0.07, 0.07], bevel=0.02))

    if p["bed"]:  # pickup bed walls and tailgate
        y0, y1 = y_at(cd + 0.02), y_at(1.0) - 0.03
        top = belt + 0.02
        P.add_mirrored(
            "body",
            lambda s: _box(
                [s * 0.47 * W, 0.5 * (y0 + y1), 0.5 * (deck + top)], [0.035, 0.5 * (y1 - y0), 0.5 * (top - deck) + 0.03]
            ),
        )
        P.add("body", _box([0.0, y1 - 0.03, 0.5 * (deck + top)], [0.47 * W, 0.035, 0.5 * (top - deck) + 0.03]))
    if p["rails"]:  # SUV: roof rails
        y0, y1 = y_at(cb + 0.03), y_at(cc - 0.02)
        for s in (1.0, -1.0):
            x = s * 0.8 * ht
            P.add("bumper", _beam([x, y0, roof + 0.02], [x, y1, roof + 0.02], 0.025, 0.045, up=(0, 0, 1)))
    if p["spare"]:  # SUV: spare wheel on the tailgate
        zs = 0.5 * (deck + zb) + 0.2
        P.add("tyre", _cylinder([0.0, yr - 0.05, zs], [0.0, yr + 0.2, zs], 0.85 * r, K=16))
        P.add("rim", _cylinder([0.0, yr + 0.18, zs], [0.0, yr + 0.215, zs], 0.5 * r, K=12))
    return P


def _car_fix(p: dict) -> dict:
    """Keep sampled car parameters consistent (station order, heights)."""
    p["cab_a"] = min(max(p["cab_a"], 0.1), 0.6)
    p["cab_b"] = max(p["cab_b"], p["cab_a"] + 0.04)
    p["cab_c"] = max(p["cab_c"], p["cab_b"] + 0.08)
    p["cab_d"] = min(max(p["cab_d"], p["cab_c"] + 0.02), 0.97)
    p["belt"] = max(p["belt"], p["z_bottom"] + 0.35)
    p["hood"] = min(p["hood"], p["belt"] + 0.05)
    p["deck"] = min(max(p["deck"], p["z_bottom"] + 0.3), p["roof"] - 0.25)
    p["roof"] = max(p["roof"], p["belt"] + 0.3)
    p["wheel_r"] = min(p["wheel_r"], 0.5 * (p["belt"] + p["z_bottom"]))
    p["cab_hw_top"] = min(p["cab_hw_top"], p["cab_hw_bottom"] - 0.04)
    return p


_CAR_COMMON = dict(
    length=(4.7, 0.12),
    width=(1.8, 0.08),
    z_bottom=(0.25, 0.15),
    wheel_r=(0.33, 0.10),
    wheel_w=(0.22, 0.15),
    axle_f=(0.17, 0.10),
    axle_r=(0.80, 0.04),
    cab_hw_bottom=(0.92, 0.04),
    cab_hw_top=(0.74, 0.08),
    light_w=(0.15, 0.2),
)


def _car_params(**over) -> dict:
    d = dict(_CAR_COMMON)
    d.update(over)
    d.setdefault("step", (0, 0))
    d.setdefault("bed", (0, 0))
    d.setdefault("spare", (0, 0))
    d.setdefault("pillar", (1, 0))
    d.setdefault("rails", (0, 0))
    d.setdefault("panel_from", (2.0, 0))
    return d


_CAR_SUBTYPES = (
    (
        "sedan",
        _car_params(
            hood=(0.88, 0.08),
            belt=(0.95, 0.06),
            deck=(1.0, 0.06),
            roof=(1.45, 0.06),
            cab_a=(0.33, 0.08),
            cab_b=(0.47, 0.06),
            cab_c=(0.68, 0.05),
            cab_d=(0.82, 0.04),
        ),
    ),
    (
        "hatchback",
        _car_params(
            length=(4.0, 0.1),
            hood=(0.85, 0.08),
            belt=(0.95, 0.06),
            deck=(1.0, 0.06),
            roof=(1.47, 0.06),
            cab_a=(0.30, 0.08),
            cab_b=(0.47, 0.06),
            cab_c=(0.72, 0.04),
            cab_d=(0.96, 0.01),
            axle_f=(0.16, 0.1),
            axle_r=(0.84, 0.03),
        ),
    ),
    (
        "suv",
        _car_params(
            length=(4.7, 0.1),
            width=(1.9, 0.06),
            z_bottom=(0.5, 0.12),
            hood=(1.15, 0.06),
            belt=(1.22, 0.06),
            deck=(1.28, 0.06),
            roof=(1.85, 0.06),
            wheel_r=(0.42, 0.08),
            wheel_w=(0.28, 0.12),
            cab_a=(0.30, 0.08),
            cab_b=(0.40, 0.06),
            cab_c=(0.93, 0.02),
            cab_d=(0.95, 0.01),
            spare=(1, 0),
            rails=(1, 0),
        ),
    ),
    (
        "pickup",
        _car_params(
            length=(5.3, 0.1),
            width=(1.95, 0.06),
            z_bottom=(0.45, 0.12),
            hood=(1.15, 0.06),
            belt=(1.2, 0.06),
            deck=(0.95, 0.06),
            roof=(1.85, 0.05),
            wheel_r=(0.4, 0.08),
            cab_a=(0.30, 0.06),
            cab_b=(0.38, 0.06),
            cab_c=(0.55, 0.04),
            cab_d=(0.58, 0.02),
            axle_f=(0.16, 0.1),
            axle_r=(0.78, 0.04),
            step=(1, 0),
            bed=(1, 0),
            pillar=(0, 0),
        ),
    ),
    (
        "van",
        _car_params(
            length=(4.9, 0.1),
            width=(1.95, 0.06),
            z_bottom=(0.35, 0.12),
            hood=(0.95, 0.08),
            belt=(1.05, 0.06),
            deck=(1.2, 0.06),
            roof=(1.95, 0.06),
            wheel_r=(0.34, 0.08),
            cab_a=(0.12, 0.1),
            cab_b=(0.30, 0.06),
            cab_c=(0.97, 0.005),
            cab_d=(0.99, 0.003),
            axle_f=(0.13, 0.1),
            axle_r=(0.83, 0.03),
            panel_from=(0.34, 0.05),
            pillar=(0, 0),
            cab_hw_top=(0.84, 0.04),
        ),
    ),
)


# ----------------------------------------------------------------------------------------
# Aeroplane. Natural units: metres. Nose at -Y, Z up.
# ----------------------------------------------------------------------------------------

AEROPLANE_PARTS = ("fuselage", "wing", "tail", "engine", "window", "propeller", "gear")


def _fuselage(stations, nose_tip, tail_tip, K=20) -> _Prim:
    """Loft along Y of superellipse sections ``(y, z_centre, half_width, half_height, exponent)``."""
    rings = []
    for y, zc, hw, hh, ex in stations:
        r = _superellipse(hw, hh, ex, K)
        rings.append(np.c_[r[:, 0], np.full(K, y), zc + r[:, 1]])
    return _loft(np.stack(rings), start_cap=nose_tip, end_cap=tail_tip)


def _fin(root_le, height, root_chord, tip_chord, sweep, thickness, root_below=0.0, K=12) -> _Prim:
    """Vertical fin from z = root_le.z - root_below up to root_le.z + height."""
    les, chords = [], []
    for z in ((-root_below,) if root_below > 0 else ()) + (0.0, height):
        t = max(z, 0.0) / height
        les.append(np.asarray(root_le, float) + [0.0, max(z, 0.0) * math.tan(sweep), z])
        chords.append(root_chord + (tip_chord - root_chord) * t)
    return _surface(les, chords, thickness, chord_dir=(0, 1, 0), thick_dir=(1, 0, 0), K=K)


def _airliner(p: dict) -> _Parts:
    P = _Parts(AEROPLANE_PARTS)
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
    hs = p["span"] / 2
    wle = np.array([0.0, p["wing_y"] * L, -0.55 * R])
    P.add(
        "wing",
        _wing(wle, hs, p["root_chord"] * L, p["tip_chord"] * L, p["sweep"], p["dihedral"], 0.12, root_half=0.8 * R),
    )
    # engines under the wings, ahead of the leading edge
    ex = p["engine_x"] * hs
    ey = wle[1] + ex * math.tan(p["sweep"])
    ez = wle[2] + ex * math.tan(p["dihedral"]) - 1.1 * p["engine_r"]
    el = p["engine_len"] * L
    for s in (1.0, -1.0):
        P.add(
            "engine",
            _cylinder(
                [s * ex, ey - 0.55 * el, ez], [s * ex, ey + 0.45 * el, ez], p["engine_r"], 0.75 * p["engine_r"], K=14
            ),
        )
        P.add(
            "engine",
            _box(
                [s * ex, ey + 0.1 * el, ez + 0.75 * p["engine_r"]],
                [0.12 * p["engine_r"], 0.3 * el, 0.45 * p["engine_r"]],
            ),
        )
    # tail
    fy = y1 - p["fin_root"] * L * 1.05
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
    # windows: cockpit windscreen and passenger window strips
    P.add("window", _ellipsoid([0.0, y0 + 2.0, 0.5 * R], [0.55 * R, 0.75 * R, 0.33 * R], n_lat=6, K=12))
    wl = 0.5 * (L - 8.0 - tail)
    P.add_mirrored(
        "window",
        lambda s: _ellipsoid([s * 0.955 * R, y0 + 6.0 + wl, 0.28 * R], [0.07 * R, wl, 0.08 * R], n_lat=4, K=10),
    )
    # landing gear (retracted look: small fairing bumps under the belly)
    P.add(
        "gear",
        _ellipsoid(
            [0.0, wle[1] + 0.5 * p["root_chord"] * L, -0.9 * R],
            [0.7 * R, 0.5 * p["root_chord"] * L, 0.25 * R],
            n_lat=4,
            K=10,
        ),
    )
    return P


def _fighter(p: dict) -> _Parts:
    P = _Parts(AEROPLANE_PARTS)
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
    # delta wing: long root chord, sharply swept leading edge, tiny tip chord
    hs = p["span"] / 2
    root = p["root_chord"] * L
    le = np.array([0.0, p["wing_y"] * L, -0.1 * R])
    P.add("wing", _wing(le, hs, root, p["tip_chord"] * L, p["sweep"], -0.03, 0.05, root_half=0.9 * R, n=2))
    # tail fin and small all-moving stabilisers
    fr = p["fin_root"] * L
    P.add(
        "tail",
        _fin([0.0, y1 - 1.1 * fr, 0.7 * R], p["fin_h"] * L, fr, 0.3 * fr, p["fin_sweep"], 0.06, root_below=0.5 * R),
    )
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
    P.add("window", _ellipsoid([0.0, y0 + 1.05 * nose, 0.85 * R], [0.55 * R, 0.12 * L, 0.6 * R], n_lat=6, K=12))
    P.add("engine", _box([0.0, y0 + nose + 0.1 * L, -0.95 * R], [0.6 * R, 0.12 * L, 0.4 * R], bevel=0.15 * R))
    P.add("engine", _cylinder([0.0, y1 - 0.05 * L, 0.0], [0.0, y1 + 0.04 * L, 0.0], 0.72 * R, 0.6 * R, K=14))
    P.add("gear", _box([0.0, y1 - 0.35 * L, -1.05 * R], [0.5 * R, 0.08 * L, 0.12 * R]))
    return P


def _prop_plane(p: dict) -> _Parts:
    P = _Parts(AEROPLANE_PARTS)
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
    # high, straight wing on top of the cabin, with struts
    hs = p["span"] / 2
    chord = p["root_chord"] * L
    wz = 0.05 * R + hh
    wy = y0 + p["wing_y"] * L
    P.add("wing", _wing([0.0, wy, wz], hs, chord, 0.8 * chord, 0.0, p["dihedral"], 0.13, root_half=R, n=2))
    P.add_mirrored(
        "wing",
        lambda s: _tube(
            [[s * 0.9 * R, wy + 0.5 * chord, -0.5 * hh], [s * 0.45 * hs, wy + 0.3 * chord, wz]], 0.1 * R, K=6
        ),
    )
    # tail
    fr = p["fin_root"] * L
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
    P.add("propeller", _ellipsoid([0.0, y0 - 0.1, 0.0], [0.28 * R, 0.35 * R, 0.28 * R], n_lat=5, K=10))
    blade = p["prop_r"]
    P.add("propeller", _box([0.0, y0 - 0.22 * R, 0.0], [0.09 * R, 0.03 * R, blade], rotation=_rot_y(0.35)))
    # windscreen and side windows
    P.add(
        "window",
        _ellipsoid(
            [0.0, y0 + 0.23 * L, 0.6 * hh], [0.85 * R, 0.12 * L, 0.42 * hh], n_lat=6, K=12, rotation=_rot_x(-0.5)
        ),
    )
    P.add_mirrored(
        "window",
        lambda s: _ellipsoid([s * 0.93 * R, y0 + 0.38 * L, 0.45 * hh], [0.1 * R, 0.09 * L, 0.3 * hh], n_lat=4, K=10),
    )
    # fixed tricycle landing gear
    gz = -hh - 0.8 * p["wheel_r"]
    for x, y in ((1.5 * R, y0 + 0.45 * L), (-1.5 * R, y0 + 0.45 * L), (0.0, y0 + 0.1 * L)):
        P.add("gear", _cylinder([x - 0.3 * p["wheel_r"], y, gz], [x + 0.3 * p["wheel_r"], y, gz], p["wheel_r"], K=12))
        P.add("gear", _tube([[x, y, gz], [0.5 * x, y, -0.6 * hh]], 0.25 * p["wheel_r"], K=6))
    return P


def _glider(p: dict) -> _Parts:
    P = _Parts(AEROPLANE_PARTS)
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
    hs = p["span"] / 2
    wy = y0 + p["wing_y"] * L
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
    P.add("window", _ellipsoid([0.0, y0 + 0.24 * L, 0.75 * R], [0.7 * R, 0.17 * L, 0.6 * R], n_lat=6, K=12))
    P.add("gear", _cylinder([-0.15 * R, wy + 0.2, -1.05 * R], [0.15 * R, wy + 0.2, -1.05 * R], 0.5 * R, K=12))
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


# ----------------------------------------------------------------------------------------
# Chair. Natural units: metres. The seat's front edge faces -Y, the back is at +Y.
# ----------------------------------------------------------------------------------------

CHAIR_PARTS = ("seat", "back", "leg", "arm", "base", "caster")


def _four_leg_chair(p: dict) -> _Parts:
    P = _Parts(CHAIR_PARTS)
    sw, sd, sh, stk, lg = p["seat_w"] / 2, p["seat_d"] / 2, p["seat_h"], p["seat_t"], p["leg"] / 2
    P.add("seat", _box([0.0, 0.0, sh - stk / 2], [sw, sd, stk / 2], bevel=0.01))
    for x in (sw - lg, -(sw - lg)):
        P.add("leg", _beam([x, -(sd - lg) - 0.01, 0.0], [x, -(sd - lg), sh - stk], lg, lg, up=(1, 0, 0)))
        P.add("leg", _beam([x, sd - lg + 0.015, 0.0], [x, sd - lg, sh - stk], lg, lg, up=(1, 0, 0)))
        # side stretcher
        P.add("leg", _beam([x, -(sd - lg), 0.16], [x, sd - lg, 0.16], 0.6 * lg, 0.6 * lg, up=(0, 0, 1)))
    P.add("leg", _beam([sw - lg, -(sd - lg), 0.2], [-(sw - lg), -(sd - lg), 0.2], 0.6 * lg, 0.6 * lg, up=(0, 0, 1)))
    # back: two posts leaning backwards, a panel and a rail
    tilt, top = p["back_tilt"], p["back_top"]
    dy = (top - sh) * math.tan(tilt)
    for x in (sw - lg, -(sw - lg)):
        P.add("back", _beam([x, sd - lg, sh - stk], [x, sd - lg + dy, top], lg, lg, up=(1, 0, 0)))
    ph = p["panel_h"]
    zc = top - 0.5 * ph - 0.02
    yc = sd - lg + (zc - sh) * math.tan(tilt)
    P.add("back", _box([0.0, yc, zc], [sw - 1.5 * lg, 0.012, 0.5 * ph], bevel=0.005, rotation=_rot_x(-tilt)))
    zr = sh + 0.35 * (top - sh)
    P.add(
        "back",
        _beam(
            [sw - lg, sd - lg + (zr - sh) * math.tan(tilt), zr],
            [-(sw - lg), sd - lg + (zr - sh) * math.tan(tilt), zr],
            0.5 * lg,
            0.01,
            up=(0, 0, 1),
        ),
    )
    return P


def _office_chair(p: dict) -> _Parts:
    P = _Parts(CHAIR_PARTS)
    sh, br = p["seat_h"], p["base_r"]
    # five-star base; the first arm points to the front (-Y), so front and back differ
    hub_z = 0.09
    P.add("base", _cylinder([0, 0, hub_z - 0.035], [0, 0, hub_z + 0.03], 0.05, K=12))
    for i in range(5):
        a = 2 * math.pi * i / 5
        d = np.array([math.sin(a), -math.cos(a), 0.0])
        end = d * br + [0, 0, 0.055]
        P.add("base", _beam([0, 0, hub_z], end, 0.022, 0.02, up=(0, 0, 1)))
        P.add("caster", _ellipsoid(end + [0, 0, -0.03], [0.022, 0.03, 0.028], n_lat=5, K=8))
    # gas column
    P.add("base", _cylinder([0, 0, hub_z], [0, 0, sh - 0.12], 0.032, K=12))
    P.add("base", _cylinder([0, 0, sh - 0.2], [0, 0, sh - 0.06], 0.022, K=10))
    P.add("base", _box([0.0, 0.02, sh - 0.07], [0.12, 0.14, 0.02]))
    # cushion seat
    sw, sd, stk = p["seat_w"] / 2, p["seat_d"] / 2, p["seat_t"]
    P.add("seat", _box([0.0, 0.0, sh], [sw, sd, stk / 2], bevel=0.03))
    # back: support bar and a tall rounded, tilted panel
    tilt = p["back_tilt"]
    bz0, bz1 = sh + 0.1, sh + 0.1 + p["back_h"]
    by = sd + 0.03
    P.add("back", _beam([0.0, sd - 0.1, sh - 0.06], [0.0, by + 0.03, sh - 0.06], 0.03, 0.012, up=(0, 0, 1)))
    P.add(
        "back",
        _beam(
            [0.0, by + 0.03, sh - 0.06],
            [0.0, by + 0.01 + (0.3 * (bz1 - bz0)) * math.tan(tilt), bz0 + 0.3 * (bz1 - bz0)],
            0.03,
            0.012,
            up=(0, 1, 0),
        ),
    )
    ring = _superellipse(p["back_w"] / 2, 0.03, 3.0, 16)
    rings = []
    for t in np.linspace(0.0, 1.0, 6):
        z = bz0 + t * (bz1 - bz0)
        width = 0.85 + 0.3 * math.sin(math.pi * t)  # wider in the middle, rounded top
        rings.append(np.c_[ring[:, 0] * width, by + 0.04 + ring[:, 1] + (z - bz0) * math.tan(tilt), np.full(16, z)])
    P.add("back", _loft(np.stack(rings)))
    # armrests
    ax = sw + 0.01
    for s in (1.0, -1.0):
        P.add(
            "arm",
            _beam([s * (ax - 0.04), 0.05, sh - 0.03], [s * ax, 0.05, sh + p["arm_h"]], 0.015, 0.025, up=(0, 1, 0)),
        )
        P.add("arm", _box([s * ax, 0.02, sh + p["arm_h"] + 0.015], [0.035, 0.13, 0.018], bevel=0.01))
    return P


def _bar_stool(p: dict) -> _Parts:
    P = _Parts(CHAIR_PARTS)
    sh, sr = p["seat_h"], p["seat_r"]
    P.add("seat", _cylinder([0, 0, sh - p["seat_t"]], [0, 0, sh], sr, K=20))
    top_r, foot_r = p["leg_top"], p["leg_foot"]
    for i in range(4):  # splayed legs at the diagonals
        a = math.pi / 4 + i * math.pi / 2
        d = np.array([math.cos(a), math.sin(a), 0.0])
        P.add("leg", _tube([d * foot_r, d * top_r + [0, 0, sh - p["seat_t"]]], p["leg_t"], K=8))
    # foot-rest ring at the legs' radius
    fz = p["foot_z"]
    # the ring meets each leg where the leg's radial distance is the ring's radius
    rr = foot_r + (top_r - foot_r) * fz / (sh - p["seat_t"])
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    P.add("leg", _tube(np.c_[rr * np.cos(ang), rr * np.sin(ang), np.full(24, fz)], 0.011, K=6, closed=True))
    # low back: two posts and a curved band at the rear (+Y)
    bt = p["back_top"]
    for s in (1.0, -1.0):
        P.add("back", _tube([[s * 0.1, 0.75 * sr, sh - 0.01], [s * 0.11, 0.95 * sr, bt - 0.02]], 0.012, K=6))
    half = p["band_half_angle"]
    P.add(
        "back",
        _arc_slab(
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


def _armchair(p: dict) -> _Parts:
    P = _Parts(CHAIR_PARTS)
    W, D = p["width"] / 2, p["depth"] / 2
    lh, fh = p["leg_h"], p["frame_h"]
    for x in (W - 0.05, -(W - 0.05)):
        for y in (D - 0.05, -(D - 0.05)):
            P.add("leg", _cylinder([x, y, 0.0], [x, y, lh + 0.01], 0.022, 0.03, K=10))
    P.add("seat", _box([0.0, 0.0, lh + fh / 2], [W, D, fh / 2], bevel=0.03))
    at = p["arm_w"]
    bd = p["back_d"]
    ct = p["cushion_t"]
    P.add(
        "seat",
        _box([0.0, -0.5 * bd + 0.02, lh + fh + ct / 2], [W - at - 0.005, D - 0.5 * bd - 0.015, ct / 2], bevel=0.04),
    )
    top = p["back_top"]
    tilt = p["back_tilt"]
    zc = 0.5 * (lh + fh + top)
    P.add(
        "back",
        _box(
            [0.0, D - bd / 2 + 0.5 * (top - lh - fh) * math.tan(tilt) * 0.5, zc],
            [W - 0.005, bd / 2, 0.5 * (top - lh - fh)],
            bevel=0.05,
            rotation=_rot_x(-tilt),
        ),
    )
    ah = p["arm_h"]
    for s in (1.0, -1.0):
        P.add("arm", _box([s * (W - at / 2), -0.02, lh + fh + ah / 2], [at / 2, D - 0.03, ah / 2], bevel=0.04))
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


# ----------------------------------------------------------------------------------------
# Bottle. Natural units: metres. Label (or a jug's spout) at the front, -Y.
# ----------------------------------------------------------------------------------------

BOTTLE_PARTS = ("body", "neck", "cap", "label", "handle")
_BOTTLE_K = 24


def _revolve(zs, radius_fn, K=_BOTTLE_K) -> _Prim:
    """Loft along Z of rings ``radius_fn(phi, i) * (sin phi, -cos phi)`` at heights ``zs``."""
    phi = 2 * np.pi * np.arange(K) / K
    d = np.stack([np.sin(phi), -np.cos(phi)], -1)
    rings = [np.c_[np.asarray(radius_fn(phi, i))[:, None] * d, np.full(K, z)] for i, z in enumerate(zs)]
    return _loft(np.stack(rings))


def _bottle_body(P: _Parts, zs, rs, neck_from, radius_shape=None):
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


def _label(P: _Parts, radius_at_z, z0, z1, half_angle, n=10):
    """Label patch centred on the front (-Y) between heights z0 and z1."""
    P.add("label", _arc_slab(radius_at_z, -half_angle, half_angle, np.linspace(z0, z1, 3), 0.002, 0.0012, n=n))


def _wine_bottle(p: dict) -> _Parts:
    P = _Parts(BOTTLE_PARTS)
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
    _bottle_body(P, zs, rs, zn)
    P.add("cap", _cylinder([0, 0, h - p["capsule"] * h], [0, 0, h + 0.002], 1.14 * nr, K=_BOTTLE_K))
    _label(
        P, lambda phi, z: np.full_like(phi, r), p["label_z"] * zb, (p["label_z"] + p["label_h"]) * zb, p["label_angle"]
    )
    return P


def _water_bottle(p: dict) -> _Parts:
    P = _Parts(BOTTLE_PARTS)
    r, h, nr = p["radius"], p["height"], p["neck_r"]
    zb = p["body_h"] * h
    zn = h - 0.03 * h
    g = p["groove_z"] * zb
    zs = [0.0, 0.005, 0.012, g - 0.006, g, g + 0.006, zb, zb + 0.35 * (zn - zb), zb + 0.75 * (zn - zb), zn, h]
    rs = [0.85 * r, 0.97 * r, r, r, 0.9 * r, r, r, 0.8 * r, 0.5 * r, nr, nr]
    _bottle_body(P, zs, rs, zb + 0.6 * (zn - zb))
    P.add("cap", _cylinder([0, 0, h - 0.02 * h], [0, 0, h + p["cap_h"] * h], 1.12 * nr, K=_BOTTLE_K))
    _label(P, lambda phi, z: np.full_like(phi, r), g + 0.02 * h, zb - 0.02 * h, p["label_angle"])
    return P


def _jug(p: dict) -> _Parts:
    P = _Parts(BOTTLE_PARTS)
    r, h = p["radius"], p["height"]
    zs = [0.0, 0.006, 0.25 * h, 0.5 * h, 0.78 * h, 0.9 * h, h - 0.004, h]
    rs = [0.85 * r, 0.88 * r, r, 0.96 * r, p["waist"] * r, p["waist"] * r * 1.04, p["rim"] * r, p["rim"] * r * 0.97]
    spout = p["spout"]

    def shape(phi, i, base):
        # the spout: the top rings bulge towards the front (-Y, phi = 0)
        w = (0.0, 0.0, 0.0, 0.0, 0.0, 0.25, 1.0, 1.0)[i]
        return base * (1.0 + w * spout * np.clip(np.cos(phi), 0.0, None) ** 6)

    _bottle_body(P, zs, rs, 0.86 * h, shape)
    # handle at the back (+Y): a C-shaped tube whose ends sink into the body
    ang = np.linspace(-1.35, 1.35, 12)
    zc = p["handle_z"] * h
    hy, hz = p["handle_reach"] * r, p["handle_h"] * h / 2
    path = np.c_[np.zeros_like(ang), 0.82 * r + hy * np.cos(ang), zc + hz * np.sin(ang)]
    P.add("handle", _tube(path, p["handle_t"] * r, K=8))
    return P


def _flask(p: dict) -> _Parts:
    P = _Parts(BOTTLE_PARTS)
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

    _bottle_body(P, zs, np.zeros(len(zs)), zb + 0.06 * h, radius)
    P.add("cap", _cylinder([0, 0, h - 0.25 * (h - zb)], [0, 0, h + p["cap_h"] * h], 1.25 * nr, K=_BOTTLE_K))
    P.add(
        "label",
        _arc_slab(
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


# ----------------------------------------------------------------------------------------
# Colours: (prototype RGB, hue range, saturation range, value range) per part
# ----------------------------------------------------------------------------------------

_Swatch = tuple[tuple[float, float, float], tuple[float, float], tuple[float, float], tuple[float, float]]

_PALETTES: dict[str, dict[str, _Swatch]] = {
    "car": {
        "body": ((0.7, 0.1, 0.1), (0.0, 1.0), (0.1, 0.9), (0.35, 0.95)),
        "window": ((0.12, 0.15, 0.2), (0.5, 0.7), (0.1, 0.4), (0.08, 0.3)),
        "tyre": ((0.06, 0.06, 0.06), (0.0, 1.0), (0.0, 0.1), (0.03, 0.14)),
        "rim": ((0.7, 0.7, 0.72), (0.0, 1.0), (0.0, 0.08), (0.45, 0.9)),
        "headlight": ((0.95, 0.95, 0.85), (0.1, 0.18), (0.0, 0.25), (0.85, 1.0)),
        "taillight": ((0.8, 0.05, 0.05), (0.97, 1.03), (0.75, 1.0), (0.6, 0.95)),
        "bumper": ((0.2, 0.2, 0.2), (0.0, 1.0), (0.0, 0.15), (0.1, 0.6)),
        "grille": ((0.1, 0.1, 0.1), (0.0, 1.0), (0.0, 0.1), (0.05, 0.3)),
    },
    "aeroplane": {
        "fuselage": ((0.92, 0.92, 0.94), (0.0, 1.0), (0.0, 0.3), (0.55, 0.98)),
        "wing": ((0.8, 0.82, 0.85), (0.0, 1.0), (0.0, 0.3), (0.45, 0.95)),
        "tail": ((0.1, 0.2, 0.6), (0.0, 1.0), (0.3, 0.9), (0.3, 0.9)),
        "engine": ((0.55, 0.55, 0.6), (0.0, 1.0), (0.0, 0.2), (0.25, 0.75)),
        "window": ((0.1, 0.12, 0.18), (0.5, 0.7), (0.1, 0.5), (0.05, 0.25)),
        "propeller": ((0.15, 0.15, 0.15), (0.0, 1.0), (0.0, 0.2), (0.05, 0.4)),
        "gear": ((0.3, 0.3, 0.3), (0.0, 1.0), (0.0, 0.1), (0.1, 0.5)),
    },
    "chair": {
        "seat": ((0.55, 0.35, 0.2), (0.0, 1.0), (0.1, 0.8), (0.25, 0.9)),
        "back": ((0.5, 0.32, 0.18), (0.0, 1.0), (0.1, 0.8), (0.25, 0.9)),
        "leg": ((0.4, 0.25, 0.12), (0.0, 0.15), (0.2, 0.7), (0.15, 0.7)),
        "arm": ((0.45, 0.3, 0.15), (0.0, 1.0), (0.1, 0.7), (0.2, 0.8)),
        "base": ((0.2, 0.2, 0.22), (0.0, 1.0), (0.0, 0.15), (0.08, 0.7)),
        "caster": ((0.05, 0.05, 0.05), (0.0, 1.0), (0.0, 0.1), (0.02, 0.2)),
    },
    "bottle": {
        "body": ((0.1, 0.35, 0.15), (0.0, 1.0), (0.2, 0.9), (0.15, 0.8)),
        "neck": ((0.1, 0.33, 0.14), (0.0, 1.0), (0.2, 0.9), (0.15, 0.8)),
        "cap": ((0.6, 0.1, 0.1), (0.0, 1.0), (0.3, 1.0), (0.3, 0.95)),
        "label": ((0.93, 0.9, 0.8), (0.0, 1.0), (0.0, 0.5), (0.7, 1.0)),
        "handle": ((0.12, 0.36, 0.16), (0.0, 1.0), (0.2, 0.9), (0.15, 0.8)),
    },
}
# parts that usually share another part's material: part -> (source part, probability)
_SHARED_COLOUR = {
    "car": {"bumper": ("body", 0.3)},
    "chair": {"back": ("seat", 0.6), "arm": ("seat", 0.6)},
    "bottle": {"neck": ("body", 0.8), "handle": ("body", 0.8)},
}


def _part_colours(category: str, part_names, rng: np.random.Generator | None) -> torch.Tensor:
    """(P, 3) RGB per part: the palette's prototype colours, or random ones from its HSV ranges."""
    pal = _PALETTES[category]
    out = {}
    for name in part_names:
        proto, h, s, v = pal[name]
        if rng is None:
            out[name] = proto
        else:
            out[name] = colorsys.hsv_to_rgb(rng.uniform(*h) % 1.0, rng.uniform(*s), rng.uniform(*v))
    if rng is not None:
        for name, (src, prob) in _SHARED_COLOUR.get(category, {}).items():
            if rng.uniform() < prob:  # same material, slightly different shade
                out[name] = tuple(np.clip(np.asarray(out[src]) * rng.uniform(0.9, 1.1), 0.0, 1.0))
    return torch.tensor([out[n] for n in part_names], dtype=torch.float32)


# ----------------------------------------------------------------------------------------
# Registry, category table, sizing
# ----------------------------------------------------------------------------------------

_SUBTYPES: dict[str, tuple[tuple[str, dict], ...]] = {
    "car": _CAR_SUBTYPES,
    "aeroplane": _AEROPLANE_SUBTYPES,
    "chair": _CHAIR_SUBTYPES,
    "bottle": _BOTTLE_SUBTYPES,
}


def _builder(category: str, name: str) -> Callable[[dict], _Parts]:
    if category == "car":
        return lambda p: _car(_car_fix(p))
    return {"aeroplane": _AEROPLANE_BUILDERS, "chair": _CHAIR_BUILDERS, "bottle": _BOTTLE_BUILDERS}[category][name]


def _spec(name, parts, crop, dist, elev, theta, max_fill) -> CategorySpec:
    subtypes = tuple(n for n, _ in _SUBTYPES[name])
    return CategorySpec(
        name=name,
        num_subtypes=len(subtypes),
        subtype_names=subtypes,
        part_names=parts,
        crop_size=crop,
        init_distance=dist,
        azimuth_range=(0.0, 2 * math.pi),
        elevation_range=elev,
        theta_range=theta,
        max_fill=max_fill,
    )


#: The per-category constants (crop sizes and distances as NeMo uses them for PASCAL3D+).
CATEGORIES: dict[str, CategorySpec] = {
    "car": _spec("car", CAR_PARTS, (256, 672), 5.0, (-0.05, 0.2), (-0.06, 0.06), 0.92),
    "aeroplane": _spec("aeroplane", AEROPLANE_PARTS, (320, 1024), 7.0, (-0.1, 0.17), (-0.05, 0.05), 0.88),
    "chair": _spec("chair", CHAIR_PARTS, (544, 384), 4.0, (-0.1, 0.5), (-0.15, 0.15), 0.92),
    "bottle": _spec("bottle", BOTTLE_PARTS, (512, 736), 5.75, (-0.15, 0.4), (-0.1, 0.1), 0.88),
}


def _design_views(spec: CategorySpec, n_azimuth: int = 24, n_elevation: int = 7, n_theta: int = 5):
    """(azimuth, elevation, theta), each (B,): the grid over the suggested ranges that sizing uses.

    Interior elevations matter: a tall object's image is highest at an elevation inside
    the range (``h cos e + depth sin e``), not at its ends.
    """
    az = np.linspace(spec.azimuth_range[0], spec.azimuth_range[1], n_azimuth, endpoint=False)
    el = _grid(spec.elevation_range, n_elevation)
    th = _grid(spec.theta_range, n_theta)
    grid = np.array(np.meshgrid(az, el, th, indexing="ij")).reshape(3, -1)
    return grid[0], grid[1], grid[2]


def _grid(rng: tuple[float, float], n: int) -> np.ndarray:
    """``n`` evenly spaced values over a range, plus 0 when it lies inside."""
    values = set(np.linspace(rng[0], rng[1], n).tolist())
    if rng[0] <= 0.0 <= rng[1]:
        values.add(0.0)
    return np.array(sorted(values))


def view_fill(verts_obj: torch.Tensor, spec: CategorySpec, azimuth, elevation, theta, distance=None) -> torch.Tensor:
    """How much of the crop a shape covers in each view.

    Args:
        verts_obj: (V, 3) CAD-frame vertices.
        spec: the category (crop size and camera).
        azimuth, elevation, theta: (B,) radians.
        distance: (B,) or scalar; default ``spec.init_distance``.
    Returns:
        (B, 2) largest distance of a projected vertex from the crop centre along x and y,
        as a fraction of half the crop width / height (<= 1: inside the crop).
    """
    verts = torch.as_tensor(verts_obj, dtype=torch.float64)
    cam = spec.camera(azimuth, elevation, theta, distance, dtype=torch.float64)
    pix = cam.to_pixels(verts)
    H, W = spec.crop_size
    fx = (pix[..., 0] - W / 2).abs().amax(-1) / (W / 2)
    fy = (pix[..., 1] - H / 2).abs().amax(-1) / (H / 2)
    return torch.stack([fx, fy], -1)


def _normalise(verts: np.ndarray, spec: CategorySpec, target: float) -> np.ndarray:
    """Centre the bounding box at the origin and scale so the extreme design view spans ``target``."""
    lo, hi = verts.min(0), verts.max(0)
    verts = (verts - 0.5 * (lo + hi)) / (hi - lo).max()  # largest side 1: camera safely outside
    views = _design_views(spec)
    # pixel coordinates are linear-fractional in the point, so their extremes over the
    # shape are reached at vertices of its convex hull: project only those
    hull = torch.from_numpy(verts[ConvexHull(verts).vertices])
    cam = spec.camera(*views, dtype=torch.float64)
    rotated = (hull @ cam.R_cam_obj.transpose(-1, -2)).numpy()  # (B, N, 3), scale-free
    H, W = spec.crop_size
    fp, d = spec.viewport * spec.focal, spec.init_distance
    scale = 1.0
    for _ in range(20):  # perspective makes the fill slightly non-linear in the scale
        depth = d - scale * rotated[..., 2]
        fill = max(
            float(np.abs(fp * scale * rotated[..., 0] / depth).max()) / (W / 2),
            float(np.abs(fp * scale * rotated[..., 1] / depth).max()) / (H / 2),
        )
        if abs(fill / target - 1.0) < 1e-6:
            break
        scale *= target / fill
    return verts * scale


# ----------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------


def _check(category: str, subtype: int) -> CategorySpec:
    if category not in CATEGORIES:
        raise ShapeSpecError(f"category: unknown category {category!r}; expected one of {sorted(CATEGORIES)}")
    spec = CATEGORIES[category]
    if isinstance(subtype, bool) or not isinstance(subtype, (int, np.integer)) or not 1 <= subtype <= spec.num_subtypes:
        raise ShapeSpecError(f"subtype: {category} subtypes are 1..{spec.num_subtypes}; got {subtype!r}")
    return spec


def _make(category: str, subtype: int, rng: np.random.Generator | None) -> Instance:
    spec = _check(category, subtype)
    name, table = _SUBTYPES[category][subtype - 1]
    if rng is None:
        params = {k: float(v[0]) for k, v in table.items()}
    else:
        params = {k: float(v[0] * (1.0 + rng.uniform(-v[1], v[1]))) for k, v in table.items()}
    parts = _builder(category, name)(params)
    verts, faces, face_part = parts.build()
    colours = _part_colours(category, spec.part_names, rng)
    if rng is None:
        target = spec.max_fill
        seed = zlib.crc32(f"{category}/{subtype}".encode()) & 0x7FFFFFFF
    else:
        target = spec.max_fill * rng.uniform(*spec.instance_fill_range)
        seed = int(rng.integers(0, 2**31 - 1))
    verts = _normalise(verts, spec, target)
    mesh = Mesh(torch.from_numpy(verts).to(torch.float32), torch.from_numpy(np.ascontiguousarray(faces)))
    return Instance(
        mesh=mesh,
        face_part=torch.from_numpy(face_part),
        part_names=spec.part_names,
        part_colors=colours,
        texture_seed=seed,
        category=category,
        subtype=int(subtype),
    )


@lru_cache(maxsize=None)
def _prototype(category: str, subtype: int) -> Instance:
    return _make(category, subtype, None)


def subtype_mesh(category: str, subtype: int) -> Instance:
    """The deterministic prototype ("CAD model") of a subtype.

    Args:
        category: a key of :data:`CATEGORIES`.
        subtype: 1-based subtype, ``1 .. CATEGORIES[category].num_subtypes``.
    Returns:
        Instance with the prototype's proportions and fixed default colours.
    Raises:
        ShapeSpecError: unknown category or subtype out of range.
    """
    proto = _prototype(category, int(subtype) if isinstance(subtype, np.integer) else subtype)
    # hand out copies: the cached tensors must not be changed in place by a caller
    return Instance(
        mesh=Mesh(proto.mesh.vertices.clone(), proto.mesh.faces.clone()),
        face_part=proto.face_part.clone(),
        part_names=proto.part_names,
        part_colors=proto.part_colors.clone(),
        texture_seed=proto.texture_seed,
        category=proto.category,
        subtype=proto.subtype,
    )


def sample_instance(category: str, subtype: int, rng: np.random.Generator) -> Instance:
    """A random instance of a subtype: varied proportions, part colours, size and texture seed.

    Every shape parameter of the subtype is multiplied by ``1 + U(-v, v)`` with its own
    ``v`` (10-20 %, smaller for parameters the look depends on); the topology (faces
    and part ids) stays the prototype's. Deterministic for a given generator state.

    Args:
        category: a key of :data:`CATEGORIES`.
        subtype: 1-based subtype.
        rng: numpy random Generator (consumed).
    Raises:
        ShapeSpecError: unknown category, subtype out of range, or ``rng`` not a Generator.
    """
    _check(category, subtype)
    if not isinstance(rng, np.random.Generator):
        raise ShapeSpecError(f"rng: expected a numpy.random.Generator; got {type(rng).__name__}")
    return _make(category, int(subtype), rng)
