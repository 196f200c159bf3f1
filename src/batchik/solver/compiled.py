"""Levenberg-Marquardt compiled whole (numba): the ``engine="compiled"`` path of ``solve()``.

The batched torch LM (``batchik.solver.lm``) spends ~150-250 small torch operations on an iteration
whatever the batch, and the per-target Pinocchio LM (``batchik.solver.pinocchio_lm``) a few Python
and C++ calls per problem. Here one compiled function runs a target's whole solve, iteration after
iteration, on scalars and 6 x 7 arrays: chain FK and the LOCAL_WORLD_ALIGNED Jacobian (the chain as
``robot.constants`` holds it, every joint axis on local z, locked and mimic joints folded through
``robot.chain_map`` / ``chain_offset``), the frame task's residual, the damped step, and the
stopping and restart rules; the targets run in parallel (``numba.prange``) on the solve's threads.

The iteration is the per-target Pinocchio LM's (:func:`batchik.solver.pinocchio_lm._run_seed`) and
so the batched LM's: the residual of :class:`~batchik.tasks.frame.PoseTask` (``W log6(oMdes^-1
oMf)``, its Jacobian ``W Jlog6 J_local``, :func:`batchik.lie.se3_log_blocks`' formulas and series)
or :class:`~batchik.tasks.frame.PositionTask` (``w_p (p - p_t)``, ``w_p Jv``); the step of
:func:`batchik.tasks.held_step` with one round (the smaller damped normal system, Cholesky written
out; a joint on a limit that the step pushes outwards held and the step solved again without it),
capped at ``max_step`` per joint and clipped into the limits; damping ``lambda |e|^2 + 1e-10``,
``lambda`` /3 on an accepted trial (one that lowers ``|e|^2``) and x4 on a rejected one; a seed
stops when it meets the tolerances x ``CONVERGE_MARGIN`` and is polished (``|e| <= 1e-13``,
``refine_iters`` spent or a step rejected), or stalls (5 iterations without 0.1% progress, ``lambda
> max_damping``, a non-finite error, ``attempt_iters`` with ``restarts``): ``batchik.solver.step``'s
rules, their compiled twins called from the kernel. A target runs its seeds
one after the other, then random restarts while it is unsolved (``restarts``), until it has spent
``S x max_iters`` iterations; with ``stop_when_solved`` it stops at its first converged seed.

Restart draws: ``S`` per target drawn up front from the solve's generator
(:func:`batchik.solver.lm.restart_seeds`, so Sobol restarts stay Sobol), the rest uniform in the
sampling bounds from a SplitMix64 stream per target whose seed is drawn from the same generator:
the same generator gives the same answer whatever the threads.

The kernel works in float64 whatever the robot's dtype (scalar code: float32 would not be faster)
and its answers are polished already: the output is an :class:`~batchik.solver.lm.LMOutput` with
``polished=True``, which ``solve()`` judges with Pinocchio as the per-target engine's.

Not here (:func:`supports` is False, ``solve()`` takes the engine it would take otherwise): several
frames, a floating base, free-axis and bounds targets, collisions, costs.
"""

from __future__ import annotations

import math
import threading
import time
import weakref

import numba
import numpy as np
import torch
from numba import njit, prange

from ..robots import Robot
from ..tasks import FrameTask
from ..tasks.frame import PoseTask, PositionTask
from .config import SolveConfig
from .lm import LMOutput, restart_seeds
from .step import (MIN_DAMPING, MIN_ITERS_FOR_RESTART, cap_step_jit, clip_trial_jit, converge_tolerances,
                   held_joint_jit, next_damping_jit, next_patience_jit, polish_done_jit, stalled_jit, within_jit)

__all__ = ["compiled_lm", "supports", "chain_states", "lm_steps", "kernel_iteration_time"]

_POSE, _POSITION = 0, 1  # the task kinds the kernel knows
_CHUNK = 8  # targets a thread takes at a time: a hard target costs 100x an easy one, static halves would idle a core
_LOCK = threading.Lock()  # numba's workqueue layer aborts on concurrent parallel calls; the others only share cores


def supports(robot: Robot, task: FrameTask) -> bool:
    """Whether the compiled engine solves ``task`` on ``robot``: a single-frame serial chain on a fixed
    base, and a full-pose or position-only target."""
    return robot.serial and type(task) in (PoseTask, PositionTask)


class _Chain:
    """A robot's chain as the kernel reads it: float64 contiguous arrays, built once per robot."""

    __slots__ = ("F", "prismatic", "cmap", "coff", "identity", "lo", "hi", "slo", "sspan")

    def __init__(self, robot: Robot):
        src = robot.source or robot  # the float64 CPU originals
        self.F = np.ascontiguousarray(src.constants.frames.detach().double().cpu().numpy())  # (n_chain + 1, 4, 4)
        self.prismatic = np.array(src.constants.prismatic_flags, dtype=np.bool_)  # (n_chain,)
        self.identity = bool(robot.chain_is_identity)
        self.cmap = np.ascontiguousarray(src.chain_map.detach().double().cpu().numpy())  # (n_chain, dof)
        self.coff = np.ascontiguousarray(src.chain_offset.detach().double().cpu().numpy())  # (n_chain,)
        self.lo, self.hi = (np.ascontiguousarray(a) for a in robot.limits64)
        slo, shi = (t.detach().double().cpu().numpy() for t in src.sampling_bounds())
        self.slo, self.sspan = np.ascontiguousarray(slo), np.ascontiguousarray(shi - slo)


_CHAINS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _chain(robot: Robot) -> _Chain:
    c = _CHAINS.get(robot)
    if c is None:
        c = _CHAINS[robot] = _Chain(robot)
    return c


def _task_arrays(task: FrameTask):
    """``(kind, R_t (N, 3, 3), p_t (N, 3), w_p, w_r, judges rotation)`` of a supported task."""
    kind = _POSE if isinstance(task, PoseTask) else _POSITION
    Rt = np.ascontiguousarray(task.R.detach().double().cpu().numpy())
    pt = np.ascontiguousarray(task.p.detach().double().cpu().numpy())
    wr = float(task.rot_weight) if kind == _POSE else 0.0
    return kind, Rt, pt, float(task.pos_weight), wr, bool(task.judges_rotation)


class _threads:  # noqa: N801  (a context manager)
    """numba's threads set to the solve's torch threads (``SolveConfig.threads``, already applied by
    ``solve()``) for the kernel's duration, and the parallel chunk size; both restored after."""

    def __enter__(self):
        _LOCK.acquire()
        self.before = numba.get_num_threads()
        numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))
        self.chunk = numba.set_parallel_chunksize(_CHUNK)

    def __exit__(self, *exc):
        numba.set_parallel_chunksize(self.chunk)
        numba.set_num_threads(self.before)
        _LOCK.release()


def compiled_lm(robot: Robot, task64: FrameTask, seeds: np.ndarray, cfg: SolveConfig,
                generator: torch.Generator | None) -> LMOutput:
    """Solve ``task64``'s ``B`` targets (a :class:`PoseTask` or :class:`PositionTask`, :func:`supports`)
    from ``seeds (B, S, dof)`` (float64, inside the limits) in the compiled kernel (see the module's
    docstring). Returns the :class:`LMOutput` of the ``S`` seed slots, float64, ``polished``: a slot's
    ``q`` is the best its seeds reached (a slot no seed ran keeps its seed, ``converged`` False);
    restarts take the slots in turn (``from_seed`` False there). ``iterations (B,)``: the iterations
    the target ran."""
    chain = _chain(robot)
    kind, Rt, pt, wp, wr, judge_rot = _task_arrays(task64)
    seeds = np.ascontiguousarray(seeds, dtype=np.float64)
    B, S, dof = seeds.shape
    K = S if cfg.restarts else 0  # restart draws taken from the generator; past them the per-target streams
    pool = restart_seeds(robot, B * K, cfg, generator).double().cpu().numpy().reshape(B, K, dof)
    pool = np.ascontiguousarray(np.clip(pool, chain.lo, chain.hi))  # (a float32 draw may round past a limit)
    streams = torch.empty(B, dtype=torch.int64, device=generator.device if generator is not None else "cpu")
    streams = np.ascontiguousarray(streams.random_(-(1 << 63), None, generator=generator).cpu().numpy().view(np.uint64))
    out_q = seeds.copy()
    out_pe, out_re, out_score = (np.full((B, S), np.inf) for _ in range(3))
    out_conv = np.zeros((B, S), dtype=np.bool_)
    out_from_seed = np.ones((B, S), dtype=np.bool_)
    out_iters = np.zeros(B, dtype=np.int64)
    polish_iters = cfg.refine_iters if cfg.refine else 0
    ptol, rtol = converge_tolerances(cfg)
    with _threads():
        _solve_kernel(
            chain.F, chain.prismatic, chain.cmap, chain.coff, chain.identity, chain.lo, chain.hi, chain.slo,
            chain.sspan, kind, wp, wr, judge_rot, Rt, pt, seeds, pool, streams,
            cfg.max_iters, cfg.attempt_iters, cfg.restarts, cfg.stop_when_solved, cfg.init_damping, cfg.max_damping,
            cfg.max_step, ptol, rtol, cfg.pos_tol, cfg.rot_tol,
            polish_iters, out_q, out_pe, out_re, out_score, out_conv, out_from_seed, out_iters,
        )

    def out(x):
        return torch.from_numpy(x).to(robot.device)

    return LMOutput(q=out(out_q), pos_err=out(out_pe), rot_err=out(out_re), converged=out(out_conv),
                    iterations=out(out_iters), from_seed=out(out_from_seed), depth=out(np.zeros((B, S))),
                    polished=True)


# ----- what the tests and the benchmark ask of the kernel directly -----------------------------------


def chain_states(robot: Robot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The kernel's end frame ``R (N, 3, 3)``, ``p (N, 3)`` [m] and LOCAL_WORLD_ALIGNED Jacobian
    ``J (N, 6, dof)`` at ``q (N, dof)`` (float64), for the tests against Pinocchio."""
    c = _chain(robot)
    q = np.ascontiguousarray(q, dtype=np.float64)
    return _states_kernel(c.F, c.prismatic, c.cmap, c.coff, c.identity, q)


def lm_steps(robot: Robot, task64: FrameTask, q: np.ndarray, lam: np.ndarray, max_step: float) -> np.ndarray:
    """The kernel's LM step ``dq (N, dof)`` at ``q (N, dof)`` with ``lambda (N,)``: damping ``lambda
    |e|^2 + 1e-10``, held joints, the ``max_step`` cap (before the clip into the limits), for the
    tests against the batched LM's."""
    c = _chain(robot)
    kind, Rt, pt, wp, wr, _ = _task_arrays(task64)
    q = np.ascontiguousarray(q, dtype=np.float64)
    return _steps_kernel(c.F, c.prismatic, c.cmap, c.coff, c.identity, c.lo, c.hi, kind, wp, wr, Rt, pt, q,
                         np.ascontiguousarray(lam, dtype=np.float64), float(max_step))


def kernel_iteration_time(robot: Robot, task64: FrameTask, q: np.ndarray, repeats: int = 50) -> float:
    """[s] the kernel's time for one LM iteration (evaluation with the Jacobian, step, trial
    evaluation) of one problem, on one thread, from ``q (N, dof)``'s problems (the benchmark's
    "floor": what an iteration costs without any bookkeeping around it)."""
    c = _chain(robot)
    kind, Rt, pt, wp, wr, _ = _task_arrays(task64)
    q = np.ascontiguousarray(q, dtype=np.float64)
    _iterate_kernel(c.F, c.prismatic, c.cmap, c.coff, c.identity, c.lo, c.hi, kind, wp, wr, Rt, pt, q, 1)
    t0 = time.perf_counter()
    _iterate_kernel(c.F, c.prismatic, c.cmap, c.coff, c.identity, c.lo, c.hi, kind, wp, wr, Rt, pt, q, repeats)
    return (time.perf_counter() - t0) / (repeats * len(q))


# ----- the kernel ------------------------------------------------------------------------------------
# One evaluation's state lives in a few small arrays per target: R (3, 3), p (3,), the joint axes Z and
# origins O (3, n_chain) in base axes, the residual e (6,) and the log's Jacobian blocks A, D (3, 3).


@njit(cache=True, nogil=True)
def _chain_values(q, cmap, coff, identity, qc):
    """``qc = cmap q + coff`` (the chain joints of the variables ``q``)."""
    if identity:
        for i in range(q.shape[0]):
            qc[i] = q[i]
        return
    for i in range(cmap.shape[0]):
        s = coff[i]
        for j in range(cmap.shape[1]):
            s += cmap[i, j] * q[j]
        qc[i] = s


@njit(cache=True, nogil=True)
def _fk(F, prismatic, qc, R, p, Z, O):
    """End frame ``R``, ``p`` of ``T = F[0] M(qc_0) F[1] ... M(qc_{n-1}) F[n]`` (``M``: about / along
    local z), with each joint's axis ``Z[:, k]`` and origin ``O[:, k]`` in base axes."""
    for i in range(3):
        p[i] = F[0, i, 3]
        for j in range(3):
            R[i, j] = F[0, i, j]
    for k in range(qc.shape[0]):
        for i in range(3):
            Z[i, k] = R[i, 2]
            O[i, k] = p[i]
        if prismatic[k]:
            for i in range(3):
                p[i] += qc[k] * R[i, 2]
        else:
            c, s = math.cos(qc[k]), math.sin(qc[k])
            for i in range(3):
                x, y = R[i, 0], R[i, 1]
                R[i, 0] = c * x + s * y
                R[i, 1] = c * y - s * x
        for i in range(3):
            r0, r1, r2 = R[i, 0], R[i, 1], R[i, 2]
            p[i] += r0 * F[k + 1, 0, 3] + r1 * F[k + 1, 1, 3] + r2 * F[k + 1, 2, 3]
            for j in range(3):
                R[i, j] = r0 * F[k + 1, 0, j] + r1 * F[k + 1, 1, j] + r2 * F[k + 1, 2, j]


@njit(cache=True, nogil=True)
def _quaternion(M):
    """The unit quaternion ``(x, y, z, w)``, ``w >= 0``, of rotation ``M (3, 3)`` (Shepperd's method:
    the row of the symmetric 4 x 4 matrix with the largest diagonal, as :func:`batchik.lie.matrix_to_quat`)."""
    d0 = 1.0 + M[0, 0] - M[1, 1] - M[2, 2]
    d1 = 1.0 - M[0, 0] + M[1, 1] - M[2, 2]
    d2 = 1.0 - M[0, 0] - M[1, 1] + M[2, 2]
    d3 = 1.0 + M[0, 0] + M[1, 1] + M[2, 2]
    a, b, c = M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]  # 4 w (x, y, z)
    u, v, t = M[0, 1] + M[1, 0], M[0, 2] + M[2, 0], M[1, 2] + M[2, 1]  # 4 (xy, xz, yz)
    if d0 >= d1 and d0 >= d2 and d0 >= d3:
        x, y, z, w = d0, u, v, a
    elif d1 >= d2 and d1 >= d3:
        x, y, z, w = u, d1, t, b
    elif d2 >= d3:
        x, y, z, w = v, t, d2, c
    else:
        x, y, z, w = a, b, c, d3
    n = math.sqrt(x * x + y * y + z * z + w * w)
    n = max(n, 2.2250738585072014e-308)
    if w < 0:
        n = -n
    return x / n, y / n, z / n, w / n


@njit(cache=True, nogil=True)
def _log3(M):
    """The rotation vector of ``M (3, 3)`` (:func:`batchik.lie.so3_log`: through the quaternion)."""
    x, y, z, w = _quaternion(M)
    n2 = x * x + y * y + z * z
    if n2 < 1e-6:
        x2 = n2 / max(w * w, 1e-30)
        scale = 2.0 / max(w, 1e-30) * (1.0 - x2 / 3.0 + x2 * x2 / 5.0)
    else:
        n = math.sqrt(n2)
        scale = 2.0 * math.atan2(n, w) / n
    return scale * x, scale * y, scale * z


@njit(cache=True, nogil=True)
def _angle(Rt, R):
    """The rotation angle of ``Rt^T R`` [rad] (:func:`batchik.lie.rotation_angle`)."""
    M = np.empty((3, 3))  # (once per seed: its record)
    for i in range(3):
        for j in range(3):
            M[i, j] = Rt[0, i] * R[0, j] + Rt[1, i] * R[1, j] + Rt[2, i] * R[2, j]
    x, y, z, w = _quaternion(M)
    return 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), w)


@njit(cache=True, nogil=True)
def _residual(kind, wp, wr, Rt, pt, R, p, e, A, D):
    """The task's residual ``e`` at ``R``, ``p`` and, for a pose, the blocks ``A``, ``D`` of its log's
    Jacobian ``Jlog6 = [[A, D A], [0, A]]`` (:func:`batchik.lie.se3_log_blocks`); returns ``pos_err``
    ``|p - p_t|`` [m] and ``rot_err`` [rad] (a pose's ``|log3(R_t^T R)|``; -1 for a position, which
    does not need it until the end)."""
    d0, d1, d2 = p[0] - pt[0], p[1] - pt[1], p[2] - pt[2]
    pe = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    if kind == _POSITION:
        e[0], e[1], e[2] = wp * d0, wp * d1, wp * d2
        return pe, -1.0
    M = A  # R_t^T R (A's storage, written after the log)
    for i in range(3):
        for j in range(3):
            M[i, j] = Rt[0, i] * R[0, j] + Rt[1, i] * R[1, j] + Rt[2, i] * R[2, j]
    r0 = Rt[0, 0] * d0 + Rt[1, 0] * d1 + Rt[2, 0] * d2  # R_t^T (p - p_t)
    r1 = Rt[0, 1] * d0 + Rt[1, 1] * d1 + Rt[2, 1] * d2
    r2 = Rt[0, 2] * d0 + Rt[1, 2] * d1 + Rt[2, 2] * d2
    w0, w1, w2 = _log3(M)
    t2 = w0 * w0 + w1 * w1 + w2 * w2
    if t2 < 0.01:  # (0.1 rad)^2: batchik.lie's float64 series threshold
        beta = 1 / 12 + t2 * (1 / 720 + t2 * (1 / 30240 + t2 * (1 / 1209600 + t2 / 47900160)))
        dbeta = 1 / 360 + t2 * (1 / 7560 + t2 * (1 / 201600 + t2 * (1 / 5987520 + t2 * 691 / 130767436800)))
    else:
        th = math.sqrt(t2)
        s, c = math.sin(th), math.cos(th)
        beta = 1 / t2 - (1 + c) / (2 * th * s)
        dbeta = -2 / (t2 * t2) + 1 / (2 * t2 * (1 - c)) + (1 + c) / (2 * t2 * th * s)
    x0, x1, x2 = w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0  # w x r
    y0, y1, y2 = w1 * x2 - w2 * x1, w2 * x0 - w0 * x2, w0 * x1 - w1 * x0  # w x (w x r)
    e[0] = wp * (r0 - 0.5 * x0 + beta * y0)
    e[1] = wp * (r1 - 0.5 * x1 + beta * y1)
    e[2] = wp * (r2 - 0.5 * x2 + beta * y2)
    e[3], e[4], e[5] = wr * w0, wr * w1, wr * w2
    # A = I + K / 2 + beta K^2 (K = [w]x, K^2 = w w^T - t2 I)
    A[0, 0] = 1.0 + beta * (w0 * w0 - t2)
    A[1, 1] = 1.0 + beta * (w1 * w1 - t2)
    A[2, 2] = 1.0 + beta * (w2 * w2 - t2)
    A[0, 1] = -0.5 * w2 + beta * w0 * w1
    A[1, 0] = 0.5 * w2 + beta * w0 * w1
    A[0, 2] = 0.5 * w1 + beta * w0 * w2
    A[2, 0] = -0.5 * w1 + beta * w0 * w2
    A[1, 2] = -0.5 * w0 + beta * w1 * w2
    A[2, 1] = 0.5 * w0 + beta * w1 * w2
    # D = [r]x / 2 + u w^T + beta w r^T + beta (w.r) I, u = dbeta ((w.r) w - t2 r) - 2 beta r
    wr_ = w0 * r0 + w1 * r1 + w2 * r2
    u0 = dbeta * (wr_ * w0 - t2 * r0) - 2 * beta * r0
    u1 = dbeta * (wr_ * w1 - t2 * r1) - 2 * beta * r1
    u2 = dbeta * (wr_ * w2 - t2 * r2) - 2 * beta * r2
    D[0, 0] = u0 * w0 + beta * w0 * r0 + beta * wr_
    D[1, 1] = u1 * w1 + beta * w1 * r1 + beta * wr_
    D[2, 2] = u2 * w2 + beta * w2 * r2 + beta * wr_
    D[0, 1] = -0.5 * r2 + u0 * w1 + beta * w0 * r1
    D[0, 2] = 0.5 * r1 + u0 * w2 + beta * w0 * r2
    D[1, 0] = 0.5 * r2 + u1 * w0 + beta * w1 * r0
    D[1, 2] = -0.5 * r0 + u1 * w2 + beta * w1 * r2
    D[2, 0] = -0.5 * r1 + u2 * w0 + beta * w2 * r0
    D[2, 1] = 0.5 * r0 + u2 * w1 + beta * w2 * r1
    return pe, math.sqrt(t2)


@njit(cache=True, nogil=True)
def _lwa_jacobian(prismatic, cmap, identity, p, Z, O, Jc, J):
    """The end frame's LOCAL_WORLD_ALIGNED Jacobian ``J (6, dof)`` of the variables (``Jc (6,
    n_chain)``: the chain joints', folded through ``cmap``)."""
    nc = Z.shape[1]
    out = J if identity else Jc
    for k in range(nc):
        z0, z1, z2 = Z[0, k], Z[1, k], Z[2, k]
        if prismatic[k]:
            out[0, k], out[1, k], out[2, k] = z0, z1, z2
            out[3, k], out[4, k], out[5, k] = 0.0, 0.0, 0.0
        else:
            a0, a1, a2 = p[0] - O[0, k], p[1] - O[1, k], p[2] - O[2, k]
            out[0, k] = z1 * a2 - z2 * a1
            out[1, k] = z2 * a0 - z0 * a2
            out[2, k] = z0 * a1 - z1 * a0
            out[3, k], out[4, k], out[5, k] = z0, z1, z2
    if not identity:
        for r in range(6):
            for j in range(J.shape[1]):
                s = 0.0
                for k in range(nc):
                    s += Jc[r, k] * cmap[k, j]
                J[r, j] = s


@njit(cache=True, nogil=True)
def _task_jacobian(kind, wp, wr, R, A, D, J, Je):
    """``Je = W Jlog6 J_local`` (pose; ``J_local = diag(R^T, R^T) J``) or ``w_p Jv`` (position) from
    the LOCAL_WORLD_ALIGNED ``J (6, dof)``."""
    n = J.shape[1]
    if kind == _POSITION:
        for r in range(3):
            for j in range(n):
                Je[r, j] = wp * J[r, j]
        return
    # G = A R^T, as scalars (an array here would be allocated every iteration)
    g00 = A[0, 0] * R[0, 0] + A[0, 1] * R[0, 1] + A[0, 2] * R[0, 2]
    g01 = A[0, 0] * R[1, 0] + A[0, 1] * R[1, 1] + A[0, 2] * R[1, 2]
    g02 = A[0, 0] * R[2, 0] + A[0, 1] * R[2, 1] + A[0, 2] * R[2, 2]
    g10 = A[1, 0] * R[0, 0] + A[1, 1] * R[0, 1] + A[1, 2] * R[0, 2]
    g11 = A[1, 0] * R[1, 0] + A[1, 1] * R[1, 1] + A[1, 2] * R[1, 2]
    g12 = A[1, 0] * R[2, 0] + A[1, 1] * R[2, 1] + A[1, 2] * R[2, 2]
    g20 = A[2, 0] * R[0, 0] + A[2, 1] * R[0, 1] + A[2, 2] * R[0, 2]
    g21 = A[2, 0] * R[1, 0] + A[2, 1] * R[1, 1] + A[2, 2] * R[1, 2]
    g22 = A[2, 0] * R[2, 0] + A[2, 1] * R[2, 1] + A[2, 2] * R[2, 2]
    for j in range(n):
        v0, v1, v2 = J[0, j], J[1, j], J[2, j]
        a0, a1, a2 = J[3, j], J[4, j], J[5, j]
        c0 = g00 * a0 + g01 * a1 + g02 * a2
        c1 = g10 * a0 + g11 * a1 + g12 * a2
        c2 = g20 * a0 + g21 * a1 + g22 * a2
        Je[0, j] = wp * (g00 * v0 + g01 * v1 + g02 * v2 + D[0, 0] * c0 + D[0, 1] * c1 + D[0, 2] * c2)
        Je[1, j] = wp * (g10 * v0 + g11 * v1 + g12 * v2 + D[1, 0] * c0 + D[1, 1] * c1 + D[1, 2] * c2)
        Je[2, j] = wp * (g20 * v0 + g21 * v1 + g22 * v2 + D[2, 0] * c0 + D[2, 1] * c1 + D[2, 2] * c2)
        Je[3, j], Je[4, j], Je[5, j] = wr * c0, wr * c1, wr * c2


@njit(cache=True, nogil=True)
def _damped_solve(Je, e, m, d, free, dq, A, x):
    """``dq (n,)`` minimising ``|e + Je dq|^2 + d |dq|^2`` over the joints ``free`` (the others 0):
    the smaller normal system, ``Je Je^T + d I`` (m x m) when ``n >= m`` else ``Je^T Je + d I``,
    by Cholesky (a pivot that is not positive clamped to the smallest normal number, as
    :func:`batchik.tasks.linalg.spd_solve`)."""
    n = Je.shape[1]
    row_form = n >= m
    k = m if row_form else n
    if row_form:
        for i in range(m):
            for c in range(i + 1):
                s = 0.0
                for j in range(n):
                    if free[j]:
                        s += Je[i, j] * Je[c, j]
                A[i, c] = s
            A[i, i] += d
            x[i] = e[i]
    else:
        for i in range(n):
            for c in range(i + 1):
                s = 0.0
                if free[i] and free[c]:
                    for r in range(m):
                        s += Je[r, i] * Je[r, c]
                A[i, c] = s
            A[i, i] += d
            s = 0.0
            if free[i]:
                for r in range(m):
                    s += Je[r, i] * e[r]
            x[i] = s
    for j in range(k):  # A = L L^T in place (lower triangle), L[j, j] kept as its inverse
        s = A[j, j]
        for c in range(j):
            s -= A[j, c] * A[j, c]
        inv = 1.0 / math.sqrt(max(s, 2.2250738585072014e-308))
        A[j, j] = inv
        for i in range(j + 1, k):
            s = A[i, j]
            for c in range(j):
                s -= A[i, c] * A[j, c]
            A[i, j] = s * inv
    for i in range(k):  # L y = b
        s = x[i]
        for c in range(i):
            s -= A[i, c] * x[c]
        x[i] = s * A[i, i]
    for i in range(k - 1, -1, -1):  # L^T x = y
        s = x[i]
        for c in range(i + 1, k):
            s -= A[c, i] * x[c]
        x[i] = s * A[i, i]
    if row_form:
        for j in range(n):
            s = 0.0
            if free[j]:
                for i in range(m):
                    s += Je[i, j] * x[i]
            dq[j] = -s
    else:
        for j in range(n):
            dq[j] = -x[j]


@njit(cache=True, nogil=True)
def _held_step(Je, e, m, d, q, lo, hi, max_step, free, dq, A, x):
    """:func:`batchik.tasks.held_step` with one round (its held-joint rule, compiled), then the
    ``max_step`` cap (:func:`batchik.solver.step.cap_step_jit`); returns ``max |dq|`` before the cap
    (NaN for a step that is not finite)."""
    n = q.shape[0]
    for j in range(n):
        free[j] = True
    _damped_solve(Je, e, m, d, free, dq, A, x)
    held = False
    for j in range(n):
        if held_joint_jit(q[j], lo[j], hi[j], dq[j]):
            free[j] = False
            held = True
    if held:
        _damped_solve(Je, e, m, d, free, dq, A, x)
    return cap_step_jit(dq, max_step)


@njit(cache=True, nogil=True)
def _evaluate(F, prismatic, cmap, coff, identity, kind, wp, wr, Rt, pt, q, qc, R, p, Z, O, e, A, D):
    """FK (with the joint axes) and the residual at ``q``: returns ``(cost |e|^2, pos_err, rot_err)``."""
    _chain_values(q, cmap, coff, identity, qc)
    _fk(F, prismatic, qc, R, p, Z, O)
    pe, re = _residual(kind, wp, wr, Rt, pt, R, p, e, A, D)
    m = 6 if kind == _POSE else 3
    cost = 0.0
    for i in range(m):
        cost += e[i] * e[i]
    if cost != cost:
        cost = math.inf
    return cost, pe, re


@njit(cache=True, nogil=True)
def _run_seed(F, prismatic, cmap, coff, identity, lo, hi, kind, wp, wr, judge_rot, Rt, pt, q, budget, first,
              attempt_iters, restarts, init_damping, max_damping, max_step, ptol, rtol, polish_iters,
              qt, qc, R, p, Z, O, e, A, D, Rb, pb, Zb, Ob, eb, Ab, Db, Jc, J, Je, free, dq, Ms, xs):
    """One seed's LM on one target from ``q`` (updated in place): returns ``(pos_err, rot_err,
    converged, iterations)`` (:func:`batchik.solver.pinocchio_lm._run_seed`'s loop: the same stops)."""
    m = 6 if kind == _POSE else 3
    n = q.shape[0]
    cost, pe, re = _evaluate(F, prismatic, cmap, coff, identity, kind, wp, wr, Rt, pt, q, qc, R, p, Z, O, e, A, D)
    jac = False  # Je holds the Jacobian at q (built once a step is taken: an exact seed needs none)
    lam, patience, polished, accepted, it = init_damping, 0, -1, True, 0
    conv = False
    while True:
        conv = within_jit(pe, re, ptol, rtol, judge_rot)
        if conv:
            polished += 1
            if polish_done_jit(cost, polished, accepted, polish_iters):
                break
        elif (it > 0 or first) and (stalled_jit(patience, lam, cost, max_damping)
                                    or (restarts and it >= attempt_iters)):
            break  # (a later seed takes a step first, as the batched LM's restarts do)
        if it >= budget:
            break
        it += 1
        if not jac:
            _lwa_jacobian(prismatic, cmap, identity, p, Z, O, Jc, J)
            _task_jacobian(kind, wp, wr, R, A, D, J, Je)
            jac = True
        big = _held_step(Je, e, m, lam * cost + MIN_DAMPING, q, lo, hi, max_step, free, dq, Ms, xs)
        cost_t, pe_t, re_t = math.inf, 0.0, 0.0
        if big == big:
            clip_trial_jit(q, dq, lo, hi, qt)
            cost_t, pe_t, re_t = _evaluate(F, prismatic, cmap, coff, identity, kind, wp, wr, Rt, pt, qt, qc,
                                           Rb, pb, Zb, Ob, eb, Ab, Db)
        accepted = cost_t < cost
        # The verdict's rules inside each branch: computed before the branch, LLVM's code for this
        # loop runs ~20% slower (measured on Kinova, whatever the form of the call).
        if accepted:
            lam = next_damping_jit(lam, True, MIN_DAMPING)
            patience = next_patience_jit(cost, cost_t, patience)
            for j in range(n):
                q[j] = qt[j]
            R, Rb = Rb, R
            p, pb = pb, p
            Z, Zb = Zb, Z
            O, Ob = Ob, O
            e, eb = eb, e
            A, Ab = Ab, A
            D, Db = Db, D
            cost, pe, re = cost_t, pe_t, re_t
            jac = False
        else:
            lam = next_damping_jit(lam, False, MIN_DAMPING)
            patience = next_patience_jit(cost, cost_t, patience)
    if kind == _POSITION:
        re = _angle(Rt, R)
    return pe, re, conv, it


@njit(cache=True, nogil=True)
def _uniform(streams, b):
    """A uniform draw in [0, 1) from target ``b``'s SplitMix64 stream (advanced)."""
    z = streams[b] + np.uint64(0x9E3779B97F4A7C15)
    streams[b] = z
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True, nogil=True, parallel=True)
def _solve_kernel(F, prismatic, cmap, coff, identity, lo, hi, slo, sspan, kind, wp, wr, judge_rot, Rt, pt, seeds,
                  pool, streams, max_iters, attempt_iters, restarts, stop_when_solved, init_damping, max_damping,
                  max_step, ptol, rtol, pos_tol, rot_tol, polish_iters,
                  out_q, out_pe, out_re, out_score, out_conv, out_from_seed, out_iters):
    B, S, n = seeds.shape
    K = pool.shape[1]
    nc = F.shape[0] - 1
    budget = S * max_iters
    for b in prange(B):
        q, qt, qc = np.empty(n), np.empty(n), np.empty(nc)
        R, p, Z, O, e = np.empty((3, 3)), np.empty(3), np.empty((3, nc)), np.empty((3, nc)), np.empty(6)
        Rb, pb, Zb, Ob, eb = np.empty((3, 3)), np.empty(3), np.empty((3, nc)), np.empty((3, nc)), np.empty(6)
        A, D, Ab, Db = np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3))
        Jc, J, Je = np.empty((6, nc)), np.empty((6, n)), np.empty((6, n))
        free, dq = np.empty(n, dtype=np.bool_), np.empty(n)
        k = max(n, 6)
        Ms, xs = np.empty((k, k)), np.empty(k)
        draw, solved, iters = 0, False, 0
        while True:
            if draw < S:
                for j in range(n):
                    q[j] = seeds[b, draw, j]
            elif draw - S < K:
                for j in range(n):
                    q[j] = pool[b, draw - S, j]
            else:
                for j in range(n):
                    q[j] = slo[j] + _uniform(streams, b) * sspan[j]
            left = min(max_iters, budget - iters)  # a seed's own budget, as a batched problem's
            pe, re, conv, used = _run_seed(
                F, prismatic, cmap, coff, identity, lo, hi, kind, wp, wr, judge_rot, Rt[b], pt[b], q, left,
                draw == 0, attempt_iters, restarts, init_damping, max_damping, max_step, ptol, rtol, polish_iters,
                qt, qc, R, p, Z, O, e, A, D, Rb, pb, Zb, Ob, eb, Ab, Db, Jc, J, Je, free, dq, Ms, xs)
            iters += used
            score = pe / pos_tol
            if judge_rot:
                score = max(score, re / rot_tol)
            slot = draw % S
            if score < out_score[b, slot]:
                for j in range(n):
                    out_q[b, slot, j] = q[j]
                out_score[b, slot], out_pe[b, slot], out_re[b, slot] = score, pe, re
                out_conv[b, slot], out_from_seed[b, slot] = conv, draw < S
            solved = solved or conv
            if budget - iters < MIN_ITERS_FOR_RESTART:
                break
            next_seed = draw + 1 < S and (not solved or not stop_when_solved)
            if not (next_seed or (not solved and restarts)):
                break
            draw += 1
        out_iters[b] = iters


@njit(cache=True, nogil=True)
def _states_kernel(F, prismatic, cmap, coff, identity, q):
    N, n = q.shape
    nc = F.shape[0] - 1
    R_out, p_out, J_out = np.empty((N, 3, 3)), np.empty((N, 3)), np.empty((N, 6, n))
    qc, Z, O, Jc = np.empty(nc), np.empty((3, nc)), np.empty((3, nc)), np.empty((6, nc))
    R, p, J = np.empty((3, 3)), np.empty(3), np.empty((6, n))
    for s in range(N):
        _chain_values(q[s], cmap, coff, identity, qc)
        _fk(F, prismatic, qc, R, p, Z, O)
        _lwa_jacobian(prismatic, cmap, identity, p, Z, O, Jc, J)
        R_out[s], p_out[s], J_out[s] = R, p, J
    return R_out, p_out, J_out


@njit(cache=True, nogil=True)
def _steps_kernel(F, prismatic, cmap, coff, identity, lo, hi, kind, wp, wr, Rt, pt, q, lam, max_step):
    N, n = q.shape
    nc = F.shape[0] - 1
    m = 6 if kind == _POSE else 3
    out = np.empty((N, n))
    qc, R, p, Z, O, e = np.empty(nc), np.empty((3, 3)), np.empty(3), np.empty((3, nc)), np.empty((3, nc)), np.empty(6)
    A, D, Jc, J, Je = np.zeros((3, 3)), np.zeros((3, 3)), np.empty((6, nc)), np.empty((6, n)), np.empty((6, n))
    k = max(n, 6)
    free, dq, Ms, xs = np.empty(n, dtype=np.bool_), np.empty(n), np.empty((k, k)), np.empty(k)
    for s in range(N):
        cost, _, _ = _evaluate(F, prismatic, cmap, coff, identity, kind, wp, wr, Rt[s], pt[s], q[s], qc, R, p, Z, O,
                               e, A, D)
        _lwa_jacobian(prismatic, cmap, identity, p, Z, O, Jc, J)
        _task_jacobian(kind, wp, wr, R, A, D, J, Je)
        _held_step(Je, e, m, lam[s] * cost + MIN_DAMPING, q[s], lo, hi, max_step, free, dq, Ms, xs)
        out[s] = dq
    return out


@njit(cache=True, nogil=True)
def _iterate_kernel(F, prismatic, cmap, coff, identity, lo, hi, kind, wp, wr, Rt, pt, q0, repeats):
    """``repeats`` LM iterations (Jacobian, step, trial evaluation) of each problem of ``q0``, all
    accepted as far as the arithmetic goes (the kernel's floor per iteration); returns a checksum."""
    N, n = q0.shape
    nc = F.shape[0] - 1
    m = 6 if kind == _POSE else 3
    qc, R, p, Z, O, e = np.empty(nc), np.empty((3, 3)), np.empty(3), np.empty((3, nc)), np.empty((3, nc)), np.empty(6)
    A, D, Jc, J, Je = np.zeros((3, 3)), np.zeros((3, 3)), np.empty((6, nc)), np.empty((6, n)), np.empty((6, n))
    k = max(n, 6)
    free, dq, Ms, xs = np.empty(n, dtype=np.bool_), np.empty(n), np.empty((k, k)), np.empty(k)
    q = np.empty(n)
    total = 0.0
    for s in range(N):
        for j in range(n):
            q[j] = q0[s, j]
        cost, _, _ = _evaluate(F, prismatic, cmap, coff, identity, kind, wp, wr, Rt[s], pt[s], q, qc, R, p, Z, O,
                               e, A, D)
        lam = 1e-2
        for _ in range(repeats):
            _lwa_jacobian(prismatic, cmap, identity, p, Z, O, Jc, J)
            _task_jacobian(kind, wp, wr, R, A, D, J, Je)
            _held_step(Je, e, m, lam * cost + MIN_DAMPING, q, lo, hi, 1.0, free, dq, Ms, xs)
            clip_trial_jit(q, dq, lo, hi, q)
            cost, _, _ = _evaluate(F, prismatic, cmap, coff, identity, kind, wp, wr, Rt[s], pt[s], q, qc, R, p, Z,
                                   O, e, A, D)
        total += cost
    return total
