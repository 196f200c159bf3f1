"""Benchmark: latency per call of small batches (B = 1, 10, 100), batchik against roboticstoolbox's C++
``ik_LM`` called once per target, on the same reachable targets, in the same process, interleaved.

Solvers:
  batchik          batchik.solve(robot, T, generator=0): default settings (engine "auto": a few targets
                   go to the per-target Pinocchio LM, batchik.solver.pinocchio_lm; up to 8 targets of a
                   closed-form robot whose first branch is exact take the LM's result without its
                   machinery, solve._exact_answers), float32 robot, pos_tol 1e-5 m, rot_tol 1e-4 rad,
                   Pinocchio's polish and judge included. The warm-up call (untimed) pays numba's
                   start in the process (~0.2 s), as any first solve does
  batchik_batched  the same with engine="batched" (the torch LM over all targets x seeds at once: the
                   path every call took before the per-target engine)
  rtb              ETS.ik_LM (C++), one call per target, tol=1e-6 on E = 0.5 |e|^2 (its default),
                   ilimit 30, slimit 100, joint_limits=True, q0 uniform in the limits
  rtb_1e-8         the same with tol=1e-8 (the issue's baseline)

Targets: FK (float64) of q = robot.sample(calls * B, generator=77): every one reachable; call k solves
targets [k B, (k + 1) B). The solvers take turns call by call (batchik, batchik_batched, rtb, rtb_1e-8,
then the next call), so load on this shared machine hits them alike; the table shows the median and
90th percentile of the per-call wall times. Every answer is judged by batchik.Oracle (Pinocchio,
float64) at 1 mm / 0.01 rad and at 1e-5 m / 1e-4 rad, joints inside the exact limits.

Run:  .venv/bin/python benchmarks/bench_latency.py            (panda, ur5; B = 1, 10, 100)
      .venv/bin/python benchmarks/bench_latency.py --quick    (smoke run)
Needs the bench extra (roboticstoolbox-python): pip install -e ".[bench]".
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

import batchik

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import bench_ik  # noqa: E402  (environment, judging and the rtb model, shared)

SOLVERS = ("batchik", "batchik_batched", "rtb", "rtb_1e-8")
CALLS = {1: 400, 10: 60, 100: 12}


def rtb_solve(model, robot, T: np.ndarray, rng: np.random.Generator, tol: float,
              iterations: list | None = None) -> np.ndarray:
    """rtb's ``ik_LM`` (C++) once per target of ``T (n, 4, 4)``, the settings of the module's docstring:
    ``q (n, dof)`` in batchik's joint order; each call's iterations appended to ``iterations``."""
    lo, hi = model.qlim[0], model.qlim[1]
    out = np.empty((len(T), robot.dof))
    for b in range(len(T)):
        sol = model.ets.ik_LM(T[b], q0=rng.uniform(lo, hi), ilimit=30, slimit=100, tol=tol, joint_limits=True)
        out[b] = np.asarray(sol.q)[model.to_batchik]
        if iterations is not None:
            iterations.append(int(sol.iterations))
    return out


def run(name: str, sizes: list[int], calls_scale: float, solvers: list[str], load=batchik.load_robot) -> list[dict]:
    """The rows of robot ``name`` (``load(name, dtype=...)``: a registry name by default)."""
    robot = load(name)
    robot64 = load(name, dtype=torch.float64)
    oracle = batchik.Oracle(robot)
    model = bench_ik.RTBModel(robot) if any(s.startswith("rtb") for s in solvers) else None
    rng = np.random.default_rng(0)
    solve = {
        "batchik": lambda T: batchik.solve(robot, T, generator=0).q.double().numpy(),
        "batchik_batched": lambda T: batchik.solve(robot, T, generator=0, engine="batched").q.double().numpy(),
        "rtb": lambda T: rtb_solve(model, robot, T, rng, 1e-6),
        "rtb_1e-8": lambda T: rtb_solve(model, robot, T, rng, 1e-8),
    }
    rows = []
    for B in sizes:
        calls = max(3, int(CALLS.get(B, 10) * calls_scale))
        targets = robot64.fk(robot.sample(calls * B, generator=77).double()).numpy().reshape(calls, B, 4, 4)
        for s in solvers:  # warm-up, untimed
            solve[s](targets[0])
        walls = {s: [] for s in solvers}
        answers = {s: [] for s in solvers}
        for k in range(calls):
            for s in solvers:
                t0 = time.perf_counter()
                q = solve[s](targets[k])
                walls[s].append(time.perf_counter() - t0)
                answers[s].append(q)
        flat = targets.reshape(-1, 4, 4)
        for s in solvers:
            w = np.array(walls[s])
            row = {"robot": name, "dof": robot.dof, "B": B, "calls": calls, "solver": s,
                   "median_ms_per_call": 1e3 * float(np.median(w)), "p90_ms_per_call": 1e3 * float(np.quantile(w, 0.9)),
                   "mean_ms_per_call": 1e3 * float(w.mean()), "wall_all_s": w.tolist()}
            row["median_ms_per_target"] = row["median_ms_per_call"] / B
            row.update(bench_ik.judge(oracle, np.concatenate(answers[s]), flat))
            rows.append(row)
            bench_ik.log(f"[{name} B={B}] {s}: {row['median_ms_per_call']:.3f} ms/call, "
                         f"{100 * row['success_tight']:.2f}% at 1e-5")
        best_rtb = min((r for r in rows if r["B"] == B and r["robot"] == name and r["solver"].startswith("rtb")),
                       key=lambda r: r["median_ms_per_call"], default=None)
        if best_rtb is not None:
            for r in rows:
                if r["B"] == B and r["robot"] == name:
                    r["ratio_to_fastest_rtb"] = r["median_ms_per_call"] / best_rtb["median_ms_per_call"]
    return rows


HEADERS = ["robot", "B", "solver", "calls", "median ms/call", "p90 ms/call", "ms/target", "x fastest rtb",
           "ok% 1mm/0.01rad", "ok% 1e-5/1e-4"]


def table(rows: list[dict]) -> list[list[str]]:
    return [[r["robot"], str(r["B"]), r["solver"], str(r["calls"]), f"{r['median_ms_per_call']:.3f}",
             f"{r['p90_ms_per_call']:.3f}", f"{r['median_ms_per_target']:.3f}",
             f"{r.get('ratio_to_fastest_rtb', float('nan')):.2f}", f"{100 * r['success_loose']:.2f}",
             f"{100 * r['success_tight']:.2f}"] for r in rows]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", default="panda,ur5")
    ap.add_argument("--sizes", default="1,10,100")
    ap.add_argument("--solvers", default=",".join(SOLVERS), help=f"comma list from {','.join(SOLVERS)}")
    ap.add_argument("--quick", action="store_true", help="smoke run: a tenth of the calls")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the process (1: the per-call default)")
    ap.add_argument("--out", default=str(bench_ik.OUT), help="folder for bench_latency.json and .md (default benchmarks/out)")
    args = ap.parse_args(argv)
    solvers = [s for s in args.solvers.split(",") if s]
    bad = sorted(set(solvers) - set(SOLVERS))
    if bad:
        ap.error(f"unknown solvers {bad}; choose from {SOLVERS}")
    torch.set_num_threads(args.threads)
    env = bench_ik.environment()
    bench_ik.log("\n".join(bench_ik.header_lines(env)))
    rows = []
    for name in [s for s in args.robots.split(",") if s]:
        rows += run(name, [int(s) for s in args.sizes.split(",") if s], 0.1 if args.quick else 1.0, solvers)
    bench_ik.write_results(args.out, "bench_latency", "Latency per call: batchik vs roboticstoolbox ik_LM (C++), small batches", env, argv, HEADERS,
                           table(rows), rows, [__doc__.split("\n\n")[1].replace("\n", " ")])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
