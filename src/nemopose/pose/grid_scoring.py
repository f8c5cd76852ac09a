"""Scoring the initial-pose grid (``grid.init_poses``) and the start shift of ``translation``.

NeMo scores every pose of a fixed grid and refines only the best one. The grid's poses
are the same for every image of a mesh and camera, so :class:`GridScorer` rasterizes them
once (:meth:`GridScorer.fragments`, cached) and keeps, pose by pose, the covered pixels
with their face corners and barycentrics. Scoring an element at every pose is then the
objective's per-pixel rule at those pixels (``objective.object_score`` and
``objective.covered_terms`` in torch, ``kernels.grid_scores_kernel`` on the CPU), summed
per pose into ``S`` and turned into ``L`` by ``objective.loss_from_sum``.

With ``translation`` each element starts with its principal point moved by
:func:`initial_shift` (in feature cells). The poses are scored at that shift rounded to
whole cells: a whole-cell shift moves a rendering by whole pixels, so every element's map
is a window of one rendering on a canvas grown by :func:`shift_range` cells on every side
(:func:`window_pixels`), instead of a rendering per image.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..geometry import PascalCamera
from .kernels import grid_scores_kernel, run_in_threads
from .objective import ImageScores, MeshSet, covered_terms, loss_from_sum, object_score

__all__ = ["GridFragments", "GridScorer", "canvas_cells", "initial_shift", "shift_range", "window_pixels"]

#: Pre-rendered initial grids kept (one per mesh, principal point and viewport).
_GRID_CACHE_SIZE = 32

# Values gathered per chunk by the torch grid scoring (bounds its temporary memory).
_GATHER_BUDGET = 2**24


@dataclass
class GridFragments:
    """Covered pixels of every pre-rendered initial pose of one mesh, pose by pose.

    Entry ``q`` is covered canvas pixel ``pix[q]`` (``i * wc + j`` on the canvas the
    poses were rendered on) at pose ``pose_index[q]``, drawn by the face with vertex ids
    ``corners[q]`` and barycentrics ``bary[q]``. Entries are sorted by pixel, then pose.
    """

    pose_index: torch.Tensor  # (Q,) int64 row of the grid
    pix: torch.Tensor  # (Q,) int64 canvas pixel
    corners: torch.Tensor  # (Q, 3) int64 vertex ids of the mesh
    bary: torch.Tensor  # (Q, 3) float32


def shift_range(size) -> tuple[int, int]:
    """(ph, pw) = (h, w): the largest start shift, in feature cells, at which the initial
    poses are scored (``translation``): the map's size, which reaches every cell from a
    principal point anywhere in the crop."""
    h, w = size
    return h, w


def canvas_cells(canvas: GridFragments, size, pad) -> tuple[torch.Tensor, torch.Tensor]:
    """(Q,) row and column on the canvas (the (h, w) = ``size`` map grown by ``pad`` =
    (ph, pw) on every side) of each of ``canvas``'s fragments."""
    wc = size[1] + 2 * pad[1]
    row = torch.div(canvas.pix, wc, rounding_mode="floor")
    return row, canvas.pix - row * wc


def window_pixels(canvas: GridFragments, size, pad, shift: torch.Tensor):
    """Where ``canvas``'s fragments (rendered with ``pad`` = (ph, pw), see
    :meth:`GridScorer.fragments`) fall on the (h, w) = ``size`` map of each of n elements
    whose principal point is moved by ``shift`` (n, 2) = (dx, dy) whole cells: map pixel
    (i, j) is canvas pixel (i + ph - dy, j + pw - dx). Needs ``|dx| <= pw`` and
    ``|dy| <= ph``.

    Returns:
        pix (n, Q) int64 map pixel ``i * w + j`` of each fragment (0 where off the map),
        on (n, Q) bool: the fragment lies on the map.
    """
    (h, w), (ph, pw) = size, pad
    row, col = canvas_cells(canvas, size, pad)
    i = row[None] - (ph - shift[:, 1:2])
    j = col[None] - (pw - shift[:, 0:1])
    on = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    return torch.where(on, i * w + j, torch.zeros_like(i)), on


def initial_shift(scores: ImageScores, principal: torch.Tensor, stride: float) -> torch.Tensor:
    """(E, 2) start shift of the principal point, in feature cells, for ``translation``.

    The object is looked for where some vertex explains a cell better than clutter does:
    the shift moves the principal point onto the centroid of those cells, weighted by the
    margin. Without such cells (or without clutter) it is zero.

    Args:
        scores: the E elements' similarity tables.
        principal: (E, 2) principal point in crop pixels (its dtype and device are the
            result's).
        stride: crop pixels per feature cell.
    """
    E = principal.shape[0]
    dtype, device = principal.dtype, principal.device
    if not scores.clutter:
        return torch.zeros(E, 2, dtype=dtype, device=device)
    h, w = scores.size
    margin = torch.relu(scores.sim.amax(1) - scores.s_clu).reshape(E, h, w).to(dtype)  # (E, h, w)
    total = margin.sum((1, 2))
    ys = torch.arange(h, dtype=dtype, device=device) + 0.5
    xs = torch.arange(w, dtype=dtype, device=device) + 0.5
    cx = (margin.sum(1) * xs).sum(1) / total.clamp(min=1e-12)
    cy = (margin.sum(2) * ys).sum(1) / total.clamp(min=1e-12)
    shift = torch.stack([cx, cy], 1) - principal / stride
    return torch.where((total > 0)[:, None], shift, torch.zeros_like(shift))


class GridScorer:
    """The initial-pose grid of a solver's meshes: rendered once per mesh and camera
    (cached), and scored for every element.

    Args:
        grid: (G, 3) ``(azimuth, elevation, theta)`` radians of the poses
            (``grid.init_poses``).
        start_distance: the distance of every pose, at focal 1.
        mesh_set: the meshes.
        znear: faces with a corner closer than this are culled (``PoseConfig.znear``).
        backend: "numba" (the CPU kernel) or "torch" (any device).
        device: where the fragments are kept and the scores computed.
    """

    def __init__(
        self, grid: torch.Tensor, start_distance: float, mesh_set: MeshSet, *, znear: float, backend: str, device
    ):
        self.grid = grid
        self.start_distance = start_distance
        self.mesh_set = mesh_set
        self.znear = znear
        self.backend = backend
        self.device = torch.device(device)
        self._cache: dict[tuple, GridFragments] = {}

    @property
    def num_poses(self) -> int:
        return self.grid.shape[0]

    def fragments(self, mesh: int, size, principal, viewport: float, stride: float, pad=(0, 0)) -> GridFragments:
        """The poses rendered for ``mesh`` (cached) on a canvas of the feature map's
        ``size`` (h, w) grown by ``pad`` (ph, pw) cells on every side, the principal point
        ``(px, py)`` (crop pixels) moved with it; :func:`window_pixels` places the map in
        it at a whole-cell shift. The camera has focal 1, the given viewport and the
        start distance."""
        px, py = round(float(principal[0]), 6), round(float(principal[1]), 6)
        key = (mesh, tuple(size), px, py, round(viewport, 6), stride, tuple(pad))
        cached = self._cache.get(key)
        if cached is not None:
            return cached
        from ..render import rasterize

        G = self.num_poses
        (h, w), (ph, pw) = size, pad
        size = (h + 2 * ph, w + 2 * pw)
        centre = [float(principal[0]) + pw * stride, float(principal[1]) + ph * stride]
        distance = torch.full((G,), self.start_distance, dtype=torch.float64)
        camera = PascalCamera(
            self.grid[:, 0],
            self.grid[:, 1],
            self.grid[:, 2],
            distance,
            torch.tensor(centre, dtype=torch.float64),
            1.0,
            float(viewport),
        ).scaled(1.0 / stride)
        n = int(self.mesh_set.num_vertices[mesh])
        lo, hi = (int(v) for v in self.mesh_set.face_offsets[mesh : mesh + 2])
        verts = self.mesh_set.vertices[mesh, :n].detach().cpu().to(torch.float64)
        faces = self.mesh_set.faces[lo:hi].cpu()
        with torch.no_grad():
            frag = rasterize(camera.to_pixels(verts), faces, tuple(size), znear=self.znear)
        flat = frag.pix_to_face.reshape(G, -1)
        pix, pose_index = torch.nonzero(flat.T >= 0, as_tuple=True)  # sorted by pixel, then pose
        fragments = GridFragments(
            pose_index=pose_index.to(self.device),
            pix=pix.to(self.device),
            corners=faces[flat[pose_index, pix]].to(self.device),
            bary=frag.bary.reshape(G, -1, 3)[pose_index, pix].to(self.device, torch.float32),
        )
        if len(self._cache) >= _GRID_CACHE_SIZE:  # many principal points or crop sizes: keep it bounded
            self._cache.pop(next(iter(self._cache)))
        self._cache[key] = fragments
        return fragments

    def losses(self, scores: ImageScores, mesh_index, principal, viewport, stride: float, shift=None) -> torch.Tensor:
        """(E, G) loss of every element at every pose.

        Args:
            scores: the E elements' similarity tables (row ``e`` for element ``e``).
            mesh_index: (E,) mesh of each element; principal: (E, 2) its principal point
                in crop pixels; viewport: (E,).
            stride: crop pixels per feature cell.
            shift: (E, 2) start shifts ``(dx, dy)`` of the principal points in feature
                cells (``translation``), or None. The poses are scored at the shift
                rounded to whole cells and clamped to :func:`shift_range`.
        """
        E, G = mesh_index.shape[0], self.num_poses
        out = torch.empty(E, G, dtype=torch.float64, device=self.device)
        pad = shift_range(scores.size)
        if shift is None or not shift.any():
            shift, pad = torch.zeros(E, 2, device=self.device), (0, 0)
        else:
            limit = torch.tensor([pad[1], pad[0]], dtype=shift.dtype, device=shift.device)
            shift = torch.maximum(torch.minimum(torch.round(shift), limit), -limit)
        # one rendering per (mesh, principal point, viewport) among the elements
        keys = torch.cat([mesh_index[:, None].to(principal), principal, viewport[:, None]], 1)
        for key in torch.unique(keys, dim=0):
            rows = torch.nonzero((keys == key).all(1)).squeeze(1)
            canvas = self.fragments(int(key[0]), scores.size, key[1:3].tolist(), float(key[3]), stride, pad)
            out[rows] = self.sums(scores, rows, canvas, pad, shift[rows].to(torch.int64))
        return loss_from_sum(out, scores, torch.arange(E, device=self.device))

    def sums(self, scores: ImageScores, rows, canvas: GridFragments, pad, shift) -> torch.Tensor:
        """(n, G) covered-pixel sums ``S`` of the elements ``rows`` at every pose, each cut
        from ``canvas`` (rendered with ``pad``) at its whole-cell ``shift`` (n, 2) int64."""
        (h, w), (ph, pw) = scores.size, pad
        if self.backend != "numba":
            return self._window_sums_torch(scores, rows, canvas, pad, shift)
        canvas_i, canvas_j = canvas_cells(canvas, scores.size, pad)
        offset = torch.tensor([ph, pw], dtype=torch.int64) - shift.flip(1)  # (dy, dx) -> canvas - map
        out = torch.empty(rows.shape[0], self.num_poses, dtype=torch.float64)
        run_in_threads(
            grid_scores_kernel,
            rows.shape[0],
            canvas.pose_index.numpy(),
            canvas_i.numpy(),
            canvas_j.numpy(),
            canvas.corners.numpy(),
            canvas.bary.numpy(),
            offset.contiguous().numpy(),
            h,
            w,
            scores.sim.numpy(),
            scores.s_clu.numpy(),
            scores.base.numpy(),
            rows.numpy(),
            scores.clutter,
            out.numpy(),
        )
        return out

    def _window_sums_torch(self, scores: ImageScores, rows, canvas: GridFragments, pad, shift) -> torch.Tensor:
        """:meth:`sums` on any device: gathers (chunk, Q, 3) similarities of a few elements
        at a time, each at its own window of the canvas (no loop over shifts)."""
        Q = canvas.pix.shape[0]
        shifted = tuple(pad) != (0, 0)
        # about _GATHER_BUDGET gathered values per chunk, counting (n, Q) int64 windows as 3 more
        chunk = max(1, _GATHER_BUDGET // max((6 if shifted else 3) * Q, 1))
        sums = []
        for part, part_shift in zip(rows.split(chunk), shift.split(chunk)):
            if shifted:
                pix, on = window_pixels(canvas, scores.size, pad, part_shift)  # (n, Q)
            else:  # no translation: the canvas is the map
                pix, on = canvas.pix.expand(part.shape[0], Q), None
            s_obj = object_score(scores, part[:, None], pix, canvas.corners, canvas.bary)  # (n, Q)
            terms = covered_terms(s_obj, scores, part[:, None], pix)
            if on is not None:
                terms = torch.where(on, terms, torch.zeros_like(terms))
            total = torch.zeros(part.shape[0], self.num_poses, dtype=torch.float64, device=self.device)
            sums.append(total.index_add_(1, canvas.pose_index, terms.to(torch.float64)))
        return torch.cat(sums)
