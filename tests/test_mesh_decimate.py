"""Decimation: vertex count near the target, shape kept, unreferenced vertices removed."""

import pytest
import torch
import trimesh

from nemopose.mesh import Mesh, compact, cuboid_mesh, decimate


def icosphere(subdivisions=3) -> Mesh:
    s = trimesh.creation.icosphere(subdivisions=subdivisions)  # unit sphere, 642 vertices at 3
    return Mesh(torch.tensor(s.vertices, dtype=torch.float32), torch.tensor(s.faces))


def all_referenced(mesh: Mesh) -> bool:
    return torch.unique(mesh.faces).numel() == mesh.num_vertices


@pytest.mark.parametrize("target", [100, 250, 500])
def test_decimate_sphere_reaches_target(target):
    sphere = icosphere()
    out = decimate(sphere, target)
    assert abs(out.num_vertices - target) <= 0.15 * target
    assert all_referenced(out)
    assert out.vertices.dtype == torch.float32
    # a closed genus-0 surface stays one: Euler characteristic V - E + F = 2
    edges = torch.cat([out.faces[:, [0, 1]], out.faces[:, [1, 2]], out.faces[:, [2, 0]]]).sort(dim=1).values
    n_edges = torch.unique(edges, dim=0).shape[0]
    assert out.num_vertices - n_edges + out.num_faces == 2
    # the shape is kept: every vertex stays near the unit sphere
    radius = out.vertices.norm(dim=1)
    assert float(radius.min()) > 0.85 and float(radius.max()) < 1.05


def test_decimate_open_grids():
    # six separate open grids (the cuboid's faces share no vertices)
    cube = cuboid_mesh(torch.zeros(3), torch.ones(3), 1000)
    out = decimate(cube, 400)
    assert abs(out.num_vertices - 400) <= 0.15 * 400
    assert all_referenced(out)


def test_small_mesh_returned_unchanged():
    sphere = icosphere(1)  # 42 vertices
    assert decimate(sphere, 100) is sphere
    assert decimate(sphere, 42) is sphere


def test_unreferenced_vertices_are_removed():
    sphere = icosphere(1)
    extra = torch.cat([sphere.vertices, torch.full((5, 3), 7.0)])  # 5 stray vertices nothing uses
    padded = Mesh(extra, sphere.faces)
    out = decimate(padded, 45)  # 47 vertices, but only 42 referenced: within target after cleaning
    assert out.num_vertices == 42 and all_referenced(out)
    assert torch.equal(out.vertices, sphere.vertices) and torch.equal(out.faces, sphere.faces)


def test_compact_hand_worked():
    v = torch.arange(15, dtype=torch.float32).reshape(5, 3)
    mesh = Mesh(v, torch.tensor([[0, 2, 4], [1, 1, 3], [4, 2, 0]]))  # face 1 is degenerate
    out = compact(mesh)
    assert out.faces.tolist() == [[0, 1, 2], [2, 1, 0]]
    assert torch.equal(out.vertices, v[[0, 2, 4]])


def test_decimate_rejects_tiny_target():
    with pytest.raises(ValueError, match="target_vertices"):
        decimate(icosphere(1), 3)
