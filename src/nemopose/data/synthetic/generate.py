"""The synthetic benchmark generator behind ``nemopose synth``.

For each image: sample a subtype and an instance of it (proportions, colours, textures),
a PASCAL3D+-like viewpoint and a light; render the textured object with the project's
rasterizer into a larger "original" image with a cluttered background and a random
principal point; then prepare it exactly as real PASCAL3D+ images are prepared
(:mod:`nemopose.data.crop`: resize by ``distance / 5``, crop centred on the principal
point). Each test image also gets three occluded copies (levels L1-L3,
:mod:`.occlusion`). The viewpoint splits ``train_seen`` / ``test_seen`` /
``test_unseen`` follow the 45-degree azimuth bins of the unseen-pose experiment.

Deterministic: every image draws from its own generator seeded by
``(seed, category, split, index)``, so results do not depend on the number of workers,
on the order of completion, or on ``n_train`` / ``n_test``. Resumable: finished images
are logged in ``<category>/.synth_progress.jsonl`` and skipped on a rerun; the records
files and the manifest are written (atomically) at the end.
"""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch

from ...locks import LOCK_FILE, FolderLock
from ..crop import REFERENCE_DISTANCE, apply_crop, crop_mask, crop_window
from ..format import (
    OCCLUSION_BANDS,
    CategoryInfo,
    Manifest,
    PreparedFormatError,
    Record,
    atomic_write_text,
    open_for_append,
    read_manifest,
    save_image,
    save_mask,
    split_seen_unseen,
    write_category_meshes,
    write_manifest,
    write_records,
)
from ..keypoints import write_category_keypoints
from .background import cluttered_background
from .keypoints import category_keypoints, project_keypoints
from .occlusion import OcclusionError, occlude, occlusion_ratio
from .photos import photo_pools
from .shading import render_instance, sample_light
from .viewpoints import Viewpoint, ViewpointDistribution, sample_viewpoint

__all__ = [
    "SynthConfig",
    "SynthSample",
    "SynthConfigMismatch",
    "synthesize_sample",
    "generate_synthetic",
    "image_rng",
    "cad_scale",
    "benchmark_instance",
    "render_cutout",
    "occluder_categories",
    "GENERATOR_VERSION",
]

VIEWPORT = 3000.0
FOCAL = 1.0
#: Version of the image generator, recorded in ``synth_config.json`` and the manifest
#: (``created.generator_version``); a folder made by another version is not resumed.
#: 1 (nemopose 0.1.0 before it was numbered): in a one-category benchmark the cut-out
#: occluders were rendered objects of that same category, and occluders were pasted into
#: the finished crop, sharp and noise-free. 2: cut-outs are always of other categories,
#: and occluders are pasted into the scene before the crop's resize, camera response and
#: noise, as OccludedPASCAL3D+ pastes them into the original photograph.
GENERATOR_VERSION = 2
_SPLIT_CODES = {"train": 0, "test": 1}
_CONFIG_FILE = "synth_config.json"
_PROGRESS_FILE = ".synth_progress.jsonl"


class SynthConfigMismatch(ValueError):
    """The output folder holds a benchmark made with other settings."""


class SynthCountsMismatch(SynthConfigMismatch):
    """The output folder holds more finished images than the new counts keep."""


@dataclass(frozen=True)
class SynthConfig:
    """Settings of the synthetic benchmark.

    Attributes:
        categories: category names of ``shapes.CATEGORIES`` (empty: all of them).
        n_train, n_test: images per category (each test image also gets L1-L3 copies).
        seed: master seed.
        viewpoints: the viewpoint distribution.
        original_scale: the "original" image is the crop's footprint times a factor
            drawn uniformly from this range (per side); with the principal-point
            jitter, some crops reach past its border and get zero padding.
        principal_jitter: sd of the original principal point around the image centre,
            as a fraction of the image size.
        cuboid_vertices: target vertex count of the derived cuboid meshes.
        jpeg_quality: quality of the stored JPEG images.
        noise_sd: range of the sensor noise sd (grey levels).
        cutout_probability: share of occluders that are rendered objects of other
            categories (the others are textured polygons and ellipses).
        image_scale: resolution of the whole benchmark relative to PASCAL3D+: the camera's
            viewport is ``3000 * image_scale`` and the class crops are scaled by it
            (rounded to multiples of 32 for the stride-8 backbone). Objects and poses are
            the same; ``0.5`` gives car crops of 128 x 352, cheap enough for CPU demos.
    """

    categories: tuple[str, ...] = ()
    n_train: int = 200
    n_test: int = 100
    seed: int = 0
    viewpoints: ViewpointDistribution = field(default_factory=ViewpointDistribution)
    original_scale: tuple[float, float] = (1.1, 1.5)
    principal_jitter: float = 0.04
    cuboid_vertices: int = 1000
    jpeg_quality: int = 95
    noise_sd: tuple[float, float] = (0.0, 4.0)
    cutout_probability: float = 0.4
    image_scale: float = 1.0
    photos: str = ""

    def __post_init__(self):
        if not 0.05 <= self.image_scale <= 4.0:
            raise ValueError(f"image_scale must be in [0.05, 4]; got {self.image_scale}")
        if self.n_train < 0 or self.n_test < 0:
            raise ValueError(f"n_train and n_test must be >= 0; got {self.n_train}, {self.n_test}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100; got {self.jpeg_quality}")

    def resolved(self) -> "SynthConfig":
        """The config with ``categories`` filled in and checked against ``shapes``."""
        from .shapes import CATEGORIES

        cats = tuple(self.categories) or tuple(CATEGORIES)
        unknown = [c for c in cats if c not in CATEGORIES]
        if unknown:
            raise ValueError(f"unknown synthetic categories {unknown}; available: {sorted(CATEGORIES)}")
        if len(set(cats)) != len(cats):
            raise ValueError(f"categories listed twice: {list(cats)}")
        photos = self.photos
        if photos and photos != "bundled":  # a folder: the same one whatever the working directory of a resume
            photos = str(Path(photos).expanduser().resolve())
        return replace(self, categories=cats, photos=photos)

    def to_json(self) -> dict:
        out = asdict(self)
        out["categories"] = list(self.categories)
        return out

    @classmethod
    def from_json(cls, obj: dict) -> "SynthConfig":
        obj = dict(obj)
        obj.pop("generator_version", None)  # the generator's, not a setting (see GENERATOR_VERSION)
        obj.setdefault("photos", "")  # folders from before photo backgrounds are procedural
        vp = obj.pop("viewpoints", {})
        vp = {k: tuple(v) if isinstance(v, list) else v for k, v in vp.items()}
        obj = {k: tuple(v) if isinstance(v, list) else v for k, v in obj.items()}
        return cls(viewpoints=ViewpointDistribution(**vp), **obj)

    def image_settings(self) -> dict:
        """Everything that changes the pixels or annotations of an image (not the counts)."""
        out = self.to_json()
        for key in ("categories", "n_train", "n_test"):
            out.pop(key)
        return out


def crop_size_for(spec, image_scale: float) -> tuple[int, int]:
    """The class crop (H, W) at ``image_scale``: multiples of 32, at least 32."""
    if image_scale == 1.0:
        return tuple(int(v) for v in spec.crop_size)
    return tuple(max(32, int(math.floor(v * image_scale / 32.0 + 0.5)) * 32) for v in spec.crop_size)


def cad_scale(category: str) -> float:
    """Scale from the ``shapes`` frame to the benchmark's CAD frame.

    ``shapes`` sizes every prototype for the crop camera at the category's
    ``init_distance`` (focal 1), while the PASCAL3D+ crop rule shows every object as it
    would appear at distance 5. Scaling the object by ``5 / init_distance`` is exactly
    equivalent (object and distance scaled together project identically), so the crops
    show the shapes as designed: inside the crop for the suggested views.
    """
    from .shapes import CATEGORIES

    return REFERENCE_DISTANCE / float(CATEGORIES[category].init_distance)


def benchmark_instance(instance, category: str):
    """``instance`` with its mesh in the benchmark's CAD frame (see :func:`cad_scale`)."""
    from ...mesh import Mesh

    mesh, scale = instance.mesh, cad_scale(category)
    keypoints = {n: q * scale for n, q in instance.keypoints.items()}
    return replace(instance, mesh=Mesh(mesh.vertices * scale, mesh.faces), keypoints=keypoints)


def image_rng(seed: int, category: str, split: str, index: int, *extra: int) -> np.random.Generator:
    """The generator of one image: a pure function of its identity."""
    return np.random.default_rng([int(seed), zlib.crc32(category.encode()), _SPLIT_CODES[split], int(index), *extra])


@dataclass(frozen=True)
class SynthSample:
    """One prepared synthetic image before it is written.

    Attributes:
        image: uint8 (H, W, 3) crop; object_mask: bool (H, W) object pixels in the crop.
        instance: the rendered ``shapes.Instance``; cad_index: its 1-based subtype.
        viewpoint: radians / CAD units.
        principal, focal, viewport: the crop's camera (focal = 1 * rate).
        box: ``[x1, y1, x2, y2]`` object box in crop pixels (the tight box of the object
            in the original image, mapped into the crop; it may reach outside the crop).
        rate: the resize rate ``distance / 5``; original_size: (h, w) of the original.
        scene: uint8 (h', w', 3) the part of the original image that the crop sees (the
            object over its background, before the crop's resize and the camera response);
            scene_mask: bool (h', w') the object's pixels in it.
        window: the crop's window in ``scene``; photometric: the camera response of the crop.
        Occluded copies are pasted into ``scene`` and formed like the clean crop
        (:meth:`form`): resized by the same window, then the same camera response.
    """

    image: np.ndarray
    object_mask: np.ndarray
    instance: object
    cad_index: int
    viewpoint: Viewpoint
    principal: tuple[float, float]
    focal: float
    viewport: float
    box: tuple[float, float, float, float]
    rate: float
    original_size: tuple[int, int]
    scene: np.ndarray
    scene_mask: np.ndarray
    window: object
    photometric: Photometric

    def form(self, scene: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The crop of ``scene`` (an edited copy of :attr:`scene`): the window's resize,
        then the camera response with noise from ``rng``."""
        return self.photometric.apply(apply_crop(scene, self.window), rng)

    def camera(self):
        """The :class:`~nemopose.geometry.PascalCamera` of the crop (float64)."""
        vp = self.viewpoint
        one = lambda v: torch.tensor([float(v)], dtype=torch.float64)  # noqa: E731
        return _pascal_camera(
            vp.azimuth, vp.elevation, vp.theta, vp.distance, self.principal, one(self.focal), one(self.viewport)
        )


@dataclass(frozen=True)
class Photometric:
    """An image's camera response: gamma, contrast and brightness (one lookup table) and
    the sd of its Gaussian sensor noise. One draw per scene, applied to the clean crop and
    to each occluded copy alike, so occluders go through the same image formation."""

    lut: np.ndarray  # (256,) uint8
    noise_sd: float

    @staticmethod
    def sample(rng: np.random.Generator, noise_sd) -> "Photometric":
        gamma = float(np.exp(rng.uniform(-0.15, 0.15)))
        contrast = float(rng.uniform(0.85, 1.15))
        brightness = float(rng.uniform(-0.06, 0.06))
        levels = np.arange(256) / 255.0
        lut = np.clip(((levels**gamma - 0.5) * contrast + 0.5 + brightness) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return Photometric(lut, float(rng.uniform(*noise_sd)))

    def apply(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """uint8 ``image`` through the lookup table, then with noise drawn from ``rng``."""
        out = self.lut[image]
        if self.noise_sd > 0:
            noise = rng.standard_normal(size=out.shape, dtype=np.float32) * np.float32(self.noise_sd)
            out = np.clip(out.astype(np.float32) + noise + 0.5, 0, 255).astype(np.uint8)
        return out


def _footprint(window) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)``: integer region of the original image that the crop's valid
    pixels read, widened by the bilinear filter's support and clipped to the image."""
    cx0, cy0, cx1, cy1 = window.valid_region()
    ox, oy = window.origin
    r = window.rate
    h, w = window.image_size
    margin = int(math.ceil(2.0 / r)) + 2
    x0 = max(0, int(math.floor((cx0 + ox) / r)) - margin)
    y0 = max(0, int(math.floor((cy0 + oy) / r)) - margin)
    x1 = min(w, int(math.ceil((cx1 + ox) / r)) + margin)
    y1 = min(h, int(math.ceil((cy1 + oy) / r)) + margin)
    return x0, y0, max(x1, x0 + 1), max(y1, y0 + 1)


def synthesize_sample(
    category: str,
    rng: np.random.Generator,
    config: SynthConfig = SynthConfig(),
    instance=None,
    cad_index=None,
    split: str = "train",
) -> SynthSample:
    """Make one prepared synthetic image of ``category``.

    Args:
        rng: the image's generator (see :func:`image_rng`).
        split: ``"train"`` or ``"test"``: which photo pool a photographic background
            comes from (``config.photos``).
        instance, cad_index: render this instance (in the benchmark's CAD frame, see
            :func:`benchmark_instance`) of this 1-based subtype instead of sampling one.
    """
    from .shapes import CATEGORIES, sample_instance

    spec = CATEGORIES[category]
    if instance is None:
        cad_index = int(rng.integers(1, spec.num_subtypes + 1))
        instance = benchmark_instance(sample_instance(category, cad_index, rng), category)
    elif cad_index is None:
        raise ValueError("cad_index is required with an explicit instance")
    Hc, Wc = crop_size_for(spec, config.image_scale)
    viewport = VIEWPORT * config.image_scale
    for _ in range(10):
        vp = sample_viewpoint(rng, spec.init_distance, config.viewpoints)
        rate = vp.distance / REFERENCE_DISTANCE
        # The "original" photo: a little larger than the crop's footprint, with a random
        # principal point (crops near its border get zero padding, as real ones do).
        ho = max(16, int(round(Hc / rate * rng.uniform(*config.original_scale))))
        wo = max(16, int(round(Wc / rate * rng.uniform(*config.original_scale))))
        principal = (
            wo / 2.0 + float(np.clip(rng.normal(0, config.principal_jitter), -0.2, 0.2)) * wo,
            ho / 2.0 + float(np.clip(rng.normal(0, config.principal_jitter), -0.2, 0.2)) * ho,
        )
        full_window = crop_window((ho, wo), principal, rate, (Hc, Wc))
        # Only the part of the original that the crop sees (plus the resize filter's
        # reach) is synthesized: the crop is the same, the work is smaller.
        fx0, fy0, fx1, fy1 = _footprint(full_window)
        sub_principal = (principal[0] - fx0, principal[1] - fy0)
        camera = _pascal_camera(vp.azimuth, vp.elevation, vp.theta, vp.distance, sub_principal, FOCAL, viewport)
        light = sample_light(rng)
        sub_size = (fy1 - fy0, fx1 - fx0)
        background = _scene_background(rng, sub_size, config, split)
        rendered = render_instance(instance, camera, sub_size, light)
        if rendered.mask.sum() >= 64:
            break
    else:
        raise RuntimeError(f"{category}: the object stayed (almost) invisible in 10 viewpoints")
    mask = rendered.mask
    composite = np.where(mask[..., None], np.clip(rendered.rgb * 255.0 + 0.5, 0, 255).astype(np.uint8), background)
    # The object box in the original image: the projected mesh (its silhouette is the
    # union of its projected faces), clipped to the image.
    points = camera.to_pixels(instance.mesh.vertices.to(torch.float64))[0, :, :2].numpy() + np.array([fx0, fy0])
    box_orig = _clipped_box(points, wo, ho)
    window = crop_window(sub_size, sub_principal, rate, (Hc, Wc))
    crop = apply_crop(composite, window)
    photometric = Photometric.sample(rng, config.noise_sd)
    crop = photometric.apply(crop, rng)
    object_mask = crop_mask(mask, window)
    return SynthSample(
        image=crop,
        object_mask=object_mask,
        instance=instance,
        cad_index=cad_index,
        viewpoint=vp,
        principal=window.principal_crop,
        focal=window.crop_focal(FOCAL),
        viewport=viewport,
        box=tuple(float(v) for v in full_window.box_to_crop(box_orig)),
        rate=rate,
        original_size=(ho, wo),
        scene=composite,
        scene_mask=mask,
        window=window,
        photometric=photometric,
    )


def _scene_background(rng: np.random.Generator, size, config: SynthConfig, split: str) -> np.ndarray:
    """The original image's background, uint8 (H, W, 3): a crop of a photograph of the
    split's pool (``config.photos``) or procedural clutter."""
    if split not in ("train", "test"):
        raise ValueError(f"split must be 'train' or 'test'; got {split!r}")
    if config.photos:
        return photo_pools(config.photos)[split].patch(rng, *size)
    return cluttered_background(rng, *size)


def _pascal_camera(azimuth, elevation, theta, distance, principal, focal, viewport):
    """A one-image float64 :class:`~nemopose.geometry.PascalCamera` (angles in radians,
    ``principal`` the (x, y) principal point in pixels)."""
    from ...geometry import PascalCamera

    def one(value):
        return torch.tensor([value], dtype=torch.float64)

    return PascalCamera(
        azimuth=one(float(azimuth)),
        elevation=one(float(elevation)),
        theta=one(float(theta)),
        distance=one(float(distance)),
        principal=one([float(v) for v in principal]),
        focal=focal,
        viewport=viewport,
    )


def _clipped_box(points: np.ndarray, width: int, height: int) -> tuple[float, float, float, float]:
    """The box ``(x1, y1, x2, y2)`` of pixel ``points`` (N, 2), clipped to a ``width`` x ``height`` image."""
    return (
        float(np.clip(points[:, 0].min(), 0, width)),
        float(np.clip(points[:, 1].min(), 0, height)),
        float(np.clip(points[:, 0].max(), 0, width)),
        float(np.clip(points[:, 1].max(), 0, height)),
    )


def render_cutout(rng: np.random.Generator, categories, size: int = 256) -> np.ndarray:
    """An object-like occluder: a random instance of one of ``categories`` rendered at a
    random viewpoint into an RGBA image (alpha = its mask), long side about ``size``."""
    from .shapes import CATEGORIES, subtype_mesh
    from .textures import random_color

    category = categories[int(rng.integers(len(categories)))]
    spec = CATEGORIES[category]
    # The subtype prototype (cached per process) with fresh colours and texture: cheaper
    # than a new instance, and an occluder needs no proportion variation.
    proto = subtype_mesh(category, int(rng.integers(1, spec.num_subtypes + 1)))
    colors = torch.tensor(np.stack([random_color(rng) for _ in range(proto.part_colors.shape[0])]), dtype=torch.float32)
    instance = replace(proto, part_colors=colors, texture_seed=int(rng.integers(2**31)))
    vp = sample_viewpoint(rng, REFERENCE_DISTANCE)
    radius = float(instance.mesh.vertices.norm(dim=1).max())
    focal_pixels = 0.45 * size * vp.distance / max(radius, 1e-6)
    theta = rng.uniform(-math.pi, math.pi)
    camera = _pascal_camera(
        vp.azimuth, vp.elevation, theta, vp.distance, (size / 2, size / 2), focal_pixels / VIEWPORT, VIEWPORT
    )
    rendered = render_instance(instance, camera, (size, size), sample_light(rng))
    rgba = np.zeros((size, size, 4), dtype=np.uint8)
    rgba[..., :3] = np.clip(rendered.rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)
    rgba[..., 3] = rendered.mask.astype(np.uint8) * 255
    if not rendered.mask.any():  # cannot happen for a centred object; keep occlude() safe
        rgba[size // 4 : 3 * size // 4, size // 4 : 3 * size // 4] = 255
    return rgba


# -- writing -------------------------------------------------------------------------------


def _record(sample: SynthSample, rid: str, image: str, object_mask: str, **kwargs) -> Record:
    vp = sample.viewpoint
    extra = {"resize_rate": sample.rate, "original_size": list(sample.original_size), "synthetic": True}
    extra.update(kwargs.pop("extra", {}))
    return Record(
        id=rid,
        image=image,
        azimuth=vp.azimuth,
        elevation=vp.elevation,
        theta=vp.theta,
        distance=vp.distance,
        principal=tuple(sample.principal),
        focal=sample.focal,
        viewport=sample.viewport,
        cad_index=sample.cad_index,
        box=sample.box,
        object_mask=object_mask,
        extra=extra,
        **kwargs,
    )


def _image_name(split: str, rid: str) -> str:
    return f"{split}/images/{rid}.jpg"


def _mask_name(split: str, rid: str, what: str) -> str:
    return f"{split}/masks/{rid}_{what}.png"


def _make_task(out: Path, config: SynthConfig, category: str, split: str, index: int) -> dict:
    """Generate, write and describe one train image, or one test image and its L1-L3 copies.

    Returns ``{split: record_json}`` for every split the task feeds.
    """
    cat_dir = out / category
    rid = f"{split}_{index:06d}"
    rng = image_rng(config.seed, category, split, index)
    sample = synthesize_sample(category, rng, config, split=split)
    save_image(cat_dir / _image_name(split, rid), sample.image, config.jpeg_quality)
    save_mask(cat_dir / _mask_name(split, rid, "object"), sample.object_mask)
    # the keypoints of the object, shared by the occluded copies (like their pose)
    keypoints = project_keypoints(sample.instance, sample.camera(), sample.image.shape[:2])
    records = {
        split: _record(
            sample,
            rid,
            _image_name(split, rid),
            _mask_name(split, rid, "object"),
            occlusion=0.0,
            level=0,
            keypoints=keypoints,
        )
    }
    if split == "test":
        for level in (1, 2, 3):
            image, occluder_mask, result = _occluded_copy(sample, config, category, rid, index, level)
            name = f"test_L{level}"
            save_image(cat_dir / _image_name(name, rid), image, config.jpeg_quality)
            save_mask(cat_dir / _mask_name(name, rid, "occluder"), occluder_mask)
            records[name] = _record(
                sample,
                rid,
                _image_name(name, rid),
                _mask_name(split, rid, "object"),
                occluder_mask=_mask_name(name, rid, "occluder"),
                occlusion=occlusion_ratio(occluder_mask, sample.object_mask),
                level=level,
                keypoints=keypoints,
                extra={"background_occlusion": result.background_occlusion, "num_occluders": result.num_occluders},
            )
    return {name: r.to_json() for name, r in records.items()}


def occluder_categories(category: str) -> list[str]:
    """The shape categories whose rendered objects may occlude ``category``: every other
    one of the shape library (OccludedPASCAL3D+ pastes objects of other classes), whatever
    the benchmark generates."""
    from .shapes import CATEGORIES

    return [c for c in CATEGORIES if c != category]


def _occluded_copy(sample: SynthSample, config: SynthConfig, category: str, rid: str, index: int, level: int):
    """The occluded copy of a test image at ``level``, as OccludedPASCAL3D+ makes it: the
    occluders are pasted into the scene (the original image), whose crop is then formed
    like the clean one (resize, camera response with its own noise draw, later JPEG).

    Returns the crop (uint8 (H, W, 3)), its occluder mask (bool (H, W), the scene's mask
    cropped like the image) and the :class:`~.occlusion.OcclusionResult` in the scene.
    The occluded share of the object is reached in the scene and measured again in the
    crop, where the record states it (the resize rounds the masks' edges): an arrangement
    whose crop leaves the level's band is drawn again.
    """
    others = occluder_categories(category)
    lo, hi = OCCLUSION_BANDS[level]
    for attempt in range(6):
        rng = image_rng(config.seed, category, "test", index, level, attempt)
        try:
            result = occlude(
                sample.scene,
                sample.scene_mask,
                level,
                rng,
                cutout_source=lambda g: render_cutout(g, others),
                cutout_probability=config.cutout_probability,
                fill_source=photo_pools(config.photos)["test"].patch if config.photos else None,
            )
        except OcclusionError as err:
            failure = err
            continue
        occluder_mask = crop_mask(result.occluder_mask, sample.window)
        in_crop = occlusion_ratio(occluder_mask, sample.object_mask)
        if not lo <= in_crop <= hi:
            failure = OcclusionError(f"the occluders cover {in_crop:.1%} of the object in the crop")
            continue
        return sample.form(result.image, rng), occluder_mask, result
    raise OcclusionError(f"{category} {rid} level {level}: {failure}")


_WORKER: dict = {}


def _init_worker(out: str, config_json: dict, single_thread: bool) -> None:
    if single_thread:
        torch.set_num_threads(1)  # the numba kernels follow torch's count (render/threads.py)
    _WORKER["out"] = Path(out)
    _WORKER["config"] = SynthConfig.from_json(config_json)


def _run_task(task):
    category, split, index = task
    return task, _make_task(_WORKER["out"], _WORKER["config"], category, split, index)


def _read_progress(path: Path) -> dict:
    """Finished tasks ``{(split, index): {split: record}}`` of ``<out>/<category>/.synth_progress.jsonl``.

    A line that cannot be read (torn by a kill, or garbled), a task whose image or mask
    files are missing or empty (deleted since) and a task logged without keypoints (by a
    nemopose before they were added; its images are the same) do not count as finished,
    so a rerun makes them again."""
    done = {}
    if not path.is_file():
        return done
    category_dir = path.parent
    with open(path, "rb") as f:
        for raw in f:
            try:
                entry = json.loads(raw.decode("utf-8"))
                records = entry["records"]
                files = [r[k] for r in records.values() for k in ("image", "object_mask", "occluder_mask") if r.get(k)]
                key = (entry["split"], int(entry["index"]))
                if not all("keypoints" in r for r in records.values()):
                    continue
            except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError):
                continue
            if all(_nonempty_file(category_dir / name) for name in files):
                done[key] = records
    return done


def _nonempty_file(path: Path) -> bool:
    try:
        return path.stat().st_size > 0
    except OSError:
        return False


def _count_lines(path: Path) -> int:
    if not path.is_file():
        return 0
    with open(path, "rb") as lines:
        return sum(1 for line in lines if line.strip())


def _check_counts(out: Path, config: SynthConfig) -> None:
    """A rerun may add images, never drop finished ones from the records: runs trained
    and evaluated on the benchmark would silently change (a typo in --n-train would do)."""
    for c in config.categories:
        for split, n in (("train", config.n_train), ("test", config.n_test)):
            held = _count_lines(out / c / split / "records.jsonl")  # 0 before the first run's end
            if n < held:
                raise SynthCountsMismatch(
                    f"{out / c}: holds {held} {split} images, so --n-{split} {n} would drop {held - n} of them from "
                    f"its "
                    f"records; use --n-{split} {held} or more, or a new --out folder"
                )


def _check_config(out: Path, config: SynthConfig) -> None:
    path = out / _CONFIG_FILE
    if path.is_file():
        try:
            stored = json.loads(path.read_text(encoding="utf-8"))
            version = stored.get("generator_version", 1)  # version 1 did not record itself
            old = SynthConfig.from_json(stored)
        except (json.JSONDecodeError, TypeError, ValueError, AttributeError) as err:
            raise SynthConfigMismatch(f"{path}: unreadable synth settings ({err}); use a new --out folder") from err
        if version != GENERATOR_VERSION:
            raise SynthConfigMismatch(
                f"{out} holds a synthetic benchmark made by generator version {version!r} (field 'generator_version' "
                f"of {path}); this nemopose makes version {GENERATOR_VERSION}, whose occluded images differ "
                "(docs/data-format.md, the synthetic benchmark): use a new --out folder"
            )
        before, now = old.image_settings(), config.image_settings()
        if before != now:
            changed = "; ".join(
                f"{k}: {before.get(k)!r} there, {v!r} now" for k, v in sorted(now.items()) if before.get(k) != v
            )
            raise SynthConfigMismatch(
                f"{out} holds a synthetic benchmark made with other settings ({changed}); "
                "use a new --out folder or the same settings to resume"
            )
        _check_counts(out, config)
    elif (out / "manifest.json").exists() or (out.exists() and any(p.name != LOCK_FILE for p in out.iterdir())):
        raise SynthConfigMismatch(
            f"{out} is not empty and was not made by 'nemopose synth'; choose an empty or new folder"
        )
    out.mkdir(parents=True, exist_ok=True)
    stored = dict(config.to_json(), generator_version=GENERATOR_VERSION)
    atomic_write_text(path, json.dumps(stored, indent=2, sort_keys=True) + "\n")


def generate_synthetic(out, config: SynthConfig = SynthConfig(), workers: int = 2, progress: bool = True) -> Manifest:
    """Write the synthetic benchmark into ``out`` (resuming a previous run) and return its manifest.

    Args:
        out: output folder (new, empty, or a previous run with the same image settings;
            categories may be added and counts raised between runs, never lowered).
        config: the settings.
        workers: processes rendering in parallel (1: in this process).
        progress: show a tqdm progress bar.
    Raises:
        SynthConfigMismatch: ``out`` holds something else.
        PhotoSourceError: ``config.photos`` is not a usable photo source.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1; got {workers}")
    config = config.resolved()
    if config.photos:
        photo_pools(config.photos)  # a bad photo source fails here, naming it, before any image
    out = Path(out)
    with FolderLock.acquire(out, what="nemopose synth"):  # one writer per folder, for the whole run
        _check_config(out, config)
        progress_files = {c: out / c / _PROGRESS_FILE for c in config.categories}
        done = {c: _read_progress(progress_files[c]) for c in config.categories}
        _make_tasks(out, config, _pending_tasks(config, done), done, progress_files, workers, progress)

        # Meshes, records and the manifest (atomic writes; the manifest last).
        categories = {c: _write_category(out, config, c, done[c], progress_files[c]) for c in config.categories}
        return _write_run_manifest(out, config, categories)


def _pending_tasks(config: SynthConfig, done: dict) -> list[tuple[str, str, int]]:
    """``(category, split, index)`` of every image not finished yet (``done``: category ->
    :func:`_read_progress`), categories interleaved so that the progress bar's rate is
    representative from the start."""
    tasks = []
    for c in config.categories:
        for split, n in (("train", config.n_train), ("test", config.n_test)):
            tasks.extend((c, split, i) for i in range(n) if (split, i) not in done[c])
    tasks.sort(key=lambda t: (t[2], t[1], t[0]))
    return tasks


def _make_tasks(
    out: Path, config: SynthConfig, tasks, done: dict, progress_files: dict, workers: int, progress: bool
) -> None:
    """Make ``tasks`` in this process or in ``workers`` processes; each finished task is
    logged to its category's progress file at once (what a resumed run skips) and added to
    ``done``."""
    from tqdm import tqdm

    handles = {}
    try:
        for c in config.categories:
            handles[c] = open_for_append(progress_files[c])
        bar = tqdm(total=len(tasks), desc="synth", unit="task", disable=not progress)

        def finish(task, records):
            c, split, index = task
            handles[c].write(json.dumps({"split": split, "index": index, "records": records}) + "\n")
            handles[c].flush()
            done[c][(split, index)] = records
            bar.update(1)

        if workers == 1 or len(tasks) <= 1:
            _init_worker(str(out), config.to_json(), single_thread=False)
            for task in tasks:
                finish(*_run_task(task))
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")  # fork-safe with torch / numba thread pools
            with ctx.Pool(workers, initializer=_init_worker, initargs=(str(out), config.to_json(), True)) as pool:
                for task, records in pool.imap_unordered(_run_task, tasks, chunksize=1):
                    finish(task, records)
        bar.close()
    finally:
        for h in handles.values():
            h.close()


def _write_category(out: Path, config: SynthConfig, category: str, done: dict, progress_file: Path) -> CategoryInfo:
    """Write a category's meshes (its subtype prototypes and the cuboids derived from them)
    and the records of every split, in index order, from its finished tasks ``done``;
    returns its manifest entry."""
    from .shapes import CATEGORIES, subtype_mesh

    spec = CATEGORIES[category]
    cad = [benchmark_instance(subtype_mesh(category, s), category).mesh for s in range(1, spec.num_subtypes + 1)]
    mesh_counts = write_category_meshes(out, category, cad, config.cuboid_vertices)
    write_category_keypoints(out, category, category_keypoints(category))
    splits: dict[str, list[Record]] = {name: [] for name in ("train", "test", "test_L1", "test_L2", "test_L3")}
    for split, n in (("train", config.n_train), ("test", config.n_test)):
        for i in range(n):
            for name, rec in done[(split, i)].items():
                splits[name].append(Record.from_json(rec, progress_file))
    splits["train_seen"], _ = split_seen_unseen(splits["train"])
    splits["test_seen"], splits["test_unseen"] = split_seen_unseen(splits["test"])
    for name, records in splits.items():
        write_records(out / category / name / "records.jsonl", records)
    return CategoryInfo(
        crop_size=crop_size_for(spec, config.image_scale),
        num_subtypes=spec.num_subtypes,
        meshes=mesh_counts,
        splits={name: len(r) for name, r in splits.items()},
    )


def _write_run_manifest(out: Path, config: SynthConfig, categories: dict[str, CategoryInfo]) -> Manifest:
    """Write and return the manifest of the run: its ``categories`` and those of earlier
    runs into the same folder that this run did not list."""
    from ... import __version__

    manifest = Manifest(
        categories=categories,
        created={
            "tool": "nemopose synth",
            "nemopose_version": __version__,
            "generator_version": GENERATOR_VERSION,
            "source": "synthetic",
            "settings": config.to_json(),
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        },
    )
    if (out / "manifest.json").is_file():
        try:
            previous = read_manifest(out)
            merged = dict(previous.categories)
            merged.update(categories)
            manifest = replace(manifest, categories=merged)
        except PreparedFormatError:
            pass
    write_manifest(out, manifest)
    return manifest
