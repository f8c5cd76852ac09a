"""The render-and-compare objective as one fused CPU kernel (numba), with its gradient.

The solver never renders the 128-d features. Per image it precomputes the similarity of
every vertex feature with every feature-map cell, ``sim[v, p] = <theta_v, F_p>``, and the
clutter score ``s_clu[p]``. Rendering the vertex features at a pose and taking the dot
product with ``F`` is linear in the features, so at a covered pixel ``p`` drawn by face
``(v0, v1, v2)`` with perspective-correct barycentrics ``b``::

    s_obj(p) = <sum_k b_k theta_{v_k}, F_p> = sum_k b_k sim[v_k, p]

and ``s_obj = 0`` where no face covers ``p``. The clutter-robust loss (``objective.py``),
``L = 1 - mean_p max(s_obj, s_clu) + mean_p s_clu`` over all
``N`` feature pixels, splits into a constant and a sum over covered pixels only::

    L = 1 - (T + S) / N,   T = sum_p relu(-s_clu[p]),
    S = sum_{p covered} (relu(s_obj(p) - s_clu[p]) - relu(-s_clu[p]))

because an uncovered pixel contributes ``max(0, s_clu) - s_clu = relu(-s_clu)``. The
"w/o outlier" variant drops the clutter model: ``L = 1 - S / N`` with
``S = sum_{p covered} s_obj(p)``. ``_covered_term`` is a covered pixel's term of ``S``
here (the numba form of ``objective.covered_terms``; ``objective.py`` lists every place
a new loss must change).

``objective_kernel`` handles one element (image x pose x mesh) per parallel task: it
projects the mesh exactly as :meth:`nemopose.geometry.PascalCamera.to_pixels` does,
rasterizes it (hard z-buffer, the same rules as ``nemopose.render.kernels``: pixel
centres, inclusive edges, faces with a corner in front of ``znear`` culled, the nearest
face wins and the lower index on ties), accumulates ``S`` and, on request, the exact
gradient of ``S`` with respect to the camera's ``R_cam_obj``, ``t_cam_obj`` and
principal point (the face choice itself is piecewise constant), by hand-written chain
rule through the perspective-correct barycentrics and the projection. The torch path
in ``objective.py`` computes the same quantities with autograd and is the oracle the
tests compare against.

``grid_scores_kernel`` scores pre-rendered poses (the initial grid): their covered
pixels, corner vertices and barycentrics are fixed, so only the similarity gathers and
the loss remain, for every element at every pose. The poses may be rendered on a canvas
larger than the map; each element then reads the map's window at its own offset (its
whole-cell start shift under ``translation``).

``refine_kernel`` is the whole CPU refinement: for each element (one parallel task, no
synchronisation between steps) it runs all Adam steps, each one the camera from the
parameters, ``objective_kernel``'s work with its gradient, the chain rule to the
parameters and the update, exactly as the torch loop of ``solver.py`` does.

The kernels are serial over a range ``start:stop`` of elements and release the GIL;
:func:`run_in_threads` runs disjoint ranges on a few threads (torch's thread count).
One launch per call, no parallel-loop compilation, and a single element costs no
thread wake-ups.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np

from ..render.threads import kernel_threads

__all__ = ["objective_kernel", "grid_scores_kernel", "refine_kernel", "run_in_threads"]


@numba.njit(inline="always", cache=True)
def _covered_term(s_obj, s_clu, base, use_clutter):
    """A covered pixel's term of ``S``: ``relu(s_obj - s_clu) - base`` with ``base =
    relu(-s_clu)``, or ``s_obj`` without the clutter model (the numba form of
    ``objective.covered_terms``)."""
    if use_clutter:
        return max(s_obj - s_clu, 0.0) - base
    return s_obj


@numba.njit(cache=True)
def _objective_element(
    b,
    vertices,  # (M, Vmax, 3) float64 CAD-frame vertices of every mesh
    num_vertices,  # (M,) int64
    mesh_index,  # (B,) int64
    R,  # (B, 3, 3) float64 R_cam_obj
    t,  # (B, 3) float64 t_cam_obj
    principal,  # (B, 2) float64 (px, py) in feature pixels
    focal_pixels,  # (B,) float64 viewport * focal in feature pixels
    faces,  # (F, 3) int64, indices into the element's own mesh
    face_start,  # (B,) int64
    face_end,  # (B,) int64
    height,
    width,
    znear,
    min_depth,
    sim,  # (S, Vmax, H*W) float32: sim[s, v, p]
    s_clu,  # (S, H*W) float32
    base,  # (S, H*W) float32: relu(-s_clu) (unused without clutter)
    sim_index,  # (B,) int64: row of sim / s_clu / base of each element
    use_clutter,
    want_grad,
    want_maps,
    out_sum,  # (B,) float64: S
    out_grad_R,  # (B, 3, 3) float64: dS / dR (written when want_grad)
    out_grad_t,  # (B, 3) float64: dS / dt
    out_grad_principal,  # (B, 2) float64: dS / dprincipal
    out_face,  # (B, H*W) int64: winning face or -1 (written when want_maps)
    out_obj,  # (B, H*W) float32: s_obj, 0 where empty (written when want_maps)
):
    """Element ``b``: projection, z-buffer, ``S`` and (optionally) its gradient and maps."""
    n_pix = height * width
    m = mesh_index[b]
    V = num_vertices[m]
    fp = focal_pixels[b]
    # -- projection, exactly as PascalCamera.to_pixels ----------------------------
    points = np.empty((V, 3))
    cam = np.empty((V, 3))
    for v in range(V):
        X, Y, Z = vertices[m, v, 0], vertices[m, v, 1], vertices[m, v, 2]
        cx = R[b, 0, 0] * X + R[b, 0, 1] * Y + R[b, 0, 2] * Z + t[b, 0]
        cy = R[b, 1, 0] * X + R[b, 1, 1] * Y + R[b, 1, 2] * Z + t[b, 1]
        cz = R[b, 2, 0] * X + R[b, 2, 1] * Y + R[b, 2, 2] * Z + t[b, 2]
        cam[v, 0], cam[v, 1], cam[v, 2] = cx, cy, cz
        depth = -cz
        safe = max(depth, min_depth)
        points[v, 0] = principal[b, 0] + fp * cx / safe
        points[v, 1] = principal[b, 1] - fp * cy / safe
        points[v, 2] = depth
    # -- z-buffer ----------------------------------------------------------------
    # The renderer's rules (render/kernels._zbuffer_kernel: near culling, pixel centres
    # at +0.5, perspective-correct depth, first face wins ties), written again here
    # rather than called: numba's on-disk cache does not notice edits to a function of
    # another module, so a shared helper could leave this kernel stale (numba 0.68: a
    # cached caller kept running an edited helper's old code).
    # tests/test_pose_objective.py::test_fast_paths_equal_the_dense_formula holds the
    # two to the same result.
    zbuf = np.full(n_pix, np.inf)
    p2f = np.full(n_pix, -1, dtype=np.int64)
    for f in range(face_start[b], face_end[b]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        x0, y0, z0 = points[i0, 0], points[i0, 1], points[i0, 2]
        x1, y1, z1 = points[i1, 0], points[i1, 1], points[i1, 2]
        x2, y2, z2 = points[i2, 0], points[i2, 1], points[i2, 2]
        if z0 < znear or z1 < znear or z2 < znear:
            continue
        area = (x2 - x0) * (y1 - y0) - (y2 - y0) * (x1 - x0)
        if area == 0.0 or not math.isfinite(area):
            continue
        jmin = max(0, int(math.ceil(min(x0, x1, x2) - 0.5)))
        jmax = min(width - 1, int(math.floor(max(x0, x1, x2) - 0.5)))
        imin = max(0, int(math.ceil(min(y0, y1, y2) - 0.5)))
        imax = min(height - 1, int(math.floor(max(y0, y1, y2) - 0.5)))
        if jmin > jmax or imin > imax:
            continue
        inv_area = 1.0 / area
        for i in range(imin, imax + 1):
            py = i + 0.5
            for j in range(jmin, jmax + 1):
                px = j + 0.5
                w0 = ((px - x1) * (y2 - y1) - (py - y1) * (x2 - x1)) * inv_area
                w1 = ((px - x2) * (y0 - y2) - (py - y2) * (x0 - x2)) * inv_area
                w2 = ((px - x0) * (y1 - y0) - (py - y0) * (x1 - x0)) * inv_area
                if w0 >= 0.0 and w1 >= 0.0 and w2 >= 0.0:
                    z = 1.0 / (w0 / z0 + w1 / z1 + w2 / z2)
                    n = i * width + j
                    if z < zbuf[n]:
                        zbuf[n] = z
                        p2f[n] = f
    # -- scores and gradient at the covered pixels ---------------------------------
    s = sim_index[b]
    total = 0.0
    grad = np.zeros((V, 3)) if want_grad else np.zeros((1, 3))
    for n in range(n_pix):
        f = p2f[n]
        if want_maps:
            out_face[b, n] = f
            out_obj[b, n] = 0.0
        if f < 0:
            continue
        i = n // width
        py = i + 0.5
        px = n - i * width + 0.5
        c0, c1, c2 = faces[f, 0], faces[f, 1], faces[f, 2]
        x0, y0, z0 = points[c0, 0], points[c0, 1], points[c0, 2]
        x1, y1, z1 = points[c1, 0], points[c1, 1], points[c1, 2]
        x2, y2, z2 = points[c2, 0], points[c2, 1], points[c2, 2]
        inv_area = 1.0 / ((x2 - x0) * (y1 - y0) - (y2 - y0) * (x1 - x0))
        w0 = ((px - x1) * (y2 - y1) - (py - y1) * (x2 - x1)) * inv_area
        w1 = ((px - x2) * (y0 - y2) - (py - y2) * (x0 - x2)) * inv_area
        w2 = ((px - x0) * (y1 - y0) - (py - y0) * (x1 - x0)) * inv_area
        q0, q1, q2 = w0 / z0, w1 / z1, w2 / z2
        Q = q0 + q1 + q2
        g0, g1, g2 = sim[s, c0, n], sim[s, c1, n], sim[s, c2, n]
        s_obj = (q0 * g0 + q1 * g1 + q2 * g2) / Q
        if want_maps:
            out_obj[b, n] = s_obj
        total += _covered_term(s_obj, s_clu[s, n], base[s, n], use_clutter)
        # the term's slope in s_obj is 1, and 0 where clutter wins (no gradient there)
        active = s_obj - s_clu[s, n] > 0.0 if use_clutter else True
        if not (want_grad and active):
            continue
        # s_obj = sum_k q_k g_k / Q with q_k = w_k / z_k and w_k = e_k / area, e_k the
        # edge function opposite corner k: ds/dw_k = u_k, ds/dz_k = -u_k w_k / z_k.
        u0 = (g0 - s_obj) / (Q * z0)
        u1 = (g1 - s_obj) / (Q * z1)
        u2 = (g2 - s_obj) / (Q * z2)
        U = u0 * w0 + u1 * w1 + u2 * w2
        # d e_k for e = (px - ax)(by - ay) - (py - ay)(bx - ax), a = corner k+1, b = k+2:
        # de/dax = py - by, de/day = bx - px, de/dbx = ay - py, de/dby = px - ax;
        # then minus U * d area, area = (x2 - x0)(y1 - y0) - (y2 - y0)(x1 - x0).
        grad[c0, 0] += (u1 * (y2 - py) + u2 * (py - y1) - U * (y2 - y1)) * inv_area
        grad[c0, 1] += (u1 * (px - x2) + u2 * (x1 - px) - U * (x1 - x2)) * inv_area
        grad[c0, 2] -= u0 * w0 / z0
        grad[c1, 0] += (u0 * (py - y2) + u2 * (y0 - py) - U * (y0 - y2)) * inv_area
        grad[c1, 1] += (u0 * (x2 - px) + u2 * (px - x0) - U * (x2 - x0)) * inv_area
        grad[c1, 2] -= u1 * w1 / z1
        grad[c2, 0] += (u0 * (y1 - py) + u1 * (py - y0) - U * (y1 - y0)) * inv_area
        grad[c2, 1] += (u0 * (px - x1) + u1 * (x0 - px) - U * (x0 - x1)) * inv_area
        grad[c2, 2] -= u2 * w2 / z2
    out_sum[b] = total
    if not want_grad:
        return
    # -- chain rule through the projection to R, t and the principal point ----------
    gR = np.zeros((3, 3))
    gt = np.zeros(3)
    gpx = 0.0
    gpy = 0.0
    for v in range(V):
        gx, gy, gz = grad[v, 0], grad[v, 1], grad[v, 2]
        if gx == 0.0 and gy == 0.0 and gz == 0.0:
            continue
        depth = points[v, 2]
        if depth < min_depth:
            continue  # clamped depth: never part of a drawn face (znear > min_depth)
        cx, cy = cam[v, 0], cam[v, 1]
        gcx = gx * fp / depth
        gcy = -gy * fp / depth
        # d x / d depth = -fp cx / depth^2, d y / d depth = fp cy / depth^2; depth = -cz
        gcz = -(gz - gx * fp * cx / (depth * depth) + gy * fp * cy / (depth * depth))
        X, Y, Z = vertices[m, v, 0], vertices[m, v, 1], vertices[m, v, 2]
        gR[0, 0] += gcx * X
        gR[0, 1] += gcx * Y
        gR[0, 2] += gcx * Z
        gR[1, 0] += gcy * X
        gR[1, 1] += gcy * Y
        gR[1, 2] += gcy * Z
        gR[2, 0] += gcz * X
        gR[2, 1] += gcz * Y
        gR[2, 2] += gcz * Z
        gt[0] += gcx
        gt[1] += gcy
        gt[2] += gcz
        gpx += gx
        gpy += gy
    for r in range(3):
        out_grad_t[b, r] = gt[r]
        for c in range(3):
            out_grad_R[b, r, c] = gR[r, c]
    out_grad_principal[b, 0] = gpx
    out_grad_principal[b, 1] = gpy


@numba.njit(nogil=True, cache=True)
def objective_kernel(
    start,
    stop,
    vertices,
    num_vertices,
    mesh_index,
    R,
    t,
    principal,
    focal_pixels,
    faces,
    face_start,
    face_end,
    height,
    width,
    znear,
    min_depth,
    sim,
    s_clu,
    base,
    sim_index,
    use_clutter,
    want_grad,
    want_maps,
    out_sum,
    out_grad_R,
    out_grad_t,
    out_grad_principal,
    out_face,
    out_obj,
):
    """Elements ``start:stop`` (see the module docstring; the other arguments are
    :func:`_objective_element`'s, shapes and meanings there); releases the GIL, so threads
    can run disjoint ranges at once (:func:`run_in_threads`)."""
    for b in range(start, stop):
        _objective_element(
            b,
            vertices,
            num_vertices,
            mesh_index,
            R,
            t,
            principal,
            focal_pixels,
            faces,
            face_start,
            face_end,
            height,
            width,
            znear,
            min_depth,
            sim,
            s_clu,
            base,
            sim_index,
            use_clutter,
            want_grad,
            want_maps,
            out_sum,
            out_grad_R,
            out_grad_t,
            out_grad_principal,
            out_face,
            out_obj,
        )


@numba.njit(cache=True)
def _grid_element(
    e,
    pose_index,  # (Q,) int64: the pre-rendered pose of each covered-pixel entry
    canvas_i,  # (Q,) int64 covered pixel's row on the canvas (entries sorted by pixel, so a
    canvas_j,  # (Q,) int64   pixel's sim column is reused) and its column
    corners,  # (Q, 3) int64 vertex ids
    bary,  # (Q, 3) float32
    offset,  # (E, 2) int64: map pixel (i, j) of element e is canvas pixel (i, j) + offset[e]
    height,
    width,  # the feature map's size
    sim,  # (S, Vmax, H*W) float32
    s_clu,  # (S, H*W) float32
    base,  # (S, H*W) float32
    rows,  # (E,) int64: sim rows to score
    use_clutter,
    out,  # (E, G) float64: S of every element at every pre-rendered pose
):
    """Element ``e`` at every pre-rendered pose, cut from the canvas at its offset."""
    G = out.shape[1]
    s = rows[e]
    oi, oj = offset[e, 0], offset[e, 1]
    acc = np.zeros(G)
    for q in range(canvas_i.shape[0]):
        i = canvas_i[q] - oi
        j = canvas_j[q] - oj
        if i < 0 or i >= height or j < 0 or j >= width:
            continue
        n = i * width + j
        s_obj = (
            bary[q, 0] * sim[s, corners[q, 0], n]
            + bary[q, 1] * sim[s, corners[q, 1], n]
            + bary[q, 2] * sim[s, corners[q, 2], n]
        )
        acc[pose_index[q]] += _covered_term(s_obj, s_clu[s, n], base[s, n], use_clutter)
    for g in range(G):
        out[e, g] = acc[g]


@numba.njit(nogil=True, cache=True)
def grid_scores_kernel(
    start,
    stop,
    pose_index,
    canvas_i,
    canvas_j,
    corners,
    bary,
    offset,
    height,
    width,
    sim,
    s_clu,
    base,
    rows,
    use_clutter,
    out,
):
    """Elements ``start:stop`` at every pre-rendered pose (GIL released); the other
    arguments are :func:`_grid_element`'s, shapes and meanings there."""
    for e in range(start, stop):
        _grid_element(
            e,
            pose_index,
            canvas_i,
            canvas_j,
            corners,
            bary,
            offset,
            height,
            width,
            sim,
            s_clu,
            base,
            rows,
            use_clutter,
            out,
        )


@numba.njit(cache=True)
def _mul3(a, b, out):
    """``out = a @ b`` for 3 x 3 arrays (plain loops compile much faster than matmul)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@numba.njit(cache=True)
def _rot(axis, c, s, derivative, out):
    """Rz (``axis`` 2) or Rx (``axis`` 0) of the angle with cosine c and sine s, or its
    derivative with respect to the angle, written into ``out``."""
    for i in range(3):
        for j in range(3):
            out[i, j] = 0.0
    i, j = (0, 1) if axis == 2 else (1, 2)
    if derivative:
        out[i, i], out[i, j], out[j, i], out[j, j] = -s, -c, c, -s
    else:
        out[i, i], out[i, j], out[j, i], out[j, j] = c, -s, s, c
        k = 2 if axis == 2 else 0
        out[k, k] = 1.0


@numba.njit(cache=True)
def _rotations(azimuth, elevation, theta, R, dR_da, dR_de, dR_dt):
    """``R = Rz(theta) Rx(e - pi/2) Rz(-a)`` and its derivatives, written into 3 x 3 arrays."""
    ca, sa = math.cos(-azimuth), math.sin(-azimuth)
    cb, sb = math.cos(elevation - 0.5 * math.pi), math.sin(elevation - 0.5 * math.pi)
    ct, st = math.cos(theta), math.sin(theta)
    rz_t, rx_b, rz_g = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    d, left = np.empty((3, 3)), np.empty((3, 3))
    _rot(2, ct, st, False, rz_t)
    _rot(0, cb, sb, False, rx_b)
    _rot(2, ca, sa, False, rz_g)
    _mul3(rz_t, rx_b, left)
    _mul3(left, rz_g, R)
    _rot(2, ca, sa, True, d)
    _mul3(left, d, dR_da)
    for i in range(3):
        for j in range(3):
            dR_da[i, j] = -dR_da[i, j]  # d(-a)/da = -1
    _rot(2, ct, st, True, d)
    _mul3(d, rx_b, left)
    _mul3(left, rz_g, dR_dt)
    _rot(0, cb, sb, True, d)
    _mul3(rz_t, d, left)
    _mul3(left, rz_g, dR_de)


@numba.njit(cache=True)
def _refine_element(
    b,
    params,  # (B, P) float64: camera centre C / f (3), theta[, shift (2) in feature cells]; updated in place
    base_principal,  # (B, 2) float64 principal point in feature pixels before the shift
    distance_scale,  # (B,) float64: the crop focal f; the camera centre is f * params[b, :3]
    steps,
    lr,
    lr_decay,
    lr_decay_every,
    beta1,
    beta2,
    eps,
    grad_scale,  # dL/dS = -1 / N
    vertices,
    num_vertices,
    mesh_index,
    R,
    t,
    principal,
    focal_pixels,
    faces,
    face_start,
    face_end,
    height,
    width,
    znear,
    min_depth,
    sim,
    s_clu,
    base,
    sim_index,
    use_clutter,
    out_sum,
    out_grad_R,
    out_grad_t,
    out_grad_principal,
    out_face,
    out_obj,
):
    P = params.shape[1]
    m = np.zeros(P)
    v = np.zeros(P)
    grad = np.zeros(P)
    Rm = np.empty((3, 3))
    dR_da = np.empty((3, 3))
    dR_de = np.empty((3, 3))
    dR_dt = np.empty((3, 3))
    for step in range(steps):
        x, y, z, theta = params[b, 0], params[b, 1], params[b, 2], params[b, 3]
        r2 = x * x + y * y
        h = math.sqrt(r2)
        d = math.sqrt(r2 + z * z)  # the distance at focal 1
        azimuth = math.atan2(x, -y)
        elevation = math.atan2(z, h)
        _rotations(azimuth, elevation, theta, Rm, dR_da, dR_de, dR_dt)
        for i in range(3):
            for j in range(3):
                R[b, i, j] = Rm[i, j]
        t[b, 0] = 0.0
        t[b, 1] = 0.0
        t[b, 2] = -d * distance_scale[b]
        principal[b, 0] = base_principal[b, 0] + (params[b, 4] if P > 4 else 0.0)
        principal[b, 1] = base_principal[b, 1] + (params[b, 5] if P > 4 else 0.0)
        _objective_element(
            b,
            vertices,
            num_vertices,
            mesh_index,
            R,
            t,
            principal,
            focal_pixels,
            faces,
            face_start,
            face_end,
            height,
            width,
            znear,
            min_depth,
            sim,
            s_clu,
            base,
            sim_index,
            use_clutter,
            True,
            False,
            out_sum,
            out_grad_R,
            out_grad_t,
            out_grad_principal,
            out_face,
            out_obj,
        )
        # chain rule to the parameters: dS/d(a, e, theta) = <dS/dR, dR/d(a, e, theta)>,
        # dS/dd = -f dS/dt_z; a = atan2(x, -y), e = atan2(z, |xy|), d = |C| give
        # da/dx = -y/r2, da/dy = x/r2, de/dz = h/d2, de/dh = -z/d2 (dh/dx = x/h), dd/dC = C/d
        g_a = 0.0
        g_e = 0.0
        g_t = 0.0
        for i in range(3):
            for j in range(3):
                g = out_grad_R[b, i, j]
                g_a += g * dR_da[i, j]
                g_e += g * dR_de[i, j]
                g_t += g * dR_dt[i, j]
        g_d = -out_grad_t[b, 2] * distance_scale[b]
        d2 = d * d
        grad[0] = g_a * (-y / r2) + g_e * (-z / d2) * (x / h) + g_d * x / d
        grad[1] = g_a * (x / r2) + g_e * (-z / d2) * (y / h) + g_d * y / d
        grad[2] = g_e * (h / d2) + g_d * z / d
        grad[3] = g_t
        if P > 4:
            grad[4] = out_grad_principal[b, 0]
            grad[5] = out_grad_principal[b, 1]
        finite = True
        for k in range(P):
            grad[k] *= grad_scale
            if not math.isfinite(grad[k]):
                finite = False
        if not finite:
            continue  # a degenerate camera stops moving (its pose, so its gradient, stays)
        # Adam (torch.optim.Adam's rule), learning rate lr * lr_decay ** (step // every)
        rate = lr * lr_decay ** (step // lr_decay_every)
        bias1 = 1.0 - beta1 ** (step + 1)
        bias2 = 1.0 - beta2 ** (step + 1)
        for k in range(P):
            m[k] = beta1 * m[k] + (1.0 - beta1) * grad[k]
            v[k] = beta2 * v[k] + (1.0 - beta2) * grad[k] * grad[k]
            params[b, k] -= (rate / bias1) * m[k] / (math.sqrt(v[k] / bias2) + eps)


@numba.njit(nogil=True, cache=True)
def refine_kernel(
    start,
    stop,
    params,
    base_principal,
    distance_scale,
    steps,
    lr,
    lr_decay,
    lr_decay_every,
    beta1,
    beta2,
    eps,
    grad_scale,
    vertices,
    num_vertices,
    mesh_index,
    R,
    t,
    principal,
    focal_pixels,
    faces,
    face_start,
    face_end,
    height,
    width,
    znear,
    min_depth,
    sim,
    s_clu,
    base,
    sim_index,
    use_clutter,
    out_sum,
    out_grad_R,
    out_grad_t,
    out_grad_principal,
    out_face,
    out_obj,
):
    """The whole Adam refinement of elements ``start:stop`` (GIL released)."""
    for b in range(start, stop):
        _refine_element(
            b,
            params,
            base_principal,
            distance_scale,
            steps,
            lr,
            lr_decay,
            lr_decay_every,
            beta1,
            beta2,
            eps,
            grad_scale,
            vertices,
            num_vertices,
            mesh_index,
            R,
            t,
            principal,
            focal_pixels,
            faces,
            face_start,
            face_end,
            height,
            width,
            znear,
            min_depth,
            sim,
            s_clu,
            base,
            sim_index,
            use_clutter,
            out_sum,
            out_grad_R,
            out_grad_t,
            out_grad_principal,
            out_face,
            out_obj,
        )


_POOL: dict[int, ThreadPoolExecutor] = {}


def run_in_threads(kernel, count: int, *args, chunks_per_thread: int = 4) -> None:
    """``kernel(start, stop, *args)`` over ``0:count`` in disjoint ranges on threads.

    Elements never share output rows, so the ranges can run at once. Up to
    :func:`~nemopose.render.threads.kernel_threads` threads (torch's count); a few ranges
    per thread even out elements of different cost.
    """
    threads = max(1, min(kernel_threads(), count))
    if threads == 1:
        kernel(0, count, *args)
        return
    pool = _POOL.get(threads)
    if pool is None:
        pool = _POOL[threads] = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="nemopose-pose")
    parts = min(count, threads * chunks_per_thread)
    bounds = [count * k // parts for k in range(parts + 1)]
    futures = [pool.submit(kernel, bounds[k], bounds[k + 1], *args) for k in range(parts)]
    for future in futures:
        future.result()
