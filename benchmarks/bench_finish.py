"""Benchmark: the float64 finish (Pinocchio's polish and judge) on 1 and on several processes
(``SolveConfig.finish_workers``, ``batchik.solver.finish_pool``), same targets, same process.

Cases: Panda and xArm7 at 100,000 targets (a single end frame; the xArm7 is the compiled engine's
robot), Talos at 20,000 (floating base, four frames). Two rows each:

- ``judge``: the exact answers ``q_true`` judged (``polished=True``, no refine), as the finish of the
  closed form's and the compiled engine's answers runs: Pinocchio's FK and verdict on every row;
- ``polish+judge``: ``q_true`` moved ~1 mrad (a uniform draw in +-2 mrad per joint), polished by the
  Pinocchio float64 refine and judged: the finish of the batched LM's float32 answers.

Each row calls :func:`batchik.solver.finish.polish_and_judge` with ``finish_workers`` 1 and N,
interleaved (1, N, 1, N, ...: the host is shared), ``--repeats`` times after an untimed warm-up
(the workers' start, their models, numba); the table shows the fastest wall of each and checks that
the answers are the same bit for bit (``q_out`` and every array of the verdict). Torch runs one
thread (the workers do too: a process is the unit of parallelism here). The load average
is read before and after each row: the host's other work takes cores the workers need, so beside
the wall times the table gives each finish's critical path in CPU seconds (the caller's and every
worker's own CPU time, the largest of them): the wall time with a free core per process.

``--solve``: before the rows, one default solve of each case with ``finish_workers=1`` (its
``result.timings``: the finish's share of a solve).

Run:  .venv/bin/python benchmarks/bench_finish.py                 (panda, xarm7 at 100,000; talos at 20,000)
      .venv/bin/python benchmarks/bench_finish.py --quick         (10,000 / 2,000, 2 repeats)
      .venv/bin/python benchmarks/bench_finish.py --cases panda --workers 2 4
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import torch

import batchik
from batchik.solver.config import SolveConfig
from batchik.solver.finish import polish_and_judge
from batchik.solver.problem import frames_problem

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ik import OUT, environment, write_results  # noqa: E402

CASES = {"panda": 100_000, "xarm7": 100_000, "talos": 20_000}
HEADERS = ["robot", "B", "finish", "workers", "wall 1 s", "wall N s", "speedup", "cpu 1 s", "cpu path N s",
           "cpu speedup", "us/target 1", "identical", "success %", "load before/after"]
TICK = os.sysconf("SC_CLK_TCK")


def inputs(name: str, B: int, seed: int = 0):
    """``(solver robot, task64, q_true (B, dof) float64, targets)`` of ``B`` reachable targets: the
    solver's variables (a floating base's six coordinates first), its float64 task, the user's targets."""
    r = batchik.load_robot(name)
    q = r.sample(B, generator=1234 + seed).double()
    if not r.floating:
        T = r.fk(q).double()
        return r, T, q, T.to(r.dtype)
    gen = np.random.default_rng(seed)
    pos = gen.uniform(-0.5, 0.5, size=(B, 3))
    w = gen.normal(size=(B, 3)) * 0.3
    quat = np.array([pin.Quaternion(pin.exp3(x)).coeffs() for x in w])  # [qx, qy, qz, qw]
    base = torch.from_numpy(np.concatenate([pos, quat], 1))
    T = r.fk(q.to(r.dtype), base.to(r.dtype))
    problem = frames_problem(r, T, SolveConfig(), None, False, None, None, None, None, None, False, None, 0.0, None,
                             False, stacklevel=2)
    return problem.robot, problem.task64, torch.cat([torch.from_numpy(np.concatenate([pos, w], 1)), q], 1), T


def cpu_of(pid: int) -> float:
    """CPU seconds (user + system) process ``pid`` has run, from /proc."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def finish_once(robot, q, task64, workers: int, polished: bool):
    """``(wall, cpu path, answer)``: the wall time of one finish and its critical path in CPU seconds,
    the most any one process spent (the caller's and each worker's CPU time over the call): the wall
    time the finish would take with a free core per process."""
    pool = robot.oracle.finish_pool() if workers > 1 else None
    pids = pool.pids() if pool is not None else []
    before = [cpu_of(p) for p in pids]
    c, t = time.process_time(), time.perf_counter()
    out = polish_and_judge(robot, q, task64, SolveConfig(finish_workers=workers), polished=polished)
    wall, caller = time.perf_counter() - t, time.process_time() - c
    workers_cpu = [cpu_of(p) - b for p, b in zip(pids, before)]
    return wall, max([caller, *workers_cpu]), out


def same(a, b) -> bool:
    (qa, va), (qb, vb) = a, b
    arrays = ("pos_err", "rot_err", "within_limits", "success", "collision_free", "min_distance", "jacobian")
    return torch.equal(qa, qb) and all(
        (getattr(va, f) is None and getattr(vb, f) is None) or np.array_equal(getattr(va, f), getattr(vb, f))
        for f in arrays)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", nargs="*", default=list(CASES), choices=sorted(CASES))
    ap.add_argument("--B", type=int, default=None,
                    help="targets of every case (default: panda, xarm7 100,000; talos 20,000)")
    ap.add_argument("--workers", nargs="*", type=int, default=[2])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="a tenth of the targets, 2 repeats")
    ap.add_argument("--solve", action="store_true", help="also one solve of each case: the finish's share (timings)")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args()
    argv = sys.argv[1:]
    repeats = 2 if args.quick else args.repeats
    # One torch thread, as a solve's automatic choice on a busy host: the one-process finish is
    # single-core work (the polish's torch steps on two OpenMP threads beside other work run slower).
    torch.set_num_threads(1)
    env = environment()
    rows, body, notes = [], [], []
    for name in args.cases:
        B = args.B or (CASES[name] // 10 if args.quick else CASES[name])
        robot, task64, q_true, T = inputs(name, B)
        if args.solve:
            t = time.perf_counter()
            res = batchik.solve(batchik.load_robot(name), T, generator=0, finish_workers=1)
            wall = time.perf_counter() - t
            tm = res.timings
            notes.append(f"solve {name} B={B} (finish_workers=1): wall {wall:.2f} s, iterate {tm['iterate']:.2f} s, "
                         f"refine {tm['refine']:.3f} s, judge {tm['judge']:.3f} s: the finish "
                         f"{100 * (tm['refine'] + tm['judge']) / tm['total']:.0f}% of the total, success "
                         f"{100 * res.success.double().mean().item():.3f}%")
            print(notes[-1], file=sys.stderr, flush=True)
        jitter = torch.empty_like(q_true).uniform_(-2e-3, 2e-3, generator=torch.Generator().manual_seed(1))
        for finish, q, polished in (("judge", q_true, True), ("polish+judge", q_true + jitter, False)):
            for n in args.workers:
                load0 = os.getloadavg()[0]
                finish_once(robot, q, task64, n, polished)  # warm-up: the workers, their models, numba
                best1 = bestn = cpu1 = cpun = float("inf")
                ok = True
                for _ in range(repeats):
                    t1, c1, a = finish_once(robot, q, task64, 1, polished)
                    tn, cn, b = finish_once(robot, q, task64, n, polished)
                    best1, bestn, cpu1, cpun = min(best1, t1), min(bestn, tn), min(cpu1, c1), min(cpun, cn)
                    ok = ok and same(a, b)
                load1 = os.getloadavg()[0]
                success = 100 * float(a[1].success.mean())
                row = dict(robot=name, B=B, finish=finish, workers=n, wall_1=best1, wall_n=bestn,
                           speedup=best1 / bestn, cpu_1=cpu1, cpu_path_n=cpun, cpu_speedup=cpu1 / cpun,
                           identical=ok, success=success, load=[load0, load1])
                rows.append(row)
                body.append([name, str(B), finish, str(n), f"{best1:.3f}", f"{bestn:.3f}", f"{best1 / bestn:.2f}x",
                             f"{cpu1:.3f}", f"{cpun:.3f}", f"{cpu1 / cpun:.2f}x", f"{1e6 * best1 / B:.1f}", "yes" if ok else "NO", f"{success:.3f}",
                             f"{load0:.1f} / {load1:.1f}"])
                print("  ".join(body[-1]), file=sys.stderr, flush=True)
        robot.oracle.close_finish_pool()
    notes += [
        "wall 1 / wall N: fastest of the repeats, the finish in the calling process / on N processes (the caller "
        "counted: N - 1 workers); speedup = wall 1 / wall N; identical: q_out and every verdict array equal bit "
        "for bit",
        f"the host is shared: the load average (1 min) before and after each row says how many cores other work "
        f"held ({env['cpus_usable']} usable)",
        "cpu 1: the one-process finish's CPU seconds; cpu path N: the most CPU seconds any one process (the caller, "
        "each worker: /proc) spent on the N-process finish, the wall it would take with a core per process; cpu "
        "speedup = cpu 1 / cpu path N (fastest of the repeats each): what the split gives where the cores are free",
    ]
    write_results(args.out, "bench_finish", "The float64 finish on 1 and N processes", env, argv, HEADERS, body, rows,
                  notes)


if __name__ == "__main__":
    main()
