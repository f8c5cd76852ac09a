"""Deterministic batches: data order, the per-process split, training samples, augmentation."""

import pytest
import torch

from nemopose.data import PreparedDataset
from nemopose.engine.augment import OccluderPatches, covered_vertices, paste_patches, photometric_jitter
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


@pytest.mark.parametrize("rule", ["no_vertex", "no_visible_vertex"])
def test_training_samples_filter_visibility_and_pick_free_background_cells(toy, rule):
    samples = TrainingSamples(toy, seed=0, num_background=5, background_rule=rule)
    for index in range(len(toy)):
        raw = toy[index]
        s = samples[(0, index)]
        assert torch.equal(s["vertices_2d"], raw["vertices_2d"]) and s["mesh_index"] == raw["mesh_index"]
        cells, inside = vertex_cells(raw["vertices_2d"][None], 8, (8, 8))
        assert torch.equal(s["visible"], raw["visible"] & inside[0])
        bg = s["background_cells"]
        assert bg.shape == (5,) and bool((bg >= 0).all()) and len(set(bg.tolist())) == 5
        blocking = inside[0] if rule == "no_vertex" else s["visible"]
        assert not set(bg.tolist()) & set(cells[0][blocking].tolist())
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


def _coded_image(h, w, offset):
    """(3, h, w) whose pixel (y, x) holds (y, x, offset): every pixel tells where it is from."""
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    return torch.stack([yy, xx, torch.full((h, w), float(offset))])


@pytest.mark.parametrize("seed", range(12))
def test_paste_patches_copies_blocks_of_the_source_onto_the_object(seed):
    h, w = 40, 96
    image, source = _coded_image(h, w, 0), _coded_image(50, 70, 1)
    box = (10.0, 5.0, 80.0, 35.0)
    out, covered = paste_patches(image, box, source, torch.Generator().manual_seed(seed))
    assert out.shape == image.shape and covered.shape == (h, w) and covered.dtype == torch.bool
    # Uncovered pixels are untouched; covered ones are source pixels.
    assert torch.equal(out[:, ~covered], image[:, ~covered])
    assert bool((out[2, covered] == 1).all()) and bool(covered.any())
    # Each patch is a translated block of the source: within a patch, source position minus
    # image position is constant, so the offsets seen are at most max_patches many.
    ys, xs = torch.nonzero(covered, as_tuple=True)
    shifts = {(int(a), int(b)) for a, b in zip((out[0, ys, xs] - ys).tolist(), (out[1, ys, xs] - xs).tolist())}
    assert 1 <= len(shifts) <= OccluderPatches().max_patches
    # Patches are centred inside the box and together no larger than max_cover of it.
    assert int(covered.sum()) <= OccluderPatches().max_cover * 70 * 30 * 1.15 + 8
    # Deterministic in the generator.
    again, covered2 = paste_patches(image, box, source, torch.Generator().manual_seed(seed))
    assert torch.equal(again, out) and torch.equal(covered2, covered)


def test_paste_patches_cover_a_fraction_of_the_box_on_average_and_handle_odd_boxes():
    image, source = torch.zeros(3, 64, 160), torch.ones(3, 64, 160)
    box = (20.0, 8.0, 140.0, 56.0)
    g = torch.Generator().manual_seed(0)
    fractions = [float(paste_patches(image, box, source, g)[1][8:56, 20:140].float().mean()) for _ in range(200)]
    mean = sum(fractions) / len(fractions)
    # Patches may overlap or reach out of the box (their centres are inside it), so the
    # covered fraction of the box is at most max_cover and, on average, near its middle.
    assert 0.0 < min(fractions) and max(fractions) <= 0.6 * 1.1 and 0.25 < mean < 0.45, (
        min(fractions),
        mean,
        max(fractions),
    )
    # A box outside the image: nothing to cover. A source smaller than the patch: clipped.
    out, covered = paste_patches(image, (-50.0, -50.0, -10.0, -10.0), source, g)
    assert not covered.any() and torch.equal(out, image)
    out, covered = paste_patches(
        image, (0.0, 0.0, 160.0, 64.0), torch.ones(3, 6, 9), g, OccluderPatches(min_cover=0.9, max_cover=0.9)
    )
    assert covered.any() and bool((out[:, covered] == 1).all())
    with pytest.raises(ValueError, match="equal C"):
        paste_patches(image, box, torch.ones(1, 8, 8), g)


def test_covered_vertices_against_a_loop():
    covered = torch.rand(12, 20, generator=torch.Generator().manual_seed(3)) > 0.5
    verts = torch.tensor([[0.0, 0.0], [19.99, 11.5], [20.0, 3.0], [-0.01, 2.0], [5.5, 7.2], [3.0, 12.0], [7.9, 0.1]])
    expected = [0 <= x < 20 and 0 <= y < 12 and bool(covered[int(y // 1), int(x // 1)]) for x, y in verts.tolist()]
    assert covered_vertices(verts, covered).tolist() == expected


def test_occluder_patches_hide_the_covered_vertices_and_free_their_cells(toy):
    plain = TrainingSamples(toy, seed=0, num_background=5)
    occl = TrainingSamples(toy, seed=0, num_background=5, occluder_patches=1.0)
    changed = on_patch = 0
    for index in range(len(toy)):
        raw, a, b = toy[index], plain[(1, index)], occl[(1, index)]
        assert torch.equal(a["vertices_2d"], b["vertices_2d"]) and a["mesh_index"] == b["mesh_index"]
        covered = torch.any(b["image"] != raw["image"], dim=0)
        # Visible = visible without patches and not on a pixel that changed.
        assert torch.equal(b["visible"], a["visible"] & ~covered_vertices(raw["vertices_2d"], covered))
        cells, inside = vertex_cells(raw["vertices_2d"][None], 8, (8, 8))
        assert not set(b["background_cells"].tolist()) & set(cells[0][b["visible"]].tolist())
        # the default rule (no vertex in the cell) does not count the vertices under a patch
        under_patch = covered_vertices(raw["vertices_2d"], covered)
        assert not set(b["background_cells"].tolist()) & set(cells[0][inside[0] & ~under_patch].tolist())
        on_patch += len(set(b["background_cells"].tolist()) & set(cells[0][inside[0] & under_patch].tolist()))
        changed += int(bool(covered.any()))
        assert torch.equal(occl[(1, index)]["image"], b["image"])  # deterministic
    assert changed == len(toy) and on_patch > 0  # background cells are drawn on the patches too
    # The patches come from other training images, and are redrawn every epoch.
    assert not torch.equal(occl[(2, 0)]["image"], occl[(1, 0)]["image"])
    half = TrainingSamples(toy, seed=0, num_background=5, occluder_patches=0.5)
    hits = sum(not torch.equal(half[(e, i)]["image"], toy[i]["image"]) for e in range(6) for i in range(len(toy)))
    assert 6 <= hits <= 30  # about half of 36


def test_background_cells_under_the_patch_are_drawn_first(toy):
    """patch_background="under_patch": a patched image's background cells are cells the
    patches cover for at least half of their pixels, while there are enough of them; then
    other free cells. An image without a patch draws as before."""
    under = TrainingSamples(toy, seed=0, num_background=5, occluder_patches=1.0, patch_background="under_patch")
    anywhere = TrainingSamples(toy, seed=0, num_background=5, occluder_patches=1.0)
    drawn_under = 0
    for index in range(len(toy)):
        raw, b, a = toy[index], under[(1, index)], anywhere[(1, index)]
        assert torch.equal(a["image"], b["image"]) and torch.equal(a["visible"], b["visible"])  # only the cells differ
        covered = torch.any(b["image"] != raw["image"], dim=0)
        share = torch.nn.functional.avg_pool2d(covered[None, None].float(), 8)[0, 0].reshape(-1)
        cells = b["background_cells"].tolist()
        assert len(cells) == 5 and len(set(c for c in cells if c >= 0)) == len([c for c in cells if c >= 0])
        on = [c for c in cells if c >= 0 and share[c] >= 0.5]
        assert len(on) == min(5, int((share >= 0.5).sum())) or len(on) == 5  # as many as the patch offers
        drawn_under += len(on)
        vcells, inside = vertex_cells(raw["vertices_2d"][None], 8, (8, 8))
        assert not set(cells) & set(vcells[0][b["visible"]].tolist())  # never on a visible vertex
    assert drawn_under > sum(
        int(
            (
                torch.nn.functional.avg_pool2d(
                    torch.any(anywhere[(1, i)]["image"] != toy[i]["image"], 0)[None, None].float(), 8
                ).reshape(-1)[[c for c in anywhere[(1, i)]["background_cells"].tolist() if c >= 0]]
                >= 0.5
            ).sum()
        )
        for i in range(len(toy))
    )  # more of them under the patches than the plain draw puts there
    plain = TrainingSamples(toy, seed=0, num_background=5, patch_background="under_patch")
    assert torch.equal(
        plain[(1, 0)]["background_cells"], TrainingSamples(toy, seed=0, num_background=5)[(1, 0)]["background_cells"]
    )
    with pytest.raises(ValueError, match="patch_background must be anywhere or under_patch"):
        TrainingSamples(toy, seed=0, num_background=5, patch_background="somewhere")


def test_patches_are_cut_from_the_source_outside_its_object_box():
    image, source = torch.zeros(3, 40, 100), _coded_image(40, 100, 1)
    params = OccluderPatches(min_cover=0.05, max_cover=0.1, source_tries=32)
    source_box = (0.0, 0.0, 60.0, 40.0)  # the source's object fills its left 60 columns
    from_box = {True: 0, False: 0}
    for seed in range(20):
        for with_box in (True, False):
            out, covered = paste_patches(
                image,
                (20.0, 10.0, 80.0, 30.0),
                source,
                torch.Generator().manual_seed(seed),
                params,
                source_box if with_box else None,
            )
            from_box[with_box] += int((out[1, covered] < 60).sum())
    assert from_box[True] == 0 and from_box[False] > 0
