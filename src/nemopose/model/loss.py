"""NeMo's contrastive training loss, vectorised over the batch.

For each image ``b`` (mesh subtype ``s = subtype[b]``) and each visible vertex ``r``
(projected inside the feature map), with ``f_r`` the feature at the vertex's cell
``(floor(y / stride), floor(x / stride))``::

    logit_rj = f_r . theta_sj / T                  for vertex rows j of subtype s,
                                                   except j != r within remove_near_pix
                                                   crop pixels of r ("remove near")
    logit_rk = f_r . c_k / T + ln(clutter_weight)  for every clutter row k
    ce_r     = -logit_rr + logsumexp_j,k(logit)

``L = mean_r ce_r + clutter_reg_weight * mean_n (g_n . mean_j theta_{s_n j})`` where the
first mean runs over all visible vertices of the batch and the second over background
features ``g_n`` sampled at ``num_background`` random cells per image that hold no
visible vertex. ``ln(clutter_weight)`` (= ln 0.005) down-weights the clutter terms
inside the softmax denominator. The banks (:class:`NeuralMeshModel`) get no gradient; the
sampled features are returned, detached, for the bank updates after the optimiser step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from .feature_bank import BankInputError, NeuralMeshModel

__all__ = [
    "ContrastiveLossConfig",
    "ContrastiveLossOutput",
    "contrastive_loss",
    "vertex_cells",
    "remove_near_mask",
    "sample_background_cells",
    "BACKGROUND_RULES",
]

#: Which feature cells may be drawn as background cells (``background_cells``):
#: ``no_vertex``: no projected mesh vertex inside the map falls in the cell, visible or
#: hidden (the release excludes the cells of all its keypoints; with a dense mesh this
#: keeps them off the object); ``no_visible_vertex``: no visible vertex falls in it, so
#: cells showing only hidden vertices (on the object) may be drawn.
BACKGROUND_RULES = ("no_vertex", "no_visible_vertex")


@dataclass(frozen=True)
class ContrastiveLossConfig:
    """Constants of the contrastive loss (defaults: the published setup)."""

    temperature: float = field(default=0.07, metadata={"help": "softmax temperature T of the logits f . theta / T"})
    stride: int = field(default=8, metadata={"help": "crop pixels per feature cell (the backbone's stride)"})
    num_background: int = field(
        default=5, metadata={"help": "background cells sampled per image (never a vertex cell)"}
    )
    background_cells: str = field(
        default="no_vertex",
        metadata={
            "help": "cells background cells are drawn from: no_vertex = no projected vertex (visible or hidden) in "
            "the cell, as in the release; no_visible_vertex = no visible vertex"
        },
    )
    remove_near_pix: float = field(
        default=48.0, metadata={"help": "vertices closer than this (crop pixels, 2D) are not negatives of each other"}
    )
    clutter_weight: float = field(
        default=0.005, metadata={"help": "weight of the clutter terms in the softmax denominator (adds ln of it)"}
    )
    clutter_reg_weight: float = field(
        default=0.1, metadata={"help": "weight of mean(background feature . vertex bank) in the loss"}
    )

    def __post_init__(self):
        if self.temperature <= 0 or self.stride < 1 or self.num_background < 0:
            raise ValueError(f"invalid ContrastiveLossConfig: {self}")
        if not 0 < self.clutter_weight or self.remove_near_pix < 0 or self.background_cells not in BACKGROUND_RULES:
            raise ValueError(f"invalid ContrastiveLossConfig: {self}")


@dataclass
class ContrastiveLossOutput:
    """What :func:`contrastive_loss` returns.

    Attributes:
        loss: () total loss, differentiable w.r.t. the feature map.
        contrastive: () mean cross-entropy over visible vertices (0 when there are none).
        clutter_reg: () mean background-feature . vertex-bank similarity (unweighted).
        vertex_features: (B, V, D) detached features at the vertex cells; zero where
            ``visible`` is False. Feed to :meth:`NeuralMeshModel.update_vertices`.
        visible: (B, V) bool, the input visibility AND "projects inside the feature map";
            the vertices that entered the loss.
        background_features: (N, D) detached features at the valid background cells, in
            image order. Feed to :meth:`NeuralMeshModel.update_clutter`.
        background_cells: (B, num_background) int64 flat cell indices ``i * w + j``;
            -1 where an image had no free cell left.
    """

    loss: torch.Tensor
    contrastive: torch.Tensor
    clutter_reg: torch.Tensor
    vertex_features: torch.Tensor
    visible: torch.Tensor
    background_features: torch.Tensor
    background_cells: torch.Tensor


def vertex_cells(
    vertices_pix: torch.Tensor, stride: int, map_size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Feature cells of projected vertices.

    Args:
        vertices_pix: (B, V, 2) crop-pixel positions ``(x, y)``.
        stride: crop pixels per cell.
        map_size: ``(h, w)`` of the feature map.
    Returns:
        flat (B, V) int64 cell index ``floor(y / stride) * w + floor(x / stride)``, 0 where
        outside; inside (B, V) bool, True where the cell lies in the map (False for
        non-finite positions).
    """
    h, w = map_size
    finite = torch.isfinite(vertices_pix).all(-1)
    cell = torch.floor(torch.where(finite[..., None], vertices_pix, -1.0) / stride).long()
    cx, cy = cell[..., 0], cell[..., 1]
    inside = finite & (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
    return torch.where(inside, cy * w + cx, 0), inside


def remove_near_mask(vertices_pix: torch.Tensor, threshold: float, rows: torch.Tensor | None = None) -> torch.Tensor:
    """(B, V, V) bool: ``[b, r, j]`` is True where ``j != r`` and vertex ``j`` lies closer
    than ``threshold`` crop pixels to vertex ``r`` in image ``b`` (so ``j`` is removed
    from ``r``'s negatives). Non-finite positions are never near anything.

    Args:
        vertices_pix: (B, V, 2) crop-pixel positions ``(x, y)``.
        rows: optional (B, P) int64 vertex indices ``r``: then the result is (B, P, V),
            row ``[b, p]`` being row ``rows[b, p]`` of the full mask.
    """
    bsz, nv, _ = vertices_pix.shape
    if rows is None:
        rows = torch.arange(nv, device=vertices_pix.device).expand(bsz, nv)
    query = torch.gather(vertices_pix, 1, rows[..., None].expand(-1, -1, 2))  # (B, P, 2)
    # x and y apart: a (B, P, V, 2) difference tensor would be the largest array of a step
    dx = query[:, :, None, 0] - vertices_pix[:, None, :, 0]
    dy = query[:, :, None, 1] - vertices_pix[:, None, :, 1]
    itself = rows[..., None] == torch.arange(nv, device=vertices_pix.device)
    return (dx * dx + dy * dy < threshold * threshold) & ~itself


def sample_background_cells(occupied: torch.Tensor, num: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Pick ``num`` distinct free cells per image, uniformly at random.

    Args:
        occupied: (B, h * w) bool, True for cells that must not be picked.
        num: cells per image.
        generator: random generator (its device is used for the draw).
    Returns:
        (B, num) int64 flat cell indices; -1 where an image has fewer than ``num`` free cells.
    """
    b, hw = occupied.shape
    device = generator.device if generator is not None else occupied.device
    scores = torch.rand(b, hw, generator=generator, device=device).to(occupied.device)
    scores = scores.masked_fill(occupied, -1.0)  # free cells score in [0, 1), taken first
    k = min(num, hw)
    top, cells = scores.topk(k, dim=1)
    cells = torch.where(top >= 0, cells, -1)
    if k < num:
        cells = torch.cat([cells, cells.new_full((b, num - k), -1)], dim=1)
    return cells


def contrastive_loss(
    features: torch.Tensor,
    vertices_pix: torch.Tensor,
    visible: torch.Tensor,
    subtype: torch.Tensor,
    bank: NeuralMeshModel,
    config: ContrastiveLossConfig | None = None,
    *,
    generator: torch.Generator | None = None,
    background_cells: torch.Tensor | None = None,
) -> ContrastiveLossOutput:
    """NeMo's contrastive loss for one batch (see the module docstring).

    Args:
        features: (B, D, h, w) unit feature maps from :class:`FeatureExtractor`.
        vertices_pix: (B, V, 2) projected positions ``(x, y)`` of every vertex in crop
            pixels (rows ``v >= V_s`` of a subtype are padding, ignored). All real rows
            take part in "remove near", visible or not.
        visible: (B, V) bool; vertices outside the feature map are dropped as well.
        subtype: (B,) int64, mesh subtype of each image.
        bank: the feature banks; V may differ from ``bank.max_vertices`` but must be at
            least ``V_s`` for each image's subtype.
        config: loss constants.
        generator: random generator for the background cells.
        background_cells: (B, num_background) int64 flat cell indices ``i * w + j`` to use
            instead of sampling (-1 for none); the caller is responsible for them.
    Returns:
        :class:`ContrastiveLossOutput`.
    """
    cfg = config or ContrastiveLossConfig()
    subtype, theta, valid = _checked_banks(features, vertices_pix, visible, subtype, bank)
    bsz, dim, h, w = features.shape
    flat_map = features.flatten(2).transpose(1, 2)  # (B, h*w, D)
    cells, inside = vertex_cells(vertices_pix.detach(), cfg.stride, (h, w))
    vis = visible & inside
    f_v = torch.gather(flat_map, 1, cells[..., None].expand(-1, -1, dim))  # (B, V, D)
    contrastive = _vertex_cross_entropy(features, f_v, vis, vertices_pix, theta, valid, bank, cfg)

    if background_cells is None:
        blocking = vis if cfg.background_cells == "no_visible_vertex" else valid & inside
        occupied = torch.zeros(bsz, h * w, dtype=torch.int32, device=features.device)
        occupied = occupied.scatter_add_(1, cells, blocking.int()) > 0
        bg_cells = sample_background_cells(occupied, cfg.num_background, generator)
    else:
        bg_cells = _checked_background_cells(background_cells, bsz, h * w, features.device)
    g, clutter_reg = _clutter_regulariser(features, flat_map, bg_cells, subtype, bank)

    loss = contrastive + cfg.clutter_reg_weight * clutter_reg
    return ContrastiveLossOutput(
        loss=loss,
        contrastive=contrastive,
        clutter_reg=clutter_reg,
        vertex_features=(f_v * vis[..., None]).detach(),
        visible=vis,
        background_features=g.detach(),
        background_cells=bg_cells,
    )


def _checked_banks(features, vertices_pix, visible, subtype, bank: NeuralMeshModel):
    """Check the shapes of :func:`contrastive_loss`'s inputs against each other and the
    banks (BankInputError naming the argument); returns ``subtype`` (B,) on the features'
    device, ``theta`` (B, V, D) each image's vertex bank in the features' dtype and
    ``valid`` (B, V) its real rows."""
    if features.dim() != 4 or features.shape[1] != bank.feature_dim:
        raise BankInputError(f"expected features of shape (B, {bank.feature_dim}, h, w); got {tuple(features.shape)}")
    bsz = features.shape[0]
    if vertices_pix.dim() != 3 or vertices_pix.shape[0] != bsz or vertices_pix.shape[2] != 2:
        raise BankInputError(f"expected vertices_pix of shape (B={bsz}, V, 2); got {tuple(vertices_pix.shape)}")
    nv = vertices_pix.shape[1]
    subtype = bank.check_subtype(subtype).to(features.device)
    if visible.shape != (bsz, nv):
        raise BankInputError(f"expected visible of shape {(bsz, nv)}; got {tuple(visible.shape)}")
    bank.check_visible(subtype, visible)
    theta, valid = bank.batch_banks(subtype, nv)  # (B, V, D), (B, V)
    short = (bank.num_vertices[subtype] > nv).nonzero()
    if short.numel():
        b = int(short[0, 0])
        raise BankInputError(
            f"vertices_pix has {nv} rows but image {b} (subtype {int(subtype[b])}) needs "
            f"{int(bank.num_vertices[subtype[b]])}"
        )
    return subtype, theta.to(features.dtype), valid


def _vertex_cross_entropy(features, f_v, vis, vertices_pix, theta, valid, bank: NeuralMeshModel, cfg) -> torch.Tensor:
    """() mean ``ce_r`` over the visible vertices ``vis`` (B, V) of the batch, ``f_v``
    (B, V, D) their features (see the module docstring); 0 (with a gradient path) when
    none is visible."""
    dim = f_v.shape[2]
    # Only visible rows are loss terms, so they are packed first: row p < counts[b] of
    # image b is vertex rows[b, p]. With ~1000-vertex meshes about half the rows are
    # hidden, and the (rows x vertices) arrays are most of a training step's memory.
    counts = vis.sum(1)
    width = max(1, int(counts.max())) if vis.numel() else 1
    rows = torch.sort((~vis).to(torch.int8), dim=1, stable=True).indices[:, :width]  # visible first, in order
    packed = torch.arange(width, device=vis.device)[None, :] < counts[:, None]  # (B, P)
    f_p = torch.gather(f_v, 1, rows[..., None].expand(-1, -1, dim))  # (B, P, D)
    inv_t = 1.0 / cfg.temperature
    logit_v = torch.bmm(f_p, theta.transpose(1, 2)) * inv_t  # (B, P, V): [b, p, j]
    keep = valid[:, None, :] & ~remove_near_mask(vertices_pix.detach(), cfg.remove_near_pix, rows)
    clutter = bank.clutter_features.to(features)
    logit_c = (f_p @ clutter.T) * inv_t + math.log(cfg.clutter_weight)  # (B, P, K)
    # masked: the lowest finite value rather than -inf, so that a padding row with every
    # vertex masked has a finite (zero) gradient instead of 0 * nan
    masked = logit_v.masked_fill(~keep, torch.finfo(logit_v.dtype).min)
    lse = torch.logaddexp(torch.logsumexp(masked, 2), torch.logsumexp(logit_c, 2))
    ce = lse - torch.gather(logit_v, 2, rows[..., None])[..., 0]  # (B, P): minus the own row's logit
    return ce[packed].mean() if vis.any() else features.sum() * 0.0


def _checked_background_cells(background_cells, bsz: int, num_cells: int, device) -> torch.Tensor:
    """The caller's background cells as (B, n) int64 on ``device``; BankInputError unless
    of batch ``bsz`` with values in ``[-1, num_cells)``."""
    bg_cells = torch.as_tensor(background_cells, device=device).long()
    in_range = bg_cells.numel() == 0 or (int(bg_cells.min()) >= -1 and int(bg_cells.max()) < num_cells)
    if bg_cells.dim() != 2 or bg_cells.shape[0] != bsz or not in_range:
        raise BankInputError(
            f"expected background_cells of shape (B={bsz}, n) with values in [-1, {num_cells}); "
            f"got {tuple(bg_cells.shape)}"
        )
    return bg_cells


def _clutter_regulariser(features, flat_map, bg_cells, subtype, bank: NeuralMeshModel):
    """``(g, reg)``: g (N, D) the features at the valid background cells ``bg_cells``
    (B, n) in image order, reg () the mean of ``g_n . mean_j theta_{s_n j}`` (0, with a
    gradient path, when there is no cell)."""
    dim = flat_map.shape[2]
    bg_valid = bg_cells >= 0
    g = torch.gather(flat_map, 1, bg_cells.clamp(min=0)[..., None].expand(-1, -1, dim))[bg_valid]  # (N, D)
    if g.shape[0]:
        mean_theta = bank.vertex_features.sum(1) / bank.num_vertices[:, None]  # (S, D); padding rows are 0
        bg_subtype = subtype[:, None].expand_as(bg_cells)[bg_valid]
        clutter_reg = (g * mean_theta[bg_subtype].to(g)).sum(-1).mean()
    else:
        clutter_reg = features.sum() * 0.0
    return g, clutter_reg
