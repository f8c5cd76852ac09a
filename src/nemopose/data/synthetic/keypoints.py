"""The synthetic benchmark's keypoints: the shapes' 3D keypoints seen in a crop.

Every shape names its semantic keypoints (``shapes``: a car's wheel centres, light
faces and roof corners, ...; :attr:`ShapeCategory.keypoint_names` fixes their order).
The category's 3D keypoints (``<category>/keypoints.json``) are those of the subtype
prototypes, in the benchmark's CAD frame (the frame of ``meshes/cad``); a record's 2D
keypoints are those of the instance its image shows, projected with the record's camera,
and visible where the instance's own z-buffer does not hide them and they fall inside
the crop (occluders are not counted: the occluded copies share the clean image's
keypoints, as OccludedPASCAL3D+ shares PASCAL3D+'s annotation).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..format import Keypoint
from ..keypoints import CategoryKeypoints

__all__ = ["project_keypoints", "category_keypoints", "DEPTH_TOLERANCE"]

#: A keypoint is hidden when the surface in front of it is nearer by more than this
#: fraction of the object's bounding-box diagonal (keypoints lie on, or within a bevel
#: of, the surface).
DEPTH_TOLERANCE = 0.02
_SUPERSAMPLE = 2  # the z-buffer is drawn at twice the crop's resolution


def project_keypoints(instance, camera, image_size) -> tuple[Keypoint, ...]:
    """The keypoints of ``instance`` (CAD frame of its mesh) in the crop seen by ``camera``.

    Args:
        instance: a ``shapes.Instance`` (its ``keypoints`` in the mesh's frame).
        camera: a one-pose :class:`~nemopose.geometry.PascalCamera` in crop pixels.
        image_size: ``(H, W)`` of the crop.
    Returns:
        One :class:`~nemopose.data.format.Keypoint` per keypoint of the instance, in its
        order: crop pixels, and ``visible`` when inside the crop, in front of the camera
        and not behind the instance's own surface (z-buffer at four pixel centres around
        it, :data:`DEPTH_TOLERANCE`).
    """
    from ...render import rasterize_mesh

    names = list(instance.keypoints)
    if not names:
        return ()
    points = torch.from_numpy(np.stack([np.asarray(instance.keypoints[n], dtype=np.float64) for n in names]))
    verts = instance.mesh.vertices.to(torch.float64)
    pix = camera.to_pixels(points)[0]  # (K, 3): x, y, depth
    H, W = image_size
    s = _SUPERSAMPLE
    fragments = rasterize_mesh(verts, instance.mesh.faces, camera.scaled(s), (s * H, s * W))
    covered, zbuf = fragments.mask[0], fragments.depth[0]
    tolerance = DEPTH_TOLERANCE * float((verts.max(0).values - verts.min(0).values).norm())
    out = []
    for name, (x, y, depth) in zip(names, pix.tolist()):
        inside = 0 <= x < W and 0 <= y < H and depth > 0 and math.isfinite(x) and math.isfinite(y)
        visible = inside and _not_hidden(covered, zbuf, s * x, s * y, depth, tolerance)
        out.append(Keypoint(name, float(x), float(y), bool(visible)))
    return tuple(out)


def _not_hidden(covered, zbuf, x: float, y: float, depth: float, tolerance: float) -> bool:
    """Whether, at one of the four pixel centres around ``(x, y)``, no surface lies more
    than ``tolerance`` in front of ``depth`` (a point on the silhouette's edge counts)."""
    H, W = zbuf.shape
    j0, i0 = math.floor(x - 0.5), math.floor(y - 0.5)
    for i in (i0, i0 + 1):
        for j in (j0, j0 + 1):
            if 0 <= i < H and 0 <= j < W and (not covered[i, j] or float(zbuf[i, j]) >= depth - tolerance):
                return True
    return False


def category_keypoints(category: str) -> CategoryKeypoints:
    """The 3D keypoints of the category's subtype prototypes, in the benchmark's CAD frame
    (the stored ``meshes/cad``: scaled by :func:`~.generate.cad_scale`)."""
    from .generate import benchmark_instance
    from .shapes import CATEGORIES, subtype_mesh

    spec = CATEGORIES[category]
    points = {}
    for s in range(1, spec.num_subtypes + 1):
        proto = benchmark_instance(subtype_mesh(category, s), category)
        points[s] = {n: tuple(float(v) for v in q) for n, q in proto.keypoints.items()}
    return CategoryKeypoints(names=tuple(spec.keypoint_names), points=points)
