"""Procedural shapes of the synthetic benchmark: validity, sizes, conventions, variation."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from nemopose.data.synthetic.shapes import (
    CATEGORIES,
    Instance,
    ShapeSpecError,
    sample_instance,
    subtype_mesh,
    view_fill,
)
from nemopose.geometry import PascalCamera
from nemopose.mesh.types import Mesh

ALL_SUBTYPES = [(c, s) for c, spec in CATEGORIES.items() for s in range(1, spec.num_subtypes + 1)]
IDS = [f"{c}-{CATEGORIES[c].subtype_names[s - 1]}" for c, s in ALL_SUBTYPES]


# ---------------------------------------------------------------------------------------
# helpers (independent of the module's own sizing code)
# ---------------------------------------------------------------------------------------


def crop_camera(category, azimuth, elevation, theta):
    """PascalCamera at the class distance with the principal point at the crop centre."""
    spec = CATEGORIES[category]
    H, W = spec.crop_size
    az = torch.as_tensor(azimuth, dtype=torch.float64).reshape(-1)
    B = az.shape[0]
    return PascalCamera(
        azimuth=az,
        elevation=torch.as_tensor(elevation, dtype=torch.float64).reshape(-1).expand(B),
        theta=torch.as_tensor(theta, dtype=torch.float64).reshape(-1).expand(B),
        distance=torch.full((B,), spec.init_distance, dtype=torch.float64),
        principal=torch.tensor([[W / 2, H / 2]], dtype=torch.float64).expand(B, 2),
        focal=1.0,
        viewport=3000.0,
    )


def range_views(category):
    """Azimuth ring x a grid over the suggested elevation and theta ranges."""
    spec = CATEGORIES[category]
    az = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    el = np.linspace(*spec.elevation_range, 7)
    th = np.linspace(*spec.theta_range, 3)
    g = np.array(np.meshgrid(az, el, th, indexing="ij")).reshape(3, -1)
    return g[0], g[1], g[2]


def face_areas(verts, faces):
    tri = verts[faces]
    return 0.5 * torch.linalg.norm(torch.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=1), dim=1)


def surface_samples(inst: Instance, n=3000, seed=0, with_parts=False):
    """Area-weighted points (n, 3) on the surface (deterministic), optionally with part ids (n,)."""
    v = inst.mesh.vertices.double()
    f = inst.mesh.faces
    g = torch.Generator().manual_seed(seed)
    idx = torch.multinomial(face_areas(v, f), n, replacement=True, generator=g)
    uv = torch.rand(n, 2, generator=g, dtype=torch.float64)
    flip = uv.sum(1) > 1
    uv[flip] = 1 - uv[flip]
    tri = v[f[idx]]
    pts = tri[:, 0] + uv[:, :1] * (tri[:, 1] - tri[:, 0]) + uv[:, 1:] * (tri[:, 2] - tri[:, 0])
    return (pts, inst.face_part[idx]) if with_parts else pts


def surface_distance_p99(inst: Instance, transform, part_aware=False) -> float:
    """99th percentile of nearest-neighbour distances (both ways) between the surface
    and its transformed copy, relative to the object's size. A localised difference
    (a trunk, a tail fin) shows in the tail of the distribution, not in the mean.
    ``part_aware``: neighbours only among points of the same part (as a renderer that
    colours parts would see it)."""
    return p99_between(inst, inst, transform, part_aware)


def p99_between(a: Instance, b: Instance, transform=lambda q: q, part_aware=False, n=6000) -> float:
    """As :func:`surface_distance_p99`, between the surface of ``a`` and (transformed) ``b``."""
    p, pp = surface_samples(a, n, with_parts=True)
    q, qp = surface_samples(b, n, seed=1, with_parts=True)
    p, q = p.numpy(), transform(q).numpy()
    pp, qp = pp.numpy(), qp.numpy()
    groups = np.unique(np.concatenate([pp, qp])) if part_aware else [None]
    dists = []
    for g in groups:
        ps = p if g is None else p[pp == g]
        qs = q if g is None else q[qp == g]
        if len(ps) == 0 or len(qs) == 0:  # a part only one side has: as far as it gets
            dists.append(np.full(len(ps) + len(qs), np.inf))
            continue
        dists += [cKDTree(qs).query(ps)[0], cKDTree(ps).query(qs)[0]]
    size = float((a.mesh.vertices.max(0).values - a.mesh.vertices.min(0).values).max())
    return float(np.quantile(np.concatenate(dists), 0.99)) / size


def mirror(axis):
    def apply(q):
        q = q.clone()
        q[:, axis] = -q[:, axis]
        return q

    return apply


def turn_z(angle):
    c, s = math.cos(angle), math.sin(angle)
    return lambda q: torch.stack([c * q[:, 0] - s * q[:, 1], s * q[:, 0] + c * q[:, 1], q[:, 2]], 1)


def part_centroid(inst: Instance, name: str) -> torch.Tensor:
    pid = inst.part_names.index(name)
    faces = inst.mesh.faces[inst.face_part == pid]
    return inst.mesh.vertices[faces.reshape(-1)].double().mean(0)


def parts_used(inst: Instance) -> set[str]:
    return {inst.part_names[i] for i in inst.face_part.unique().tolist()}


# ---------------------------------------------------------------------------------------
# the category table
# ---------------------------------------------------------------------------------------


def test_category_table_holds_the_nemo_constants():
    assert {"car", "aeroplane", "chair", "bottle"} <= set(CATEGORIES)
    expected = {
        "car": ((256, 672), 5.0),
        "aeroplane": ((320, 1024), 7.0),
        "chair": ((544, 384), 4.0),
        "bottle": ((512, 736), 5.75),
    }
    for name, (crop, dist) in expected.items():
        spec = CATEGORIES[name]
        assert spec.name == name
        assert spec.crop_size == crop and spec.init_distance == dist
        assert spec.num_subtypes == len(spec.subtype_names) >= 4
        assert len(set(spec.subtype_names)) == spec.num_subtypes
        assert len(set(spec.part_names)) == len(spec.part_names)
        for lo, hi in (spec.azimuth_range, spec.elevation_range, spec.theta_range):
            assert lo < hi
        assert spec.elevation_range[0] <= 0.0 <= spec.elevation_range[1]
        with pytest.raises(Exception):
            spec.crop_size = (1, 1)  # frozen


def test_each_category_module_describes_every_subtype_and_part():
    """A category module's ShapeFamily (car.py, aeroplane.py, ...) builds every subtype the
    registry lists and colours every part it names."""
    from nemopose.data.synthetic.shapes import aeroplane, bottle, car, chair

    modules = {"car": car, "aeroplane": aeroplane, "chair": chair, "bottle": bottle}
    assert set(modules) == set(CATEGORIES)
    for name, module in modules.items():
        family, spec = module.FAMILY, CATEGORIES[name]
        assert family.part_names == spec.part_names
        assert tuple(n for n, _ in family.subtypes) == spec.subtype_names
        assert set(family.builders) == set(spec.subtype_names)
        assert set(family.palette) == set(spec.part_names)
        for part, (source, probability) in family.shared_colour.items():
            assert {part, source} <= set(spec.part_names) and 0 < probability < 1


def test_crop_camera_centre_and_scale_by_hand():
    spec = CATEGORIES["car"]
    cam = spec.camera([0.0], 0.0, 0.0, dtype=torch.float64)
    # a point on CAD +X at the origin's depth: 3000 px per unit at distance 5 -> 600 px/unit
    pix = cam.to_pixels(torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.0, 0.1]], dtype=torch.float64))[0]
    assert torch.allclose(pix[0], torch.tensor([336.0, 128.0, 5.0], dtype=torch.float64))
    assert torch.allclose(pix[1, :2], torch.tensor([336.0 + 60.0, 128.0], dtype=torch.float64))
    assert torch.allclose(pix[2, :2], torch.tensor([336.0, 128.0 - 60.0], dtype=torch.float64))
    # view_fill: that point is 60 px right of centre = 60 / 336 of the half width
    fill = view_fill(torch.tensor([[0.1, 0.0, 0.0]]), spec, [0.0], [0.0], [0.0])
    assert torch.allclose(fill, torch.tensor([[60.0 / 336.0, 0.0]], dtype=torch.float64))


# ---------------------------------------------------------------------------------------
# validity of every subtype and of sampled instances
# ---------------------------------------------------------------------------------------


def check_valid(inst: Instance, category: str):
    spec = CATEGORIES[category]
    v, f = inst.mesh.vertices, inst.mesh.faces
    assert v.dtype == torch.float32 and f.dtype == torch.int64
    assert torch.isfinite(v).all()
    assert int(f.min()) >= 0 and int(f.max()) < v.shape[0]
    assert 0 < f.shape[0] < 6000
    # every vertex is used by some face
    assert torch.unique(f).numel() == v.shape[0]
    # non-degenerate faces (relative to the object's size)
    size = float((v.max(0).values - v.min(0).values).max())
    areas = face_areas(v.double(), f)
    assert float(areas.min()) > 1e-10 * size**2
    # part ids: one per face, in range; colours per part in [0, 1]
    assert inst.part_names == spec.part_names
    assert inst.face_part.shape == (f.shape[0],) and inst.face_part.dtype == torch.int64
    assert int(inst.face_part.min()) >= 0 and int(inst.face_part.max()) < len(spec.part_names)
    assert inst.part_colors.shape == (len(spec.part_names), 3)
    assert float(inst.part_colors.min()) >= 0.0 and float(inst.part_colors.max()) <= 1.0
    # closed and consistently oriented: each directed edge occurs once, and so does its reverse
    n = v.shape[0]
    ee = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).numpy()
    key = ee[:, 0] * n + ee[:, 1]
    assert len(np.unique(key)) == len(key)
    assert np.isin(ee[:, 1] * n + ee[:, 0], key).all()
    # every connected piece is oriented outwards (positive signed volume)
    adj = coo_matrix((np.ones(len(ee)), (ee[:, 0], ee[:, 1])), shape=(n, n))
    ncomp, label = connected_components(adj, directed=False)
    tri = v.double()[f]
    vol = (tri[:, 0] * torch.cross(tri[:, 1], tri[:, 2], dim=1)).sum(1) / 6
    comp_vol = torch.zeros(ncomp, dtype=torch.float64).index_add_(0, torch.from_numpy(label[f[:, 0].numpy()]), vol)
    assert bool((comp_vol > 0).all()), comp_vol
    # CAD frame: bounding box centred at the origin
    lo, hi = v.min(0).values, v.max(0).values
    assert torch.allclose(lo + hi, torch.zeros(3), atol=1e-5 * size)


@pytest.mark.parametrize("category,subtype", ALL_SUBTYPES, ids=IDS)
def test_every_subtype_builds_a_valid_mesh(category, subtype):
    check_valid(subtype_mesh(category, subtype), category)
    for seed in range(2):
        check_valid(sample_instance(category, subtype, np.random.default_rng(seed)), category)


def test_the_validity_check_catches_broken_meshes():
    inst = subtype_mesh("chair", 1)
    f = inst.mesh.faces
    flipped = replace(inst, mesh=Mesh(inst.mesh.vertices, f[:, [0, 2, 1]]))  # inside out
    with pytest.raises(AssertionError):
        check_valid(flipped, "chair")
    keep = torch.arange(f.shape[0]) != 5  # a hole: one face missing
    holed = replace(inst, mesh=Mesh(inst.mesh.vertices, f[keep]), face_part=inst.face_part[keep])
    with pytest.raises(AssertionError):
        check_valid(holed, "chair")
    check_valid(inst, "chair")


# core parts every subtype of a category shows, and the part names that break symmetry
CORE_PARTS = {
    "car": {"body", "window", "tyre", "rim", "headlight", "taillight"},
    "aeroplane": {"fuselage", "wing", "tail", "window"},
    "chair": {"seat", "back"},
    "bottle": {"body"},
}


@pytest.mark.parametrize("category,subtype", ALL_SUBTYPES, ids=IDS)
def test_part_ids_cover_all_faces_and_show_the_parts(category, subtype):
    inst = subtype_mesh(category, subtype)
    counts = torch.bincount(inst.face_part, minlength=len(inst.part_names))
    assert int(counts.sum()) == inst.mesh.num_faces  # every face has exactly one part
    assert CORE_PARTS[category] <= parts_used(inst)
    if category == "chair":
        assert parts_used(inst) & {"leg", "base"}  # something to stand on
    if category == "bottle":
        assert parts_used(inst) & {"label", "handle"}  # the part that defines the pose


# ---------------------------------------------------------------------------------------
# determinism and variation
# ---------------------------------------------------------------------------------------


def test_prototypes_and_instances_are_deterministic():
    for category, subtype in [("car", 1), ("aeroplane", 2), ("chair", 3), ("bottle", 4)]:
        a, b = subtype_mesh(category, subtype), subtype_mesh(category, subtype)
        assert torch.equal(a.mesh.vertices, b.mesh.vertices) and torch.equal(a.mesh.faces, b.mesh.faces)
        assert torch.equal(a.part_colors, b.part_colors) and a.texture_seed == b.texture_seed
        x = sample_instance(category, subtype, np.random.default_rng(7))
        y = sample_instance(category, subtype, np.random.default_rng(7))
        assert torch.equal(x.mesh.vertices, y.mesh.vertices)
        assert torch.equal(x.part_colors, y.part_colors) and x.texture_seed == y.texture_seed
    # the cached prototype is handed out as a copy
    a = subtype_mesh("car", 1)
    a.mesh.vertices.zero_()
    assert float(subtype_mesh("car", 1).mesh.vertices.abs().max()) > 0


@pytest.mark.parametrize("category", sorted(CATEGORIES))
def test_instance_variation_changes_shape_but_keeps_parts(category):
    spec = CATEGORIES[category]
    for subtype in range(1, spec.num_subtypes + 1):
        proto = subtype_mesh(category, subtype)
        insts = [sample_instance(category, subtype, np.random.default_rng(s)) for s in (1, 2)]
        for inst in insts:
            assert torch.equal(inst.mesh.faces, proto.mesh.faces)
            assert torch.equal(inst.face_part, proto.face_part)
            assert inst.part_names == proto.part_names
        a, b = insts

        # proportions change, not just the overall scale: compare vertex sets after
        # normalising each by its bounding-box extents
        def normalised(m):
            v = m.mesh.vertices.double()
            return v / (v.max(0).values - v.min(0).values)

        assert (normalised(a) - normalised(b)).abs().max() > 0.02
        ext = [i.mesh.vertices.max(0).values - i.mesh.vertices.min(0).values for i in (proto, a, b)]
        ratios = torch.stack([e / e.max() for e in ext])
        assert (ratios.max(0).values - ratios.min(0).values).max() > 0.01
        # colours and texture seeds vary too
        assert not torch.allclose(a.part_colors, b.part_colors)
        assert a.texture_seed != b.texture_seed


@pytest.mark.parametrize("category", sorted(CATEGORIES))
def test_subtypes_are_genuinely_different(category):
    spec = CATEGORIES[category]
    insts = [subtype_mesh(category, s) for s in range(1, spec.num_subtypes + 1)]
    noise = [p99_between(x, x) for x in insts]  # two samples of the same surface
    for i in range(len(insts)):
        for j in range(i + 1, len(insts)):
            a, b = insts[i], insts[j]
            ea = a.mesh.vertices.max(0).values - a.mesh.vertices.min(0).values
            eb = b.mesh.vertices.max(0).values - b.mesh.vertices.min(0).values
            # different proportions (relative bbox) or different topology, and different parts or surface
            differs_box = float(((ea / ea.max()) - (eb / eb.max())).abs().max()) > 0.03
            differs_topology = a.mesh.num_faces != b.mesh.num_faces or parts_used(a) != parts_used(b)
            assert differs_box or differs_topology, (spec.subtype_names[i], spec.subtype_names[j])
            # the surfaces are far apart compared with the sampling noise
            assert p99_between(a, b) > 2.0 * max(noise[i], noise[j]), (spec.subtype_names[i], spec.subtype_names[j])


# ---------------------------------------------------------------------------------------
# sizes: inside the class crop at the class distance, filling a good part of it
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("category,subtype", ALL_SUBTYPES, ids=IDS)
def test_prototype_fits_the_crop_at_the_class_distance(category, subtype):
    spec = CATEGORIES[category]
    H, W = spec.crop_size
    inst = subtype_mesh(category, subtype)
    verts = inst.mesh.vertices.double()
    # inside the crop (and in front of the camera) for the suggested view ranges
    pix = crop_camera(category, *range_views(category)).to_pixels(verts)
    assert float(pix[..., 2].min()) > 0.5 * spec.init_distance
    assert float(pix[..., 0].min()) >= 0 and float(pix[..., 0].max()) <= W
    assert float(pix[..., 1].min()) >= 0 and float(pix[..., 1].max()) <= H
    # at elevation 0, theta 0 the limiting dimension is filled 60-90 %
    az = torch.linspace(0, 2 * math.pi, 37, dtype=torch.float64)[:-1]
    pix = crop_camera(category, az, 0.0, 0.0).to_pixels(verts)
    ext_x = (pix[..., 0].amax(1) - pix[..., 0].amin(1)) / W
    ext_y = (pix[..., 1].amax(1) - pix[..., 1].amin(1)) / H
    fill = float(torch.maximum(ext_x, ext_y).max())
    assert 0.6 <= fill <= 0.9, fill


@pytest.mark.parametrize("category", sorted(CATEGORIES))
def test_sampled_instances_stay_inside_the_crop(category):
    spec = CATEGORIES[category]
    H, W = spec.crop_size
    cam = crop_camera(category, *range_views(category))
    rng = np.random.default_rng(11)
    for subtype in range(1, spec.num_subtypes + 1):
        inst = sample_instance(category, subtype, rng)
        pix = cam.to_pixels(inst.mesh.vertices.double())
        assert 0 <= float(pix[..., 0].min()) and float(pix[..., 0].max()) <= W
        assert 0 <= float(pix[..., 1].min()) and float(pix[..., 1].max()) <= H
        # and not tiny: the extreme view reaches well towards the crop's border
        half = torch.tensor([W / 2, H / 2], dtype=torch.float64)
        assert float(((pix[..., :2] - half).abs() / half).max()) > 0.6


# ---------------------------------------------------------------------------------------
# conventions and symmetry
# ---------------------------------------------------------------------------------------


def test_azimuth_zero_sees_the_front_of_the_car():
    for subtype in range(1, CATEGORIES["car"].num_subtypes + 1):
        inst = subtype_mesh("car", subtype)
        head, tail = part_centroid(inst, "headlight"), part_centroid(inst, "taillight")
        assert head[1] < 0 < tail[1]  # front faces -Y
        depth = crop_camera("car", [0.0], 0.0, 0.0).to_pixels(torch.stack([head, tail]))[0, :, 2]
        assert depth[0] < depth[1]  # the camera at azimuth 0 is nearer the headlights


@pytest.mark.parametrize(
    "category,part,sign",
    [("aeroplane", "tail", 1), ("chair", "back", 1)],
)
def test_front_faces_minus_y_for_every_subtype(category, part, sign):
    for subtype in range(1, CATEGORIES[category].num_subtypes + 1):
        inst = subtype_mesh(category, subtype)
        size = float(inst.mesh.vertices[:, 1].max() - inst.mesh.vertices[:, 1].min())
        assert sign * float(part_centroid(inst, part)[1]) > 0.05 * size


def test_bottles_have_a_part_that_fixes_the_azimuth():
    for subtype in range(1, CATEGORIES["bottle"].num_subtypes + 1):
        inst = subtype_mesh("bottle", subtype)
        used = parts_used(inst)
        radius = float(inst.mesh.vertices[:, :2].norm(dim=1).max())
        if "label" in used:
            c = part_centroid(inst, "label")
            assert float(c[1]) < -0.2 * radius  # on the front side (-Y), centred
            assert abs(float(c[0])) < 0.05 * radius
        if "handle" in used:
            c = part_centroid(inst, "handle")
            assert c[1] > 0.3 * radius  # handle at the back
        # not rotationally symmetric about Z: turned copies do not match (part-aware, as the
        # label's colour shows), while the identity does up to sampling noise
        noise = surface_distance_p99(inst, lambda q: q, part_aware=True)
        for angle in (math.pi / 2, math.pi):
            assert surface_distance_p99(inst, turn_z(angle), part_aware=True) > 2.0 * noise


@pytest.mark.parametrize("category", ["car", "aeroplane", "chair"])
def test_left_right_symmetric_but_not_front_back(category):
    for subtype in range(1, CATEGORIES[category].num_subtypes + 1):
        inst = subtype_mesh(category, subtype)
        noise = surface_distance_p99(inst, lambda q: q)  # a second sample of the same surface
        lr = surface_distance_p99(inst, mirror(0))  # X -> -X: no more than sampling noise
        fb = surface_distance_p99(inst, mirror(1))  # Y -> -Y: the shape differs
        name = CATEGORIES[category].subtype_names[subtype - 1]
        assert lr < 1.25 * noise, (name, lr, noise)
        assert fb > 3.0 * noise, (name, fb, noise)


# ---------------------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------------------


def test_bad_arguments_raise_clear_errors():
    with pytest.raises(ShapeSpecError, match="category"):
        subtype_mesh("bicycle-ish", 1)
    with pytest.raises(ValueError, match="subtype"):
        subtype_mesh("car", 0)
    with pytest.raises(ShapeSpecError, match="subtype"):
        sample_instance("chair", CATEGORIES["chair"].num_subtypes + 1, np.random.default_rng(0))
    with pytest.raises(ShapeSpecError, match="rng"):
        sample_instance("car", 1, 42)
