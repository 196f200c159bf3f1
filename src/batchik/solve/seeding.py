"""Initial configurations: uniform or quasi-random draws in the limits, and user (warm-start) seeds."""

from __future__ import annotations

import torch

from ..errors import InputError, InputTypeError
from ..robots import Robot

__all__ = ["random_seeds", "make_seeds"]


def random_seeds(
    robot: Robot, n: int, method: str = "uniform", generator: torch.Generator | None = None
) -> torch.Tensor:
    """``(n, dof)`` configurations inside the limits (continuous joints in ``[-pi, pi]``).

    ``"uniform"``: i.i.d. uniform. ``"sobol"``: a scrambled Sobol sequence (even coverage of the
    joint box), its scrambling drawn from ``generator``.
    """
    lo, hi = robot.sampling_bounds()
    if method == "sobol":
        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=generator, device=generator.device if generator else "cpu"))
        engine = torch.quasirandom.SobolEngine(robot.dof, scramble=True, seed=seed)
        u = engine.draw(n, dtype=torch.float64).to(dtype=robot.dtype, device=robot.device)
    else:
        u = torch.rand(n, robot.dof, generator=generator, dtype=robot.dtype, device=robot.device)
    return lo + u * (hi - lo)


def make_seeds(
    robot: Robot,
    n_targets: int,
    seeds_per_target: int,
    initial_q: torch.Tensor | None,
    method: str,
    generator: torch.Generator | None,
) -> torch.Tensor:
    """``(B, S, dof)`` seeds: the user's ``initial_q`` (``(B, dof)`` or ``(B, K, dof)``) first, then draws.

    ``S = max(seeds_per_target, K)``. User seeds must be finite and inside the joint limits.
    """
    dof = robot.dof
    user = None
    if initial_q is not None:
        if not isinstance(initial_q, torch.Tensor):
            raise InputTypeError(f"initial_q: expected a torch.Tensor, got {type(initial_q).__name__}")
        user = initial_q
        if user.ndim == 2:
            user = user[:, None, :]
        if user.ndim != 3 or user.shape[0] != n_targets or user.shape[2] != dof:
            raise InputError(
                f"initial_q: expected shape ({n_targets}, {dof}) or ({n_targets}, K, {dof}), got {tuple(initial_q.shape)}"
            )
        if user.device != robot.device:
            raise InputTypeError(f"initial_q: device {user.device} does not match the robot's {robot.device}")
        if not user.is_floating_point():
            raise InputTypeError(f"initial_q: expected a floating-point tensor, got dtype {user.dtype}")
        user = user.to(robot.dtype)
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
    s = max(seeds_per_target, k)
    drawn = random_seeds(robot, n_targets * (s - k), method, generator).reshape(n_targets, s - k, dof)
    return drawn if user is None else torch.cat([user, drawn], dim=1)
