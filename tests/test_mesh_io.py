"""Mesh file I/O: .off / .obj round trips, tolerant parsing, clear errors, PASCAL3D+ .mat."""

import os

import numpy as np
import pytest
import scipy.io
import torch

from nemopose.mesh import (
    Mesh,
    MeshFormatError,
    read_mesh,
    read_obj,
    read_off,
    read_pascal_cad_mat,
    write_obj,
    write_off,
)
from prepare_fixtures import corrupt_middle


def random_mesh(n_vertices=20, n_faces=30, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    # coordinates over six orders of magnitude, to exercise the number formatting
    scale = 10.0 ** torch.randint(-3, 3, (n_vertices, 1), generator=g).to(torch.float64)
    v = (torch.randn(n_vertices, 3, generator=g, dtype=torch.float64) * scale).to(dtype)
    f = torch.randint(0, n_vertices, (n_faces, 3), generator=g)
    return Mesh(v, f)


def write_text(path, text):
    path.write_text(text)
    return path


# ------------------------------------------------------------------ round trips


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("fmt", ["off", "obj"])
def test_round_trip_is_exact(tmp_path, fmt, dtype):
    mesh = random_mesh(dtype=dtype)
    write, read = {"off": (write_off, read_off), "obj": (write_obj, read_obj)}[fmt]
    path = write(mesh, tmp_path / f"m.{fmt}")
    back = read(path, dtype=dtype)
    assert back.vertices.dtype == dtype
    assert torch.equal(back.vertices, mesh.vertices)
    assert torch.equal(back.faces, mesh.faces)
    # read_mesh dispatches on the suffix and gives the same mesh
    again = read_mesh(path, dtype=dtype)
    assert torch.equal(again.vertices, mesh.vertices) and torch.equal(again.faces, mesh.faces)


def test_written_off_has_the_documented_layout(tmp_path):
    mesh = Mesh(torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), torch.tensor([[0, 1, 2]]))
    lines = write_off(mesh, tmp_path / "t.off").read_text().splitlines()
    assert lines[0] == "OFF"
    assert lines[1].split() == ["3", "1", "0"]
    assert lines[3].split() == ["1", "0", "0"]
    assert lines[-1].split() == ["3", "0", "1", "2"]


def test_obj_faces_are_written_one_based(tmp_path):
    mesh = Mesh(torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), torch.tensor([[0, 1, 2]]))
    text = write_obj(mesh, tmp_path / "t.obj").read_text()
    assert "f 1 2 3" in text.splitlines()


def test_write_creates_parent_folders(tmp_path):
    path = write_off(random_mesh(), tmp_path / "a" / "b" / "m.off")
    assert path.is_file()


def test_writes_are_atomic(tmp_path, monkeypatch):
    target = write_off(random_mesh(seed=1), tmp_path / "m.off")
    before = target.read_text()

    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        write_off(random_mesh(seed=2), target)
    # the old file is intact and no temporary file is left behind
    assert target.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.off"]


def test_overwrite_replaces_content(tmp_path):
    target = write_obj(random_mesh(seed=1), tmp_path / "m.obj")
    mesh2 = random_mesh(n_vertices=5, n_faces=2, seed=3)
    write_obj(mesh2, target)
    assert read_obj(target).num_vertices == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.obj"]


# ------------------------------------------------------------------ tolerant OFF


def test_off_tolerant_layout(tmp_path):
    text = """# a comment before the header
OFF 5 3 0   # counts on the header line

  0  0   0
1.0 0 0 # a trailing comment
\t1 1 0
0 1 0

0.5 0.5 1e0
# faces: a quad with a colour, a triangle with RGBA, a pentagon
4 0 1 2 3   255 0 0
3 0 1 4 0.1 0.2 0.3 1.0
5 0 1 2 3 4
"""
    mesh = read_off(write_text(tmp_path / "t.off", text))
    assert mesh.vertices.tolist() == [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 1]]
    # hand-worked fans: quad (0 1 2 3) -> (0 1 2) (0 2 3); pentagon -> (0 1 2) (0 2 3) (0 3 4)
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 4], [0, 1, 2], [0, 2, 3], [0, 3, 4]]


def test_off_counts_on_the_next_line_and_glued(tmp_path):
    body = "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    a = read_off(write_text(tmp_path / "a.off", "OFF\n3 1 0\n" + body))
    b = read_off(write_text(tmp_path / "b.off", "OFF3 1 0\n" + body))
    c = read_off(write_text(tmp_path / "c.off", "OFF\n3 1\n" + body))  # edge count left out
    for m in (a, b, c):
        assert m.faces.tolist() == [[0, 1, 2]]
        assert m.num_vertices == 3
    bom = tmp_path / "bom.off"  # as some Windows tools save text
    bom.write_bytes("\ufeffOFF\n3 1 0\n".encode("utf-8") + body.encode())
    assert read_off(bom).faces.tolist() == [[0, 1, 2]]


def test_off_coff_vertex_colours_ignored(tmp_path):
    text = "COFF\n3 1 0\n0 0 0 255 0 0 255\n1 0 0 0 255 0 255\n0 1 0 0 0 255 255\n3 0 1 2\n"
    mesh = read_off(write_text(tmp_path / "c.off", text))
    assert mesh.vertices.tolist() == [[0, 0, 0], [1, 0, 0], [0, 1, 0]]


@pytest.mark.parametrize(
    "text, line, needle",
    [
        ("PLY\n3 1 0\n", 1, "OFF"),
        ("OFF\n3 x 0\n", 2, "face count"),
        ("OFF\n3 1 0\n0 0 0\n1 0\n0 1 0\n3 0 1 2\n", 4, "vertex 1"),
        ("OFF\n3 1 0\n0 0 0\n1 zero 0\n0 1 0\n3 0 1 2\n", 4, "vertex 1"),
        ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n", 6, "[0, 3)"),
        ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n4 0 1 2\n", 6, "4 indices"),
        ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n2 0 1\n", 6, "at least 3 corners"),
        ("# comment\n\nOFF\n3 1 0\n0 0 0\n1 0 0\n0 1 nan\n3 0 1 2\n", 7, "finite"),
    ],
)
def test_off_errors_name_file_and_line(tmp_path, text, line, needle):
    path = write_text(tmp_path / "bad.off", text)
    with pytest.raises(MeshFormatError) as info:
        read_off(path)
    message = str(info.value)
    assert str(path) in message
    assert f"line {line}:" in message
    assert needle in message
    assert info.value.line == line
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    "text, needle",
    [
        ("", "empty"),
        ("OFF\n", "counts"),
        ("OFF\n3 1 0\n0 0 0\n1 0 0\n", "expected 3 vertices; the file ended after 2"),
        ("OFF\n3 2 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", "expected 2 faces; the file ended after 1"),
    ],
)
def test_off_truncated_files(tmp_path, text, needle):
    path = write_text(tmp_path / "short.off", text)
    with pytest.raises(MeshFormatError, match="short.off") as info:
        read_off(path)
    assert needle in str(info.value)


# ------------------------------------------------------------------ tolerant OBJ


def test_obj_forms_negative_indices_and_polygons(tmp_path):
    text = """# exported by something
mtllib scene.mtl
o thing
v 0 0 0
v 1 0 0
v 1 1 0 1.0
v 0 1 0 0.5 0.5 0.5
vt 0 0
vt 1 0
vn 0 0 1
usemtl red
s off
f 1/1/1 2/2/1 3//1 4/1
f -4 -3 -1
l 1 2
v 0.5 0.5 1
f 1 2 5 -2
"""
    mesh = read_obj(write_text(tmp_path / "t.obj", text))
    assert mesh.vertices.tolist() == [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 1]]
    # quad fan, then -4 -3 -1 over four vertices = 0 1 3, then 1 2 5 -2 with five vertices = 0 1 4 3
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 3], [0, 1, 4], [0, 4, 3]]


@pytest.mark.parametrize(
    "text, line, needle",
    [
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", 4, "1-based"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", 4, "[1, 3]"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -4\n", 4, "before the first vertex"),
        ("v 0 0\n", 1, "v x y z"),
        ("v 0 0 0\nv 1 0 a\n", 2, "number"),
        ("v 0 0 0\nv 1 0 0\nf 1 2\n", 3, "at least 3 corners"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1/1 x/2 3\n", 4, "integer"),
    ],
)
def test_obj_errors_name_file_and_line(tmp_path, text, line, needle):
    path = write_text(tmp_path / "bad.obj", text)
    with pytest.raises(MeshFormatError) as info:
        read_obj(path)
    message = str(info.value)
    assert str(path) in message and f"line {line}:" in message and needle in message


def test_read_mesh_dispatch(tmp_path):
    mesh = random_mesh()
    upper = write_off(mesh, tmp_path / "M.OFF")
    assert torch.equal(read_mesh(upper).faces, mesh.faces)
    with pytest.raises(MeshFormatError, match=r"m\.ply.*\.off or \.obj"):
        read_mesh(tmp_path / "m.ply")


# ------------------------------------------------------------------ PASCAL3D+ CAD .mat


def save_cad_mat(path, variable, meshes, one_based=True):
    """Write ``meshes`` as a (1, K) MATLAB struct array like PASCAL3D+'s CAD/<cls>.mat."""
    fields = [("vertices", "O"), ("faces", "O"), ("pnames", "O"), ("left_front_wheel", "O")]
    struct = np.empty((1, len(meshes)), dtype=fields)
    for k, (v, f) in enumerate(meshes):
        struct[0, k]["vertices"] = np.asarray(v, dtype=np.float64)
        struct[0, k]["faces"] = np.asarray(f, dtype=np.float64) + (1 if one_based else 0)  # MATLAB doubles
        struct[0, k]["pnames"] = np.array(["left_front_wheel"], dtype=object)
        struct[0, k]["left_front_wheel"] = np.array([[0.1, 0.2, 0.3]]) if k == 0 else np.zeros((0, 0))
    scipy.io.savemat(path, {variable: struct})
    return path


def cad_models():
    tet = (
        np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]),
        np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]),
    )
    tri = (np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0.5]]), np.array([[0, 1, 2]]))
    return [tet, tri]


def test_pascal_cad_mat_faces_are_one_based(tmp_path):
    models = cad_models()
    path = save_cad_mat(tmp_path / "car.mat", "car", models)
    # sanity check of the fixture itself: loadmat sees a (1, 2) struct with 1-based faces
    raw = scipy.io.loadmat(path)["car"]
    assert raw.shape == (1, 2) and raw[0, 1]["faces"].min() == 1
    meshes = read_pascal_cad_mat(path)
    assert len(meshes) == 2
    for mesh, (v, f) in zip(meshes, models):
        assert np.array_equal(mesh.vertices.numpy(), v.astype(np.float32))
        assert mesh.faces.tolist() == f.tolist()


def test_pascal_cad_mat_variable_found_by_content(tmp_path):
    path = tmp_path / "car.mat"
    save_cad_mat(path, "models", cad_models())
    assert len(read_pascal_cad_mat(path)) == 2
    # two candidates: the one named like the file wins
    spare = np.array([(np.zeros((3, 3)), np.array([[1.0, 2, 3]]))], dtype=[("vertices", "O"), ("faces", "O")])
    data = scipy.io.loadmat(path)
    scipy.io.savemat(path, {"car": data["models"], "spare": spare.reshape(1, 1)})
    assert len(read_pascal_cad_mat(path)) == 2


def test_pascal_cad_mat_errors(tmp_path):
    zero_based = save_cad_mat(tmp_path / "boat.mat", "boat", cad_models(), one_based=False)
    with pytest.raises(MeshFormatError, match=r"boat\.mat.*boat\(1\)\.faces.*1-based"):
        read_pascal_cad_mat(zero_based)

    no_struct = tmp_path / "bus.mat"
    scipy.io.savemat(no_struct, {"bus": np.zeros((2, 2))})
    with pytest.raises(MeshFormatError, match=r"bus\.mat.*'vertices' and 'faces'.*\['bus'\]"):
        read_pascal_cad_mat(no_struct)

    two = tmp_path / "sofa.mat"
    v, f = cad_models()[1]
    rec = np.array([(v.astype(float), f.astype(float) + 1)], dtype=[("vertices", "O"), ("faces", "O")]).reshape(1, 1)
    scipy.io.savemat(two, {"a": rec, "b": rec})
    with pytest.raises(MeshFormatError, match=r"sofa\.mat.*\['a', 'b'\]"):
        read_pascal_cad_mat(two)

    bad_shape = tmp_path / "train.mat"
    rec = np.array([(np.zeros((4, 2)), f.astype(float) + 1)], dtype=[("vertices", "O"), ("faces", "O")]).reshape(1, 1)
    scipy.io.savemat(bad_shape, {"train": rec})
    with pytest.raises(MeshFormatError, match=r"train\.mat.*train\(1\)\.vertices of shape \(N, 3\)"):
        read_pascal_cad_mat(bad_shape)

    garbage = write_text(tmp_path / "chair.mat", "this is not a MATLAB file\n" * 20)
    with pytest.raises(MeshFormatError, match=r"chair\.mat"):
        read_pascal_cad_mat(garbage)
    # truncated (an interrupted download) and corrupt compressed files are named too
    whole = tmp_path / "tvmonitor.mat"
    good = np.array([(v.astype(float), f.astype(float) + 1)], dtype=[("vertices", "O"), ("faces", "O")]).reshape(1, 1)
    scipy.io.savemat(whole, {"tvmonitor": good}, do_compression=True)
    assert np.allclose(read_pascal_cad_mat(whole)[0].vertices.numpy(), v)
    data = whole.read_bytes()
    (tmp_path / "bicycle.mat").write_bytes(data[: len(data) // 2])
    with pytest.raises(MeshFormatError, match=r"bicycle\.mat: cannot read the MATLAB"):
        read_pascal_cad_mat(tmp_path / "bicycle.mat")
    with pytest.raises(MeshFormatError, match=r"tvmonitor\.mat: cannot read the MATLAB"):
        read_pascal_cad_mat(corrupt_middle(whole))


def test_a_mesh_without_vertices_or_faces_is_refused_naming_the_file(tmp_path):
    from nemopose.mesh import read_mesh

    cases = {
        "none.off": "OFF\n0 0 0\n",
        "points.off": "OFF\n1 0 0\n0 0 0\n",
        "points.obj": "v 0 0 0\nv 1 0 0\n",
        "empty.obj": "# nothing\n",
    }
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(MeshFormatError, match=rf"{name}.*expected a mesh with vertices and faces"):
            read_mesh(tmp_path / name)
