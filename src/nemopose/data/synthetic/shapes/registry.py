"""The category registry (:data:`CATEGORIES`), sizing and instance sampling of the
procedural shapes; the package docstring (:mod:`nemopose.data.synthetic.shapes`) gives the
frame, conventions and sizes.

Adding a category: a module like :mod:`.car` (part names, builders, subtype tables,
palette, in one :class:`~.primitives.ShapeFamily`), an entry of ``_FAMILIES`` and one of
:data:`CATEGORIES` (crop and camera constants).
"""

from __future__ import annotations

import colorsys
import math
import zlib
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import torch
from scipy.spatial import ConvexHull

from nemopose.geometry import PascalCamera
from nemopose.mesh.types import Mesh

from . import aeroplane, bottle, car, chair
from .primitives import ShapeFamily


class ShapeSpecError(ValueError):
    """A category name, subtype index or random generator that the shape library rejects."""


@dataclass(frozen=True)
class ShapeCategory:
    """Per-category constants of the synthetic benchmark (read them from :data:`CATEGORIES`).

    Attributes:
        name: category name (a PASCAL3D+ class name).
        num_subtypes: number of procedural subtypes; subtypes are 1-based.
        subtype_names: ``subtype_names[s - 1]`` names subtype ``s``.
        part_names: part names; ``Instance.face_part`` indexes this tuple.
        keypoint_names: the category's semantic 3D keypoints, in their fixed order
            (``Instance.keypoints`` holds those of a subtype).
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
    keypoint_names: tuple[str, ...] = ()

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
        part_names: the category's part names (``ShapeCategory.part_names``).
        part_colors: (P, 3) float32 RGB in [0, 1], one colour per part name.
        texture_seed: seed for the renderer's procedural texture.
        category: the category name.
        subtype: the 1-based subtype.
        keypoints: name -> (3,) float64 CAD-frame point, the category's keypoints this
            subtype has (``ShapeCategory.keypoint_names`` order), moved and scaled with
            the mesh.
    """

    mesh: Mesh
    face_part: torch.Tensor
    part_names: tuple[str, ...]
    part_colors: torch.Tensor
    texture_seed: int
    category: str = ""
    subtype: int = 0
    keypoints: dict = field(default_factory=dict)


#: How each category's shapes are built and coloured (its module's ``FAMILY``).
_FAMILIES: dict[str, ShapeFamily] = {
    "car": car.FAMILY,
    "aeroplane": aeroplane.FAMILY,
    "chair": chair.FAMILY,
    "bottle": bottle.FAMILY,
}


def _part_colours(category: str, part_names, rng: np.random.Generator | None) -> torch.Tensor:
    """(P, 3) RGB per part: the palette's prototype colours, or random ones from its HSV ranges."""
    family = _FAMILIES[category]
    pal = family.palette
    out = {}
    for name in part_names:
        proto, h, s, v = pal[name]
        if rng is None:
            out[name] = proto
        else:
            out[name] = colorsys.hsv_to_rgb(rng.uniform(*h) % 1.0, rng.uniform(*s), rng.uniform(*v))
    if rng is not None:
        for name, (src, prob) in family.shared_colour.items():
            if rng.uniform() < prob:  # same material, slightly different shade
                out[name] = tuple(np.clip(np.asarray(out[src]) * rng.uniform(0.9, 1.1), 0.0, 1.0))
    return torch.tensor([out[n] for n in part_names], dtype=torch.float32)


def _spec(name, crop, dist, elev, theta, max_fill) -> ShapeCategory:
    family = _FAMILIES[name]
    subtypes = tuple(n for n, _ in family.subtypes)
    return ShapeCategory(
        name=name,
        num_subtypes=len(subtypes),
        subtype_names=subtypes,
        part_names=family.part_names,
        crop_size=crop,
        init_distance=dist,
        azimuth_range=(0.0, 2 * math.pi),
        elevation_range=elev,
        theta_range=theta,
        max_fill=max_fill,
        keypoint_names=family.keypoint_names,
    )


#: The per-category constants (crop sizes and distances as NeMo uses them for PASCAL3D+).
CATEGORIES: dict[str, ShapeCategory] = {
    "car": _spec("car", (256, 672), 5.0, (-0.05, 0.2), (-0.06, 0.06), 0.92),
    "aeroplane": _spec("aeroplane", (320, 1024), 7.0, (-0.1, 0.17), (-0.05, 0.05), 0.88),
    "chair": _spec("chair", (544, 384), 4.0, (-0.1, 0.5), (-0.15, 0.15), 0.92),
    "bottle": _spec("bottle", (512, 736), 5.75, (-0.15, 0.4), (-0.1, 0.1), 0.88),
}


def _design_views(spec: ShapeCategory, n_azimuth: int = 24, n_elevation: int = 7, n_theta: int = 5):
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


def view_fill(verts_obj: torch.Tensor, spec: ShapeCategory, azimuth, elevation, theta, distance=None) -> torch.Tensor:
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


def _normalise(verts: np.ndarray, spec: ShapeCategory, target: float, points: dict | None = None):
    """Centre the bounding box at the origin and scale so the extreme design view spans ``target``.

    ``points`` (name -> (3,), e.g. the keypoints) are moved and scaled alike.
    Returns ``(vertices, points)``."""
    lo, hi = verts.min(0), verts.max(0)
    verts = (verts - 0.5 * (lo + hi)) / (hi - lo).max()  # largest side 1: camera safely outside
    points = {
        n: (np.asarray(q, dtype=np.float64) - 0.5 * (lo + hi)) / (hi - lo).max() for n, q in (points or {}).items()
    }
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
    return verts * scale, {n: q * scale for n, q in points.items()}


# ----------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------


def _check(category: str, subtype: int) -> ShapeCategory:
    if category not in CATEGORIES:
        raise ShapeSpecError(f"category: unknown category {category!r}; expected one of {sorted(CATEGORIES)}")
    spec = CATEGORIES[category]
    if isinstance(subtype, bool) or not isinstance(subtype, (int, np.integer)) or not 1 <= subtype <= spec.num_subtypes:
        raise ShapeSpecError(f"subtype: {category} subtypes are 1..{spec.num_subtypes}; got {subtype!r}")
    return spec


def _make(category: str, subtype: int, rng: np.random.Generator | None) -> Instance:
    spec = _check(category, subtype)
    family = _FAMILIES[category]
    name, table = family.subtypes[subtype - 1]
    if rng is None:
        params = {k: float(v[0]) for k, v in table.items()}
    else:
        params = {k: float(v[0] * (1.0 + rng.uniform(-v[1], v[1]))) for k, v in table.items()}
    parts = family.builders[name](params)
    verts, faces, face_part = parts.build()
    unknown = sorted(set(parts.keypoints) - set(family.keypoint_names))
    if unknown:  # a builder's typo would silently drop a keypoint
        raise ShapeSpecError(f"{category} {name}: keypoints {unknown} are not among {list(family.keypoint_names)}")
    colours = _part_colours(category, spec.part_names, rng)
    if rng is None:
        target = spec.max_fill
        seed = zlib.crc32(f"{category}/{subtype}".encode()) & 0x7FFFFFFF
    else:
        target = spec.max_fill * rng.uniform(*spec.instance_fill_range)
        seed = int(rng.integers(0, 2**31 - 1))
    verts, keypoints = _normalise(verts, spec, target, parts.keypoints)
    mesh = Mesh(torch.from_numpy(verts).to(torch.float32), torch.from_numpy(np.ascontiguousarray(faces)))
    return Instance(
        mesh=mesh,
        face_part=torch.from_numpy(face_part),
        part_names=spec.part_names,
        part_colors=colours,
        texture_seed=seed,
        category=category,
        subtype=int(subtype),
        keypoints={n: keypoints[n] for n in family.keypoint_names if n in keypoints},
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
        keypoints={n: q.copy() for n, q in proto.keypoints.items()},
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
