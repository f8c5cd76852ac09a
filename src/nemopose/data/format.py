"""The prepared-dataset format: manifest, annotation records, file layout and I/O.

Every other part of nemopose reads data only through this format (see
``docs/data-format.md``), so real datasets and the synthetic benchmark are
interchangeable. Layout of one prepared dataset::

    <root>/manifest.json
    <root>/<category>/meshes/<mesh_type>/01.off, 02.off, ...
    <root>/<category>/<split>/records.jsonl
    <root>/<category>/<split>/images/<id>.jpg|png
    <root>/<category>/<split>/masks/<id>_object.png, <id>_occluder.png

Paths inside records are relative to ``<root>/<category>`` (so a split may reuse the
images of another split) and stay inside it: an absolute path or a ``..`` is refused
(:func:`path_problem`), and so is a category or split name that is not a plain folder
name (:func:`~nemopose.settings.name_problem`). All angles are radians.
"""

from __future__ import annotations

import json
import math
import pickle
import re
import zipfile
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path, PureWindowsPath
from typing import Any, Iterable

import numpy as np
from PIL import Image

from ..atomic import atomic_file
from ..settings import name_problem

__all__ = [
    "FileFieldError",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "SUPPORTED_VERSIONS",
    "MESH_TYPES",
    "STANDARD_SPLITS",
    "OCCLUSION_SPLITS",
    "SEEN_AZIMUTH_BINS_DEG",
    "UNSEEN_AZIMUTH_BINS_DEG",
    "PreparedFormatError",
    "Keypoint",
    "Record",
    "CategoryInfo",
    "Manifest",
    "read_manifest",
    "write_manifest",
    "read_records",
    "write_records",
    "records_path",
    "path_problem",
    "mesh_dir",
    "mesh_paths",
    "write_category_meshes",
    "read_category_meshes",
    "azimuth_is_seen",
    "split_seen_unseen",
    "atomic_write_bytes",
    "atomic_write_text",
    "save_image",
    "save_mask",
    "load_image",
    "load_mask",
    "NPZ_READ_ERRORS",
]

FORMAT_NAME = "nemopose-prepared"
FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)
#: ``cad``: the subtype CAD models; ``multi_cuboid``: one fitted box per subtype;
#: ``single_cuboid``: one box over all subtypes (a single file, ``01.off``).
MESH_TYPES = ("cad", "multi_cuboid", "single_cuboid")
#: Splits every prepared category should have (the viewpoint ones may be empty).
STANDARD_SPLITS = ("train", "test", "test_L1", "test_L2", "test_L3", "train_seen", "test_seen", "test_unseen")
#: Occluded copies of ``test``: split name -> occlusion level.
OCCLUSION_SPLITS = {"test": 0, "test_L1": 1, "test_L2": 2, "test_L3": 3}
#: Occlusion bands of the object area (fraction), per level (OccludedPASCAL3D+ FGL1..3).
OCCLUSION_BANDS = {0: (0.0, 0.0), 1: (0.2, 0.4), 2: (0.4, 0.6), 3: (0.6, 0.8)}
#: Azimuth bins (degrees, [lo, hi)) of the unseen-pose experiment: front and rear are seen.
SEEN_AZIMUTH_BINS_DEG = ((0.0, 45.0), (135.0, 225.0), (315.0, 360.0))
UNSEEN_AZIMUTH_BINS_DEG = ((45.0, 135.0), (225.0, 315.0))


#: What reading an ``.npz`` file (``np.load`` and its arrays) raises when the file is
#: truncated, corrupt (a bad zip directory or compressed stream) or not an npz at all.
NPZ_READ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, pickle.UnpicklingError)


class FileFieldError(ValueError):
    """A file (and, where known, a field or line of it) that cannot be used.

    The message reads ``<path>[, line N][, field 'F']: <message>``. Base of the data
    errors (prepared datasets, annotations, occlusion files, preparation).

    Attributes:
        path: the file; field: the field path or None; line: 1-based line or None;
        reason_message: the message without the location. When the error was rebuilt
        from its text alone (see below), path, field and line are None and
        reason_message is the whole message.

    ``FileFieldError(text)`` with a single argument rebuilds an error from its text, as
    torch's DataLoader does for an error raised in a worker process (``type(err)(text)``
    with the worker's whole traceback as the text) and as unpickling does. Only the
    traceback's last line is kept, so the user reads the same one-line message as
    without workers.
    """

    def __init__(self, path, message: str | None = None, field_name: str | None = None, line: int | None = None):
        if message is None:
            text = _last_line_of(str(path), type(self).__name__)
            super().__init__(text)
            self.path, self.field, self.line, self.reason_message = None, None, None, text
            return
        where = str(path)
        if line is not None:
            where += f", line {line}"
        if field_name is not None:
            where += f", field '{field_name}'"
        super().__init__(f"{where}: {message}")
        self.path = str(path)
        self.field = field_name
        self.line = line
        self.reason_message = message


def _last_line_of(text: str, class_name: str) -> str:
    """The message of a formatted traceback (its last line, less ``module.Class: ``);
    plain messages are returned unchanged."""
    if "Traceback (most recent call last)" not in text:
        return text
    last = text.rstrip().splitlines()[-1]
    head, sep, rest = last.partition(": ")
    return rest if sep and head.rsplit(".", 1)[-1] == class_name else last


class PreparedFormatError(FileFieldError):
    """A prepared dataset is malformed; the message names the file and the field."""


# -- atomic file writes ----------------------------------------------------------------


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :mod:`nemopose.atomic`); make parents."""
    with atomic_file(path, "wb") as f:
        f.write(data)


def atomic_write_text(path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def open_for_append(path):
    """Open a JSON-lines log for appending (text, UTF-8), after cutting off a torn last
    line: the bytes after its last newline, left by a process killed mid-write. Without
    the cut, the first line appended would be glued to the torn one and corrupt the file
    for every later reader."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_file():
        with open(path, "rb+") as f:
            data = f.read()
            if data and not data.endswith(b"\n"):
                f.truncate(data.rfind(b"\n") + 1)  # rfind is -1 when the only line is torn
    return open(path, "a", encoding="utf-8")


def _encode_image(array: np.ndarray, suffix: str, quality: int = 95) -> bytes:
    import io

    buf = io.BytesIO()
    pil = Image.fromarray(array)
    if suffix in (".jpg", ".jpeg"):
        pil.save(buf, format="JPEG", quality=quality)
    elif suffix == ".png":
        pil.save(buf, format="PNG", compress_level=1)
    else:
        raise ValueError(f"unsupported image suffix {suffix!r} (use .jpg or .png)")
    return buf.getvalue()


def absent(path: Path) -> str:
    """Why a file that should be there is not: "does not exist" or "is a folder, not a file"."""
    return "is a folder, not a file" if Path(path).is_dir() else "does not exist"


def save_image(path, image: np.ndarray, quality: int = 95) -> None:
    """Atomically save a uint8 RGB image ``(H, W, 3)`` as JPEG (``quality``) or PNG by suffix."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected a uint8 (H, W, 3) image; got {image.dtype} {image.shape}")
    atomic_write_bytes(path, _encode_image(image, Path(path).suffix.lower(), quality))


def save_mask(path, mask: np.ndarray) -> None:
    """Atomically save a boolean mask ``(H, W)`` as a 1-bit PNG."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"expected a mask of shape (H, W); got {mask.shape}")
    import io

    buf = io.BytesIO()
    Image.fromarray(mask.astype(bool)).save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue())


def rgb_array(image) -> np.ndarray:
    """uint8 RGB ``(H, W, 3)`` of a PIL image of any mode.

    ``convert("RGB")`` clips 16- and 32-bit grey values at 255, so a 16-bit PNG would
    come out white: those (modes ``I;16*`` and ``I``) are scaled from 0-65535 instead.
    Float images (mode ``F``) have no agreed range and raise ValueError."""
    mode = image.mode
    if mode.startswith("I;16") or mode == "I":
        grey = np.asarray(image).astype(np.float64) / 257.0
        return np.repeat(np.clip(np.round(grey), 0, 255).astype(np.uint8)[:, :, None], 3, axis=2)
    if mode == "F":
        raise ValueError("32-bit float images are not supported (store 8- or 16-bit integers)")
    return np.array(image.convert("RGB"))


def load_image(path, expected_size=None, record_file=None, field_name="image") -> np.ndarray:
    """uint8 RGB ``(H, W, 3)``; errors name the record file and field that refer to it."""
    path = Path(path)
    where = record_file if record_file is not None else path
    if not path.is_file():
        raise PreparedFormatError(where, f"image file {path} {absent(path)}", field_name)
    try:
        with Image.open(path) as pil:
            array = rgb_array(pil)
    except (OSError, ValueError) as err:
        raise PreparedFormatError(where, f"cannot read image {path}: {err}", field_name) from err
    if expected_size is not None and tuple(array.shape[:2]) != tuple(expected_size):
        raise PreparedFormatError(
            where,
            f"image {path} is {array.shape[0]}x{array.shape[1]}, expected {expected_size[0]}x{expected_size[1]}",
            field_name,
        )
    return array


def load_mask(path, expected_size=None, record_file=None, field_name="object_mask") -> np.ndarray:
    """bool ``(H, W)`` from a PNG (non-zero = True) or an ``.npz`` with key ``mask``."""
    path = Path(path)
    where = record_file if record_file is not None else path
    if not path.is_file():
        raise PreparedFormatError(where, f"mask file {path} {absent(path)}", field_name)
    try:
        if path.suffix.lower() == ".npz":
            with np.load(path) as data:
                if "mask" not in data:
                    raise PreparedFormatError(where, f"mask file {path} has no array 'mask'", field_name)
                mask = np.asarray(data["mask"]).astype(bool)
        else:
            with Image.open(path) as pil:
                if pil.mode not in ("1", "L", "I", "I;16", "F"):  # colour bands: a mask has black and white only
                    rgb = np.asarray(pil.convert("RGB"))
                    if (rgb[..., 0] != rgb[..., 1]).any() or (rgb[..., 1] != rgb[..., 2]).any():
                        raise PreparedFormatError(
                            where,
                            f"mask {path} is a colour image, not a mask (black = 0, "
                            "object = non-zero); does the field name the photo?",
                            field_name,
                        )
                mask = np.array(pil.convert("L")) > 0
    except NPZ_READ_ERRORS as err:  # PIL's errors are OSError or ValueError too
        if isinstance(err, PreparedFormatError):
            raise
        raise PreparedFormatError(where, f"cannot read mask {path}: {err}", field_name) from err
    if mask.ndim != 2 or (expected_size is not None and tuple(mask.shape) != tuple(expected_size)):
        raise PreparedFormatError(
            where, f"mask {path} has shape {mask.shape}, expected {tuple(expected_size)}", field_name
        )
    return mask


# -- records -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Keypoint:
    """One annotated 2D keypoint of a record's object.

    Attributes:
        name: the keypoint's name (one of the category's, ``<category>/keypoints.json``).
        x, y: crop pixels (x right, y down; may lie outside the crop).
        visible: seen in the image: not hidden by the object itself and inside the crop.
    """

    name: str
    x: float
    y: float
    visible: bool

    def to_json(self) -> dict:
        return {"name": self.name, "x": float(self.x), "y": float(self.y), "visible": bool(self.visible)}


def is_finite_number(value) -> bool:
    """A JSON number (not a boolean) that is finite as a float: a 400-digit integer is not
    (``math.isfinite`` would raise OverflowError on it)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def _parse_keypoints(value, fail) -> tuple[Keypoint, ...]:
    """A record's ``keypoints`` list -> Keypoints; ``fail(field, message)`` raises."""
    if not isinstance(value, list):
        fail("keypoints", f"expected a list of {{name, x, y, visible}} objects; got {type(value).__name__}")
    out, seen = [], set()
    for k, item in enumerate(value):
        where = f"keypoints[{k}]"
        if not isinstance(item, dict) or set(item) != {"name", "x", "y", "visible"}:
            keys = sorted(item) if isinstance(item, dict) else type(item).__name__
            fail(where, f"expected an object with keys name, x, y, visible; got {keys}")
        name = item["name"]
        if not isinstance(name, str) or not name:
            fail(f"{where}.name", f"expected a non-empty string; got {name!r}")
        if name in seen:
            fail(f"{where}.name", f"keypoint {name!r} is listed twice")
        seen.add(name)
        for axis in ("x", "y"):
            v = item[axis]
            if not is_finite_number(v):
                fail(f"{where}.{axis}", f"expected a finite number (crop pixels); got {v!r}")
        if not isinstance(item["visible"], bool):
            fail(f"{where}.visible", f"expected true or false; got {item['visible']!r}")
        out.append(Keypoint(name, float(item["x"]), float(item["y"]), item["visible"]))
    return tuple(out)


@dataclass(frozen=True)
class Record:
    """One annotated image of a split (one line of ``records.jsonl``).

    Angles in radians; pixel quantities in crop pixels (x right, y down, see
    ``docs/conventions.md``). The camera ``(azimuth, elevation, theta, distance,
    principal, focal, viewport)`` projects the CAD model onto this crop exactly.

    Attributes:
        id: unique within the split; occluded copies share the id of their ``test`` image.
        image: image path relative to ``<root>/<category>``.
        azimuth, elevation, theta: radians.
        distance: camera distance (CAD units), > 0.
        principal: ``(px, py)`` crop pixels.
        focal: focal of the crop's camera (annotated focal times the resize rate).
        viewport: ``M`` (3000 for PASCAL3D+); pixels per unit of focal.
        cad_index: 1-based CAD subtype.
        box: ``[x1, y1, x2, y2]`` object box in crop pixels (may reach outside the crop).
        object_mask, occluder_mask: mask paths relative to ``<root>/<category>`` or None.
        occlusion: fraction of the object's visible area covered by occluders (0 for L0),
            or None when unknown.
        level: occlusion level 0-3.
        keypoints: the object's 2D keypoints (:class:`Keypoint`, crop pixels), or None when
            the record has none (older prepared folders; the category's 3D keypoints are in
            ``<category>/keypoints.json``, see :mod:`nemopose.data.keypoints`).
        extra: other keys of the line, kept as they are (e.g. ``resize_rate``, ``source``).
    """

    id: str
    image: str
    azimuth: float
    elevation: float
    theta: float
    distance: float
    principal: tuple[float, float]
    focal: float
    viewport: float
    cad_index: int
    box: tuple[float, float, float, float]
    object_mask: str | None = None
    occluder_mask: str | None = None
    occlusion: float | None = 0.0
    level: int = 0
    keypoints: tuple[Keypoint, ...] | None = None
    extra: dict = field(default_factory=dict)

    _FLOATS = ("azimuth", "elevation", "theta", "distance", "focal", "viewport")

    def to_json(self) -> dict:
        out = {k: v for k, v in asdict(self).items() if k not in ("extra", "keypoints")}
        out["principal"] = [float(v) for v in self.principal]
        out["box"] = [float(v) for v in self.box]
        if self.keypoints is not None:  # absent, not null, without keypoints: older files stay as they were
            out["keypoints"] = [k.to_json() for k in self.keypoints]
        out.update(self.extra)
        return out

    @classmethod
    def from_json(cls, obj: Any, path="<records>", line: int | None = None) -> "Record":
        """Validate one decoded JSON line; errors name ``path``, ``line`` and the field."""

        def fail(name, message):
            raise PreparedFormatError(path, message, name, line)

        if not isinstance(obj, dict):
            fail(None, f"expected a JSON object; got {type(obj).__name__}")
        known = {f for f in cls.__dataclass_fields__ if f != "extra"}
        values: dict[str, Any] = {}

        def get(name, required=True):
            if name not in obj or obj[name] is None:
                if required:
                    fail(name, "missing")
                return None
            return obj[name]

        def number(name, value):
            if not is_finite_number(value):
                fail(name, f"expected a finite number; got {value!r}")
            return float(value)

        def vector(name, n):
            value = get(name)
            if not isinstance(value, (list, tuple)) or len(value) != n:
                fail(name, f"expected a list of {n} numbers; got {value!r}")
            return tuple(number(name, v) for v in value)

        def relative_path(name, value):
            if not isinstance(value, str) or not value:
                fail(name, f"expected a relative path string; got {value!r}")
            problem = path_problem(value)
            if problem:
                fail(name, problem)
            return value

        rid = get("id")
        if not isinstance(rid, str) or not rid:
            fail("id", f"expected a non-empty string; got {rid!r}")
        values["id"] = rid
        values["image"] = relative_path("image", get("image"))
        for name in cls._FLOATS:
            values[name] = number(name, get(name))
        _check_camera(values, fail)
        values["principal"] = vector("principal", 2)
        values["box"] = vector("box", 4)
        x1, y1, x2, y2 = values["box"]
        if not (x2 > x1 and y2 > y1):
            fail("box", f"expected x2 > x1 and y2 > y1; got {list(values['box'])}")
        cad = get("cad_index")
        if isinstance(cad, bool) or not isinstance(cad, int) or cad < 1:
            fail("cad_index", f"expected a 1-based integer; got {cad!r}")
        values["cad_index"] = cad
        for name in ("object_mask", "occluder_mask"):
            value = get(name, required=False)
            if value is not None and (not isinstance(value, str) or not value):
                fail(name, f"expected a relative path string or null; got {value!r}")
            values[name] = None if value is None else relative_path(name, value)
        occ = get("occlusion", required=False)
        if occ is not None:
            occ = number("occlusion", occ)
            if not 0.0 <= occ <= 1.0:
                fail("occlusion", f"expected a fraction in [0, 1]; got {occ}")
        values["occlusion"] = occ
        level = obj.get("level", 0)
        if isinstance(level, bool) or not isinstance(level, int) or not 0 <= level <= 3:
            fail("level", f"expected an integer 0-3; got {level!r}")
        values["level"] = level
        values["keypoints"] = None if (kp := get("keypoints", required=False)) is None else _parse_keypoints(kp, fail)
        values["extra"] = {k: v for k, v in obj.items() if k not in known}
        return cls(**values)


def _check_camera(values: dict, fail) -> None:
    """Refuse a record's angles written in degrees and non-positive distance, focal or viewport
    (``fail(field, message)`` raises)."""
    # The rotations (azimuth, theta) may lie a turn past their range: the format allows
    # 4 pi in size (docs/data-format.md).
    for name, turns in (("azimuth", 2), ("elevation", 1), ("theta", 2)):
        if abs(values[name]) > turns * 2 * math.pi + 1e-6:
            fail(
                name,
                f"expected radians (at most {2 * turns} pi in size); got {values[name]} (degrees? use math.radians)",
            )
    for name in ("distance", "focal", "viewport"):
        if values[name] <= 0:
            fail(name, f"must be positive; got {values[name]}")


def path_problem(path: str) -> str | None:
    """Why a path of a record (relative to ``<root>/<category>``) may not be read, or None:
    an absolute path, or one with a ``..`` part (either would read files outside the
    dataset, which the format does not allow). ``\\`` counts as a separator too."""
    parts = re.split(r"[\\/]", path)
    if path.startswith(("/", "\\")) or PureWindowsPath(path).drive:
        return f"expected a path relative to the category folder; got the absolute path {path!r}"
    if ".." in parts:
        return f"expected a path inside the category folder; got {path!r}, which leads out of it ('..')"
    return None


def records_path(root, category: str, split: str) -> Path:
    return Path(root) / category / split / "records.jsonl"


def read_records(path) -> list[Record]:
    """All records of a ``records.jsonl`` file (blank lines skipped); ids must be unique."""
    path = Path(path)
    if not path.is_file():
        raise PreparedFormatError(path, f"records file {absent(path)}")
    records = []
    seen: dict[str, int] = {}
    with open(path, "rb") as f:
        for number, raw in enumerate(f, start=1):
            try:
                text = raw.decode("utf-8-sig" if number == 1 else "utf-8")
            except UnicodeDecodeError as err:
                raise PreparedFormatError(
                    path, f"not UTF-8 text ({err.reason} at byte {err.start})", line=number
                ) from err
            if not text.strip():
                continue
            try:
                obj = json.loads(text)
            except json.JSONDecodeError as err:
                raise PreparedFormatError(path, f"not valid JSON ({err.msg})", line=number) from err
            record = Record.from_json(obj, path, number)
            if record.id in seen:
                raise PreparedFormatError(
                    path, f"duplicate id {record.id!r} (first on line {seen[record.id]})", "id", number
                )
            seen[record.id] = number
            records.append(record)
    return records


def write_records(path, records: Iterable[Record]) -> None:
    """Atomically write records as JSON lines."""
    lines = [json.dumps(r.to_json(), sort_keys=True) for r in records]
    atomic_write_text(path, "".join(line + "\n" for line in lines))


# -- the manifest ------------------------------------------------------------------------


@dataclass(frozen=True)
class CategoryInfo:
    """Per-category entry of the manifest.

    Attributes:
        crop_size: ``(H, W)`` of every image of the category.
        num_subtypes: number of CAD subtypes (``cad_index`` runs 1..num_subtypes).
        meshes: mesh type -> number of ``.off`` files under ``meshes/<mesh_type>/``.
        splits: split name -> number of records.
    """

    crop_size: tuple[int, int]
    num_subtypes: int
    meshes: dict[str, int]
    splits: dict[str, int]

    def to_json(self) -> dict:
        return {
            "crop_size": list(self.crop_size),
            "num_subtypes": self.num_subtypes,
            "meshes": dict(self.meshes),
            "splits": dict(self.splits),
        }


@dataclass(frozen=True)
class Manifest:
    """``manifest.json``: what a prepared dataset holds and how it was made.

    Attributes:
        categories: category name -> :class:`CategoryInfo`.
        created: free-form provenance (tool, arguments, source dataset, date, version).
        format, version: always ``FORMAT_NAME`` / a supported version when read back.
    """

    categories: dict[str, CategoryInfo]
    created: dict = field(default_factory=dict)
    format: str = FORMAT_NAME
    version: int = FORMAT_VERSION

    @property
    def mesh_types(self) -> list[str]:
        return sorted({m for info in self.categories.values() for m in info.meshes})

    @property
    def splits(self) -> list[str]:
        return sorted({s for info in self.categories.values() for s in info.splits})

    def to_json(self) -> dict:
        return {
            "format": self.format,
            "version": self.version,
            "categories": {name: info.to_json() for name, info in sorted(self.categories.items())},
            "mesh_types": self.mesh_types,
            "splits": self.splits,
            "created": self.created,
        }


def write_manifest(root, manifest: Manifest) -> None:
    atomic_write_text(Path(root) / "manifest.json", json.dumps(manifest.to_json(), indent=2, sort_keys=True) + "\n")


def read_manifest(root) -> Manifest:
    """Read and validate ``<root>/manifest.json``."""
    path = Path(root) / "manifest.json"
    if not path.is_file():
        raise PreparedFormatError(path, f"manifest.json {absent(path)} (is this a prepared dataset directory?)")
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise PreparedFormatError(path, f"not valid JSON ({err})") from err
    if not isinstance(obj, dict):
        raise PreparedFormatError(path, "expected a JSON object")
    if obj.get("format") != FORMAT_NAME:
        raise PreparedFormatError(path, f"expected {FORMAT_NAME!r}; got {obj.get('format')!r}", "format")
    version = obj.get("version")
    if isinstance(version, bool) or version not in SUPPORTED_VERSIONS:
        raise PreparedFormatError(
            path, f"unsupported format version {version!r} (this nemopose reads {list(SUPPORTED_VERSIONS)})", "version"
        )
    cats = obj.get("categories")
    if not isinstance(cats, dict) or not cats:
        raise PreparedFormatError(path, "expected a non-empty object of categories", "categories")
    categories = {}
    for name, entry in cats.items():
        prefix = f"categories.{name}"
        if name_problem(name):  # it is a folder name: "../x" would lead reads and writes out of the dataset
            raise PreparedFormatError(path, name_problem(name), "categories")
        if not isinstance(entry, dict):
            raise PreparedFormatError(path, "expected an object", prefix)
        size = entry.get("crop_size")
        if (
            not isinstance(size, list)
            or len(size) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)
        ):
            raise PreparedFormatError(path, f"expected [H, W] positive integers; got {size!r}", f"{prefix}.crop_size")
        nsub = entry.get("num_subtypes")
        if isinstance(nsub, bool) or not isinstance(nsub, int) or nsub < 1:
            raise PreparedFormatError(path, f"expected a positive integer; got {nsub!r}", f"{prefix}.num_subtypes")
        for key in ("meshes", "splits"):
            value = entry.get(key)
            if not isinstance(value, dict) or not all(
                isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value.values()
            ):
                raise PreparedFormatError(path, f"expected an object of counts; got {value!r}", f"{prefix}.{key}")
        bad_split = next((split for split in entry["splits"] if name_problem(split)), None)
        if bad_split is not None:
            raise PreparedFormatError(path, name_problem(bad_split), f"{prefix}.splits")
        unknown = set(entry["meshes"]) - set(MESH_TYPES)
        if unknown:
            raise PreparedFormatError(
                path, f"unknown mesh types {sorted(unknown)} (known: {list(MESH_TYPES)})", f"{prefix}.meshes"
            )
        for mesh_type, count in entry["meshes"].items():  # one mesh per subtype; a single cuboid for all
            wanted = 1 if mesh_type == "single_cuboid" else nsub
            if count != wanted:
                raise PreparedFormatError(
                    path,
                    f"{count} {mesh_type} meshes for {nsub} subtypes (expected {wanted})",
                    f"{prefix}.meshes.{mesh_type}",
                )
        categories[name] = CategoryInfo(
            crop_size=(size[0], size[1]), num_subtypes=nsub, meshes=dict(entry["meshes"]), splits=dict(entry["splits"])
        )
    created = obj.get("created", {})
    if not isinstance(created, dict):
        raise PreparedFormatError(path, "expected an object", "created")
    return Manifest(categories=categories, created=created, format=FORMAT_NAME, version=version)


# -- meshes ------------------------------------------------------------------------------


def mesh_dir(root, category: str, mesh_type: str) -> Path:
    if mesh_type not in MESH_TYPES:
        raise ValueError(f"unknown mesh type {mesh_type!r}; expected one of {list(MESH_TYPES)}")
    return Path(root) / category / "meshes" / mesh_type


def mesh_paths(root, category: str, mesh_type: str, count: int) -> list[Path]:
    """``meshes/<mesh_type>/01.off .. NN.off`` (two digits, 1-based, like PASCAL3D+)."""
    return [mesh_dir(root, category, mesh_type) / f"{i:02d}.off" for i in range(1, count + 1)]


def write_category_meshes(root, category: str, cad_meshes, target_vertices: int = 1000) -> dict[str, int]:
    """Write the CAD subtype meshes and the cuboids derived from them, atomically.

    Args:
        cad_meshes: list of :class:`~nemopose.mesh.Mesh`, subtype 1 first.
        target_vertices: about how many grid vertices each cuboid gets.
    Returns:
        mesh type -> number of files written (for :class:`CategoryInfo`).
    """
    from ..mesh import multi_cuboid, single_cuboid, write_off

    cad_meshes = list(cad_meshes)
    if not cad_meshes:
        raise ValueError(f"category {category!r} has no CAD meshes")
    meshes = {
        "cad": cad_meshes,
        "multi_cuboid": list(multi_cuboid(cad_meshes, target_vertices)),
        "single_cuboid": [single_cuboid(cad_meshes, target_vertices)],
    }
    counts = {}
    for mesh_type, items in meshes.items():
        for path, mesh in zip(mesh_paths(root, category, mesh_type, len(items)), items):
            write_off(mesh, path)  # atomic
        counts[mesh_type] = len(items)
    return counts


def read_category_meshes(root, category: str, mesh_type: str, count: int) -> list:
    """The ``count`` meshes of a mesh type; errors name the missing file."""
    from ..mesh import read_off

    meshes = []
    for path in mesh_paths(root, category, mesh_type, count):
        if not path.is_file():
            raise PreparedFormatError(path, f"mesh file of {category}/{mesh_type} {absent(path)}")
        try:
            meshes.append(read_off(path))
        except (OSError, ValueError) as err:
            raise PreparedFormatError(path, f"cannot read mesh: {err}") from err
    return meshes


# -- the unseen-pose split -----------------------------------------------------------------


def azimuth_is_seen(azimuth: float) -> bool:
    """True when ``azimuth`` (radians, any range) lies in a seen bin (front or rear)."""
    deg = math.degrees(float(azimuth)) % 360.0
    if deg >= 360.0:  # a tiny negative angle rounds up to 360, which no bin holds
        deg = 0.0
    return any(lo <= deg < hi for lo, hi in SEEN_AZIMUTH_BINS_DEG)


def split_seen_unseen(records: Iterable[Record]) -> tuple[list[Record], list[Record]]:
    """Partition records by azimuth bin: ``(seen, unseen)``, order kept."""
    seen, unseen = [], []
    for r in records:
        (seen if azimuth_is_seen(r.azimuth) else unseen).append(r)
    return seen, unseen
