"""StarMap (Zhou et al., ECCV 2018): category-agnostic keypoints, their canonical 3D
coordinates and depths, and the viewpoint from them.

One network predicts, at stride ``STRIDE`` (4) of the crop, five channels::

    0      the StarMap heatmap: one channel for all keypoints, a Gaussian of sd ``sigma``
           cells at each visible keypoint (the maximum where they overlap)
    1..3   the canonical view feature: the keypoint's 3D coordinates in the CAD frame of
           its subtype, divided by the category's keypoint scale (:func:`keypoint_scale`)
    4      the depth: the keypoint's depth relative to the object's origin (positive away
           from the camera), divided by the same scale

The paper's network is a stacked hourglass; here it is a ResNet trunk with an
upsampling head with the same outputs (:class:`StarMapNet`, the decoder of NeMo's
feature extractor carried one stage further, to stride 4 with ``layer1``'s skip).

Viewpoint (:func:`starmap_rotation`): the heatmap's peaks (3 x 3 local maxima above a
threshold, refined to sub-cell positions by a parabola through the log heatmap) give
image positions; the other channels, sampled there, give each peak's canonical
coordinates ``c`` and depth ``d``. With the crop's camera (principal point, focal,
viewport) and the object's distance ``D`` (the crop normalises it; NeMo and the
classifiers are given it too), a peak at pixel ``(x, y)`` is the camera-frame point at
depth ``D + d``; relative to the object's origin it is::

    q = ((x - px) (D + d) / (M f),  -(y - py) (D + d) / (M f),  -d)

and ``q = s R c + t`` for the true ``R = R_cam_obj``. :func:`weighted_rigid_alignment`
solves it for ``R`` (and ``s``, ``t``) by least squares weighted by the peaks' heatmap
values (the paper's rigid alignment); :func:`nemopose.geometry.rotation_to_pose` turns
``R`` into azimuth, elevation and theta. (The paper back-projects orthographically,
``q = ((x - px) / s_img, ...)``; with the crop's known camera the perspective
back-projection above is exact for exact predictions.)
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ..backbones import backbone_spec
from ..model.backbone import IMAGENET_MEAN, IMAGENET_STD, UpStage, torchvision_resnet

__all__ = [
    "STRIDE",
    "CHANNELS",
    "StarMapNet",
    "keypoint_scale",
    "canonical_axis_scales",
    "keypoint_depths",
    "starmap_targets",
    "starmap_loss",
    "heatmap_peaks",
    "weighted_rigid_alignment",
    "ransac_rigid_alignment",
    "starmap_rotation",
]

STRIDE = 4
CHANNELS = 5  # heatmap, canonical x / y / z, depth


class StarMapNet(nn.Module):
    """ResNet trunk + three upsampling stages (strides 16, 8, 4, each with the trunk's skip)
    + a 1x1 convolution to the :data:`CHANNELS` outputs.

    Args:
        backbone: a registry trunk (``resnet18``, ``resnet50``).
        pretrained: ``'imagenet'`` or ``'none'`` (as :class:`~nemopose.baseline.model.PoseClassifier`).
        decoder_channels: widths of the three stages.

    Input: (B, 3, H, W) RGB in [0, 1], H and W multiples of 32 (normalised inside).
    Output: (B, 5, H / 4, W / 4): heatmap, canonical x, y, z, depth (module docstring).
    """

    def __init__(self, backbone="resnet18", pretrained="none", decoder_channels=(256, 128, 64), progress=True):
        super().__init__()
        spec = backbone_spec(backbone)
        if spec.network != "nemopose":
            raise ValueError(f"backbone {backbone!r} is the release's NeMo network; StarMap takes a plain trunk")
        if len(decoder_channels) != 3 or min(decoder_channels) < 1:
            raise ValueError(f"decoder_channels must be three positive widths; got {decoder_channels!r}")
        net = torchvision_resnet(backbone, pretrained, progress)
        self.stem = nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1)  # stride 4
        self.layer2, self.layer3, self.layer4 = net.layer2, net.layer3, net.layer4
        c2, c3, c4 = spec.stage_channels
        c1 = c2 // 2  # a ResNet's layer1 is half as wide as its layer2
        d1, d2, d3 = (int(c) for c in decoder_channels)
        self.up1, self.up2, self.up3 = UpStage(c4, c3, d1), UpStage(d1, c2, d2), UpStage(d2, c1, d3)
        self.head = nn.Conv2d(d3, CHANNELS, 1)
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.dim() != 4 or images.shape[1] != 3 or images.shape[-2] % 32 or images.shape[-1] % 32:
            raise ValueError(f"expected images (B, 3, H, W) with H, W multiples of 32; got {tuple(images.shape)}")
        x4 = self.stem((images - self.pixel_mean) / self.pixel_std)
        x8 = self.layer2(x4)
        x16 = self.layer3(x8)
        y = self.up3(self.up2(self.up1(self.layer4(x16), x16), x8), x4)
        return self.head(y)


# -- targets and loss ------------------------------------------------------------------------


def keypoint_scale(keypoints) -> float:
    """The category's scale of canonical coordinates: the largest distance of a 3D keypoint
    of any subtype from the CAD origin (a :class:`~nemopose.data.keypoints.CategoryKeypoints`)."""
    norms = [math.sqrt(sum(v * v for v in q)) for named in keypoints.points.values() for q in named.values()]
    if not norms or max(norms) <= 0:
        raise ValueError("the category's 3D keypoints are empty or all at the origin")
    return max(norms)


def canonical_axis_scales(keypoints) -> tuple[float, float, float]:
    """Per-axis scales of the canonical coordinates (``--canonical-scale per_axis``): on
    each CAD axis the largest absolute coordinate of a 3D keypoint of any subtype (an
    axis where all are 0 takes :func:`keypoint_scale`).

    The isotropic scale leaves a car's lateral coordinates within +-0.4 against +-1 along
    its length, so a network unsure of the side (a left wheel or a right one?) pays
    little for answering 0 there, and the alignment then cannot tell the car's sides
    apart; per-axis scales make every axis span +-1."""
    overall = keypoint_scale(keypoints)
    out = []
    for axis in range(3):
        extent = max(abs(q[axis]) for named in keypoints.points.values() for q in named.values())
        out.append(float(extent) if extent > 0 else overall)
    return tuple(out)


def keypoint_depths(points_3d: torch.Tensor, azimuth, elevation, theta) -> torch.Tensor:
    """(..., K) depth of CAD points (..., K, 3) relative to the object's origin, positive
    away from the camera: ``-(R_cam_obj c)_z`` (angles broadcast over the leading dims)."""
    from ..geometry import pose_to_rotation

    R = pose_to_rotation(azimuth, elevation, theta).to(points_3d.dtype)  # (..., 3, 3)
    return -(points_3d @ R[..., 2, :, None])[..., 0]


def starmap_targets(xy, visible, canonical, depth, out_size, sigma: float, radius: float = 1.5):
    """The training targets of one image at stride :data:`STRIDE`.

    Args:
        xy: (K, 2) keypoints in crop pixels; visible: (K,) bool, those to use (seen, and
            with 3D coordinates).
        canonical: (K, 3) their normalised canonical coordinates; depth: (K,) normalised depths.
        out_size: ``(h, w)`` of the output map; sigma: heatmap sd in cells.
        radius: the canonical and depth targets cover the cells within this many cells of
            a keypoint (each cell its nearest keypoint's).
    Returns:
        heatmap (h, w), features (4, h, w) (canonical x, y, z, depth), mask (h, w) float
        (1 where ``features`` is a target).

    Cell ``(i, j)`` covers crop pixels ``[4 j, 4 j + 4) x [4 i, 4 i + 4)``; a keypoint at
    ``(x, y)`` lies at cell coordinates ``(x / 4 - 0.5, y / 4 - 0.5)``.
    """
    h, w = out_size
    heatmap = torch.zeros(h, w)
    features = torch.zeros(4, h, w)
    mask = torch.zeros(h, w)
    keep = visible.nonzero().flatten()
    if keep.numel() == 0:
        return heatmap, features, mask
    uv = xy[keep].float() / STRIDE - 0.5  # (N, 2) cell coordinates
    jj = torch.arange(w, dtype=torch.float32)
    ii = torch.arange(h, dtype=torch.float32)
    d2 = (jj[None, None, :] - uv[:, 0, None, None]) ** 2 + (ii[None, :, None] - uv[:, 1, None, None]) ** 2  # (N, h, w)
    heatmap = torch.exp(-d2 / (2.0 * sigma * sigma)).amax(0)
    nearest = d2.argmin(0)  # (h, w)
    mask = (d2.amin(0) <= radius * radius).float()
    values = torch.cat([canonical[keep].float(), depth[keep].float()[:, None]], dim=1)  # (N, 4)
    features = values[nearest].permute(2, 0, 1) * mask
    return heatmap, features, mask


def starmap_loss(output: torch.Tensor, heatmap, features, mask, feature_weight: float):
    """``(loss, heatmap term, feature term)`` of a batch: squared errors summed per image
    and averaged over the batch; the canonical and depth channels count where ``mask`` is 1.

    Args:
        output: (B, 5, h, w); heatmap (B, h, w); features (B, 4, h, w); mask (B, h, w).
    """
    hm_term = ((output[:, 0] - heatmap) ** 2).sum((1, 2)).mean()
    feat_term = (((output[:, 1:] - features) ** 2).sum(1) * mask).sum((1, 2)).mean()
    return hm_term + feature_weight * feat_term, hm_term, feat_term


# -- inference ---------------------------------------------------------------------------------


def heatmap_peaks(heatmap: torch.Tensor, threshold: float, min_peaks: int = 3):
    """The peaks of one heatmap (h, w): 3 x 3 local maxima above ``threshold``, best first;
    when fewer than ``min_peaks`` pass, the ``min_peaks`` highest local maxima (the highest
    cells where there are not that many).

    Returns:
        ``(cells (N, 2) long (i, j), uv (N, 2) float sub-cell positions (u = column,
        v = row, cell centres at integers), scores (N,))``; ``uv`` is the vertex of the
        parabola through the log heatmap at the peak and its neighbours, per axis (exact
        for a Gaussian peak, at most half a cell from the peak's cell).
    """
    h, w = heatmap.shape
    hm = heatmap.detach().float()
    pooled = F.max_pool2d(hm[None, None], 3, stride=1, padding=1)[0, 0]
    local = (hm >= pooled).flatten()
    flat = hm.flatten()
    order = torch.argsort(flat, descending=True)
    candidates = _apart(order[local[order]], w)
    chosen = candidates[flat[candidates] > threshold]
    if chosen.numel() < min_peaks:
        chosen = candidates[:min_peaks]
        if chosen.numel() < min_peaks:
            chosen = order[:min_peaks]
    i, j = chosen // w, chosen % w
    # a parabola through the log of the peak and its two neighbours, per axis: exact for a
    # Gaussian peak; no shift where a neighbour is missing (the map's edge) or not lower
    logs = torch.log(hm.clamp(min=1e-6))
    uv = []
    for a, b in zip(i.tolist(), j.tolist()):
        shift = []
        for lo, mid, hi in (
            (logs[a, b - 1] if b > 0 else None, logs[a, b], logs[a, b + 1] if b + 1 < w else None),
            (logs[a - 1, b] if a > 0 else None, logs[a, b], logs[a + 1, b] if a + 1 < h else None),
        ):
            curve = None if lo is None or hi is None else float(lo - 2 * mid + hi)
            shift.append(0.0 if not curve or curve >= 0 else max(-0.5, min(0.5, 0.5 * float(lo - hi) / curve)))
        uv.append((b + shift[0], a + shift[1]))
    return torch.stack([i, j], 1), torch.tensor(uv, dtype=torch.float32).reshape(-1, 2), flat[chosen]


def _apart(cells: torch.Tensor, w: int) -> torch.Tensor:
    """The flat cell indices ``cells`` (best first) without any that touches a better one
    (8-neighbours): a peak between two cells ties them, and counts once."""
    kept: list[int] = []
    for c in cells.tolist():
        i, j = divmod(c, w)
        if all(abs(i - a) > 1 or abs(j - b) > 1 for a, b in (divmod(k, w) for k in kept)):
            kept.append(c)
    return torch.tensor(kept, dtype=torch.long)


def weighted_rigid_alignment(source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor):
    """The similarity transform that best maps ``source`` onto ``target`` in weighted least
    squares: ``min sum_i w_i |s R source_i + t - target_i|^2`` over rotations ``R``, scales
    ``s`` and translations ``t`` (Umeyama's closed form: an SVD of the weighted covariance,
    with the reflection removed).

    Args:
        source, target: (N, 3); weights: (N,) non-negative, not all zero.
    Returns:
        ``(R (3, 3), s, t (3,))`` in float64.
    """
    src, tgt, w = source.double(), target.double(), weights.double().clamp(min=0)
    if src.shape != tgt.shape or src.dim() != 2 or src.shape[1] != 3 or w.shape != src.shape[:1]:
        raise ValueError(f"expected (N, 3) points and (N,) weights; got {tuple(src.shape)}, {tuple(w.shape)}")
    if float(w.sum()) <= 0:
        raise ValueError("the weights are all zero")
    R, s, t = _batched_alignment(src[None], tgt[None], w[None])
    return R[0], float(s[0]), t[0]


def _batched_alignment(src: torch.Tensor, tgt: torch.Tensor, w: torch.Tensor):
    """:func:`weighted_rigid_alignment` of H problems at once, unchecked: src, tgt
    (H, N, 3), w (H, N) non-negative with a positive sum per problem; returns R (H, 3, 3),
    s (H,) (1 where the source points all coincide) and t (H, 3)."""
    w = w / w.sum(1, keepdim=True)
    mu_s, mu_t = (w[..., None] * src).sum(1), (w[..., None] * tgt).sum(1)
    a, b = src - mu_s[:, None], tgt - mu_t[:, None]
    cov = torch.einsum("hn,hni,hnj->hij", w, b, a)
    U, S, Vt = torch.linalg.svd(cov)
    flip = torch.ones(src.shape[0], 3, dtype=src.dtype, device=src.device)
    flip[:, 2] = torch.where(torch.det(U @ Vt) < 0, -1.0, 1.0)
    R = U @ (flip[:, :, None] * Vt)
    var = (w * (a * a).sum(2)).sum(1)
    s = torch.where(var > 0, (S * flip).sum(1) / torch.where(var > 0, var, 1.0), 1.0)
    return R, s, mu_t - s[:, None] * torch.einsum("hij,hj->hi", R, mu_s)


def ransac_rigid_alignment(
    source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor, inlier_distance: float, max_points: int = 10
):
    """:func:`weighted_rigid_alignment` robust to wrong correspondences (RANSAC, exhaustive
    and so deterministic): every triple of the ``max_points`` heaviest points proposes a
    similarity transform (with a positive scale); the one whose inliers (points mapped
    within ``inlier_distance`` of their target) weigh most wins, ties to the first, and
    the result is the weighted alignment of its inliers. Triples of (nearly) collinear
    source points propose nothing: the rotation about their line would be arbitrary. With
    fewer than 4 points, or no winner with 3 inliers that are not collinear, it is the
    plain weighted alignment of all points.

    Args:
        source, target: (N, 3); weights: (N,) non-negative, not all zero.
        inlier_distance: in the units of ``target``; max_points: at least 3.
    Returns:
        ``(R (3, 3), s, t (3,), inliers (N,) bool)`` in float64.
    """
    if max_points < 3:
        raise ValueError(f"max_points must be at least 3; got {max_points}")
    src, tgt, w = source.double(), target.double(), weights.double().clamp(min=0)
    R, s, t = weighted_rigid_alignment(src, tgt, w)  # also checks the shapes
    n = src.shape[0]
    everything = torch.ones(n, dtype=torch.bool, device=src.device)
    if n < 4:
        return R, s, t, everything
    order = torch.argsort(w, descending=True, stable=True)[:max_points]
    triples = order[torch.combinations(torch.arange(order.numel(), device=src.device), 3)]  # (H, 3)
    corners = src[triples]  # (H, 3, 3)
    Rh, sh, th = _batched_alignment(corners, tgt[triples], torch.ones_like(corners[..., 0]))
    mapped = sh[:, None, None] * torch.einsum("hij,nj->hni", Rh, src) + th[:, None]  # (H, N, 3)
    proposes = (sh > 0) & ~_collinear(corners)
    inliers = ((mapped - tgt[None]).norm(dim=2) < inlier_distance) & proposes[:, None]
    score = (inliers.double() * w[None]).sum(1)
    best = inliers[int(torch.argmax(score))]  # argmax: the first of equal scores
    if int(best.sum()) < 3 or float(w[best].sum()) <= 0 or bool(_collinear(src[best][None])[0]):
        return R, s, t, everything
    R, s, t = weighted_rigid_alignment(src[best], tgt[best], w[best])
    return R, s, t, best


def _collinear(points: torch.Tensor, tolerance: float = 1e-3) -> torch.Tensor:
    """(H,) bool: whether each set of points (H, K, 3) lies (nearly) on a line, i.e. the
    second singular value of its centred coordinates is below ``tolerance`` of the first."""
    centred = points - points.mean(1, keepdim=True)
    S = torch.linalg.svdvals(centred)  # (H, min(K, 3))
    return S[:, 1] <= tolerance * S[:, 0].clamp(min=1e-300)


#: RANSAC's inlier distance (:func:`ransac_rigid_alignment`) in units of the category's
#: keypoint scale: a quarter of the largest keypoint radius.
RANSAC_INLIER_SCALE = 0.25


def starmap_rotation(
    output: torch.Tensor,
    camera: dict,
    scale: float,
    threshold: float,
    min_peaks: int = 3,
    to_crop=None,
    alignment: str = "weighted",
    canonical_scale=None,
):
    """``R_cam_obj`` (3, 3) float64 from one image's network output (module docstring).

    Args:
        output: (5, h, w); camera: the crop's ``principal`` (px, py), ``focal``,
            ``viewport`` and the object's ``distance``; scale: the category's keypoint scale
            (of the depth channel, and of the canonical ones unless ``canonical_scale``).
        canonical_scale: the canonical channels' per-axis scales (3,) when the network
            was trained with them (:func:`canonical_axis_scales`); default ``scale``.
        threshold, min_peaks: of :func:`heatmap_peaks`.
        to_crop: maps the network input's pixels (N, 2) to the crop's (default: the same;
            :meth:`~nemopose.baseline.model.InputLayout.from_canvas` for a letterboxed input).
        alignment: ``"weighted"``: the paper's weighted alignment of all peaks;
            ``"ransac"``: :func:`ransac_rigid_alignment` with an inlier distance of
            :data:`RANSAC_INLIER_SCALE` times ``scale`` (a peak whose canonical
            coordinates are wrong, e.g. a left wheel taken for a right one, is left out).
    Returns:
        ``(R, number of peaks used)``.
    """
    cells, uv, scores = heatmap_peaks(output[0], threshold, min_peaks)
    h, w = output.shape[-2:]
    # the canonical and depth channels, bilinearly sampled at the refined positions
    grid = torch.stack([(uv[:, 0] + 0.5) / w * 2 - 1, (uv[:, 1] + 0.5) / h * 2 - 1], dim=-1)
    sampled = F.grid_sample(output[None, 1:].float(), grid[None, None], align_corners=False)[0, :, 0].T  # (N, 4)
    axes = torch.tensor([scale] * 3 if canonical_scale is None else list(canonical_scale), dtype=torch.float64)
    canonical, depth = sampled[:, :3].double() * axes, sampled[:, 3].double() * scale
    xy = (uv.double() + 0.5) * STRIDE
    if to_crop is not None:
        xy = to_crop(xy)
    x, y = xy[:, 0], xy[:, 1]
    px, py = (float(v) for v in camera["principal"])
    mf = float(camera["viewport"]) * float(camera["focal"])
    z = float(camera["distance"]) + depth
    q = torch.stack([(x - px) * z / mf, -(y - py) * z / mf, -depth], dim=1)
    weights = scores.double().clamp(min=1e-6)
    if alignment == "ransac":
        R, _, _, _ = ransac_rigid_alignment(canonical, q, weights, RANSAC_INLIER_SCALE * scale)
    elif alignment == "weighted":
        R, _, _ = weighted_rigid_alignment(canonical, q, weights)
    else:
        raise ValueError(f"alignment must be 'weighted' or 'ransac'; got {alignment!r}")
    return R, int(cells.shape[0])
