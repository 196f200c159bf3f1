"""Train a small MLP through batchik.solve(..., differentiable=True).

The set-up: a UR5 is commanded in "world" poses, but its base sits at an unknown offset (a few cm
and degrees). Recorded pairs (world pose w, joint configuration q the robot used to reach it) are
the data. An MLP maps w to a pose correction T = exp(MLP(w)) w in the robot's base frame; IK turns
T into q_hat, and the loss |q_hat - q|^2 is on joint configurations, so its gradient has to pass
through the IK solution (the implicit function theorem at q_hat). The printed loss falls as the
MLP learns the base offset; at the end the learned offset (the inverse of the MLP's correction,
as a twist [x y z | rx ry rz], averaged over fresh poses) is printed beside the true one.

    python examples/train_ik_mlp.py --steps 200
"""

from __future__ import annotations

import argparse
import math
import warnings

import torch

import batchik
from batchik import lie


def learned_offset(net, robot, n: int = 256, seed: int = 12345) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and standard deviation ``(6,)`` of ``log6(C(w)^-1)`` over ``n`` reachable poses ``w``,
    ``C(w) = exp(0.1 MLP(w))`` the learned correction: the base offset the MLP has learned."""
    with torch.no_grad():
        w = robot.fk(robot.sample(n, generator=seed))
        C = lie.se3_exp(0.1 * net(lie.matrix_to_pose7(w)))
        xi = lie.se3_log(lie.se3_inverse(C))  # (n, 6) [m; rad]
    return xi.mean(0), xi.std(0)


def _twist(x: torch.Tensor, fmt: str = "+.4f") -> str:
    v = [f"{float(a):{fmt}}" for a in x]
    return f"[{' '.join(v[:3])} | {' '.join(v[3:])}]"


def main(argv: list[str] | None = None) -> list[float]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=200, help="training steps")
    ap.add_argument("--batch", type=int, default=64, help="targets per step")
    ap.add_argument("--robot", default="ur5")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    torch.manual_seed(args.seed)
    robot = batchik.load_robot(args.robot, dtype=torch.float64)
    # The unknown base offset: 2 cm, 1 cm, -1 cm and a 2 degree tilt.
    true_xi = torch.tensor([0.02, 0.01, -0.01, 0.0, math.radians(2), 0.0], dtype=torch.float64)
    offset = lie.se3_exp(true_xi)

    net = torch.nn.Sequential(
        torch.nn.Linear(7, 64), torch.nn.Tanh(), torch.nn.Linear(64, 64), torch.nn.Tanh(), torch.nn.Linear(64, 6)
    ).double()
    torch.nn.init.zeros_(net[-1].weight)  # starts as the identity correction
    torch.nn.init.zeros_(net[-1].bias)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)

    losses = []
    for step in range(args.steps):
        q = robot.sample(args.batch, generator=args.seed * 100_000 + step)
        world = offset @ robot.fk(q)  # what the robot reached, seen from the world
        w7 = lie.matrix_to_pose7(world)
        T = lie.se3_exp(0.1 * net(w7)) @ world  # the MLP's pose in the robot's base frame
        # Seeded at the recorded configuration to select its solution branch; the gradient flows
        # through T only.
        with warnings.catch_warnings():  # a few targets beyond reach or limits: zero gradient, left out
            warnings.simplefilter("ignore", batchik.UnsolvedTargetWarning)
            res = batchik.solve(
                robot, T, initial_q=q, seeds_per_target=1, restarts=False, differentiable=True, pos_tol=1e-6, rot_tol=1e-5
            )
        err = ((res.q - q) ** 2).sum(-1)  # (B,) [rad^2]
        # Solved targets on the recorded branch (a near-singular pose can send the solution far).
        ok = res.success & (err.detach() < 0.1)
        loss = err[ok].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if step % 10 == 0 or step == args.steps - 1:
            print(f"step {step:4d}  loss {losses[-1]:.3e}  solved {float(ok.double().mean()) * 100:.0f}%", flush=True)
    mean, std = learned_offset(net, robot)
    print(f"true offset    {_twist(lie.se3_log(offset))}  [m | rad]")
    print(f"learned offset {_twist(mean)}  (mean over 256 fresh poses; spread {_twist(std, '.4f')})")
    return losses


if __name__ == "__main__":
    main()
