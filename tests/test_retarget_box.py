"""The velocity box inside the compiled tree kernel (``retargeting._solve_in_box``): each row's joints
bounded by ``[max(lower, q_prev - step_max), min(upper, q_prev + step_max)]``, its answers checked in
float64 against ``q_prev`` and judged against an independent Pinocchio model of the URDF."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import batchik
from batchik import problem
from batchik.errors import InputError
from batchik.retargeting import _solve_in_box, load_mapping
from batchik.solver.compiled import compiled_lm
from batchik.solver.config import SolveConfig

from .wholebody_reference import reachable_targets, reference_errors, within_limits

pytest.importorskip("yaml")

TOL = 1e-3
BOX = 0.05  # [rad] per frame step: well under the 0.3 rad the targets ask of some joints


@pytest.fixture(scope="module")
def g1():
    mapping = load_mapping("g1")
    frames = [f.frame for f in mapping.feet] + [f.frame for f in mapping.tasks]
    robot = batchik.load_robot("g1", frames, floating_base=True, dtype=torch.float64)
    q, base, targets = reachable_targets(robot.urdf_path, True, frames, robot.joint_names, 6, 3)
    lo, hi = robot.limits64
    rng = np.random.default_rng(0)
    q_prev = np.clip(q + rng.uniform(-0.3, 0.3, q.shape), lo, hi)  # the previous frame: a few box widths away
    return robot, frames, torch.as_tensor(q_prev), torch.as_tensor(base), targets


def _tasks(frames, targets):
    return [problem.Position(f, targets[:, k], pos_tol=TOL) for k, f in enumerate(frames)]


def test_the_kernels_answers_stay_inside_each_rows_velocity_box(g1):
    robot, frames, q_prev, base, targets = g1
    step_max = torch.full((robot.dof,), BOX, dtype=torch.float64)
    q, b, ok = _solve_in_box(robot, _tasks(frames, targets), q_prev, base, q_prev, step_max, 0, {})
    q, b = q.double().numpy(), b.double().numpy()
    step = np.abs(q - q_prev.numpy())
    # retarget's float64 check, exactly: an answer on a side of its box passes it (q_prev -+ step_max
    # rounds outwards by an ulp for some values, and such a row was solved again by the fallback)
    assert np.all(step <= BOX)
    assert np.isclose(step, BOX).sum() > 10  # (many joints on a side: the check above is not idle)
    assert within_limits(robot.urdf_path, True, robot.joint_names, q).all()
    pos_err, _ = reference_errors(robot.urdf_path, True, frames, robot.joint_names, q, b, targets)
    np.testing.assert_array_equal(ok, (pos_err <= TOL).all(-1))  # the verdict is Pinocchio's
    # without the box the same kernel takes steps far outside it: the bounds do the work
    q_free, _, ok_free = _solve_in_box(robot, _tasks(frames, targets), q_prev, base, q_prev,
                                       torch.full_like(step_max, np.inf), 0, {})
    assert (np.abs(q_free.numpy() - q_prev.numpy()) > BOX).any(), ok_free


def test_the_kernels_bounds_at_the_limits_change_nothing(g1):
    robot, frames, q_prev, base, targets = g1
    solver = robot.solver_robot
    args = problem.to_arguments(robot, _tasks(frames, targets))
    from batchik.solver.problem import frames_problem

    cfg = SolveConfig(seeds_per_target=1, restarts=False, max_iters=40, engine="compiled")
    task64 = frames_problem(robot, args.targets, cfg, None, False, None, None, None, None,
                            args.keywords.get("frame_options"), False, None, 0.0, None, False, stacklevel=2).task64
    x = batchik.kinematics.solver_variables(robot, q_prev, base)[1].numpy()[:, None]
    lo, hi = (np.tile(a, (len(x), 1)) for a in solver.limits64)
    a = compiled_lm(solver, task64, x, cfg, torch.Generator().manual_seed(0))
    b = compiled_lm(solver, task64, x, cfg, torch.Generator().manual_seed(0), bounds=(lo, hi))
    np.testing.assert_array_equal(a.q.numpy(), b.q.numpy())
    serial = batchik.load_robot("panda")
    with pytest.raises(InputError, match="bounds"):
        compiled_lm(serial, None, np.zeros((1, 1, serial.dof)), cfg, None, bounds=(lo, hi))
