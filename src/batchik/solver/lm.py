"""Batched Levenberg-Marquardt on a frame task, for B targets x S seeds at once.

For one problem (a target and a configuration ``q``) the residual ``e(q)`` and its exact Jacobian
``J(q)`` are the frame task's (``batchik.tasks``: the SE(3) log error ``W log6(oMdes^-1 oMf)`` of a
full pose, the position error, a free axis, a box). A step solves ``min |e + J dq|^2 + d |dq|^2``
with the damping
``d = lambda |e|^2 + d_min`` (it vanishes with the error, so the last steps are Gauss-Newton's),
through the smaller of the two equal forms ``-J^T (J J^T + d I)^-1 e`` / ``-(J^T J + d I)^-1 J^T e``.
Joints on a limit that the step would push outwards are held (their columns dropped), the step is
capped at ``max_step`` per joint and projected into the limits. A trial is accepted only if it
lowers ``|e|^2``: accepted, lambda shrinks (/3); rejected, it grows (x4), per problem. These rules
and the convergence test are every engine's, written once in ``batchik.solver.step``.

A problem stops when it meets the tolerances, when it stalls (no 0.1% progress for several
iterations, lambda past ``max_damping``, or ``attempt_iters`` spent), or when the budget ends. A
stalled problem of an unsolved target is re-seeded (``restarts``): each target keeps S problems
going, drawing as many seeds as it needs. With ``stop_when_solved`` a target's problems all stop
once one has converged, so solved targets cost nothing more; active problems are compacted every
iteration. Once few problems are left (the hard tail), an iteration costs mostly its fixed
overhead, so each unsolved target gets extra problems in spare slots; at the end a spare result
that beats one of its target's S slots takes that slot's place. Each slot records whether its best
configuration descends from its own seed or from a random draw (``LMOutput.from_seed``: the seed
gradients of ``solve(..., differentiable=True)`` need it).

With a collision task (``batchik.tasks.collision``) its hinge rows are stacked under the frame
task's, its cost counts in ``|e|^2``, restarts draw seeds whose spheres are clear, and a problem
converges only with its spheres clear, or, when it reaches the frame task's tolerances with its
(conservative) spheres in contact, once the real meshes are found clear (``verify``). A problem that
stalls with its spheres in contact drops its collision rows and finishes on the frame task alone,
the meshes deciding at the end: the spheres cover the geometry with centimetres to spare, and the
frame task and the spheres can disagree where the meshes do not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..host import from_host, host
from ..kinematics import end_frame, segment_frames, wrap_base_rotation
from ..robots import Robot
from ..tasks import FrameTask, evaluate_frame_task
from ..tasks.collision import CollisionTask, collision_score
from .config import SolveConfig
from .seeding import align_base, random_seeds
from .step import (MIN_ITERS_FOR_RESTART, converge_tolerances, converged, damping_floor, lm_trial,
                   stalled as stall_rule, trial_verdict, within)

__all__ = ["LMOutput", "lm_solve", "restart_seeds", "prefer_clear", "evaluate_tasks"]

_TAIL_WIDTH = 1024  # spare problems for the last unsolved targets (added when fewer than half are active)
_TAIL_EXTRA = 8  # extra problems per unsolved target at a time
_TAIL_START = 10  # not before this iteration: most targets are solved by then
_WAVE_AT = 6  # iteration at which a target's held-back seeds join, if it is still unsolved


class _OnDevice:
    """An :class:`LMOutput` field that a host engine gives as its numpy array: read, it is that array
    as a tensor on the output's ``device`` (sharing its memory on the CPU), made once; the finish reads
    the array itself (:meth:`LMOutput.on_host`), so a few targets' solve makes none of the seven
    tensors (~7 us of a one-target solve)."""

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, obj, owner=None):
        if obj is None:
            raise AttributeError(self.name)  # (dataclasses: a field without a default)
        v = obj.__dict__[self.name]
        if type(v) is np.ndarray:
            v = obj.__dict__[self.name] = from_host(v, obj.device)
        return v

    def __set__(self, obj, value) -> None:
        obj.__dict__[self.name] = value


@dataclass(frozen=True, eq=False)
class LMOutput:
    """Per-seed outcome of an engine (:func:`lm_solve`, ``batchik.solver.engines``).

    Attributes:
        q: ``(B, S, dof)`` best configuration each seed reached (over its restarts).
        pos_err: ``(B, S)`` [m] and ``rot_err``: ``(B, S)`` [rad] at ``q``, in the working dtype.
        converged: ``(B, S)`` bool, tolerances met in the working dtype.
        iterations: ``(B,)`` int64, iterations during which the target had an active seed.
        from_seed: ``(B, S)`` bool, True where ``q`` descends from the slot's own seed ``q0[b, s]``
            (False where a restart or a spare problem's random draw gave it).
        depth: ``(B, S)`` [m] the collision task's depth at ``q`` (0: the spheres are clear; all 0
            when no collision task was given).
        polished: ``q`` is float64 and went through the polish's iterations already (the per-target
            Pinocchio LM, ``batchik.solver.pinocchio_lm``, and the compiled kernels).
        device: where the fields' tensors are, for a host engine's output (:meth:`from_host`), whose
            fields are its numpy arrays until read; None for the torch engines' (tensors given).
    """

    q: torch.Tensor = _OnDevice()
    pos_err: torch.Tensor = _OnDevice()
    rot_err: torch.Tensor = _OnDevice()
    converged: torch.Tensor = _OnDevice()
    iterations: torch.Tensor = _OnDevice()
    from_seed: torch.Tensor = _OnDevice()
    depth: torch.Tensor = _OnDevice()
    polished: bool = False
    device: torch.device | None = None

    @classmethod
    def from_host(cls, device: torch.device, *, q: np.ndarray, pos_err: np.ndarray, rot_err: np.ndarray,
                  converged: np.ndarray, iterations: np.ndarray, from_seed: np.ndarray | None = None,
                  depth: np.ndarray | None = None) -> LMOutput:
        """A host engine's ``polished`` output from its float64 numpy arrays (the shapes of the
        attributes), each a tensor on ``device`` where read; ``from_seed`` all True and ``depth`` 0
        where not given."""
        shape = pos_err.shape
        if from_seed is None:
            from_seed = np.ones(shape, dtype=np.bool_)
        # The fields' own storage filled at once: what the frozen __init__ does through each field's
        # descriptor (seven Python calls, ~2 us of a one-target solve); the fields are this class's.
        out = object.__new__(cls)
        out.__dict__.update(q=q, pos_err=pos_err, rot_err=rot_err, converged=converged, iterations=iterations,
                            from_seed=from_seed, depth=np.zeros(shape) if depth is None else depth, polished=True,
                            device=device)
        return out

    def on_host(self, name: str) -> np.ndarray:
        """Field ``name``'s values as a host array: a host engine's own array (no tensor made), else
        the tensor's (:func:`batchik.host.host`)."""
        v = self.__dict__[name]
        return v if type(v) is np.ndarray else host(v)

    @classmethod
    def from_best(
        cls, q, pos_err, rot_err, iterations, config: SolveConfig, task: FrameTask, S: int, from_seed, depth=None
    ) -> LMOutput:
        """From the flat ``(B S, dof)``, ``(B S,)`` best records; converged = half the tolerances met
        (and the spheres clear)."""
        conv = converged(task, pos_err, rot_err, config)
        depth = torch.zeros_like(pos_err) if depth is None else depth
        conv &= depth <= 0
        B = q.shape[0] // S
        return cls(
            q.reshape(B, S, -1), pos_err.reshape(B, S), rot_err.reshape(B, S), conv.reshape(B, S), iterations,
            from_seed.reshape(B, S), depth.reshape(B, S),
        )


def restart_seeds(
    robot: Robot, n: int, config: SolveConfig, generator: torch.Generator | None, collision: CollisionTask | None = None,
    targets=None, host: bool = False,
) -> torch.Tensor | np.ndarray:
    """``(n, dof)`` fresh seeds for restarts, drawn as ``config.seeding`` asks: scrambled Sobol
    points with ``"sobol"``, else uniform in the limits (``"library"`` seeds are only drawn at the
    start: a restart replaces a seed that failed, and wants one unlike the library's nearest).
    With a collision task (``n`` rows), a seed whose spheres collide is redrawn, up to
    ``_CLEAR_DRAWS`` draws in all (the least deep kept). A floating base is placed on the targets
    of the ``n`` rows of ``targets`` (the frame task, see ``seeding.align_base``); without
    ``targets`` its coordinates stay 0, as drawn (the compiled tree kernel places them itself).
    ``host`` (a CPU robot, no ``collision`` nor ``targets``): the same values as a numpy array
    (:func:`~batchik.solver.seeding.random_seeds`' ``host``)."""
    kind = "sobol" if config.seeding == "sobol" else "uniform"
    if host and collision is None and targets is None and robot.device.type == "cpu":
        return random_seeds(robot, n, kind, generator, host=True)
    q = random_seeds(robot, n, kind, generator)
    if robot.base_coordinates and n and targets is not None:  # (no rows: no targets to place a base on)
        q = align_base(robot, q, targets)
    if collision is None or n == 0:
        return q
    return prefer_clear(robot, collision, q, lambda k: random_seeds(robot, k, kind, generator), targets)


_CLEAR_DRAWS = 4


def prefer_clear(robot: Robot, collision: CollisionTask, q: torch.Tensor, draw, targets=None) -> torch.Tensor:
    """``q (n, dof)`` with every configuration whose spheres collide replaced by a clear draw of
    ``draw(k) -> (k, dof)`` where one of ``_CLEAR_DRAWS - 1`` more draws is clear (else the least
    deep of them). ``collision`` has ``n`` rows; so has the frame task ``targets``, on which a
    floating base's draws are placed (``seeding.align_base``)."""
    depth = collision.evaluate(robot, segment_frames(robot, q), jacobian=False).depth
    for _ in range(_CLEAR_DRAWS - 1):
        bad = torch.nonzero(depth > 0)[:, 0]
        if bad.numel() == 0:
            break
        q_new = draw(bad.numel())
        if robot.base_coordinates and targets is not None:
            q_new = align_base(robot, q_new, targets.take(bad))
        d_new = collision.take(bad).evaluate(robot, segment_frames(robot, q_new), jacobian=False).depth
        better = d_new < depth[bad]
        q[bad[better]], depth[bad[better]] = q_new[better], d_new[better]
    return q


def lm_solve(
    robot: Robot,
    task: FrameTask,
    q0: torch.Tensor,
    config: SolveConfig,
    generator: torch.Generator | None = None,
    collision: CollisionTask | None = None,
    verify=None,
    first_wave: int | None = None,
) -> LMOutput:
    """Run the batched LM from seeds ``q0 (B, S, dof)`` on ``task`` (B targets, the robot's dtype
    and device; ``batchik.tasks.frame_task``), with the collision task of the B targets' problems
    stacked under it if given (``batchik.tasks.collision``: a problem converges only with its
    spheres clear). The spheres cover the geometry with some room to spare, so a configuration whose
    spheres touch may still be clear on the real meshes: ``verify(targets (n,), q (n, dof)) -> (n,)
    bool`` (the oracle's check on the meshes) is asked about the problems that reach the frame task's
    tolerances with their spheres in contact, and those it clears count as converged.

    ``first_wave``: start only each target's first ``first_wave`` seeds; the others join at
    iteration ``_WAVE_AT`` for the targets still unsolved then (most targets are solved by one of
    the first seeds within a few iterations, and on a large problem, such as a humanoid's, every
    problem-iteration counts). A slot that never ran keeps its seed, unscored."""
    with torch.no_grad():
        return _lm_solve(robot, task, q0, config, generator, collision, verify, first_wave)


def evaluate_tasks(
    robot: Robot, task: FrameTask, collision: CollisionTask | None, q: torch.Tensor, use: torch.Tensor | None = None
):
    """Both tasks at ``q (N, dof)`` from one pass over the chain: residual ``(N, m)`` and Jacobian
    ``(N, m, dof)`` stacked, the frame errors ``pos_err``, ``rot_err`` ``(N,)``, the cost ``|e|^2``
    (the collision part over every pair, see ``CollisionTask``) and the collision depth ``(N,)``.
    ``use (N,)`` bool: problems whose collision rows count (the others get zero rows; their depth is
    still measured)."""
    if collision is None:
        e, J, pe, re = evaluate_frame_task(robot, task, q)
        return e, J, pe, re, (e * e).sum(-1), torch.zeros_like(pe)
    frames = segment_frames(robot, q)
    R, p, J_ee = end_frame(robot, frames)
    if not robot.serial and isinstance(task, FrameTask):  # a tree's one frame
        R, p, J_ee = R[:, 0], p[:, 0], J_ee.dense()[:, 0]
    e, J, pe, re = task.evaluate(R, p, J_ee)
    c = collision.evaluate(robot, frames)
    res, jac, cost = c.residual, c.jacobian, c.cost
    if use is not None:
        w = use.to(res.dtype)
        res, jac, cost = res * w[:, None], jac * w[:, None, None], cost * w
    return torch.cat([e, res], dim=1), torch.cat([J, jac], dim=1), pe, re, (e * e).sum(-1) + cost, c.depth


def _lm_solve(robot, task: FrameTask, q0, cfg: SolveConfig, generator, collision: CollisionTask | None,
              verify=None, first_wave: int | None = None) -> LMOutput:
    B, S, n = q0.shape
    N = B * S
    dtype, device = robot.dtype, robot.device
    lo, hi = robot.lower, robot.upper
    ptol, rtol = converge_tolerances(cfg)
    judge_rot = task.judges_rotation
    min_damping = damping_floor(dtype)

    # Per-problem records, written when a problem stops or restarts. Slots past N are spare: once
    # few problems are left, each costs almost nothing more than the iteration's fixed overhead, so
    # unsolved targets get extra problems there (a wider search for the hard tail).
    spare = _TAIL_WIDTH if cfg.restarts and cfg.stop_when_solved else 0
    best_q = torch.cat([q0.reshape(N, n), q0.new_zeros(spare, n)])
    best_pe = torch.full((N + spare,), float("inf"), dtype=dtype, device=device)
    best_re = torch.full((N + spare,), float("inf"), dtype=dtype, device=device)
    best_score = torch.full((N + spare,), float("inf"), dtype=dtype, device=device)
    best_depth = torch.zeros(N + spare, dtype=dtype, device=device)
    slot_target = torch.cat([torch.arange(N, device=device) // S, torch.full((spare,), -1, device=device)])
    best_orig = torch.arange(N + spare, device=device) < N  # the best record descends from the slot's seed
    next_spare = N
    solved = torch.zeros(B, dtype=torch.bool, device=device)
    iterations = torch.zeros(B, dtype=torch.long, device=device)

    # Active set, compacted as problems stop.
    idx = torch.arange(N, device=device)
    waiting = None
    if first_wave is not None and first_wave < S:
        waiting = idx[idx % S >= first_wave]  # held back until _WAVE_AT
        idx = idx[idx % S < first_wave]
    tgt = idx // S
    q = best_q[idx].clone()
    rows = task.take(tgt)  # the active problems' targets
    crows = None if collision is None else collision.take(tgt)
    n0 = idx.numel()
    lam = torch.full((n0,), cfg.init_damping, dtype=dtype, device=device)
    patience = torch.zeros(n0, dtype=torch.long, device=device)
    age = torch.zeros(n0, dtype=torch.long, device=device)  # iterations since the seed was drawn
    orig = torch.ones(n0, dtype=torch.bool, device=device)  # still the slot's own seed, not a restart
    e, J, pe, re, cost, depth = evaluate_tasks(robot, rows, crows, q)
    # Problems whose collision rows count. The spheres cover the meshes with room to spare, so the
    # frame task and the spheres can disagree where the meshes are clear: a problem that stalls with
    # its spheres in contact finishes on the frame task alone, and the meshes decide (``verify``).
    use = torch.ones(n0, dtype=torch.bool, device=device)
    m_frame = e.shape[1] - (0 if collision is None else collision.residual_rows)

    def fresh(targets: FrameTask, ctargets: CollisionTask | None):
        """New random seeds for ``targets`` and their residuals: q, e, J, pos_err, rot_err, cost, depth."""
        q_new = restart_seeds(robot, targets.rows, cfg, generator, ctargets, targets)
        return (q_new, *evaluate_tasks(robot, targets, ctargets, q_new))

    def record(mask):
        """Keep the stopping problems' state as their best if it beats what they had."""
        ids = idx[mask]
        sc = collision_score(task.score(pe[mask], re[mask], cfg.pos_tol, cfg.rot_tol), depth[mask])
        better = sc < best_score[ids]
        ids, sel = ids[better], torch.nonzero(mask)[:, 0][better]
        best_q[ids], best_pe[ids], best_re[ids], best_score[ids] = q[sel], pe[sel], re[sel], sc[better]
        best_depth[ids] = depth[sel]
        best_orig[ids] = orig[sel]

    for it in range(cfg.max_iters + 1):
        conv = within(pe, re, ptol, rtol, judge_rot)
        if verify is not None:
            ask = torch.nonzero(conv & (depth > 0))[:, 0]
            if ask.numel():
                cleared = torch.as_tensor(verify(tgt[ask], q[ask]), device=device)
                depth[ask[cleared]] = 0.0  # clear on the meshes: as good as clear spheres
        conv &= depth <= 0
        solved[tgt[conv]] = True
        stalled = ~conv & stall_rule(patience, lam, cost, cfg.max_damping)
        if cfg.restarts:
            stalled |= ~conv & (age >= cfg.attempt_iters)
        if verify is not None:
            release = stalled & use & (depth > 0) & torch.isfinite(cost)
            if bool(release.any()):
                r = torch.nonzero(release)[:, 0]
                use[r] = False
                e[r, m_frame:], J[r, m_frame:] = 0.0, 0.0
                cost[r] = (e[r] * e[r]).sum(-1)
                lam[r], patience[r], age[r] = cfg.init_damping, 0, 0
                stalled &= ~release
        last = it == cfg.max_iters
        stop = conv | stalled | last
        if cfg.stop_when_solved:
            stop |= solved[tgt]
        restart = stalled & ~solved[tgt] if cfg.restarts and cfg.max_iters - it >= MIN_ITERS_FOR_RESTART else None
        if bool(stop.any()):
            record(stop)
        if restart is not None and bool(restart.any()):
            r = torch.nonzero(restart)[:, 0]
            q[r], e[r], J[r], pe[r], re[r], cost[r], depth[r] = fresh(rows.take(r), None if crows is None else crows.take(r))
            lam[r], patience[r], age[r], orig[r], use[r] = cfg.init_damping, 0, 0, False, True
            stop &= ~restart
        if last:
            break
        keep = ~stop
        if not bool(keep.all()):
            idx, tgt, q, rows = idx[keep], tgt[keep], q[keep], rows.take(keep)
            crows = None if crows is None else crows.take(keep)
            lam, patience, age, orig, e, J, pe, re, cost, depth, use = (
                lam[keep], patience[keep], age[keep], orig[keep], e[keep], J[keep], pe[keep], re[keep], cost[keep],
                depth[keep], use[keep],
            )
        joining = None
        if waiting is not None and (it + 1 == _WAVE_AT or idx.numel() == 0):  # held-back seeds, unsolved targets
            joining = waiting[~solved[waiting // S]]
            waiting = None
            if joining.numel():
                new_tgt = joining // S
                new_rows = task.take(new_tgt)
                new_crows = None if collision is None else collision.take(new_tgt)
                q_new = best_q[joining].clone()
                joining = (joining, new_tgt, new_rows, new_crows, q_new, True,
                           evaluate_tasks(robot, new_rows, new_crows, q_new))
            else:
                joining = None
        if joining is None and idx.numel() == 0:
            break
        tail = idx.numel() < _TAIL_WIDTH // 2 and _TAIL_START <= it <= cfg.max_iters - MIN_ITERS_FOR_RESTART
        if joining is None and tail and next_spare < N + spare:
            new_tgt = torch.unique(tgt).repeat_interleave(_TAIL_EXTRA)[: N + spare - next_spare]
            k = len(new_tgt)
            new_idx = torch.arange(next_spare, next_spare + k, device=device)
            next_spare += k
            slot_target[new_idx] = new_tgt
            new_rows = task.take(new_tgt)
            new_crows = None if collision is None else collision.take(new_tgt)
            q_new, *evaluated = fresh(new_rows, new_crows)
            joining = (new_idx, new_tgt, new_rows, new_crows, q_new, False, evaluated)
        if joining is not None:
            new_idx, new_tgt, new_rows, new_crows, q_new, own_seed, (e_n, J_n, pe_n, re_n, cost_n, depth_n) = joining
            k = len(new_idx)
            idx, tgt, q = torch.cat([idx, new_idx]), torch.cat([tgt, new_tgt]), torch.cat([q, q_new])
            rows = rows.cat(new_rows)
            crows = None if crows is None else crows.cat(new_crows)
            depth = torch.cat([depth, depth_n])
            use = torch.cat([use, use.new_ones(k)])
            lam = torch.cat([lam, torch.full((k,), cfg.init_damping, dtype=dtype, device=device)])
            patience, age = torch.cat([patience, patience.new_zeros(k)]), torch.cat([age, age.new_zeros(k)])
            orig = torch.cat([orig, orig.new_full((k,), own_seed)])
            e, J, pe, re = torch.cat([e, e_n]), torch.cat([J, J_n]), torch.cat([pe, pe_n]), torch.cat([re, re_n])
            cost = torch.cat([cost, cost_n])
        iterations[tgt] = it + 1
        age += 1

        q_t = lm_trial(J, e, lam, cost, q, lo, hi, cfg.max_step, min_damping)
        if robot.base_coordinates:
            q_t = wrap_base_rotation(q_t)
        e_t, J_t, pe_t, re_t, cost_t, depth_t = evaluate_tasks(robot, rows, crows, q_t, use)

        accept, lam, patience = trial_verdict(cost, cost_t, lam, patience, min_damping)
        a1 = accept[:, None]
        q = torch.where(a1, q_t, q)
        e = torch.where(a1, e_t, e)
        J = torch.where(accept[:, None, None], J_t, J)
        pe = torch.where(accept, pe_t, pe)
        re = torch.where(accept, re_t, re)
        cost = torch.where(accept, cost_t, cost)
        depth = torch.where(accept, depth_t, depth)

    if next_spare > N:  # a spare slot that beats its target's worst slot takes that slot's place
        sc, tg = best_score.cpu(), slot_target.cpu()  # a short host loop over at most _TAIL_WIDTH slots
        moves: dict[int, int] = {}  # slot -> the spare slot it takes; a later, better one wins
        for j in range(N, next_spare):
            t = int(tg[j])
            worst = t * S + int(torch.argmax(sc[t * S : (t + 1) * S]))
            if sc[j] < sc[worst]:
                sc[worst] = sc[j]
                moves[worst] = j
        if moves:
            dst, src = (torch.tensor(list(m), device=device) for m in (moves.keys(), moves.values()))
            best_q[dst], best_pe[dst], best_re[dst] = best_q[src], best_pe[src], best_re[src]
            best_depth[dst] = best_depth[src]
            best_orig[dst] = False  # a spare problem's random draw
    return LMOutput.from_best(
        best_q[:N], best_pe[:N], best_re[:N], iterations, cfg, task, S, best_orig[:N], best_depth[:N]
    )
