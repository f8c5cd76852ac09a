"""The clutter-robust render-and-compare objective (NeMo, ICLR 2021, and its release).

For a feature map ``F`` (D, h, w) of unit vectors, a mesh with vertex features
``theta`` (V, D) and a clutter model ``c`` (K, D), at a pose whose rendering has
``s_obj[p] = <rendered_p, F_p>`` (0 where the mesh does not cover ``p``) and
``s_clu[p] = max_k <c_k, F_p>``::

    L = 1 - mean_p max(s_obj[p], s_clu[p]) + mean_p s_clu[p]      (over all h * w pixels)

and without the clutter model (the paper's "w/o outlier" ablation)
``L = 1 - mean_p s_obj[p]``. The pixels covered by the mesh where clutter wins
(``s_clu > s_obj``) are the predicted occluder map.

Everything here works on :class:`ImageScores`, the per-image precomputation
``sim[v, p] = <theta_v, F_p>``; see ``kernels.py`` for how the loss reduces to
``L = 1 - (T + S) / N``, a constant ``T`` and a sum ``S`` over covered pixels. Two
implementations of the same numbers:

* :func:`covered_sum` with ``backend="numba"``: one fused CPU kernel, analytic gradient;
* ``backend="torch"``: face selection by the renderer's torch kernel (any device), then
  barycentrics at the covered pixels and autograd. It is the fast path on CUDA and the
  oracle for the numba kernel.

:func:`dense_loss` renders the features with :func:`nemopose.render.render_features`
and applies the formula above literally; the tests use it to pin the decomposition.

A new loss (or a change to this one) changes these places together:

1. the torch form, here: :func:`object_score` and :func:`covered_terms` (a covered
   pixel's term of ``S``), the constant ``T`` (``ImageScores.base`` and ``total_base``,
   made by :func:`image_scores`) and :func:`loss_from_sum`. :func:`covered_sum` and
   :func:`score_maps` (backend "torch") and the torch grid scoring call them;
2. the numba kernels, ``kernels.py``: ``_covered_term`` (the same term), the slope of
   that term in ``_objective_element``'s hand-written gradient (which ``refine_kernel``
   also runs), and ``_grid_element`` (it calls ``_covered_term``);
3. the oracle: :func:`dense_loss`, the formula written out on rendered features
   (``tests/pose_oracle.py`` is the evaluation tests' oracle *model*, features rendered
   at the annotated pose; it holds no loss);
4. the grid scoring, ``grid_scoring.py``: it calls 1 (torch) and 2 (numba), and its
   start shift (``initial_shift``) looks for cells where the object beats clutter;
5. the solver's occluder map (``s_clu > s_obj``, ``solver.py``) and the loss's
   description in ``docs/outputs.md``.

``tests/test_pose_objective.py::test_every_implementation_of_the_objective_agrees``
evaluates one random case through 1-4 (both backends of :func:`covered_sum`,
:func:`score_maps`, :func:`dense_loss`, and the grid scoring at the grid's own poses) and
asserts they agree, so changing one of them without the others fails.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..render.fragments import barycentric_and_depth
from ..render.kernels import select_faces_torch
from .kernels import objective_kernel, refine_kernel, run_in_threads

__all__ = [
    "ImageScores",
    "MeshSet",
    "image_scores",
    "covered_sum",
    "refine_fused",
    "loss_from_sum",
    "object_score",
    "covered_terms",
    "score_maps",
    "dense_loss",
    "clutter_score",
    "OBJECTIVE_BACKENDS",
]

OBJECTIVE_BACKENDS = ("auto", "numba", "torch")


@dataclass(frozen=True)
class MeshSet:
    """Several meshes arranged for batched rasterization.

    Attributes:
        vertices: (M, Vmax, 3) CAD-frame vertices, mesh ``m`` in rows ``:num_vertices[m]``
            (zero padding after).
        faces: (sum F_m, 3) int64; the faces of mesh ``m`` are rows
            ``face_offsets[m]:face_offsets[m + 1]`` and index *its own* vertex rows.
        face_offsets: (M + 1,) int64.
        num_vertices: (M,) int64.
    """

    vertices: torch.Tensor
    faces: torch.Tensor
    face_offsets: torch.Tensor
    num_vertices: torch.Tensor

    @staticmethod
    def from_meshes(meshes, dtype=torch.float32, device=None) -> "MeshSet":
        meshes = list(meshes)
        if not meshes:
            raise ValueError("expected at least one mesh")
        vmax = max(m.num_vertices for m in meshes)
        vertices = torch.zeros(len(meshes), vmax, 3, dtype=dtype)
        for k, m in enumerate(meshes):
            vertices[k, : m.num_vertices] = m.vertices.detach().to("cpu", dtype)
        counts = [m.num_faces for m in meshes]
        offsets = torch.tensor([0] + counts, dtype=torch.int64).cumsum(0)
        faces = torch.cat([m.faces.to("cpu") for m in meshes])
        num_vertices = torch.tensor([m.num_vertices for m in meshes], dtype=torch.int64)
        return MeshSet(vertices.to(device), faces.to(device), offsets.to(device), num_vertices.to(device))

    @property
    def num_meshes(self) -> int:
        return self.vertices.shape[0]

    @property
    def max_vertices(self) -> int:
        return self.vertices.shape[1]

    def face_range(self, mesh_index: torch.Tensor) -> torch.Tensor:
        """(B, 2) ``[start, end)`` face rows of each element's mesh."""
        mesh_index = mesh_index.to(self.face_offsets.device)
        return torch.stack([self.face_offsets[mesh_index], self.face_offsets[mesh_index + 1]], dim=-1)

    def to(self, device) -> "MeshSet":
        return MeshSet(
            self.vertices.to(device), self.faces.to(device), self.face_offsets.to(device), self.num_vertices.to(device)
        )


@dataclass(frozen=True)
class ImageScores:
    """Per-element similarity tables of the objective (element = image x mesh hypothesis).

    Attributes:
        sim: (S, Vmax, h * w) float32; ``sim[s, v, p] = <theta_v, F_p>`` for the mesh and
            image of row ``s``, pixel ``p = i * w + j``; rows ``v >= V_m`` are zero.
        s_clu: (S, h * w) clutter score ``max_k <c_k, F_p>`` (zeros without clutter).
        base: (S, h * w) ``relu(-s_clu)``, an uncovered pixel's share of ``L``.
        total_base: (S,) ``sum_p base``.
        size: (h, w).
        clutter: whether the clutter model is used.
    """

    sim: torch.Tensor
    s_clu: torch.Tensor
    base: torch.Tensor
    total_base: torch.Tensor
    size: tuple[int, int]
    clutter: bool

    @property
    def num_pixels(self) -> int:
        return self.size[0] * self.size[1]


def clutter_score(features: torch.Tensor, clutter: torch.Tensor) -> torch.Tensor:
    """(B, h * w) ``max_k <c_k, F_p>`` for features (B, D, h, w) and clutter (K, D)."""
    B, D = features.shape[:2]
    flat = features.reshape(B, D, -1)
    return torch.einsum("kd,bdp->bkp", clutter.to(flat), flat).amax(dim=1)


def image_scores(
    features: torch.Tensor,
    banks: list[torch.Tensor],
    clutter: torch.Tensor | None,
    image_index: torch.Tensor,
    mesh_index: torch.Tensor,
    max_vertices: int,
) -> ImageScores:
    """Precompute the similarity tables of E elements.

    Args:
        features: (B, D, h, w) unit feature maps.
        banks: per mesh ``m`` its vertex features (V_m, D).
        clutter: (K, D) clutter model, (M, K, D) one per mesh (an element takes its
            mesh's), or None for the "w/o outlier" objective.
        image_index, mesh_index: (E,) int64, the image and mesh of each element.
        max_vertices: Vmax, the padded vertex count.
    """
    B, D, h, w = features.shape
    E = image_index.shape[0]
    image_index, mesh_index = image_index.to(features.device), mesh_index.to(features.device)
    flat = features.reshape(B, D, h * w).to(torch.float32)
    # banks zero-padded to Vmax rows, so one batched product fills the whole table
    padded = torch.zeros(len(banks), max_vertices, D, dtype=torch.float32, device=features.device)
    for m, bank in enumerate(banks):
        padded[m, : bank.shape[0]] = bank.to(flat)
    sim = torch.empty(E, max_vertices, h * w, dtype=torch.float32, device=features.device)
    for lo in range(0, E, 8):  # bounded temporaries
        hi = min(lo + 8, E)
        torch.bmm(padded[mesh_index[lo:hi]], flat[image_index[lo:hi]], out=sim[lo:hi])
    if clutter is None:
        s_clu = torch.zeros(E, h * w, dtype=torch.float32, device=features.device)
        base = torch.zeros_like(s_clu)
    elif clutter.dim() == 2:
        s_clu = clutter_score(flat, clutter)[image_index].contiguous()
        base = torch.relu(-s_clu)
    else:  # each mesh's own clutter model: (M, B, h * w), an element's is its mesh's of its image
        per_mesh = torch.stack([clutter_score(flat, c) for c in clutter])
        s_clu = per_mesh[mesh_index, image_index].contiguous()
        base = torch.relu(-s_clu)
    return ImageScores(sim, s_clu, base, base.sum(1).to(torch.float64), (h, w), clutter is not None)


def object_score(scores: ImageScores, rows, pix, corners, bary) -> torch.Tensor:
    """``s_obj`` at covered pixels, ``sum_k bary_k sim[row, corner_k, pix]`` (the rendered
    vertex features' dot product with ``F``, by linearity; see ``kernels.py``).

    Args:
        rows: (...) sim row of each entry (broadcast against ``pix``).
        pix: (...) int64 pixel ``i * w + j`` of each entry.
        corners: (..., 3) int64 vertex ids of the face drawn there.
        bary: (..., 3) its perspective-correct barycentrics.
    Returns:
        (...) in ``bary``'s dtype.
    """
    g = scores.sim[rows[..., None], corners, pix[..., None]].to(bary.dtype)  # (..., 3)
    return (bary * g).sum(-1)


def covered_terms(s_obj: torch.Tensor, scores: ImageScores, rows, pix) -> torch.Tensor:
    """Each covered pixel's term of ``S``: ``relu(s_obj - s_clu) - relu(-s_clu)``, or
    ``s_obj`` without the clutter model (the torch form of the objective's per-pixel rule).

    Args:
        s_obj: (...) object scores at covered pixels (:func:`object_score`).
        rows, pix: sim row and pixel of each entry, broadcast to ``s_obj``'s shape.
    Returns:
        (...) in ``s_obj``'s dtype; ``L = loss_from_sum(sum of the terms, ...)``.
    """
    if scores.clutter:
        return torch.relu(s_obj - scores.s_clu[rows, pix].to(s_obj)) - scores.base[rows, pix].to(s_obj)
    return s_obj


def loss_from_sum(covered: torch.Tensor, scores: ImageScores, sim_index: torch.Tensor) -> torch.Tensor:
    """``L = 1 - (T + S) / N`` from the covered-pixel sum ``S`` (any shape (B, ...))."""
    shape = (-1,) + (1,) * (covered.dim() - 1)
    total = scores.total_base.to(covered)[sim_index].reshape(shape) if scores.clutter else 0.0
    return 1.0 - (total + covered) / scores.num_pixels


def _resolve_backend(backend: str, camera, mesh_set: MeshSet, scores: ImageScores) -> str:
    """ "numba" or "torch": "auto" takes numba when the camera, the meshes and the
    scores are all on the CPU."""
    if backend not in OBJECTIVE_BACKENDS:
        raise ValueError(f"unknown objective backend {backend!r}; expected one of {OBJECTIVE_BACKENDS}")
    devices = {"camera": camera.azimuth.device, "meshes": mesh_set.vertices.device, "scores": scores.sim.device}
    on_cpu = all(device.type == "cpu" for device in devices.values())
    if backend == "auto":
        return "numba" if on_cpu else "torch"
    if backend == "numba" and not on_cpu:
        found = ", ".join(f"{name} on {device}" for name, device in devices.items())
        raise ValueError(
            f"the numba objective backend needs CPU tensors ({found}); use backend='torch' on other devices"
        )
    return backend


def _kernel_args(R, t, principal, focal_pixels, mesh_set: MeshSet, mesh_index, scores: ImageScores, sim_index, znear):
    """The leading arguments of ``objective_kernel`` (CPU float64 / int64 numpy arrays)."""
    h, w = scores.size
    f64 = lambda x: x.detach().to(torch.float64).contiguous().numpy()  # noqa: E731
    face_range = mesh_set.face_range(mesh_index)
    return (
        f64(mesh_set.vertices),
        mesh_set.num_vertices.contiguous().numpy(),
        mesh_index.contiguous().numpy(),
        f64(R),
        f64(t),
        f64(principal),
        f64(focal_pixels),
        mesh_set.faces.contiguous().numpy(),
        face_range[:, 0].contiguous().numpy(),
        face_range[:, 1].contiguous().numpy(),
        h,
        w,
        float(znear),
        _MIN_DEPTH,
        scores.sim.numpy(),
        scores.s_clu.numpy(),
        scores.base.numpy(),
        sim_index.contiguous().numpy(),
        scores.clutter,
    )


# PascalCamera.to_pixels' default: depths below it are clamped in the division
_MIN_DEPTH = 1e-6


class _CoveredSumNumba(torch.autograd.Function):
    """``S`` per element from the fused kernel. The kernel also returns the exact
    gradient with respect to ``R_cam_obj``, ``t_cam_obj`` and the principal point (the
    face choice is piecewise constant), which the backward hands on."""

    @staticmethod
    def forward(ctx, R, t, principal, focal_pixels, mesh_set, mesh_index, scores, sim_index, znear, want_grad):
        B = mesh_index.shape[0]
        out_sum = torch.empty(B, dtype=torch.float64)
        grad_R = torch.zeros(B, 3, 3, dtype=torch.float64)
        grad_t = torch.zeros(B, 3, dtype=torch.float64)
        grad_p = torch.zeros(B, 2, dtype=torch.float64)
        if B:
            run_in_threads(
                objective_kernel,
                B,
                *_kernel_args(R, t, principal, focal_pixels, mesh_set, mesh_index, scores, sim_index, znear),
                bool(want_grad),
                False,
                out_sum.numpy(),
                grad_R.numpy(),
                grad_t.numpy(),
                grad_p.numpy(),
                np.empty((1, 1), dtype=np.int64),
                np.empty((1, 1), dtype=np.float32),
            )
        ctx.want_grad = want_grad
        ctx.save_for_backward(grad_R, grad_t, grad_p)
        ctx.dtypes = (R.dtype, t.dtype, principal.dtype)
        return out_sum.to(R.dtype)

    @staticmethod
    def backward(ctx, grad_sum):
        if not ctx.want_grad:
            raise RuntimeError("covered_sum was called with want_grad=False; no gradient is available")
        grad_R, grad_t, grad_p = ctx.saved_tensors
        g = grad_sum.to(torch.float64)
        return (
            (grad_R * g[:, None, None]).to(ctx.dtypes[0]),
            (grad_t * g[:, None]).to(ctx.dtypes[1]),
            (grad_p * g[:, None]).to(ctx.dtypes[2]),
            None,
            None,
            None,
            None,
            None,
            None,
            None,
        )


def refine_fused(
    params,
    base_principal,
    camera,
    mesh_set: MeshSet,
    mesh_index,
    scores: ImageScores,
    sim_index,
    *,
    steps: int,
    lr: float,
    lr_decay: float,
    lr_decay_every: int,
    betas,
    eps: float,
    znear=1e-3,
    distance_scale=None,
):
    """The whole Adam refinement in one CPU kernel call (``kernels.refine_kernel``).

    Args:
        params: (E, 4) or (E, 6) start parameters (camera centre divided by the crop
            focal, theta[, shift in feature cells]); not modified.
        base_principal: (E, 2) principal point in feature pixels before the shift.
        camera: the start camera in feature pixels (its focal length is used).
        steps, lr, lr_decay, lr_decay_every, betas, eps: the Adam settings
            (``PoseConfig``); the loss is ``L = 1 - (T + S) / N`` per element.
        distance_scale: (E,) the crop focal ``f``: the camera centre is ``f * params[:, :3]``
            (None: ones, i.e. ``params`` holds the centre itself).
    Returns:
        (E, P) float64 parameters after ``steps`` updates.
    """
    _resolve_backend("numba", camera, mesh_set, scores)  # refuses other devices by name
    E = mesh_index.shape[0]
    work = params.detach().to(torch.float64).clone().contiguous()
    if E == 0 or steps == 0:
        return work
    if distance_scale is None:
        distance_scale = torch.ones(E, dtype=torch.float64)
    args = _kernel_args(
        camera.R_cam_obj,
        camera.t_cam_obj,
        camera.principal,
        camera.focal_pixels,
        mesh_set,
        mesh_index,
        scores,
        sim_index,
        znear,
    )
    run_in_threads(
        refine_kernel,
        E,
        work.numpy(),
        base_principal.detach().to(torch.float64).contiguous().numpy(),
        distance_scale.detach().to(torch.float64).contiguous().numpy(),
        int(steps),
        float(lr),
        float(lr_decay),
        int(lr_decay_every),
        float(betas[0]),
        float(betas[1]),
        float(eps),
        -1.0 / scores.num_pixels,
        *args,
        np.empty(E),
        np.empty((E, 3, 3)),
        np.empty((E, 3)),
        np.empty((E, 2)),
        np.empty((1, 1), dtype=np.int64),
        np.empty((1, 1), dtype=np.float32),
    )
    return work


def _covered_terms_torch(camera, mesh_set: MeshSet, mesh_index, scores: ImageScores, sim_index, znear):
    """Per covered pixel: element, sim row, pixel, and differentiable ``s_obj`` (torch)."""
    h, w = scores.size
    points_pix = camera.to_pixels(mesh_set.vertices[mesh_index].to(camera.azimuth.dtype), min_depth=_MIN_DEPTH)
    B = points_pix.shape[0]
    faces = mesh_set.faces
    face_range = mesh_set.face_range(mesh_index)
    # the renderer's device-agnostic face selection, also on the CPU: this path is the
    # one CUDA runs, and the oracle of the fused kernel
    pix_to_face = select_faces_torch(points_pix.detach(), faces, (h, w), face_range, znear).reshape(-1)
    covered = torch.nonzero(pix_to_face >= 0).squeeze(1)
    b = torch.div(covered, h * w, rounding_mode="floor")
    pix = covered - b * (h * w)
    corners = faces[pix_to_face[covered]]  # (P, 3)
    tri = points_pix[b[:, None], corners]  # (P, 3, 3)
    i = torch.div(pix, w, rounding_mode="floor")
    j = pix - i * w
    bary, _, _ = barycentric_and_depth(tri, j.to(tri.dtype) + 0.5, i.to(tri.dtype) + 0.5)
    rows = sim_index.to(b.device)[b]
    s_obj = object_score(scores, rows, pix, corners, bary)
    return b, rows, pix, pix_to_face.reshape(B, h * w), s_obj


def covered_sum(
    camera,
    mesh_set: MeshSet,
    mesh_index: torch.Tensor,
    scores: ImageScores,
    sim_index: torch.Tensor,
    *,
    znear: float = 1e-3,
    backend: str = "auto",
    want_grad: bool = True,
) -> torch.Tensor:
    """The covered-pixel sum ``S`` of each element (see ``kernels.py``), differentiable.

    Args:
        camera: :class:`~nemopose.geometry.PascalCamera` with B poses in the feature
            map's pixels (``crop_camera.scaled(1 / stride)``); gradients flow to its
            angles, distance and principal point.
        mesh_set, mesh_index: the meshes and the (B,) mesh of each element.
        scores: the similarity tables; ``sim_index`` (B,) picks each element's row.
        backend: "numba" (CPU, fused kernel), "torch" (any device) or "auto".
        want_grad: numba only: also compute the gradient (needed for ``backward``).
    Returns:
        (B,) ``S``; ``L = loss_from_sum(S, scores, sim_index)``.
    """
    backend = _resolve_backend(backend, camera, mesh_set, scores)
    if backend == "numba":
        return _CoveredSumNumba.apply(
            camera.R_cam_obj,
            camera.t_cam_obj,
            camera.principal,
            camera.focal_pixels,
            mesh_set,
            mesh_index,
            scores,
            sim_index,
            znear,
            want_grad,
        )
    b, rows, pix, _, s_obj = _covered_terms_torch(camera, mesh_set, mesh_index, scores, sim_index, znear)
    contrib = covered_terms(s_obj, scores, rows, pix)
    return torch.zeros(mesh_index.shape[0], dtype=s_obj.dtype, device=s_obj.device).index_add(0, b, contrib)


def score_maps(camera, mesh_set: MeshSet, mesh_index, scores: ImageScores, sim_index, *, znear=1e-3, backend="auto"):
    """Per-pixel maps at the given poses (no gradient).

    Returns:
        covered (B, h, w) bool (the mesh's silhouette), s_obj (B, h, w) float32 (0 where
        empty), S (B,) float64 covered-pixel sums.
    """
    h, w = scores.size
    B = mesh_index.shape[0]
    backend = _resolve_backend(backend, camera, mesh_set, scores)
    if backend == "numba":
        out_sum = torch.empty(B, dtype=torch.float64)
        out_face = torch.empty(B, h * w, dtype=torch.int64)
        out_obj = torch.empty(B, h * w, dtype=torch.float32)
        if B:
            run_in_threads(
                objective_kernel,
                B,
                *_kernel_args(
                    camera.R_cam_obj,
                    camera.t_cam_obj,
                    camera.principal,
                    camera.focal_pixels,
                    mesh_set,
                    mesh_index,
                    scores,
                    sim_index,
                    znear,
                ),
                False,
                True,
                out_sum.numpy(),
                np.empty((1, 3, 3)),
                np.empty((1, 3)),
                np.empty((1, 2)),
                out_face.numpy(),
                out_obj.numpy(),
            )
        return (out_face >= 0).reshape(B, h, w), out_obj.reshape(B, h, w), out_sum
    with torch.no_grad():
        b, rows, pix, p2f, s_obj = _covered_terms_torch(camera, mesh_set, mesh_index, scores, sim_index, znear)
        obj = torch.zeros(B * h * w, dtype=torch.float32, device=s_obj.device)
        obj[b * (h * w) + pix] = s_obj.to(torch.float32)
        contrib = covered_terms(s_obj, scores, rows, pix).to(torch.float64)
        total = torch.zeros(B, dtype=torch.float64, device=s_obj.device).index_add(0, b, contrib)
        return (p2f >= 0).reshape(B, h, w), obj.reshape(B, h, w), total


def dense_loss(features, vertices, faces, vertex_features, clutter, camera, *, backend="auto") -> torch.Tensor:
    """The objective written out literally (slow; the oracle for the decomposition).

    Args:
        features: (B, D, h, w) feature maps; vertices (V, 3), faces (F, 3),
            vertex_features (V, D) of one mesh; clutter (K, D) or None ("w/o outlier").
        camera: :class:`~nemopose.geometry.PascalCamera` with B poses in feature pixels.
    Returns:
        (B,) ``1 - mean_p max(s_obj, s_clu) + mean_p s_clu`` (``1 - mean_p s_obj``
        without clutter), ``s_obj`` the dot product of the rendered features with ``F``.
    """
    from ..render import render_features

    h, w = features.shape[-2:]
    rendered, _ = render_features(vertices, faces, vertex_features, camera, (h, w), backend=backend)
    s_obj = (rendered * features).sum(1).flatten(1)
    if clutter is None:
        return 1.0 - s_obj.mean(1)
    s_clu = clutter_score(features, clutter).to(s_obj)
    return 1.0 - torch.maximum(s_obj, s_clu).mean(1) + s_clu.mean(1)
