"""Deterministic batches: data order, the per-process split, training samples, augmentation."""

import pytest
import torch

from nemopose.data import PreparedDataset
from nemopose.engine.augment import photometric_jitter
from nemopose.engine.batches import (
    StepBatchSampler,
    TrainingSamples,
    epoch_order,
    sample_seed,
    split_step,
    steps_per_epoch,
)
from nemopose.engine.toydata import write_toy_dataset
from nemopose.model import vertex_cells


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = write_toy_dataset(tmp_path_factory.mktemp("toy"), 6, num_subtypes=2)
    return PreparedDataset(root, "box", "train", mesh_type="multi_cuboid")


def test_seeds_and_orders_are_pure_functions():
    assert sample_seed(0, 1, 2, 3) == sample_seed(0, 1, 2, 3)
    assert len({sample_seed(0, e, i, s) for e in range(3) for i in range(-1, 3) for s in range(3)}) == 36
    a, b = epoch_order(10, 0, 0), epoch_order(10, 0, 0)
    assert torch.equal(a, b) and sorted(a.tolist()) == list(range(10))
    assert not torch.equal(epoch_order(10, 0, 0), epoch_order(10, 0, 1))


def test_split_step_hand_case():
    batch = list(range(10))
    # 2 chunks of 5; each cut into 2 parts of 2 and 3 items
    assert split_step(batch, 2, 2, 0) == [[0, 1], [5, 6]]
    assert split_step(batch, 2, 2, 1) == [[2, 3, 4], [7, 8, 9]]
    # the parts of all ranks, chunk by chunk, are the batch in order
    for a, w in [(1, 1), (1, 3), (3, 2), (2, 5)]:
        parts = [split_step(batch, a, w, r) for r in range(w)]
        flat = [i for k in range(a) for r in range(w) for i in parts[r][k]]
        assert flat == batch
    with pytest.raises(ValueError, match="cannot feed"):
        split_step(range(3), 2, 2, 0)


def test_sampler_covers_each_epoch_once_and_resumes_mid_epoch():
    n, batch = 10, 4  # 2 steps per epoch, 2 images dropped per epoch
    assert steps_per_epoch(n, batch) == 2 and steps_per_epoch(3, 8) == 1
    full = list(StepBatchSampler(n, batch, 1, 1, 0, seed=5, start_step=0, end_step=6))
    assert len(full) == 6 and all(len(b) == 4 for b in full)
    for e in range(3):
        keys = full[2 * e] + full[2 * e + 1]
        assert {k[0] for k in keys} == {e} and len({k[1] for k in keys}) == 8
        assert [k[1] for k in keys] == epoch_order(n, 5, e).tolist()[:8]
    resumed = list(StepBatchSampler(n, batch, 1, 1, 0, seed=5, start_step=3, end_step=6))
    assert resumed == full[3:]
    # two ranks with accumulation 2: each yields one micro-batch per chunk; together the single-process batches
    r0 = list(StepBatchSampler(n, batch, 2, 2, 0, seed=5, start_step=0, end_step=2))
    r1 = list(StepBatchSampler(n, batch, 2, 2, 1, seed=5, start_step=0, end_step=2))
    assert len(r0) == 4 and all(len(b) == 1 for b in r0 + r1)
    merged = [r0[0] + r1[0] + r0[1] + r1[1], r0[2] + r1[2] + r0[3] + r1[3]]
    assert merged == full[:2]


def test_training_samples_filter_visibility_and_pick_free_background_cells(toy):
    samples = TrainingSamples(toy, seed=0, num_background=5)
    for index in range(len(toy)):
        raw = toy[index]
        s = samples[(0, index)]
        assert torch.equal(s["vertices_2d"], raw["vertices_2d"]) and s["mesh_index"] == raw["mesh_index"]
        cells, inside = vertex_cells(raw["vertices_2d"][None], 8, (8, 8))
        assert torch.equal(s["visible"], raw["visible"] & inside[0])
        bg = s["background_cells"]
        assert bg.shape == (5,) and bool((bg >= 0).all()) and len(set(bg.tolist())) == 5
        assert not set(bg.tolist()) & set(cells[0][s["visible"]].tolist())
    assert torch.equal(samples[(0, 1)]["background_cells"], samples[(0, 1)]["background_cells"])
    draws = {tuple(samples[(e, 1)]["background_cells"].tolist()) for e in range(4)}
    assert len(draws) > 1  # a new draw every epoch


def test_photometric_augmentation_keeps_annotations_and_is_deterministic(toy):
    plain = TrainingSamples(toy, seed=0, num_background=5)
    aug = TrainingSamples(toy, seed=0, num_background=5, augment="photometric")
    a, b = plain[(2, 3)], aug[(2, 3)]
    for key in ("vertices_2d", "visible", "background_cells"):
        assert torch.equal(a[key], b[key]), key
    assert a["mesh_index"] == b["mesh_index"]
    assert b["image"].shape == a["image"].shape and not torch.equal(a["image"], b["image"])
    assert torch.equal(aug[(2, 3)]["image"], b["image"])
    assert float(b["image"].min()) >= 0.0 and float(b["image"].max()) <= 1.0
    assert not torch.equal(aug[(3, 3)]["image"], b["image"])


def test_photometric_jitter_parts():
    g = torch.Generator().manual_seed(0)
    flat = torch.full((3, 16, 16), 0.5)
    out = photometric_jitter(flat, g)
    assert out.shape == flat.shape and out.dtype == flat.dtype
    # Without noise a constant grey image stays constant (blur and colour ops keep it flat).
    from nemopose.engine.augment import PhotometricJitter

    quiet = PhotometricJitter(max_noise=0.0, p_blur=1.0)
    out = photometric_jitter(flat, torch.Generator().manual_seed(1), quiet)
    assert torch.allclose(out, out[:, :1, :1].expand_as(out), atol=1e-6)
    with pytest.raises(ValueError, match=r"\(3, H, W\)"):
        photometric_jitter(torch.zeros(1, 4, 4), g)
