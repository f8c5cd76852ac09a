"""Cuboid meshes: box fit, grid layout, winding, SingleCuboid / MultiCuboid, the CLI."""

import itertools
import math
import shutil

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from nemopose.cli import main
from nemopose.mesh import (
    Mesh,
    cuboid_mesh,
    fit_box,
    fit_box_release,
    make_cuboids,
    multi_cuboid,
    read_off,
    release_cuboid_mesh,
    single_cuboid,
    write_off,
)


def signed_volume(mesh: Mesh) -> float:
    """Volume enclosed by a closed surface, positive when its triangles wind outwards."""
    v = mesh.vertices.to(torch.float64)[mesh.faces]  # (F, 3 corners, 3)
    return float(torch.linalg.det(v).sum() / 6.0)


def face_normals(mesh: Mesh) -> torch.Tensor:
    v = mesh.vertices.to(torch.float64)[mesh.faces]
    return torch.linalg.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])


def box_mesh(lo, hi) -> Mesh:
    """The 8 corners of a box with 12 triangles (winding irrelevant here)."""
    corners = torch.tensor(list(itertools.product(*zip(lo, hi))), dtype=torch.float64)
    faces = torch.tensor(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ]
    )
    return Mesh(corners, faces)


# ------------------------------------------------------------------ fit_box


def test_fit_box_hand_worked_ignores_one_outlier_per_axis():
    g = torch.Generator().manual_seed(0)
    i = torch.arange(100, dtype=torch.float64)
    x = torch.cat([i[:99], torch.tensor([1000.0])])  # 0..98 and one far outlier -> [0, 98]
    y = torch.cat([torch.tensor([-500.0]), i[1:] / 10])  # one far low outlier -> [0.1, 9.9]
    z = i**2  # 0, 1, 4, ..., 9801: the narrowest 99 drop the top -> [0, 98**2]
    pts = torch.stack([c[torch.randperm(100, generator=g)] for c in (x, y, z)], dim=1)
    box = fit_box(pts, 0.99)
    assert box.shape == (2, 3)
    assert torch.allclose(box, torch.tensor([[0.0, 0.1, 0.0], [98.0, 9.9, 98.0**2]], dtype=torch.float64))


def test_fit_box_ignores_one_percent_outliers():
    g = torch.Generator().manual_seed(1)
    inliers = torch.rand(990, 3, generator=g) * torch.tensor([2.0, 1.0, 0.5]) - torch.tensor([1.0, 0.5, 0.25])
    directions = torch.nn.functional.normalize(torch.randn(10, 3, generator=g), dim=1)
    outliers = directions * 50
    box = fit_box(torch.cat([inliers, outliers]))
    lo, hi = inliers.min(0).values, inliers.max(0).values
    assert bool((box[0] >= lo - 1e-6).all() and (box[1] <= hi + 1e-6).all())
    # and it is still nearly the inlier box (it may drop a few inliers instead of outliers)
    assert torch.allclose(box, torch.stack([lo, hi]), atol=0.05)
    # the plain bounding box is what coverage = 1 gives
    assert torch.equal(fit_box(torch.cat([inliers, outliers]), 1.0)[1], torch.cat([inliers, outliers]).max(0).values)


@settings(max_examples=30, deadline=None)
@given(
    values=st.lists(st.floats(-100, 100, allow_nan=False, width=32), min_size=1, max_size=40),
    coverage=st.floats(0.05, 1.0),
)
def test_fit_box_matches_brute_force(values, coverage):
    """Oracle: over all pairs (lo, hi) of data values holding >= ceil(c n) points, the narrowest."""
    x = np.array(values, dtype=np.float64)
    n = len(x)
    k = max(1, math.ceil(coverage * n - 1e-9))
    best = min(hi - lo for lo in x for hi in x if hi >= lo and ((x >= lo) & (x <= hi)).sum() >= k)
    pts = torch.tensor(np.stack([x, -x, 2 * x], axis=1))
    box = fit_box(pts, coverage).numpy()
    widths = box[1] - box[0]
    assert np.allclose(widths, [best, best, 2 * best])
    for axis in range(3):
        col = pts[:, axis].numpy()
        assert ((col >= box[0, axis]) & (col <= box[1, axis])).sum() >= k


def test_fit_box_rejects_bad_input():
    with pytest.raises(ValueError, match=r"\(V, 3\)"):
        fit_box(torch.zeros(5, 2))
    with pytest.raises(ValueError, match="coverage"):
        fit_box(torch.zeros(5, 3), 0.0)


# ------------------------------------------------------------------ cuboid_mesh


def test_unit_cube_has_1014_vertices():
    mesh = cuboid_mesh(torch.zeros(3), torch.ones(3), 1000)
    assert mesh.num_vertices == 6 * 13**2 == 1014
    assert mesh.num_faces == 6 * 12 * 12 * 2
    assert mesh.vertices.dtype == torch.float32


def test_hand_worked_counts_for_a_2x1x1_box():
    # A = 2 (2 + 1 + 2) = 10, s = sqrt(10 / 1000) = 0.1 -> 20, 10, 10 vertices per edge.
    mesh = cuboid_mesh(torch.tensor([-1.0, 0, 0]), torch.tensor([1.0, 1, 1]), 1000)
    assert mesh.num_vertices == 2 * 10 * 10 + 4 * 20 * 10
    assert mesh.num_faces == 2 * (2 * 9 * 9 + 4 * 19 * 9)
    # each x = const face carries a 10 x 10 grid with step 1 / 9
    on_plus_x = mesh.vertices[mesh.vertices[:, 0] == 1.0]
    assert torch.unique(on_plus_x[:, 1]).numel() == 10
    assert torch.allclose(torch.unique(on_plus_x[:, 1]), torch.linspace(0, 1, 10))


def test_thin_box_keeps_at_least_two_vertices_per_edge():
    mesh = cuboid_mesh(torch.zeros(3), torch.tensor([1.0, 1.0, 1e-3]), 10)
    # s = sqrt(2.004 / 10) ~ 0.45: round(1 / s) = 2 and max(2, round(0.002)) = 2
    assert mesh.num_vertices == 6 * 4
    assert mesh.num_faces == 6 * 2


def check_cuboid(mesh, lo, hi):
    lo = torch.as_tensor(lo, dtype=torch.float64)
    hi = torch.as_tensor(hi, dtype=torch.float64)
    v = mesh.vertices.to(torch.float64)
    tol = 1e-5 * float((hi - lo).max())
    # every vertex lies inside the box and on (at least) one of its faces
    assert bool(((v >= lo - tol) & (v <= hi + tol)).all())
    on_face = ((v - lo).abs() <= tol) | ((v - hi).abs() <= tol)
    assert bool(on_face.any(dim=1).all())
    # every box face is populated
    for axis in range(3):
        assert bool(((v[:, axis] - lo[axis]).abs() <= tol).any() and ((v[:, axis] - hi[axis]).abs() <= tol).any())
    # winding: the enclosed signed volume is the box volume, and every normal points out
    assert signed_volume(mesh) == pytest.approx(float(torch.prod(hi - lo)), rel=1e-4)
    normals = face_normals(mesh)
    assert bool((normals.norm(dim=1) > 0).all())
    centroids = v[mesh.faces].mean(dim=1)
    assert bool(((normals * (centroids - (lo + hi) / 2)).sum(dim=1) > 0).all())
    # and each normal is the axis normal of the box face the triangle lies on
    unit = torch.nn.functional.normalize(normals, dim=1)
    axis_of = unit.abs().argmax(dim=1)
    assert torch.allclose(unit.abs().max(dim=1).values, torch.ones(len(unit), dtype=torch.float64), atol=1e-6)
    for f, a in enumerate(axis_of.tolist()):
        if unit[f, a] > 0:
            assert abs(centroids[f, a] - hi[a]) <= tol
        else:
            assert abs(centroids[f, a] - lo[a]) <= tol


def test_cube_surface_and_winding():
    lo, hi = torch.tensor([-0.3, 1.0, 2.0]), torch.tensor([0.7, 1.4, 2.9])
    check_cuboid(cuboid_mesh(lo, hi, 600), lo, hi)


@settings(max_examples=15, deadline=None)
@given(
    corner=st.tuples(*[st.floats(-5, 5)] * 3),
    size=st.tuples(*[st.floats(0.3, 3.0)] * 3),
    target=st.integers(200, 3000),
)
def test_cuboid_properties(corner, size, target):
    lo = torch.tensor(corner, dtype=torch.float64)
    hi = lo + torch.tensor(size, dtype=torch.float64)
    mesh = cuboid_mesh(lo, hi, target)
    assert mesh.vertices.dtype == torch.float64
    check_cuboid(mesh, lo, hi)
    # the count follows the target (rounding of the per-edge counts costs up to ~25 %)
    assert abs(mesh.num_vertices - target) <= 0.3 * target


def test_spacing_is_roughly_uniform():
    lo, hi = torch.zeros(3), torch.tensor([2.0, 1.0, 0.5])
    mesh = cuboid_mesh(lo, hi, 1000)
    v = mesh.vertices.to(torch.float64)
    d = torch.cdist(v, v)
    d[d < 1e-9] = float("inf")  # the same point (itself, or an edge vertex repeated on another face)
    nearest = d.min(dim=1).values
    spacing = math.sqrt(2 * (2 * 1 + 1 * 0.5 + 0.5 * 2) / 1000)
    assert float(nearest.max() / nearest.min()) < 1.25
    assert float(nearest.min()) > 0.8 * spacing and float(nearest.max()) < 1.25 * spacing


def test_cuboid_mesh_rejects_empty_box():
    with pytest.raises(ValueError, match="box_max > box_min"):
        cuboid_mesh(torch.zeros(3), torch.tensor([1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        cuboid_mesh(torch.zeros(2), torch.ones(2))


# ------------------------------------------------------------------ single / multi


def test_single_versus_multi():
    a = box_mesh([0, 0, 0], [1, 1, 1])
    b = box_mesh([2, -1, 0], [4, 1, 0.5])
    multi = multi_cuboid([a, b], 500, coverage=1.0)
    assert len(multi) == 2
    assert torch.allclose(multi[0].bounds(), torch.tensor([[0.0, 0, 0], [1, 1, 1]], dtype=torch.float64))
    assert torch.allclose(multi[1].bounds(), torch.tensor([[2.0, -1, 0], [4, 1, 0.5]], dtype=torch.float64))
    single = single_cuboid([a, b], 500, coverage=1.0)
    assert torch.allclose(single.bounds(), torch.tensor([[0.0, -1, 0], [4, 1, 1]], dtype=torch.float64))
    # each is a full cuboid with about the target count
    for m in multi + [single]:
        assert 0.75 * 500 <= m.num_vertices <= 1.25 * 500


# ------------------------------------------------------------------ make_cuboids and the CLI


@pytest.fixture
def cad_dir(tmp_path):
    d = tmp_path / "CAD" / "car"
    write_off(box_mesh([0, 0, 0], [1, 2, 1]), d / "01.off")
    write_off(box_mesh([-1, 0, 0], [1, 1, 1]), d / "02.off")
    # not CAD subtypes: ignored
    write_off(box_mesh([0, 0, 0], [50, 50, 50]), d / "00.off")
    write_off(box_mesh([0, 0, 0], [50, 50, 50]), d / "1.off")
    write_off(box_mesh([0, 0, 0], [50, 50, 50]), d / "03_old.off")
    (d / "README.txt").write_text("not a mesh\n")
    return d


def test_make_cuboids_multi(cad_dir, tmp_path):
    out = tmp_path / "cuboids"
    paths = make_cuboids(cad_dir, out, "multi", 300)
    assert [p.name for p in paths] == ["01.off", "02.off"]
    assert sorted(p.name for p in out.iterdir()) == ["01.off", "02.off"]
    # 8 corners: the 99 % window over 8 vertices keeps all of them
    assert torch.allclose(read_off(paths[0]).bounds(), torch.tensor([[0.0, 0, 0], [1, 2, 1]]))
    assert torch.allclose(read_off(paths[1]).bounds(), torch.tensor([[-1.0, 0, 0], [1, 1, 1]]))


def test_make_cuboids_single(cad_dir, tmp_path):
    paths = make_cuboids(cad_dir, tmp_path / "single", "single", 300)
    assert [p.name for p in paths] == ["01.off"]
    mesh = read_off(paths[0])
    assert torch.allclose(mesh.bounds(), torch.tensor([[-1.0, 0, 0], [1, 2, 1]]))
    check_cuboid(mesh, [-1.0, 0, 0], [1, 2, 1])


def test_make_cuboids_reads_obj_cad_files_and_refuses_two_files_of_one_subtype(cad_dir, tmp_path):
    from nemopose.mesh import write_obj

    obj = tmp_path / "CAD" / "speaker"
    write_obj(read_off(cad_dir / "02.off"), obj / "02.OBJ")
    shutil.copy(cad_dir / "01.off", obj / "01.off")
    paths = make_cuboids(obj, tmp_path / "out", "multi", 300)
    assert [p.name for p in paths] == ["01.off", "02.off"]  # always written as .off, under the subtype's number
    assert torch.allclose(read_off(paths[1]).bounds(), torch.tensor([[-1.0, 0, 0], [1, 1, 1]]))
    shutil.copy(cad_dir / "02.off", obj / "02.off")
    with pytest.raises(ValueError, match=r"subtype 02 has two CAD files, 02.OBJ and 02.off; keep one"):
        make_cuboids(obj, tmp_path / "out", "multi", 300)


def test_make_cuboids_errors(tmp_path, cad_dir):
    with pytest.raises(ValueError, match="mode"):
        make_cuboids(cad_dir, tmp_path / "o", "double")
    flat = tmp_path / "flat"
    flat.mkdir()
    (flat / "01.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    with pytest.raises(
        ValueError, match=r"flat/01.off: the box holding 0.99 of the vertices is flat .*raise --coverage"
    ):
        make_cuboids(flat, tmp_path / "o", "multi")
    with pytest.raises(
        ValueError, match=r"car: the CAD models together: the box holding 0.001 of the vertices is flat"
    ):
        make_cuboids(cad_dir, tmp_path / "o", "single", coverage=0.001)
    # one flat subtype beside a solid one is fine for the single cuboid over both
    write_off(box_mesh([0, 0, 0], [1, 2, 1]), flat / "02.off")
    assert [p.name for p in make_cuboids(flat, tmp_path / "o", "single", 300)] == ["01.off"]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match=r"empty.*01\.off"):
        make_cuboids(empty, tmp_path / "o", "multi")


def test_cli_cuboid(cad_dir, tmp_path):
    runner = CliRunner()
    out = tmp_path / "cli_out"
    args = ["cuboid", "--cad", str(cad_dir), "--out", str(out), "--mode", "multi", "--vertices", "1000"]
    result = runner.invoke(main, args)
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.iterdir()) == ["01.off", "02.off"]
    for name in ("01.off", "02.off"):
        n = read_off(out / name).num_vertices
        assert f"{out / name} ({n} vertices" in result.output

    result = runner.invoke(main, ["cuboid", "--cad", str(cad_dir), "--out", str(tmp_path / "s"), "--mode", "single"])
    assert result.exit_code == 0, result.output
    assert [p.name for p in (tmp_path / "s").iterdir()] == ["01.off"]

    result = runner.invoke(main, ["cuboid", "--cad", str(cad_dir), "--out", str(out), "--mode", "both"])
    assert result.exit_code == 2 and "both" in result.output


def test_cli_cuboid_reports_bad_file(cad_dir, tmp_path):
    (cad_dir / "02.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 9\n")
    result = CliRunner().invoke(main, ["cuboid", "--cad", str(cad_dir), "--out", str(tmp_path / "o")])
    assert result.exit_code == 1
    assert "02.off, line 6" in result.output
    assert "Traceback" not in result.output


def test_an_output_folder_that_cannot_be_made_is_one_line_naming_it(cad_dir, tmp_path):
    # every command: an OSError (here: --out under a file; also a read-only or full disk)
    # is reported as the path and the reason, not a traceback
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    for args in (
        ["cuboid", "--cad", str(cad_dir), "--out", str(blocker / "sub")],
        ["synth", "--out", str(blocker / "sub"), "--n-train", "1", "--n-test", "1", "--no-progress"],
    ):
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 1 and isinstance(result.exception, SystemExit), (result.exception, result.output)
        assert f"Error: Not a directory: {blocker / 'sub'}" in result.output and "Traceback" not in result.output


def test_nemopose_traceback_adds_the_traceback_behind_an_error_line(cad_dir, tmp_path, monkeypatch):
    (cad_dir / "02.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 9\n")
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    bad_file = ["cuboid", "--cad", str(cad_dir), "--out", str(tmp_path / "o")]
    bad_out = ["synth", "--out", str(blocker / "sub"), "--n-train", "1", "--n-test", "1", "--no-progress"]
    for value, shown in (("1", True), ("0", False), ("", False)):
        monkeypatch.setenv("NEMOPOSE_TRACEBACK", value)
        for args, error in ((bad_file, "02.off, line 6"), (bad_out, f"Error: Not a directory: {blocker / 'sub'}")):
            result = CliRunner().invoke(main, args)
            assert result.exit_code == 1 and error in result.output, result.output
            assert ("Traceback (most recent call last)" in result.output) == shown, (value, result.output)
            # the traceback comes before the error line, and the error line is still the last
            assert result.output.rstrip().splitlines()[-1].startswith("Error:")


# -- the release's rule (docs/release-models.md) ------------------------------------------------


def _release_reference(box_min, box_max, target=1000):
    """The release's cuboid, written out loop by loop from its documented rule."""
    lo, hi = [float(v) for v in box_min], [float(v) for v in box_max]
    ext = [high - low for low, high in zip(lo, hi)]
    e = math.sqrt(2 * (ext[0] * ext[1] + ext[1] * ext[2] + ext[2] * ext[0]) / target)
    n = [int(x / e + 1) for x in ext]
    axis = [[lo[a] + (hi[a] - lo[a]) * k / (n[a] - 1) for k in range(n[a])] for a in range(3)]
    verts, faces = [], []

    def grid(points_rows):  # rows of vertices, each row fastest-varying
        b, L = len(verts), len(points_rows[0])
        for row in points_rows:
            verts.extend(row)
        for r in range(len(points_rows) - 1):
            for c in range(L - 1):
                faces.append((b + r * L + c, b + r * L + c + 1, b + (r + 1) * L + c))
                faces.append((b + (r + 1) * L + c + 1, b + r * L + c + 1, b + (r + 1) * L + c))

    for z in (lo[2], hi[2]):
        grid([[(x, y, z) for x in axis[0]] for y in axis[1]])
    for y in (lo[1], hi[1]):
        grid([[(x, y, z) for x in axis[0]] for z in axis[2]])
    for x in (lo[0], hi[0]):
        grid([[(x, y, z) for y in axis[1]] for z in axis[2]])
    return torch.tensor(verts, dtype=torch.float64), torch.tensor(faces, dtype=torch.int64)


def test_release_cuboid_of_a_unit_cube_with_two_by_two_grids_worked_by_hand():
    # A = 6, target 6: e = 1, int(1 / 1 + 1) = 2 vertices per edge; 6 grids of 4 vertices, 2 triangles each
    mesh = release_cuboid_mesh(torch.zeros(3), torch.ones(3), target_vertices=6)
    assert mesh.vertices[:8].tolist() == [
        [0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0],  # z = min: x fastest, then y
        [0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1],  # z = max
    ]  # fmt: skip
    assert mesh.vertices[8:12].tolist() == [[0, 0, 0], [1, 0, 0], [0, 0, 1], [1, 0, 1]]  # y = min: x, then z
    assert mesh.vertices[16:20].tolist() == [[0, 0, 0], [0, 1, 0], [0, 0, 1], [0, 1, 1]]  # x = min: y, then z
    assert mesh.faces[:4].tolist() == [[0, 1, 2], [3, 1, 2], [4, 5, 6], [7, 5, 6]]
    assert mesh.num_vertices == 24 and mesh.num_faces == 12


def test_release_cuboid_matches_the_documented_rule_vertex_for_vertex():
    box_min, box_max = torch.tensor([-0.8, -2.1, 0.0]), torch.tensor([0.75, 2.05, 1.3])
    mesh = release_cuboid_mesh(box_min, box_max)
    verts, faces = _release_reference(box_min, box_max)
    assert mesh.vertices.shape == verts.shape and torch.allclose(mesh.vertices, verts, rtol=0, atol=1e-12)
    assert torch.equal(mesh.faces, faces)


def test_release_box_holds_one_more_vertex_than_the_nemopose_box():
    # 198 coordinates in [0, 1] and two outliers: the release's window holds int(0.99 * 200) + 1 = 199
    # of them (so one outlier), nemopose's ceil(0.99 * 200) = 198 (none)
    x = torch.cat([torch.linspace(0, 1, 198, dtype=torch.float64), torch.tensor([5.0, 10.0], dtype=torch.float64)])
    v = torch.stack([x, x * 2, -x], dim=1)
    release, ours = fit_box_release(v), fit_box(v)
    assert release[:, 0].tolist() == [0.0, 5.0] and release[:, 1].tolist() == [0.0, 10.0]
    assert release[:, 2].tolist() == [-5.0, 0.0]
    assert ours[:, 0].tolist() == [0.0, 1.0]


def test_make_cuboids_release_rule_writes_the_release_files(tmp_path):
    cad = tmp_path / "CAD" / "car"
    cad.mkdir(parents=True)
    rng = torch.Generator().manual_seed(0)
    boxes = []
    for k in (1, 2):
        v = torch.rand(60, 3, generator=rng, dtype=torch.float64) * torch.tensor(
            [2.0, 1.0, 0.5 * k], dtype=torch.float64
        )
        write_off(Mesh(v, torch.tensor([[0, 1, 2]])), cad / f"0{k}.off")
        boxes.append(fit_box_release(v))
    multi = make_cuboids(cad, tmp_path / "CAD_multi" / "car", mode="multi", rule="release")
    single = make_cuboids(cad, tmp_path / "CAD_single" / "car", mode="single", rule="release")
    assert [p.name for p in multi] == ["01.off", "02.off"] and [p.name for p in single] == ["01.off"]
    for path, box in zip(multi, boxes):
        verts, faces = _release_reference(box[0], box[1])
        mesh = read_off(path)
        assert torch.equal(mesh.faces, faces) and torch.allclose(mesh.vertices.double(), verts, atol=1e-15)
        line = path.read_text().splitlines()[2]
        assert all(len(t.split(".")[1]) == 16 for t in line.split())  # 16 decimals, as the release's files
    pooled = torch.cat([read_off(cad / "01.off").vertices, read_off(cad / "02.off").vertices]).double()
    box = fit_box_release(pooled)
    assert torch.equal(read_off(single[0]).faces, _release_reference(box[0], box[1])[1])
