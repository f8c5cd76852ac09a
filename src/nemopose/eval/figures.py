"""The paper's figure panels (its Figure 3): for one image

* the input crop;
* the mesh superimposed at the predicted pose (shaded by the angle between the face and
  the viewing ray, with a darker outline);
* occluder localisation in three colours: background (yellow), the visible part of the
  object (green) and the part predicted to be occluded (red: the mesh covers the cell
  but the clutter model explains it better), at feature-cell resolution;
* the loss landscape along azimuth, elevation and theta: each angle swept around its
  ground-truth value with the other parameters at the ground truth, the prediction
  marked by a vertical line of the same colour.

Pure functions return arrays; :func:`figure_panels` assembles a matplotlib figure
(Agg, no display needed) and :func:`save_panels` writes the PNG files.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from ..geometry import PascalCamera

__all__ = [
    "OCCLUDER_COLOURS",
    "mesh_overlay",
    "photo_overlay",
    "occluder_image",
    "loss_landscapes",
    "figure_panels",
    "save_panels",
    "save_png",
]

#: RGB in [0, 1] of background, visible object and occluded object cells.
OCCLUDER_COLOURS = {"background": (0.98, 0.85, 0.15), "visible": (0.15, 0.7, 0.25), "occluded": (0.85, 0.12, 0.12)}
_LANDSCAPE_COLOURS = {"azimuth": "tab:blue", "elevation": "tab:orange", "theta": "tab:green"}


def mesh_overlay(
    image: np.ndarray, mesh, camera: PascalCamera, colour=(0.2, 0.55, 1.0), alpha: float = 0.55
) -> np.ndarray:
    """The mesh at ``camera`` (one pose, in the image's pixels) blended over ``image``.

    Args:
        image: (H, W, 3) float RGB in [0, 1].
        mesh: :class:`~nemopose.mesh.Mesh` in the CAD frame.
    Returns:
        (H, W, 3) float RGB in [0, 1]; covered pixels are tinted by ``colour`` times a
        Lambert-like shade ``0.35 + 0.65 |cos(face normal, viewing ray)|``, the silhouette
        outline drawn at full strength.
    """
    from ..render import rasterize

    H, W = image.shape[:2]
    camera = camera.to("cpu", torch.float64)  # drawn on the CPU, whatever device the pose came from
    verts = mesh.vertices.detach().cpu().to(torch.float64)
    faces = mesh.faces.cpu()
    points = camera.to_pixels(verts)
    p2f = rasterize(points, faces, (H, W)).pix_to_face[0].numpy()
    covered = p2f >= 0
    verts_cam = camera.to_camera(verts)[0]
    tri = verts_cam[faces]  # (F, 3, 3)
    normals = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centres = tri.mean(1)
    cosine = (normals * centres).sum(1).abs() / (normals.norm(dim=1) * centres.norm(dim=1)).clamp(min=1e-12)
    shade = (0.35 + 0.65 * cosine).numpy()
    out = image.astype(np.float64).copy()
    tint = np.asarray(colour)[None, :] * shade[p2f[covered]][:, None]
    out[covered] = (1 - alpha) * out[covered] + alpha * tint
    edge = covered & ~(_erode(covered))
    out[edge] = 0.6 * np.asarray(colour)
    return np.clip(out, 0.0, 1.0)


#: Colours of the objects of one photo in :func:`photo_overlay`, in turn.
OBJECT_COLOURS = (
    (0.2, 0.55, 1.0),
    (1.0, 0.45, 0.1),
    (0.3, 0.8, 0.3),
    (0.9, 0.2, 0.7),
    (0.95, 0.85, 0.1),
    (0.1, 0.8, 0.85),
)


def photo_overlay(photo: np.ndarray, objects, max_side: int = 1280) -> np.ndarray:
    """A whole photo with every object's mesh at its pose and its box, each object in its
    own colour (:data:`OBJECT_COLOURS`), scaled down so that its longer side is at most
    ``max_side`` pixels.

    Args:
        photo: (h, w, 3) uint8 RGB.
        objects: ``(mesh, camera, box)`` per object; ``camera`` in the photo's pixels
            (one pose), ``box`` ``[x1, y1, x2, y2]`` in them, or None.
    Returns:
        (H, W, 3) float RGB in [0, 1].
    """
    from PIL import Image

    h, w = photo.shape[:2]
    shrink = min(1.0, max_side / max(h, w))
    size = (max(1, round(w * shrink)), max(1, round(h * shrink)))
    out = np.asarray(Image.fromarray(photo).resize(size, Image.Resampling.BILINEAR), dtype=np.float64) / 255.0
    sx, sy = size[0] / w, size[1] / h  # the rounded size's own scales
    for k, (mesh, camera, box) in enumerate(objects):
        colour = OBJECT_COLOURS[k % len(OBJECT_COLOURS)]
        camera = camera.to("cpu", torch.float64)
        scaled = PascalCamera(
            camera.azimuth,
            camera.elevation,
            camera.theta,
            camera.distance,
            camera.principal * torch.tensor([sx, sy], dtype=torch.float64),
            camera.focal,
            camera.viewport * sx,
        )
        out = mesh_overlay(out, mesh, scaled, colour=colour)
        if box is not None:
            x1, y1, x2, y2 = (int(round(v)) for v in (box[0] * sx, box[1] * sy, box[2] * sx, box[3] * sy))
            x1, x2 = sorted((min(max(x1, 0), size[0] - 1), min(max(x2, 0), size[0] - 1)))
            y1, y2 = sorted((min(max(y1, 0), size[1] - 1), min(max(y2, 0), size[1] - 1)))
            out[y1 : y2 + 1, [x1, x2]] = colour
            out[[y1, y2], x1 : x2 + 1] = colour
    return out


def _erode(mask: np.ndarray) -> np.ndarray:
    padded = np.pad(mask, 1, constant_values=False)
    return padded[1:-1, 1:-1] & padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]


def occluder_image(silhouette, occluder, size: tuple[int, int] | None = None) -> np.ndarray:
    """Three-colour occluder localisation.

    Args:
        silhouette, occluder: (h, w) bool feature-cell maps (``PoseResult`` rows).
        size: (H, W) to upsample to (nearest, whole cells), or None to keep (h, w).
    Returns:
        (H, W, 3) float RGB: background / visible / occluded in :data:`OCCLUDER_COLOURS`.
    """
    silhouette = np.asarray(silhouette, dtype=bool)
    occluder = np.asarray(occluder, dtype=bool) & silhouette
    out = np.empty(silhouette.shape + (3,))
    out[...] = OCCLUDER_COLOURS["background"]
    out[silhouette & ~occluder] = OCCLUDER_COLOURS["visible"]
    out[occluder] = OCCLUDER_COLOURS["occluded"]
    if size is not None:
        h, w = silhouette.shape
        rows = np.minimum((np.arange(size[0]) * h) // size[0], h - 1)
        cols = np.minimum((np.arange(size[1]) * w) // size[1], w - 1)
        out = out[rows][:, cols]
    return out


def loss_landscapes(
    solver, features, camera: PascalCamera, subtype: int = 0, *, stride: float = 8.0, step_deg: float = 5.0
):
    """The loss along each angle around a pose (the paper sweeps around the ground truth).

    Args:
        solver: :class:`~nemopose.pose.PoseSolver`; features: (D, h, w) of one image.
        camera: the centre pose (one camera, crop pixels, intrinsics included).
    Returns:
        ``{name: (offsets_deg (K,), losses (K,))}`` for azimuth (+-180 degrees),
        elevation and theta (+-90 degrees), the other parameters held at ``camera``.
    """
    spans = {"azimuth": 180.0, "elevation": 90.0, "theta": 90.0}
    camera = camera.to("cpu", torch.float64)  # the sweep is built on the CPU; losses_at moves it
    out = {}
    for name, span in spans.items():
        offsets = np.arange(-span, span + 1e-9, step_deg)
        K = offsets.shape[0]
        values = {
            k: getattr(camera, k).reshape(1).expand(K).clone() for k in ("azimuth", "elevation", "theta", "distance")
        }
        values[name] = values[name] + torch.as_tensor(np.radians(offsets))
        sweep = PascalCamera(
            **values,
            principal=camera.principal.expand(K, 2),
            focal=camera.focal.expand(K),
            viewport=camera.viewport.expand(K),
        )
        out[name] = (offsets, solver.losses_at(features, sweep, subtype, stride=stride).numpy())
    return out


def _wrap_deg(x: float) -> float:
    return (x + 180.0) % 360.0 - 180.0


def figure_panels(image, overlay, occluder_rgb, landscapes=None, predicted_offsets=None, title: str = ""):
    """A 2 x 2 matplotlib figure: input | mesh at the prediction / occluders | landscape.

    Args:
        image, overlay, occluder_rgb: (H, W, 3) float RGB arrays.
        landscapes: from :func:`loss_landscapes` (None: the panel says "no ground truth").
        predicted_offsets: ``{name: prediction - ground truth, degrees}`` marked as lines.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    H, W = image.shape[:2]
    fig, axes = plt.subplots(2, 2, figsize=(10, 10 * H / W * 0.55 + 3.5))
    for ax, picture, label in zip(
        axes.flat[:3], (image, overlay, occluder_rgb), ("input", "prediction", "occluder localisation")
    ):
        ax.imshow(np.clip(picture, 0, 1))
        ax.set_title(label)
        ax.axis("off")
    ax = axes[1, 1]
    if landscapes:
        for name, (offsets, losses) in landscapes.items():
            colour = _LANDSCAPE_COLOURS.get(name)
            ax.plot(offsets, losses, color=colour, label=name)
            if predicted_offsets and name in predicted_offsets:
                ax.axvline(_wrap_deg(predicted_offsets[name]), color=colour, linestyle="--", linewidth=1)
        ax.axvline(0.0, color="black", linewidth=0.8)
        ax.set_xlabel("offset from the ground truth (degrees)")
        ax.set_ylabel("loss")
        ax.set_title("loss landscape (dashed: prediction)")
        ax.legend(loc="best", fontsize="small")
    else:
        ax.text(0.5, 0.5, "no ground truth", ha="center", va="center")
        ax.axis("off")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def save_png(path, rgb: np.ndarray) -> Path:
    """Write a (H, W, 3) float RGB array in [0, 1] as PNG (atomically)."""
    import io

    from PIL import Image

    from ..data.format import atomic_write_bytes

    buf = io.BytesIO()
    Image.fromarray(np.clip(np.asarray(rgb) * 255.0 + 0.5, 0, 255).astype(np.uint8)).save(buf, format="PNG")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())
    return path


def save_panels(
    out_dir, stem: str, image, overlay, occluder_rgb, landscapes=None, predicted_offsets=None, title=""
) -> list[Path]:
    """Write ``<stem>.png`` (the 2 x 2 figure) and the panels ``<stem>_input.png``,
    ``<stem>_mesh.png``, ``<stem>_occluder.png``; returns the paths."""
    import io

    import matplotlib.pyplot as plt

    from ..data.format import atomic_write_bytes

    out_dir = Path(out_dir)
    paths = [
        save_png(out_dir / f"{stem}_input.png", image),
        save_png(out_dir / f"{stem}_mesh.png", overlay),
        save_png(out_dir / f"{stem}_occluder.png", occluder_rgb),
    ]
    fig = figure_panels(image, overlay, occluder_rgb, landscapes, predicted_offsets, title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(out_dir / f"{stem}.png", buf.getvalue())
    paths.insert(0, out_dir / f"{stem}.png")
    return paths


def predicted_offsets_deg(pred: dict, gt: dict) -> dict:
    """``{angle: prediction - ground truth}`` in degrees (wrapped to [-180, 180))."""
    return {k: _wrap_deg(math.degrees(pred[k] - gt[k])) for k in ("azimuth", "elevation", "theta")}
