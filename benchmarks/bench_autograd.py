"""Gauss-Newton (the default LM) vs the autograd solver (Adam, L-BFGS) on the same Panda targets.

Every method solves the same reachable targets (FK of uniform random configurations) at two
tolerance settings, 1e-5 m / 1e-4 rad and 1e-4 m / 1e-3 rad, and ends in the same Pinocchio
float64 polish and judge; times include them. A table is printed and written, with the raw
numbers, to benchmarks/out/bench_autograd.{md,json} (--out DIR).

    python benchmarks/bench_autograd.py [--n 1000] [--robot panda] [--threads 0] [--repeats 1]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

import batchik

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ik import OUT, environment, header_lines, repeat  # noqa: E402

TOLS = {"1e-5/1e-4": (1e-5, 1e-4), "1e-4/1e-3": (1e-4, 1e-3)}
METHODS = {
    "gauss-newton (lm)": {},
    "autograd adam": {"method": "autograd", "optimizer": "adam"},
    "autograd lbfgs": {"method": "autograd", "optimizer": "lbfgs"},
    "autograd adam, all seeds run": {
        "method": "autograd", "optimizer": "adam", "stop_when_solved": False, "fallback_seeds": 5,
    },
    "autograd lbfgs, all seeds run": {
        "method": "autograd", "optimizer": "lbfgs", "stop_when_solved": False, "fallback_seeds": 5,
    },
}
HEADERS = ["method", "tolerance", "wall s", "targets/s", "success %", "median pos_err", "median rot_err", "in limits %"]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=1000, help="targets")
    ap.add_argument("--robot", default="panda")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--repeats", type=int, default=1, help="timed runs per row (the fastest is reported)")
    ap.add_argument("--out", type=Path, default=OUT, help="folder for bench_autograd.json and .md (default benchmarks/out)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    robot = batchik.load_robot(args.robot)  # float32, the default
    targets = robot.fk(robot.sample(args.n, generator=12345))
    env = environment()
    rows = []
    for name, kw in METHODS.items():
        batchik.solve(robot, targets[:32], generator=0, **kw)  # warm-up
        for tol_name, (pt, rt) in TOLS.items():
            res, walls = repeat(lambda: batchik.solve(robot, targets, generator=0, pos_tol=pt, rot_tol=rt, **kw), args.repeats)
            wall = min(walls)
            row = {
                "method": name, "settings": kw, "tolerance": tol_name, "n": args.n, "walls": walls, "wall": wall,
                "targets_per_s": args.n / wall, "success": res.success_rate,
                "median_pos_err": float(res.pos_err.median()), "median_rot_err": float(res.rot_err.median()),
                "within_limits": float(res.within_limits.double().mean()), "timings": res.timings,
            }
            rows.append(row)
            print(f"{name:32s} {tol_name:10s} {wall:7.2f} s {row['targets_per_s']:8.0f}/s "
                  f"{100 * row['success']:6.2f}%", flush=True)
    body = [
        [r["method"], r["tolerance"], f"{r['wall']:.2f}", f"{r['targets_per_s']:,.0f}", f"{100 * r['success']:.2f}",
         f"{r['median_pos_err']:.1e}", f"{r['median_rot_err']:.1e}", f"{100 * r['within_limits']:.2f}"]
        for r in rows
    ]
    md = [f"# Gauss-Newton vs autograd solvers ({args.robot}, {args.n} targets)", ""]
    md += [f"- {h}" for h in header_lines(env)]
    md += [f"- command: `python benchmarks/bench_autograd.py {' '.join(argv or sys.argv[1:])}`",
           f"- load average at the start: {env['loadavg_start']}", ""]
    md += ["| " + " | ".join(HEADERS) + " |", "|" + "---|" * len(HEADERS)]
    md += ["| " + " | ".join(b) + " |" for b in body]
    md += ["", "Each solve runs the same seeds per target (6) and ends in the same Pinocchio float64 polish and judge.",
           "`all seeds run`: `stop_when_solved=False, fallback_seeds=5`."]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_autograd.md").write_text("\n".join(md) + "\n")
    (args.out / "bench_autograd.json").write_text(json.dumps({"env": env, "rows": rows}, indent=1, default=str))
    print("\n".join(md))


if __name__ == "__main__":
    main()
