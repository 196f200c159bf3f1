"""Benchmark: batchik's torch threads on a quiet and on a busy machine (issue 13), beside ik_LM.

Rows, on the quiet machine and then with ``--load`` CPU-bound competing processes running
(``python -c 'while True: pass'``, started ``--settle`` seconds before the busy rows, killed after):
  batchik auto  batchik.solve(robot, T, generator=0): the default, automatic threads (the count the
                chooser gives just before each timed run is in the row: ``threads_chosen``)
  batchik 2     threads=2
  batchik 1     threads=1
  rtb           roboticstoolbox-python's C++ ETS.ik_LM, one call per target, as bench_ik.py's ``rtb``
                peer (its helpers, not a copy: ilimit 30, slimit 100, tol 1e-6, joint_limits=True)
on the targets of bench_ik.py (float64 FK of robot.sample(B, generator=1234)), judged by bench_ik's
``judge`` (batchik.Oracle, Pinocchio float64) at 1 mm / 0.01 rad and 1e-5 m / 1e-4 rad.

Also (``--threshold-sizes``, quiet machine): batchik with 1 and with 2 threads at small batch sizes,
interleaved, the fastest of ``--threshold-repeats``: where 2 threads start to pay off, the value of
``batchik.solver.threads.SMALL_PROBLEMS``.

Timing: the fastest of ``--repeats`` runs after an untimed warm-up (every run in the JSON); a row
whose first run takes longer than ``--slow-s`` is not repeated (two threads beside the competing
processes can take a minute at 10,000 targets).

Run:  .venv/bin/python benchmarks/bench_busy.py            (panda, ur5 at B = 1000, 10000)
      .venv/bin/python benchmarks/bench_busy.py --quick    (B = 200, no threshold sweep)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import batchik  # noqa: E402
from batchik.solver import threads as solve_threads  # noqa: E402
from bench_ik import (OUT, RTBModel, check_rtb, environment, header_lines, judge, log, md_table,  # noqa: E402
                      run_rtb, text_table)

SOLVERS = {"batchik auto": None, "batchik 2": 2, "batchik 1": 1, "rtb": "rtb"}


# --------------------------------------------------------------------------------------------
# the competing load
# --------------------------------------------------------------------------------------------
class Load:
    """``n`` CPU-bound processes, started on entering and killed (by their ids) on leaving."""

    def __init__(self, n: int, settle: float):
        self.n, self.settle, self.procs = n, settle, []

    def __enter__(self):
        self.procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(self.n)]
        time.sleep(self.settle)
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            p.kill()
        for p in self.procs:
            p.wait()
        self.procs = []


def load_state() -> dict:
    """The load the automatic choice sees: 1-min average, others in the run queue, own share."""
    return {"loadavg": list(os.getloadavg()), "others_running": solve_threads._others_running_now(),
            "other_load": solve_threads.other_load()}


# --------------------------------------------------------------------------------------------
# solvers
# --------------------------------------------------------------------------------------------
def run_batchik(robot, T: torch.Tensor, warm: torch.Tensor, threads, repeats: int, slow_s: float):
    batchik.solve(robot, warm, generator=0, threads=threads)  # warm-up, not timed
    S = batchik.SolveConfig().seeds_per_target
    walls, chosen, res = [], [], None
    for k in range(repeats):
        chosen.append(solve_threads.auto_threads(len(T) * S) if threads is None else threads)
        t0 = time.perf_counter()
        out = batchik.solve(robot, T, generator=0, threads=threads)
        walls.append(time.perf_counter() - t0)
        res = out if res is None else res
        if walls[-1] > slow_s:
            break
    extra = {"threads": threads, "threads_chosen": chosen, "own_success": float(res.success.float().mean()),
             "own_timings": {k: round(v, 4) for k, v in res.timings.items()}}
    return res.q.double().numpy(), walls, extra


def time_row(robot, name: str, B: int, condition: str, solver: str, T64: np.ndarray, warm64: np.ndarray,
             oracle, rtb_model, args) -> dict:
    row = {"robot": name, "B": B, "condition": condition, "solver": solver, "load_at_start": load_state()}
    log(f"[{condition} {name} B={B}] {solver} ...")
    try:
        if solver == "rtb":
            if isinstance(rtb_model, Exception):
                raise rtb_model
            q, walls, extra = run_rtb(robot, T64, warm64[:4], rtb_model, repeats=args.loop_repeats)
        else:
            q, walls, extra = run_batchik(robot, torch.as_tensor(T64), torch.as_tensor(warm64), SOLVERS[solver],
                                          args.repeats, args.slow_s)
        row.update(judge(oracle, q, T64))
        wall = float(np.min(walls))
        row.update(wall_s=wall, targets_per_s=B / wall, wall_all_s=walls, extra=extra)
    except Exception as exc:  # in the table rather than a dead run
        row["error"] = f"{type(exc).__name__}: {exc}"
    log("   ", {k: v for k, v in row.items() if k in ("wall_s", "targets_per_s", "success_tight", "error", "extra")})
    return row


def threshold_sweep(robots: dict, sizes: list[int], repeats: int) -> list[dict]:
    """Quiet machine: batchik with 1 and 2 threads at each size, interleaved; the fastest of ``repeats``."""
    S = batchik.SolveConfig().seeds_per_target
    out = []
    for name, (robot, robot64) in robots.items():
        for B in sizes:
            T = robot64.fk(robot.sample(B, generator=1234).double())
            batchik.solve(robot, T[:16], generator=0, threads=2)
            walls = {1: [], 2: []}
            for _ in range(repeats):
                for n in (1, 2):
                    t0 = time.perf_counter()
                    batchik.solve(robot, T, generator=0, threads=n)
                    walls[n].append(time.perf_counter() - t0)
            w1, w2 = min(walls[1]), min(walls[2])
            out.append({"robot": name, "B": B, "problems": B * S, "wall_1_s": w1, "wall_2_s": w2,
                        "speedup_2_over_1": w1 / w2, "wall_all_s": {str(k): v for k, v in walls.items()}})
            log(f"[threshold {name} B={B}] 1 thread {w1 * 1e3:.1f} ms, 2 threads {w2 * 1e3:.1f} ms "
                f"(x{w1 / w2:.2f})")
    return out


# --------------------------------------------------------------------------------------------
# tables
# --------------------------------------------------------------------------------------------
HEADERS = ["robot", "B", "machine", "solver", "threads", "ok% 1mm/0.01rad", "ok% 1e-5m/1e-4rad", "wall s",
           "targets/s", "vs rtb"]


def table_rows(rows: list[dict]) -> list[list[str]]:
    rate = {(r["robot"], r["B"], r["condition"]): r.get("targets_per_s") for r in rows if r["solver"] == "rtb"}
    out = []
    for r in rows:
        if "error" in r:
            out.append([r["robot"], f"{r['B']:,}", r["condition"], r["solver"], "", "error: " + r["error"][:60],
                        "", "", "", ""])
            continue
        if r["solver"] == "rtb":
            threads = "1 (C++)"
        else:
            chosen = sorted(set(r["extra"]["threads_chosen"]))
            threads = "/".join(map(str, chosen)) + (" (auto)" if r["extra"]["threads"] is None else "")
        peer = rate.get((r["robot"], r["B"], r["condition"]))
        vs = f"{r['targets_per_s'] / peer:.2f}x" if peer and r["solver"] != "rtb" else ""
        out.append([r["robot"], f"{r['B']:,}", r["condition"], r["solver"], threads,
                    f"{100 * r['success_loose']:.2f}", f"{100 * r['success_tight']:.2f}", f"{r['wall_s']:.2f}",
                    f"{r['targets_per_s']:,.0f}", vs])
    return out


T_HEADERS = ["robot", "B", "problems (B x S)", "1 thread ms", "2 threads ms", "2 over 1"]


def threshold_rows(sweep: list[dict]) -> list[list[str]]:
    return [[s["robot"], f"{s['B']:,}", f"{s['problems']:,}", f"{1e3 * s['wall_1_s']:.1f}",
             f"{1e3 * s['wall_2_s']:.1f}", f"{s['speedup_2_over_1']:.2f}x"] for s in sweep]


NOTES = [
    "busy: LOAD CPU-bound processes (python -c 'while True: pass') run beside the benchmark, started SETTLE s "
    "before the busy rows; quiet: none (other work on the shared host may still run: see load_at_start in the JSON).",
    "batchik: solve(robot, T, generator=0), default SolveConfig (6 seeds, pos_tol 1e-5 m, rot_tol 1e-4 rad), "
    "float32 robot; 'auto' is threads=None, the default (its 'threads' column: the count the chooser gave before "
    "each timed run); '2' and '1' fix threads. The float64 Pinocchio polish and judge are in the time.",
    "rtb: roboticstoolbox-python ETS.ik_LM (C++), one call per target, bench_ik.py's rtb peer (ilimit 30, "
    "slimit 100, tol 1e-6 on E = 0.5|e|^2, joint_limits=True, q0 uniform), single-threaded.",
    "Every q is judged by batchik.Oracle (Pinocchio, float64), joints inside the URDF limits; wall s: the fastest "
    "of the timed runs (every run in the JSON; a run slower than --slow-s is not repeated); vs rtb: targets/s "
    "over rtb's on the same machine state.",
]


# --------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", default="panda,ur5")
    ap.add_argument("--sizes", default="1000,10000")
    ap.add_argument("--solvers", default=",".join(SOLVERS), help=f"comma list from {','.join(SOLVERS)}")
    ap.add_argument("--conditions", default="quiet,busy")
    ap.add_argument("--load", type=int, default=2, help="competing CPU-bound processes of the busy rows")
    ap.add_argument("--settle", type=float, default=5.0, help="seconds between starting the load and timing")
    ap.add_argument("--repeats", type=int, default=2, help="timed runs of each batchik row (fastest shown)")
    ap.add_argument("--loop-repeats", type=int, default=1, help="timed runs of each rtb row")
    ap.add_argument("--slow-s", type=float, default=15.0, help="a batchik run slower than this is not repeated")
    ap.add_argument("--threshold-sizes", default="100,250,500,1000,2000",
                    help="quiet 1-vs-2-thread sweep (empty: none)")
    ap.add_argument("--threshold-repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="smoke run: B = 200, no threshold sweep")
    ap.add_argument("--out", default=str(OUT), help="results folder (default benchmarks/out)")
    args = ap.parse_args(argv)
    if args.quick:
        args.sizes, args.threshold_sizes = "200", ""
    names = [s for s in args.robots.split(",") if s]
    sizes = [int(s) for s in args.sizes.split(",") if s]
    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    bad = sorted(set(solvers) - set(SOLVERS))
    if bad:
        ap.error(f"unknown solvers {bad}; choose from {list(SOLVERS)}")
    conditions = [s for s in args.conditions.split(",") if s]

    env = environment()
    env["small_problems"] = solve_threads.SMALL_PROBLEMS
    env["usable_cores"] = solve_threads.usable_cores()
    log("\n".join(header_lines(env)))
    robots, models, targets, checks = {}, {}, {}, {}
    for name in names:
        robot = batchik.load_robot(name)
        robot64 = batchik.load_robot(name, dtype=torch.float64)
        robots[name] = (robot, robot64)
        try:
            models[name] = RTBModel(robot)
            checks[name] = check_rtb(robot, models[name])
            if checks[name]["rtb_vs_batchik_fk_float64_robot"] > 1e-9:
                raise RuntimeError(f"rtb model disagrees with batchik: {checks[name]}")
        except Exception as exc:
            models[name] = exc
        warm = robot64.fk(robot.sample(16, generator=4321).double()).numpy()
        targets[name] = (warm, {B: robot64.fk(robot.sample(B, generator=1234).double()).numpy() for B in sizes})

    sweep = threshold_sweep(robots, [int(s) for s in args.threshold_sizes.split(",") if s], args.threshold_repeats) \
        if args.threshold_sizes and "quiet" in conditions else []

    rows: list[dict] = []

    def run_rows(condition: str) -> None:
        for name in names:
            robot, _ = robots[name]
            oracle = batchik.Oracle(robot)
            warm, by_size = targets[name]
            for B in sizes:
                for solver in solvers:
                    rows.append(time_row(robot, name, B, condition, solver, by_size[B], warm, oracle, models[name],
                                         args))

    for condition in conditions:
        if condition == "busy":
            with Load(args.load, args.settle):
                run_rows("busy")
        else:
            run_rows(condition)

    env["loadavg_end"] = list(os.getloadavg())
    notes = [n.replace("LOAD", str(args.load)).replace("SETTLE", f"{args.settle:g}") for n in NOTES]
    body = table_rows(rows)
    text = "\n".join(header_lines(env)) + "\n\n" + "\n".join(text_table(HEADERS, body))
    if sweep:
        text += "\n\nquiet machine, 1 vs 2 threads (SMALL_PROBLEMS = " \
                f"{solve_threads.SMALL_PROBLEMS:,}):\n" + "\n".join(text_table(T_HEADERS, threshold_rows(sweep)))
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cmd = ["benchmarks/bench_busy.py", *argv]
    (out / "bench_busy.json").write_text(json.dumps(
        {"environment": env, "command": cmd, "args": vars(args), "rtb_fk_checks": checks, "notes": notes,
         "results": rows, "threshold": sweep}, indent=2) + "\n")
    md = ["# Busy-machine benchmark: batchik's threads beside ik_LM, quiet and with competing processes", ""]
    md += [f"- {h}" for h in header_lines(env)] + [f"- command: `{' '.join(cmd)}`", ""]
    md += md_table(HEADERS, body)
    if sweep:
        md += ["", f"Quiet machine, batchik with 1 and 2 threads (the automatic choice is 1 thread below "
               f"SMALL_PROBLEMS = {solve_threads.SMALL_PROBLEMS:,} problems):", ""]
        md += md_table(T_HEADERS, threshold_rows(sweep))
    md += [""] + [f"- {n}" for n in notes]
    (out / "bench_busy.md").write_text("\n".join(md) + "\n")
    log(f"wrote {out / 'bench_busy.json'} and {out / 'bench_busy.md'}")
    return 0


if __name__ == "__main__":
    rc = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)  # as bench_ik.py: skip the teardown noise of rtb's nanobind modules
