"""Occluder localisation metrics on hand-made masks with known values."""

import pytest
import torch

from nemopose.eval.occluders import occluder_counts, pooled_occluder_metrics, upsample_cells


def _masks():
    """Two 4 x 6 crops (stride 2: 2 x 3 cells), worked by hand.

    Image 0: the object fills columns 0-3, an occluder rows 0-1 / columns 2-5, so the truly
    occluded region is rows 0-1, columns 2-3 (4 px). Predicted: cells (0, 1) and (1, 1),
    i.e. rows 0-3, columns 2-3 (8 px), 4 of them right. At the true pose clutter wins in
    cells (0, 0) and (0, 1): rows 0-1, columns 0-3, which holds the whole true region.
    Image 1: the object fills everything, the occluder rows 0-1 (12 px occluded); nothing
    is predicted, and clutter wins nowhere at the true pose.
    """
    obj = torch.zeros(2, 4, 6, dtype=torch.bool)
    occ = torch.zeros(2, 4, 6, dtype=torch.bool)
    obj[0, :, :4] = True
    occ[0, :2, 2:] = True
    obj[1] = True
    occ[1, :2] = True
    pred = torch.zeros(2, 2, 3, dtype=torch.bool)
    pred[0, :, 1] = True
    wins = torch.zeros(2, 2, 3, dtype=torch.bool)
    wins[0, 0, :2] = True
    return pred, obj, occ, wins


def test_upsample_cells_repeats_each_cell_over_its_pixels():
    cells = torch.tensor([[[1, 2, 3], [4, 5, 6]]])
    up = upsample_cells(cells, 2, (4, 6))
    assert up[0].tolist() == [[1, 1, 2, 2, 3, 3], [1, 1, 2, 2, 3, 3], [4, 4, 5, 5, 6, 6], [4, 4, 5, 5, 6, 6]]
    # a crop taller than the cells cover: the rows past them are 0
    assert upsample_cells(cells, 2, (5, 6))[0, 4].tolist() == [0] * 6


def test_counts_of_hand_made_masks():
    pred, obj, occ, wins = _masks()
    counts = occluder_counts(pred, obj, occ, wins, stride=2)
    assert counts[0] == dict(occluder_pred_px=8, occluder_true_px=4, occluder_hit_px=4, occluder_gt_clutter_px=4)
    assert counts[1] == dict(occluder_pred_px=0, occluder_true_px=12, occluder_hit_px=0, occluder_gt_clutter_px=0)
    assert "occluder_gt_clutter_px" not in occluder_counts(pred, obj, occ, None, stride=2)[0]


def test_pooled_metrics_sum_the_counts_over_images():
    pred, obj, occ, wins = _masks()
    counts = occluder_counts(pred, obj, occ, wins, stride=2)
    one = pooled_occluder_metrics(counts[:1])
    assert one == dict(iou=0.5, precision=0.5, recall=1.0, clutter_wins_gt=1.0, images=1)
    both = pooled_occluder_metrics(counts)
    # pred 8, true 16, hit 4, union 20; the true pose's clutter covers 4 of the 16 occluded pixels
    assert both == pytest.approx(dict(iou=0.2, precision=0.5, recall=0.25, clutter_wins_gt=0.25, images=2))


def test_pooled_metrics_leave_out_what_cannot_be_measured():
    pred, obj, occ, wins = _masks()
    counts = occluder_counts(pred, obj, occ, wins, stride=2)
    assert pooled_occluder_metrics([]) is None
    assert pooled_occluder_metrics([{"id": "a"}]) is None  # a row without counts (e.g. the baseline's)
    unoccluded = dict(occluder_pred_px=3, occluder_true_px=0, occluder_hit_px=0)
    assert pooled_occluder_metrics([unoccluded]) is None  # no truly occluded region
    nothing_predicted = pooled_occluder_metrics(counts[1:])
    assert nothing_predicted["precision"] is None and nothing_predicted["iou"] == 0.0
    without_gt = pooled_occluder_metrics([{k: v for k, v in counts[0].items() if k != "occluder_gt_clutter_px"}])
    assert without_gt["clutter_wins_gt"] is None and without_gt["iou"] == 0.5
