"""``PreparedDataset``: the one way nemopose reads images and annotations.

A sample (``dataset[i]``) is a dict with these keys (the training and pose engines rely
on them):

======================  ===============================================================
``id``                  str
``category``            str
``image``               FloatTensor (3, H, W), RGB in [0, 1]
``azimuth`` ...         ``azimuth``, ``elevation``, ``theta`` (radians), ``distance``,
                        ``focal``, ``viewport``: float
``principal``           FloatTensor (2,) ``(px, py)`` crop pixels
``cad_index``           int, 1-based subtype
``box``                 FloatTensor (4,) ``[x1, y1, x2, y2]`` crop pixels
``object_mask``         BoolTensor (H, W); all False when unknown (see ``has_object_mask``)
``has_object_mask``     bool
``occluder_mask``       BoolTensor (H, W); all False when there is no occluder
``occlusion``           float, fraction of the object covered (0 for L0 or unknown)
``level``               int 0-3
``vertices_2d``         FloatTensor (V, 2) crop pixels ``(x, y)`` of the chosen mesh's
                        vertices projected with the annotated pose
``visible``             BoolTensor (V,): not hidden in the z-buffer, inside the crop and
                        inside the object box
``mesh_index``          int, 0-based row of :meth:`PreparedDataset.meshes` used
``keypoints_2d``        FloatTensor (K, 2) crop pixels of the category's K keypoints
                        (``<category>/keypoints.json`` order); 0 where not annotated
``keypoints_visible``   BoolTensor (K,): annotated and visible in the image
``keypoints_3d``        FloatTensor (K, 3) the keypoints of the record's CAD subtype (CAD
                        frame); 0 where the subtype lacks one
``keypoints_has_3d``    BoolTensor (K,): the subtype has that keypoint
======================  ===============================================================

``vertices_2d``, ``visible`` and ``mesh_index`` are absent when the dataset is opened
with ``mesh_type=None``; the ``keypoints_*`` keys are there only with ``keypoints=True``.
"""

from __future__ import annotations

import hashlib
import logging
import math
from pathlib import Path

import numpy as np
import torch

from .format import (
    MESH_TYPES,
    NPZ_READ_ERRORS,
    PreparedFormatError,
    Record,
    absent,
    atomic_write_bytes,
    load_image,
    load_mask,
    mesh_paths,
    read_category_meshes,
    read_manifest,
    read_records,
    records_path,
)

__all__ = ["PreparedDataset", "check_split", "collate", "project_records"]

log = logging.getLogger(__name__)

# Bump when the way vertices/visibility are computed changes: old caches are recomputed.
_CACHE_VERSION = 1


def _mesh_index(record: Record, mesh_type: str, num_meshes: int, path) -> int:
    if mesh_type == "single_cuboid":
        return 0
    index = record.cad_index - 1
    if index >= num_meshes:
        raise PreparedFormatError(
            path,
            f"record {record.id!r} has cad_index {record.cad_index} but only {num_meshes} {mesh_type} meshes exist",
            "cad_index",
        )
    return index


def project_records(
    records, meshes, mesh_type: str, image_size, chunk: int = 32, path="<records>", progress: bool = False
):
    """Projected vertices and visibility of each record's mesh at its annotated pose.

    Args:
        records: sequence of :class:`Record`.
        meshes: list of :class:`~nemopose.mesh.Mesh` of ``mesh_type`` (subtype 1 first).
        image_size: ``(H, W)`` crop size.
    Returns:
        list of ``(mesh_index, vertices_2d (V, 2) float32 ndarray, visible (V,) bool ndarray)``.
    """
    from ..geometry import PascalCamera
    from ..render import vertex_visibility

    H, W = image_size
    results: list = [None] * len(records)
    by_mesh: dict[int, list[int]] = {}
    for n, r in enumerate(records):
        by_mesh.setdefault(_mesh_index(r, mesh_type, len(meshes), path), []).append(n)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(records), desc=f"projecting {mesh_type} vertices", unit="img")
    for m, rows in by_mesh.items():
        verts = meshes[m].vertices.to(torch.float64)
        faces = meshes[m].faces
        for start in range(0, len(rows), chunk):
            part = [records[n] for n in rows[start : start + chunk]]
            camera = PascalCamera(
                azimuth=torch.tensor([r.azimuth for r in part], dtype=torch.float64),
                elevation=torch.tensor([r.elevation for r in part], dtype=torch.float64),
                theta=torch.tensor([r.theta for r in part], dtype=torch.float64),
                distance=torch.tensor([r.distance for r in part], dtype=torch.float64),
                principal=torch.tensor([r.principal for r in part], dtype=torch.float64),
                focal=torch.tensor([r.focal for r in part], dtype=torch.float64),
                viewport=torch.tensor([r.viewport for r in part], dtype=torch.float64),
            )
            points = camera.to_pixels(verts)  # (B, V, 3)
            visible = vertex_visibility(verts, faces, camera, (H, W))  # in the crop, not hidden
            box = torch.tensor([r.box for r in part], dtype=torch.float64)  # (B, 4)
            x, y = points[..., 0], points[..., 1]
            in_box = (x >= box[:, None, 0]) & (x <= box[:, None, 2]) & (y >= box[:, None, 1]) & (y <= box[:, None, 3])
            visible = visible & in_box
            for k, n in enumerate(rows[start : start + chunk]):
                results[n] = (m, points[k, :, :2].to(torch.float32).numpy(), visible[k].numpy().astype(bool))
            if bar is not None:
                bar.update(len(part))
    if bar is not None:
        bar.close()
    return results


def check_split(root, category: str, split: str, mesh_type: str | None = None):
    """The manifest of the prepared dataset ``root``, after checking that it has
    ``category``, its ``split`` and (unless None) its ``mesh_type`` meshes; reads the
    manifest alone, so callers can check before they start anything.

    Raises:
        PreparedFormatError: naming the manifest and the field.
    """
    root = Path(root)
    manifest = read_manifest(root)
    manifest_path = root / "manifest.json"
    if category not in manifest.categories:
        raise PreparedFormatError(
            manifest_path, f"no category {category!r}; available: {sorted(manifest.categories)}", "categories"
        )
    info = manifest.categories[category]
    if split not in info.splits:
        raise PreparedFormatError(
            manifest_path,
            f"category {category!r} has no split {split!r}; available: {sorted(info.splits)}",
            f"categories.{category}.splits",
        )
    if mesh_type is not None and mesh_type not in MESH_TYPES:
        raise ValueError(f"unknown mesh_type {mesh_type!r}; expected one of {list(MESH_TYPES)} or None")
    if mesh_type is not None and info.meshes.get(mesh_type, 0) == 0:
        raise PreparedFormatError(
            manifest_path, f"category {category!r} has no {mesh_type} meshes", f"categories.{category}.meshes"
        )
    return manifest


class PreparedDataset(torch.utils.data.Dataset):
    """One category and split of a prepared dataset (see ``docs/data-format.md``).

    Args:
        root: the dataset directory (holding ``manifest.json``).
        category: a category of the manifest.
        split: a split of that category (e.g. ``train``, ``test_L2``, ``test_unseen``).
        mesh_type: ``cad``, ``multi_cuboid`` or ``single_cuboid``: whose vertices
            ``vertices_2d`` / ``visible`` describe; None to skip them.
        keypoints: add the ``keypoints_*`` keys; needs ``<category>/keypoints.json`` and
            keypoints in the records (:mod:`nemopose.data.keypoints`).
        cache: keep projected vertices in ``<split>/vertices_<mesh_type>.npz`` (recomputed
            when the records or meshes change); if the folder is read-only the
            projection is kept in memory only.
        progress: show a progress bar while projecting.

    Raises:
        PreparedFormatError: unknown format version, missing or malformed files; the
            message names the file and the field.
    """

    def __init__(
        self,
        root,
        category: str,
        split: str,
        mesh_type: str | None = "multi_cuboid",
        *,
        cache: bool = True,
        progress: bool = False,
        keypoints: bool = False,
    ):
        self.root = Path(root)
        self.manifest = check_split(self.root, category, split, mesh_type)
        info = self.manifest.categories[category]
        self.category = category
        self.split = split
        self.mesh_type = mesh_type
        self.image_size = tuple(info.crop_size)
        self.category_dir = self.root / category
        self.records_file = records_path(self.root, category, split)
        self.records = read_records(self.records_file)
        listed = info.splits.get(split)
        if listed is not None and listed != len(self.records):  # the records file is what counts
            log.warning(
                "%s holds %d records but %s lists %d for split %r; using the records",
                self.records_file,
                len(self.records),
                self.root / "manifest.json",
                listed,
                split,
            )
        for n, r in enumerate(self.records):
            if r.cad_index > info.num_subtypes:
                raise PreparedFormatError(
                    self.records_file,
                    f"record {r.id!r}: cad_index {r.cad_index} > num_subtypes {info.num_subtypes}",
                    "cad_index",
                    n + 1,
                )
        self._check_files_exist()
        self._warn_of_an_older_synthetic_benchmark()
        self._warn_of_boxes_off_the_crop()
        self.keypoints = self._load_keypoints(info.num_subtypes) if keypoints else None
        self._meshes: dict[str, list] = {}
        self._projection = None
        if mesh_type is not None:
            self._projection = self._load_projection(cache, progress)
            self._warn_of_meshes_unlike_their_boxes()

    def _load_keypoints(self, num_subtypes: int):
        """The category's :class:`~nemopose.data.keypoints.CategoryKeypoints`, after checking
        that every record's keypoints are among its names (PreparedFormatError otherwise)."""
        from .keypoints import keypoints_path, read_category_keypoints

        keypoints = read_category_keypoints(self.root, self.category, num_subtypes)
        if keypoints is None:
            path = keypoints_path(self.root, self.category)
            raise PreparedFormatError(
                path, "the category has no 3D keypoints (prepare or synthesize the data again with this nemopose)"
            )
        if not any(r.keypoints for r in self.records) and self.records:
            raise PreparedFormatError(
                self.records_file,
                "no record has 2D keypoints (prepare or synthesize again with this nemopose)",
                "keypoints",
            )
        names = set(keypoints.names)
        for n, r in enumerate(self.records):
            for k, kp in enumerate(r.keypoints or ()):
                if kp.name not in names:
                    raise PreparedFormatError(
                        self.records_file,
                        f"record {r.id!r}: keypoint {kp.name!r} is not one of the category's ({sorted(names)})",
                        f"keypoints[{k}].name",
                        n + 1,
                    )
        return keypoints

    def _keypoint_sample(self, record) -> dict:
        """The ``keypoints_*`` keys of one record (see the module docstring)."""
        from .keypoints import record_keypoint_arrays

        xy, visible = record_keypoint_arrays(record, self.keypoints.names)
        xyz = self.keypoints.array(record.cad_index)
        has_3d = np.isfinite(xyz).all(axis=1)
        return {
            "keypoints_2d": torch.from_numpy(np.nan_to_num(xy).astype(np.float32)),
            "keypoints_visible": torch.from_numpy(visible & np.isfinite(xy).all(axis=1)),
            "keypoints_3d": torch.from_numpy(np.nan_to_num(xyz).astype(np.float32)),
            "keypoints_has_3d": torch.from_numpy(has_3d),
        }

    def _warn_of_an_older_synthetic_benchmark(self) -> None:
        """Warn when ``nemopose synth`` made this dataset with an earlier image generator,
        whose occluded splits are not this version's (its version is in the manifest's
        ``created.generator_version``; version 1 recorded none)."""
        from .synthetic.generate import GENERATOR_VERSION

        created = self.manifest.created if isinstance(self.manifest.created, dict) else {}
        if created.get("tool") != "nemopose synth" or not self.split.startswith("test_L"):
            return
        version = created.get("generator_version", 1)
        if version != GENERATOR_VERSION:
            log.warning(
                "%s: the synthetic benchmark was made by image generator version %s (field "
                "'created.generator_version'), "
                "this nemopose's is %s; its occluded images differ (docs/data-format.md, the synthetic benchmark), so "
                "its results are not comparable with this version's",
                self.root / "manifest.json",
                version,
                GENERATOR_VERSION,
            )

    def _warn_of_boxes_off_the_crop(self) -> None:
        """Warn of records whose object box does not overlap the crop: they give no
        visible vertex, so no training signal. Most often the boxes (or principal points)
        were written in the original photo's pixels instead of the crop's."""
        H, W = self.image_size
        off = [
            (n, r)
            for n, r in enumerate(self.records)
            if r.box[2] <= 0 or r.box[3] <= 0 or r.box[0] >= W or r.box[1] >= H
        ]
        if off:
            n, r = off[0]
            log.warning(
                "%s: %d of %d records have an object box outside the %dx%d crop (first: %r on line %d, box %s); are "
                "they "
                "in the original image's pixels instead of the crop's?",
                self.records_file,
                len(off),
                len(self.records),
                H,
                W,
                r.id,
                n + 1,
                list(r.box),
            )
        # the object's centre projects to the principal point: far outside the crop, it is in another frame too
        far = [
            (n, r)
            for n, r in enumerate(self.records)
            if not (-W <= r.principal[0] <= 2 * W and -H <= r.principal[1] <= 2 * H)
        ]
        if far:
            n, r = far[0]
            log.warning(
                "%s: %d of %d records have a principal point more than a crop size outside the %dx%d crop (first: %r "
                "on "
                "line %d, principal %s); is it in the original image's pixels instead of the crop's?",
                self.records_file,
                len(far),
                len(self.records),
                H,
                W,
                r.id,
                n + 1,
                list(r.principal),
            )

    def _warn_of_meshes_unlike_their_boxes(self) -> None:
        """Warn when, for most records, the mesh projected with the record's camera is far
        larger or smaller than the record's object box (more than 4 times, in sqrt of the
        area): the CAD is in other units than the distance (millimetres against metres),
        or focal / viewport / distance are wrong. A few such records are normal (objects
        cut off by the image edge have smaller boxes), so only a majority is reported."""
        ratios = []
        for r, (_, verts, _) in zip(self.records, self._projection):
            finite = verts[np.isfinite(verts).all(axis=1)]
            box_size = math.sqrt(max(r.box[2] - r.box[0], 0.0) * max(r.box[3] - r.box[1], 0.0))
            if len(finite) == 0 or box_size == 0:
                ratios.append(math.inf)
                continue
            spread = np.ptp(finite, axis=0)
            ratios.append(math.sqrt(float(spread[0]) * float(spread[1])) / box_size)
        off = [k for k, q in enumerate(ratios) if not 0.25 <= q <= 4.0]
        if len(off) * 2 > len(ratios):
            k = off[0]
            log.warning(
                "%s: for %d of %d records the %s mesh, projected with the record's camera, is unlike the object box "
                "(median size ratio %.3g; first: %r on line %d, %.3g); is the mesh in other units than the distance, "
                "or "
                "are focal, viewport or distance wrong?",
                self.records_file,
                len(off),
                len(ratios),
                self.mesh_type,
                float(np.median(ratios)),
                self.records[k].id,
                k + 1,
                ratios[k],
            )

    def _check_files_exist(self) -> None:
        """Every image and mask a record names is there: a missing file is reported
        when the split is opened, not an hour into a training (one stat per file)."""
        missing = [
            (n, r, name, path)
            for n, r in enumerate(self.records)
            for name in ("image", "object_mask", "occluder_mask")
            if getattr(r, name) is not None and not (path := self.category_dir / getattr(r, name)).is_file()
        ]
        if missing:
            n, r, name, path = missing[0]
            more = f" (and {len(missing) - 1} more files of this split)" if len(missing) > 1 else ""
            raise PreparedFormatError(self.records_file, f"record {r.id!r}: {path} {absent(path)}{more}", name, n + 1)

    # -- meshes ------------------------------------------------------------------------
    def meshes(self, mesh_type: str | None = None) -> list:
        """The meshes of ``mesh_type`` (default: the dataset's), subtype 1 first."""
        mesh_type = mesh_type or self.mesh_type
        if mesh_type is None:
            raise ValueError("no mesh_type given and the dataset was opened with mesh_type=None")
        if mesh_type not in self._meshes:
            count = self.manifest.categories[self.category].meshes.get(mesh_type, 0)
            if count == 0:
                raise PreparedFormatError(
                    self.root / "manifest.json", f"category {self.category!r} has no {mesh_type} meshes", "meshes"
                )
            self._meshes[mesh_type] = read_category_meshes(self.root, self.category, mesh_type, count)
        return self._meshes[mesh_type]

    def records_digest(self) -> str:
        """sha256 of the split's records file: which images and annotations these are
        (ids like ``test_000000`` recur across datasets and benchmark draws)."""
        return hashlib.sha256(self.records_file.read_bytes()).hexdigest()

    # -- projected vertices, cached ------------------------------------------------------
    def _signature(self) -> str:
        h = hashlib.sha256()
        h.update(f"v{_CACHE_VERSION} {self.mesh_type} {self.image_size}".encode())
        h.update(self.records_file.read_bytes())
        count = self.manifest.categories[self.category].meshes[self.mesh_type]
        for path in mesh_paths(self.root, self.category, self.mesh_type, count):
            h.update(path.name.encode())
            h.update(path.read_bytes())
        return h.hexdigest()

    def _load_projection(self, cache: bool, progress: bool):
        meshes = self.meshes(self.mesh_type)
        cache_file = self.records_file.parent / f"vertices_{self.mesh_type}.npz"
        signature = self._signature()
        if cache and cache_file.is_file():
            try:
                with np.load(cache_file) as data:
                    if str(data["signature"]) == signature:
                        counts = data["num_vertices"]
                        verts, vis, index = data["vertices_2d"], data["visible"], data["mesh_index"]
                        expected = [meshes[int(i)].num_vertices if 0 <= int(i) < len(meshes) else -1 for i in index]
                        n = len(self.records)
                        # a cache of the right signature but the wrong shapes (edited, or half-written by hand)
                        fits = len(counts) == n and len(index) == n and counts.tolist() == expected
                        fits = fits and verts.shape[:2] == vis.shape[:2] and verts.shape[0] == n
                        if not fits or verts.shape[1] < max(expected, default=0):
                            raise ValueError("its arrays do not fit the records and meshes")
                        return [
                            (int(index[k]), verts[k, : counts[k]].copy(), vis[k, : counts[k]].copy()) for k in range(n)
                        ]
            except (KeyError, ValueError, *NPZ_READ_ERRORS) as err:
                log.warning("ignoring unreadable vertex cache %s (%s)", cache_file, err)
        projection = project_records(
            self.records, meshes, self.mesh_type, self.image_size, path=self.records_file, progress=progress
        )
        if cache:
            self._write_cache(cache_file, signature, projection)
        return projection

    @staticmethod
    def _write_cache(cache_file: Path, signature: str, projection) -> None:
        import io

        n = len(projection)
        vmax = max((p[1].shape[0] for p in projection), default=0)
        verts = np.zeros((n, vmax, 2), dtype=np.float32)
        vis = np.zeros((n, vmax), dtype=bool)
        counts = np.zeros(n, dtype=np.int64)
        index = np.zeros(n, dtype=np.int64)
        for k, (m, v, s) in enumerate(projection):
            counts[k], index[k] = v.shape[0], m
            verts[k, : v.shape[0]] = v
            vis[k, : v.shape[0]] = s
        buf = io.BytesIO()
        np.savez_compressed(
            buf, signature=np.array(signature), vertices_2d=verts, visible=vis, num_vertices=counts, mesh_index=index
        )
        try:
            atomic_write_bytes(cache_file, buf.getvalue())
        except OSError as err:
            log.warning("cannot write vertex cache %s (%s); keeping it in memory", cache_file, err)

    # -- samples -------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        r = self.records[index]
        H, W = self.image_size
        where = f"{self.records_file} (record {r.id!r})"
        image = load_image(self.category_dir / r.image, (H, W), where, "image")
        sample = {
            "id": r.id,
            "category": self.category,
            "image": torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0),
            "azimuth": r.azimuth,
            "elevation": r.elevation,
            "theta": r.theta,
            "distance": r.distance,
            "focal": r.focal,
            "viewport": r.viewport,
            "principal": torch.tensor(r.principal, dtype=torch.float32),
            "cad_index": r.cad_index,
            "box": torch.tensor(r.box, dtype=torch.float32),
            "occlusion": float(r.occlusion or 0.0),
            "level": r.level,
        }
        if r.object_mask is not None:
            sample["object_mask"] = torch.from_numpy(
                load_mask(self.category_dir / r.object_mask, (H, W), where, "object_mask")
            )
            sample["has_object_mask"] = True
        else:
            sample["object_mask"] = torch.zeros(H, W, dtype=torch.bool)
            sample["has_object_mask"] = False
        if r.occluder_mask is not None:
            sample["occluder_mask"] = torch.from_numpy(
                load_mask(self.category_dir / r.occluder_mask, (H, W), where, "occluder_mask")
            )
        else:
            sample["occluder_mask"] = torch.zeros(H, W, dtype=torch.bool)
        if self._projection is not None:
            m, verts, vis = self._projection[index]
            sample["vertices_2d"] = torch.from_numpy(verts)
            sample["visible"] = torch.from_numpy(vis)
            sample["mesh_index"] = m
        if self.keypoints is not None:
            sample.update(self._keypoint_sample(r))
        return sample


def collate(samples: list[dict]) -> dict:
    """Batch samples for a ``torch.utils.data.DataLoader``.

    Tensors of equal shape are stacked; ``vertices_2d`` (B, Vmax, 2) and ``visible``
    (B, Vmax) are zero/False padded to the largest mesh of the batch (a ``num_vertices``
    (B,) int64 tensor says how many rows are real); numbers become tensors (float32,
    int64, bool); strings become lists.
    """
    if not samples:
        raise ValueError("cannot collate an empty batch")
    keys = samples[0].keys()
    for s in samples[1:]:
        if s.keys() != keys:
            raise ValueError(f"samples have different keys: {sorted(keys)} vs {sorted(s.keys())}")
    batch: dict = {}
    for key in keys:
        values = [s[key] for s in samples]
        if key in ("vertices_2d", "visible"):
            continue
        first = values[0]
        if isinstance(first, torch.Tensor):
            batch[key] = torch.stack(values)
        elif isinstance(first, bool):
            batch[key] = torch.tensor(values, dtype=torch.bool)
        elif isinstance(first, int):
            batch[key] = torch.tensor(values, dtype=torch.int64)
        elif isinstance(first, float):
            batch[key] = torch.tensor(values, dtype=torch.float32)
        else:
            batch[key] = list(values)
    if "vertices_2d" in keys:
        counts = [s["vertices_2d"].shape[0] for s in samples]
        vmax = max(counts)
        verts = torch.zeros(len(samples), vmax, 2, dtype=samples[0]["vertices_2d"].dtype)
        vis = torch.zeros(len(samples), vmax, dtype=torch.bool)
        for k, s in enumerate(samples):
            verts[k, : counts[k]] = s["vertices_2d"]
            vis[k, : counts[k]] = s["visible"]
        batch["vertices_2d"] = verts
        batch["visible"] = vis
        batch["num_vertices"] = torch.tensor(counts, dtype=torch.int64)
    return batch
