"""The collision task compiled (numba): :class:`batchik.tasks.collision.CollisionTask`'s hinge rows
and their exact Jacobians at one configuration of a tree's compiled kernel
(:mod:`batchik.solver.compiled`), so that a tree's collision pass iterates in one compiled function
as its frame task does.

The rows are the torch task's (see its module docstring): one candidate per checked link pair (the
deepest of its sphere pairs, ``h = max(0, -d)``) and per (link, obstacle) (``h = max(0, margin -
d)``, obstacles that allow the link skipped, links no variable moves skipped), a pair whose
bounding spheres are clear skipped without looking at its spheres; the residual is the
``residual_rows`` largest ``weight * h`` with the Jacobians ``-weight * grad_d . (J_a - J_b)``
(``J_b = 0`` for an obstacle), the cost ``weight^2 sum h^2`` over every row and the depth the
largest ``h``. Every obstacle is a rounded box (:class:`~batchik.collision.WorldTensors`), whose
exact signed distance and unit gradient are :func:`batchik.collision.distance.world_distances`'.

The arrays travel as two tuples built once per task (:func:`collision_arrays`): ``geo`` (spheres,
links, pairs, the joints above every segment) and ``wld`` (the world's rows); the segment frames
are the tree kernel's state (``Rb``, ``pb``: the base's segment 0; ``SR[k - 1]``, ``Sp[k - 1]``:
segment ``k``; ``Z``, ``O``: the joints' axes and origins).
"""

from __future__ import annotations

import math
import weakref

import numpy as np
import torch
from numba import njit

from .step import cap_step_jit, damped_solve_jit, hold_pushed_joints_jit

__all__ = ["collision_arrays", "collision_rows_jit", "collision_jacobian_jit", "point_jacobian_jit", "held_step_jit"]

_GEOMETRY: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def collision_arrays(robot, task) -> tuple[tuple, tuple, np.ndarray, int]:
    """``(geo, wld, world_row (N,), m)`` of a :class:`~batchik.tasks.collision.CollisionTask` of the
    solver robot ``robot`` (float64, contiguous; ``m`` its ``residual_rows``). The spheres are the
    float64 model's (not the task's working dtype)."""
    from ..kinematics import segment_ancestors
    from ..tasks.collision import SphereGeometry

    key = task.model
    per = _GEOMETRY.get(key)
    if per is None:
        per = _GEOMETRY[key] = {}
    if task.self_collision not in per:
        g = SphereGeometry.of(task.model, task.self_collision)
        anc = segment_ancestors(robot.source or robot).cpu().numpy()
        width = max(1, int(anc.sum(1).max()))
        sanc = np.full((anc.shape[0], width), -1, dtype=np.int64)
        scnt = np.zeros(anc.shape[0], dtype=np.int64)
        for k in range(anc.shape[0]):
            js = np.nonzero(anc[k])[0]
            sanc[k, : len(js)], scnt[k] = js, len(js)

        def a(t, dtype=None):
            return np.ascontiguousarray(t.cpu().numpy() if isinstance(t, torch.Tensor) else t, dtype=dtype)

        per[task.self_collision] = (
            a(g.segment, np.int64), a(g.centers, np.float64), a(g.radii, np.float64),
            a(g.link_segment, np.int64), a(g.link_center, np.float64), a(g.link_radius, np.float64),
            a(g.link_spheres, np.int64), a(g.link_valid.sum(1), np.int64), a(g.link_moves, np.bool_),
            a(g.pair_a, np.int64), a(g.pair_b, np.int64), sanc, scnt,
        ), g.link_names
    geo, link_names = per[task.self_collision]
    L = geo[3].shape[0]
    if task.world is None:
        wld = (np.zeros((1, 0, 3, 3)), np.zeros((1, 0, 3)), np.zeros((1, 0, 3)), np.zeros((1, 0)),
               np.zeros((1, 0), dtype=np.bool_), np.zeros((1, L, 0), dtype=np.bool_))
    else:
        w = task.world.tensors(torch.float64, "cpu")
        allowed = task.allowed
        M = w.n_obstacles
        allowed = (np.zeros((w.rows, L, M), dtype=np.bool_) if allowed is None
                   else np.ascontiguousarray(allowed.cpu().numpy(), dtype=np.bool_))
        wld = tuple(np.ascontiguousarray(t.cpu().numpy()) for t in (w.rotations, w.positions, w.half_sizes,
                                                                      w.roundings, w.present)) + (allowed,)
    rows = np.ascontiguousarray(task.world_rows64(), dtype=np.int64)
    return geo, wld, rows, int(task.residual_rows)


@njit(cache=True, nogil=True, inline="always")
def _place(Rb, pb, SR, Sp, k, C, c, out, i):
    """``out[i] = S_k C[c]``: a point ``C[c] (3,)`` of segment ``k``'s frame in the world. (Inlined,
    and on indices rather than views: numba counts each view and each array passed to a call on its
    owner, and the placement of every sphere at every evaluation was most of the self-collision rows'
    time.)"""
    c0, c1, c2 = C[c, 0], C[c, 1], C[c, 2]
    if k == 0:
        for r in range(3):
            out[i, r] = pb[r] + Rb[r, 0] * c0 + Rb[r, 1] * c1 + Rb[r, 2] * c2
    else:
        j = k - 1
        for r in range(3):
            out[i, r] = Sp[j, r] + SR[j, r, 0] * c0 + SR[j, r, 1] * c1 + SR[j, r, 2] * c2


@njit(cache=True, nogil=True, inline="always")
def _box_distance(rot, pos, half, rho, x0, x1, x2, g):
    """Signed distance [m] of the point ``x`` to the rounded box (``rot (3, 3)`` box to world,
    centre ``pos``, half edges ``half``, rounding ``rho``), its unit gradient into ``g (3,)``: outside
    the inner box the offset from its nearest point, inside it the first nearest face's normal.
    (Scalars only: it runs for every sphere near an obstacle, and two small arrays a call were most
    of its time.)"""
    c0, c1, c2 = x0 - pos[0], x1 - pos[1], x2 - pos[2]
    p0 = rot[0, 0] * c0 + rot[1, 0] * c1 + rot[2, 0] * c2
    p1 = rot[0, 1] * c0 + rot[1, 1] * c1 + rot[2, 1] * c2
    p2 = rot[0, 2] * c0 + rot[1, 2] * c1 + rot[2, 2] * c2
    e0 = p0 - min(max(p0, -half[0]), half[0])
    e1 = p1 - min(max(p1, -half[1]), half[1])
    e2 = p2 - min(max(p2, -half[2]), half[2])
    n = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    if n > 0.0:
        for r in range(3):
            g[r] = (rot[r, 0] * e0 + rot[r, 1] * e1 + rot[r, 2] * e2) / n
        return n - rho
    axis, depth, pa = 0, abs(p0) - half[0], p0
    v = abs(p1) - half[1]
    if v > depth:
        axis, depth, pa = 1, v, p1
    v = abs(p2) - half[2]
    if v > depth:
        axis, depth, pa = 2, v, p2
    s = 1.0 if pa >= 0 else -1.0
    for r in range(3):
        g[r] = s * rot[r, axis]
    return depth - rho


@njit(cache=True, nogil=True)
def _keep_row(h, a, b, g0, g1, g2, is_self, count, topv, topa, topb, topg, tops):
    """Row ``h`` into the ``m`` largest kept so far (``count`` of them); returns the new count."""
    m = topv.shape[0]
    if m == 0:
        return count
    k = count
    if count == m:
        k = 0
        for i in range(1, m):
            if topv[i] < topv[k]:
                k = i
        if h <= topv[k]:
            return count
    else:
        count += 1
    topv[k], topa[k], topb[k], tops[k] = h, a, b, is_self
    topg[k, 0], topg[k, 1], topg[k, 2] = g0, g1, g2
    return count


@njit(cache=True, nogil=True)
def collision_rows_jit(geo, wld, row, margin, Rb, pb, SR, Sp, X, BC, topv, topa, topb, topg, tops):
    """The collision rows at the segment frames (``Rb``, ``pb``, ``SR``, ``Sp``): sphere centres into
    ``X (K, 3)``, bounding-sphere centres into ``BC (L, 3)``, the ``m`` deepest rows' hinges ``topv``,
    spheres ``topa``, ``topb`` (``topb = topa`` for an obstacle), ``dd/dx_a`` ``topg (m, 3)`` and
    whether each is robot-robot ``tops``. Returns ``(sum h^2, largest h, rows kept)``."""
    seg, cen, rad, lseg, lcen, lrad, lsph, lcnt, lmoves, pa, pbi = (geo[0], geo[1], geo[2], geo[3], geo[4], geo[5],
                                                                    geo[6], geo[7], geo[8], geo[9], geo[10])
    rot, pos, half, rho, present, allowed = wld
    K, L = cen.shape[0], lcen.shape[0]
    for i in range(K):
        _place(Rb, pb, SR, Sp, seg[i], cen, i, X, i)
    for i in range(L):
        _place(Rb, pb, SR, Sp, lseg[i], lcen, i, BC, i)
    sq, depth, count = 0.0, 0.0, 0
    g = np.empty(3)
    near = np.empty(lsph.shape[1], dtype=np.int64)
    for t in range(pa.shape[0]):
        la, lb = pa[t], pbi[t]
        d0, d1, d2 = BC[la, 0] - BC[lb, 0], BC[la, 1] - BC[lb, 1], BC[la, 2] - BC[lb, 2]
        # (Squared distances against squared sums of radii: the same tests, without a square root
        # for the many sphere pairs that are clear; only the overlapping ones make a row.)
        ra = lrad[la] + lrad[lb]
        if d0 * d0 + d1 * d1 + d2 * d2 >= ra * ra:
            continue
        # Only spheres near the other link's bounding sphere can touch its spheres (they lie in it).
        nn = 0
        for v in range(lcnt[lb]):
            j = lsph[lb, v]
            e0, e1, e2 = X[j, 0] - BC[la, 0], X[j, 1] - BC[la, 1], X[j, 2] - BC[la, 2]
            rj = rad[j] + lrad[la]
            if e0 * e0 + e1 * e1 + e2 * e2 < rj * rj:
                near[nn] = j
                nn += 1
        best, ba, bb = 0.0, -1, -1  # (only a negative distance makes a row)
        for u in range(lcnt[la] if nn else 0):
            i = lsph[la, u]
            e0, e1, e2 = X[i, 0] - BC[lb, 0], X[i, 1] - BC[lb, 1], X[i, 2] - BC[lb, 2]
            ri = rad[i] + lrad[lb]
            if e0 * e0 + e1 * e1 + e2 * e2 >= ri * ri:
                continue
            for v in range(nn):
                j = near[v]
                f0, f1, f2 = X[i, 0] - X[j, 0], X[i, 1] - X[j, 1], X[i, 2] - X[j, 2]
                f2s, rr = f0 * f0 + f1 * f1 + f2 * f2, rad[i] + rad[j] + best
                if f2s >= rr * rr:  # (rr > 0: the pair is no deeper than the deepest so far)
                    continue
                d = math.sqrt(f2s) - rad[i] - rad[j]
                if d < best:
                    best, ba, bb = d, i, j
        if best < 0.0:
            h = -best
            f0, f1, f2 = X[ba, 0] - X[bb, 0], X[ba, 1] - X[bb, 1], X[ba, 2] - X[bb, 2]
            n = max(math.sqrt(f0 * f0 + f1 * f1 + f2 * f2), 1e-12)
            sq += h * h
            depth = max(depth, h)
            count = _keep_row(h, ba, bb, f0 / n, f1 / n, f2 / n, True, count, topv, topa, topb, topg, tops)
    M = rot.shape[1]
    for li in range(L):
        if not lmoves[li]:
            continue
        for mo in range(M):
            if not present[row, mo] or allowed[row, li, mo]:
                continue
            bR, bp, bh, br = rot[row, mo], pos[row, mo], half[row, mo], rho[row, mo]  # (the views once)
            if _box_distance(bR, bp, bh, br, BC[li, 0], BC[li, 1], BC[li, 2], g) - lrad[li] >= margin:
                continue
            best, ba, b0, b1, b2 = math.inf, -1, 0.0, 0.0, 0.0
            for u in range(lcnt[li]):
                i = lsph[li, u]
                d = _box_distance(bR, bp, bh, br, X[i, 0], X[i, 1], X[i, 2], g) - rad[i]
                if d < best:
                    best, ba, b0, b1, b2 = d, i, g[0], g[1], g[2]
            h = margin - best
            if h > 0.0:
                sq += h * h
                depth = max(depth, h)
                count = _keep_row(h, ba, ba, b0, b1, b2, False, count, topv, topa, topb, topg, tops)
    if sq != sq:  # a diverged configuration is not clear
        sq, depth = math.inf, math.inf
    return sq, depth, count


@njit(cache=True, nogil=True)
def point_jacobian_jit(prismatic, cmap, identity, nb, sanc, scnt, k, x0, x1, x2, pb, Z, O, Jl, J):
    """``J (3, n)``: the world velocity of the point ``x`` fixed to segment ``k`` per unit rate of
    every variable (a floating base's six first: its position, then its rotation vector through
    ``Jl``, the left Jacobian ``J_l(w)``)."""
    n = J.shape[1]
    for r in range(3):
        for j in range(n):
            J[r, j] = 0.0
    if nb:
        d0, d1, d2 = x0 - pb[0], x1 - pb[1], x2 - pb[2]
        for c in range(3):
            J[c, c] = 1.0
            j0, j1, j2 = Jl[0, c], Jl[1, c], Jl[2, c]
            J[0, 3 + c] = j1 * d2 - j2 * d1
            J[1, 3 + c] = j2 * d0 - j0 * d2
            J[2, 3 + c] = j0 * d1 - j1 * d0
    for t in range(scnt[k]):
        jt = sanc[k, t]
        z0, z1, z2 = Z[0, jt], Z[1, jt], Z[2, jt]
        if prismatic[jt]:
            c0, c1, c2 = z0, z1, z2
        else:
            a0, a1, a2 = x0 - O[0, jt], x1 - O[1, jt], x2 - O[2, jt]
            c0, c1, c2 = z1 * a2 - z2 * a1, z2 * a0 - z0 * a2, z0 * a1 - z1 * a0
        if identity:
            J[0, nb + jt] += c0
            J[1, nb + jt] += c1
            J[2, nb + jt] += c2
        else:
            for v in range(cmap.shape[1]):
                w = cmap[jt, v]
                if w != 0.0:
                    J[0, nb + v] += w * c0
                    J[1, nb + v] += w * c1
                    J[2, nb + v] += w * c2


@njit(cache=True, nogil=True)
def collision_jacobian_jit(geo, prismatic, cmap, identity, nb, pb, Z, O, Jl, X, topa, topb, topg, tops, count,
                           weight, Jc, Ja, Jb):
    """The kept rows' Jacobians ``Jc (m, n)``: ``-weight * grad . (J_a - J_b)`` (``J_b = 0`` for an
    obstacle), rows past ``count`` zero; ``Ja``, ``Jb`` ``(3, n)`` work arrays."""
    seg, sanc, scnt = geo[0], geo[11], geo[12]
    m, n = Jc.shape
    for r in range(m):
        for j in range(n):
            Jc[r, j] = 0.0
        if r >= count:
            continue
        a = topa[r]
        point_jacobian_jit(prismatic, cmap, identity, nb, sanc, scnt, seg[a], X[a, 0], X[a, 1], X[a, 2], pb, Z, O,
                           Jl, Ja)
        if tops[r]:
            b = topb[r]
            point_jacobian_jit(prismatic, cmap, identity, nb, sanc, scnt, seg[b], X[b, 0], X[b, 1], X[b, 2], pb, Z,
                               O, Jl, Jb)
        g0, g1, g2 = topg[r, 0], topg[r, 1], topg[r, 2]
        for j in range(n):
            va0, va1, va2 = Ja[0, j], Ja[1, j], Ja[2, j]
            if tops[r]:
                va0 -= Jb[0, j]
                va1 -= Jb[1, j]
                va2 -= Jb[2, j]
            Jc[r, j] = -weight * (g0 * va0 + g1 * va1 + g2 * va2)


@njit(cache=True, nogil=True)
def held_step_jit(Je, e, d, q, lo, hi, max_step, free, dq, A, x):
    """The damped step of the stacked system ``Je (m, n)``, ``e (m,)`` with ``batchik.tasks.held_step``'s
    one round (a joint on a limit that the step pushes outwards held, the step solved again without
    it), capped at ``max_step``; returns ``max |dq|`` before the cap (NaN: not finite)."""
    n = q.shape[0]
    for j in range(n):
        free[j] = True
    damped_solve_jit(Je, e, Je.shape[0], d, free, dq, A, x)
    if hold_pushed_joints_jit(q, lo, hi, dq, free):
        damped_solve_jit(Je, e, Je.shape[0], d, free, dq, A, x)
    return cap_step_jit(dq, max_step)
