"""Mesh files: ``.off`` and ``.obj`` (read and write) and PASCAL3D+ ``CAD/<cls>.mat`` (read, models and 3D keypoints).

Readers are tolerant of the small variations found in the wild (comments, blank lines,
several spaces, polygons with more than three corners, trailing per-face colours) and
strict about everything else: a malformed file raises :class:`MeshFormatError` naming the
file, the line (or the MATLAB field) and what was expected.

Polygons with ``n > 3`` corners ``(c0, c1, ..., c{n-1})`` are split into the fan
``(c0, c1, c2), (c0, c2, c3), ...``, which keeps their winding.

Writes are atomic: the text goes to a temporary file in the target folder, which is then
renamed over the target, so a crash never leaves a half-written mesh behind.
"""

from __future__ import annotations

import math
import re
import zlib
from pathlib import Path

import numpy as np
import torch

from ..atomic import atomic_file
from .types import Mesh

__all__ = [
    "MeshFormatError",
    "read_off",
    "write_off",
    "read_obj",
    "write_obj",
    "read_mesh",
    "read_pascal_cad_mat",
    "read_pascal_cad_keypoints",
    "load_mat",
    "UnreadableMatError",
]


class MeshFormatError(ValueError):
    """A mesh file that cannot be parsed.

    Attributes:
        path: the file.
        line: 1-based line number of the offending line, or ``None`` when the problem is
            not tied to one line (a MATLAB field, a missing section at the end of a file).
    """

    def __init__(self, path, message: str, line: int | None = None):
        self.path = Path(path)
        self.line = line
        where = f"{self.path}" if line is None else f"{self.path}, line {line}"
        super().__init__(f"{where}: {message}")


class UnreadableMatError(ValueError):
    """A file that ``scipy.io.loadmat`` cannot read; the message says why, not where
    (callers add the file and raise their own error)."""


def load_mat(path) -> dict:
    """``scipy.io.loadmat(path)`` with default options.

    Raises:
        UnreadableMatError: for every way a file can be unreadable, so that callers can
            name the file instead of passing on a traceback from inside scipy.
    """
    import scipy.io
    from scipy.io.matlab import MatReadError

    try:
        return scipy.io.loadmat(path)
    except (MatReadError, ValueError, TypeError, NotImplementedError, OSError, EOFError, IndexError, zlib.error) as err:
        # truncated files (OSError, EOFError; IndexError below the 128-byte header),
        # corrupt compressed variables (zlib.error), non-MATLAB and v7.3 (HDF5) files
        raise UnreadableMatError(f"cannot read the MATLAB (v5) file ({type(err).__name__}: {err})") from None


# --------------------------------------------------------------------------- helpers


def _lines(path: Path):
    """Yield ``(line_number, tokens)`` for every line with content (``#`` comments removed)."""
    with open(path, encoding="utf-8-sig", errors="replace") as fh:  # -sig: a leading BOM is no header
        for number, raw in enumerate(fh, start=1):
            content = raw.split("#", 1)[0].split()
            if content:
                yield number, content


def _parse_float(path, line, token, what) -> float:
    try:
        value = float(token)
    except ValueError:
        raise MeshFormatError(path, f"expected a number for {what}; got {token!r}", line) from None
    if not math.isfinite(value):
        raise MeshFormatError(path, f"expected a finite number for {what}; got {token!r}", line)
    return value


def _parse_int(path, line, token, what) -> int:
    try:
        return int(token)
    except ValueError:
        raise MeshFormatError(path, f"expected an integer for {what}; got {token!r}", line) from None


def _fan(corners: list[int]) -> list[tuple[int, int, int]]:
    """Split the polygon ``corners`` into triangles around its first corner."""
    return [(corners[0], corners[k], corners[k + 1]) for k in range(1, len(corners) - 1)]


def _to_mesh(vertices: list, faces: list, dtype) -> Mesh:
    v = torch.tensor(np.asarray(vertices, dtype=np.float64).reshape(-1, 3), dtype=dtype or torch.get_default_dtype())
    f = torch.tensor(np.asarray(faces, dtype=np.int64).reshape(-1, 3))
    return Mesh(v, f)


def _format_floats(mesh: Mesh) -> tuple[np.ndarray, str]:
    """Vertices as float64 numpy and a printf format that round-trips their dtype exactly."""
    v = mesh.vertices.detach().cpu()
    # 9 significant digits round-trip float32 (and anything narrower), 17 float64.
    fmt = "%.17g" if v.dtype == torch.float64 else "%.9g"
    return v.to(torch.float64).numpy(), fmt


def _atomic_write_text(path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (see :mod:`nemopose.atomic`); make parents."""
    with atomic_file(path, "w", fsync=True) as fh:
        fh.write(text)
    return Path(path)


# --------------------------------------------------------------------------- OFF

_OFF_HEADER = re.compile(r"^[A-Z]*OFF(.*)$", re.IGNORECASE)


def read_off(path, *, dtype: torch.dtype | None = None) -> Mesh:
    """Read an ``.off`` file.

    Layout: ``OFF`` (the counts may follow on the same line, as in ``OFF 8 12 0``, or even
    glued to it, ``OFF8 12 0``), then ``nV nF [nE]``, ``nV`` lines ``x y z [...]`` and
    ``nF`` lines ``n i_1 ... i_n [colour ...]`` with 0-based indices. Extra values after
    the coordinates or after the ``n`` indices (colours) are ignored, and so is anything
    after the last face.

    Args:
        path: the file.
        dtype: vertex dtype (default: ``torch.get_default_dtype()``).
    Returns:
        Mesh with vertices (nV, 3) and triangle faces (F, 3), ``F >= nF`` after fan
        triangulation.
    Raises:
        MeshFormatError: naming the file and line.
    """
    path = Path(path)
    lines = _lines(path)
    first = next(lines, None)
    if first is None:
        raise MeshFormatError(path, "expected the header 'OFF'; the file is empty")
    number, tokens = first
    # Accept the OFF variants (COFF, NOFF, ...) whose vertex lines carry extra values we ignore.
    header = _OFF_HEADER.match(tokens[0])
    if header is None:
        raise MeshFormatError(path, f"expected the header 'OFF'; got {tokens[0]!r}", number)
    glued = header.group(1)
    counts = ([glued] if glued else []) + tokens[1:]
    if len(counts) < 2:
        nxt = next(lines, None)
        if nxt is None:
            raise MeshFormatError(path, "expected the counts 'nV nF nE' after the header; the file ended")
        number, extra = nxt
        counts = counts + extra
    if len(counts) < 2:
        raise MeshFormatError(path, f"expected the counts 'nV nF nE'; got {' '.join(counts)!r}", number)
    n_vertices = _parse_int(path, number, counts[0], "the vertex count")
    n_faces = _parse_int(path, number, counts[1], "the face count")
    if n_vertices < 0 or n_faces < 0:
        raise MeshFormatError(path, f"expected non-negative counts; got {n_vertices} {n_faces}", number)
    if n_vertices == 0 or n_faces == 0:  # nothing to render: a NeMo mesh needs both
        raise MeshFormatError(
            path, f"expected a mesh with vertices and faces; the counts are {n_vertices} {n_faces}", number
        )

    vertices: list[tuple[float, float, float]] = []
    for k in range(n_vertices):
        item = next(lines, None)
        if item is None:
            raise MeshFormatError(path, f"expected {n_vertices} vertices; the file ended after {k}")
        number, tokens = item
        if len(tokens) < 3:
            raise MeshFormatError(path, f"expected vertex {k} as 'x y z'; got {' '.join(tokens)!r}", number)
        vertices.append(tuple(_parse_float(path, number, t, f"vertex {k}") for t in tokens[:3]))

    faces: list[tuple[int, int, int]] = []
    for k in range(n_faces):
        item = next(lines, None)
        if item is None:
            raise MeshFormatError(path, f"expected {n_faces} faces; the file ended after {k}")
        number, tokens = item
        n = _parse_int(path, number, tokens[0], f"the corner count of face {k}")
        if n < 3:
            raise MeshFormatError(path, f"expected face {k} to have at least 3 corners; got {n}", number)
        if len(tokens) < n + 1:
            raise MeshFormatError(
                path, f"expected face {k} as '{n}' followed by {n} indices; got {' '.join(tokens)!r}", number
            )
        corners = [_parse_int(path, number, t, f"an index of face {k}") for t in tokens[1 : n + 1]]
        for c in corners:
            if not 0 <= c < n_vertices:
                raise MeshFormatError(
                    path, f"expected face indices in [0, {n_vertices}) (0-based); face {k} has {c}", number
                )
        faces.extend(_fan(corners))
    return _to_mesh(vertices, faces, dtype)


def write_off(mesh: Mesh, path, decimals: int | None = None) -> Path:
    """Write ``mesh`` as an ``.off`` file (0-based triangles), atomically. Returns the path.

    ``decimals``: fixed-point coordinates with this many decimals (the release's cuboid
    files have 16); None: the shortest text that reads back to the same floats."""
    v, fmt = _format_floats(mesh)
    if decimals is not None:
        fmt = f"%.{int(decimals)}f"
    f = mesh.faces.detach().cpu().numpy()
    parts = [f"OFF\n{v.shape[0]} {f.shape[0]} 0\n"]
    parts.extend(f"{fmt % x} {fmt % y} {fmt % z}\n" for x, y, z in v)
    parts.extend(f"3 {a} {b} {c}\n" for a, b, c in f)
    return _atomic_write_text(path, "".join(parts))


# --------------------------------------------------------------------------- OBJ


def read_obj(path, *, dtype: torch.dtype | None = None) -> Mesh:
    """Read the geometry of a Wavefront ``.obj`` file.

    Only ``v x y z [w | r g b]`` and ``f`` lines are used; everything else (``vt``, ``vn``,
    groups, materials, lines, ...) is ignored. Face corners may be written ``i``,
    ``i/t``, ``i//n`` or ``i/t/n``; indices are 1-based, negative ones count back from the
    last vertex defined so far (``-1`` is the latest). Polygons are fan-triangulated.

    Args:
        path: the file.
        dtype: vertex dtype (default: ``torch.get_default_dtype()``).
    Returns:
        Mesh with 0-based triangle faces.
    Raises:
        MeshFormatError: naming the file and line.
    """
    path = Path(path)
    vertices: list[tuple[float, float, float]] = []
    faces: list[tuple[int, int, int]] = []
    face_lines: list[int] = []  # the line of each triangle, to report late range errors
    for number, tokens in _lines(path):
        key = tokens[0]
        if key == "v":
            if len(tokens) < 4:
                raise MeshFormatError(path, f"expected a vertex as 'v x y z'; got {' '.join(tokens)!r}", number)
            vertices.append(tuple(_parse_float(path, number, t, "a vertex coordinate") for t in tokens[1:4]))
        elif key == "f":
            if len(tokens) < 4:
                raise MeshFormatError(
                    path, f"expected a face with at least 3 corners; got {' '.join(tokens)!r}", number
                )
            corners = []
            for t in tokens[1:]:
                raw = _parse_int(path, number, t.split("/", 1)[0], "a face vertex index")
                if raw == 0:
                    raise MeshFormatError(path, "expected 1-based face indices; got 0", number)
                index = raw - 1 if raw > 0 else len(vertices) + raw
                if index < 0:
                    raise MeshFormatError(
                        path, f"face index {raw} points before the first vertex ({len(vertices)} so far)", number
                    )
                corners.append(index)
            triangles = _fan(corners)
            faces.extend(triangles)
            face_lines.extend([number] * len(triangles))
    # Positive indices may in principle refer to vertices defined later; check at the end.
    for tri, number in zip(faces, face_lines):
        if max(tri) >= len(vertices):
            raise MeshFormatError(path, f"expected face indices in [1, {len(vertices)}]; got {max(tri) + 1}", number)
    if not vertices or not faces:
        raise MeshFormatError(
            path, f"expected a mesh with vertices and faces; found {len(vertices)} 'v' and {len(faces)} 'f' lines"
        )
    return _to_mesh(vertices, faces, dtype)


def write_obj(mesh: Mesh, path) -> Path:
    """Write ``mesh`` as an ``.obj`` file (``v`` and 1-based ``f`` lines), atomically."""
    v, fmt = _format_floats(mesh)
    f = mesh.faces.detach().cpu().numpy() + 1
    parts = [f"v {fmt % x} {fmt % y} {fmt % z}\n" for x, y, z in v]
    parts.extend(f"f {a} {b} {c}\n" for a, b, c in f)
    return _atomic_write_text(path, "".join(parts))


# --------------------------------------------------------------------------- dispatch

_READERS = {".off": read_off, ".obj": read_obj}


def read_mesh(path, *, dtype: torch.dtype | None = None) -> Mesh:
    """Read ``.off`` or ``.obj`` by the file's suffix (case-insensitive)."""
    path = Path(path)
    reader = _READERS.get(path.suffix.lower())
    if reader is None:
        raise MeshFormatError(path, f"expected a mesh file ending in {' or '.join(_READERS)}; got {path.suffix!r}")
    return reader(path, dtype=dtype)


# --------------------------------------------------------------------------- PASCAL3D+ .mat


def _cad_struct(path: Path):
    """``(variable name, struct array)`` of a ``CAD/<cls>.mat`` (see :func:`read_pascal_cad_mat`)."""
    try:
        contents = load_mat(path)
    except UnreadableMatError as err:
        raise MeshFormatError(path, str(err)) from None

    candidates = {
        name: value
        for name, value in contents.items()
        if not name.startswith("__")
        and isinstance(value, np.ndarray)
        and value.dtype.names is not None
        and {"vertices", "faces"} <= set(value.dtype.names)
    }
    if not candidates:
        found = sorted(n for n in contents if not n.startswith("__"))
        raise MeshFormatError(
            path, f"expected a struct variable with fields 'vertices' and 'faces'; found variables {found}"
        )
    if len(candidates) == 1:
        name, struct = next(iter(candidates.items()))
    elif path.stem in candidates:
        name, struct = path.stem, candidates[path.stem]
    else:
        raise MeshFormatError(
            path, f"expected one struct variable with 'vertices' and 'faces'; found {sorted(candidates)}"
        )
    return name, struct


def read_pascal_cad_mat(path, *, dtype: torch.dtype | None = None) -> list[Mesh]:
    """Read the CAD subtypes of a PASCAL3D+ ``CAD/<cls>.mat``.

    The file holds one MATLAB struct array (usually in the variable named like the class,
    e.g. ``car``), one element per subtype, with fields ``vertices`` (N, 3), ``faces``
    (M, 3) with **1-based** indices, and 3D keypoint fields (read by
    :func:`read_pascal_cad_keypoints`). The variable
    is found by content: the single non-``__`` struct variable with ``vertices`` and
    ``faces`` fields (when several exist, the one named like the file wins).

    Returns:
        One Mesh per subtype in MATLAB order, so ``meshes[cad_index - 1]`` is subtype
        ``cad_index``; faces converted to 0-based.
    Raises:
        MeshFormatError: naming the file and the variable / field that is wrong.
    """
    path = Path(path)
    name, struct = _cad_struct(path)
    meshes = []
    # MATLAB linear order is column-major; for the usual (1, K) array it is just left to right.
    for k, element in enumerate(struct.reshape(-1, order="F")):
        where = f"{name}({k + 1})"
        vertices = np.asarray(element["vertices"])
        faces = np.asarray(element["faces"])
        if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.issubdtype(vertices.dtype, np.number):
            raise MeshFormatError(path, f"expected {where}.vertices of shape (N, 3); got {vertices.shape}")
        if faces.size == 0:
            faces = faces.reshape(0, 3)
        if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.number):
            raise MeshFormatError(path, f"expected {where}.faces of shape (M, 3); got {faces.shape}")
        if not np.isfinite(vertices).all():
            raise MeshFormatError(path, f"expected finite {where}.vertices")
        faces_int = np.rint(faces).astype(np.int64)
        integral = np.array_equal(faces_int, faces)
        if faces.size and (not integral or faces_int.min() < 1 or faces_int.max() > len(vertices)):
            raise MeshFormatError(
                path,
                f"expected {where}.faces to be 1-based integer indices in [1, {len(vertices)}]; "
                f"got values in [{faces.min()}, {faces.max()}]",
            )
        meshes.append(_to_mesh(vertices.astype(np.float64), faces_int - 1, dtype))
    return meshes


def read_pascal_cad_keypoints(path) -> tuple[tuple[str, ...], list[dict[str, tuple[float, float, float]]]]:
    """The 3D keypoints of the CAD subtypes of a PASCAL3D+ ``CAD/<cls>.mat``.

    Each element of the struct array names its keypoints in ``pnames`` (a cell array of
    strings) and holds each as a field of that name: ``[x, y, z]`` in the model's frame,
    or an empty array where the model lacks it. Without ``pnames`` every field but
    ``vertices`` and ``faces`` is taken for a keypoint.

    Returns:
        ``(names, per subtype name -> (x, y, z))``, subtype 1 first (``[]`` per subtype
        when the file names no keypoints).
    Raises:
        MeshFormatError: naming the file and the element / field that is wrong.
    """
    path = Path(path)
    name, struct = _cad_struct(path)
    fields = [f for f in struct.dtype.names if f not in ("vertices", "faces", "pnames")]
    names: list[str] = []
    elements = list(struct.reshape(-1, order="F"))
    for element in elements:  # the union of the elements' pnames, in order
        for n in _cell_strings(element["pnames"]) if "pnames" in struct.dtype.names else fields:
            if n not in names:
                names.append(n)
    per_subtype = []
    for k, element in enumerate(elements):
        points = {}
        for n in names:
            where = f"{name}({k + 1}).{n}"
            if n not in struct.dtype.names:
                raise MeshFormatError(path, f"{name}({k + 1}).pnames names {n!r}, which is not a field of the struct")
            value = np.asarray(element[n])
            while value.dtype == object and value.size == 1:
                value = np.asarray(value.reshape(-1)[0])
            if value.size == 0:
                continue  # the model lacks this keypoint
            if value.size != 3 or not np.issubdtype(value.dtype, np.number) or not np.isfinite(value).all():
                raise MeshFormatError(
                    path, f"expected {where} to be [x, y, z] (or empty); got {value.shape} {value.dtype}"
                )
            points[n] = tuple(float(v) for v in value.reshape(3))
        per_subtype.append(points)
    return tuple(names), per_subtype


def _cell_strings(value) -> list[str]:
    """The strings of a MATLAB cell array of strings as loadmat gives it."""
    out = []
    for item in np.asarray(value, dtype=object).reshape(-1):
        item = np.asarray(item)
        while item.dtype == object and item.size == 1:
            item = np.asarray(item.reshape(-1)[0])
        if item.size and item.dtype.kind == "U":
            out.append(str(item.reshape(-1)[0]).strip())
    return [s for s in out if s]
