"""Shaded, textured rendering of a synthetic instance with the project's rasterizer.

``nemopose.render`` gives the closest face and perspective-correct barycentrics per
pixel; here every covered pixel gets its part's colour, a solid (CAD-frame) texture and
Blinn-Phong shading under a random directional light plus ambient, in numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .textures import SolidTexture, sample_solid_texture

__all__ = ["Light", "sample_light", "part_textures", "render_instance", "RenderedObject"]


@dataclass(frozen=True)
class Light:
    """A directional light in the camera frame (x right, y up, +z towards the viewer).

    Attributes:
        direction: (3,) unit vector pointing from the surface to the light.
        color: (3,) RGB intensity of the light.
        ambient, diffuse, specular: weights; shininess: Blinn-Phong exponent.
    """

    direction: np.ndarray
    color: np.ndarray
    ambient: float
    diffuse: float
    specular: float
    shininess: float


def sample_light(rng: np.random.Generator) -> Light:
    """A random light, mostly from the front and above, slightly tinted."""
    d = np.array([rng.uniform(-1.0, 1.0), rng.uniform(-0.3, 1.0), rng.uniform(0.2, 1.2)])
    tint = 1.0 + rng.uniform(-0.08, 0.08, size=3)
    return Light(
        direction=d / np.linalg.norm(d),
        color=tint / tint.max(),
        ambient=float(rng.uniform(0.25, 0.5)),
        diffuse=float(rng.uniform(0.5, 0.85)),
        specular=float(rng.uniform(0.0, 0.35)),
        shininess=float(rng.uniform(8.0, 64.0)),
    )


def part_textures(texture_seed: int, num_parts: int) -> list[SolidTexture]:
    """The solid texture of each part, a pure function of the instance's texture seed."""
    return [sample_solid_texture(np.random.default_rng([int(texture_seed), p])) for p in range(num_parts)]


@dataclass(frozen=True)
class RenderedObject:
    """Attributes:
    rgb: float32 (H, W, 3) in [0, 1], zero outside the mask.
    mask: bool (H, W), pixels covered by the object.
    """

    rgb: np.ndarray
    mask: np.ndarray


def render_instance(instance, camera, image_size, light: Light) -> RenderedObject:
    """Render ``instance`` (mesh, face_part, part_colors, texture_seed) seen by ``camera``.

    Args:
        instance: a ``shapes.Instance``.
        camera: :class:`~nemopose.geometry.PascalCamera` with one pose, in the pixel frame
            of the output image.
        image_size: (H, W).
        light: from :func:`sample_light`.
    """
    from ...render import rasterize_mesh

    H, W = (int(v) for v in image_size)
    mesh = instance.mesh
    verts = mesh.vertices.to(torch.float64)
    faces = mesh.faces
    with torch.no_grad():
        frags = rasterize_mesh(verts, faces, camera.to(torch.float64), (H, W))
    p2f = frags.pix_to_face[0].numpy()
    mask = p2f >= 0
    rgb = np.zeros((H, W, 3), dtype=np.float32)
    if not mask.any():
        return RenderedObject(rgb, mask)
    face = p2f[mask]  # (N,)
    bary = frags.bary[0].numpy()[mask].astype(np.float32)  # (N, 3)
    faces_np = faces.numpy()
    verts_obj = verts.numpy().astype(np.float32)
    R = camera.R_cam_obj[0].to(torch.float64).numpy().astype(np.float32)
    t = camera.t_cam_obj[0].to(torch.float64).numpy().astype(np.float32)
    verts_cam = verts_obj @ R.T + t

    def at_pixels(per_vertex):  # barycentric interpolation, (V, 3) -> (N, 3)
        corners = per_vertex[faces_np[face]]  # (N, 3, 3)
        return np.einsum("nk,nkd->nd", bary, corners)

    points_obj = at_pixels(verts_obj)
    points_cam = at_pixels(verts_cam)

    # Face normals in the camera frame, turned towards the viewer (meshes need not be
    # consistently oriented; there is no backface culling).
    tri = verts_cam[faces_np]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.sqrt(np.einsum("fd,fd->f", normals, normals)), 1e-12)[:, None]
    n_cam = normals[face]  # (N, 3)
    view = -points_cam / np.sqrt(np.einsum("nd,nd->n", points_cam, points_cam))[:, None]
    n_cam *= np.where(np.einsum("nd,nd->n", n_cam, view) < 0, -1.0, 1.0).astype(np.float32)[:, None]

    # Albedo: part colour with its solid texture.
    face_part = np.asarray(instance.face_part)
    part_colors = np.asarray(instance.part_colors, dtype=np.float32)
    part = face_part[face]
    albedo = part_colors[part]
    for p, tex in enumerate(part_textures(instance.texture_seed, part_colors.shape[0])):
        sel = part == p
        if sel.any():
            albedo[sel] = tex.apply(albedo[sel], points_obj[sel])

    to_light = light.direction.astype(np.float32)
    lambert = np.clip(n_cam @ to_light, 0.0, None)
    half = to_light[None, :] + view
    half /= np.maximum(np.sqrt(np.einsum("nd,nd->n", half, half)), 1e-12)[:, None]
    spec = np.clip(np.einsum("nd,nd->n", n_cam, half), 0.0, None) ** np.float32(light.shininess)
    color = light.color.astype(np.float32)[None, :]
    shaded = albedo * (light.ambient + light.diffuse * lambert)[:, None] * color
    shaded += (light.specular * spec)[:, None] * color
    rgb[mask] = np.clip(shaded, 0.0, 1.0)
    return RenderedObject(rgb, mask)
