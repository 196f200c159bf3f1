"""Benchmark: the spread of ``distinct_solutions(..., k=K)`` at scale against random picks.

Panda and xArm7, 20 reachable targets each (FK of random configurations), 2,000 seeds per target
(every seed iterated: ``stop_when_solved=False``), the distinct judged successes of each target
(Pinocchio float64), K = 50 of them spread. Per target: the mean pairwise joint distance
(``spread_distance``: Euclidean, continuous joints wrapped) of the spread set, against that of 50
drawn at random from the same distinct successes (``--draws`` draws: their mean and their largest).
The acceptance is ``spread >= random`` in every row (against each draw: ``wins`` counts them).

Run:  .venv/bin/python benchmarks/bench_spread.py [--targets 20] [--seeds 2000] [--k 50] [--draws 100]
Writes benchmarks/out/bench_spread.md.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np
import torch

import batchik
from batchik.solver.distinct import spread_distance

OUT = Path(__file__).resolve().parent / "out"


def mean_pairwise(x: np.ndarray, cont: np.ndarray) -> float:
    """Mean of ``spread_distance`` over the unordered pairs of ``x (n, dof)``."""
    d = spread_distance(x[:, None], x[None], cont)
    n = len(x)
    return float(d.sum() / (n * (n - 1)))


def run(name: str, B: int, S: int, K: int, draws: int, seed: int) -> tuple[list[dict], dict]:
    robot = batchik.load_robot(name)
    T = robot.fk(robot.sample(B, generator=seed)).double()
    t0 = time.perf_counter()
    res = batchik.solve(robot, T, generator=seed, seeds_per_target=S, stop_when_solved=False, max_iters=30,
                        engine="batched", refine=False)
    t_solve = time.perf_counter() - t0
    t0 = time.perf_counter()
    every = batchik.distinct_solutions(robot, T, res)
    t_every = time.perf_counter() - t0
    t0 = time.perf_counter()
    spread = batchik.distinct_solutions(robot, T, res, k=K)
    t_spread = time.perf_counter() - t0
    cont = robot.continuous.numpy()
    rng = np.random.default_rng(seed)
    rows = []
    for t in range(B):
        pool = every.q[(every.target_index == t) & every.success]
        mine = spread.q[(spread.target_index == t) & spread.success]
        row = {"target": t, "distinct": len(pool), "picked": len(mine)}
        if len(pool) > K:
            got = mean_pairwise(mine, cont)
            rand = np.array([mean_pairwise(pool[rng.choice(len(pool), K, replace=False)], cont)
                             for _ in range(draws)])
            row.update(spread=got, rand_mean=float(rand.mean()), rand_max=float(rand.max()),
                       wins=int((got >= rand).sum()), draws=draws)
        rows.append(row)
    times = {"solve": t_solve, "distinct": t_every, "spread": t_spread}
    return rows, times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(OUT), help="folder for bench_spread.md (default benchmarks/out)")
    ap.add_argument("--robots", nargs="+", default=["panda", "xarm7"])
    ap.add_argument("--targets", type=int, default=20)
    ap.add_argument("--seeds", type=int, default=2000)
    ap.add_argument("--k", type=int, default=50)
    ap.add_argument("--draws", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.set_num_threads(max(1, torch.get_num_threads()))
    lines = [f"# bench_spread: {a.targets} targets x {a.seeds} seeds, K = {a.k}, {a.draws} random draws per target",
             "", f"{platform.processor() or platform.machine()}, torch {torch.__version__}, "
             f"{torch.get_num_threads()} threads", ""]
    ok_all = True
    for name in a.robots:
        rows, times = run(name, a.targets, a.seeds, a.k, a.draws, a.seed)
        head = len(lines)
        lines += [f"## {name}", "",
                  f"solve {times['solve']:.1f} s, distinct_solutions {times['distinct']:.1f} s, "
                  f"with k={a.k} {times['spread']:.1f} s", "",
                  "| target | distinct successes | spread (rad) | random mean | random max | spread >= draw |",
                  "|---:|---:|---:|---:|---:|---:|"]
        for r in rows:
            if "spread" not in r:
                lines.append(f"| {r['target']} | {r['distinct']} | (k >= distinct: all {r['picked']} returned) | | | |")
                continue
            ok_all &= r["wins"] == r["draws"]
            lines.append(f"| {r['target']} | {r['distinct']} | {r['spread']:.4f} | {r['rand_mean']:.4f} | "
                         f"{r['rand_max']:.4f} | {r['wins']}/{r['draws']} |")
        lines.append("")
        print("\n".join(lines[head:]), flush=True)
    lines.append(f"Spread >= every random draw in every row: {'yes' if ok_all else 'NO'}")
    print(lines[-1])
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_spread.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
