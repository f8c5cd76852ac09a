"""Procedural object shapes ("CAD models") for the embedded synthetic benchmark.

Each category (car, aeroplane, chair, bottle) has several *subtypes*: genuinely different
procedural shapes, like the CAD subtypes of PASCAL3D+. :func:`subtype_mesh` gives the
deterministic prototype of a subtype; :func:`sample_instance` varies its proportions
(+-10-20 % per parameter), part colours and texture seed, so that a model trained on the
benchmark must learn features that are invariant to instance details.

Frame and conventions (the PASCAL3D+ CAD convention, see ``docs/conventions.md``):

* CAD units, **Z up**; the object's bounding box is centred at the origin.
* The object's **front faces -Y** for every category, so the camera at azimuth 0,
  elevation 0 (on the CAD -Y axis) sees the front: the car's headlights and grille, the
  aeroplane's nose, the front edge of a chair's seat (its back is at +Y), a bottle's
  label (a jug's spout; its handle is at +Y). CAD +X is the object's own left and
  appears on the image right at azimuth 0.
* Shapes are concatenations of closed, outward-oriented primitives (bevelled boxes,
  cylinders, ellipsoids, lofted cross-sections, swept tubes); primitives may overlap
  (no boolean operations), so the whole mesh is closed and consistently oriented, but
  not a single manifold solid.
* Every face belongs to exactly one *part* (``Instance.face_part``); the part names are
  fixed per category (``ShapeCategory.part_names``) so that part ids mean the same thing
  for every subtype. Not every subtype uses every part.

Subtypes (1-based, in this order) and parts:

* car: sedan, hatchback, suv (roof rails, spare wheel), pickup (open bed), van (panel
  sides); parts body, window, tyre, rim, headlight, taillight, bumper, grille.
* aeroplane: airliner (low swept wing, two engines), fighter (delta wing, canopy),
  propeller (high straight wing with struts, propeller, fixed gear), glider (long thin
  wing, T-tail); parts fuselage, wing, tail, engine, window, propeller, gear.
* chair: four_legged (back posts, panel, stretchers), office (five-star base, casters,
  gas column, armrests), stool_with_back (tall splayed legs, foot ring, curved back
  band), armchair (boxy upholstered); parts seat, back, leg, arm, base, caster.
* bottle: wine, water (grooves), jug (spout and handle), flask (flat body); parts body,
  neck, cap, label, handle.

Symmetry: cars, aeroplanes and chairs are mirror-symmetric left/right (X -> -X) as the
real objects are, never front/back. Real bottles are nearly rotationally symmetric;
to make their pose defined, every bottle carries a part that breaks the symmetry: a
label patch on the front (-Y) side (wine, water bottle, flask) or a handle at the back
(+Y) with a spout at the front (jug). The flask also has a flat, non-round body.

Sizes: every shape is scaled so that, seen through the category's crop camera
(:meth:`ShapeCategory.camera`: viewport 3000, focal 1, principal point at the crop
centre, the category's ``init_distance``), its projection stays inside the crop for
every view in the suggested sampling ranges, with the extreme view spanning
``max_fill`` of the crop (half-extent about the centre). At elevation 0, theta 0 the
prototypes then span 60-90 % of the crop's limiting dimension. Instances are scaled to
between ``instance_fill_range`` times that size.

Example:
    >>> import numpy as np
    >>> inst = sample_instance("car", 1, np.random.default_rng(0))
    >>> inst.part_names[inst.face_part[0]]
    'body'

Modules: :mod:`.registry` (the category table :data:`CATEGORIES`, the containers,
sizing, :func:`subtype_mesh` and :func:`sample_instance`), one module per category with
its builders, subtype tables and palette (:mod:`.car`, :mod:`.aeroplane`, :mod:`.chair`,
:mod:`.bottle`), and their building blocks (:mod:`.primitives`).
"""

from .registry import (
    CATEGORIES,
    Instance,
    ShapeCategory,
    ShapeSpecError,
    sample_instance,
    subtype_mesh,
    view_fill,
)

__all__ = [
    "CATEGORIES",
    "ShapeCategory",
    "Instance",
    "ShapeSpecError",
    "subtype_mesh",
    "sample_instance",
    "view_fill",
]
