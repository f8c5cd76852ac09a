"""``PrepareOptions``: the settings every ``nemopose prepare`` command shares.

One frozen dataclass, each field declared once with its help and bounds
(:func:`nemopose.settings.setting`): ``nemopose prepare pascal3d`` / ``objectnet3d``
generate their common options from it (:func:`nemopose.settings.click_options`), and
:func:`~nemopose.data.prepare.prepare_pascal3d`, :func:`~nemopose.data.prepare.prepare_objectnet3d`
and :func:`~nemopose.data.prepare.common.run_preparation` take it whole. What only one
dataset has (PASCAL3D+'s occluded folder and coarse fallback, ObjectNet3D's object and
list choice) stays a keyword of its function.

The bounds are those the command line checks; from Python the values are used as given
(as the keyword arguments always were). The module lives outside :mod:`nemopose.data`
because the CLI imports it at start-up, before (and without) numpy and torch; it is
re-exported as ``nemopose.data.prepare.PrepareOptions``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from .settings import setting

__all__ = ["PrepareOptions", "MAX_CUBOID_VERTICES"]

#: NeMo's cuboids have about 1000 vertices; far more only fills the memory (100 million did).
MAX_CUBOID_VERTICES = 100_000


@dataclass(frozen=True)
class PrepareOptions:
    """How a preparation runs and what it makes of every category (see the field helps)."""

    workers: int | None = setting(
        None, "Processes reading and cropping images (default: min(4, CPUs); 1: no subprocesses).", at_least=1
    )
    strict: bool = setting(False, "Stop at the first skipped item, naming the file and field.")
    crop_size: tuple[int, int] | None = setting(
        None, "Crop size for every category instead of the default ones (e.g. 256x672; use multiples of 32)."
    )
    cad_vertices: int = setting(
        1700, "Decimate each CAD model to about this many vertices (the 'cad' meshes).", at_least=4
    )
    cuboid_vertices: int = setting(
        1000, "Target vertex count of the multi_cuboid / single_cuboid meshes.", at_least=1, at_most=MAX_CUBOID_VERTICES
    )
    jpeg_quality: int = setting(95, "JPEG quality of the crops.", at_least=1, at_most=100)
    progress: bool = setting(True, "Show progress bars.")

    @classmethod
    def of(cls, options: "PrepareOptions | None" = None, **settings) -> "PrepareOptions":
        """``options`` (default: the defaults) with the keyword ``settings`` set, so that
        ``prepare_pascal3d(..., workers=8)`` still works beside ``options=``."""
        return replace(options if options is not None else cls(), **settings)

    def manifest_settings(self) -> dict:
        """What the manifest's ``created.settings`` records of these options (the ones
        that shape the outputs, and ``strict``; not ``workers`` or ``progress``)."""
        return {
            "crop_size": list(self.crop_size) if self.crop_size else None,
            "cad_vertices": self.cad_vertices,
            "cuboid_vertices": self.cuboid_vertices,
            "jpeg_quality": self.jpeg_quality,
            "strict": self.strict,
        }
