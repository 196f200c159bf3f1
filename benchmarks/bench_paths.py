"""Cartesian paths solved per second: batched (one ``solve_path`` call for K paths) versus one path
at a time (a loop of ``solve_path`` calls with K = 1), on the same paths.

Paths: the Panda's straight 0.3 m moves of the end frame at constant orientation, W waypoints each,
from start configurations near its ready pose (``ready + 0.25 N(0, 1)`` rad, clamped into the
limits) in random directions; some run out of the workspace (their waypoints fail, as they should).
Every waypoint's success is Pinocchio's float64 check at 1e-5 m / 1e-4 rad.

    .venv/bin/python benchmarks/bench_paths.py                   # K = 256, W = 50, loop over 32 paths
    .venv/bin/python benchmarks/bench_paths.py --paths 64 --loop-paths 8 --waypoints 20   # quick

Results go to benchmarks/out/bench_paths.json and .md (--out DIR).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import batchik  # noqa: E402
from batchik import paths  # noqa: E402
from bench_ik import OUT, environment, header_lines, log  # noqa: E402

PANDA_READY = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
HEADERS = ["robot", "dtype", "mode", "paths", "waypoints", "time [s]", "paths/s", "waypoints/s",
           "waypoint success", "paths all solved", "paths with a jump", "... between solved waypoints", "median max step [rad]"]


def make_paths(robot, K: int, W: int, seed: int = 0, length: float = 0.3):
    g = torch.Generator().manual_seed(seed)
    ready = torch.tensor(PANDA_READY, dtype=robot.dtype)
    q0 = (ready + 0.25 * torch.randn(K, robot.dof, generator=g, dtype=robot.dtype)).clamp(robot.lower, robot.upper)
    T0 = robot.fk(q0)
    d = torch.randn(K, 3, generator=g, dtype=robot.dtype)
    T1 = T0.clone()
    T1[:, :3, 3] += length * d / d.norm(dim=-1, keepdim=True)
    return q0, paths.interpolate_path(T0, T1, W, mode="straight")


def row(robot, mode: str, K: int, W: int, wall: float, success, jumps, max_step) -> dict:
    return {
        "robot": robot.name, "dtype": str(robot.dtype).replace("torch.", ""), "mode": mode, "paths": K,
        "waypoints": W, "time_s": wall, "paths_per_s": K / wall, "waypoints_per_s": K * W / wall,
        "waypoint_success": float(success.double().mean()), "paths_all_solved": float(success.all(-1).double().mean()),
        "paths_with_jump": float(jumps.any(-1).double().mean()),
        "paths_with_jump_between_solved": float(
            (jumps[:, 1:] & success[:, 1:] & success[:, :-1]).any(-1).double().mean()
        ),
        "median_max_step": float(max_step.double().median()),
    }


def fmt(r: dict) -> list[str]:
    return [r["robot"], r["dtype"], r["mode"], str(r["paths"]), str(r["waypoints"]), f"{r['time_s']:.2f}",
            f"{r['paths_per_s']:.2f}", f"{r['waypoints_per_s']:.0f}", f"{100 * r['waypoint_success']:.2f}%",
            f"{100 * r['paths_all_solved']:.1f}%", f"{100 * r['paths_with_jump']:.1f}%",
            f"{100 * r['paths_with_jump_between_solved']:.1f}%", f"{r['median_max_step']:.3f}"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", type=int, default=256, help="K, paths of the batched call")
    ap.add_argument("--loop-paths", type=int, default=32, help="paths solved one at a time (the first ones)")
    ap.add_argument("--waypoints", type=int, default=50, help="W, waypoints per path")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--out", default=str(OUT), help="results folder (default benchmarks/out)")
    args = ap.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    env = environment()
    robot = batchik.load_robot("panda", dtype=getattr(torch, args.dtype))
    K, W = args.paths, args.waypoints
    q0, wp = make_paths(robot, K, W)
    paths.solve_path(robot, wp[:4, :3], q_start=q0[:4], generator=0)  # warm-up

    rows = []
    log(f"batched: {K} paths x {W} waypoints in one call")
    t0 = time.perf_counter()
    res = paths.solve_path(robot, wp, q_start=q0, generator=0)
    rows.append(row(robot, "batched (one call)", K, W, time.perf_counter() - t0, res.success, res.jumps, res.max_step))
    rows[-1]["timings"] = res.timings

    L = min(args.loop_paths, K)
    log(f"one at a time: {L} calls with K = 1")
    succ, jumps, steps = [], [], []
    t0 = time.perf_counter()
    for k in range(L):
        r1 = paths.solve_path(robot, wp[k : k + 1], q_start=q0[k : k + 1], generator=0)
        succ.append(r1.success), jumps.append(r1.jumps), steps.append(r1.max_step)
    wall = time.perf_counter() - t0
    rows.append(row(robot, "one path at a time", L, W, wall, torch.cat(succ), torch.cat(jumps), torch.cat(steps)))
    same = row(robot, "batched, same paths", L, W, float("nan"), res.success[:L], res.jumps[:L], res.max_step[:L])
    speedup = rows[0]["paths_per_s"] / rows[1]["paths_per_s"]

    lines = header_lines(env) + [""]
    widths = [max(len(h), *(len(fmt(r)[i]) for r in rows)) for i, h in enumerate(HEADERS)]
    f = "  ".join("{:<%d}" % w for w in widths)
    lines += [f.format(*HEADERS), f.format(*("-" * w for w in widths))] + [f.format(*fmt(r)) for r in rows]
    lines += ["", f"batched / one-at-a-time: {speedup:.1f}x paths per second; on the {L} common paths the batched "
              f"call solved {100 * same['waypoint_success']:.2f}% of waypoints, the loop {100 * rows[1]['waypoint_success']:.2f}%"]
    text = "\n".join(lines)
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_paths.json").write_text(json.dumps(
        {"environment": env, "argv": sys.argv, "rows": rows, "batched_on_loop_paths": same, "speedup": speedup},
        indent=2))
    md = ["# Cartesian paths: batched solve_path vs one path at a time", ""]
    md += [f"- {h}" for h in header_lines(env)] + [f"- command: `{' '.join(sys.argv)}`", ""]
    md += ["| " + " | ".join(HEADERS) + " |", "|" + "---|" * len(HEADERS)]
    md += ["| " + " | ".join(fmt(r)) + " |" for r in rows]
    md += ["", lines[-1], "",
           "Paths: the Panda's straight 0.3 m moves at constant orientation from configurations near its ready "
           "pose, in random directions (some leave the workspace: those waypoints fail). Success: Pinocchio "
           "float64 at 1e-5 m / 1e-4 rad. A jump: a joint moving more than 0.2 rad between neighbouring "
           "waypoints (most are next to a failed waypoint; the next column counts those between two solved ones). The host CPU was shared with other jobs: rerun on a quiet machine for timings."]
    (out / "bench_paths.md").write_text("\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
