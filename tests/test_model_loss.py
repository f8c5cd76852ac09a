"""The contrastive loss against a slow per-vertex reference, its masks, and a tiny overfit."""

import math

import pytest
import torch
import torch.nn.functional as F

from nemopose.model import (
    BankInputError,
    ContrastiveLossConfig,
    FeatureExtractor,
    NeuralMeshModel,
    contrastive_loss,
    remove_near_mask,
    sample_background_cells,
    vertex_cells,
)


def reference_loss(features, vertices_pix, visible, subtype, bank, cfg, background_cells):
    """Obviously-correct per-image, per-vertex loop (torch scalars, so autograd works)."""
    bsz, _, h, w = features.shape
    theta_all = bank.vertex_features.to(features.dtype)
    clutter = bank.clutter_features.to(features.dtype)
    terms = []
    for b in range(bsz):
        s = int(subtype[b])
        n_s = int(bank.num_vertices[s])
        for r in range(n_s):
            x, y = float(vertices_pix[b, r, 0]), float(vertices_pix[b, r, 1])
            if not (math.isfinite(x) and math.isfinite(y)):
                continue
            cx, cy = math.floor(x / cfg.stride), math.floor(y / cfg.stride)
            if not (visible[b, r] and 0 <= cx < w and 0 <= cy < h):
                continue
            f = features[b, :, cy, cx]
            logits = []
            for j in range(n_s):
                dx = float(vertices_pix[b, j, 0]) - x
                dy = float(vertices_pix[b, j, 1]) - y
                if j != r and math.sqrt(dx * dx + dy * dy) < cfg.remove_near_pix:
                    continue  # removed from the negatives
                logits.append(torch.dot(f, theta_all[s, j]) / cfg.temperature)
            for k in range(clutter.shape[0]):
                logits.append(torch.dot(f, clutter[k]) / cfg.temperature + math.log(cfg.clutter_weight))
            target = torch.dot(f, theta_all[s, r]) / cfg.temperature
            terms.append(torch.logsumexp(torch.stack(logits), 0) - target)
    ce = torch.stack(terms).mean()
    sims = []
    for b in range(bsz):
        s = int(subtype[b])
        n_s = int(bank.num_vertices[s])
        for cell in background_cells[b].tolist():
            if cell < 0:
                continue
            g = features[b, :, cell // w, cell % w]
            sims.append(torch.stack([torch.dot(g, theta_all[s, j]) for j in range(n_s)]).mean())
    reg = torch.stack(sims).mean()
    return ce + cfg.clutter_reg_weight * reg, ce, reg


def tiny_case(seed=0, h=3, w=4, stride=8):
    g = torch.Generator().manual_seed(seed)
    bank = NeuralMeshModel([5, 7], feature_dim=6, num_clutter=4, generator=g).to(torch.float64)
    subtype = torch.tensor([0, 1, 0])
    # Positions range a little beyond the crop so some visible vertices fall outside the map.
    span = torch.tensor([w * stride, h * stride], dtype=torch.float64)
    vertices_pix = torch.rand(3, 7, 2, generator=g, dtype=torch.float64) * (span + 8) - 4
    visible = torch.rand(3, 7, generator=g) < 0.7
    visible[[0, 2], 5:] = False  # padding rows of subtype 0
    visible[0, 0] = True
    vertices_pix[0, 0] = torch.tensor([2.0, 3.0])  # cell (0, 0): in the map
    vertices_pix[0, 2] = torch.tensor([9.0, 5.0])  # 7 px from vertex 0: "near"
    vertices_pix[2, 3, 0] = float("nan")  # a vertex behind the camera
    features = F.normalize(torch.randn(3, 6, h, w, generator=g, dtype=torch.float64), dim=1)
    return features.requires_grad_(True), vertices_pix, visible, subtype, bank


@pytest.mark.parametrize(
    "cfg",
    [
        ContrastiveLossConfig(remove_near_pix=10.0),
        ContrastiveLossConfig(remove_near_pix=20.0, stride=4),
        ContrastiveLossConfig(),
    ],
    ids=["near10", "stride4", "default"],
)
def test_loss_matches_per_vertex_reference_float64(cfg):
    h, w = (6, 8) if cfg.stride == 4 else (3, 4)
    features, vertices_pix, visible, subtype, bank = tiny_case(h=h, w=w, stride=cfg.stride)
    bg = torch.tensor([[1, 5, 11, 7, 3], [0, 2, -1, 9, 10], [4, 6, 8, -1, -1]])
    out = contrastive_loss(features, vertices_pix, visible, subtype, bank, cfg, background_cells=bg)
    out.loss.backward()
    grad = features.grad.clone()
    features.grad = None
    ref, ref_ce, ref_reg = reference_loss(features, vertices_pix, visible, subtype, bank, cfg, bg)
    ref.backward()
    torch.testing.assert_close(out.contrastive, ref_ce)
    torch.testing.assert_close(out.clutter_reg, ref_reg)
    torch.testing.assert_close(out.loss, ref)
    torch.testing.assert_close(grad, features.grad)

    # Returned samples: visibility also requires the vertex inside the map.
    _, inside = vertex_cells(vertices_pix, cfg.stride, (h, w))
    assert torch.equal(out.visible, visible & inside)
    assert not out.visible[2, 3] and out.visible[0, 0]
    torch.testing.assert_close(out.vertex_features[0, 0], features[0, :, 0, 0].detach())
    assert torch.all(out.vertex_features[~out.visible] == 0)
    assert out.background_features.shape == (12, 6) and not out.background_features.requires_grad
    torch.testing.assert_close(out.background_features[5], features[1, :, 0, 0].detach())  # image 1, cell 0


def test_remove_near_is_what_changes_the_loss():
    features, vertices_pix, visible, subtype, bank = tiny_case()
    bg = torch.full((3, 5), -1)
    far = contrastive_loss(
        features, vertices_pix, visible, subtype, bank, ContrastiveLossConfig(remove_near_pix=0.0), background_cells=bg
    )
    near = contrastive_loss(
        features, vertices_pix, visible, subtype, bank, ContrastiveLossConfig(remove_near_pix=10.0), background_cells=bg
    )
    assert near.contrastive < far.contrastive  # fewer negatives, smaller cross-entropy
    assert far.clutter_reg == 0 and far.background_features.shape == (0, 6)


def test_remove_near_mask_against_brute_force():
    g = torch.Generator().manual_seed(1)
    pts = torch.rand(2, 9, 2, generator=g) * 100
    pts[1, 4] = float("nan")
    pts[0, 3] = pts[0, 1] + torch.tensor([30.0, 40.0])  # exactly 50 px apart
    for thr in (0.0, 25.0, 50.0, 80.0):
        mask = remove_near_mask(pts, thr)
        for b in range(2):
            for r in range(9):
                for j in range(9):
                    d = math.dist(pts[b, r].tolist(), pts[b, j].tolist())
                    assert bool(mask[b, r, j]) == (j != r and d < thr), (thr, b, r, j)


def test_vertex_cells_floor_and_inside():
    pts = torch.tensor([[[0.0, 0.0], [7.99, 8.0], [31.9, 23.9], [32.0, 1.0], [-0.01, 3.0], [float("inf"), 1.0]]])
    flat, inside = vertex_cells(pts, 8, (3, 4))
    assert inside.tolist() == [[True, True, True, False, False, False]]
    assert flat[0, :3].tolist() == [0, 1 * 4 + 0, 2 * 4 + 3]


def test_background_cells_are_free_distinct_and_padded():
    g = torch.Generator().manual_seed(3)
    occupied = torch.rand(50, 12, generator=g) < 0.6
    occupied[0] = True  # no free cell at all
    occupied[1] = True
    occupied[1, [2, 7]] = False  # exactly two free cells
    cells = sample_background_cells(occupied, 5, g)
    assert cells.shape == (50, 5)
    assert cells[0].tolist() == [-1] * 5
    assert sorted(cells[1, :2].tolist()) == [2, 7] and cells[1, 2:].tolist() == [-1] * 3
    for b in range(50):
        picked = [c for c in cells[b].tolist() if c >= 0]
        assert len(picked) == len(set(picked)) == min(5, int((~occupied[b]).sum()))
        assert not any(occupied[b, c] for c in picked)
    assert sample_background_cells(occupied, 20, None).shape == (50, 20)  # more than h * w cells
    one = sample_background_cells(occupied, 5, torch.Generator().manual_seed(7))
    assert torch.equal(one, sample_background_cells(occupied, 5, torch.Generator().manual_seed(7)))
    assert not torch.equal(one, sample_background_cells(occupied, 5, torch.Generator().manual_seed(8)))


@pytest.mark.parametrize("rule", ["no_vertex", "no_visible_vertex"])
def test_sampled_background_never_hits_a_blocked_cell(rule):
    features, vertices_pix, visible, subtype, bank = tiny_case(seed=2)
    cfg = ContrastiveLossConfig(background_cells=rule)
    flat, inside = vertex_cells(vertices_pix, 8, (3, 4))
    real = torch.arange(7)[None, :] < bank.num_vertices[subtype][:, None]  # padding rows are no vertices
    seen = set()
    for seed in range(20):
        out = contrastive_loss(
            features, vertices_pix, visible, subtype, bank, cfg, generator=torch.Generator().manual_seed(seed)
        )
        for b in range(3):
            blocking = out.visible[b] if rule == "no_visible_vertex" else real[b] & inside[b]
            blocked = set(flat[b][blocking].tolist())
            picked = {c for c in out.background_cells[b].tolist() if c >= 0}
            assert not blocked & picked
            assert len(picked) == min(5, 12 - len(blocked))
            seen |= {(b, c) for c in picked}
    hidden_only = {(b, c) for b in range(3) for c in set(flat[b][real[b] & inside[b] & ~visible[b]].tolist())}
    hidden_only -= {(b, c) for b in range(3) for c in flat[b][visible[b] & inside[b]].tolist()}
    assert hidden_only  # the case has cells that only hidden vertices fall in ...
    assert bool(hidden_only & seen) == (rule == "no_visible_vertex")  # ... drawn only under the looser rule


def test_no_visible_vertex_gives_zero_contrastive_term_and_finite_gradient():
    features, vertices_pix, visible, subtype, bank = tiny_case()
    out = contrastive_loss(
        features, vertices_pix, torch.zeros_like(visible), subtype, bank, generator=torch.Generator().manual_seed(0)
    )
    assert out.contrastive == 0 and out.background_features.shape == (15, 6)
    out.loss.backward()
    assert torch.isfinite(features.grad).all()


def test_loss_input_errors_name_the_problem():
    features, vertices_pix, visible, subtype, bank = tiny_case()
    with pytest.raises(BankInputError, match="needs 7"):
        contrastive_loss(features, vertices_pix[:, :5], visible[:, :5], subtype, bank)
    with pytest.raises(BankInputError, match="features of shape"):
        contrastive_loss(features[:, :4], vertices_pix, visible, subtype, bank)
    bad = visible.clone()
    bad[0, 6] = True
    with pytest.raises(BankInputError, match=r"visible\[0, 6\]"):
        contrastive_loss(features, vertices_pix, bad, subtype, bank)
    with pytest.raises(BankInputError, match="background_cells"):
        contrastive_loss(features, vertices_pix, visible, subtype, bank, background_cells=torch.full((3, 5), 12))


def test_few_adam_steps_on_one_image_reduce_the_loss():
    """Engine-style steps (loss, Adam, bank updates) on one 64x64 image with a tiny ResNet18."""
    torch.manual_seed(0)
    net = FeatureExtractor("resnet18", "none", feature_dim=32, decoder_channels=(32, 32))
    bank = NeuralMeshModel([12], feature_dim=32, num_clutter=20, generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(0)
    image = torch.rand(1, 3, 64, 64, generator=g)
    # 12 vertices on distinct cells of the 8 x 8 map, far enough apart to be negatives.
    cells = torch.randperm(64, generator=g)[:12]
    vertices_pix = torch.stack([(cells % 8) * 8 + 4.0, (cells // 8) * 8 + 4.0], dim=-1)[None]
    visible = torch.ones(1, 12, dtype=torch.bool)
    subtype = torch.zeros(1, dtype=torch.long)
    cfg = ContrastiveLossConfig(remove_near_pix=1.0)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = []
    for step in range(5):
        out = contrastive_loss(
            net(image), vertices_pix, visible, subtype, bank, cfg, generator=torch.Generator().manual_seed(step)
        )
        assert torch.isfinite(out.loss)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        bank.update_vertices(subtype, out.vertex_features, out.visible)
        bank.update_clutter(out.background_features)
        losses.append(float(out.loss.detach()))
    assert losses[-1] < 0.5 * losses[0], losses


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_loss_and_bank_updates_on_cuda_match_cpu():
    features, vertices_pix, visible, subtype, bank = tiny_case()
    features = features.detach()
    bg = torch.tensor([[1, 5, 11, 7, 3], [0, 2, -1, 9, 10], [4, 6, 8, -1, -1]])
    cpu = contrastive_loss(features, vertices_pix, visible, subtype, bank, background_cells=bg)
    bank_gpu = bank.to("cuda")  # .to() moves the module in place: rebuild the CPU copy afterwards
    gpu = contrastive_loss(
        features.cuda(), vertices_pix.cuda(), visible.cuda(), subtype.cuda(), bank_gpu, background_cells=bg.cuda()
    )
    torch.testing.assert_close(gpu.loss.cpu(), cpu.loss)
    sampled = contrastive_loss(
        features.cuda(),
        vertices_pix.cuda(),
        visible.cuda(),
        subtype.cuda(),
        bank_gpu,
        generator=torch.Generator().manual_seed(0),  # a CPU generator works with CUDA inputs
    )
    bank_gpu.update_vertices(subtype.cuda(), sampled.vertex_features, sampled.visible)
    bank_gpu.update_clutter(sampled.background_features)
    assert (
        bank_gpu.vertex_features.is_cuda
        and int(bank_gpu.clutter_pointer.cpu()) == sampled.background_features.shape[0] % 4
    )
