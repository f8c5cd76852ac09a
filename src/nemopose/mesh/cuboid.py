"""Cuboid meshes: the neural mesh's geometry in NeMo.

NeMo does not use the CAD models themselves but a box around them whose surface is
covered by an (approximately) uniform grid of vertices:

* the box: per axis the narrowest interval holding 99 % of the CAD vertices (by count),
  so a few stray vertices (antennas, mirrors) do not inflate it;
* the grid: spacing ``s = sqrt(A / N)`` with ``A`` the box surface area and ``N`` the
  target number of vertices; each box face gets ``max(2, round(L / s))`` vertices along
  each of its edges of length ``L``. As in the published release, the six face grids are
  independent, so vertices on the box edges appear once per face touching them (a unit
  cube with ``N = 1000`` gets ``6 * 13**2 = 1014`` vertices, ``6 * 12**2 * 2`` triangles);
* triangles wind counter-clockwise seen from outside (normals point out).

SingleCuboid uses one box over all CAD subtypes of a class, MultiCuboid one per subtype.

``rule="release"`` (:func:`release_cuboid_mesh`) makes the published release's cuboid files
instead, vertex for vertex: the feature banks of the release's trained models follow their
vertex order (``docs/release-models.md``). Its box holds ``int(0.99 V) + 1`` of the ``V``
vertices per axis, its grids have ``int(L / e + 1)`` vertices along an edge of length ``L``
(``e = sqrt(A / 1000)``), and its faces come in another order with the release's winding.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import torch

from .io import read_mesh, write_off
from .types import Mesh

__all__ = [
    "fit_box",
    "cuboid_mesh",
    "single_cuboid",
    "multi_cuboid",
    "make_cuboids",
    "fit_box_release",
    "release_cuboid_mesh",
    "CUBOID_MODES",
    "CUBOID_RULES",
]

CUBOID_MODES = ("single", "multi")
#: ``nemopose``: this project's grid (:func:`cuboid_mesh`); ``release``: the published release's
#: files, whose vertex order its trained feature banks follow (:func:`release_cuboid_mesh`).
CUBOID_RULES = ("nemopose", "release")

# For each box face: (normal axis, side (0 = min, 1 = max), axis u, axis w) with
# u x w = the outward normal, so the cell (u, w) -> (u+1, w) -> (u+1, w+1) is
# counter-clockwise seen from outside.
_FACES = (
    (0, 1, 1, 2),  # +x: y x z = +x
    (0, 0, 2, 1),  # -x: z x y = -x
    (1, 1, 2, 0),  # +y: z x x = +y
    (1, 0, 0, 2),  # -y: x x z = -y
    (2, 1, 0, 1),  # +z: x x y = +z
    (2, 0, 1, 0),  # -z: y x x = -z
)

_CAD_NAME = re.compile(r"^(\d{2})\.(off|obj)$", re.IGNORECASE)


def fit_box(vertices: torch.Tensor, coverage: float = 0.99) -> torch.Tensor:
    """Per axis, the narrowest interval that holds ``coverage`` of the vertices by count.

    With ``n`` vertices the interval holds ``k = ceil(coverage * n)`` of them: among the
    sorted coordinates ``x_(0) <= ... <= x_(n-1)`` it is ``[x_(i), x_(i+k-1)]`` for the
    ``i`` minimising the width (the first such ``i`` on ties). ``coverage = 1`` gives the
    plain bounding box.

    Args:
        vertices: (V, 3) float.
        coverage: fraction in (0, 1].
    Returns:
        (2, 3): row 0 the box minimum, row 1 the maximum, per axis (x, y, z).
    """
    vertices = torch.as_tensor(vertices)
    if vertices.dim() != 2 or vertices.shape[1] != 3 or vertices.shape[0] == 0:
        raise ValueError(f"expected vertices of shape (V, 3) with V > 0; got {tuple(vertices.shape)}")
    if not 0.0 < coverage <= 1.0:
        raise ValueError(f"expected coverage in (0, 1]; got {coverage}")
    if not vertices.is_floating_point():
        vertices = vertices.to(torch.get_default_dtype())
    n = vertices.shape[0]
    # The small tolerance keeps e.g. 0.99 * 100 from rounding up to 100 through float error.
    k = min(n, max(1, math.ceil(coverage * n - 1e-9)))
    x = vertices.sort(dim=0).values  # (V, 3), each column sorted
    widths = x[k - 1 :] - x[: n - k + 1]  # (n - k + 1, 3): width of the window starting at i
    start = widths.argmin(dim=0)  # (3,); argmin returns the first minimum
    axes = torch.arange(3, device=vertices.device)
    return torch.stack([x[start, axes], x[start + k - 1, axes]])


def _edge_counts(size: torch.Tensor, target_vertices: int) -> list[int]:
    """Vertices per box edge along x, y, z: ``max(2, round(L / sqrt(A / N)))``."""
    lx, ly, lz = (float(v) for v in size)
    area = 2.0 * (lx * ly + ly * lz + lz * lx)
    spacing = math.sqrt(area / target_vertices)
    # Round half up (not Python's round-half-even), so the count is monotone in L.
    return [max(2, int(math.floor(length / spacing + 0.5))) for length in (lx, ly, lz)]


def cuboid_mesh(box_min, box_max, target_vertices: int = 1000) -> Mesh:
    """A box surface covered by regular vertex grids, about ``target_vertices`` vertices.

    Args:
        box_min, box_max: (3,) corners of the box (``box_max > box_min`` on every axis).
        target_vertices: the ``N`` in the grid spacing ``sqrt(A / N)``.
    Returns:
        Mesh in the box's frame. Vertices: for each box face in the order +x, -x, +y, -y,
        +z, -z a grid ``(n_u, n_w)`` stored row-major (``u`` slow, ``w`` fast), ``u x w``
        the outward normal. Faces: two triangles per grid cell, counter-clockwise seen
        from outside. The dtype is that of ``box_min`` when floating, else the default.
    """
    box_min = torch.as_tensor(box_min)
    box_max = torch.as_tensor(box_max)
    dtype = box_min.dtype if box_min.is_floating_point() else torch.get_default_dtype()
    lo = box_min.detach().to(torch.float64).cpu().reshape(-1)
    hi = box_max.detach().to(torch.float64).cpu().reshape(-1)
    if lo.shape != (3,) or hi.shape != (3,):
        raise ValueError(f"expected box_min and box_max of shape (3,); got {tuple(lo.shape)} and {tuple(hi.shape)}")
    if not bool(torch.isfinite(lo).all() and torch.isfinite(hi).all()):
        raise ValueError("expected finite box corners")
    if not bool((hi > lo).all()):
        raise ValueError(f"expected box_max > box_min on every axis; got min {lo.tolist()}, max {hi.tolist()}")
    if int(target_vertices) < 1:
        raise ValueError(f"expected target_vertices >= 1; got {target_vertices}")

    counts = _edge_counts(hi - lo, int(target_vertices))
    ticks = [torch.linspace(float(lo[a]), float(hi[a]), counts[a], dtype=torch.float64) for a in range(3)]
    vertices, faces, offset = [], [], 0
    for normal, side, u, w in _FACES:
        nu, nw = counts[u], counts[w]
        grid = torch.empty(nu, nw, 3, dtype=torch.float64)
        grid[..., normal] = hi[normal] if side else lo[normal]
        grid[..., u] = ticks[u][:, None]
        grid[..., w] = ticks[w][None, :]
        vertices.append(grid.reshape(-1, 3))
        idx = torch.arange(nu * nw).reshape(nu, nw) + offset
        v00, v10 = idx[:-1, :-1], idx[1:, :-1]
        v11, v01 = idx[1:, 1:], idx[:-1, 1:]
        tri_a = torch.stack([v00, v10, v11], dim=-1).reshape(-1, 3)
        tri_b = torch.stack([v00, v11, v01], dim=-1).reshape(-1, 3)
        # Interleave so that the two triangles of a cell are neighbours in the face list.
        faces.append(torch.stack([tri_a, tri_b], dim=1).reshape(-1, 3))
        offset += nu * nw
    return Mesh(torch.cat(vertices).to(dtype), torch.cat(faces))


def fit_box_release(vertices: torch.Tensor, coverage: float = 0.99) -> torch.Tensor:
    """The release's box: per axis, among the sorted coordinates ``v_0 <= ... <= v_{V-1}``
    and with ``s = int(coverage * V)``, the narrowest interval ``[v_i, v_{i+s}]`` (the first
    ``i`` on ties). It holds ``s + 1`` vertices, one more than :func:`fit_box`'s
    ``ceil(coverage * V)`` when ``coverage * V`` is whole.

    Args:
        vertices: (V, 3) float.
    Returns:
        (2, 3) float64: row 0 the box minimum, row 1 the maximum, per axis (x, y, z).
    """
    vertices = torch.as_tensor(vertices)
    if vertices.dim() != 2 or vertices.shape[1] != 3 or vertices.shape[0] == 0:
        raise ValueError(f"expected vertices of shape (V, 3) with V > 0; got {tuple(vertices.shape)}")
    if not 0.0 < coverage <= 1.0:
        raise ValueError(f"expected coverage in (0, 1]; got {coverage}")
    x = vertices.detach().to(torch.float64).cpu().sort(dim=0).values  # (V, 3), each column sorted
    n = x.shape[0]
    s = min(int(coverage * n), n - 1)
    widths = x[s:] - x[: n - s]  # (n - s, 3): width of [v_i, v_{i+s}]
    start = widths.argmin(dim=0)  # the first minimum
    axes = torch.arange(3)
    return torch.stack([x[start, axes], x[start + s, axes]])


# The release's face grids, in its order: (the face's fixed axis, min (0) or max (1), the
# axis along a row (fastest), the axis across rows).
_RELEASE_GRIDS = ((2, 0, 0, 1), (2, 1, 0, 1), (1, 0, 0, 2), (1, 1, 0, 2), (0, 0, 1, 2), (0, 1, 1, 2))


def release_cuboid_mesh(box_min, box_max, target_vertices: int = 1000) -> Mesh:
    """The release's cuboid mesh of a box, vertex for vertex and face for face.

    Edge length ``e = sqrt(A / target_vertices)`` (``A`` the box's surface area); along an
    axis of extent ``L`` the grid has ``int(L / e + 1)`` evenly spaced vertices, both ends
    included. Six grids, each with its own vertices (corner and edge vertices repeat),
    in the order z = min, z = max (x fastest, then y), y = min, y = max (x fastest, then
    z), x = min, x = max (y fastest, then z). In a grid of rows of ``L`` vertices starting
    at vertex ``b``, cell ``(r, c)`` (rows ``r``, then columns ``c``) gives the triangles
    ``(b + rL + c, b + rL + c + 1, b + (r+1)L + c)`` and
    ``(b + (r+1)L + c + 1, b + rL + c + 1, b + (r+1)L + c)``, in that order. (The winding is
    the release's: not outward on every face; nemopose's rasterizer culls no faces.)

    Args:
        box_min, box_max: (3,) corners (``box_max > box_min`` on every axis).
    Returns:
        float64 :class:`Mesh`.
    """
    lo = torch.as_tensor(box_min).detach().to(torch.float64).cpu().reshape(-1)
    hi = torch.as_tensor(box_max).detach().to(torch.float64).cpu().reshape(-1)
    if lo.shape != (3,) or hi.shape != (3,) or not bool((hi > lo).all()):
        raise ValueError(f"expected box corners of shape (3,) with box_max > box_min; got {lo.tolist()}, {hi.tolist()}")
    extent = hi - lo
    area = 2.0 * float(extent[0] * extent[1] + extent[1] * extent[2] + extent[2] * extent[0])
    edge = math.sqrt(area / int(target_vertices))
    counts = [int(float(extent[a]) / edge + 1) for a in range(3)]
    ticks = [torch.linspace(float(lo[a]), float(hi[a]), counts[a], dtype=torch.float64) for a in range(3)]
    vertices, faces, base = [], [], 0
    for fixed, side, fast, slow in _RELEASE_GRIDS:
        L, rows = counts[fast], counts[slow]
        grid = torch.empty(rows, L, 3, dtype=torch.float64)
        grid[..., fixed] = hi[fixed] if side else lo[fixed]
        grid[..., fast] = ticks[fast][None, :]
        grid[..., slow] = ticks[slow][:, None]
        vertices.append(grid.reshape(-1, 3))
        r, c = torch.meshgrid(torch.arange(rows - 1), torch.arange(L - 1), indexing="ij")
        v = base + r.reshape(-1) * L + c.reshape(-1)  # the cell's (r, c) corner
        first = torch.stack([v, v + 1, v + L], dim=1)
        second = torch.stack([v + L + 1, v + 1, v + L], dim=1)
        faces.append(torch.stack([first, second], dim=1).reshape(-1, 3))
        base += rows * L
    return Mesh(torch.cat(vertices), torch.cat(faces))


def single_cuboid(meshes, target_vertices: int = 1000, coverage: float = 0.99) -> Mesh:
    """SingleCuboid: one box fitted to the vertices of all ``meshes`` together."""
    meshes = list(meshes)
    if not meshes:
        raise ValueError("expected at least one mesh")
    all_vertices = torch.cat([m.vertices.to(torch.float64) for m in meshes])
    box = fit_box(all_vertices, coverage)
    return cuboid_mesh(box[0].to(meshes[0].vertices.dtype), box[1].to(meshes[0].vertices.dtype), target_vertices)


def multi_cuboid(meshes, target_vertices: int = 1000, coverage: float = 0.99) -> list[Mesh]:
    """MultiCuboid: one box per mesh (per CAD subtype), in the order given."""
    out = []
    for mesh in meshes:
        box = fit_box(mesh.vertices, coverage)
        out.append(cuboid_mesh(box[0], box[1], target_vertices))
    if not out:
        raise ValueError("expected at least one mesh")
    return out


def _cad_files(cad_dir: Path) -> list[tuple[int, Path]]:
    """``(number, path)`` of the ``NN.off`` / ``NN.obj`` files (two digits, 1-based) of a
    CAD folder (PASCAL3D+'s ``CAD/<cls>/``), by number; ValueError when a number has both."""
    found: dict[int, Path] = {}
    for p in sorted(cad_dir.iterdir()):
        match = _CAD_NAME.match(p.name)
        if match and int(match.group(1)) >= 1 and p.is_file():
            number = int(match.group(1))
            if number in found:
                raise ValueError(
                    f"{cad_dir}: subtype {number:02d} has two CAD files, {found[number].name} and {p.name}; keep one"
                )
            found[number] = p
    return sorted(found.items())


def make_cuboids(
    cad_dir, out_dir, mode: str = "multi", target_vertices: int = 1000, coverage: float = 0.99, rule: str = "nemopose"
) -> list[Path]:
    """Build the cuboid meshes of one class from its PASCAL3D+ CAD folder.

    Reads every ``NN.off`` or ``NN.obj`` (two digits, 1-based) in ``cad_dir``
    (``CAD/<cls>/``); other files are ignored. ``mode="multi"`` writes one cuboid per
    subtype under the subtype's own number (``out_dir/01.off``, ``02.off``, ...), so
    ``cad_index`` keeps addressing the same subtype; ``mode="single"`` writes one cuboid
    over all subtypes to ``out_dir/01.off``. ``rule="release"`` makes the published
    release's files (:func:`fit_box_release`, :func:`release_cuboid_mesh`, OFF with 16
    decimals), which the release's trained feature banks need.
    Files are written atomically; ``out_dir`` is created when missing.

    Returns:
        The paths written, in subtype order.
    """
    if mode not in CUBOID_MODES:
        raise ValueError(f"expected mode in {CUBOID_MODES}; got {mode!r}")
    if rule not in CUBOID_RULES:
        raise ValueError(f"expected rule in {CUBOID_RULES}; got {rule!r}")
    cad_dir, out_dir = Path(cad_dir), Path(out_dir)
    if not cad_dir.is_dir():
        raise ValueError(
            f"{cad_dir}: expected a CAD folder holding 01.off, 02.off, ... (or .obj); it is not a directory"
        )
    files = _cad_files(cad_dir)
    if not files:
        raise ValueError(f"{cad_dir}: expected CAD files named 01.off, 02.off, ... (or 01.obj, ...); found none")
    meshes = [read_mesh(p) for _, p in files]
    fit = fit_box_release if rule == "release" else fit_box
    # a flat CAD (or a tiny --coverage) gives a box of no volume: name the file (single: the union's box)
    if mode == "single":
        boxes = [(fit(torch.cat([m.vertices for m in meshes]), coverage), f"{cad_dir}: the CAD models together", 1)]
    else:
        boxes = [(fit(m.vertices, coverage), str(p), number) for m, (number, p) in zip(meshes, files)]
    for box, what, _ in boxes:
        if not bool((box[1] > box[0]).all()):
            raise ValueError(
                f"{what}: the box holding {coverage:g} of the vertices is flat ({box[0].tolist()} to "
                f"{box[1].tolist()}); "
                "a cuboid needs extent on every axis (a flat CAD model, or raise --coverage)"
            )
    if rule == "release":
        return [
            write_off(release_cuboid_mesh(box[0], box[1], target_vertices), out_dir / f"{number:02d}.off", decimals=16)
            for box, _, number in boxes
        ]
    if mode == "single":
        return [write_off(single_cuboid(meshes, target_vertices, coverage), out_dir / "01.off")]
    cuboids = multi_cuboid(meshes, target_vertices, coverage)
    return [write_off(c, out_dir / f"{number:02d}.off") for c, (number, _) in zip(cuboids, files)]
