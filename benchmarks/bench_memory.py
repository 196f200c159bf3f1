"""Benchmark: peak memory per problem of a default solve (issue 13: below 2 KB per problem).

Each row runs in a fresh child process: load the robot (float32, defaults), draw the targets (float64
FK of robot.sample(B, generator=1234), as bench_ik.py), solve 16 of them once (warm-up: Pinocchio's
and torch's first allocations), then measure one ``batchik.solve(robot, T, generator=0, engine=...)`` of all B (``--engines``: the
default "auto", which takes these arms' closed forms to the per-target Pinocchio LM, and "batched",
the torch LM over every target x seed at once):

  CPU   the process's resident-set high-water mark (Linux ``VmHWM``, reset through
        ``/proc/self/clear_refs`` just before the solve) less its resident set before the solve:
        every byte the solve touched at its peak (torch, numpy and Pinocchio alike), not only tensors
  CUDA  ``torch.cuda.max_memory_allocated`` during the solve less the memory allocated before it
        (``--device cuda``, when a GPU is there)

divided by ``B x S`` problems (S = seeds_per_target, 6 by default); the solve's success at 1e-5 m /
1e-4 rad is in the row. The targets array itself (``B x 128`` bytes, float64 4 x 4) is allocated
before the measurement.

Run:  .venv/bin/python benchmarks/bench_memory.py              (panda, ur5 at B = 1,000, 10,000, 100,000)
      .venv/bin/python benchmarks/bench_memory.py --quick      (B = 1,000)
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import bench_ik  # noqa: E402  (environment and the results folder, shared)

HEADERS = ("robot", "B", "device", "engine", "problems", "peak bytes", "bytes/problem", "wall s", "ok% 1e-5/1e-4")

_CHILD = r"""
import json, sys, time
import torch, batchik
name, B, device, engine = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]

def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024

robot = batchik.load_robot(name, device=device)
T = batchik.load_robot(name, dtype=torch.float64, device=device).fk(robot.sample(B, generator=1234).double())
batchik.solve(robot, T[:16], generator=0, engine=engine)
if device == "cpu":
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # the high-water mark starts again from the resident set now
    before = status("VmRSS")
else:
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    before = torch.cuda.memory_allocated()
t0 = time.perf_counter()
r = batchik.solve(robot, T, generator=0, engine=engine)
if device != "cpu":
    torch.cuda.synchronize()
wall = time.perf_counter() - t0
peak = status("VmHWM") if device == "cpu" else torch.cuda.max_memory_allocated()
print(json.dumps({"peak_bytes": peak - before, "seeds": r.config.seeds_per_target, "wall_s": wall,
                  "success": float(r.success.double().mean())}))
"""


def measure(name: str, B: int, device: str, engine: str) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD, name, str(B), device, engine], capture_output=True, text=True)
    if out.returncode != 0:
        return {"robot": name, "B": B, "device": device, "engine": engine,
                "error": out.stderr.strip().splitlines()[-1]}
    row = json.loads(out.stdout.strip().splitlines()[-1])
    problems = B * row["seeds"]
    return {"robot": name, "B": B, "device": device, "engine": engine, "problems": problems, **row,
            "bytes_per_problem": row["peak_bytes"] / problems}


def table(rows: list[dict]) -> list[list[str]]:
    body = []
    for r in rows:
        if "error" in r:
            body.append([r["robot"], f"{r['B']:,}", r["device"], r["engine"], f"error: {r['error'][:80]}", "", "", "",
                         ""])
            continue
        body.append([r["robot"], f"{r['B']:,}", r["device"], r["engine"], f"{r['problems']:,}", f"{r['peak_bytes']:,}",
                     f"{r['bytes_per_problem']:,.0f}", f"{r['wall_s']:.2f}", f"{100 * r['success']:.2f}"])
    return body


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", default="panda,ur5")
    ap.add_argument("--sizes", default="1000,10000,100000")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--engines", default="auto,batched", help="SolveConfig.engine values, one row each")
    ap.add_argument("--quick", action="store_true", help="smoke run: B = 1,000")
    ap.add_argument("--out", default=str(bench_ik.OUT), help="folder for bench_memory.json and .md (default benchmarks/out)")
    args = ap.parse_args(argv)
    sizes = [1000] if args.quick else [int(s) for s in args.sizes.split(",") if s]
    env = bench_ik.environment()
    rows = [measure(name, B, args.device, engine) for name in args.robots.split(",") if name
            for engine in args.engines.split(",") if engine for B in sizes]
    bench_ik.write_results(args.out, "bench_memory", "Peak memory per problem of a default solve", env, argv, HEADERS,
                           table(rows), rows, [__doc__.split("\n\n")[1].replace("\n", " ")])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
