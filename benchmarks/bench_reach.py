"""Benchmark: reachability maps (``batchik.reachability``): a Panda and a UR5 map, their verification.

Runs, each into a fresh directory:
  panda     the Panda at --resolution (default 0.05 m), --orientations (default 50) per voxel, a local
            pool of --workers processes (default the CPU count): the acceptance run (goal < 10 min on 2 CPUs)
  ur5       the UR5 at the same settings
  verify    batchik.reach.verify_reachability on the Panda map: the rows checked, --sample cells re-solved
            by a stronger solve (8 seeds, restarts, 150 iterations): how many the map's cheap solve missed

cells/s is the map's cells (voxels inside the reach sphere x orientations) over the run's wall time,
the start of the workers included; the load average before and after is in the table (a busy host
is slower).

Run:  .venv/bin/python benchmarks/bench_reach.py             (a few minutes on 2 CPUs)
      .venv/bin/python benchmarks/bench_reach.py --quick     (smoke run: 0.2 m, 8 orientations)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import batchik
from batchik.reach import verify_reachability

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ik import OUT, environment, header_lines, log, text_table  # noqa: E402


def map_run(robot: str, out: Path, args) -> dict:
    log(f"--- {robot}: {args.resolution} m, {args.orientations} orientations, {args.workers} workers")
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    m = batchik.reachability(robot, args.resolution, args.orientations, out, seed=0, workers=args.workers,
                             progress="log")
    wall = time.perf_counter() - t0
    cells = len(m.voxels) * m.settings.orientations
    return {"run": robot, "voxels": len(m.voxels), "cells": cells, "wall_s": wall, "cells_per_s": cells / wall,
            "reached": float(m.reached.mean()), "voxels_reached": float((m.fraction > 0).mean()),
            "radius_m": m.settings.radius, "load_before": load0, "load_after": os.getloadavg()[0]}


def verify_run(out: Path, sample: int) -> dict:
    log(f"--- verify {out} ({sample} cells re-solved)")
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    rep = verify_reachability(out, sample=sample)
    wall = time.perf_counter() - t0
    return {"run": "verify", "voxels": rep.voxels, "cells": rep.sample_cells, "wall_s": wall,
            "cells_per_s": rep.sample_cells / wall, "missed": rep.missed, "unconfirmed": rep.unconfirmed,
            "ok": rep.ok, "load_before": load0, "load_after": os.getloadavg()[0]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--resolution", type=float, default=0.05)
    p.add_argument("--orientations", type=int, default=50)
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--sample", type=int, default=1000, help="cells verify re-solves")
    p.add_argument("--robots", default="panda,ur5")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default=str(OUT))
    args = p.parse_args()
    if args.quick:
        args.resolution, args.orientations, args.sample = 0.2, 8, 100
    env = environment()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for robot in args.robots.split(","):
            rows.append(map_run(robot, Path(tmp) / robot, args))
        first = args.robots.split(",")[0]
        rows.append(verify_run(Path(tmp) / first, args.sample))
    head = ["run", "voxels", "cells", "wall [s]", "cells/s", "reached", "missed / re-solved", "load 1 min"]
    body = []
    for r in rows:
        if r["run"] == "verify":
            reached, missed = "-", f"{r['missed']} / {r['cells']} ({'ok' if r['ok'] else 'FAILED'})"
        else:
            reached, missed = f"{100 * r['reached']:.1f}%", "-"
        body.append([r["run"], f"{r['voxels']:,}", f"{r['cells']:,}", f"{r['wall_s']:.1f}", f"{r['cells_per_s']:,.0f}",
                     reached, missed, f"{r['load_before']:.1f} -> {r['load_after']:.1f}"])
    title = (f"Reachability maps: {args.resolution:g} m voxels, {args.orientations} orientations, "
             f"{args.workers} workers (engine local)")
    lines = [title, *header_lines(env), "", *text_table(head, body)]
    print("\n".join(lines))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    md = [f"# {title}", "", *[f"- {h}" for h in header_lines(env)], "",
          "| " + " | ".join(head) + " |", "|" + "---|" * len(head), *["| " + " | ".join(b) + " |" for b in body], "",
          "cells: voxels inside the reach sphere x orientations, each solved (2 seeds, 20 iterations, no restarts) "
          "and judged by Pinocchio in float64; verify re-solves a sample with 8 seeds, restarts and 150 iterations."]
    (out / "bench_reach.md").write_text("\n".join(md) + "\n")
    (out / "bench_reach.json").write_text(json.dumps({"env": env, "rows": rows}, indent=1, default=str) + "\n")
    log(f"wrote {out / 'bench_reach.md'}")


if __name__ == "__main__":
    main()
