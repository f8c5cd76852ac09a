"""Batched render-and-compare pose estimation (NeMo, ICLR 2021, and its release).

For each image: extract the feature map once (the caller does), score every pose of the
initial grid (:class:`~nemopose.pose.grid_scoring.GridScorer`: pre-rendered once per mesh
and reused for every image), keep the best, and refine it with Adam through the
rasterizer on the clutter-robust loss (``objective.py``). This module is that search:
:class:`PoseSolver` orchestrates the grid scoring and the refinement (:func:`adam_update`
in the torch loop, ``objective.refine_fused`` on the CPU) and returns a :class:`PoseResult`.

Batching: the unit of work is an *element*, one (image, mesh hypothesis) pair. With the
ground-truth subtype every image is one element; "w/o subtype" makes one element per
subtype mesh and keeps the lowest final loss. Up to ``PoseConfig.batch_size`` elements
are solved together, each with its own parameters, Adam moments, step count and
learning-rate schedule. On the CPU the whole refinement of a batch is one kernel call
(one parallel task per element, all steps inside it); on CUDA it is a torch loop whose
every step rasterizes and scores all elements at once and updates a (E, P) parameter
tensor with a vectorised Adam. The summed loss does not couple elements (each element's
loss depends only on its own parameters), so the result is the same at any batch size.

Parameters (as in the published release): the camera centre ``C`` in the CAD frame
(3 numbers) and the in-plane rotation ``theta``; optionally a 2D shift of the principal
point, in feature cells, for images whose object is not centred. The centre is held
divided by the crop's focal ``f`` (``C / f``, about the class distance ``D`` for every
crop), because Adam moves each parameter by about ``lr`` per step: in the release's
frame (one fixed focal, objects scaled to distance 5) that is the same angle for every
image, whereas ``C`` itself (``|C| = D f``) would turn a crop of a far object (large
``f``) more slowly. From ``C``: ``distance = |C|``, ``azimuth = atan2(C_x, -C_y)``,
``elevation = atan2(C_z, |C_xy|)`` (the inverse of :func:`nemopose.geometry.camera_position`).

Intrinsics are the annotation's (focal, viewport, principal point), scaled to the
feature map by ``1 / stride``. The initial grid is rendered once per (mesh, principal
point, viewport) at focal 1 and the start distance ``D`` of the class (with translation
on a larger canvas, from which each image's whole-cell start shift is cut; see
``grid_scoring.py``): the crop rule shows every object as it appears at focal 1 and
distance 5, and a crop whose camera has focal ``f`` shows the same image (up to
perspective strength) at distance ``D f``, which is where the refinement starts, with
the exact intrinsics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch

from ..geometry import PASCAL3D_FOCAL, PASCAL3D_VIEWPORT, PascalCamera, camera_position, wrap_angle
from .config import PoseConfig, SolverInputError
from .grid import class_distance, init_poses
from .grid_scoring import GridScorer, initial_shift, shift_range
from .objective import MeshSet, covered_sum, image_scores, loss_from_sum, refine_fused, score_maps

__all__ = [
    "PoseConfig",
    "PoseResult",
    "PoseSolver",
    "SolverInputError",
    "adam_update",
    "pose_from_camera_position",
]


@dataclass
class PoseResult:
    """Poses of B images (all tensors on the CPU, row ``b`` = image ``b``).

    Attributes:
        azimuth, elevation, theta: (B,) radians; distance: (B,) CAD units.
        principal: (B, 2) final principal point in crop pixels (moved only with
            ``translation``).
        loss: (B,) final loss; init_loss: (B,) loss of the chosen initial pose.
        init_index: (B,) row of ``grid.init_poses(init_samples)`` the refinement started from.
        subtype: (B,) 0-based mesh index of the answer.
        subtype_loss: (B, M) final loss per mesh tried (NaN where not tried).
        silhouette: (B, h, w) bool, feature cells the mesh covers at the final pose.
        occluder: (B, h, w) bool, covered cells where clutter explains the feature better
            (``s_clu > s_obj``): the predicted occluder map. All False without clutter.
    """

    azimuth: torch.Tensor
    elevation: torch.Tensor
    theta: torch.Tensor
    distance: torch.Tensor
    principal: torch.Tensor
    loss: torch.Tensor
    init_loss: torch.Tensor
    init_index: torch.Tensor
    subtype: torch.Tensor
    subtype_loss: torch.Tensor
    silhouette: torch.Tensor
    occluder: torch.Tensor

    def __len__(self) -> int:
        return self.azimuth.shape[0]

    def records(self) -> list[dict]:
        """JSON-friendly rows (radians; the occluder map is left out)."""
        out = []
        for b in range(len(self)):
            out.append(
                dict(
                    azimuth=float(self.azimuth[b]),
                    elevation=float(self.elevation[b]),
                    theta=float(self.theta[b]),
                    distance=float(self.distance[b]),
                    principal=[float(v) for v in self.principal[b]],
                    loss=float(self.loss[b]),
                    init_loss=float(self.init_loss[b]),
                    init_index=int(self.init_index[b]),
                    subtype=int(self.subtype[b]),
                    subtype_loss=[None if math.isnan(v) else float(v) for v in self.subtype_loss[b].tolist()],
                    occluded_fraction=float(self.occluder[b].sum() / self.silhouette[b].sum().clamp(min=1)),
                )
            )
        return out

    @staticmethod
    def cat(results: Sequence["PoseResult"]) -> "PoseResult":
        names = PoseResult.__dataclass_fields__
        return PoseResult(**{n: torch.cat([getattr(r, n) for r in results]) for n in names})


def adam_update(grad, exp_avg, exp_avg_sq, step, lr, betas, eps) -> torch.Tensor:
    """One Adam step for every row of a (E, P) parameter tensor, each row on its own clock.

    Args:
        grad: (E, P) gradient; exp_avg, exp_avg_sq: (E, P) moments, updated in place.
        step: (E,) int64, updates already applied to each row (0 before the first).
        lr: (E,) learning rate of each row; betas, eps: as ``torch.optim.Adam``.
    Returns:
        (E, P) the update to subtract from the parameters (``torch.optim.Adam``'s rule,
        bias corrections taken at ``step + 1``).
    """
    b1, b2 = betas
    exp_avg.mul_(b1).add_(grad, alpha=1 - b1)
    exp_avg_sq.mul_(b2).addcmul_(grad, grad, value=1 - b2)
    t = (step + 1).to(grad.dtype)
    bias1 = 1 - b1**t
    bias2 = 1 - b2**t
    denom = (exp_avg_sq / bias2[:, None]).sqrt() + eps
    return (lr / bias1)[:, None] * exp_avg / denom


def _refuse_nonfinite_losses(per_element: dict, image: torch.Tensor, mesh: torch.Tensor) -> None:
    """SolverInputError when a hypothesis's loss (initial or final) is NaN or inf: such a
    loss ranks nothing, so its pose must not be reported as a prediction."""
    bad = ~(torch.isfinite(per_element["loss"]) & torch.isfinite(per_element["init_loss"]))
    if bool(bad.any()):
        e = int(bad.nonzero()[0, 0])
        raise SolverInputError(
            f"the pose loss is not finite for {int(bad.sum())} of {bad.numel()} hypotheses (first: image "
            f"{int(image[e])}, mesh {int(mesh[e])}): the features, banks or camera hold values the objective cannot use"
        )


def pose_from_camera_position(C: torch.Tensor):
    """Camera centre (..., 3) in the CAD frame -> (azimuth, elevation, distance), each (...).

    Inverse of :func:`nemopose.geometry.camera_position`; azimuth in (-pi, pi].
    """
    x, y, z = C.unbind(-1)
    horizontal = torch.sqrt(x * x + y * y)
    return torch.atan2(x, -y), torch.atan2(z, horizontal), torch.sqrt(x * x + y * y + z * z)


@dataclass
class _Elements:
    image: torch.Tensor  # (E,) image row
    mesh: torch.Tensor  # (E,) mesh index
    principal: torch.Tensor  # (E, 2) crop pixels
    focal: torch.Tensor  # (E,)
    viewport: torch.Tensor  # (E,)


class PoseSolver:
    """Render-and-compare pose estimation for one category.

    Args:
        meshes: the category's meshes (``nemopose.mesh.Mesh``), subtype order.
        vertex_banks: per mesh its vertex features (V_m, D), unit rows.
        clutter: (K, D) clutter model (the best of K vectors per pixel), or (M, K, D): one
            per mesh (the release's models keep a clutter bank per subtype; an element is
            scored with its mesh's); ignored (may be None) when ``config.clutter`` is False.
        config: :class:`PoseConfig`.
        category: picks the start distance when ``config.distance`` is None.
        device: where the work happens ("cpu" or "cuda").

    The initial poses, ``grid`` (G, 3), are scored by ``grid_scorer``
    (:class:`~nemopose.pose.grid_scoring.GridScorer`, which keeps their renderings); the
    best one per element is refined by :meth:`_refine`.
    """

    def __init__(
        self,
        meshes,
        vertex_banks: Sequence[torch.Tensor],
        clutter: torch.Tensor | None,
        config: PoseConfig = PoseConfig(),
        *,
        category: str | None = None,
        device="cpu",
    ):
        meshes = list(meshes)
        banks = list(vertex_banks)
        if not meshes or len(banks) != len(meshes):
            raise SolverInputError(
                f"expected one vertex bank per mesh; got {len(banks)} banks for {len(meshes)} meshes"
            )
        dims = {b.shape[-1] for b in banks}
        for m, (mesh, bank) in enumerate(zip(meshes, banks)):
            if bank.dim() != 2 or bank.shape[0] != mesh.num_vertices:
                raise SolverInputError(
                    f"vertex bank {m}: expected shape ({mesh.num_vertices}, D); got {tuple(bank.shape)}"
                )
        if len(dims) != 1:
            raise SolverInputError(f"vertex banks have different feature lengths {sorted(dims)}")
        for m, bank in enumerate(banks):
            if not bool(torch.isfinite(bank).all()):
                raise SolverInputError(f"vertex bank {m} holds non-finite values (NaN or inf)")
        if config.clutter and clutter is not None and not bool(torch.isfinite(clutter).all()):
            raise SolverInputError("the clutter model holds non-finite values (NaN or inf)")
        self.feature_dim = dims.pop()
        if config.clutter:
            shape = None if clutter is None else tuple(clutter.shape)
            shared = shape is not None and len(shape) == 2
            per_mesh = shape is not None and len(shape) == 3 and shape[0] == len(meshes)
            if not (shared or per_mesh) or shape[-1] != self.feature_dim or shape[-2] < 1:
                raise SolverInputError(
                    f"expected clutter of shape (K, {self.feature_dim}) or ({len(meshes)}, K, {self.feature_dim}); "
                    f"got {shape}"
                )
        self.config = config
        self.device = torch.device(device)
        if config.backend == "numba" and self.device.type != "cpu":
            raise SolverInputError(
                f"the numba backend runs on the CPU; got device {self.device} (use backend 'torch' or 'auto')"
            )
        # numba: the fused float64 CPU kernels; torch: a float32 autograd loop (any device)
        self.backend = (
            "numba"
            if config.backend == "numba" or (config.backend == "auto" and self.device.type == "cpu")
            else "torch"
        )
        # float64 geometry on the CPU (cheap, and the kernel works in float64); float32 elsewhere
        self.dtype = torch.float64 if self.device.type == "cpu" else torch.float32
        self.meshes = meshes
        self.mesh_set = MeshSet.from_meshes(meshes, dtype=self.dtype, device=self.device)
        self.banks = [b.detach().to(self.device, torch.float32) for b in banks]
        self.clutter = clutter.detach().to(self.device, torch.float32) if config.clutter else None
        self.start_distance = float(config.distance if config.distance is not None else class_distance(category))
        self.grid = init_poses(config.init_samples, torch.float64)
        self.grid_scorer = GridScorer(
            self.grid, self.start_distance, self.mesh_set, znear=config.znear, backend=self.backend, device=self.device
        )

    @property
    def num_meshes(self) -> int:
        return self.mesh_set.num_meshes

    # ------------------------------------------------------------------ inputs
    def _check_features(self, features: torch.Tensor) -> torch.Tensor:
        if features.dim() != 4 or features.shape[1] != self.feature_dim:
            raise SolverInputError(
                f"expected features of shape (B, {self.feature_dim}, h, w); got {tuple(features.shape)}"
            )
        features = features.detach().to(self.device, torch.float32)
        # The objective compares cosines: other lengths change what it means, silently.
        # Zero vectors (masked cells) pass; the tolerance leaves room for bfloat16 features.
        norms = features.norm(dim=1)
        finite = torch.isfinite(norms)
        off = ~finite | (((norms - 1).abs() > 0.05) & (norms > 1e-6))
        if bool(off.any()):  # one device sync per call
            if not bool(finite.all()):  # no normalising mends these: the extractor's weights or the images are bad
                raise SolverInputError(
                    f"the features are not finite: {int((~finite).sum())} of {norms.numel()} cells hold NaN or inf "
                    "(a corrupt model's weights, or images that are not finite)"
                )
            raise SolverInputError(
                f"expected unit feature vectors along dim 1; {int(off.sum())} of {norms.numel()} cells have norms in "
                f"[{float(norms.min()):.3g}, {float(norms.max()):.3g}] (apply "
                f"torch.nn.functional.normalize(features, dim=1))"
            )
        return features

    def _per_image(self, value, name: str, B: int, shape=()) -> torch.Tensor:
        t = torch.as_tensor(value, dtype=torch.float64)
        if t.dim() == len(shape):
            t = t.expand(B, *shape)
        if tuple(t.shape) != (B, *shape):
            raise SolverInputError(f"expected {name} of shape {(B, *shape)}; got {tuple(t.shape)}")
        if not torch.isfinite(t).all():
            raise SolverInputError(f"{name} must be finite")
        return t.to(self.device, self.dtype)

    @staticmethod
    def shift_range(size) -> tuple[int, int]:
        """(ph, pw) = (h, w): the largest start shift, in feature cells, at which the
        initial poses are scored (``translation``); see :func:`.grid_scoring.shift_range`."""
        return shift_range(size)

    # ------------------------------------------------------------------ projection
    def _camera(self, params: torch.Tensor, elements: _Elements, stride: float) -> PascalCamera:
        # params hold C / f: Adam's steps (about lr per coordinate) then mean the same
        # angle for every crop focal, as in the release's fixed-focal frame
        azimuth, elevation, distance = pose_from_camera_position(params[:, :3])
        distance = distance * elements.focal
        principal = elements.principal
        if self.config.translation:
            principal = principal + params[:, 4:6] * stride
        return PascalCamera(
            azimuth, elevation, params[:, 3], distance, principal, elements.focal, elements.viewport
        ).scaled(1.0 / stride)

    # ------------------------------------------------------------------ solving
    def solve(
        self,
        features: torch.Tensor,
        principal,
        focal=PASCAL3D_FOCAL,
        viewport=PASCAL3D_VIEWPORT,
        subtype=None,
        *,
        stride: float = 8.0,
        progress: bool = False,
    ) -> PoseResult:
        """Estimate the pose of each of B images.

        Args:
            features: (B, D, h, w) unit feature maps (``h = H / stride`` of the crop).
            principal: (B, 2) or (2,) principal point ``(px, py)`` in crop pixels.
            focal, viewport: (B,) or scalars, the crop camera's (see ``Record``).
            subtype: (B,) 0-based mesh index per image (the paper's setting), or None to
                try every mesh and keep the lowest final loss ("w/o subtype").
            stride: crop pixels per feature cell.
            progress: show a progress bar over element batches.
        Returns:
            :class:`PoseResult`.
        """
        features = self._check_features(features)
        B = features.shape[0]
        principal = self._per_image(principal, "principal", B, (2,))
        focal = self._per_image(focal, "focal", B)
        viewport = self._per_image(viewport, "viewport", B)
        if (focal <= 0).any() or (viewport <= 0).any():
            raise SolverInputError("focal and viewport must be positive")
        M = self.num_meshes
        if subtype is None:
            image = torch.arange(B, device=self.device).repeat_interleave(M)
            mesh = torch.arange(M, device=self.device).repeat(B)
        else:
            mesh = torch.as_tensor(subtype, device=self.device).long().reshape(-1)
            if mesh.shape != (B,):
                raise SolverInputError(f"expected subtype of shape ({B},); got {tuple(mesh.shape)}")
            if mesh.numel() and (int(mesh.min()) < 0 or int(mesh.max()) >= M):
                raise SolverInputError(
                    f"subtype indices must lie in [0, {M}); got [{int(mesh.min())}, {int(mesh.max())}]"
                )
            image = torch.arange(B, device=self.device)
        E = image.shape[0]
        parts = []
        chunks = list(torch.arange(E, device=self.device).split(self.config.batch_size))
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=E, desc="solving poses", unit="hyp")
        for rows in chunks:
            el = _Elements(image[rows], mesh[rows], principal[image[rows]], focal[image[rows]], viewport[image[rows]])
            parts.append(self._solve_elements(features, el, stride))
            if bar is not None:
                bar.update(rows.shape[0])
        if bar is not None:
            bar.close()
        per_element = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
        _refuse_nonfinite_losses(per_element, image, mesh)
        return self._choose(per_element, image, mesh, B)

    def _solve_elements(self, features, el: _Elements, stride: float) -> dict:
        cfg = self.config
        E = el.image.shape[0]
        scores = image_scores(features, self.banks, self.clutter, el.image, el.mesh, self.mesh_set.max_vertices)
        sim_index = torch.arange(E, device=self.device)
        shift = initial_shift(scores, el.principal, stride) if cfg.translation else None
        init_losses = self.grid_scorer.losses(scores, el.mesh, el.principal, el.viewport, stride, shift)  # (E, G)
        init_loss, init_index = init_losses.min(dim=1)
        start = self.grid.to(self.device, self.dtype)[init_index]  # (E, 3)
        C = camera_position(start[:, 0], start[:, 1], torch.full_like(el.focal, self.start_distance))  # at focal 1
        n_params = 6 if cfg.translation else 4
        params = torch.zeros(E, n_params, dtype=self.dtype, device=self.device)
        params[:, :3] = C
        params[:, 3] = start[:, 2]
        if shift is not None:
            params[:, 4:6] = shift
        if cfg.steps:
            params = self._refine(params, el, scores, sim_index, stride)
        with torch.no_grad():
            camera = self._camera(params, el, stride)
            covered, s_obj, total = score_maps(
                camera, self.mesh_set, el.mesh, scores, sim_index, znear=cfg.znear, backend=self.backend
            )
            loss = loss_from_sum(total.to(torch.float64), scores, sim_index)
            h, w = scores.size
            occluder = (
                covered & (scores.s_clu.reshape(E, h, w) > s_obj) if scores.clutter else torch.zeros_like(covered)
            )
            principal = camera.principal * stride
        return dict(
            # wrapped in float64: a float32 remainder on CUDA can round up to 2 pi
            azimuth=wrap_angle(camera.azimuth.to(torch.float64)).cpu(),
            elevation=camera.elevation.to(torch.float64).cpu(),
            theta=wrap_angle(camera.theta.to(torch.float64), "-pi,pi").cpu(),
            distance=camera.distance.to(torch.float64).cpu(),
            principal=principal.to(torch.float64).cpu(),
            loss=loss.cpu(),
            init_loss=init_loss.to(torch.float64).cpu(),
            init_index=init_index.cpu(),
            silhouette=covered.cpu(),
            occluder=occluder.cpu(),
        )

    def _refine(self, params, el, scores, sim_index, stride):
        """Adam, vectorised over elements: each row has its own moments, step and lr.

        On the CPU the whole loop runs inside one kernel call (``refine_fused``);
        elsewhere (and with ``backend="torch"``) it is a torch loop with autograd
        through the torch objective, the same rule step for step.
        """
        cfg = self.config
        if self.backend == "numba":
            with torch.no_grad():
                camera = self._camera(params, el, stride)
            out = refine_fused(
                params,
                el.principal / stride,
                camera,
                self.mesh_set,
                el.mesh,
                scores,
                sim_index,
                steps=cfg.steps,
                lr=cfg.lr,
                lr_decay=cfg.lr_decay,
                lr_decay_every=cfg.lr_decay_every,
                betas=cfg.betas,
                eps=cfg.eps,
                znear=cfg.znear,
                distance_scale=el.focal,
            )
            return out.to(params.dtype)
        m = torch.zeros_like(params)
        v = torch.zeros_like(params)
        step = torch.zeros(params.shape[0], dtype=torch.int64, device=params.device)
        params = params.clone()
        for _ in range(cfg.steps):
            p = params.detach().requires_grad_(True)
            camera = self._camera(p, el, stride)
            S = covered_sum(camera, self.mesh_set, el.mesh, scores, sim_index, znear=cfg.znear, backend=self.backend)
            # d L / d S = -1 / N per element; each element's loss depends on its own row only
            (-S.sum() / scores.num_pixels).backward()
            grad = p.grad
            # an element whose gradient is not finite (e.g. a degenerate camera) stops moving
            finite = torch.isfinite(grad).all(1, keepdim=True)
            grad = torch.where(finite, grad, torch.zeros_like(grad))
            with torch.no_grad():
                m_new, v_new = m.clone(), v.clone()
                update = adam_update(grad, m_new, v_new, step, cfg.lr_at(step).to(params), cfg.betas, cfg.eps)
                params = params - torch.where(finite, update, torch.zeros_like(update))
                m = torch.where(finite, m_new, m)
                v = torch.where(finite, v_new, v)
                step += finite.squeeze(1).long()
        return params.detach()

    def _choose(self, per_element: dict, image: torch.Tensor, mesh: torch.Tensor, B: int) -> PoseResult:
        """Per image, the element (mesh hypothesis) with the lowest final loss."""
        image, mesh = image.cpu(), mesh.cpu()
        loss = per_element["loss"]
        subtype_loss = torch.full((B, self.num_meshes), float("nan"), dtype=torch.float64)
        subtype_loss[image, mesh] = loss
        best = torch.full((B,), -1, dtype=torch.int64)
        best_loss = torch.full((B,), float("inf"), dtype=torch.float64)
        # elements are few per image; a stable argmin over (image, loss) without a Python loop
        order = torch.argsort(loss, stable=True)
        order = order[torch.argsort(image[order], stable=True)]
        first = torch.ones_like(order, dtype=torch.bool)
        first[1:] = image[order][1:] != image[order][:-1]
        chosen = order[first]
        best[image[chosen]] = chosen
        best_loss[image[chosen]] = loss[chosen]
        pick = {k: v[best] for k, v in per_element.items()}
        return PoseResult(subtype=mesh[best], subtype_loss=subtype_loss, **pick)

    # ------------------------------------------------------------------ landscapes
    def losses_at(
        self, features: torch.Tensor, camera: PascalCamera, subtype: int = 0, *, stride: float = 8.0
    ) -> torch.Tensor:
        """The loss of one image at P given poses (for loss landscapes).

        Args:
            features: (1, D, h, w) or (D, h, w).
            camera: P poses in crop pixels (intrinsics included).
            subtype: 0-based mesh index.
        Returns:
            (P,) float64 losses.
        """
        if features.dim() == 3:
            features = features[None]
        features = self._check_features(features)
        if features.shape[0] != 1:
            raise SolverInputError(f"expected the features of one image; got a batch of {features.shape[0]}")
        if not 0 <= subtype < self.num_meshes:
            raise SolverInputError(f"subtype must lie in [0, {self.num_meshes}); got {subtype}")
        zero = torch.zeros(1, dtype=torch.int64, device=self.device)
        scores = image_scores(features, self.banks, self.clutter, zero, zero + subtype, self.mesh_set.max_vertices)
        P = camera.batch_size
        cam = camera.to(self.device, self.dtype).scaled(1.0 / stride)
        sim_index = torch.zeros(P, dtype=torch.int64, device=self.device)
        mesh_index = torch.full((P,), subtype, dtype=torch.int64, device=self.device)
        with torch.no_grad():
            _, _, total = score_maps(
                cam, self.mesh_set, mesh_index, scores, sim_index, znear=self.config.znear, backend=self.backend
            )
        return loss_from_sum(total.to(torch.float64), scores, sim_index).cpu()

    def clutter_wins_at(
        self, features: torch.Tensor, camera: PascalCamera, subtype: torch.Tensor, *, stride: float = 8.0
    ) -> torch.Tensor:
        """Where the clutter model explains each image's features better than the mesh
        rendered at a given pose (``s_clu > s_obj``; off the silhouette ``s_obj = 0``), e.g.
        at the ground-truth pose, which tells the features apart from the search.

        Args:
            features: (B, D, h, w) unit feature maps.
            camera: B poses in crop pixels (intrinsics included), one per image.
            subtype: (B,) 0-based mesh index per image.
        Returns:
            (B, h, w) bool on the CPU; all False without the clutter model.
        """
        features = self._check_features(features)
        B, _, h, w = features.shape
        if camera.batch_size != B:
            raise SolverInputError(f"expected one pose per image ({B}); got {camera.batch_size}")
        mesh = torch.as_tensor(subtype, device=self.device).long().reshape(-1)
        if mesh.shape != (B,) or (B and (int(mesh.min()) < 0 or int(mesh.max()) >= self.num_meshes)):
            raise SolverInputError(f"expected ({B},) subtype indices in [0, {self.num_meshes}); got {subtype!r}")
        if not self.config.clutter:
            return torch.zeros(B, h, w, dtype=torch.bool)
        image = torch.arange(B, device=self.device)
        scores = image_scores(features, self.banks, self.clutter, image, mesh, self.mesh_set.max_vertices)
        cam = camera.to(self.device, self.dtype).scaled(1.0 / stride)
        with torch.no_grad():
            _, s_obj, _ = score_maps(
                cam, self.mesh_set, mesh, scores, image, znear=self.config.znear, backend=self.backend
            )
        return (scores.s_clu.reshape(B, h, w) > s_obj.to(scores.s_clu)).cpu()
