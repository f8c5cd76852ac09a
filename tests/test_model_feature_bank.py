"""NeuralMeshModel: buffers, momentum update rule, FIFO clutter ring, clutter centres."""

import math

import pytest
import torch

from nemopose.mesh.types import Mesh
from nemopose.model import BankInputError, NeuralMeshModel


def unit(x, y):
    n = math.hypot(x, y)
    return [x / n, y / n]


def test_init_unit_rows_zero_padding_and_determinism():
    g = torch.Generator().manual_seed(5)
    bank = NeuralMeshModel([4, 7], feature_dim=16, num_clutter=9, generator=g)
    assert bank.vertex_features.shape == (2, 7, 16)
    assert bank.num_subtypes == 2 and bank.max_vertices == 7 and bank.feature_dim == 16 and bank.num_clutter == 9
    norms = bank.vertex_features.norm(dim=-1)
    torch.testing.assert_close(norms[0, :4], torch.ones(4))
    assert torch.all(norms[0, 4:] == 0)
    torch.testing.assert_close(norms[1], torch.ones(7))
    torch.testing.assert_close(bank.clutter_features.norm(dim=-1), torch.ones(9))
    assert bank.vertex_bank(0).shape == (4, 16)
    again = NeuralMeshModel([4, 7], feature_dim=16, num_clutter=9, generator=torch.Generator().manual_seed(5))
    assert torch.equal(again.vertex_features, bank.vertex_features)
    assert list(bank.parameters()) == []  # trained without gradients


def test_defaults_and_from_meshes():
    mesh = Mesh(torch.rand(10, 3), torch.tensor([[0, 1, 2]]))
    bank = NeuralMeshModel.from_meshes([mesh, Mesh(torch.rand(3, 3), torch.tensor([[0, 1, 2]]))])
    assert bank.num_vertices.tolist() == [10, 3]
    assert bank.feature_dim == 128 and bank.num_clutter == 5 * 512


def test_buffers_in_state_dict_roundtrip_and_move_with_to():
    bank = NeuralMeshModel([3, 5], feature_dim=4, num_clutter=6)
    bank.update_clutter(torch.randn(4, 4))
    state = bank.state_dict()
    assert set(state) == {"vertex_features", "num_vertices", "clutter_features", "clutter_pointer"}
    other = NeuralMeshModel([3, 5], feature_dim=4, num_clutter=6)
    other.load_state_dict(state)
    for name in state:
        assert torch.equal(getattr(other, name), getattr(bank, name))
    assert int(other.clutter_pointer) == 4

    as64 = other.to(torch.float64)
    assert as64.vertex_features.dtype == torch.float64 and as64.clutter_features.dtype == torch.float64
    assert as64.num_vertices.dtype == torch.int64  # integer buffers keep their dtype
    on_meta = NeuralMeshModel([3], feature_dim=4, num_clutter=6).to("meta")
    assert all(b.device.type == "meta" for b in on_meta.buffers())


def hand_bank(vertex_mean):
    bank = NeuralMeshModel([3, 2], feature_dim=2, num_clutter=4, momentum=0.9, vertex_mean=vertex_mean)
    bank.vertex_features.copy_(torch.tensor([[[1.0, 0], [0, 1], [1, 0]], [[0, 1], [1, 0], [0, 0]]]))
    subtype = torch.tensor([0, 0, 1])
    features = torch.tensor(
        [
            [[0.0, 1], [1, 0], [9, 9]],  # image 0, subtype 0: vertex 2 hidden (garbage feature)
            [[1.0, 0], [5, 5], [9, 9]],  # image 1, subtype 0: only vertex 0 seen
            [[1.0, 0], [7, 7], [9, 9]],  # image 2, subtype 1: only vertex 0 seen; row 2 is padding
        ]
    )
    visible = torch.tensor([[True, True, False], [True, False, False], [True, False, False]])
    return bank, subtype, features, visible


def test_momentum_update_by_hand_mean_over_visible_images():
    bank, subtype, features, visible = hand_bank("visible")
    bank.update_vertices(subtype, features, visible)
    # s0 v0: seen in both images, mean (0.5, 0.5): 0.9 (1, 0) + 0.1 (0.5, 0.5) = (0.95, 0.05)
    # s0 v1: seen once, mean (1, 0): 0.9 (0, 1) + 0.1 (1, 0) = (0.1, 0.9)
    # s0 v2: never seen, unchanged; s1 v0: 0.9 (0, 1) + 0.1 (1, 0); s1 v1 unchanged.
    expected = torch.tensor([[unit(0.95, 0.05), unit(0.1, 0.9), [1, 0]], [unit(0.1, 0.9), [1, 0], [0, 0]]])
    torch.testing.assert_close(bank.vertex_features, expected)


def test_momentum_update_by_hand_release_batch_mean():
    bank, subtype, features, visible = hand_bank("batch")
    bank.update_vertices(subtype, features, visible)
    # s0 v1: mean_batch(visible * f) over subtype 0's two images = (0.5, 0): 0.9 (0, 1) + (0.05, 0)
    expected = torch.tensor([[unit(0.95, 0.05), unit(0.05, 0.9), [1, 0]], [unit(0.1, 0.9), [1, 0], [0, 0]]])
    torch.testing.assert_close(bank.vertex_features, expected)


def test_vertex_update_rejects_visible_padding_and_bad_shapes():
    bank, subtype, features, visible = hand_bank("visible")
    bad = visible.clone()
    bad[2, 2] = True  # subtype 1 has only 2 vertices
    with pytest.raises(BankInputError, match=r"visible\[2, 2\].*subtype 1 has only 2"):
        bank.update_vertices(subtype, features, bad)
    with pytest.raises(BankInputError, match="features of shape"):
        bank.update_vertices(subtype, features[..., :1], visible)
    with pytest.raises(BankInputError, match="subtype indices"):
        bank.update_vertices(torch.tensor([0, 0, 2]), features, visible)


def test_vertex_update_takes_no_gradient_and_accepts_fewer_rows():
    bank, subtype, features, visible = hand_bank("visible")
    f = features[:, :2].clone().requires_grad_(True)
    bank.update_vertices(subtype, f, visible[:, :2])
    assert not bank.vertex_features.requires_grad
    torch.testing.assert_close(bank.vertex_features[0, 1], torch.tensor(unit(0.1, 0.9)))


def test_clutter_fifo_ring_wraps_around():
    bank = NeuralMeshModel([1], feature_dim=2, num_clutter=5)
    start = bank.clutter_features.clone()

    def feats(angles, scale=3.0):  # non-unit on purpose: the ring stores normalised rows
        a = torch.tensor(angles, dtype=torch.float32)
        return scale * torch.stack([a.cos(), a.sin()], dim=1)

    def row(angle):
        return torch.tensor([math.cos(angle), math.sin(angle)])

    bank.update_clutter(feats([0.1, 0.2, 0.3]))  # rows 0, 1, 2
    assert int(bank.clutter_pointer) == 3
    torch.testing.assert_close(bank.clutter_features[2], row(0.3))
    torch.testing.assert_close(bank.clutter_features[3:], start[3:])
    bank.update_clutter(feats([1.0, 1.1, 1.2, 1.3]))  # rows 3, 4, then wraps to 0, 1
    assert int(bank.clutter_pointer) == 2
    expected = torch.stack([row(1.2), row(1.3), row(0.3), row(1.0), row(1.1)])
    torch.testing.assert_close(bank.clutter_features, expected)
    # 7 > 5 features from pointer 2: as if written one by one, the last 5 survive:
    # feature i goes to row (2 + i) % 5, so rows 4, 0, 1, 2, 3 get features 2..6.
    bank.update_clutter(feats([2.0, 2.1, 2.2, 2.3, 2.4, 2.5, 2.6]))
    assert int(bank.clutter_pointer) == (2 + 7) % 5
    expected = torch.stack([row(2.3), row(2.4), row(2.5), row(2.6), row(2.2)])
    torch.testing.assert_close(bank.clutter_features, expected)
    with pytest.raises(BankInputError, match="clutter features"):
        bank.update_clutter(torch.zeros(3, 4))


def test_clutter_centers_mean_and_two_clusters():
    bank = NeuralMeshModel([1], feature_dim=2, num_clutter=2)
    bank.clutter_features.copy_(torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
    torch.testing.assert_close(bank.clutter_centers(), torch.tensor([[2**-0.5, 2**-0.5]]))

    g = torch.Generator().manual_seed(0)
    a = torch.nn.functional.normalize(torch.tensor([1.0, 0.0, 0.0]) + 0.05 * torch.randn(30, 3, generator=g), dim=1)
    b = torch.nn.functional.normalize(torch.tensor([0.0, 0.0, 1.0]) + 0.05 * torch.randn(10, 3, generator=g), dim=1)
    bank = NeuralMeshModel([1], feature_dim=3, num_clutter=40)
    bank.clutter_features.copy_(torch.cat([a, b]))
    centers = bank.clutter_centers(k=2)
    assert centers.shape == (2, 3)
    torch.testing.assert_close(centers.norm(dim=1), torch.ones(2))
    order = centers[:, 0].argsort(descending=True)
    torch.testing.assert_close(centers[order[0]], torch.nn.functional.normalize(a.mean(0), dim=0))
    torch.testing.assert_close(centers[order[1]], torch.nn.functional.normalize(b.mean(0), dim=0))
    with pytest.raises(
        BankInputError, match=r"--clutter-centers\): k must lie in \[1, 40\], the rows of the model's clutter bank"
    ):
        bank.clutter_centers(k=41)


def test_clutter_centers_empty_cluster_keeps_its_centre():
    # two distinct rows but three centres: farthest-point picks e1, e2, then e1 again,
    # whose duplicate loses every row to the first e1 centre (argmax takes the first)
    bank = NeuralMeshModel([1], feature_dim=2, num_clutter=4)
    bank.clutter_features.copy_(torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 1.0]]))
    centers = bank.clutter_centers(k=3)
    torch.testing.assert_close(centers, torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]]))
