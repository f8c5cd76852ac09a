"""A category's 3D keypoints (``<root>/<category>/keypoints.json``) and a record's 2D ones.

The 3D keypoints are semantic points of each CAD subtype (a car's wheel centres, light
corners, ...) in the frame of the category's ``meshes/cad`` models (CAD units)::

    {"names": ["left_front_wheel", "left_back_wheel", ...],
     "subtypes": {"1": {"left_front_wheel": [x, y, z], ...}, "2": {...}, ...}}

``names`` fixes the keypoints' order (the rows of :meth:`CategoryKeypoints.array` and
of the loader's ``keypoints_*`` tensors); ``subtypes`` maps each 1-based ``cad_index``
to the keypoints its model has (a name is absent where the model lacks it). A record's
2D keypoints (:class:`~nemopose.data.format.Keypoint`: name, crop pixels, visible) are
the same points seen in its image. Both are optional: prepared folders without them
load as before (:func:`read_category_keypoints` returns None).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .format import PreparedFormatError, absent, atomic_write_text, is_finite_number

__all__ = [
    "KEYPOINTS_FILE",
    "CategoryKeypoints",
    "keypoints_path",
    "read_category_keypoints",
    "write_category_keypoints",
    "record_keypoint_arrays",
]

KEYPOINTS_FILE = "keypoints.json"


@dataclass(frozen=True)
class CategoryKeypoints:
    """The 3D keypoints of a category's CAD subtypes.

    Attributes:
        names: keypoint names in their fixed order (K of them).
        points: ``cad_index`` (1-based) -> name -> ``(x, y, z)`` CAD units; a subtype
            without a name lacks that keypoint.
    """

    names: tuple[str, ...]
    points: dict[int, dict[str, tuple[float, float, float]]] = field(default_factory=dict)

    def __post_init__(self):
        if len(set(self.names)) != len(self.names) or not all(isinstance(n, str) and n for n in self.names):
            raise ValueError(f"keypoint names must be distinct non-empty strings; got {list(self.names)}")
        for cad, named in self.points.items():
            unknown = sorted(set(named) - set(self.names))
            if unknown:
                raise ValueError(f"subtype {cad}: keypoints {unknown} are not among the names {list(self.names)}")

    def array(self, cad_index: int) -> np.ndarray:
        """(K, 3) float64 keypoints of subtype ``cad_index`` in :attr:`names` order; NaN
        rows where the subtype lacks one (or the subtype is not listed)."""
        out = np.full((len(self.names), 3), np.nan)
        for k, name in enumerate(self.names):
            if name in self.points.get(int(cad_index), {}):
                out[k] = self.points[int(cad_index)][name]
        return out

    def to_json(self) -> dict:
        return {
            "names": list(self.names),
            "subtypes": {
                str(cad): {n: [float(v) for v in named[n]] for n in self.names if n in named}
                for cad, named in sorted(self.points.items())
            },
        }

    @classmethod
    def from_json(cls, obj, path="<keypoints>", num_subtypes: int | None = None) -> "CategoryKeypoints":
        """Validate decoded ``keypoints.json``; errors name ``path`` and the field."""

        def fail(name, message):
            raise PreparedFormatError(path, message, name)

        if not isinstance(obj, dict):
            fail(None, f"expected a JSON object with 'names' and 'subtypes'; got {type(obj).__name__}")
        names = obj.get("names")
        if not isinstance(names, list) or not all(isinstance(n, str) and n for n in names):
            fail("names", f"expected a list of non-empty strings; got {names!r}")
        if len(set(names)) != len(names):
            fail("names", f"a name is listed twice: {names}")
        subtypes = obj.get("subtypes")
        if not isinstance(subtypes, dict):
            fail("subtypes", f"expected an object cad_index -> {{name: [x, y, z]}}; got {subtypes!r}")
        points: dict[int, dict] = {}
        for key, named in subtypes.items():
            where = f"subtypes.{key}"
            # digits only, no leading zero ("01" would overwrite "1"; "²" passes isdigit but not int)
            if not re.fullmatch(r"[1-9][0-9]*", key) or (num_subtypes is not None and int(key) > num_subtypes):
                upto = f" up to num_subtypes {num_subtypes}" if num_subtypes is not None else ""
                fail(where, f"expected a 1-based cad_index{upto}; got {key!r}")
            if not isinstance(named, dict):
                fail(where, f"expected an object name -> [x, y, z]; got {type(named).__name__}")
            points[int(key)] = {}
            for name, xyz in named.items():
                if name not in names:
                    fail(f"{where}.{name}", f"not one of the names {names}")
                ok = isinstance(xyz, list) and len(xyz) == 3
                ok = ok and all(is_finite_number(v) for v in xyz)
                if not ok:
                    fail(f"{where}.{name}", f"expected [x, y, z] finite numbers (CAD units); got {xyz!r}")
                points[int(key)][name] = tuple(float(v) for v in xyz)
        return cls(names=tuple(names), points=points)


def keypoints_path(root, category: str) -> Path:
    return Path(root) / category / KEYPOINTS_FILE


def write_category_keypoints(root, category: str, keypoints: CategoryKeypoints) -> Path:
    """Write ``<root>/<category>/keypoints.json`` atomically; returns its path."""
    path = keypoints_path(root, category)
    atomic_write_text(path, json.dumps(keypoints.to_json(), indent=1, sort_keys=True) + "\n")
    return path


def read_category_keypoints(root, category: str, num_subtypes: int | None = None) -> CategoryKeypoints | None:
    """The category's 3D keypoints, or None when it has no ``keypoints.json`` (older
    prepared folders). A malformed file raises :class:`PreparedFormatError` naming it and
    the field; ``num_subtypes`` (the manifest's) bounds the ``cad_index`` keys."""
    path = keypoints_path(root, category)
    if not path.exists():
        return None
    if not path.is_file():
        raise PreparedFormatError(path, f"keypoints file {absent(path)}")
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise PreparedFormatError(path, f"not valid JSON ({err})") from err
    return CategoryKeypoints.from_json(obj, path, num_subtypes)


def record_keypoint_arrays(record, names) -> tuple[np.ndarray, np.ndarray]:
    """A record's 2D keypoints in the order of ``names``: ``(xy (K, 2) float64, visible
    (K,) bool)``; NaN and False for keypoints the record does not list (or without any)."""
    index = {n: k for k, n in enumerate(names)}
    xy = np.full((len(names), 2), np.nan)
    visible = np.zeros(len(names), dtype=bool)
    for kp in record.keypoints or ():
        k = index.get(kp.name)
        if k is not None:
            xy[k] = (kp.x, kp.y)
            visible[k] = kp.visible
    return xy, visible
