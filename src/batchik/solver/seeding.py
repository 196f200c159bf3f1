"""Initial configurations: uniform or quasi-random draws in the limits, and user (warm-start) seeds.

A floating base is not drawn from a box: for each drawn joint configuration the base pose that
best lays the end frames onto the row's targets is computed (:func:`align_base`), so every seed
starts with its frames around their targets."""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np
import torch
from numba import njit

from ..checks import check_q
from ..errors import InputError
from ..host import NUMPY_DTYPES, from_host, host64
from ..robots import Robot, make_generator
from .analytic import BRANCHES, closed_form_branches
from .compiled_seeding import (frames_kernel, host_tree, in_slices, nearest_into, place_bases_kernel,
                               tree_library_kernel)
from .result import once

__all__ = ["random_seeds", "library_seeds", "fixed_library_seeds", "host_library_seeds", "host_library_draws",
           "library_and_uniform_jit", "tree_library_seeds", "make_seeds", "CLOSED_FORM_SLOTS", "closed_form_slots",
           "closed_form_branches_inside", "closed_form_fill", "align_base", "solver_generator",
           "solver_generator_when_drawn"]

_STREAM_KEY = 0x6261_7463_6869_6B21  # "batchik!" in ASCII: the solver's streams' key (see solver_generator)
_MASK64 = (1 << 64) - 1


@functools.lru_cache(maxsize=1024)  # (a solve's seed is most often one of a few ints: 0, the user's)
def _splitmix64(x: int) -> int:
    """SplitMix64's output function of the 64-bit state ``x + golden gamma`` (Steele, Lea and Flood,
    2014): a bijection of 64-bit ints whose nearby inputs give unrelated outputs."""
    z = (x + 0x9E37_79B9_7F4A_7C15) & _MASK64
    z = ((z ^ (z >> 30)) * 0xBF58_476D_1CE4_E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D0_49BB_1331_11EB) & _MASK64
    return z ^ (z >> 31)


def solver_generator(generator: torch.Generator | int | None, device: torch.device) -> torch.Generator:
    """The solve's own ``torch.Generator`` on ``device``, derived from the user's ``generator``: every
    random draw of a solve (seeds, libraries, restarts, paths' retries) comes from it, never from
    ``generator`` itself.

    Why: the usual benchmark draws targets with ``robot.sample(B, generator=s)`` and solves them with
    ``generator=s``; drawing the solve's seeds from the same stream would start it from the very
    configurations that made the targets (Kinova, 1,000 targets: no iteration at all).

    An int seed ``s`` gives a generator seeded with ``splitmix64((s mod 2**64) xor K)``,
    ``K = 0x6261746368696B21``; a ``torch.Generator`` gives one 64-bit draw ``v`` from it (advancing it)
    and a generator seeded with ``splitmix64(v xor K)``, so that two generators seeded alike, one for
    the targets and one for the solve, still give the solve other draws; ``None`` draws ``v`` from
    torch's global generator of the device. The same ``generator`` (the same seed, or a generator in
    the same state) gives the same solve. The checks are :func:`batchik.checks.check_generator`'s."""
    if _plain_seed(generator):  # (the common case, checked cheaply)
        seed = generator
    else:
        g = make_generator(generator, device)
        if g is not None and not isinstance(generator, torch.Generator):  # an int-like seed
            seed = int(generator)
        else:
            seed = int(torch.empty((), dtype=torch.int64, device=device if g is None else g.device).random_(
                -(1 << 63), None, generator=g))
    g = torch.Generator() if device.type == "cpu" else torch.Generator(device=device)  # (the keyword: ~0.2 us)
    return g.manual_seed(_splitmix64((seed & _MASK64) ^ _STREAM_KEY))


def _plain_seed(generator) -> bool:
    """Whether ``generator`` is an int seed in range: its solve's generator is a function of it alone."""
    return type(generator) is int and -(1 << 63) <= generator < (1 << 64)


def solver_generator_when_drawn(generator: torch.Generator | int | None, device: torch.device
                                ) -> Callable[[], torch.Generator]:
    """:func:`solver_generator` as a function giving it, made on its first call where it is a function
    of an int seed alone (a solve that draws nothing skips it), at once otherwise (a generator or
    ``None`` is drawn from, and a bad value refused, when the solve starts)."""
    if _plain_seed(generator):
        return once(lambda: solver_generator(generator, device))
    made = solver_generator(generator, device)
    return lambda: made


CLOSED_FORM_SLOTS = len(BRANCHES)
"""The seed slots a closed form's branches fill (its 8, the UR's and the Panda's alike); past them a
target's seeds also take library lookups (:func:`closed_form_fill`)."""

ROT_SCALE = 0.3  # [m/rad]: how much one radian of orientation weighs against a metre in seed lookup
ALIGN_ROT_WEIGHT = 0.05  # [m^2]: a frame's orientation weighs like points ~0.2 m around it


def align_base(robot: Robot, x: torch.Tensor, task) -> torch.Tensor:
    """``x (N, 6 + dof)`` with the floating base's coordinates replaced by the base pose that best
    lays the end frames, at ``x``'s joints, onto the targets of ``task``'s ``N`` rows.

    The rotation ``R`` and position ``t`` minimise ``sum_f |R c_f + t - p_f|^2 + a sum_f |R R_f -
    R_t,f|^2`` over the frames with a target (positions ``c_f``, rotations ``R_f`` of the frames
    with the base at the origin; the rotation term for the frames whose rotation is judged,
    ``a = 0.05 m^2``): the closed form of Kabsch's problem, one 3x3 SVD per row. ``robot`` is a
    ``solver_robot`` (``robot.base_coordinates``); ``task`` a frame task or a ``FramesTask``.
    Differentiable torch code; :func:`make_seeds` places its draws on the CPU with the compiled twin
    (``compiled_seeding.place_bases_kernel``, float64, held equal to this by the tests)."""
    from ..kinematics import frame_states
    from ..lie import so3_log

    x = x.clone()
    x[:, :6] = 0.0
    R_c, c, _ = frame_states(robot, x, jacobian=False)  # (N, F, 3, 3), (N, F, 3) with the base at the origin
    if hasattr(task, "tasks"):
        R_t, p_t = task.targets
        w = torch.ones(c.shape[:2], dtype=x.dtype, device=x.device) if task.mask is None else task.mask.to(x.dtype)
        rot = torch.tensor([t.judges_rotation for t in task.tasks], dtype=x.dtype, device=x.device)
    else:
        R_t, p_t = task.R[:, None], task.p[:, None]
        w = torch.ones(c.shape[:2], dtype=x.dtype, device=x.device)
        rot = torch.tensor([float(task.judges_rotation)], dtype=x.dtype, device=x.device)
    R_t, p_t = R_t.to(x.dtype), p_t.to(x.dtype)
    wsum = w.sum(1, keepdim=True).clamp_min(1e-12)
    c_bar = (w[..., None] * c).sum(1) / wsum
    t_bar = (w[..., None] * p_t).sum(1) / wsum
    H = torch.einsum("nf,nfi,nfj->nij", w, c - c_bar[:, None], p_t - t_bar[:, None])
    H = H + ALIGN_ROT_WEIGHT * torch.einsum("nf,nfik,nfjk->nij", w * rot, R_c, R_t)
    U, _, Vh = torch.linalg.svd(H)
    V = Vh.transpose(-1, -2)
    d = torch.linalg.det(V @ U.transpose(-1, -2))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1))
    R = V @ D @ U.transpose(-1, -2)
    x[:, :3] = t_bar - (R @ c_bar[..., None])[..., 0]
    x[:, 3:6] = so3_log(R)
    return x


def _host_targets(robot: Robot, task) -> tuple[np.ndarray, ...] | None:
    """``task``'s targets as :func:`align_base` reads them, float64 host arrays ``(R_t (N, F, 3, 3),
    p_t (N, F, 3), weights (N, F), judges_rotation (F,))``, for the compiled seeding
    (:mod:`.compiled_seeding`); None where the torch rule runs instead: a robot off the CPU, or
    targets that carry a graph (``align_base`` is differentiable in them)."""
    if robot.device.type != "cpu":
        return None
    if hasattr(task, "tasks"):
        R_t, p_t = task.targets
        mask, judge = task.mask, [t.judges_rotation for t in task.tasks]
    else:
        R_t, p_t = task.R[:, None], task.p[:, None]
        mask, judge = None, [task.judges_rotation]
    if torch.is_grad_enabled() and (R_t.requires_grad or p_t.requires_grad):
        return None
    Rt = np.ascontiguousarray(R_t.detach().to("cpu", torch.float64).numpy())
    pt = np.ascontiguousarray(p_t.detach().to("cpu", torch.float64).numpy())
    w = np.ones(Rt.shape[:2]) if mask is None else np.ascontiguousarray(mask.cpu().numpy(), dtype=np.float64)
    return Rt, pt, w, np.array(judge, dtype=np.bool_)


def _host_tree_library_seeds(robot: Robot, task, targets: tuple[np.ndarray, ...], k: int, library_size: int,
                             generator: torch.Generator | None) -> torch.Tensor:
    """:func:`tree_library_seeds` on the CPU, in one compiled pass over the targets
    (:func:`~.compiled_seeding.tree_library_kernel`): the same library draws, picks and base fits in
    float64 (the torch rule's in the robot's dtype: a near tie of two library poses may rank the
    other way, and a float32 robot's base coordinates differ in their last bits)."""
    tree = host_tree(robot)
    lib = random_seeds(robot, library_size, "uniform", generator).numpy()  # (M, n), the base (if any) at 0
    R_l, p_l = frames_kernel(tree.arrays, tree.identity, tree.nb, lib.astype(np.float64))  # (M, F, ...)
    M, F = R_l.shape[:2]
    p_l = np.ascontiguousarray(p_l.transpose(1, 2, 0))  # (F, 3, M): by frame and component
    r_l = np.ascontiguousarray(R_l.reshape(M, F, 9).transpose(1, 2, 0))
    s2 = np.array([ROT_SCALE**2 if t.judges_rotation else 0.0 for t in task.tasks])
    users, n_users = np.zeros((robot.dof, F), dtype=np.int64), np.zeros(robot.dof, dtype=np.int64)
    for f, (_, variables, _) in enumerate(robot.frame_columns):
        for v in variables.tolist():
            users[v, n_users[v]] = f
            n_users[v] += 1
    mid = robot.neutral().double().numpy()
    Rt, pt, w, judge = targets
    out = np.empty((Rt.shape[0], k, robot.dof), dtype=lib.dtype)
    in_slices(tree_library_kernel, Rt.shape[0], tree.arrays, tree.identity, tree.nb, lib, p_l, r_l, s2, users,
              n_users, mid, Rt, pt, w, judge, ALIGN_ROT_WEIGHT, out)
    return torch.from_numpy(out)


def random_seeds(
    robot: Robot, n: int, method: str = "uniform", generator: torch.Generator | None = None, host: bool = False
) -> torch.Tensor | np.ndarray:
    """``(n, dof)`` configurations inside the limits (continuous joints in ``[-pi, pi]``).

    ``"uniform"``: i.i.d. uniform. ``"sobol"``: a scrambled Sobol sequence (even coverage of the
    joint box), its scrambling drawn from ``generator``. ``host`` (a CPU robot): the same values as a
    numpy array, scaled in numpy (a one-target solve's few draws: torch's two small operations cost
    more than the draw).
    """
    lo, span = robot.sampling_bounds()[0], robot._sampling_span
    if robot.base_coordinates:  # a floating base is placed by align_base, not drawn: 0 until then
        lo, span = lo.clone(), span.clone()
        lo[:6], span[:6] = 0.0, 0.0
    if method == "sobol":
        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=generator, device=generator.device if generator else "cpu"))
        engine = torch.quasirandom.SobolEngine(robot.dof, scramble=True, seed=seed)
        u = engine.draw(n, dtype=torch.float64).to(dtype=robot.dtype, device=robot.device)
    else:
        u = torch.rand(n, robot.dof, generator=generator, dtype=robot.dtype, device=robot.device)
    if host:  # (numpy's operations in the same dtype round as torch's: the same values to the bit)
        lo_h, span_h = (lo.numpy(), span.numpy()) if robot.base_coordinates else robot._sampling_host
        return lo_h + u.numpy() * span_h
    return lo + u * span


def _host_draws(robot: Robot, n: int, generator: torch.Generator | None) -> np.ndarray:
    """:func:`random_seeds`' ``(n, dof)`` uniform draws as a host array."""
    if robot.device.type == "cpu":
        return random_seeds(robot, n, "uniform", generator, host=True)
    return random_seeds(robot, n, "uniform", generator).cpu().numpy()


def library_seeds(
    robot: Robot, poses: torch.Tensor, k: int, library_size: int, generator: torch.Generator | None
) -> torch.Tensor:
    """``(B, k, dof)`` seeds whose end-frame poses are nearest to ``poses (B, 4, 4)``.

    A library of ``library_size`` random configurations is drawn and its FK computed; each
    target takes the ``k`` entries with the smallest ``|dp|^2 + (0.3 m/rad * angle)^2``. Starting
    near the target in pose space starts, more often than a uniform draw, in a solution's basin.
    """
    lib_q = random_seeds(robot, library_size, "uniform", generator)  # (M, dof)
    lib_T = robot.fk(lib_q)
    return lib_q[_nearest(poses.to(lib_T.dtype), lib_T[:, :3, 3], lib_T[:, :3, :3].reshape(-1, 9), k)]


def fixed_library_seeds(robot: Robot, poses: torch.Tensor, k: int, library_size: int,
                        host: bool = False) -> torch.Tensor | np.ndarray:
    """``(B, k, dof)`` in the robot's dtype and device: :func:`library_seeds` from the library of
    :meth:`batchik.Oracle.seed_library` (``library_size`` configurations drawn once per robot and
    evaluated by Pinocchio), nearest first: no library FK per call, which is most of a one-target
    solve's seeding time. ``host``: the same values as a numpy array in the robot's dtype."""
    lib, p_l, r_l, _, _ = _host_arrays(robot, library_size)
    T = poses.detach().numpy() if poses.dtype == torch.float64 and poses.device.type == "cpu" else (
        poses.detach().to("cpu", torch.float64).numpy())
    idx = _nearest_by_component(np.ascontiguousarray(T[:, :3, 3]), np.ascontiguousarray(T[:, :3, :3].reshape(-1, 9)),
                                p_l, r_l, min(k, p_l.shape[1]), ROT_SCALE**2)
    seeds = lib[idx]
    return seeds if host else torch.from_numpy(seeds).to(robot.device)


def host_library_seeds(robot: Robot, poses: torch.Tensor, n_drawn: int, library_size: int,
                       generator: torch.Generator | None) -> np.ndarray:
    """``(B, n_drawn, dof)`` float64 seeds of ``poses (B, 4, 4)`` (float64, on the CPU): :func:`make_seeds`'
    ``"library"`` draws for a per-target engine on the host (``fixed_library``, float64, no user seeds,
    no closed form): half of them (rounded up) the fixed library's nearest poses' configurations, then
    uniform draws from ``generator`` as :func:`random_seeds` draws them, scaled in the robot's dtype; in
    one compiled pass (:func:`library_and_uniform_jit` of :func:`host_library_draws`): the same values to
    the bit (the tests hold them equal), without a one-target solve's dozen small array operations."""
    return library_and_uniform_jit(*host_library_draws(robot, poses, n_drawn, library_size, generator))


def host_library_draws(robot: Robot, poses: torch.Tensor | np.ndarray, n_drawn: int, library_size: int,
                       generator: torch.Generator | None) -> tuple:
    """:func:`library_and_uniform_jit`'s arguments for :func:`host_library_seeds` (``poses`` also as a
    float64 host array): the targets, the library's arrays, the uniform draws (drawn from ``generator``
    here) and the sampling bounds; a compiled caller makes the seeds in its own pass."""
    n_near = _library_share(n_drawn, library_size)
    n_uniform = n_drawn - n_near
    lib, p_l, r_l, lo, span = _host_arrays(robot, library_size)
    T = np.ascontiguousarray(poses if type(poses) is np.ndarray else host64(poses))
    if n_uniform:
        u = torch.rand(T.shape[0] * n_uniform, robot.dof, generator=generator, dtype=robot.dtype,
                       device=robot.device).numpy()
    else:
        u = np.empty((0, robot.dof), dtype=lib.dtype)
    return T, p_l, r_l, lib, min(n_near, lib.shape[0]), ROT_SCALE**2, u, n_uniform, lo, span


def _library_share(n_drawn: int, library_size: int) -> int:
    """How many of ``n_drawn`` library-seeded draws are the library's nearest: half (rounded up), at
    most the library; the rest are uniform."""
    return min((n_drawn + 1) // 2, library_size)


def _host_arrays(robot: Robot, library_size: int) -> tuple[np.ndarray, ...]:
    """The seed library of ``library_size`` (its configurations rounded to the robot's dtype, as torch
    rounds them; its end frames' positions ``(3, M)`` and flattened rotations ``(9, M)`` by component,
    as :func:`~.compiled_seeding.nearest_into` reads them) and the sampling bounds' ``lo``, ``span`` in
    the robot's dtype, as host arrays, built once per robot and size (kept beside the library itself,
    on the robot's oracle)."""
    cache = robot.oracle.__dict__.setdefault("_host_seed_arrays_by_component", {})
    key = (library_size, robot.dtype)
    if key not in cache:
        lib_q, p_l, r_l = robot.oracle.seed_library(library_size)
        dt = NUMPY_DTYPES[robot.dtype]
        cache[key] = (np.ascontiguousarray(lib_q.numpy().astype(dt)), np.ascontiguousarray(p_l.numpy().T),
                      np.ascontiguousarray(r_l.numpy().T), *robot._sampling_host)
    return cache[key]


@njit(cache=True, nogil=True)
def library_and_uniform_jit(T, p_l, r_l, lib, k, s2, u, n_u, lo, span):
    """:func:`host_library_seeds`' pass, ``(B, k + n_u, dof)`` float64: the ``k`` nearest of the library
    (:func:`_nearest_by_component`, positions and flattened rotations of ``T (B, 4, 4)``; the
    library's ``p_l (3, M)``, ``r_l (9, M)``) gathered from ``lib (M, dof)``, then
    ``lo + u * span`` for the rows of ``u (B * n_u, dof)`` (in their dtype, as torch computes it)."""
    B, dof = T.shape[0], lib.shape[1]
    p_t, r_t = np.empty((B, 3)), np.empty((B, 9))
    for b in range(B):
        for i in range(3):
            p_t[b, i] = T[b, i, 3]
            for j in range(3):
                r_t[b, 3 * i + j] = T[b, i, j]
    idx = _nearest_by_component(p_t, r_t, p_l, r_l, k, s2)
    out = np.empty((B, k + n_u, dof))
    for b in range(B):
        for j in range(k):
            for d in range(dof):
                out[b, j, d] = lib[idx[b, j], d]
        for j in range(n_u):
            for d in range(dof):
                out[b, k + j, d] = lo[d] + u[b * n_u + j, d] * span[d]
    return out


@njit(cache=True, nogil=True)
def _nearest64(p_t, r_t, p_l, r_l, k, s2):
    """``(B, k)`` indices of the library poses nearest to ``B`` target poses, nearest first, by
    :func:`_pose_distances`' distance in float64 (the same ranking as :func:`_nearest`'s): positions
    ``p_t (B, 3)``, ``p_l (M, 3)``, flattened rotations ``r_t (B, 9)``, ``r_l (M, 9)``; ``s2`` the
    rotation term's weight [m^2]: :func:`_nearest_by_component` of the library by component."""
    return _nearest_by_component(p_t, r_t, np.ascontiguousarray(p_l.T), np.ascontiguousarray(r_l.T), k, s2)


@njit(cache=True, nogil=True)
def _nearest_by_component(p_t, r_t, p_l, r_l, k, s2):
    """:func:`_nearest64` of the library by component, ``p_l (3, M)``, ``r_l (9, M)``: each target's
    search is :func:`~.compiled_seeding.nearest_into`'s, no ``(B, M)`` distance matrix nor ``topk``
    over it (10,000 Kinova targets, M = 1,024, k = 3: 33 ms, against 65 ms for the search over the
    library's rows that skips most rotation terms and 122 ms for the matrix and ``topk``, under load)."""
    B, M = p_t.shape[0], p_l.shape[1]
    out = np.empty((B, k), dtype=np.int64)
    if k == 0:
        return out
    best, d = np.empty(k), np.empty(M)
    for b in range(B):
        nearest_into(p_t[b, 0], p_t[b, 1], p_t[b, 2], r_t[b], p_l, r_l, k, s2, d, best, out[b])
    return out


def _nearest(poses: torch.Tensor, p_l: torch.Tensor, r_l: torch.Tensor, k: int) -> torch.Tensor:
    """``(B, k)`` indices of the library poses (positions ``p_l (M, 3)``, rotations flattened ``r_l
    (M, 9)``) nearest to ``poses (B, 4, 4)`` by :func:`_pose_distances`, nearest first, in blocks of
    targets that bound the ``(rows, M)`` distance matrix."""
    M = p_l.shape[0]
    rows = max(1, 2**24 // M)
    picks = []
    for i in range(0, poses.shape[0], rows):
        block = poses[i : i + rows]
        dist = _pose_distances(block[:, :3, 3], block[:, :3, :3].reshape(-1, 9), p_l, r_l, rotation=True)
        picks.append(dist.topk(min(k, M), dim=1, largest=False).indices)
    return torch.cat(picks)


def _pose_distances(p_t, r_t, p_l, r_l, rotation: bool) -> torch.Tensor:
    """``(R, M)`` ``|dp|^2 + (0.3 m/rad)^2 (3 - tr(R_t^T R_l))`` between ``R`` target poses (positions
    ``p_t (R, 3)``, rotations flattened ``r_t (R, 9)``) and ``M`` library poses: ``3 - tr = 2 (1 -
    cos angle)`` is ``angle^2`` to 4th order, and the trace is the flattened rotations' dot product,
    so the whole distance is one matrix product of augmented rows; the position term alone without
    ``rotation``."""
    s2 = ROT_SCALE**2 if rotation else 0.0
    one_t, one_l = p_t.new_ones(p_t.shape[0], 1), p_l.new_ones(p_l.shape[0], 1)
    left = torch.cat([-2 * p_t, -s2 * r_t, one_t, (p_t * p_t).sum(-1, keepdim=True) + 3 * s2], dim=1)
    right = torch.cat([p_l, r_l, (p_l * p_l).sum(-1, keepdim=True), one_l], dim=1)
    return left @ right.T


def tree_library_seeds(robot: Robot, task, k: int, library_size: int, generator: torch.Generator | None) -> torch.Tensor:
    """``(B, k, n)`` seeds for the ``B`` rows of ``task`` (a ``FramesTask``) on a robot of several
    frames (its ``solver_robot``), built limb by limb from a library of random configurations.

    Each frame picks, from ``library_size`` configurations, the ``k`` whose pose of that frame
    (relative to the base) lies nearest its target (:func:`library_seeds`' distance); a joint takes
    its value from the nearest pick among the frames it moves (a limb's joints from its frame, a
    shared trunk's from the closest of its frames), and a floating base is then fitted onto the
    targets (:func:`align_base`), twice: the targets are first seen from the base fitted to the
    middle of the limits, then from the base of the first composition. A humanoid's limbs are
    independent given the base, so this finds each limb near its branch, which one uniform draw
    of all of them together rarely does.

    On the CPU (targets without a graph) the same rule runs compiled, in float64, one pass per target
    (:func:`_host_tree_library_seeds`); the torch code below is the rule on other devices.
    """
    from ..kinematics import frame_states
    from ..lie import so3_exp

    B, F = task.rows, len(task.tasks)
    k = min(k, library_size)
    targets = _host_targets(robot, task)
    if targets is not None:
        return _host_tree_library_seeds(robot, task, targets, k, library_size, generator)
    lib = random_seeds(robot, library_size, "uniform", generator)  # the base (if any) at the origin
    R_l, p_l, _ = frame_states(robot, lib, jacobian=False)  # (M, F, ...), in the base frame
    r_l = R_l.reshape(*R_l.shape[:-2], 9)
    R_t, p_t = task.targets
    R_t, p_t = R_t.to(lib.dtype), p_t.to(lib.dtype)
    mask = task.mask
    users = [[] for _ in range(robot.dof)]  # the frames each variable moves
    for f, (_, variables, _) in enumerate(robot.frame_columns):
        for v in variables.tolist():
            users[v].append(f)
    nb = 6 if robot.base_coordinates else 0
    if nb:
        mid = robot.neutral().expand(B, -1).clone()
        x = align_base(robot, mid, task)
    rounds = 2 if nb else 1
    rows = max(1, 2**22 // (library_size * F))  # targets per block: bounds the (rows, M) distances
    for _ in range(rounds):
        if nb:  # the targets seen from each row's current base
            Rb = so3_exp(x[:, 3:6])
            Rbt = Rb.transpose(1, 2)[:, None]
            pt_b = (Rbt @ (p_t - x[:, None, :3])[..., None])[..., 0]
            rt_b = (Rbt @ R_t).reshape(B, F, 9)
        else:
            pt_b, rt_b = p_t, R_t.reshape(B, F, 9)
        picks = torch.empty(B, F, k, dtype=torch.long, device=lib.device)
        dists = torch.empty(B, F, k, dtype=lib.dtype, device=lib.device)
        for i in range(0, B, rows):
            for f in range(F):
                d = _pose_distances(pt_b[i : i + rows, f], rt_b[i : i + rows, f], p_l[:, f], r_l[:, f],
                                    task.tasks[f].judges_rotation)
                top = d.topk(k, dim=1, largest=False)
                picks[i : i + rows, f], dists[i : i + rows, f] = top.indices, top.values
        if mask is not None:  # a frame without a target picks nothing
            dists = torch.where(mask[:, :, None].to(dists.device), dists, torch.full_like(dists, float("inf")))
        seeds = lib[picks[:, 0]].clone()  # (B, k, n); every variable overwritten below but the unused
        for v in range(nb, robot.dof):
            fs = users[v]
            if len(fs) == 1:
                best = torch.full((B, k), fs[0], dtype=torch.long, device=lib.device)
            else:
                best = torch.tensor(fs, device=lib.device)[dists[:, fs].argmin(1)]  # (B, k)
            chosen = picks.gather(1, best[:, None, :])[:, 0]  # (B, k) library rows
            seeds[:, :, v] = lib[chosen, v]
        if nb:
            flat = seeds.reshape(B * k, -1)
            rows_task = task.take(torch.arange(B, device=lib.device).repeat_interleave(k))
            seeds = align_base(robot, flat, rows_task).reshape(B, k, -1)
            x = seeds[:, 0]
    return seeds


@njit(cache=True, nogil=True)
def _stand_in_counts(valid, k, near, fixed_library):
    """How many targets of ``valid (B, 8)`` (their closed form's valid branches) take library lookups
    (none with ``near``, the library's nearest of every target drawn already; else, with the fixed
    library, those without any valid branch, otherwise those with fewer than ``k``), how many uniform
    draws fill the missing slots of the others (with the fixed library, those with some but fewer than
    ``k`` branches: one draw per missing slot), and how many targets take uniform draws for half their
    seeds (those without any branch), in :func:`make_seeds`' rule; and ``(B,)`` which take the lookups."""
    lookup = np.zeros(valid.shape[0], dtype=np.bool_)
    n_look = n_uniform = n_none = 0
    for b in range(valid.shape[0]):
        n = 0
        for j in range(valid.shape[1]):
            n += valid[b, j]
        if n >= k:
            continue
        if n == 0:
            n_none += 1
        if not near:
            if n == 0 or not fixed_library:
                n_look += 1
                lookup[b] = True
            else:
                n_uniform += k - n
    return n_look, n_uniform, n_none, lookup


@njit(cache=True, nogil=True)
def _closed_form_fill(branches, valid, near, n_near, looked, uniform, drawn, fixed_library, n_lib, out):
    """:func:`make_seeds`' closed-form seeds ``out (B, k, dof)``: each target's valid branches of
    ``branches (B, 8, dof)`` (``valid (B, 8)``) in their order, then in the slots left the stand-ins:
    ``near[b, n_near + slot]`` where ``near (B, n_near + k, dof)`` is given (the library's nearest of
    every target), else the next row of ``looked (n, k, dof)`` (lookups, a row per target) or, slot
    by slot, the next rows of ``uniform (m, dof)`` (draws, one per missing slot), as
    :func:`_stand_in_counts` counts them, target by target; a target without any branch takes the
    next row of ``drawn`` for its slots from ``n_lib`` on (rows in the targets' order). The same values
    as the valid-first stable sort and the masked replacement in numpy."""
    k = out.shape[1]
    i_look = i_uniform = i_none = 0
    for b in range(out.shape[0]):
        n = 0
        for j in range(valid.shape[1]):
            if valid[b, j] and n < k:
                out[b, n] = branches[b, j]
                n += 1
        if n == k:
            continue
        if n > 0 and not near.shape[0] and fixed_library:  # uniform draws, one per missing slot
            for s in range(n, k):
                out[b, s] = uniform[i_uniform]
                i_uniform += 1
            continue
        if near.shape[0]:
            src, row = near, b
        else:
            src, row = looked, i_look
            i_look += 1
        off = n_near if near.shape[0] else 0
        for s in range(n, k):
            if n == 0 and s >= n_lib:
                out[b, s] = drawn[i_none, s - n_lib]
            else:
                out[b, s] = src[row, off + s]
        if n == 0 and k > n_lib:
            i_none += 1


def closed_form_slots(robot: Robot, closed_form, poses: torch.Tensor, n_drawn: int, library_size: int,
                      generator: torch.Generator | None, fixed_library: bool, dtype: torch.dtype | None
                      ) -> list[np.ndarray]:
    """:func:`make_seeds`' seeds of a robot with a closed form (``closed_form``: its geometry) for
    ``poses (B, 4, 4)`` with ``n_drawn`` slots to fill, as new C-order host arrays in ``dtype`` (default
    the robot's): ``[branches (B, k, dof)]`` (``k = min(8, n_drawn)``: the exact branches inside the
    limits first, stand-ins in the slots of missing ones) or, past 8 slots, ``[branches, near (B, m,
    dof)]`` (the library's nearest poses, ``m`` of them, see :func:`make_seeds`); the slots left after
    them are the caller's. :func:`closed_form_branches_inside`, then :func:`closed_form_fill`."""
    branches, valid = closed_form_branches_inside(robot, closed_form, poses, dtype)
    return closed_form_fill(robot, poses, branches, valid, n_drawn, library_size, generator, fixed_library)


def closed_form_branches_inside(robot: Robot, closed_form, poses: torch.Tensor, dtype: torch.dtype | None
                                ) -> tuple[np.ndarray, np.ndarray]:
    """The closed form's branches of ``poses (B, 4, 4)`` rounded inside the limits, ``(B, 8, dof)`` in
    ``dtype`` (default the robot's), and ``(B, 8)`` which are valid: no draw, so each target's first
    slot is known before :func:`closed_form_fill` draws the stand-ins (its first valid branch)."""
    q64, valid = closed_form_branches(robot, closed_form, poses)
    return robot.round_inside_host(q64, dtype), valid  # (float32: a value rounded past a limit goes back inside)


def closed_form_fill(robot: Robot, poses: torch.Tensor, branches: np.ndarray, valid: np.ndarray, n_drawn: int,
                     library_size: int, generator: torch.Generator | None, fixed_library: bool) -> list[np.ndarray]:
    """:func:`closed_form_slots` of the branches :func:`closed_form_branches_inside` gives: the valid
    ones first, the stand-ins drawn (from ``generator``) or looked up for the missing ones."""
    dof = robot.dof
    n_targets = poses.shape[0]

    def nearest(rows: np.ndarray, k: int) -> np.ndarray:  # (len(rows), k, dof), uniform past the library
        rows_t = torch.from_numpy(rows).to(poses.device)
        m = min(k, library_size)
        seeds = (fixed_library_seeds(robot, poses[rows_t], m, library_size) if fixed_library
                 else library_seeds(robot, poses[rows_t], m, library_size, generator))
        if m < k:
            extra = random_seeds(robot, len(rows) * (k - m), "uniform", generator).reshape(len(rows), k - m, dof)
            seeds = torch.cat([seeds, extra.to(seeds)], dim=1)
        return seeds.cpu().numpy()

    k_cf = min(CLOSED_FORM_SLOTS, n_drawn)
    # The library's nearest poses and the stand-ins for missing branches are drawn together
    # from it: at most library_size of them (the rest of the seeds are uniform draws).
    n_near = max(0, min((n_drawn - k_cf + 1) // 2, library_size - k_cf))
    near = nearest(np.arange(n_targets), n_near + k_cf).astype(branches.dtype) if n_near else None
    first = valid[:, :k_cf]
    if np.count_nonzero(first) == first.size:  # all valid, the common case for a UR: nothing to move or replace
        branches = np.ascontiguousarray(branches[:, :k_cf])
    else:  # the valid branches first, the missing ones' stand-ins after them, in one compiled pass
        dt = branches.dtype
        empty = np.empty((0, k_cf, dof), dtype=dt)
        # A target's stand-ins: with the fixed library (the per-target engines, which stop at their
        # first converged seed: an exact branch) one that has a branch fills the missing ones with
        # uniform draws, rarely run: a lookup would cost a third of a one-target solve's seeding;
        # one without any branch takes half library, half uniform, as a robot without a closed form.
        n_look, n_uniform, n_none, lookup = _stand_in_counts(valid, k_cf, near is not None, fixed_library)
        looked = drawn = empty
        uniform = empty[:, 0]  # ((0, dof): a row per missing slot)
        if n_look:
            looked = np.ascontiguousarray(nearest(np.nonzero(lookup)[0], k_cf), dtype=dt)
        if n_uniform:
            uniform = _host_draws(robot, n_uniform, generator).astype(dt)  # (a row per missing slot)
        n_lib = (k_cf + 1) // 2
        if n_none and k_cf > n_lib:
            drawn = _host_draws(robot, n_none * (k_cf - n_lib), generator).reshape(n_none, k_cf - n_lib, dof)
            drawn = drawn.astype(dt)
        out = np.empty((n_targets, k_cf, dof), dtype=dt)
        _closed_form_fill(branches, valid, empty if near is None else near, n_near, looked, uniform, drawn,
                          fixed_library, n_lib, out)
        branches = out
    return [branches] if n_near == 0 else [branches, np.ascontiguousarray(near[:, :n_near])]


def make_seeds(
    robot: Robot,
    poses: torch.Tensor,
    seeds_per_target: int,
    initial_q: torch.Tensor | None,
    method: str,
    generator: torch.Generator | None,
    library_size: int = 1024,
    task=None,
    user_base: bool = False,
    fixed_library: bool = False,
    dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """``(B, S, dof)`` seeds for ``poses (B, 4, 4)``: the user's ``initial_q`` first, then draws.

    ``initial_q`` is ``(B, dof)`` or ``(B, K, dof)``, finite and inside the joint limits;
    ``S = max(seeds_per_target, K)``. ``method``: ``"uniform"`` or ``"sobol"`` draws (see
    :func:`random_seeds`), or ``"library"``: half of the drawn seeds (rounded up) are the library
    configurations nearest to each target (:func:`library_seeds`), the rest uniform.

    A robot of several frames or a floating base (its ``solver_robot``) takes its library seeds
    limb by limb (:func:`tree_library_seeds`), and a floating base is placed on ``task``'s targets
    (:func:`align_base`), the
    user's seeds' too (their base coordinates are overwritten) unless ``user_base``: the user's
    seeds then keep the base coordinates they carry (a warm start of the base).

    A robot with a closed form (``robot.closed_form``: the UR and Panda families) starts, with ``"library"``,
    from its exact branches (as many as there are drawn seeds, those inside the limits first; a
    missing one is a library seed), then the library's and uniform seeds as above.
    ``fixed_library``: a single-frame robot's library seeds come from its Pinocchio oracle's
    library, drawn once (:func:`fixed_library_seeds`), instead of a library drawn and evaluated for
    this call; with a closed form, a target with an exact branch then fills its missing branches
    with uniform draws (no lookup). ``dtype``: of the seeds (default the robot's; float64 keeps the closed form's
    branches exact for the Pinocchio LM).
    """
    n_targets = poses.shape[0]
    dof = robot.dof
    tree = not robot.serial
    user = None
    if initial_q is not None:
        user = check_q("initial_q", initial_q, robot)  # any float tensor/array, in the robot's dtype
        if user.ndim == 2:
            user = user[:, None, :]
        if user.ndim != 3 or user.shape[0] != n_targets or user.shape[2] != dof:
            raise InputError(
                f"initial_q: expected shape ({n_targets}, {dof}) or ({n_targets}, K, {dof}), got {tuple(user.shape)}"
            )
        if not bool(torch.isfinite(user).all()):
            raise InputError("initial_q: holds NaN or inf")
        inside = robot.within_limits(user)
        if not bool(inside.all()):
            b, k = (int(i) for i in torch.nonzero(~inside)[0])
            bad = user[b, k]
            j = int(torch.nonzero((bad < robot.lower) | (bad > robot.upper))[0])
            raise InputError(
                f"initial_q: seed [{b}, {k}] has {robot.joint_names[j]} = {float(bad[j]):.6g} outside its limits "
                f"[{float(robot.lower[j]):.6g}, {float(robot.upper[j]):.6g}]"
            )
    k = 0 if user is None else user.shape[1]
    n_drawn = max(seeds_per_target, k) - k
    parts = [] if user is None else [user]
    closed_form = robot.closed_form if method == "library" and n_drawn > 0 and not tree else None
    if closed_form is not None:  # the exact branches first; the library's nearest where one is missing
        branch_parts = closed_form_slots(robot, closed_form, poses, n_drawn, library_size, generator, fixed_library,
                                         dtype)
        parts += [from_host(a, poses.device) for a in branch_parts]
        n_drawn -= sum(a.shape[1] for a in branch_parts)
        method = "uniform"
    # A per-target engine's seeds on the host are put together in numpy (a one-target solve's few
    # rows: torch's small operations cost more than the values), the same values as torch's.
    host = fixed_library and not tree and robot.device.type == "cpu" and not robot.base_coordinates
    if method == "library" and n_drawn > 0:
        if host and not parts and (dtype or robot.dtype) == torch.float64:  # (no floating base: placed as drawn)
            return torch.from_numpy(host_library_seeds(robot, poses, n_drawn, library_size, generator))
        n_near = _library_share(n_drawn, library_size)
        if tree:
            parts.append(tree_library_seeds(robot, task, n_near, library_size, generator))
        elif fixed_library:
            parts.append(fixed_library_seeds(robot, poses, n_near, library_size, host=host))
        else:
            parts.append(library_seeds(robot, poses, n_near, library_size, generator))
        n_drawn -= n_near
        method = "uniform"
    if n_drawn > 0 or not parts:
        parts.append(random_seeds(robot, n_targets * n_drawn, method, generator, host=host).reshape(
            n_targets, n_drawn, dof))
    if host and not (len(parts) == 1 and isinstance(parts[0], torch.Tensor)):
        want = NUMPY_DTYPES[dtype or robot.dtype]
        arrays = [p.numpy() if isinstance(p, torch.Tensor) else p for p in parts]
        if len(arrays) == 1 and user is None:  # (a fresh array already, but for the dtype)
            seeds = torch.from_numpy(np.ascontiguousarray(arrays[0], dtype=want))
        else:  # (a copy, never the user's tensor)
            seeds = torch.from_numpy(np.concatenate([a.astype(want, copy=False) for a in arrays], axis=1))
    elif len(parts) == 1 and user is None:  # (the closed form's branches alone: a fresh tensor already)
        seeds = parts[0] if parts[0].dtype == (dtype or robot.dtype) else parts[0].to(dtype or robot.dtype)
    else:
        seeds = torch.cat([p.to(dtype or robot.dtype) for p in parts], dim=1)  # (a copy, never the user's tensor)
    if robot.base_coordinates:  # user seeds (without their own base) and uniform draws placed on the targets
        S = seeds.shape[1]
        place = torch.ones(S, dtype=torch.bool)
        place[: k if user_base else 0] = False  # the user's bases are kept
        place[k : S - n_drawn] = False  # the library's are placed already
        slots = torch.nonzero(place)[:, 0].to(seeds.device)
        targets = _host_targets(robot, task) if slots.numel() and not seeds.requires_grad else None
        if targets is not None:  # the compiled align_base, in place
            seeds = seeds.contiguous()
            tree = host_tree(robot)
            in_slices(place_bases_kernel, n_targets, tree.arrays, tree.identity, *targets, ALIGN_ROT_WEIGHT,
                      seeds.numpy(), slots.numpy())
        elif slots.numel():
            m = slots.numel()
            rows = task.take(torch.arange(n_targets, device=seeds.device).repeat_interleave(m))
            seeds[:, slots] = align_base(robot, seeds[:, slots].reshape(n_targets * m, dof), rows).reshape(
                n_targets, m, dof)
    return seeds
