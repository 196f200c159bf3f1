"""Benchmark: the target kinds of the task layer, and the core solve against an earlier tree.

Two tables, one run:

1. Target kinds (this tree): success and time of ``batchik.solve`` with a free axis (Panda, so101:
   reachable poses turned by random angles about their z), a position box (UR5: targets a
   configuration reaches 0-8 cm short along the target's z, box [0,0,0]-[0,0,0.08]), a locked torso
   (Tiago, torso_lift_joint = 0.15) and mimic joints (PR2 right finger tip), judged by Pinocchio in
   float64 at 1e-5 m / 1e-4 rad with the kind's own errors.
2. Side by side: ``batchik.solve`` on the same full-pose targets (FK of ``robot.sample(B,
   generator=1234)``) in this tree and in a git ref (``--base``, default the last commit before the
   task layer), each in its own subprocess, interleaved ``--repeats`` times; the fastest of each is
   shown (the 2-vCPU host is shared), every time is in the JSON.

Run:  .venv/bin/python benchmarks/bench_tasks.py [--base REF] [--sizes 10000] [--repeats 3] [--quick]
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
OUT = HERE / "out"  # as bench_ik.OUT: untracked; --out benchmarks/results replaces the recorded results
DEFAULT_BASE = "04448de"  # main before the task layer (SolveConfig.residual_weights)


def log(*a) -> None:
    print(*a, file=sys.stderr, flush=True)


# ----- 1. target kinds --------------------------------------------------------------------------
def _kind_cases(n: int):
    import batchik
    from batchik.lie import se3_exp

    g = torch.Generator().manual_seed(0)

    def turned(r):
        T = r.fk(r.sample(n, generator=21)).double()
        spin = torch.zeros(n, 6, dtype=T.dtype)
        spin[:, 5] = (torch.rand(n, generator=g, dtype=T.dtype) * 2 - 1) * math.pi
        return T @ se3_exp(spin)

    panda, so101, ur5 = (batchik.load_robot(x) for x in ("panda", "so101", "ur5"))
    T_ur5 = ur5.fk(ur5.sample(n, generator=31)).double()
    back = torch.zeros(n, 6, dtype=T_ur5.dtype)
    back[:, 2] = -0.08 * torch.rand(n, generator=g, dtype=T_ur5.dtype)
    tiago = batchik.load_robot("tiago", locked={"torso_lift_joint": 0.15})
    pr2 = batchik.load_robot("pr2_right_finger")
    return [
        ("panda", "free axis z", panda, turned(panda), dict(free_axis="z")),
        ("so101", "free axis z", so101, turned(so101), dict(free_axis="z")),
        ("ur5", "box z in [0, 8 cm]", ur5, T_ur5 @ se3_exp(back), dict(pos_bounds=((0, 0, 0), (0, 0, 0.08)))),
        ("tiago", "torso locked at 0.15", tiago, tiago.fk(tiago.sample(n, generator=41)).double(), {}),
        ("pr2_right_finger", "mimic joints", pr2, pr2.fk(pr2.sample(n, generator=51)).double(), {}),
    ]


def run_kinds(n: int) -> list[dict]:
    import batchik

    rows = []
    for name, what, robot, T, kind in _kind_cases(n):
        batchik.solve(robot, T[:16], generator=0, **kind)  # warm-up
        t0 = time.perf_counter()
        res = batchik.solve(robot, T, generator=0, **kind)
        wall = time.perf_counter() - t0
        rows.append({
            "robot": name, "target": what, "B": n, "success": res.success_rate, "wall_s": wall,
            "targets_per_s": n / wall, "median_pos_err": float(res.pos_err.median()),
            "median_rot_err": float(res.rot_err.median()), "within_limits": float(res.within_limits.double().mean()),
            "task": res.task, "locked": res.locked,
        })
        log(f"{name:18s} {what:22s} {100 * res.success_rate:6.2f}%  {wall:6.2f} s")
    return rows


# ----- 2. side by side with another tree --------------------------------------------------------
_TIMING = r"""
import json, sys, time, torch, batchik
robot_name, B = sys.argv[1], int(sys.argv[2])
r = batchik.load_robot(robot_name)
T = batchik.load_robot(robot_name, dtype=torch.float64).fk(r.sample(B, generator=1234).double())
batchik.solve(r, T[:64], generator=0)
t0 = time.perf_counter()
res = batchik.solve(r, T, generator=0)
wall = time.perf_counter() - t0
print(json.dumps({"wall_s": wall, "success": res.success_rate, "timings": res.timings}))
"""


def _tree_of(ref: str) -> Path:
    path = Path(tempfile.mkdtemp(prefix="batchik-base-"))
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-f", str(path), ref],
                   check=True, capture_output=True)
    return path


def _time_in(tree: Path, robot: str, B: int) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree / "src")}
    out = subprocess.run([sys.executable, "-c", _TIMING, robot, str(B)], env=env, capture_output=True, text=True,
                         check=True, cwd=tree)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run_side_by_side(base: str, robots: list[str], sizes: list[int], repeats: int) -> list[dict]:
    base_tree = _tree_of(base)
    rows = []
    try:
        for robot in robots:
            for B in sizes:
                runs: dict[str, list[dict]] = {"this tree": [], base: []}
                for _ in range(repeats):  # interleaved, so that load on the host hits both alike
                    runs["this tree"].append(_time_in(ROOT, robot, B))
                    runs[base].append(_time_in(base_tree, robot, B))
                for tree, rs in runs.items():
                    best = min(rs, key=lambda x: x["wall_s"])
                    rows.append({"robot": robot, "B": B, "tree": tree, "wall_s": best["wall_s"],
                                 "wall_all_s": [x["wall_s"] for x in rs], "targets_per_s": B / best["wall_s"],
                                 "success": best["success"], "timings": best["timings"]})
                    log(f"{robot:6s} {B:6d} {tree:10s} {best['wall_s']:.3f} s  {100 * best['success']:.2f}%")
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base_tree)], capture_output=True)
    return rows


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True).stdout.strip()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default=DEFAULT_BASE, help=f"git ref to compare the core solve with (default {DEFAULT_BASE})")
    ap.add_argument("--robots", default="panda,ur5")
    ap.add_argument("--sizes", default="10000")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--n-kinds", type=int, default=1000, help="targets per target-kind row (default 1000)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 100 targets, 1 repeat")
    ap.add_argument("--out", default=str(OUT), help="results folder (default benchmarks/out)")
    args = ap.parse_args()
    if args.quick:
        args.sizes, args.repeats, args.n_kinds = "1000", 1, 100
    kinds = run_kinds(args.n_kinds)
    side = run_side_by_side(args.base, args.robots.split(","), [int(x) for x in args.sizes.split(",")], args.repeats)
    env = {
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "tree": _git("rev-parse", "--short", "HEAD") + (" (src modified)" if _git("status", "--porcelain", "src") else ""),
        "base": _git("rev-parse", "--short", args.base), "cpus": os.cpu_count(), "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
        "command": " ".join(["benchmarks/bench_tasks.py", *sys.argv[1:]]),
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_tasks.json").write_text(json.dumps({"environment": env, "kinds": kinds, "side_by_side": side}, indent=1))
    lines = [
        "# Target kinds and the core solve side by side with an earlier tree", "",
        f"- date {env['date']}; tree {env['tree']}; base {env['base']}; {env['cpus']} CPUs, torch {env['torch']} "
        f"({env['torch_threads']} threads), CPU only", f"- command: `{env['command']}`", "",
        "| robot | target | B | success (1e-5 m / 1e-4 rad) | wall s | targets/s | median pos_err [m] | median rot_err [rad] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for k in kinds:
        lines.append(f"| {k['robot']} | {k['target']} | {k['B']} | {100 * k['success']:.2f}% | {k['wall_s']:.2f} | "
                     f"{k['targets_per_s']:,.0f} | {k['median_pos_err']:.1e} | {k['median_rot_err']:.1e} |")
    lines += ["", "| robot | B | tree | success | wall s (fastest) | targets/s | every run [s] |", "|---|---|---|---|---|---|---|"]
    for s in side:
        lines.append(f"| {s['robot']} | {s['B']} | {s['tree']} | {100 * s['success']:.2f}% | {s['wall_s']:.3f} | "
                     f"{s['targets_per_s']:,.0f} | {', '.join(f'{x:.3f}' for x in s['wall_all_s'])} |")
    lines += ["", "- Kinds: errors are the kind's own (free axis: the angle between the axes; box: the largest excess "
              "outside it), judged by Pinocchio in float64 inside the exact limits; default settings, float32.",
              "- Side by side: full-pose targets, default settings, float32, each tree in its own subprocess "
              "(PYTHONPATH), interleaved; the fastest of --repeats runs is shown."]
    (out / "bench_tasks.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
