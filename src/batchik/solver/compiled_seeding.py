"""Compiled (numba) twins of the tree seeding of :mod:`batchik.solver.seeding`, for robots on the CPU.

:func:`batchik.solver.seeding.tree_library_seeds` and :func:`~batchik.solver.seeding.align_base` on
torch spend their time on ``(B * S, ...)`` tensors: the frames' FK of every seed, a batched 3 x 3 SVD
per seed (the floating base's Kabsch fit), the ``(B, M)`` library distances and their ``topk``.
Here one pass per target (:func:`in_slices`: slices of targets on the solve's threads) does the same
in float64 scalar code. Talos floating, 10,000 targets at the defaults (6 seeds, a library of 1,024),
one thread, a shared 2-core host at load ~6: ``make_seeds`` 0.75 s against 1.6 s for the torch rule
(1,000 targets: 0.09 against 0.26 s), the same picks but for near ties (2 targets in 10,000), the
same success.

* :func:`nearest_into`: the ``k`` library poses nearest to a target pose (the distance of
  ``seeding._pose_distances``, evaluated exactly rather than as a float32 matrix product: a near tie
  may rank the other way), shared with the single-frame search ``seeding._nearest_by_component``;
* :func:`frames_at_origin`: the end frames with the base at the origin (``kinematics.frame_states``'
  pass over the tree, on the float64 constants);
* :func:`kabsch_into`: ``align_base``'s fit, ``max tr(R H)`` over rotations, solved as Horn's
  quaternion eigenproblem (a 4 x 4 symmetric Jacobi iteration: the SVD's answer, the same maximiser,
  without numba's LAPACK SVD, ~5 us a call);
* :func:`tree_library_kernel`, :func:`place_bases_kernel`, :func:`frames_kernel`: the passes the
  seeding calls (``tests/test_compiled_seeding.py`` holds them equal to the torch rule and to
  Pinocchio).

Nothing here imports the rest of the solver (``seeding`` imports this module): the robot's arrays
come from :func:`host_tree`.
"""

from __future__ import annotations

import math
import weakref
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from numba import njit

from ..lie import quat_log_jit

__all__ = ["chain_values_jit", "turn_about_z_jit", "host_tree", "in_slices", "SLICE_ROWS", "nearest_into",
           "frames_at_origin", "kabsch_into", "frames_kernel", "place_bases_kernel", "tree_library_kernel"]

SLICE_ROWS = 512
"""Targets below which a pass runs in the calling thread alone, and the least a thread takes at a
time (a slice: one kernel call, its work arrays allocated once)."""


class HostTree:
    """A tree robot's FK constants as the kernels read them (float64, contiguous): ``arrays = (F
    (n_chain + F, 4, 4), parents, frame parents, prismatic flags, chain_map, chain_offset)``, whether
    the variables are the chain joints (``identity``), and ``nb`` (6 with a floating base's
    coordinates, else 0)."""

    __slots__ = ("arrays", "identity", "nb", "__weakref__")

    def __init__(self, robot):
        src = robot.source or robot  # the float64 CPU originals
        c = src.constants
        self.arrays = (
            np.ascontiguousarray(c.frames.detach().double().cpu().numpy()),
            np.array(c.parents, dtype=np.int64), np.array(c.frame_parents, dtype=np.int64),
            np.array(c.prismatic_flags, dtype=np.bool_),
            np.ascontiguousarray(src.chain_map.detach().double().cpu().numpy()),
            np.ascontiguousarray(src.chain_offset.detach().double().cpu().numpy()),
        )
        self.identity = not robot.locked and not robot.mimic
        self.nb = 6 if robot.base_coordinates else 0


_TREES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def host_tree(robot) -> HostTree:
    """:class:`HostTree` of ``robot`` (a solver robot), built once per robot."""
    t = _TREES.get(robot)
    if t is None:
        t = _TREES[robot] = HostTree(robot)
    return t


def in_slices(kernel, rows: int, *args) -> None:
    """``kernel(*args, b0, b1)`` over the rows ``[0, rows)``: in the calling thread below
    ``2 * SLICE_ROWS`` rows or on one torch thread, else in slices of at least ``SLICE_ROWS`` rows
    taken in turn by ``torch.get_num_threads()`` threads (the solve's: ``solve()`` has set them).

    Why threads of the caller's and not ``numba.prange``: the kernels release the GIL (``nogil``), so
    threads run them side by side without numba's threading layer, whose OpenMP pool resets torch's
    thread count and whose workqueue pool aborts on calls from two threads at once; the rows are
    independent, so the answer does not depend on the slicing. Four slices a thread: a core taken
    by another process holds up a quarter of a thread's share, not half the pass."""
    # (a few rows, a one-target solve's: not even the thread count read)
    n = 1 if rows < 2 * SLICE_ROWS else min(torch.get_num_threads(), rows // SLICE_ROWS)
    if n <= 1:
        kernel(*args, 0, rows)
        return
    size = max(SLICE_ROWS, -(-rows // (4 * n)))
    bounds = [(b, min(rows, b + size)) for b in range(0, rows, size)]
    with ThreadPoolExecutor(max_workers=n) as pool:
        for f in [pool.submit(kernel, *args, b0, b1) for b0, b1 in bounds]:
            f.result()


@njit(cache=True, nogil=True)
def nearest_into(x, y, z, r, p_l, r_l, k, s2, d, best, idx):
    """The ``k`` library poses nearest to the target at ``(x, y, z)``, rotation flattened ``r (9,)``,
    nearest first, into ``idx[:k]``, and their distances ``|dp|^2 + s2 (3 - tr(R_t^T R_l))`` into
    ``best[:k]``: library positions ``p_l (3, M)`` and flattened rotations ``r_l (9, M)`` by component
    (each distance pass a vector loop over the library: Talos' library of 1,024, twice as fast as a
    pass over rows that adds the rotation term only where the position term alone is near enough);
    ``d (M,)``: work. The k nearest are kept sorted by insertion (no sort of the row); among equal
    distances the first entry first."""
    M = p_l.shape[1]
    if k == 0:
        return
    if s2 != 0.0:
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8]
        for m in range(M):
            dx, dy, dz = p_l[0, m] - x, p_l[1, m] - y, p_l[2, m] - z
            tr = (r0 * r_l[0, m] + r1 * r_l[1, m] + r2 * r_l[2, m] + r3 * r_l[3, m] + r4 * r_l[4, m]
                  + r5 * r_l[5, m] + r6 * r_l[6, m] + r7 * r_l[7, m] + r8 * r_l[8, m])
            d[m] = dx * dx + dy * dy + dz * dz + s2 * (3.0 - tr)
    else:
        for m in range(M):
            dx, dy, dz = p_l[0, m] - x, p_l[1, m] - y, p_l[2, m] - z
            d[m] = dx * dx + dy * dy + dz * dz
    n = 0
    worst = np.inf
    for m in range(M):
        dm = d[m]
        if dm >= worst:
            continue
        j = n if n < k else k - 1
        while j > 0 and best[j - 1] > dm:
            best[j] = best[j - 1]
            idx[j] = idx[j - 1]
            j -= 1
        best[j] = dm
        idx[j] = m
        if n < k:
            n += 1
        if n == k:
            worst = best[k - 1]


@njit(cache=True, nogil=True, inline="always")
def chain_values_jit(x, nb, cmap, coff, identity, qc):
    """``qc = cmap x[nb:] + coff``: the chain joints ``qc (nc,)`` of the variables ``x`` past a floating
    base's ``nb`` coordinates (a locked or mimic joint folded in; ``identity``: ``qc = x[nb:]``), for
    every compiled FK of a chain or tree."""
    if identity:
        for i in range(qc.shape[0]):
            qc[i] = x[nb + i]
        return
    for i in range(qc.shape[0]):
        s = coff[i]
        for j in range(cmap.shape[1]):
            s += cmap[i, j] * x[nb + j]
        qc[i] = s


@njit(cache=True, nogil=True, inline="always")
def turn_about_z_jit(SR, i, angle):
    """``SR[i] <- SR[i] Rz(angle)``: a revolute joint's segment ``SR (nc, 3, 3)`` turned by its angle
    about its local z, in place (every compiled FK of a tree)."""
    c, s = math.cos(angle), math.sin(angle)
    for r in range(3):
        xa, ya = SR[i, r, 0], SR[i, r, 1]
        SR[i, r, 0] = c * xa + s * ya
        SR[i, r, 1] = c * ya - s * xa


@njit(cache=True, nogil=True)
def frames_at_origin(tree, identity, nb, x, qc, SR, Sp, FR, Fp):
    """Every end frame ``FR (F, 3, 3)``, ``Fp (F, 3)`` at the joints of the variables ``x (n,)`` with
    the base at the origin (a floating base's coordinates ``x[:nb]`` unread), in one pass over the
    tree (``kinematics.tree_segments``' products: a joint's segment ``F_i`` after its parent's, then
    its rotation about, or translation along, local z); ``qc``, ``SR``, ``Sp``: work."""
    F, parents, fparents, prismatic, cmap, coff = tree
    nc = parents.shape[0]
    chain_values_jit(x, nb, cmap, coff, identity, qc)
    for i in range(nc + fparents.shape[0]):
        par = parents[i] if i < nc else fparents[i - nc]
        for r in range(3):
            if par < 0:  # the base's frame: the identity
                c0, c1, c2, v = F[i, r, 0], F[i, r, 1], F[i, r, 2], F[i, r, 3]
            else:
                a0, a1, a2 = SR[par, r, 0], SR[par, r, 1], SR[par, r, 2]
                v = Sp[par, r] + a0 * F[i, 0, 3] + a1 * F[i, 1, 3] + a2 * F[i, 2, 3]
                c0 = a0 * F[i, 0, 0] + a1 * F[i, 1, 0] + a2 * F[i, 2, 0]
                c1 = a0 * F[i, 0, 1] + a1 * F[i, 1, 1] + a2 * F[i, 2, 1]
                c2 = a0 * F[i, 0, 2] + a1 * F[i, 1, 2] + a2 * F[i, 2, 2]
            if i >= nc:
                f = i - nc
                Fp[f, r], FR[f, r, 0], FR[f, r, 1], FR[f, r, 2] = v, c0, c1, c2
            elif prismatic[i]:
                SR[i, r, 0], SR[i, r, 1], SR[i, r, 2], Sp[i, r] = c0, c1, c2, v + qc[i] * c2
            else:
                SR[i, r, 0], SR[i, r, 1], SR[i, r, 2], Sp[i, r] = c0, c1, c2, v
        if i < nc and not prismatic[i]:
            turn_about_z_jit(SR, i, qc[i])


@njit(cache=True, nogil=True)
def _max_eigenvector(N, V, out):
    """The unit eigenvector of the symmetric ``N (4, 4)`` (overwritten) of its largest eigenvalue,
    into ``out (4,)``: cyclic Jacobi rotations until the off-diagonal part is below ``1e-16`` of the
    matrix (``V (4, 4)``: work, the accumulated rotations)."""
    for i in range(4):
        for j in range(4):
            V[i, j] = 1.0 if i == j else 0.0
    scale = 0.0
    for i in range(4):
        for j in range(4):
            scale += N[i, j] * N[i, j]
    for _ in range(50):
        off = 0.0
        for p in range(3):
            for q in range(p + 1, 4):
                off += N[p, q] * N[p, q]
        if off <= 1e-32 * scale or off == 0.0:
            break
        for p in range(3):
            for q in range(p + 1, 4):
                apq = N[p, q]
                if apq == 0.0:
                    continue
                theta = (N[q, q] - N[p, p]) / (2.0 * apq)
                if abs(theta) > 1e150:
                    t = 0.5 / theta
                else:
                    t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                    if theta < 0.0:
                        t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for r in range(4):
                    if r != p and r != q:
                        arp, arq = N[r, p], N[r, q]
                        N[r, p] = N[p, r] = c * arp - s * arq
                        N[r, q] = N[q, r] = s * arp + c * arq
                N[p, p] -= t * apq
                N[q, q] += t * apq
                N[p, q] = N[q, p] = 0.0
                for r in range(4):
                    vrp, vrq = V[r, p], V[r, q]
                    V[r, p] = c * vrp - s * vrq
                    V[r, q] = s * vrp + c * vrq
    top = 0
    for i in range(1, 4):
        if N[i, i] > N[top, top]:
            top = i
    n = 0.0
    for i in range(4):
        n += V[i, top] * V[i, top]
    n = math.sqrt(n)
    for i in range(4):
        out[i] = V[i, top] / n


@njit(cache=True, nogil=True)
def kabsch_into(FR, Fp, Rt, pt, w, judge, a, H, N, V, qv, R, t):
    """``align_base``'s fit of one seed: the rotation ``R (3, 3)`` and position ``t (3,)`` minimising
    ``sum_f w_f |R c_f + t - p_f|^2 + a sum_f w_f judge_f |R R_f - R_t,f|^2`` (frames ``FR (F, 3, 3)``,
    ``Fp (F, 3)`` with the base at the origin; targets ``Rt (F, 3, 3)``, ``pt (F, 3)``; weights ``w
    (F,)``, the mask). ``t = p_bar - R c_bar`` and ``R`` maximises ``tr(R H)``, ``H = sum w (c - c_bar)
    (p - p_bar)^T + a sum w judge R_f R_t,f^T``: Horn's quaternion of the largest eigenvalue of his
    symmetric 4 x 4 matrix of ``H``, the answer of the SVD (``V diag(1, 1, det) U^T``) when it is unique.
    Returns the quaternion's rotation vector (``lie.so3_log``'s series, angle in [0, pi]); ``H``, ``N``,
    ``V``, ``qv (4,)``: work."""
    nf = Fp.shape[0]
    ws = 0.0
    cb0 = cb1 = cb2 = tb0 = tb1 = tb2 = 0.0
    for f in range(nf):
        wf = w[f]
        ws += wf
        cb0 += wf * Fp[f, 0]
        cb1 += wf * Fp[f, 1]
        cb2 += wf * Fp[f, 2]
        tb0 += wf * pt[f, 0]
        tb1 += wf * pt[f, 1]
        tb2 += wf * pt[f, 2]
    ws = max(ws, 1e-12)
    cb0, cb1, cb2, tb0, tb1, tb2 = cb0 / ws, cb1 / ws, cb2 / ws, tb0 / ws, tb1 / ws, tb2 / ws
    for i in range(3):
        for j in range(3):
            H[i, j] = 0.0
    for f in range(nf):
        wf = w[f]
        if wf == 0.0:
            continue
        c0, c1, c2 = Fp[f, 0] - cb0, Fp[f, 1] - cb1, Fp[f, 2] - cb2
        d0, d1, d2 = pt[f, 0] - tb0, pt[f, 1] - tb1, pt[f, 2] - tb2
        H[0, 0] += wf * c0 * d0
        H[0, 1] += wf * c0 * d1
        H[0, 2] += wf * c0 * d2
        H[1, 0] += wf * c1 * d0
        H[1, 1] += wf * c1 * d1
        H[1, 2] += wf * c1 * d2
        H[2, 0] += wf * c2 * d0
        H[2, 1] += wf * c2 * d1
        H[2, 2] += wf * c2 * d2
        if judge[f]:
            aw = a * wf
            for i in range(3):
                for j in range(3):
                    H[i, j] += aw * (FR[f, i, 0] * Rt[f, j, 0] + FR[f, i, 1] * Rt[f, j, 1] + FR[f, i, 2] * Rt[f, j, 2])
    # Horn (1987): tr(R(q) H) = q^T N q for the unit quaternion q = (w, x, y, z) of R.
    sxx, sxy, sxz = H[0, 0], H[0, 1], H[0, 2]
    syx, syy, syz = H[1, 0], H[1, 1], H[1, 2]
    szx, szy, szz = H[2, 0], H[2, 1], H[2, 2]
    N[0, 0], N[0, 1], N[0, 2], N[0, 3] = sxx + syy + szz, syz - szy, szx - sxz, sxy - syx
    N[1, 1], N[1, 2], N[1, 3] = sxx - syy - szz, sxy + syx, szx + sxz
    N[2, 2], N[2, 3] = -sxx + syy - szz, syz + szy
    N[3, 3] = -sxx - syy + szz
    N[1, 0], N[2, 0], N[3, 0], N[2, 1], N[3, 1], N[3, 2] = N[0, 1], N[0, 2], N[0, 3], N[1, 2], N[1, 3], N[2, 3]
    _max_eigenvector(N, V, qv)
    qw, qx, qy, qz = qv[0], qv[1], qv[2], qv[3]
    if qw < 0.0:
        qw, qx, qy, qz = -qw, -qx, -qy, -qz
    R[0, 0] = 1.0 - 2.0 * (qy * qy + qz * qz)
    R[0, 1] = 2.0 * (qx * qy - qz * qw)
    R[0, 2] = 2.0 * (qx * qz + qy * qw)
    R[1, 0] = 2.0 * (qx * qy + qz * qw)
    R[1, 1] = 1.0 - 2.0 * (qx * qx + qz * qz)
    R[1, 2] = 2.0 * (qy * qz - qx * qw)
    R[2, 0] = 2.0 * (qx * qz - qy * qw)
    R[2, 1] = 2.0 * (qy * qz + qx * qw)
    R[2, 2] = 1.0 - 2.0 * (qx * qx + qy * qy)
    t[0] = tb0 - (R[0, 0] * cb0 + R[0, 1] * cb1 + R[0, 2] * cb2)
    t[1] = tb1 - (R[1, 0] * cb0 + R[1, 1] * cb1 + R[1, 2] * cb2)
    t[2] = tb2 - (R[2, 0] * cb0 + R[2, 1] * cb1 + R[2, 2] * cb2)
    return quat_log_jit(qx, qy, qz, qw)


@njit(cache=True, nogil=True)
def _work(tree, n):
    F, parents = tree[0], tree[1]
    nc = parents.shape[0]
    nf = F.shape[0] - nc
    return (np.empty(n), np.empty(nc), np.empty((nc, 3, 3)), np.empty((nc, 3)), np.empty((nf, 3, 3)),
            np.empty((nf, 3)), np.empty((3, 3)), np.empty((4, 4)), np.empty((4, 4)), np.empty(4))


@njit(cache=True, nogil=True)
def _place(tree, identity, x, Rt, pt, w, judge, a, wk, R, t):
    """``x (n,)`` (float64, in place): the floating base's coordinates that lay its frames onto the
    targets, the fit's ``R``, ``t`` kept (``wk``: :func:`_work`'s arrays)."""
    _, qc, SR, Sp, FR, Fp, H, N, V, qv = wk
    frames_at_origin(tree, identity, 6, x, qc, SR, Sp, FR, Fp)
    w0, w1, w2 = kabsch_into(FR, Fp, Rt, pt, w, judge, a, H, N, V, qv, R, t)
    x[0], x[1], x[2], x[3], x[4], x[5] = t[0], t[1], t[2], w0, w1, w2


@njit(cache=True, nogil=True)
def frames_kernel(tree, identity, nb, x):
    """The end frames ``R (N, F, 3, 3)``, ``p (N, F, 3)`` of the variables ``x (N, n)`` (float64),
    the base at the origin (:func:`frames_at_origin`)."""
    N, n = x.shape
    nf = tree[0].shape[0] - tree[1].shape[0]
    R_out, p_out = np.empty((N, nf, 3, 3)), np.empty((N, nf, 3))
    _, qc, SR, Sp, FR, Fp, _, _, _, _ = _work(tree, n)
    for s in range(N):
        frames_at_origin(tree, identity, nb, x[s], qc, SR, Sp, FR, Fp)
        R_out[s] = FR
        p_out[s] = Fp
    return R_out, p_out


@njit(cache=True, nogil=True)
def place_bases_kernel(tree, identity, Rt, pt, w, judge, a, seeds, slots, b0, b1):
    """``align_base`` of the seeds ``seeds[b, s]`` for ``b`` in ``[b0, b1)``, ``s`` in ``slots``
    (``seeds (B, S, n)`` in its dtype, in place: their base coordinates, from their joints and target
    ``b``'s ``Rt (B, F, 3, 3)``, ``pt (B, F, 3)``, weights ``w (B, F)``; ``judge (F,)`` the frames
    whose rotation is fitted, with weight ``a``)."""
    n = seeds.shape[2]
    if b1 > b0:
        wk = _work(tree, n)
        x = wk[0]
        R, t = np.empty((3, 3)), np.empty(3)
        for b in range(b0, b1):
            for s in slots:
                for j in range(n):
                    x[j] = seeds[b, s, j]
                _place(tree, identity, x, Rt[b], pt[b], w[b], judge, a, wk, R, t)
                for j in range(6):
                    seeds[b, s, j] = x[j]


@njit(cache=True, nogil=True)
def tree_library_kernel(tree, identity, nb, lib, p_l, r_l, s2, users, n_users, mid, Rt, pt, w, judge, a, out, b0, b1):
    """``seeding.tree_library_seeds``' composition, into ``out (B, k, n)`` (in its dtype): per target
    ``b`` in ``[b0, b1)`` (``Rt (B, F, 3, 3)``, ``pt (B, F, 3)``, mask weights ``w (B, F)``) and frame ``f``, the ``k``
    library entries (``lib (M, n)``, frame poses ``p_l (F, 3, M)``, ``r_l (F, 9, M)`` with the base at
    the origin) nearest the target seen from the base (:func:`nearest_into`, rotation weight ``s2[f]``;
    a masked frame's distances inf); seed ``j``'s variable ``v`` from the ``j``-th pick of the frame,
    among those it moves (``users[v, :n_users[v]]``), nearest its target (the first on a tie), the rest
    from frame 0's pick. A floating base (``nb = 6``) is fitted (:func:`kabsch_into`) first at ``mid
    (n,)``, then at the first composed seed, then at each seed of a second composition."""
    _, k, n = out.shape
    nf, M = p_l.shape[0], p_l.shape[2]
    rounds = 2 if nb else 1
    if b1 > b0 and k > 0:
        wk = _work(tree, n)
        x = wk[0]
        R, t = np.empty((3, 3)), np.empty(3)
        picks, dists = np.empty((nf, k), dtype=np.int64), np.empty((nf, k))
        dp2, rtb = np.empty(M), np.empty(9)
        for b in range(b0, b1):
            if nb:
                for j in range(n):
                    x[j] = mid[j]
                _place(tree, identity, x, Rt[b], pt[b], w[b], judge, a, wk, R, t)
            for rnd in range(rounds):
                for f in range(nf):
                    if nb:  # the target seen from the base: R^T (p - t), R^T R_t
                        d0, d1, d2 = pt[b, f, 0] - t[0], pt[b, f, 1] - t[1], pt[b, f, 2] - t[2]
                        px = R[0, 0] * d0 + R[1, 0] * d1 + R[2, 0] * d2
                        py = R[0, 1] * d0 + R[1, 1] * d1 + R[2, 1] * d2
                        pz = R[0, 2] * d0 + R[1, 2] * d1 + R[2, 2] * d2
                        for i in range(3):
                            for j in range(3):
                                rtb[3 * i + j] = (R[0, i] * Rt[b, f, 0, j] + R[1, i] * Rt[b, f, 1, j]
                                                  + R[2, i] * Rt[b, f, 2, j])
                    else:
                        px, py, pz = pt[b, f, 0], pt[b, f, 1], pt[b, f, 2]
                        for i in range(3):
                            for j in range(3):
                                rtb[3 * i + j] = Rt[b, f, i, j]
                    nearest_into(px, py, pz, rtb, p_l[f], r_l[f], k, s2[f], dp2, dists[f], picks[f])
                    if w[b, f] == 0.0:  # a frame without a target picks nothing (its picks still fill ties)
                        for j in range(k):
                            dists[f, j] = np.inf
                last = rnd == rounds - 1
                for j in range(k if last else 1):  # (the first composition places the next round's base)
                    row = picks[0, j]
                    for v in range(n):
                        x[v] = lib[row, v]
                    for v in range(nb, n):
                        u = n_users[v]
                        if u == 0:
                            continue
                        f = users[v, 0]
                        for i in range(1, u):
                            g = users[v, i]
                            if dists[g, j] < dists[f, j]:
                                f = g
                        x[v] = lib[picks[f, j], v]
                    if nb:
                        _place(tree, identity, x, Rt[b], pt[b], w[b], judge, a, wk, R, t)
                    if last:
                        for v in range(n):
                            out[b, j, v] = x[v]
