"""Benchmark: goal sets (``batchik.GoalSet``) and the nearest solution (``batchik.Nearest``).

1. Goal sets: 1,000 Panda rows of K = 8 poses, one reachable (FK of a random configuration, at a
   random place among the 8), the other 7 that configuration's pose moved 2-5 m in a random
   direction. Success (Pinocchio float64, 1e-5 m / 1e-4 rad), how often ``goal_index`` names the
   reachable goal, and the time of the goal-set solve against one solve of the 1,000 reachable poses
   alone (``solve(panda, T)``), both in this process, the fastest of ``--repeats`` (the 2-vCPU host
   is shared). The goal set's construction (its poses' validation) is timed apart.
2. Nearest: 1,000 UR5 targets (FK of configurations drawn in (-pi, pi], so that the closed form's
   branches are the solution set), the reference each target's configuration moved by 0.05 rad per
   joint: how often the answer is the branch nearest the reference (the branches from
   ``tests/ur5_analytic.py``, Hawkins' closed form), and the time against a plain solve.

Run:  .venv/bin/python benchmarks/bench_goalset.py [--repeats 5] [--rows 1000]
Writes benchmarks/out/bench_goalset.md.
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # tests/ur5_analytic.py

import batchik  # noqa: E402
from batchik import GoalSet, Nearest, Pose  # noqa: E402

OUT = HERE / "out"


def goal_problem(robot, B: int, K: int, seed: int = 0):
    """``(goals (B, K, 4, 4), reachable (B,))``: one goal per row reachable, the others 2-5 m off."""
    g = torch.Generator().manual_seed(seed)
    T = robot.fk(robot.sample(B, generator=seed + 1)).double()
    goals = T[:, None].repeat(1, K, 1, 1)
    d = torch.randn(B, K, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True) * (2 + 3 * torch.rand(B, K, 1, generator=g, dtype=torch.float64))
    goals[..., :3, 3] += d
    where = torch.randint(0, K, (B,), generator=g)
    goals[torch.arange(B), where] = T
    return goals, where, T


def fastest(fn, repeats: int):
    best, out = math.inf, None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def bench_goal_sets(B: int, repeats: int) -> list[str]:
    panda = batchik.load_robot("panda")
    goals, where, T = goal_problem(panda, B, 8)
    batchik.solve(panda, T[:8], generator=0)  # warm-up (library, compiled paths)
    t_build, gs = fastest(lambda: GoalSet(panda.ee, goals), repeats)
    rows = []
    t_one = t_set = math.inf
    for _ in range(repeats):  # interleaved, so that the host's load weighs on both alike
        t, one = fastest(lambda: batchik.solve(panda, T, generator=0), 1)
        t_one = min(t_one, t)
        t, res = fastest(lambda: batchik.solve(panda, [gs], generator=0), 1)
        t_set = min(t_set, t)
    named = float((res.goal_index == where).double().mean())
    rows.append(f"| goal set, Panda {B} x 8 (1 reachable) | {100 * res.success_rate:.2f}% | {100 * named:.2f}% | "
                f"{t_set:.3f} s | {t_one:.3f} s ({100 * one.success_rate:.2f}%) | {t_set / t_one:.2f}x | "
                f"GoalSet() {t_build:.3f} s |")
    return rows


def bench_nearest(B: int, repeats: int) -> list[str]:
    from tests import ur5_analytic

    ur5 = batchik.load_robot("ur5")
    rng = np.random.default_rng(3)
    q = rng.uniform(-math.pi, math.pi, (B, ur5.dof))
    T = ur5.fk(torch.as_tensor(q, dtype=ur5.dtype)).double()
    ref = q + rng.choice([-0.05, 0.05], q.shape)
    task = [Pose(ur5.ee, T), Nearest(ref)]
    batchik.solve(ur5, T[:8], generator=0)
    t_plain = t_near = math.inf
    for _ in range(repeats):
        t, _ = fastest(lambda: batchik.solve(ur5, T, generator=0, seeds_per_target=8), 1)
        t_plain = min(t_plain, t)
        t, res = fastest(lambda: batchik.solve(ur5, task, generator=0, seeds_per_target=8), 1)
        t_near = min(t_near, t)
    lo, hi = ur5.limits64
    hit = 0
    for b in range(B):
        branches = [x for x in ur5_analytic.ik(T[b].numpy()) if np.all(x >= lo) and np.all(x <= hi)]
        best = min(branches, key=lambda x: np.linalg.norm(x - ref[b]))
        hit += bool(np.abs(res.q[b].double().numpy() - best).max() < 1e-3)
    return [f"| nearest, UR5 {B} (8 branches) | {100 * res.success_rate:.2f}% | {100 * hit / B:.2f}% nearest | "
            f"{t_near:.3f} s | {t_plain:.3f} s | {t_near / t_plain:.2f}x | 8 seeds |"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--rows", type=int, default=1000)
    ap.add_argument("--out", default=str(OUT), help="folder for bench_goalset.md (default benchmarks/out)")
    args = ap.parse_args()
    head = ["| case | success | right choice | time | one plain solve | ratio | note |",
            "|---|---|---|---|---|---|---|"]
    rows = bench_goal_sets(args.rows, args.repeats) + bench_nearest(args.rows, args.repeats)
    info = (f"batchik goal sets and nearest solutions; {platform.processor() or platform.machine()}, "
            f"torch {torch.__version__}, {torch.get_num_threads()} threads, fastest of {args.repeats}")
    text = "\n".join([f"# bench_goalset\n\n{info}\n", *head, *rows, ""])
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_goalset.md").write_text(text)


if __name__ == "__main__":
    main()
