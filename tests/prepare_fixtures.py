"""Writers of tiny PASCAL3D+ / OccludedPASCAL3D+ / ObjectNet3D trees in their real layouts.

Used by ``tests/test_prepare_*.py``. Annotation files are written with
``scipy.io.savemat`` from numpy structured arrays so that ``scipy.io.loadmat`` returns
the documented nesting (``objs['viewpoint'][0, i][0, 0]['azimuth'][0, 0]``); images are
the fixture's CAD mesh rasterised at the annotated pose in a flat colour.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import scipy.io
import torch
from PIL import Image

from nemopose.geometry import PascalCamera
from nemopose.mesh import Mesh, write_off
from nemopose.render import rasterize_mesh

EMPTY = object()  # marks a field written as an empty MATLAB array
OBJECT_RGB = (230, 40, 40)
OCCLUDER_RGB = (40, 60, 230)
BACKGROUND_RGB = (20, 20, 20)


def asymmetric_mesh(scale=(0.06, 0.03, 0.025), nose: float = 0.025, subdivisions: int = 3) -> Mesh:
    """A stretched icosphere with a nose towards +X and a hump on +Y/+Z: no mirror symmetry."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(sphere.vertices, dtype=np.float64)
    v = v * np.asarray(scale)
    v[:, 0] += nose * np.clip(v[:, 0] / scale[0], 0.0, 1.0) ** 2
    v[:, 2] += 0.4 * scale[2] * np.clip(v[:, 1] / scale[1], 0.0, 1.0) * (v[:, 2] > 0)
    return Mesh(torch.tensor(v, dtype=torch.float32), torch.tensor(np.asarray(sphere.faces), dtype=torch.int64))


def _matlab(value):
    if value is EMPTY or value is None:
        return np.zeros((0, 0))
    if isinstance(value, dict):
        return {k: _matlab(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return np.asarray([value], dtype=np.float64)
    return value


def struct_array(items: list[dict]) -> np.ndarray:
    """A (1, n) MATLAB struct array; fields missing from an item are empty arrays."""
    names = []
    for item in items:
        names.extend(k for k in item if k not in names)
    array = np.zeros((1, len(items)), dtype=[(n, object) for n in names])
    for i, item in enumerate(items):
        array[0, i] = tuple(_matlab(item.get(n, EMPTY)) for n in names)
    return array


def write_record(path, filename: str, image_size_hw, objects: list[dict] | None) -> Path:
    """``Annotations/.../<id>.mat`` with ``record.filename``, ``imgsize`` ``[W, H, 3]`` and ``objects``.

    ``objects=None`` writes an empty objects array.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = image_size_hw
    record = {
        "filename": filename,
        "imgsize": np.array([[w, h, 3]], dtype=np.float64),
        "objects": struct_array(objects) if objects else np.zeros((1, 0), dtype=[("class", object), ("bbox", object)]),
    }
    scipy.io.savemat(path, {"record": record})
    return path


def pascal_object(
    cls, bbox, cad_index, viewpoint: dict, truncated=0, occluded=0, difficult=0, anchors: dict | None = None
) -> dict:
    """One entry of ``record.objects``; ``anchors``: keypoint name -> ``{"location": (x, y)
    or EMPTY, "status": int}``, written as the struct of structs PASCAL3D+ has (left out
    when None)."""
    obj = {
        "class": cls,
        "bbox": bbox if bbox is EMPTY else list(bbox),
        "cad_index": cad_index,
        "truncated": truncated,
        "occluded": occluded,
        "difficult": difficult,
        "viewpoint": viewpoint,
    }
    if anchors is not None:
        obj["anchors"] = anchors
    return obj


def mesh_keypoints(mesh: Mesh) -> dict:
    """Named points of a fixture mesh (its extreme vertices: ``nose`` +X, ``tail`` -X,
    ``top`` +Z, ``left`` +Y, ``right`` -Y), as a CAD model's 3D keypoints."""
    v = mesh.vertices.double()
    picks = {"nose": v[:, 0].argmax(), "tail": v[:, 0].argmin(), "top": v[:, 2].argmax()}
    picks.update(left=v[:, 1].argmax(), right=v[:, 1].argmin())
    return {name: tuple(float(c) for c in v[int(i)]) for name, i in picks.items()}


def anchors_at(mesh: Mesh, cam: PascalCamera, image_size_hw, keypoints: dict, hidden_location=("right",)) -> dict:
    """The ``anchors`` of an object drawn with ``cam``: each keypoint's projection, status 1
    where it is not hidden behind the mesh (the z-buffer), else status 2 (self-occluded)
    with an empty location, but for the names in ``hidden_location``, which keep theirs."""
    names = list(keypoints)
    points = torch.tensor([keypoints[n] for n in names], dtype=torch.float64)
    pix = cam.to_pixels(points)[0]
    fragments = rasterize_mesh(mesh.vertices.to(torch.float64), mesh.faces, cam, tuple(image_size_hw))
    h, w = image_size_hw
    out = {}
    for name, (x, y, depth) in zip(names, pix.tolist()):
        i, j = min(max(int(y), 0), h - 1), min(max(int(x), 0), w - 1)
        seen = not bool(fragments.mask[0, i, j]) or float(fragments.depth[0, i, j]) >= depth - 0.01
        location = (x, y) if seen or name in hidden_location else EMPTY
        out[name] = {"location": location, "status": 1 if seen else 2}
    return out


def camera(pose: dict) -> PascalCamera:
    """A one-element camera from a pose dict in degrees / pixels (the annotation's units)."""
    return PascalCamera(
        azimuth=torch.tensor([math.radians(pose["azimuth"])], dtype=torch.float64),
        elevation=torch.tensor([math.radians(pose["elevation"])], dtype=torch.float64),
        theta=torch.tensor([math.radians(pose.get("theta", 0.0))], dtype=torch.float64),
        distance=torch.tensor([pose["distance"]], dtype=torch.float64),
        principal=torch.tensor([[pose["px"], pose["py"]]], dtype=torch.float64),
        focal=torch.tensor([pose.get("focal", 1.0)], dtype=torch.float64),
        viewport=torch.tensor([pose.get("viewport", 3000.0)], dtype=torch.float64),
    )


def silhouette(mesh: Mesh, cam: PascalCamera, image_size_hw) -> np.ndarray:
    """bool (H, W): pixels covered by ``mesh`` seen by ``cam``."""
    fragments = rasterize_mesh(mesh.vertices.to(torch.float64), mesh.faces, cam, tuple(image_size_hw))
    return fragments.mask[0].numpy()


def mask_box(mask: np.ndarray) -> tuple[float, float, float, float]:
    """``(x1, y1, x2, y2)`` pixel-edge box around a mask."""
    rows, cols = np.nonzero(mask)
    return float(cols.min()), float(rows.min()), float(cols.max() + 1), float(rows.max() + 1)


def paint(masks_and_colours, image_size_hw) -> np.ndarray:
    h, w = image_size_hw
    image = np.empty((h, w, 3), dtype=np.uint8)
    image[:] = BACKGROUND_RGB
    for mask, colour in masks_and_colours:
        image[mask] = colour
    return image


def write_jpeg(path, image: np.ndarray, quality: int = 95) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(path, format="JPEG", quality=quality)
    return path


def write_truncated_jpeg(path, image_size_hw=(120, 160)) -> Path:
    """A JPEG cut in half: its header opens, its pixels do not decode."""
    buf = io.BytesIO()
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (*image_size_hw, 3), dtype=np.uint8)).save(buf, format="JPEG")
    data = buf.getvalue()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data[: len(data) // 2])
    return path


def write_cad(folder_off, mat_path, name: str, meshes: list[Mesh], keypoints: list[dict] | None = None) -> None:
    """``CAD/<cls>/NN.off`` (when ``folder_off``) and ``CAD/<cls>.mat`` (when ``mat_path``).

    The ``.mat`` is PASCAL3D+'s: the variable named like the class, a (1, n) struct array
    with ``vertices``, 1-based ``faces``, ``pnames`` (a cell array of the keypoint names)
    and one field per keypoint, ``[x, y, z]`` or empty where the model lacks it.
    ``keypoints`` (one name -> (x, y, z) dict per model) default to
    :func:`mesh_keypoints`, with ``top`` missing from the second model.
    """
    if folder_off is not None:
        for k, mesh in enumerate(meshes, start=1):
            write_off(mesh, Path(folder_off) / f"{k:02d}.off")
        (Path(folder_off) / "notes.txt").write_text("not a model\n")  # other files may sit there
    if mat_path is not None:
        if keypoints is None:
            keypoints = [mesh_keypoints(m) for m in meshes]
            if len(keypoints) > 1:
                keypoints[1] = {n: q for n, q in keypoints[1].items() if n != "top"}
        names = list(dict.fromkeys(n for kp in keypoints for n in kp))
        fields = [("vertices", object), ("faces", object), ("pnames", object)] + [(n, object) for n in names]
        array = np.zeros((1, len(meshes)), dtype=fields)
        for k, mesh in enumerate(meshes):
            pnames = np.empty((1, len(names)), dtype=object)
            for j, n in enumerate(names):
                pnames[0, j] = n
            points = [
                np.asarray([keypoints[k][n]], dtype=np.float64) if n in keypoints[k] else np.zeros((0, 0))
                for n in names
            ]
            array[0, k] = (mesh.vertices.double().numpy(), mesh.faces.numpy().astype(np.float64) + 1, pnames, *points)
        Path(mat_path).parent.mkdir(parents=True, exist_ok=True)
        scipy.io.savemat(mat_path, {name: array})


def write_occlusion_npz(
    path, occluder_mask, object_mask=None, image_size_hw=None, source="x.JPEG", category="car"
) -> Path:
    """An OccludedPASCAL3D+ annotation (``box`` layout ``[y0, y1, x0, x1, img_h, img_w]``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = image_size_hw if image_size_hw is not None else occluder_mask.shape
    rows, cols = np.nonzero(occluder_mask)
    arrays = {
        "source": np.array(source),
        "occluder_mask": occluder_mask.astype(bool),
        "box": np.array([0, h, 0, w, h, w], dtype=np.float32),
        "occluder_box": np.array([[rows.min(), rows.max() + 1, cols.min(), cols.max() + 1, h, w]], dtype=np.float32),
        "category": np.array(category),
        "occluder_level": np.array("G"),
    }
    if object_mask is not None:
        arrays["mask"] = np.asarray(object_mask)  # its dtype as given (bool, or a grey uint8 mask)
    np.savez(path, **arrays)
    return path


def red_pixels(image: np.ndarray) -> np.ndarray:
    """bool: pixels of the flat object colour (robust to JPEG and resampling at the edges)."""
    image = image.astype(np.int32)
    return (image[..., 0] > 128) & (image[..., 1] < 110) & (image[..., 2] < 110)


def blue_pixels(image: np.ndarray) -> np.ndarray:
    image = image.astype(np.int32)
    return (image[..., 2] > 128) & (image[..., 0] < 110) & (image[..., 1] < 130)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def corrupt_middle(path, length: int = 16) -> Path:
    """Overwrite ``length`` bytes in the middle of a file with 0xFF (a corrupt compressed
    stream, as a bad disk or an interrupted copy leaves it)."""
    path = Path(path)
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + length] = b"\xff" * length
    path.write_bytes(bytes(data))
    return path
