"""Occluder localisation, measured: how well NeMo's occluder map finds the occluders.

NeMo's clutter model marks a feature cell as occluded where the mesh covers it at the
predicted pose but the clutter model explains its feature better (``s_clu > s_obj``;
:attr:`nemopose.pose.PoseResult.occluder`). Against the ground truth of an occluded
image (its object mask and occluder mask, crop pixels), the truly occluded region is
``object & occluder``. Both are compared in crop pixels, each cell of the (h, w) map
standing for its ``stride x stride`` pixels (cell ``(i, j)`` covers rows
``[stride i, stride i + stride)``, columns ``[stride j, stride j + stride)``), which is
the same as comparing at the cells with each cell's true occluded share as a soft label.

Per image the prediction rows keep pixel counts (:func:`occluder_counts`), so that a
split's figures pool them (:func:`pooled_occluder_metrics`):

* ``iou = |pred & true| / |pred | true|``, ``precision = |pred & true| / |pred|``,
  ``recall = |pred & true| / |true|``, pooled over the split's images (sums of counts,
  not means of per-image ratios: an image with a tiny occluded region weighs little);
* ``clutter_wins_gt``: the share of the truly occluded region where the clutter model
  wins at the ground-truth pose (``s_clu > s_obj`` there; outside the true silhouette
  ``s_obj = 0``). It separates the features from the search: a low value means the
  features under the occluders still look like the object, whatever pose is found.
"""

from __future__ import annotations

import torch

__all__ = ["OCCLUDER_COUNT_FIELDS", "occluder_counts", "pooled_occluder_metrics", "upsample_cells"]

#: The per-image counts a prediction row holds (crop pixels).
OCCLUDER_COUNT_FIELDS = ("occluder_pred_px", "occluder_true_px", "occluder_hit_px", "occluder_gt_clutter_px")


def upsample_cells(cells: torch.Tensor, stride: int, size: tuple[int, int]) -> torch.Tensor:
    """(B, h, w) cell values -> (B, H, W), each cell repeated over its ``stride x stride``
    pixels (rows and columns past ``h * stride`` / ``w * stride`` are False / 0)."""
    H, W = size
    out = cells.repeat_interleave(stride, dim=1).repeat_interleave(stride, dim=2)[:, :H, :W]
    if out.shape[1:] != (H, W):
        pad = torch.zeros(out.shape[0], H, W, dtype=out.dtype, device=out.device)
        pad[:, : out.shape[1], : out.shape[2]] = out
        out = pad
    return out


def occluder_counts(
    predicted: torch.Tensor,
    object_mask: torch.Tensor,
    occluder_mask: torch.Tensor,
    clutter_wins_gt: torch.Tensor | None = None,
    stride: int = 8,
) -> list[dict]:
    """Per-image pixel counts of the occluder map against the ground truth.

    Args:
        predicted: (B, h, w) bool, the predicted occluder map (covered and clutter wins).
        object_mask, occluder_mask: (B, H, W) bool, crop pixels.
        clutter_wins_gt: (B, h, w) bool, cells where the clutter model wins at the
            ground-truth pose; None: not measured (its count is left out).
        stride: crop pixels per feature cell.
    Returns:
        B dicts with ``occluder_pred_px`` (pixels of the predicted map),
        ``occluder_true_px`` (pixels of ``object & occluder``), ``occluder_hit_px`` (their
        overlap) and, with ``clutter_wins_gt``, ``occluder_gt_clutter_px`` (true occluded
        pixels whose cell the clutter model wins at the ground-truth pose).
    """
    size = tuple(object_mask.shape[-2:])
    pred = upsample_cells(predicted.bool().cpu(), stride, size)
    true = object_mask.bool().cpu() & occluder_mask.bool().cpu()
    hit = pred & true
    counts = {
        "occluder_pred_px": pred.flatten(1).sum(1),
        "occluder_true_px": true.flatten(1).sum(1),
        "occluder_hit_px": hit.flatten(1).sum(1),
    }
    if clutter_wins_gt is not None:
        wins = upsample_cells(clutter_wins_gt.bool().cpu(), stride, size)
        counts["occluder_gt_clutter_px"] = (wins & true).flatten(1).sum(1)
    return [{k: int(v[b]) for k, v in counts.items()} for b in range(pred.shape[0])]


def pooled_occluder_metrics(rows) -> dict | None:
    """``{"iou", "precision", "recall", "clutter_wins_gt", "images"}`` (fractions in [0, 1])
    pooled over the rows that hold the counts of :func:`occluder_counts` and have a truly
    occluded region; None when no row does (an unoccluded split, a model without an
    occluder map). A ratio whose denominator is 0 is None (e.g. precision when nothing
    was predicted occluded)."""
    rows = [
        r
        for r in rows
        if all(isinstance(r.get(k), int) for k in OCCLUDER_COUNT_FIELDS[:3]) and r["occluder_true_px"] > 0
    ]
    if not rows:
        return None
    pred = sum(r["occluder_pred_px"] for r in rows)
    true = sum(r["occluder_true_px"] for r in rows)
    hit = sum(r["occluder_hit_px"] for r in rows)
    union = pred + true - hit
    gt_rows = [r for r in rows if isinstance(r.get("occluder_gt_clutter_px"), int)]
    ratio = lambda a, b: a / b if b else None  # noqa: E731
    return {
        "iou": ratio(hit, union),
        "precision": ratio(hit, pred),
        "recall": ratio(hit, true),
        "clutter_wins_gt": ratio(
            sum(r["occluder_gt_clutter_px"] for r in gt_rows), sum(r["occluder_true_px"] for r in gt_rows)
        ),
        "images": len(rows),
    }
