"""Reading PASCAL3D+ / ObjectNet3D annotation files (``Annotations/.../<id>.mat``).

``scipy.io.loadmat(path)`` (default options) gives ``mat['record']``, a (1, 1) struct;
``rec = mat['record'][0, 0]``; ``rec['objects']`` has shape (1, n) and each field of
object ``i`` is a small 2-D array::

    rec['filename'][0]                      image file name
    rec['imgsize'][0]                       [W, H, depth]
    objs['class'][0, i][0]                  class name
    objs['bbox'][0, i][0]                   [x1, y1, x2, y2] (pixels of the original image)
    objs['cad_index'][0, i][0, 0]           1-based CAD subtype
    objs['viewpoint'][0, i][0, 0][name][0, 0]  azimuth, elevation, theta (degrees), distance, ...
    objs['anchors'][0, i][0, 0][kp][0, 0]   keypoint ``kp``: ``location`` (x, y) or empty,
                                            ``status`` (1 = visible)

Any leaf may be an empty array, a field may be missing altogether, and a struct may be
empty. This module reads all of that into plain Python values, with ``None`` for
"not annotated"; the dataset modules decide what is a skip and what has a fallback.
Values are returned as annotated (angles in degrees): the conversion to radians happens
where the prepared records are made.

A malformed file raises :class:`AnnotationError`, which names the file and the field
(MATLAB style, 1-based: ``objects(2).viewpoint.distance``). A malformed field of one
object does not spoil the others: it is kept in :attr:`ObjectAnnotation.error`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..format import FileFieldError

__all__ = [
    "AnnotationError",
    "VIEWPOINT_FIELDS",
    "ObjectAnnotation",
    "ImageAnnotation",
    "read_annotation",
    "parse_record",
]

#: The scalar viewpoint fields read from ``objects(i).viewpoint`` (missing ones give None).
VIEWPOINT_FIELDS = (
    "azimuth",
    "elevation",
    "theta",
    "distance",
    "focal",
    "px",
    "py",
    "viewport",
    "azimuth_coarse",
    "elevation_coarse",
)


class AnnotationError(FileFieldError):
    """An annotation file or one of its fields cannot be read.

    Attributes:
        path: the file.
        field: MATLAB-style field path (``objects(1).bbox``) or None for the whole file.
    """


@dataclass(frozen=True)
class ObjectAnnotation:
    """One entry of ``record.objects``, as annotated (angles in degrees).

    Attributes:
        index: 0-based position in ``record.objects``.
        class_name: ``objects(i).class`` or None.
        bbox: ``(x1, y1, x2, y2)`` in original-image pixels, or None.
        cad_index: 1-based CAD subtype, or None when empty / missing.
        truncated, occluded, difficult: the 0/1 flags as bools, None when not annotated.
        viewpoint: every name of :data:`VIEWPOINT_FIELDS` -> float or None; empty when
            the object has no viewpoint struct at all (see ``has_viewpoint``).
        has_viewpoint: False when ``objects(i).viewpoint`` is missing or empty.
        anchors: the 2D keypoints, ``(name, (x, y) or None, status or None)`` in the
            struct's field order (original-image pixels, as annotated); None when the
            object has no ``anchors`` struct.
        error: the first malformed field of this object (the other values are then
            unreliable), or None.
    """

    index: int
    class_name: str | None = None
    bbox: tuple[float, float, float, float] | None = None
    cad_index: int | None = None
    truncated: bool | None = None
    occluded: bool | None = None
    difficult: bool | None = None
    viewpoint: dict = field(default_factory=dict)
    has_viewpoint: bool = False
    anchors: tuple | None = None
    error: AnnotationError | None = None

    def field_name(self, name: str) -> str:
        """MATLAB-style path of one of this object's fields, e.g. ``objects(1).bbox``."""
        return f"objects({self.index + 1}).{name}"


@dataclass(frozen=True)
class ImageAnnotation:
    """One annotation file.

    Attributes:
        path: the ``.mat`` file.
        filename: ``record.filename`` or None.
        image_size: ``(H, W)`` from ``record.imgsize`` (stored ``[W, H, depth]``), or None.
        objects: the objects in file order.
    """

    path: str
    filename: str | None
    image_size: tuple[int, int] | None
    objects: tuple[ObjectAnnotation, ...]


# -- leaf readers ---------------------------------------------------------------------------


def _unwrap(value):
    """Peel (1, 1) object arrays (what loadmat makes of cells) down to the content."""
    while isinstance(value, np.ndarray) and value.dtype == object and value.dtype.names is None and value.size == 1:
        value = value.reshape(-1)[0]
    return value


def _scalar(value, path, name) -> float | None:
    """A numeric leaf (``x[0, 0]``) -> float; empty or NaN -> None."""
    value = _unwrap(value)
    if value is None:
        return None
    if isinstance(value, (int, float, np.integer, np.floating, bool, np.bool_)):
        array = np.asarray(value, dtype=np.float64).reshape(1)
    elif isinstance(value, np.ndarray):
        if value.size == 0:
            return None
        if value.dtype.names is not None or value.dtype.kind not in "biuf":
            raise AnnotationError(path, f"expected a number; got an array of dtype {value.dtype}", name)
        if value.size != 1:
            raise AnnotationError(path, f"expected a single number; got an array of shape {value.shape}", name)
        array = value.astype(np.float64).reshape(1)
    else:
        raise AnnotationError(path, f"expected a number; got {type(value).__name__}", name)
    number = float(array[0])
    if math.isnan(number):
        return None
    if not math.isfinite(number):
        raise AnnotationError(path, f"expected a finite number; got {number}", name)
    return number


def _string(value, path, name) -> str | None:
    """A string leaf (``x[0]``) -> str; empty -> None."""
    value = _unwrap(value)
    if value is None:
        return None
    if isinstance(value, str):
        return value.strip() or None
    if isinstance(value, np.ndarray):
        if value.size == 0:
            return None
        if value.dtype.kind == "U":
            return str(value.reshape(-1)[0]).strip() or None
        if value.dtype == object:
            return _string(value.reshape(-1)[0], path, name)
    raise AnnotationError(
        path, f"expected a string; got {type(value).__name__} {getattr(value, 'dtype', '')}".strip(), name
    )


def _vector(value, path, name, length: int) -> tuple | None:
    """A numeric row (``x[0]``) of ``length`` values -> tuple; empty -> None."""
    value = _unwrap(value)
    if value is None:
        return None
    array = np.asarray(value)
    if array.size == 0:
        return None
    if array.dtype.names is not None or array.dtype.kind not in "biuf":
        raise AnnotationError(path, f"expected {length} numbers; got an array of dtype {array.dtype}", name)
    if array.size != length:
        raise AnnotationError(path, f"expected {length} numbers; got an array of shape {array.shape}", name)
    out = tuple(float(v) for v in array.astype(np.float64).reshape(-1))
    if not all(math.isfinite(v) for v in out):
        raise AnnotationError(path, f"expected finite numbers; got {list(out)}", name)
    return out


def _struct(value):
    """A (1, 1) struct leaf -> its single element (np.void), or None when empty."""
    value = _unwrap(value)
    if isinstance(value, np.void) and value.dtype.names is not None:
        return value
    if isinstance(value, np.ndarray) and value.dtype.names is not None and value.size >= 1:
        return value.reshape(-1)[0]
    return None


def _get(struct, name):
    """Field ``name`` of a struct element, or None when the struct has no such field."""
    if struct is None or struct.dtype.names is None or name not in struct.dtype.names:
        return None
    return struct[name]


# -- objects and records --------------------------------------------------------------------


def _read_object(element, index: int, path) -> ObjectAnnotation:
    values: dict = {"index": index}

    def fname(name):
        return f"objects({index + 1}).{name}"

    try:
        values["class_name"] = _string(_get(element, "class"), path, fname("class"))
        values["bbox"] = _vector(_get(element, "bbox"), path, fname("bbox"), 4)
        cad = _scalar(_get(element, "cad_index"), path, fname("cad_index"))
        if cad is not None:
            if cad != int(cad):
                raise AnnotationError(path, f"expected an integer; got {cad}", fname("cad_index"))
            cad = int(cad)
        values["cad_index"] = cad
        for flag in ("truncated", "occluded", "difficult"):
            number = _scalar(_get(element, flag), path, fname(flag))
            values[flag] = None if number is None else bool(number)
        values["anchors"] = _anchors(_struct(_get(element, "anchors")), path, fname("anchors"))
        vp = _struct(_get(element, "viewpoint"))
        if vp is not None:
            values["has_viewpoint"] = True
            values["viewpoint"] = {
                name: _scalar(_get(vp, name), path, fname(f"viewpoint.{name}")) for name in VIEWPOINT_FIELDS
            }
    except AnnotationError as err:
        # Keep the class name when it was readable, so the object can still be attributed.
        return ObjectAnnotation(index=index, class_name=values.get("class_name"), error=err)
    return ObjectAnnotation(**values)


def _anchors(struct, path, where: str) -> tuple | None:
    """An object's ``anchors`` struct -> ``((name, (x, y) or None, status or None), ...)``;
    None without one. Each field is a keypoint holding ``location`` and ``status``."""
    if struct is None:
        return None
    out = []
    for name in struct.dtype.names:
        anchor = _struct(struct[name])
        if anchor is None:  # an empty field: not annotated
            out.append((name, None, None))
            continue
        location = _vector(_get(anchor, "location"), path, f"{where}.{name}.location", 2)
        status = _scalar(_get(anchor, "status"), path, f"{where}.{name}.status")
        out.append((name, location, None if status is None else int(status)))
    return tuple(out)


def parse_record(contents: dict, path) -> ImageAnnotation:
    """The :class:`ImageAnnotation` of a ``loadmat`` result (``{'record': ...}``)."""
    record = contents.get("record")
    if not isinstance(record, np.ndarray) or record.dtype.names is None or record.size == 0:
        found = sorted(k for k in contents if not k.startswith("__"))
        raise AnnotationError(path, f"expected a struct variable 'record'; found variables {found}", "record")
    rec = record.reshape(-1)[0]
    filename = _string(_get(rec, "filename"), path, "record.filename")
    size = _unwrap(_get(rec, "imgsize"))
    image_size = None
    if size is not None and np.asarray(size).size >= 2:
        wh = np.asarray(size).reshape(-1)
        if np.asarray(size).dtype.kind not in "biuf":
            raise AnnotationError(
                path, f"expected [W, H, depth] numbers; got dtype {np.asarray(size).dtype}", "record.imgsize"
            )
        image_size = (int(wh[1]), int(wh[0]))
    elif (size_struct := _struct(_get(rec, "size"))) is not None:
        # the VOC-style record.size.{width, height}, for files without imgsize
        width = _scalar(_get(size_struct, "width"), path, "record.size.width")
        height = _scalar(_get(size_struct, "height"), path, "record.size.height")
        if width and height:
            image_size = (int(height), int(width))
    objs = _get(rec, "objects")
    objects: list[ObjectAnnotation] = []
    if objs is not None:
        objs = _unwrap(objs)
        if isinstance(objs, np.ndarray) and objs.dtype.names is not None:
            # MATLAB linear order (column-major); the usual (1, n) array is left to right.
            for i, element in enumerate(objs.reshape(-1, order="F")):
                objects.append(_read_object(element, i, path))
        elif not (isinstance(objs, np.ndarray) and objs.size == 0):
            raise AnnotationError(path, f"expected a struct array; got {type(objs).__name__}", "record.objects")
    return ImageAnnotation(path=str(path), filename=filename, image_size=image_size, objects=tuple(objects))


def read_annotation(path) -> ImageAnnotation:
    """Read one annotation ``.mat`` file.

    Raises:
        AnnotationError: the file is missing, not a MATLAB v5 file, or has no ``record``.
    """
    from ...mesh.io import UnreadableMatError, load_mat

    path = Path(path)
    if not path.is_file():
        raise AnnotationError(path, "annotation file does not exist")
    try:
        contents = load_mat(path)
    except UnreadableMatError as err:
        raise AnnotationError(path, str(err)) from None
    return parse_record(contents, path)
