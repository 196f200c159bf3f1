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

Restart draws: a chain's uniform in the sampling bounds from a SplitMix64 stream per target whose
seed is drawn from the solve's generator (with ``seeding="sobol"`` its first ``S`` drawn up front
from that generator, :func:`batchik.solver.lm.restart_seeds`, so Sobol restarts stay Sobol); a
tree's first ``S`` always up front: the same generator gives the same answer whatever the threads.

The kernel works in float64 whatever the robot's dtype (scalar code: float32 would not be faster)
and its answers are polished already: the output is an :class:`~batchik.solver.lm.LMOutput` with
``polished=True``, which ``solve()`` judges with Pinocchio as the per-target engine's.

Trees (several frames, a floating base) run the same iteration in a kernel of their own (see
"trees" below): every frame's FK and Jacobian on the solver's variables, the frames' residuals
stacked as :class:`~batchik.tasks.FramesTask` stacks them, a floating base's rotation vector wrapped
as the batched LM wraps it, and every restart's floating base placed on the targets
(``seeding.align_base``'s Kabsch fit, in the kernel).

A tree's collision pass (:func:`tree_collision_lm`, "trees with a collision task" below) stacks the
collision task's rows (:mod:`batchik.solver.compiled_collision`) under the frames' in the same way; a
serial chain's runs that kernel as a tree of one frame, in rounds of fresh seeds
(:func:`chain_collision_lm`).

Not here (:func:`supports` is False, ``solve()`` takes the engine it would take otherwise): free-axis
and bounds targets, relative and centre-of-mass tasks, costs.
"""

from __future__ import annotations

import math
import threading
import time
import weakref
from dataclasses import replace

import numba
import numpy as np
import torch
from numba import njit, prange
from numba.core import cgutils
from numba.extending import intrinsic

from ..errors import InputError
from ..host import host, host64, kernel_input
from ..lie import quat_log_jit
from ..robots import Robot
from ..tasks import FrameTask
from ..tasks.frame import PoseTask, PositionTask
from ..tasks.frames import FramesTask
from .compiled_collision import collision_jacobian_jit, collision_rows_jit, held_step_jit
from .compiled_seeding import chain_values_jit, turn_about_z_jit
from .config import SolveConfig
from .lm import LMOutput, restart_seeds
from .seeding import ALIGN_ROT_WEIGHT, library_and_uniform_jit
from .step import (MIN_DAMPING, MIN_ITERS_FOR_RESTART, cap_step_jit, cholesky_solve_jit, clip_trial_jit,
                   converge_tolerances, damped_solve_jit, hold_pushed_joints_jit, next_damping_jit, next_patience_jit,
                   polish_done_jit, stalled_jit, within_jit)

__all__ = ["compiled_lm", "library_chain_lm", "first_seeds_stop", "supports", "chain_states", "lm_steps",
           "kernel_iteration_time", "tree_states", "tree_residuals", "tree_steps", "tree_collision_lm",
           "tree_collision_rows", "chain_collision_lm"]

_POSE, _POSITION = 0, 1  # the task kinds the kernel knows
_CHUNK = 8  # targets a thread takes at a time: a hard target costs 100x an easy one, static halves would idle a core
_LOCK = threading.Lock()  # numba's workqueue layer aborts on concurrent parallel calls; the others only share cores


def supports(robot: Robot, task) -> bool:
    """Whether the compiled engine solves ``task`` on ``robot``: a full-pose or position-only target
    of a single-frame serial chain on a fixed base; or, on a tree of several frames or a floating
    base (``robot`` its solver robot), a :class:`~batchik.tasks.FramesTask` whose frames are each a
    full pose or a position (masks, per-frame weights and tolerances; no extra tasks)."""
    if robot.serial:
        return type(task) in (PoseTask, PositionTask)
    return (robot.base_coordinates or not robot.floating) and _frames_supported(task)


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
    Rt, pt = task.numpy64("R"), task.numpy64("p")  # (the task's float64 mirrors, kept: the judge reads them too)
    wr = float(task.rot_weight) if kind == _POSE else 0.0
    return kind, Rt, pt, float(task.pos_weight), wr, bool(task.judges_rotation)


class _threads:  # noqa: N801  (a context manager)
    """numba's threads set to the solve's torch threads (``SolveConfig.threads``, already applied by
    ``solve()``) for the kernel's duration, and the parallel chunk size (``chunk`` iterations of the
    kernel's ``prange``: ``_CHUNK`` targets, or one block of them); both restored after."""

    def __init__(self, chunk: int = _CHUNK):
        self.iterations = chunk

    def __enter__(self):
        _LOCK.acquire()
        self.torch_threads = torch.get_num_threads()
        self.before = numba.get_num_threads()
        # numba starts its pool on its first call, and its OpenMP layer then sets OpenMP's (so torch's)
        # thread count to numba's: a caller on one torch thread (a dataset's worker: identical shards)
        # would be on two from here on
        torch.set_num_threads(self.torch_threads)
        numba.set_num_threads(max(1, min(self.torch_threads, numba.config.NUMBA_NUM_THREADS)))
        self.chunk = numba.set_parallel_chunksize(self.iterations)

    def __exit__(self, *exc):
        numba.set_parallel_chunksize(self.chunk)
        numba.set_num_threads(self.before)
        if torch.get_num_threads() != self.torch_threads:
            torch.set_num_threads(self.torch_threads)
        _LOCK.release()


def compiled_lm(robot: Robot, task64: FrameTask, seeds: np.ndarray, cfg: SolveConfig,
                generator: torch.Generator | None, bounds: tuple[np.ndarray, np.ndarray] | None = None) -> LMOutput:
    """Solve ``task64``'s ``B`` targets (a :class:`PoseTask` or :class:`PositionTask`, :func:`supports`)
    from ``seeds (B, S, dof)`` (float64, inside the limits) in the compiled kernel (see the module's
    docstring). Returns the :class:`LMOutput` of the ``S`` seed slots, float64, ``polished``: a slot's
    ``q`` is the best its seeds reached (a slot no seed ran keeps its seed, ``converged`` False);
    restarts take the slots in turn (``from_seed`` False there). ``iterations (B,)``: the iterations
    the target ran. A tree's :class:`~batchik.tasks.FramesTask` (``robot`` the solver robot, ``seeds``
    on its variables) runs the tree kernel. ``bounds``: a tree's ``(lo, hi)``, each ``(B, n)`` float64
    inside the limits, every target's own box in place of the limits (the seeds inside it)."""
    if not robot.serial:
        return _tree_lm(robot, task64, seeds, cfg, generator, bounds)
    if bounds is not None:
        raise InputError(f"bounds: per-target bounds are taken by the tree kernel only; {robot.name} is a serial "
                         "chain", argument="bounds")
    return _chain_lm(robot, task64, seeds, cfg, generator)


def _chain_lm(robot: Robot, task64: FrameTask, seeds: np.ndarray, cfg: SolveConfig,
              generator: torch.Generator | None) -> LMOutput:
    """:func:`compiled_lm` on a serial chain: the kernel's arrays as they are (``LMOutput.from_host``:
    the finish reads them without tensors)."""
    chain = _chain(robot)
    kind, Rt, pt, wp, wr, judge_rot = _task_arrays(task64)
    seeds = np.ascontiguousarray(seeds, dtype=np.float64)
    B, S, dof = seeds.shape
    # Restarts: Sobol points from the generator where the seeding asks for them, else uniform draws from
    # each target's own stream in the kernel (drawing S x dof of them up front through torch cost a
    # one-target solve ~12 us and 10,000 targets ~2 ms, for restarts most targets never take).
    if cfg.restarts and cfg.seeding == "sobol":
        # (a float32 draw may round past a limit; np.clip's wrapper costs more; the float32 draws
        # widen to float64 exactly in the comparisons, as torch's .double() would)
        pool = np.minimum(np.maximum(restart_seeds(robot, B * S, cfg, generator, host=True), chain.lo), chain.hi)
        pool = pool.reshape(B, S, dof)
    else:
        pool = np.empty((B, 0, dof))
    streams = _stream_starts(B, generator)
    records = _chain_records(B, S, dof)
    settings = _lm_settings(cfg)
    rest = None
    if (robot.closed_form is not None and cfg.seeding == "library" and cfg.stop_when_solved
            and B >= FIRST_PASS_MIN_TARGETS):
        # A closed form's first seeds are its exact branches: the targets whose first seed the kernel
        # would stop on at its first evaluation get that evaluation's record from one lean pass, and
        # only the others run the kernel (an exact target cost it ~1.3-1.9 us against ~0.5 us for the
        # evaluation alone; the same records, bit for bit).
        stop = _first_records(chain, kind, wp, wr, judge_rot, Rt, pt, seeds, settings, records)
        rest = np.nonzero(~stop)[0]
    if rest is None or len(rest) == B:  # (every target: the kernel on the arrays as they are)
        _run_chain_kernel(chain, kind, wp, wr, judge_rot, Rt, pt, seeds, pool, streams, settings, records)
    elif len(rest):
        part = [np.ascontiguousarray(a[rest]) for a in records]
        _run_chain_kernel(chain, kind, wp, wr, judge_rot, np.ascontiguousarray(Rt[rest]),
                          np.ascontiguousarray(pt[rest]), np.ascontiguousarray(seeds[rest]),
                          np.ascontiguousarray(pool[rest]), streams[rest], settings, part)
        for whole, mine in zip(records, part):
            whole[rest] = mine
    return _output(robot, *records)


def _chain_records(B: int, S: int, dof: int) -> tuple[np.ndarray, ...]:
    """The chain kernel's record arrays for ``B`` targets of ``S`` slots, each a contiguous block of a
    few allocations, set by the kernel (numpy's fills cost ~2 us): ``q (B, S, dof)``, ``pos_err``,
    ``rot_err``, ``score`` ``(B, S)``, ``converged``, ``from_seed`` ``(B, S)`` bool, ``iterations (B,)``."""
    out_q = np.empty((B, S, dof))
    out_pe, out_re, out_score = np.empty((3, B, S))
    out_conv, out_from_seed = np.empty((2, B, S), dtype=np.bool_)
    return out_q, out_pe, out_re, out_score, out_conv, out_from_seed, np.empty(B, dtype=np.int64)


def _lm_settings(cfg: SolveConfig) -> tuple:
    """The kernels' settings arguments, in their order after the targets' arrays: the iteration
    budgets, restarts and stop rule, the damping and step bounds, the convergence and success
    tolerances, the polish's iterations (0 without the refine)."""
    ptol, rtol = converge_tolerances(cfg)
    return (cfg.max_iters, cfg.attempt_iters, cfg.restarts, cfg.stop_when_solved, cfg.init_damping, cfg.max_damping,
            cfg.max_step, ptol, rtol, cfg.pos_tol, cfg.rot_tol, cfg.refine_iters if cfg.refine else 0)


def _output(robot: Robot, out_q, out_pe, out_re, out_score, out_conv, out_from_seed, out_iters) -> LMOutput:
    """The :class:`LMOutput` of the chain kernel's records (:func:`_chain_records`), its arrays as they are."""
    return LMOutput.from_host(robot.device, q=out_q, pos_err=out_pe, rot_err=out_re, converged=out_conv,
                              iterations=out_iters, from_seed=out_from_seed)


def library_chain_lm(robot: Robot, task64: FrameTask, draws: tuple, cfg: SolveConfig,
                     generator: torch.Generator | None) -> LMOutput:
    """:func:`compiled_lm`'s records on a serial chain without a closed form, from the seeds
    ``seeding.library_and_uniform_jit(*draws)`` makes (``draws``: :func:`~.seeding.host_library_draws`'),
    the seeds made in the kernel's own call on the calling thread: a few targets' solve (a one-target
    call's separate seed pass and its conversions less). Library seeds have no Sobol restarts and no
    closed form's first pass: the same records as :func:`compiled_lm` on those seeds."""
    chain = _chain(robot)
    kind, Rt, pt, wp, wr, judge_rot = _task_arrays(task64)
    T, lib, k, n_u = draws[0], draws[3], draws[4], draws[7]
    B, S, dof = T.shape[0], k + n_u, lib.shape[1]
    streams = _stream_starts(B, generator)
    records = _chain_records(B, S, dof)
    _library_serial(*draws, chain.F, chain.prismatic, chain.cmap, chain.coff, chain.identity, chain.lo, chain.hi,
                    chain.slo, chain.sspan, kind, wp, wr, judge_rot, Rt, pt, np.empty((B, 0, dof)), streams,
                    *_lm_settings(cfg), *records)
    return _output(robot, *records)


FIRST_PASS_MIN_TARGETS = 64
"""Targets from which a closed-form robot's chain kernel is preceded by :func:`_first_records`' lean
pass (below, the kernel's own first evaluation costs about as much as the pass's set-up)."""


def _run_chain_kernel(chain, kind, wp, wr, judge_rot, Rt, pt, seeds, pool, streams, settings: tuple,
                      records) -> None:
    """The chain kernel on the targets of ``seeds (B, S, dof)`` with :func:`_lm_settings`' ``settings``, its
    records into ``records`` (:func:`_chain_records`' arrays)."""
    B = seeds.shape[0]
    args = (chain.F, chain.prismatic, chain.cmap, chain.coff, chain.identity, chain.lo, chain.hi, chain.slo,
            chain.sspan, kind, wp, wr, judge_rot, Rt, pt, seeds, pool, streams, *settings, *records)
    if B <= _CHUNK or torch.get_num_threads() == 1:  # one thread's work: no parallel launch
        _solve_serial(*args)
    else:
        with _threads(chunk=1):  # (its prange takes blocks of _CHUNK targets)
            _solve_kernel(*args)


def _first_records(chain, kind, wp, wr, judge_rot, Rt, pt, seeds, settings: tuple, records) -> np.ndarray:
    """``(B,)`` whether the kernel stops on each target's first seed ``seeds[:, 0]`` at its first
    evaluation (:func:`_first_stops_kernel`'s test), and, for those targets, the ``out_*`` records the
    kernel leaves (slot 0 converged with that evaluation's errors, every other slot its seed
    unconverged at infinite errors, no iteration); the other targets' records are not written.
    In slices on the solve's threads (``compiled_seeding.in_slices``)."""
    from .compiled_seeding import in_slices

    B = seeds.shape[0]
    stop = np.empty(B, dtype=np.bool_)
    *_, ptol, rtol, pos_tol, rot_tol, polish_iters = settings  # (_lm_settings' last five)
    in_slices(_first_records_kernel, B, chain.F, chain.prismatic, chain.cmap, chain.coff, chain.identity, kind, wp,
              wr, judge_rot, Rt, pt, seeds, ptol, rtol, polish_iters, pos_tol, rot_tol, stop, *records)
    return stop


def _stream_starts(n: int, generator: torch.Generator | None) -> np.ndarray:
    """``(n,)`` uint64: the first states of ``n`` targets' SplitMix streams, one 64-bit draw each from
    ``generator`` (drawn into a host array where the generator is the CPU's: ~1.5 us of a one-target
    solve less than a tensor made and converted)."""
    out = np.empty(n, dtype=np.int64)
    try:  # (a CPU generator, as the compiled engines' are: its device not asked, ~2 us of a one-target solve)
        torch.from_numpy(out).random_(-(1 << 63), None, generator=generator)
        return out.view(np.uint64)
    except RuntimeError:  # another device's generator: drawn there
        return host(torch.empty(n, dtype=torch.int64, device=generator.device).random_(
            -(1 << 63), None, generator=generator)).view(np.uint64)


def first_seeds_stop(robot: Robot, task64: FrameTask, q: np.ndarray, cfg: SolveConfig) -> bool:
    """Whether the kernel stops on every target's first seed ``q (B, dof)`` (float64, as the kernel
    is given it) at its first evaluation, converged and polished (a closed form's exact branch): it
    then keeps the seeds, slot 0 converged, no iteration. The kernel's own test, on its own float64
    chain (``_run_seed``'s first stop), in one call: what the exact shortcut
    (``batchik.solver.engines.exact_answers``) stands in for, without the kernel's setup."""
    c = _chain(robot)
    kind, Rt, pt, wp, wr, judge_rot = _task_arrays(task64)
    ptol, rtol = converge_tolerances(cfg)
    return bool(_first_stops_kernel(c.F, c.prismatic, c.cmap, c.coff, c.identity, kind, wp, wr, judge_rot, Rt, pt,
                                    np.ascontiguousarray(q, dtype=np.float64), ptol, rtol,
                                    cfg.refine_iters if cfg.refine else 0))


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
#
# The serial kernel hands its arrays to the helpers as unowned views (``_unowned``): numba counts
# every array passed to a call, with an atomic add and subtract on its owner, ~100 of them an
# iteration, which cost a third of its time; an unowned view's count is a null check. Its owner is
# held (``_alive``) until the views are done with. The serial kernel's own helpers are inlined
# (``inline="always"``): a call passes each array as nine words, and LLVM inlines none of them.


@intrinsic
def _unowned(typingctx, a):
    """A view of array ``a`` that numba does not reference-count (no owner): valid while ``a`` is."""
    def codegen(context, builder, sig, args):
        view = context.make_array(sig.args[0])(context, builder, args[0])
        view.meminfo = cgutils.get_null_value(view.meminfo.type)
        view.parent = cgutils.get_null_value(view.parent.type)
        return view._getvalue()

    return a(a), codegen


@intrinsic
def _alive(typingctx, a):
    """Nothing, but a use of ``a`` (a tuple of arrays) here: numba frees an array after its last use,
    and an unowned view is none of them."""
    def codegen(context, builder, sig, args):
        return context.get_dummy_value()

    return numba.types.none(a), codegen


@njit(cache=True, nogil=True, inline="always")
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
    return quat_log_jit(x, y, z, w)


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


@njit(cache=True, nogil=True, inline="always")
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


@njit(cache=True, nogil=True, inline="always")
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
def _pose_solve(Je, e, d, free, dq, A, x, W):
    """:func:`batchik.solver.step.damped_solve_jit`'s row form for a full pose (``Je (6, n)``, ``n >= 6``), the same sums in
    the same order: the rows' size a constant, so that the normal system's products and its Cholesky
    unroll, and the held joints' columns zeroed in ``W (6, n)`` once instead of tested in each sum."""
    n = Je.shape[1]
    for j in range(n):
        f = 1.0 if free[j] else 0.0
        for i in range(6):
            W[i, j] = Je[i, j] * f
    for i in range(6):
        for c in range(i + 1):
            s = 0.0
            for j in range(n):
                s += W[i, j] * W[c, j]
            A[i, c] = s
        A[i, i] += d
        x[i] = e[i]
    for j in range(6):  # cholesky_solve_jit of the 6 x 6
        s = A[j, j]
        for c in range(j):
            s -= A[j, c] * A[j, c]
        inv = 1.0 / math.sqrt(max(s, 2.2250738585072014e-308))
        A[j, j] = inv
        for i in range(j + 1, 6):
            s = A[i, j]
            for c in range(j):
                s -= A[i, c] * A[j, c]
            A[i, j] = s * inv
    for i in range(6):
        s = x[i]
        for c in range(i):
            s -= A[i, c] * x[c]
        x[i] = s * A[i, i]
    for i in range(5, -1, -1):
        s = x[i]
        for c in range(i + 1, 6):
            s -= A[c, i] * x[c]
        x[i] = s * A[i, i]
    for j in range(n):
        s = 0.0
        for i in range(6):
            s += W[i, j] * x[i]
        dq[j] = -s


@njit(cache=True, nogil=True)
def _held_step(Je, e, m, d, q, lo, hi, max_step, free, dq, A, x, W):
    """:func:`batchik.tasks.held_step` with one round (its held-joint rule, compiled), then the
    ``max_step`` cap (:func:`batchik.solver.step.cap_step_jit`); returns ``max |dq|`` before the cap
    (NaN for a step that is not finite). ``W (6, n)``: :func:`_pose_solve`'s scratch."""
    n = q.shape[0]
    pose = m == 6 and n >= 6
    for j in range(n):
        free[j] = True
    if pose:
        _pose_solve(Je, e, d, free, dq, A, x, W)
    else:
        damped_solve_jit(Je, e, m, d, free, dq, A, x)
    if hold_pushed_joints_jit(q, lo, hi, dq, free):
        if pose:
            _pose_solve(Je, e, d, free, dq, A, x, W)
        else:
            damped_solve_jit(Je, e, m, d, free, dq, A, x)
    return cap_step_jit(dq, max_step)


@njit(cache=True, nogil=True, inline="always")
def _evaluate(F, prismatic, cmap, coff, identity, kind, wp, wr, Rt, pt, q, qc, R, p, Z, O, e, A, D):
    """FK (with the joint axes) and the residual at ``q``: returns ``(cost |e|^2, pos_err, rot_err)``."""
    chain_values_jit(q, 0, cmap, coff, identity, qc)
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
              qt, qc, R, p, Z, O, e, A, D, Rb, pb, Zb, Ob, eb, Ab, Db, Jc, J, Je, free, dq, Ms, xs, W):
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
        big = _held_step(Je, e, m, lam * cost + MIN_DAMPING, q, lo, hi, max_step, free, dq, Ms, xs, W)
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


@njit(cache=True, nogil=True, inline="always")
def _draw_seed(b, draw, seeds, pool, slo, sspan, streams, q):
    """Target ``b``'s seed number ``draw`` into ``q``: its ``S`` given seeds, then its ``K`` pool
    entries, then uniform draws in ``slo + [0, sspan)`` from its stream; returns whether it was drawn."""
    S, K = seeds.shape[1], pool.shape[1]
    n = q.shape[0]
    if draw < S:
        for j in range(n):
            q[j] = seeds[b, draw, j]
        return False
    if draw - S < K:
        for j in range(n):
            q[j] = pool[b, draw - S, j]
        return False
    for j in range(n):
        q[j] = slo[j] + _uniform(streams, b) * sspan[j]
    return True


@njit(cache=True, nogil=True, inline="always")
def _fresh_slots(b, seeds, out_q, out_pe, out_re, out_score, out_conv, out_from_seed):
    """Target ``b``'s slots before any draw: each its seed, unconverged, at infinite errors (what a slot
    no seed runs keeps)."""
    for s in range(seeds.shape[1]):
        out_pe[b, s] = out_re[b, s] = out_score[b, s] = np.inf
        out_conv[b, s], out_from_seed[b, s] = False, True
        for j in range(seeds.shape[2]):
            out_q[b, s, j] = seeds[b, s, j]


@njit(cache=True, nogil=True)
def _keep_seed(b, draw, S, q, pe, re, conv, pos_tol, rot_tol, judge_rot, out_q, out_score, out_pe, out_re,
               out_conv, out_from_seed):
    """Target ``b``'s answer from draw ``draw`` kept in its slot (``draw % S``) when it scores better
    there (its largest error over its tolerance) than what the slot holds."""
    score = pe / pos_tol
    if judge_rot:
        score = max(score, re / rot_tol)
    slot = draw % S
    if score < out_score[b, slot]:
        for j in range(q.shape[0]):
            out_q[b, slot, j] = q[j]
        out_score[b, slot], out_pe[b, slot], out_re[b, slot] = score, pe, re
        out_conv[b, slot], out_from_seed[b, slot] = conv, draw < S


@njit(cache=True, nogil=True)
def _draws_again(draw, S, solved, stop_when_solved, restarts, budget_left):
    """Whether a target runs another draw after ``draw``: its next seed (unless solved and
    ``stop_when_solved``) or, unsolved, a restart, while ``MIN_ITERS_FOR_RESTART`` iterations are left."""
    if budget_left < MIN_ITERS_FOR_RESTART:
        return False
    next_seed = draw + 1 < S and (not solved or not stop_when_solved)
    return next_seed or (not solved and restarts)


@njit(cache=True, nogil=True, parallel=True)
def _solve_kernel(F, prismatic, cmap, coff, identity, lo, hi, slo, sspan, kind, wp, wr, judge_rot, Rt, pt, seeds,
                  pool, streams, max_iters, attempt_iters, restarts, stop_when_solved, init_damping, max_damping,
                  max_step, ptol, rtol, pos_tol, rot_tol, polish_iters,
                  out_q, out_pe, out_re, out_score, out_conv, out_from_seed, out_iters):
    B = seeds.shape[0]
    for c in prange((B + _CHUNK - 1) // _CHUNK):  # (blocks of _CHUNK targets, one scratch each)
        _solve_targets(c * _CHUNK, min(B, (c + 1) * _CHUNK), F, prismatic, cmap, coff, identity, lo, hi, slo, sspan,
                       kind, wp, wr, judge_rot, Rt, pt, seeds, pool, streams, max_iters, attempt_iters, restarts,
                       stop_when_solved, init_damping, max_damping, max_step, ptol, rtol, pos_tol, rot_tol,
                       polish_iters, out_q, out_pe, out_re, out_score, out_conv, out_from_seed, out_iters)


@njit(cache=True, nogil=True)
def _solve_serial(F, prismatic, cmap, coff, identity, lo, hi, slo, sspan, kind, wp, wr, judge_rot, Rt, pt, seeds,
                  pool, streams, max_iters, attempt_iters, restarts, stop_when_solved, init_damping, max_damping,
                  max_step, ptol, rtol, pos_tol, rot_tol, polish_iters,
                  out_q, out_pe, out_re, out_score, out_conv, out_from_seed, out_iters):
    """:func:`_solve_kernel` on the calling thread: a few targets or one thread (a parallel launch
    costs ~10 us, and ms where the pool's other thread waits for a busy core)."""
    _solve_targets(0, seeds.shape[0], F, prismatic, cmap, coff, identity, lo, hi, slo, sspan, kind, wp, wr,
                   judge_rot, Rt, pt, seeds, pool, streams, max_iters, attempt_iters, restarts, stop_when_solved,
                   init_damping, max_damping, max_step, ptol, rtol, pos_tol, rot_tol, polish_iters,
                   out_q, out_pe, out_re, out_score, out_conv, out_from_seed, out_iters)


@njit(cache=True, nogil=True)
def _library_serial(T, p_l, r_l, lib, k, s2, u, n_u, seed_lo, seed_span, F, prismatic, cmap, coff, identity, lo, hi,
                    slo, sspan, kind, wp, wr, judge_rot, Rt, pt, pool, streams, max_iters, attempt_iters, restarts,
                    stop_when_solved, init_damping, max_damping, max_step, ptol, rtol, pos_tol, rot_tol, polish_iters,
                    out_q, out_pe, out_re, out_score, out_conv, out_from_seed, out_iters):
    """:func:`library_chain_lm`'s call: the library seeds (``library_and_uniform_jit``), then
    :func:`_solve_serial`'s targets on them."""
    seeds = library_and_uniform_jit(T, p_l, r_l, lib, k, s2, u, n_u, seed_lo, seed_span)
    _solve_targets(0, seeds.shape[0], F, prismatic, cmap, coff, identity, lo, hi, slo, sspan, kind, wp, wr,
                   judge_rot, Rt, pt, seeds, pool, streams, max_iters, attempt_iters, restarts, stop_when_solved,
                   init_damping, max_damping, max_step, ptol, rtol, pos_tol, rot_tol, polish_iters,
                   out_q, out_pe, out_re, out_score, out_conv, out_from_seed, out_iters)


@njit(cache=True, nogil=True)
def _solve_targets(b0, b1, F, prismatic, cmap, coff, identity, lo, hi, slo, sspan, kind, wp, wr, judge_rot, Rt, pt,
                   seeds, pool, streams, max_iters, attempt_iters, restarts, stop_when_solved, init_damping,
                   max_damping, max_step, ptol, rtol, pos_tol, rot_tol, polish_iters,
                   out_q, out_pe, out_re, out_score, out_conv, out_from_seed, out_iters):
    """Targets ``b0`` to ``b1 - 1``'s seeds and restarts, one after the other (the kernels' loop body)."""
    S, n = seeds.shape[1], seeds.shape[2]
    nc = F.shape[0] - 1
    budget = S * max_iters
    k = max(n, 6)
    # The scratch carved from one buffer once for the block, zeroed for each target (two allocations
    # and ~25 views a block, not a target: carving them cost an exact seed's target ~1 us of its ~2.7).
    work, free_ = np.zeros(21 * n + 19 * nc + 72 + k * k + k), np.empty(n, dtype=np.bool_)
    w = _unowned(work)
    q, qt, dq, qc = w[:n], w[n:2 * n], w[2 * n:3 * n], w[3 * n:3 * n + nc]
    o = 3 * n + nc
    R, p, e = w[o:o + 9].reshape((3, 3)), w[o + 9:o + 12], w[o + 12:o + 18]
    Rb, pb, eb = w[o + 18:o + 27].reshape((3, 3)), w[o + 27:o + 30], w[o + 30:o + 36]
    A, D, Ab, Db = (w[o + 36:o + 45].reshape((3, 3)), w[o + 45:o + 54].reshape((3, 3)),
                    w[o + 54:o + 63].reshape((3, 3)), w[o + 63:o + 72].reshape((3, 3)))
    o += 72
    Z, O, Zb, Ob = (w[o:o + 3 * nc].reshape((3, nc)), w[o + 3 * nc:o + 6 * nc].reshape((3, nc)),
                    w[o + 6 * nc:o + 9 * nc].reshape((3, nc)), w[o + 9 * nc:o + 12 * nc].reshape((3, nc)))
    o += 12 * nc
    Jc, J, Je, W = (w[o:o + 6 * nc].reshape((6, nc)), w[o + 6 * nc:o + 6 * nc + 6 * n].reshape((6, n)),
                    w[o + 6 * nc + 6 * n:o + 6 * nc + 12 * n].reshape((6, n)),
                    w[o + 6 * nc + 12 * n:o + 6 * nc + 18 * n].reshape((6, n)))
    o += 6 * nc + 18 * n
    Ms, xs = w[o:o + k * k].reshape((k, k)), w[o + k * k:o + k * k + k]
    free = _unowned(free_)
    Fu, pru, cmu, cou, lou, hiu = (_unowned(F), _unowned(prismatic), _unowned(cmap), _unowned(coff), _unowned(lo),
                                   _unowned(hi))
    for b in range(b0, b1):
        if b > b0:
            work[:] = 0.0  # (each target starts from the scratch a fresh allocation gives)
        _fresh_slots(b, seeds, out_q, out_pe, out_re, out_score, out_conv, out_from_seed)
        Rtb, ptb = _unowned(Rt[b]), _unowned(pt[b])
        draw, solved, iters = 0, False, 0
        while True:
            _draw_seed(b, draw, seeds, pool, slo, sspan, streams, q)
            left = min(max_iters, budget - iters)  # a seed's own budget, as a batched problem's
            pe, re, conv, used = _run_seed(
                Fu, pru, cmu, cou, identity, lou, hiu, kind, wp, wr, judge_rot, Rtb, ptb, q, left,
                draw == 0, attempt_iters, restarts, init_damping, max_damping, max_step, ptol, rtol, polish_iters,
                qt, qc, R, p, Z, O, e, A, D, Rb, pb, Zb, Ob, eb, Ab, Db, Jc, J, Je, free, dq, Ms, xs, W)
            iters += used
            _keep_seed(b, draw, S, q, pe, re, conv, pos_tol, rot_tol, judge_rot, out_q, out_score, out_pe, out_re,
                       out_conv, out_from_seed)
            solved = solved or conv
            if not _draws_again(draw, S, solved, stop_when_solved, restarts, budget - iters):
                break
            draw += 1
        out_iters[b] = iters
    _alive((work, free_))


@njit(cache=True, nogil=True, inline="always")
def _first_stop_jit(F, prismatic, cmap, coff, identity, kind, wp, wr, judge_rot, Rt, pt, q, ptol, rtol,
                    polish_iters, qc, R, p, Z, O, e, A, D):
    """``_run_seed``'s first test at ``q`` (converged, and the polish done at once): returns ``(stops,
    pos_err, rot_err)``, ``rot_err`` as ``_run_seed`` reports it. The scratch needs no zeroing: the
    evaluation writes all it reads."""
    cost, pe, re = _evaluate(F, prismatic, cmap, coff, identity, kind, wp, wr, Rt, pt, q, qc, R, p, Z, O, e, A, D)
    stops = within_jit(pe, re, ptol, rtol, judge_rot) and polish_done_jit(cost, 0, True, polish_iters)
    if kind == _POSITION:
        re = _angle(Rt, R)
    return stops, pe, re


@njit(cache=True, nogil=True)
def _first_stops_kernel(F, prismatic, cmap, coff, identity, kind, wp, wr, judge_rot, Rt, pt, q, ptol, rtol,
                        polish_iters):
    """:func:`first_seeds_stop`: ``_run_seed``'s first test at every row of ``q (B, n)``."""
    nc = F.shape[0] - 1
    qc, R, p, Z, O = np.empty(nc), np.empty((3, 3)), np.empty(3), np.empty((3, nc)), np.empty((3, nc))
    e, A, D = np.empty(6), np.empty((3, 3)), np.empty((3, 3))
    for b in range(q.shape[0]):
        stops, _, _ = _first_stop_jit(F, prismatic, cmap, coff, identity, kind, wp, wr, judge_rot, Rt[b], pt[b], q[b],
                                      ptol, rtol, polish_iters, qc, R, p, Z, O, e, A, D)
        if not stops:
            return False
    return True


@njit(cache=True, nogil=True)
def _first_records_kernel(F, prismatic, cmap, coff, identity, kind, wp, wr, judge_rot, Rt, pt, seeds, ptol, rtol,
                          polish_iters, pos_tol, rot_tol, stop, out_q, out_pe, out_re, out_score, out_conv,
                          out_from_seed, out_iters, b0, b1):
    """:func:`_first_records` on the targets ``b0`` to ``b1 - 1``: ``stop[b]``, and the kernel's records
    (``_solve_targets``' slots as it sets them, ``_keep_seed``'s of draw 0) where it is True."""
    S = seeds.shape[1]
    nc = F.shape[0] - 1
    qc, R, p, Z, O = np.empty(nc), np.empty((3, 3)), np.empty(3), np.empty((3, nc)), np.empty((3, nc))
    e, A, D = np.empty(6), np.empty((3, 3)), np.empty((3, 3))
    for b in range(b0, b1):
        q = seeds[b, 0]
        stops, pe, re = _first_stop_jit(F, prismatic, cmap, coff, identity, kind, wp, wr, judge_rot, Rt[b], pt[b], q,
                                        ptol, rtol, polish_iters, qc, R, p, Z, O, e, A, D)
        stop[b] = stops
        if not stops:
            continue
        _fresh_slots(b, seeds, out_q, out_pe, out_re, out_score, out_conv, out_from_seed)
        _keep_seed(b, 0, S, q, pe, re, True, pos_tol, rot_tol, judge_rot, out_q, out_score, out_pe, out_re,
                   out_conv, out_from_seed)
        out_iters[b] = 0


@njit(cache=True, nogil=True)
def _states_kernel(F, prismatic, cmap, coff, identity, q):
    N, n = q.shape
    nc = F.shape[0] - 1
    R_out, p_out, J_out = np.empty((N, 3, 3)), np.empty((N, 3)), np.empty((N, 6, n))
    qc, Z, O, Jc = np.empty(nc), np.empty((3, nc)), np.empty((3, nc)), np.empty((6, nc))
    R, p, J = np.empty((3, 3)), np.empty(3), np.empty((6, n))
    for s in range(N):
        chain_values_jit(q[s], 0, cmap, coff, identity, qc)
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
    free, dq, Ms, xs, W = np.empty(n, dtype=np.bool_), np.empty(n), np.empty((k, k)), np.empty(k), np.empty((6, n))
    for s in range(N):
        cost, _, _ = _evaluate(F, prismatic, cmap, coff, identity, kind, wp, wr, Rt[s], pt[s], q[s], qc, R, p, Z, O,
                               e, A, D)
        _lwa_jacobian(prismatic, cmap, identity, p, Z, O, Jc, J)
        _task_jacobian(kind, wp, wr, R, A, D, J, Je)
        _held_step(Je, e, m, lam[s] * cost + MIN_DAMPING, q[s], lo, hi, max_step, free, dq, Ms, xs, W)
        out[s] = dq
    return out


@njit(cache=True, nogil=True)
def _iterate_kernel(F, prismatic, cmap, coff, identity, lo, hi, kind, wp, wr, Rt, pt, q0, repeats):
    """``repeats`` LM iterations (Jacobian, step, trial evaluation) of each problem of ``q0``, all
    accepted as far as the arithmetic goes (the kernel's floor per iteration, on the solve's unowned
    views); returns a checksum."""
    N, n = q0.shape
    nc = F.shape[0] - 1
    m = 6 if kind == _POSE else 3
    qc_, R_, p_, Z_, O_ = np.empty(nc), np.empty((3, 3)), np.empty(3), np.empty((3, nc)), np.empty((3, nc))
    e_, A_, D_, Jc_, J_, Je_ = np.empty(6), np.zeros((3, 3)), np.zeros((3, 3)), np.empty((6, nc)), np.empty((6, n)), \
        np.empty((6, n))
    k = max(n, 6)
    free_, dq_, Ms_, xs_, W_ = np.empty(n, dtype=np.bool_), np.empty(n), np.empty((k, k)), np.empty(k), np.empty((6, n))
    q_ = np.empty(n)
    qc, R, p, Z, O, e = _unowned(qc_), _unowned(R_), _unowned(p_), _unowned(Z_), _unowned(O_), _unowned(e_)
    A, D, Jc, J, Je = _unowned(A_), _unowned(D_), _unowned(Jc_), _unowned(J_), _unowned(Je_)
    free, dq, Ms, xs, W, q = _unowned(free_), _unowned(dq_), _unowned(Ms_), _unowned(xs_), _unowned(W_), _unowned(q_)
    Fu, pru, cmu, cou, lou, hiu = _unowned(F), _unowned(prismatic), _unowned(cmap), _unowned(coff), _unowned(lo), \
        _unowned(hi)
    total = 0.0
    for s in range(N):
        for j in range(n):
            q[j] = q0[s, j]
        Rts, pts = _unowned(Rt[s]), _unowned(pt[s])
        cost, _, _ = _evaluate(Fu, pru, cmu, cou, identity, kind, wp, wr, Rts, pts, q, qc, R, p, Z, O, e, A, D)
        lam = 1e-2
        for _ in range(repeats):
            _lwa_jacobian(pru, cmu, identity, p, Z, O, Jc, J)
            _task_jacobian(kind, wp, wr, R, A, D, J, Je)
            _held_step(Je, e, m, lam * cost + MIN_DAMPING, q, lou, hiu, 1.0, free, dq, Ms, xs, W)
            clip_trial_jit(q, dq, lou, hiu, q)
            cost, _, _ = _evaluate(Fu, pru, cmu, cou, identity, kind, wp, wr, Rts, pts, q, qc, R, p, Z, O, e, A, D)
        total += cost
    _alive((qc_, R_, p_, Z_, O_, e_, A_, D_, Jc_, J_, Je_, free_, dq_, Ms_, xs_, W_, q_))
    return total


# ----- trees, several frames, a floating base ----------------------------------------------------
# The same iteration on a robot of several end frames (``robot.constants``' tree: joint ``i`` hangs
# from ``parents[i]``, end frame ``f`` from ``frame_parents[f]``) and, for a floating base's solver
# robot, its six coordinates ``[p_b, w]`` first (``R_b = exp(w)``): every frame's FK, its
# LOCAL_WORLD_ALIGNED Jacobian on the solver's variables (the base's columns ``[I; 0]`` and
# ``[J_l(w) x (p - p_b); J_l(w)]``, as ``kinematics._compact_jacobians``), each frame's residual
# (:class:`PoseTask` / :class:`PositionTask`, its own weights, the row's mask), stacked as
# :meth:`batchik.tasks.FramesTask.evaluate` does, and the worst frame's scaled errors for the stops.
# The arrays travel as tuples: ``tree`` (constants), ``kinds`` (the frames' task kinds) and a state
# ``(qc, Rb, pb, SR, Sp, Z, O, FR, Fp, e, A, D)`` whose trial twin is swapped in on acceptance.


def _frames_supported(task) -> bool:
    return (isinstance(task, FramesTask) and not task.extras
            and all(type(t) in (PoseTask, PositionTask) for t in task.tasks))


class _Tree:
    """A tree robot's constants as the kernel reads them (float64, contiguous), built once per robot."""

    __slots__ = ("arrays", "identity", "nb", "lo", "hi", "slo", "sspan")

    def __init__(self, robot: Robot):
        src = robot.source or robot
        c = src.constants
        anc = c.ancestors.cpu().numpy()
        nf, nc = anc.shape
        width = max(1, int(anc.sum(1).max()))
        lists = np.full((nf, width), -1, dtype=np.int64)
        counts = np.zeros(nf, dtype=np.int64)
        for f in range(nf):
            js = np.nonzero(anc[f])[0]
            lists[f, : len(js)], counts[f] = js, len(js)
        parents = np.array(c.parents, dtype=np.int64)
        assert all(p < i for i, p in enumerate(parents))  # (the one pass over the joints needs parents first)
        # The variables that move each frame, and those two frames share: the normal system's
        # products run over them only (Talos: 15 or 12 of 34 columns a frame, 6 to 8 shared).
        cols = [v.cpu().numpy() for _, v, _ in robot.frame_columns]
        n_cols = max(len(v) for v in cols)
        fcols, fcount = np.zeros((nf, n_cols), dtype=np.int64), np.zeros(nf, dtype=np.int64)
        pair, pcount = np.zeros((nf, nf, n_cols), dtype=np.int64), np.zeros((nf, nf), dtype=np.int64)
        for f in range(nf):
            fcols[f, : len(cols[f])], fcount[f] = cols[f], len(cols[f])
            for g in range(nf):
                shared = np.intersect1d(cols[f], cols[g])
                pair[f, g, : len(shared)], pcount[f, g] = shared, len(shared)
        self.arrays = (
            np.ascontiguousarray(c.frames.detach().double().cpu().numpy()),  # (n_chain + F, 4, 4)
            parents, np.array(c.frame_parents, dtype=np.int64), np.array(c.prismatic_flags, dtype=np.bool_),
            lists, counts,
            np.ascontiguousarray(src.chain_map.detach().double().cpu().numpy()),  # (n_chain, joints)
            np.ascontiguousarray(src.chain_offset.detach().double().cpu().numpy()),
            fcols, fcount, pair, pcount,
        )
        self.identity = not robot.locked and not robot.mimic
        self.nb = 6 if robot.base_coordinates else 0
        self.lo, self.hi = (np.ascontiguousarray(a) for a in robot.limits64)
        slo, shi = (t.detach().double().cpu().numpy() for t in src.sampling_bounds())
        self.slo, self.sspan = np.ascontiguousarray(slo), np.ascontiguousarray(shi - slo)


_TREES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _tree(robot: Robot) -> _Tree:
    t = _TREES.get(robot)
    if t is None:
        t = _TREES[robot] = _Tree(robot)
    return t


def _frames_arrays(task) -> tuple[tuple, np.ndarray, np.ndarray, np.ndarray]:
    """``(kinds, R_t (N, F, 3, 3), p_t (N, F, 3), mask (N, F))`` of a supported :class:`FramesTask`;
    ``kinds = (kind, w_p, w_r, judges rotation, pos_scale, rot_scale, row offsets (F + 1,))`` per frame."""
    tasks = task.tasks
    kind = np.array([_POSE if isinstance(t, PoseTask) else _POSITION for t in tasks], dtype=np.int64)
    wp = np.array([float(t.pos_weight) for t in tasks])
    wr = np.array([float(t.rot_weight) if k == _POSE else 0.0 for t, k in zip(tasks, kind)])
    judge = np.array([bool(t.judges_rotation) for t in tasks], dtype=np.bool_)
    rows = np.concatenate([[0], np.cumsum(np.where(kind == _POSE, 6, 3))]).astype(np.int64)
    kinds = (kind, wp, wr, judge, np.array(task.pos_scale, dtype=np.float64),
             np.array(task.rot_scale, dtype=np.float64), rows)
    Rt = np.ascontiguousarray(torch.stack([t.R for t in tasks], 1).detach().double().cpu().numpy())
    pt = np.ascontiguousarray(torch.stack([t.p for t in tasks], 1).detach().double().cpu().numpy())
    if task.mask is None:
        mask = np.ones((task.rows, len(tasks)), dtype=np.bool_)
    else:
        mask = np.ascontiguousarray(task.mask.cpu().numpy().astype(np.bool_))
    return kinds, Rt, pt, mask


def _one_frame_arrays(task) -> tuple[tuple, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_frames_arrays` of a serial chain's single-frame task, as a tree of one frame reads it."""
    kind, Rt, pt, wp, wr, judge_rot = _task_arrays(task)
    kinds = (np.array([kind], dtype=np.int64), np.array([wp]), np.array([wr]), np.array([judge_rot], dtype=np.bool_),
             np.ones(1), np.ones(1), np.array([0, 6 if kind == _POSE else 3], dtype=np.int64))
    N = Rt.shape[0]
    return kinds, np.ascontiguousarray(Rt[:, None]), np.ascontiguousarray(pt[:, None]), np.ones((N, 1), dtype=np.bool_)


def _tree_lm(robot: Robot, task64, seeds: np.ndarray, cfg: SolveConfig, generator: torch.Generator | None,
             bounds: tuple[np.ndarray, np.ndarray] | None = None) -> LMOutput:
    """:func:`compiled_lm` of a tree robot's :class:`FramesTask` (``robot``: the solver robot)."""
    tree = _tree(robot)
    kinds, Rt, pt, mask = _frames_arrays(task64)
    seeds = np.ascontiguousarray(seeds, dtype=np.float64)
    B, S, n = seeds.shape
    # (one kernel signature: the limits as every target's box when none is given, read-only either way)
    lo, hi = (np.broadcast_to(tree.lo, (B, n)), np.broadcast_to(tree.hi, (B, n))) if bounds is None else bounds
    lo, hi = kernel_input(lo), kernel_input(hi)
    K = S if cfg.restarts else 0
    # (No targets: a floating base is placed on the targets in the kernel, when a draw is taken: most
    # targets take none, and the batched fit of them all cost Talos 10,000 ~10% of a solve.)
    pool = restart_seeds(robot, B * K, cfg, generator)
    pool = np.ascontiguousarray(np.clip(pool.double().cpu().numpy().reshape(B, K, n), lo[:, None], hi[:, None]))
    streams = _stream_starts(B, generator)
    out_q = seeds.copy()
    out_pe, out_re, out_score = (np.full((B, S), np.inf) for _ in range(3))
    out_conv = np.zeros((B, S), dtype=np.bool_)
    out_from_seed = np.ones((B, S), dtype=np.bool_)
    out_iters = np.zeros(B, dtype=np.int64)
    with _threads():
        _tree_solve_kernel(
            tree.arrays, tree.identity, tree.nb, lo, hi, tree.slo, tree.sspan, kinds,
            bool(task64.judges_rotation), Rt, pt, mask, seeds, pool, streams, *_lm_settings(cfg),
            out_q, out_pe, out_re, out_score, out_conv, out_from_seed, out_iters,
        )

    return _output(robot, out_q, out_pe, out_re, out_score, out_conv, out_from_seed, out_iters)


def tree_states(robot: Robot, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The kernel's end frames ``R (N, F, 3, 3)``, ``p (N, F, 3)`` [m] and LOCAL_WORLD_ALIGNED
    Jacobians ``J (N, F, 6, n)`` on the solver robot ``robot``'s variables ``x (N, n)`` (float64; a
    floating base's coordinates first), for the tests against Pinocchio and the torch path."""
    t = _tree(robot)
    return _tree_states_kernel(t.arrays, t.identity, t.nb, np.ascontiguousarray(x, dtype=np.float64))


def tree_residuals(robot: Robot, task64, x: np.ndarray):
    """The kernel's stacked residual ``e (N, m)``, its Jacobian ``(N, m, n)`` and the worst frame's
    scaled ``pos_err``, ``rot_err`` ``(N,)`` of a :class:`FramesTask` at ``x (N, n)`` (the solver
    robot's variables), for the tests against :meth:`FramesTask.evaluate`."""
    t = _tree(robot)
    kinds, Rt, pt, mask = _frames_arrays(task64)
    return _tree_residuals_kernel(t.arrays, t.identity, t.nb, kinds, Rt, pt, mask,
                                  np.ascontiguousarray(x, dtype=np.float64))


def tree_steps(robot: Robot, task64, x: np.ndarray, lam: np.ndarray, max_step: float) -> np.ndarray:
    """The tree kernel's LM step ``dx (N, n)`` at ``x (N, n)`` with ``lambda (N,)`` (as
    :func:`lm_steps`: damping ``lambda |e|^2 + 1e-10``, held joints, the ``max_step`` cap), for the
    tests against the batched LM's."""
    t = _tree(robot)
    kinds, Rt, pt, mask = _frames_arrays(task64)
    return _tree_steps_kernel(t.arrays, t.identity, t.nb, t.lo, t.hi, kinds, Rt, pt, mask,
                              np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(lam, dtype=np.float64),
                              float(max_step))


@njit(cache=True, nogil=True)
def _rodrigues(w0, w1, w2, M, left):
    """``M = I + a K + b K^2`` (``K = [w]x``): ``exp(w)`` (``a = sin t / t``, ``b = (1 - cos t) / t^2``)
    or, with ``left``, the left Jacobian ``J_l(w)`` (``a = (1 - cos t) / t^2``, ``b = (t - sin t) /
    t^3``), ``batchik.lie``'s series below 0.1 rad."""
    t2 = w0 * w0 + w1 * w1 + w2 * w2
    if t2 < 0.01:
        s_ = 1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42 * (1 - t2 / 72)))
        c_ = 0.5 - t2 / 24 * (1 - t2 / 30 * (1 - t2 / 56 * (1 - t2 / 90)))
        l_ = 1 / 6 - t2 / 120 * (1 - t2 / 42 * (1 - t2 / 72 * (1 - t2 / 110)))
    else:
        th = math.sqrt(t2)
        sn, cs = math.sin(th), math.cos(th)
        s_, c_, l_ = sn / th, (1 - cs) / t2, (th - sn) / (th * t2)
    a, b = (c_, l_) if left else (s_, c_)
    M[0, 0] = 1.0 + b * (w0 * w0 - t2)
    M[1, 1] = 1.0 + b * (w1 * w1 - t2)
    M[2, 2] = 1.0 + b * (w2 * w2 - t2)
    M[0, 1] = -a * w2 + b * w0 * w1
    M[1, 0] = a * w2 + b * w0 * w1
    M[0, 2] = a * w1 + b * w0 * w2
    M[2, 0] = -a * w1 + b * w0 * w2
    M[1, 2] = -a * w0 + b * w1 * w2
    M[2, 1] = a * w0 + b * w1 * w2


@njit(cache=True, nogil=True)
def _tree_state(tree, m):
    F, parents = tree[0], tree[1]
    nc = parents.shape[0]
    nf = F.shape[0] - nc
    return (np.empty(nc), np.empty((3, 3)), np.empty(3), np.empty((nc, 3, 3)), np.empty((nc, 3)), np.empty((3, nc)),
            np.empty((3, nc)), np.empty((nf, 3, 3)), np.empty((nf, 3)), np.zeros(m), np.zeros((nf, 3, 3)),
            np.zeros((nf, 3, 3)))


@njit(cache=True, nogil=True)
def _tree_fk(tree, identity, nb, x, st):
    """Every end frame ``FR``, ``Fp`` (and every joint's segment ``SR``, ``Sp``, axis ``Z[:, k]``,
    origin ``O[:, k]``) at the variables ``x``, in one pass over the tree, into the state ``st``."""
    F, parents, fparents, prismatic, cmap, coff = tree[0], tree[1], tree[2], tree[3], tree[6], tree[7]
    qc, Rb, pb, SR, Sp, Z, O, FR, Fp = st[0], st[1], st[2], st[3], st[4], st[5], st[6], st[7], st[8]
    nc = parents.shape[0]
    chain_values_jit(x, nb, cmap, coff, identity, qc)
    if nb:
        _rodrigues(x[3], x[4], x[5], Rb, False)
        pb[0], pb[1], pb[2] = x[0], x[1], x[2]
    else:
        for i in range(3):
            pb[i] = 0.0
            for j in range(3):
                Rb[i, j] = 1.0 if i == j else 0.0
    # (On indices, not views: numba counts each view on its owner, four of them a joint were ~half of
    # the pass; the products in the same order, so the same floats.)
    for i in range(nc + fparents.shape[0]):
        par = parents[i] if i < nc else fparents[i - nc]
        joint = i < nc
        f = i - nc
        for r in range(3):
            if par < 0:
                a0, a1, a2, pr = Rb[r, 0], Rb[r, 1], Rb[r, 2], pb[r]
            else:
                a0, a1, a2, pr = SR[par, r, 0], SR[par, r, 1], SR[par, r, 2], Sp[par, r]
            v = pr + a0 * F[i, 0, 3] + a1 * F[i, 1, 3] + a2 * F[i, 2, 3]
            c0 = a0 * F[i, 0, 0] + a1 * F[i, 1, 0] + a2 * F[i, 2, 0]
            c1 = a0 * F[i, 0, 1] + a1 * F[i, 1, 1] + a2 * F[i, 2, 1]
            c2 = a0 * F[i, 0, 2] + a1 * F[i, 1, 2] + a2 * F[i, 2, 2]
            if not joint:
                Fp[f, r], FR[f, r, 0], FR[f, r, 1], FR[f, r, 2] = v, c0, c1, c2
                continue
            Z[r, i], O[r, i] = c2, v
            SR[i, r, 2] = c2
            if prismatic[i]:
                SR[i, r, 0], SR[i, r, 1] = c0, c1
                Sp[i, r] = v + qc[i] * c2
            else:
                Sp[i, r] = v
                SR[i, r, 0], SR[i, r, 1] = c0, c1
        if joint and not prismatic[i]:
            turn_about_z_jit(SR, i, qc[i])


@njit(cache=True, nogil=True)
def _frame_jacobian(tree, identity, nb, f, st, Jl, J6):
    """End frame ``f``'s LOCAL_WORLD_ALIGNED Jacobian ``J6 (6, n)`` on the variables (``Jl``: the
    base's ``J_l(w)``, already computed): the columns of the variables that move it (``fcols[f]``),
    the others left as they are."""
    prismatic, lists, counts, cmap, fcols, fcount = tree[3], tree[4], tree[5], tree[6], tree[8], tree[9]
    pb, Z, O, Fp = st[2], st[5], st[6], st[8]
    if not identity:  # (accumulated below)
        for t in range(fcount[f]):
            j = fcols[f, t]
            for r in range(6):
                J6[r, j] = 0.0
    p0, p1, p2 = Fp[f, 0], Fp[f, 1], Fp[f, 2]
    if nb:
        d0, d1, d2 = p0 - pb[0], p1 - pb[1], p2 - pb[2]
        for k in range(3):
            for r in range(6):
                J6[r, k] = 1.0 if r == k else 0.0
            j0, j1, j2 = Jl[0, k], Jl[1, k], Jl[2, k]
            J6[0, 3 + k] = j1 * d2 - j2 * d1
            J6[1, 3 + k] = j2 * d0 - j0 * d2
            J6[2, 3 + k] = j0 * d1 - j1 * d0
            J6[3, 3 + k], J6[4, 3 + k], J6[5, 3 + k] = j0, j1, j2
    for t in range(counts[f]):
        k = lists[f, t]
        z0, z1, z2 = Z[0, k], Z[1, k], Z[2, k]
        if prismatic[k]:
            c0, c1, c2, c3, c4, c5 = z0, z1, z2, 0.0, 0.0, 0.0
        else:
            a0, a1, a2 = p0 - O[0, k], p1 - O[1, k], p2 - O[2, k]
            c0, c1, c2 = z1 * a2 - z2 * a1, z2 * a0 - z0 * a2, z0 * a1 - z1 * a0
            c3, c4, c5 = z0, z1, z2
        if identity:
            j = nb + k
            J6[0, j], J6[1, j], J6[2, j], J6[3, j], J6[4, j], J6[5, j] = c0, c1, c2, c3, c4, c5
        else:
            for v in range(cmap.shape[1]):
                w = cmap[k, v]
                if w != 0.0:
                    j = nb + v
                    J6[0, j] += w * c0
                    J6[1, j] += w * c1
                    J6[2, j] += w * c2
                    J6[3, j] += w * c3
                    J6[4, j] += w * c4
                    J6[5, j] += w * c5


@njit(cache=True, nogil=True)
def _tree_task_jacobian(tree, identity, nb, kinds, mask_b, x, st, Jl, J6, Je):
    """The stacked task Jacobian ``Je (m, n)`` at the state ``st`` (its residual's ``A``, ``D``
    computed): each frame's ``W Jlog6 J_local`` or ``w_p Jv`` in its rows, a masked frame's zero. Only
    a frame's own columns are written: the others of its rows stay zero from the start."""
    kind, wp, wr, _, _, _, rows = kinds
    FR, A, D = st[7], st[10], st[11]
    if nb:
        _rodrigues(x[3], x[4], x[5], Jl, True)
    for f in range(kind.shape[0]):
        r0, r1 = rows[f], rows[f + 1]
        if not mask_b[f]:
            for r in range(r0, r1):
                for t in range(tree[9][f]):
                    Je[r, tree[8][f, t]] = 0.0
            continue
        _frame_jacobian(tree, identity, nb, f, st, Jl, J6)
        _frame_task_jacobian(kind[f], wp[f], wr[f], f, r0, FR, A, D, J6, Je, tree[8], tree[9][f])


@njit(cache=True, nogil=True)
def _tree_evaluate(tree, identity, nb, kinds, Rt, pt, mask_b, x, st):
    """FK and the stacked residual at ``x``: returns ``(cost |e|^2, pos_err, rot_err)``, the worst
    frame's errors scaled by its tolerances (a rotation where its kind judges it; masked frames 0)."""
    kind, wp, wr, judge, pscale, rscale, rows = kinds
    _tree_fk(tree, identity, nb, x, st)
    FR, Fp, e, A, D = st[7], st[8], st[9], st[10], st[11]
    pe_w, re_w = 0.0, 0.0
    for f in range(kind.shape[0]):
        r0, r1 = rows[f], rows[f + 1]
        if not mask_b[f]:
            for r in range(r0, r1):
                e[r] = 0.0
            continue
        pe, re = _residual(kind[f], wp[f], wr[f], Rt[f], pt[f], FR[f], Fp[f], e[r0:r1], A[f], D[f])
        pe_w = max(pe_w, pe * pscale[f])
        if judge[f]:
            re_w = max(re_w, re * rscale[f])
    cost = 0.0
    for i in range(e.shape[0]):
        cost += e[i] * e[i]
    if cost != cost:
        cost = math.inf
    return cost, pe_w, re_w


@njit(cache=True, nogil=True)
def _wrap_base(x):
    """``kinematics.wrap_base_rotation`` of one problem's variables, in place: a rotation vector
    longer than pi turned into the same rotation's of angle in [-pi, pi]."""
    a = math.sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5])
    if a > math.pi:
        f = ((a + math.pi) % (2 * math.pi) - math.pi) / max(a, 1e-12)
        x[3] *= f
        x[4] *= f
        x[5] *= f


@njit(cache=True, nogil=True)
def _align_base(tree, identity, kinds, Rt, pt, mask_b, x, st):
    """``seeding.align_base`` of one problem in place: the floating base's coordinates that best lay
    the frames (at ``x``'s joints, the base at the origin) onto the row's targets (Kabsch, with the
    judged frames' rotations weighted ``ALIGN_ROT_WEIGHT``)."""
    judge = kinds[3]
    for j in range(6):
        x[j] = 0.0
    _tree_fk(tree, identity, 6, x, st)
    FR, Fp = st[7], st[8]
    nf = Fp.shape[0]
    ws, cb, tb = 0.0, np.zeros(3), np.zeros(3)
    for f in range(nf):
        if mask_b[f]:
            ws += 1.0
            for i in range(3):
                cb[i] += Fp[f, i]
                tb[i] += pt[f, i]
    ws = max(ws, 1e-12)
    for i in range(3):
        cb[i] /= ws
        tb[i] /= ws
    H = np.zeros((3, 3))
    for f in range(nf):
        if not mask_b[f]:
            continue
        a = ALIGN_ROT_WEIGHT if judge[f] else 0.0
        for i in range(3):
            for j in range(3):
                H[i, j] += (Fp[f, i] - cb[i]) * (pt[f, j] - tb[j])
                if a:
                    H[i, j] += a * (FR[f, i, 0] * Rt[f, j, 0] + FR[f, i, 1] * Rt[f, j, 1] + FR[f, i, 2] * Rt[f, j, 2])
    U, _, Vh = np.linalg.svd(H)
    R = np.empty((3, 3))  # V diag(1, 1, det(V U^T)) U^T
    for i in range(3):
        for j in range(3):
            R[i, j] = Vh[0, i] * U[j, 0] + Vh[1, i] * U[j, 1] + Vh[2, i] * U[j, 2]
    det = (R[0, 0] * (R[1, 1] * R[2, 2] - R[1, 2] * R[2, 1]) - R[0, 1] * (R[1, 0] * R[2, 2] - R[1, 2] * R[2, 0])
           + R[0, 2] * (R[1, 0] * R[2, 1] - R[1, 1] * R[2, 0]))
    if det < 0:
        for i in range(3):
            for j in range(3):
                R[i, j] -= 2.0 * Vh[2, i] * U[j, 2]
    w0, w1, w2 = _log3(R)
    for i in range(3):
        x[i] = tb[i] - (R[i, 0] * cb[0] + R[i, 1] * cb[1] + R[i, 2] * cb[2])
    x[3], x[4], x[5] = w0, w1, w2


@njit(cache=True, nogil=True)
def _tree_run_seed(tree, identity, nb, lo, hi, kinds, judge_rot, Rt, pt, mask_b, q, budget, first,
                   attempt_iters, restarts, init_damping, max_damping, max_step, ptol, rtol, polish_iters,
                   qt, st, sb, Jl, J6, Je, free, dq, Ms, xs, Gs):
    """:func:`_run_seed` on a tree: one seed's LM from ``q`` (updated in place); returns ``(pos_err,
    rot_err, converged, iterations)``."""
    n = q.shape[0]
    cost, pe, re = _tree_evaluate(tree, identity, nb, kinds, Rt, pt, mask_b, q, st)
    jac, normal = False, False  # (Gs holds Je Je^T once a step at this Je was taken)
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
            break
        if it >= budget:
            break
        it += 1
        if not jac:
            _tree_task_jacobian(tree, identity, nb, kinds, mask_b, q, st, Jl, J6, Je)
            jac, normal = True, False
        big = _tree_held_step_cached(tree, kinds[6], Je, st[9], lam * cost + MIN_DAMPING, q, lo, hi, max_step, free,
                                     dq, Ms, xs, Gs, normal)
        normal = True
        cost_t, pe_t, re_t = math.inf, 0.0, 0.0
        if big == big:
            clip_trial_jit(q, dq, lo, hi, qt)
            if nb:
                _wrap_base(qt)
            cost_t, pe_t, re_t = _tree_evaluate(tree, identity, nb, kinds, Rt, pt, mask_b, qt, sb)
        accepted = cost_t < cost
        if accepted:
            lam = next_damping_jit(lam, True, MIN_DAMPING)
            patience = next_patience_jit(cost, cost_t, patience)
            for j in range(n):
                q[j] = qt[j]
            st, sb = sb, st
            cost, pe, re = cost_t, pe_t, re_t
            jac = False
        else:
            lam = next_damping_jit(lam, False, MIN_DAMPING)
            patience = next_patience_jit(cost, cost_t, patience)
    return pe, re, conv, it


@njit(cache=True, nogil=True, parallel=True)
def _tree_solve_kernel(tree, identity, nb, lo, hi, slo, sspan, kinds, judge_rot, Rt, pt, mask, seeds, pool, streams,
                       max_iters, attempt_iters, restarts, stop_when_solved, init_damping, max_damping, max_step,
                       ptol, rtol, pos_tol, rot_tol, polish_iters,
                       out_q, out_pe, out_re, out_score, out_conv, out_from_seed, out_iters):
    """Every target's LM; ``lo``, ``hi (B, n)``: each target's box (the limits, or a narrower one)."""
    B, S, n = seeds.shape
    m = kinds[6][-1]
    budget = S * max_iters
    for b in prange(B):
        lob, hib = lo[b], hi[b]
        q, qt = np.empty(n), np.empty(n)
        st, sb = _tree_state(tree, m), _tree_state(tree, m)
        Jl, J6, Je = np.empty((3, 3)), np.empty((6, n)), np.zeros((m, n))
        free, dq = np.empty(n, dtype=np.bool_), np.empty(n)
        k = max(n, m)
        Ms, xs, Gs = np.empty((k, k)), np.empty(k), np.empty((m, m))
        draw, solved, iters = 0, False, 0
        while True:
            drawn = _draw_seed(b, draw, seeds, pool, slo, sspan, streams, q)
            if drawn:  # (a draw in the sampling bounds, into a box narrower than the limits; else a no-op)
                for j in range(n):
                    q[j] = min(max(q[j], lob[j]), hib[j])
            if nb and (drawn or draw >= S):  # a restart, the pool's or the stream's: placed on the targets
                _align_base(tree, identity, kinds, Rt[b], pt[b], mask[b], q, st)
            left = min(max_iters, budget - iters)
            pe, re, conv, used = _tree_run_seed(
                tree, identity, nb, lob, hib, kinds, judge_rot, Rt[b], pt[b], mask[b], q, left, draw == 0,
                attempt_iters, restarts, init_damping, max_damping, max_step, ptol, rtol, polish_iters,
                qt, st, sb, Jl, J6, Je, free, dq, Ms, xs, Gs)
            iters += used
            _keep_seed(b, draw, S, q, pe, re, conv, pos_tol, rot_tol, judge_rot, out_q, out_score, out_pe, out_re,
                       out_conv, out_from_seed)
            solved = solved or conv
            if not _draws_again(draw, S, solved, stop_when_solved, restarts, budget - iters):
                break
            draw += 1
        out_iters[b] = iters


@njit(cache=True, nogil=True)
def _tree_states_kernel(tree, identity, nb, x):
    N, n = x.shape
    nc = tree[1].shape[0]
    nf = tree[0].shape[0] - nc
    R_out, p_out, J_out = np.empty((N, nf, 3, 3)), np.empty((N, nf, 3)), np.empty((N, nf, 6, n))
    st = _tree_state(tree, 6 * nf)
    Jl, J6 = np.empty((3, 3)), np.empty((6, n))
    for s in range(N):
        _tree_fk(tree, identity, nb, x[s], st)
        if nb:
            _rodrigues(x[s, 3], x[s, 4], x[s, 5], Jl, True)
        for f in range(nf):
            J6[:] = 0.0
            _frame_jacobian(tree, identity, nb, f, st, Jl, J6)
            J_out[s, f] = J6
        R_out[s], p_out[s] = st[7], st[8]
    return R_out, p_out, J_out


@njit(cache=True, nogil=True)
def _tree_residuals_kernel(tree, identity, nb, kinds, Rt, pt, mask, x):
    N, n = x.shape
    m = kinds[6][-1]
    e_out, J_out, pe_out, re_out = np.empty((N, m)), np.empty((N, m, n)), np.empty(N), np.empty(N)
    st = _tree_state(tree, m)
    Jl, J6, Je = np.empty((3, 3)), np.empty((6, n)), np.zeros((m, n))
    for s in range(N):
        _, pe_out[s], re_out[s] = _tree_evaluate(tree, identity, nb, kinds, Rt[s], pt[s], mask[s], x[s], st)
        _tree_task_jacobian(tree, identity, nb, kinds, mask[s], x[s], st, Jl, J6, Je)
        e_out[s], J_out[s] = st[9], Je
    return e_out, J_out, pe_out, re_out


@njit(cache=True, nogil=True)
def _frame_task_jacobian(kind, wp, wr, f, r0, FR, A, D, J, Je, cols, count):
    """:func:`_task_jacobian` of frame ``f`` (its ``FR[f]``, ``A[f]``, ``D[f]``) into its rows ``Je[r0:r0 +
    6]`` (3 for a position), on its own columns ``cols[f, :count]`` only. (On indices, not views: the
    five views a frame were ~40% of the stacked Jacobian.)"""
    if kind == _POSITION:
        for r in range(3):
            for t in range(count):
                j = cols[f, t]
                Je[r0 + r, j] = wp * J[r, j]
        return
    g00 = A[f, 0, 0] * FR[f, 0, 0] + A[f, 0, 1] * FR[f, 0, 1] + A[f, 0, 2] * FR[f, 0, 2]
    g01 = A[f, 0, 0] * FR[f, 1, 0] + A[f, 0, 1] * FR[f, 1, 1] + A[f, 0, 2] * FR[f, 1, 2]
    g02 = A[f, 0, 0] * FR[f, 2, 0] + A[f, 0, 1] * FR[f, 2, 1] + A[f, 0, 2] * FR[f, 2, 2]
    g10 = A[f, 1, 0] * FR[f, 0, 0] + A[f, 1, 1] * FR[f, 0, 1] + A[f, 1, 2] * FR[f, 0, 2]
    g11 = A[f, 1, 0] * FR[f, 1, 0] + A[f, 1, 1] * FR[f, 1, 1] + A[f, 1, 2] * FR[f, 1, 2]
    g12 = A[f, 1, 0] * FR[f, 2, 0] + A[f, 1, 1] * FR[f, 2, 1] + A[f, 1, 2] * FR[f, 2, 2]
    g20 = A[f, 2, 0] * FR[f, 0, 0] + A[f, 2, 1] * FR[f, 0, 1] + A[f, 2, 2] * FR[f, 0, 2]
    g21 = A[f, 2, 0] * FR[f, 1, 0] + A[f, 2, 1] * FR[f, 1, 1] + A[f, 2, 2] * FR[f, 1, 2]
    g22 = A[f, 2, 0] * FR[f, 2, 0] + A[f, 2, 1] * FR[f, 2, 1] + A[f, 2, 2] * FR[f, 2, 2]
    d00, d01, d02 = D[f, 0, 0], D[f, 0, 1], D[f, 0, 2]
    d10, d11, d12 = D[f, 1, 0], D[f, 1, 1], D[f, 1, 2]
    d20, d21, d22 = D[f, 2, 0], D[f, 2, 1], D[f, 2, 2]
    for t in range(count):
        j = cols[f, t]
        v0, v1, v2 = J[0, j], J[1, j], J[2, j]
        a0, a1, a2 = J[3, j], J[4, j], J[5, j]
        c0 = g00 * a0 + g01 * a1 + g02 * a2
        c1 = g10 * a0 + g11 * a1 + g12 * a2
        c2 = g20 * a0 + g21 * a1 + g22 * a2
        Je[r0, j] = wp * (g00 * v0 + g01 * v1 + g02 * v2 + d00 * c0 + d01 * c1 + d02 * c2)
        Je[r0 + 1, j] = wp * (g10 * v0 + g11 * v1 + g12 * v2 + d10 * c0 + d11 * c1 + d12 * c2)
        Je[r0 + 2, j] = wp * (g20 * v0 + g21 * v1 + g22 * v2 + d20 * c0 + d21 * c1 + d22 * c2)
        Je[r0 + 3, j], Je[r0 + 4, j], Je[r0 + 5, j] = wr * c0, wr * c1, wr * c2


@njit(cache=True, nogil=True)
def _tree_normal_rows(tree, rows, Je, free, A, G, reuse):
    """The row form's ``Je Je^T`` (lower triangle) over the ``free`` variables into ``A``: the products
    of two frames' rows over the variables they share only (the others are zero in one of them).
    ``reuse``: ``G`` holds the products over every variable, and a block of two frames that share no
    held variable is copied from it (the same sums): a held joint is a limb's, its frame's blocks
    only are summed again (Talos: 3 of 4 steps hold a joint on a limit and solve again).

    Six sums side by side, three rows (a frame has 6 or 3) by two columns, each summed in the order
    of one at a time (the same floats): one sum's chain of dependent additions was latency-bound,
    twice as slow."""
    pair, pcount = tree[10], tree[11]
    nf = rows.shape[0] - 1
    for f in range(nf):
        for i in range(rows[f], rows[f + 1], 3):
            for g in range(f + 1):
                c1 = min(rows[g + 1], i + 3)  # (the diagonal block: its lower triangle stored below)
                if reuse:
                    every = True
                    for t in range(pcount[f, g]):
                        if not free[pair[f, g, t]]:
                            every = False
                            break
                    if every:
                        for c in range(rows[g], c1):
                            for r in range(3):
                                if c <= i + r:
                                    A[i + r, c] = G[i + r, c]
                        continue
                for c in range(rows[g], c1, 2):
                    two = c + 1 < c1
                    d = c + 1 if two else c
                    s0, s1, s2, u0, u1, u2 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
                    for t in range(pcount[f, g]):
                        j = pair[f, g, t]
                        if free[j]:
                            v, w = Je[c, j], Je[d, j]
                            a0, a1, a2 = Je[i, j], Je[i + 1, j], Je[i + 2, j]
                            s0 += a0 * v
                            s1 += a1 * v
                            s2 += a2 * v
                            u0 += a0 * w
                            u1 += a1 * w
                            u2 += a2 * w
                    if c <= i:
                        A[i, c] = s0
                    if c <= i + 1:
                        A[i + 1, c] = s1
                    A[i + 2, c] = s2
                    if two:
                        if d <= i:
                            A[i, d] = u0
                        if d <= i + 1:
                            A[i + 1, d] = u1
                        A[i + 2, d] = u2


@njit(cache=True, nogil=True)
def _tree_rows_solve(tree, rows, Je, e, d, free, dq, A, x):
    """The row form's solve, ``A`` holding :func:`_tree_normal_rows`: ``(A + d I) x = e`` by Cholesky,
    then ``dq = -Je^T x`` frame by frame over its own columns."""
    m, n = Je.shape
    fcols, fcount = tree[8], tree[9]
    for i in range(m):
        A[i, i] += d
        x[i] = e[i]
    cholesky_solve_jit(A, x, m)
    for j in range(n):
        dq[j] = 0.0
    for f in range(rows.shape[0] - 1):
        for t in range(fcount[f]):
            j = fcols[f, t]
            if free[j]:
                s = 0.0
                for i in range(rows[f], rows[f + 1]):
                    s += Je[i, j] * x[i]
                dq[j] -= s


@njit(cache=True, nogil=True)
def _treedamped_solve_jit(tree, rows, Je, e, d, free, dq, A, x):
    """:func:`batchik.solver.step.damped_solve_jit` of a tree's stacked ``Je (m, n)``: in the row form (``n >= m``) the
    products of two frames' rows over the variables they share only (the others are zero in one of
    them); the column form as :func:`batchik.solver.step.damped_solve_jit` (on ``Je``'s zeros)."""
    m, n = Je.shape
    if n < m:
        damped_solve_jit(Je, e, m, d, free, dq, A, x)
        return
    _tree_normal_rows(tree, rows, Je, free, A, A, False)
    _tree_rows_solve(tree, rows, Je, e, d, free, dq, A, x)


@njit(cache=True, nogil=True)
def _tree_held_step(tree, rows, Je, e, d, q, lo, hi, max_step, free, dq, A, x):
    """:func:`_held_step` on a tree's stacked system (:func:`_tree_damped_solve`)."""
    n = q.shape[0]
    for j in range(n):
        free[j] = True
    _treedamped_solve_jit(tree, rows, Je, e, d, free, dq, A, x)
    if hold_pushed_joints_jit(q, lo, hi, dq, free):
        _treedamped_solve_jit(tree, rows, Je, e, d, free, dq, A, x)
    return cap_step_jit(dq, max_step)


@njit(cache=True, nogil=True)
def _tree_held_step_cached(tree, rows, Je, e, d, q, lo, hi, max_step, free, dq, A, x, G, have):
    """:func:`_tree_held_step` with the row form's ``Je Je^T`` kept in ``G (m, m)`` (computed unless
    ``have``): a rejected trial's next step changes the damping only (a quarter of the iterations),
    and the products were half of a step. The same floats as :func:`_tree_held_step`."""
    m, n = Je.shape
    if n < m:
        return _tree_held_step(tree, rows, Je, e, d, q, lo, hi, max_step, free, dq, A, x)
    for j in range(n):
        free[j] = True
    if not have:
        _tree_normal_rows(tree, rows, Je, free, G, G, False)
    for i in range(m):
        for c in range(i + 1):
            A[i, c] = G[i, c]
    _tree_rows_solve(tree, rows, Je, e, d, free, dq, A, x)
    if hold_pushed_joints_jit(q, lo, hi, dq, free):  # (solved again: G's blocks without a held variable kept)
        _tree_normal_rows(tree, rows, Je, free, A, G, True)
        _tree_rows_solve(tree, rows, Je, e, d, free, dq, A, x)
    return cap_step_jit(dq, max_step)


@njit(cache=True, nogil=True)
def _tree_steps_kernel(tree, identity, nb, lo, hi, kinds, Rt, pt, mask, x, lam, max_step):
    N, n = x.shape
    m = kinds[6][-1]
    out = np.empty((N, n))
    st = _tree_state(tree, m)
    Jl, J6, Je = np.empty((3, 3)), np.empty((6, n)), np.zeros((m, n))
    k = max(n, m)
    free, dq, Ms, xs = np.empty(n, dtype=np.bool_), np.empty(n), np.empty((k, k)), np.empty(k)
    Gs = np.empty((m, m))
    for s in range(N):
        cost, _, _ = _tree_evaluate(tree, identity, nb, kinds, Rt[s], pt[s], mask[s], x[s], st)
        _tree_task_jacobian(tree, identity, nb, kinds, mask[s], x[s], st, Jl, J6, Je)
        # (the solve kernel's own step: a held joint's second solve reuses the blocks it leaves alone)
        _tree_held_step_cached(tree, kinds[6], Je, st[9], lam[s] * cost + MIN_DAMPING, x[s], lo, hi, max_step, free,
                               dq, Ms, xs, Gs, False)
        out[s] = dq
    return out


# ----- trees with a collision task -------------------------------------------------------------
# The collision pass of a tree (``batchik.solver.pipeline``'s second pass): each seed's LM on the
# frame task with the collision task's hinge rows stacked under it (``compiled_collision``: the torch
# task's rows and exact Jacobians), as the batched LM stacks them. The spheres cover the meshes with
# centimetres to spare (Talos's overlap at every configuration clear on the meshes), so a seed whose
# rows stall, or that has spent half its budget with them, drops them and finishes on the frame task
# alone, the meshes deciding afterwards (the batched LM's release). Every one of the ``S`` seeds is
# iterated (each converged one a candidate for the meshes), without restarts.


def tree_collision_lm(robot: Robot, task64, collision, seeds: np.ndarray, cfg: SolveConfig) -> LMOutput:
    """The collision pass on a tree (``robot``: the solver robot) from ``seeds (B, S, n)``: the
    :class:`FramesTask` ``task64`` with ``collision``'s rows stacked (see above); ``depth`` is each
    answer's sphere depth (its ranking among the candidates). A serial chain's :class:`PoseTask` or
    :class:`PositionTask` runs the same kernel as a tree of one frame (its constants are a tree's)."""
    from .compiled_collision import collision_arrays

    tree = _tree(robot)
    kinds, Rt, pt, mask = _one_frame_arrays(task64) if robot.serial else _frames_arrays(task64)
    geo, wld, wrow, mc = collision_arrays(robot, collision)
    seeds = np.ascontiguousarray(np.clip(seeds, tree.lo, tree.hi), dtype=np.float64)
    B, S, n = seeds.shape
    out_q = seeds.copy()
    out_pe, out_re, out_depth = (np.full((B, S), np.inf) for _ in range(3))
    out_conv = np.zeros((B, S), dtype=np.bool_)
    out_iters = np.zeros(B, dtype=np.int64)
    polish_iters = cfg.refine_iters if cfg.refine else 0
    ptol, rtol = converge_tolerances(cfg)
    with _threads():
        _tree_collision_kernel(
            tree.arrays, tree.identity, tree.nb, tree.lo, tree.hi, kinds, bool(task64.judges_rotation), Rt, pt, mask,
            seeds, geo, wld, wrow, mc, float(collision.margin), float(collision.weight), cfg.max_iters,
            max(1, cfg.max_iters // 2), cfg.init_damping, cfg.max_damping, cfg.max_step, ptol, rtol, polish_iters,
            out_q, out_pe, out_re, out_depth, out_conv, out_iters)

    return LMOutput.from_host(robot.device, q=out_q, pos_err=out_pe, rot_err=out_re, converged=out_conv,
                              iterations=out_iters, depth=out_depth)


_CHAIN_FRAME_ROUNDS = 3
_CHAIN_COLLISION_ROUNDS = 3
"""Rounds of a serial chain's collision pass (:func:`chain_collision_lm`): first on the frame task
alone (every seed to its end, a few microseconds a seed), then with the collision task stacked
(~100x that a seed). Panda in a cell (a table, a shelf, spheres, a capsule), 10,000 targets: ~400
without a clear first answer, ~50 after the first round, 9, 2, none after the first stacked round;
stacked rounds alone, S seeds each, left 2 colliding after four, at ~15 ms a target (under load)."""

_CHAIN_ROUND_WIDTH = 512
_CHAIN_ROUND_SEEDS = (64, 16)
"""Seeds a round after the first spreads over the targets left, and the most a target takes on the
frame task alone / stacked (never fewer than ``S``): the last few targets, whose answers collide
again and again, get a wider search at little cost, as the batched LM's spare problems give them."""


def chain_collision_lm(robot: Robot, task64: FrameTask, collision, seeds: np.ndarray, cfg: SolveConfig,
                       generator: torch.Generator | None, verify=None) -> LMOutput:
    """A serial chain's collision pass from ``seeds (B, S, dof)``, in rounds while ``verify`` (the
    meshes' check, as :func:`batchik.solver.lm.lm_solve` takes it) clears no converged answer of a
    target: ``_CHAIN_FRAME_ROUNDS`` on the frame task alone (:func:`compiled_lm`, every seed iterated,
    each converged one a candidate), then ``_CHAIN_COLLISION_ROUNDS`` with the collision task stacked
    (:func:`tree_collision_lm`); each round after the first from fresh seeds
    (:func:`~batchik.solver.lm.restart_seeds`, clear spheres for a stacked round), ``_CHAIN_ROUND_WIDTH``
    of them over the targets left, as a per-target loop re-solves a colliding answer. A target keeps
    the ``S`` best slots of its round with a clear answer (else the first round's), the cleared answers
    first, with depth 0, so that the finish judges them first; a target that no frame round brings to
    its pose takes no stacked one. Without ``verify``: :func:`tree_collision_lm` alone."""
    if verify is None:
        return tree_collision_lm(robot, task64, collision, seeds, cfg)
    every_seed = replace(cfg, stop_when_solved=False)
    B, S, dof = seeds.shape
    todo = torch.arange(B)
    reached = torch.zeros(B, dtype=torch.bool)
    out: dict = {}
    for rnd in range(_CHAIN_FRAME_ROUNDS + _CHAIN_COLLISION_ROUNDS):
        stacked = rnd >= _CHAIN_FRAME_ROUNDS
        W = S
        if rnd:
            W = max(S, min(_CHAIN_ROUND_SEEDS[stacked], _CHAIN_ROUND_WIDTH // len(todo)))
            every = todo.repeat_interleave(W)
            fresh = restart_seeds(robot, len(every), cfg, generator,
                                  collision.take(every.to(robot.device)) if stacked else None)
            seeds = host64(fresh).reshape(len(todo), W, dof)
        rows = task64.take(todo.to(task64.R.device))
        cur = (tree_collision_lm(robot, rows, collision.take(todo.to(robot.device)), seeds, cfg) if stacked
               else compiled_lm(robot, rows, seeds, every_seed, generator))
        conv = cur.converged.cpu()
        b, s = torch.nonzero(conv, as_tuple=True)  # (b indexes todo)
        clear = np.asarray(verify(todo[b], cur.q.cpu()[b, s]), dtype=bool) if len(b) else np.zeros(0, dtype=bool)
        cleared = torch.from_numpy(clear)
        ok = torch.zeros(len(todo), W, dtype=torch.bool)
        ok[b[cleared], s[cleared]] = True
        found = ok.any(1)
        depth = torch.where(ok, 0.0, cur.depth.cpu())
        keep = torch.arange(S).expand(len(todo), S)
        if W > S:  # the cleared answers first, then the converged ones, then the others by their errors
            score = torch.maximum(cur.pos_err.cpu() / cfg.pos_tol, cur.rot_err.cpu() / cfg.rot_tol)
            keep = torch.argsort(torch.where(ok, -1.0, torch.where(conv, 0.0, 1.0 + score)), dim=1, stable=True)[:, :S]
        picked = {"q": torch.gather(cur.q.cpu(), 1, keep[..., None].expand(-1, -1, dof)),
                  "depth": torch.gather(depth, 1, keep), "converged": torch.gather(conv, 1, keep)}
        for name in ("pos_err", "rot_err"):
            picked[name] = torch.gather(getattr(cur, name).cpu(), 1, keep)
        if rnd == 0:
            out = {**picked, "iterations": cur.iterations.cpu().clone(), "from_seed": cur.from_seed.cpu().clone()}
        else:  # this round's slots for the targets it cleared
            t, r = todo[found], torch.nonzero(found)[:, 0]
            for name, v in picked.items():
                out[name][t] = v[r]
            out["from_seed"][t] = False
            out["iterations"][todo] += cur.iterations.cpu()
        reached[todo[conv.any(1)]] = True
        todo = todo[~found]
        if rnd == _CHAIN_FRAME_ROUNDS - 1:  # the stacked rounds (~100x a seed) for the answers that collide:
            todo = todo[reached[todo]]  # a target no frame round reached is most likely out of reach
        if len(todo) == 0:
            break
    return LMOutput(**out, polished=True)


def tree_collision_rows(robot: Robot, collision, x: np.ndarray):
    """The compiled collision rows at the solver robot's variables ``x (N, n)`` (float64): ``residual
    (N, m)`` (the deepest ``weight * h``, in no order, zeros past the active ones), its Jacobian ``(N,
    m, n)``, ``cost (N,)`` and ``depth (N,)``, for the tests against the torch task and finite
    differences."""
    from .compiled_collision import collision_arrays

    t = _tree(robot)
    geo, wld, wrow, mc = collision_arrays(robot, collision)
    return _tree_collision_rows_kernel(t.arrays, t.identity, t.nb, geo, wld, wrow, mc, float(collision.margin),
                                       float(collision.weight), np.ascontiguousarray(x, dtype=np.float64))


@njit(cache=True, nogil=True)
def _tree_collision_work(geo, mc):
    K, L = geo[1].shape[0], geo[4].shape[0]
    return (np.empty((K, 3)), np.empty((L, 3)), np.zeros(mc), np.zeros(mc, dtype=np.int64),
            np.zeros(mc, dtype=np.int64), np.zeros((mc, 3)), np.zeros(mc, dtype=np.bool_))


@njit(cache=True, nogil=True)
def _tree_collision_evaluate(tree, identity, nb, kinds, Rt, pt, mask_b, x, st, geo, wld, row, margin, use, cs):
    """FK, the frame residual and (with ``use``) the collision rows at ``x``: returns ``(frame cost,
    sum h^2, depth, rows kept, pos_err, rot_err)`` (no rows: ``0, 0, 0``)."""
    cost_f, pe, re = _tree_evaluate(tree, identity, nb, kinds, Rt, pt, mask_b, x, st)
    if not use:
        return cost_f, 0.0, 0.0, 0, pe, re
    sq, depth, count = collision_rows_jit(geo, wld, row, margin, st[1], st[2], st[3], st[4], cs[0], cs[1], cs[2],
                                          cs[3], cs[4], cs[5], cs[6])
    return cost_f, sq, depth, count, pe, re


@njit(cache=True, nogil=True)
def _tree_collision_system(tree, identity, nb, kinds, mask_b, x, st, geo, weight, use, cs, count, Jl, J6, E, JE,
                           Ja, Jb):
    """The stacked residual ``E`` and Jacobian ``JE`` (frame rows, then the collision rows; zero
    without ``use``)."""
    mf = kinds[6][-1]
    _tree_task_jacobian(tree, identity, nb, kinds, mask_b, x, st, Jl, J6, JE[:mf])
    e = st[9]
    for i in range(mf):
        E[i] = e[i]
    mc = E.shape[0] - mf
    if use:
        collision_jacobian_jit(geo, tree[3], tree[6], identity, nb, st[2], st[5], st[6], Jl, cs[0], cs[3], cs[4],
                               cs[5], cs[6], count, weight, JE[mf:], Ja, Jb)
    for r in range(mc):
        E[mf + r] = weight * cs[2][r] if use and r < count else 0.0
        if not use:
            for j in range(JE.shape[1]):
                JE[mf + r, j] = 0.0


@njit(cache=True, nogil=True)
def _tree_collision_run_seed(tree, identity, nb, lo, hi, kinds, judge_rot, Rt, pt, mask_b, geo, wld, row, margin,
                             weight, q, budget, collision_iters, init_damping, max_damping, max_step, ptol, rtol,
                             polish_iters, qt, st, sb, cs, cb, Jl, J6, E, JE, Ja, Jb, free, dq, Ms, xs):
    """One seed's LM with the collision rows stacked until they stall or ``collision_iters`` pass,
    then on the frame task alone; returns ``(pos_err, rot_err, converged, iterations, depth)``
    (``depth`` at the answer, the rows evaluated there)."""
    n = q.shape[0]
    use = True
    cost_f, sq, depth, count, pe, re = _tree_collision_evaluate(tree, identity, nb, kinds, Rt, pt, mask_b, q, st, geo,
                                                               wld, row, margin, use, cs)
    w2 = weight * weight
    cost = cost_f + w2 * sq
    jac = False
    lam, patience, polished, accepted, it = init_damping, 0, -1, True, 0
    conv = False
    while True:
        conv = within_jit(pe, re, ptol, rtol, judge_rot) and (not use or depth <= 0.0)
        if conv:
            polished += 1
            if polish_done_jit(cost, polished, accepted, polish_iters):
                break
        elif it > 0 and (stalled_jit(patience, lam, cost, max_damping) or (use and it >= collision_iters)):
            if not use:
                break
            use = False  # the frame task alone from here: the meshes decide
            cost = cost_f
            lam, patience, jac = init_damping, 0, False
        if it >= budget:
            break
        it += 1
        if not jac:
            _tree_collision_system(tree, identity, nb, kinds, mask_b, q, st, geo, weight, use, cs, count, Jl, J6, E,
                                   JE, Ja, Jb)
            jac = True
        big = held_step_jit(JE, E, lam * cost + MIN_DAMPING, q, lo, hi, max_step, free, dq, Ms, xs)
        cost_t, cf_t, sq_t, d_t, c_t, pe_t, re_t = math.inf, math.inf, 0.0, 0.0, 0, 0.0, 0.0
        if big == big:
            clip_trial_jit(q, dq, lo, hi, qt)
            if nb:
                _wrap_base(qt)
            cf_t, sq_t, d_t, c_t, pe_t, re_t = _tree_collision_evaluate(tree, identity, nb, kinds, Rt, pt, mask_b, qt,
                                                                       sb, geo, wld, row, margin, use, cb)
            cost_t = cf_t + w2 * sq_t
            if cost_t != cost_t:
                cost_t = math.inf
        accepted = cost_t < cost
        if accepted:
            lam = next_damping_jit(lam, True, MIN_DAMPING)
            patience = next_patience_jit(cost, cost_t, patience)
            for j in range(n):
                q[j] = qt[j]
            st, sb = sb, st
            cs, cb = cb, cs
            cost, cost_f, sq, depth, count, pe, re = cost_t, cf_t, sq_t, d_t, c_t, pe_t, re_t
            jac = False
        else:
            lam = next_damping_jit(lam, False, MIN_DAMPING)
            patience = next_patience_jit(cost, cost_t, patience)
    if not use:  # the answer's own depth, for its ranking
        _, _, depth, _, _, _ = _tree_collision_evaluate(tree, identity, nb, kinds, Rt, pt, mask_b, q, sb, geo, wld,
                                                        row, margin, True, cb)
    return pe, re, conv, it, depth


@njit(cache=True, nogil=True, parallel=True)
def _tree_collision_kernel(tree, identity, nb, lo, hi, kinds, judge_rot, Rt, pt, mask, seeds, geo, wld, wrow, mc,
                           margin, weight, max_iters, collision_iters, init_damping, max_damping, max_step, ptol, rtol,
                           polish_iters, out_q, out_pe, out_re, out_depth, out_conv, out_iters):
    B, S, n = seeds.shape
    mf = kinds[6][-1]
    m = mf + mc
    for b in prange(B):
        q, qt = np.empty(n), np.empty(n)
        st, sb = _tree_state(tree, mf), _tree_state(tree, mf)
        cs, cb = _tree_collision_work(geo, mc), _tree_collision_work(geo, mc)
        Jl, J6 = np.empty((3, 3)), np.empty((6, n))
        E, JE, Ja, Jb = np.zeros(m), np.zeros((m, n)), np.empty((3, n)), np.empty((3, n))
        free, dq = np.empty(n, dtype=np.bool_), np.empty(n)
        k = max(n, m)
        Ms, xs = np.empty((k, k)), np.empty(k)
        iters = 0
        for s in range(S):
            for j in range(n):
                q[j] = seeds[b, s, j]
            for i in range(m):
                for j in range(n):
                    JE[i, j] = 0.0
            pe, re, conv, used, depth = _tree_collision_run_seed(
                tree, identity, nb, lo, hi, kinds, judge_rot, Rt[b], pt[b], mask[b], geo, wld, wrow[b], margin,
                weight, q, max_iters, collision_iters, init_damping, max_damping, max_step, ptol, rtol, polish_iters,
                qt, st, sb, cs, cb, Jl, J6, E, JE, Ja, Jb, free, dq, Ms, xs)
            iters += used
            for j in range(n):
                out_q[b, s, j] = q[j]
            out_pe[b, s], out_re[b, s], out_conv[b, s], out_depth[b, s] = pe, re, conv, depth
        out_iters[b] = iters


@njit(cache=True, nogil=True)
def _tree_collision_rows_kernel(tree, identity, nb, geo, wld, wrow, mc, margin, weight, x):
    N, n = x.shape
    st = _tree_state(tree, 6)
    cs = _tree_collision_work(geo, mc)
    Jl, Ja, Jb = np.empty((3, 3)), np.empty((3, n)), np.empty((3, n))
    e_out, J_out = np.zeros((N, mc)), np.zeros((N, mc, n))
    cost_out, depth_out = np.empty(N), np.empty(N)
    for s in range(N):
        _tree_fk(tree, identity, nb, x[s], st)
        sq, depth, count = collision_rows_jit(geo, wld, wrow[s], margin, st[1], st[2], st[3], st[4], cs[0], cs[1],
                                              cs[2], cs[3], cs[4], cs[5], cs[6])
        if nb:
            _rodrigues(x[s, 3], x[s, 4], x[s, 5], Jl, True)
        collision_jacobian_jit(geo, tree[3], tree[6], identity, nb, st[2], st[5], st[6], Jl, cs[0], cs[3], cs[4],
                               cs[5], cs[6], count, weight, J_out[s], Ja, Jb)
        for r in range(count):
            e_out[s, r] = weight * cs[2][r]
        cost_out[s], depth_out[s] = weight * weight * sq, depth
    return e_out, J_out, cost_out, depth_out
