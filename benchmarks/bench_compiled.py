"""Benchmark: the LM engines of ``solve()`` side by side on robots without a closed form.

Engines: ``batched`` (the torch LM over every target x seed), ``pinocchio`` (the per-target LM on
Pinocchio's C++ kinematics), ``compiled`` (the whole LM in numba, targets in parallel), and
roboticstoolbox's C++ ``ETS.ik_LM`` one call per target when ``import roboticstoolbox`` works (the
``bench`` extra; bench_ik.py's settings).

Targets: FK (float64) of ``robot.sample(B, generator=1234)``, solved with ``generator=0`` (the solve
derives its own stream from it, see ``solver_generator``). Each engine is run ``--repeats`` times,
interleaved in one process (the host is shared and noisy: engine A, B, C, A, B, C, ...), after an
untimed warm-up (numba's compilation, the oracle's library); the table shows the fastest run. Success
is Pinocchio's verdict (``batchik.Oracle.judge``) on the returned q at 1e-5 m / 1e-4 rad, limits
included. "floor": the compiled kernel's own time for one LM iteration (Jacobian, step, trial) of one
problem on one thread, without any bookkeeping (``batchik.solver.compiled.kernel_iteration_time``).

Trees (``--trees``, after the chains in the same run, B = ``--tree-B``: 100, 1000, 10000): ``batched``
against ``compiled`` on Talos (floating base, 4 frames, full pose: the tree kernel), Baxter (both
grippers, full pose: solved arm by arm, ``batchik.solver.pipeline._solve_groups``, so each arm on the
serial kernel) and Baxter position only (both arms in one tree kernel); targets
``wholebody_peer.reachable_tree_targets(..., seed=0)``, success judged by ``wholebody_peer.judge_tree``
(float64 Pinocchio on the URDF, every frame within 1e-5 m / 1e-4 rad, limits included).

Run:  .venv/bin/python benchmarks/bench_compiled.py                  (kinova, tiago, xarm7, z1; B = 1000, 10000; trees)
      .venv/bin/python benchmarks/bench_compiled.py --quick          (B = 200, 1 repeat)
      .venv/bin/python benchmarks/bench_compiled.py --robots --trees talos --tree-B 100 1000   (one tree only)
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

import batchik
from batchik.solver import compiled
from batchik.tasks import frame_task

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ik import OUT, RTBModel, environment, run_rtb, write_results  # noqa: E402

ENGINES = ("batched", "pinocchio", "compiled")
HEADERS = ["robot", "B", "engine", "success %", "wall s", "targets/s", "iterate s", "judge s", "vs batched",
           "floor ns/it"]


def _rtb_available() -> bool:
    try:
        import roboticstoolbox  # noqa: F401
    except Exception:  # noqa: BLE001  (absent, or broken by its numpy pins)
        return False
    return True


def bench(name: str, B: int, repeats: int, rtb: bool) -> list[dict]:
    robot = batchik.load_robot(name)
    r64 = batchik.load_robot(name, dtype=torch.float64)
    T = r64.fk(r64.sample(B, generator=1234).to(torch.float64))  # exactly reachable
    T32 = T.to(robot.dtype)
    oracle = r64.oracle
    task = frame_task(T)
    floor = compiled.kernel_iteration_time(r64, task, r64.sample(min(B, 200), generator=5).numpy(), repeats=20)
    for engine in ENGINES:  # warm-up: compilation, the seed library, torch's first calls
        batchik.solve(robot, T32[:16], generator=0, engine=engine)
    runs: dict[str, list] = {e: [] for e in ENGINES}
    for _ in range(repeats):
        for engine in ENGINES:  # interleaved: a noisy host slows every engine alike
            t0 = time.perf_counter()
            res = batchik.solve(robot, T32, generator=0, engine=engine)
            runs[engine].append((time.perf_counter() - t0, res))
    rows = []
    base = min(w for w, _ in runs["batched"])
    for engine in ENGINES:
        walls = [w for w, _ in runs[engine]]
        k = int(np.argmin(walls))
        res = runs[engine][k][1]
        v = oracle.judge(res.q.double().numpy(), T.numpy(), 1e-5, 1e-4)
        rows.append({
            "robot": name, "B": B, "engine": engine, "success": float(v.success.mean()),
            "wall_s": walls[k], "wall_all_s": walls, "iterate_s": res.timings["iterate"],
            "judge_s": res.timings["refine"] + res.timings["judge"],
            "speedup_vs_batched": base / walls[k], "floor_s_per_iteration": floor if engine == "compiled" else None,
            "mean_iterations": float(res.iterations.double().mean()),
        })
    if rtb:
        try:
            model = RTBModel(r64)
            n = min(B, 1000)  # one call per target: timed on a prefix
            q, wall, extra = run_rtb(r64, T.numpy()[:n], T.numpy()[:2], model, repeats=1)
            v = oracle.judge(q, T.numpy()[:n], 1e-5, 1e-4)
            rows.append({"robot": name, "B": B, "engine": f"rtb ik_LM (first {n})", "success": float(v.success.mean()),
                         "wall_s": min(wall) * B / n, "wall_all_s": wall, "iterate_s": None, "judge_s": None,
                         "speedup_vs_batched": base / (min(wall) * B / n), "floor_s_per_iteration": None, **extra})
        except Exception as exc:  # noqa: BLE001  (a robot rtb's URDF reader refuses)
            rows.append({"robot": name, "B": B, "engine": "rtb ik_LM", "error": repr(exc)[:200]})
    return rows


TREES = {"talos": ("talos", 1.0), "baxter": ("baxter", 1.0), "baxter-position": ("baxter", 0.0)}
"""bench row -> (wholebody_peer robot, rot_weight)."""


def bench_tree(name: str, B: int, repeats: int) -> list[dict]:
    """``batched`` against ``compiled`` on a tree robot (see the module docstring)."""
    from wholebody_peer import judge_tree, reachable_tree_targets, robot_setup, within_limits_tree

    peer, rot_weight = TREES[name]
    model, frames, joints, _ = robot_setup(peer)
    robot = batchik.load_robot(peer)
    assert list(robot.frames) == list(frames)
    idx_q = np.array([model.joints[model.getJointId(n)].idx_q for n in robot.joint_names])
    q_pin, T = reachable_tree_targets(model, frames, joints, B, seed=0)
    targets = torch.as_tensor(T)
    engines = ("batched", "compiled")
    for engine in engines:  # warm-up
        batchik.solve(robot, targets[:16], generator=0, engine=engine, rot_weight=rot_weight)
    runs: dict[str, list] = {e: [] for e in engines}
    for _ in range(repeats):
        for engine in engines:
            t0 = time.perf_counter()
            res = batchik.solve(robot, targets, generator=0, engine=engine, rot_weight=rot_weight)
            runs[engine].append((time.perf_counter() - t0, res))
    rows = []
    base = min(w for w, _ in runs["batched"])
    for engine in engines:
        walls = [w for w, _ in runs[engine]]
        k = int(np.argmin(walls))
        res = runs[engine][k][1]
        q = np.tile(q_pin[0], (B, 1))  # (the joints not solved for: neutral in both)
        if robot.floating:
            q[:, :7] = res.base_pose.double().numpy()
        q[:, idx_q] = res.q.double().numpy()
        pe, re = judge_tree(model, frames, q, T)
        ok = (pe.max(1) <= 1e-5) & within_limits_tree(model, joints, q, tol=0.0)
        if rot_weight:
            ok &= re.max(1) <= 1e-4
        rows.append({
            "robot": name, "B": B, "engine": engine, "success": float(ok.mean()),
            "claimed_success": float(res.success.double().mean()), "wall_s": walls[k], "wall_all_s": walls,
            "iterate_s": res.timings["iterate"], "judge_s": res.timings["refine"] + res.timings["judge"],
            "speedup_vs_batched": base / walls[k], "floor_s_per_iteration": None,
            "mean_iterations": float(res.iterations.double().mean()),
        })
    return rows


def table(rows: list[dict]) -> list[list[str]]:
    body = []
    for r in rows:
        if "error" in r:
            body.append([r["robot"], str(r["B"]), r["engine"], "error: " + r["error"][:50]] + [""] * 6)
            continue
        body.append([
            r["robot"], str(r["B"]), r["engine"], f"{100 * r['success']:.2f}", f"{r['wall_s']:.3f}",
            f"{r['B'] / r['wall_s']:,.0f}", "" if r["iterate_s"] is None else f"{r['iterate_s']:.3f}",
            "" if r["judge_s"] is None else f"{r['judge_s']:.3f}", f"{r['speedup_vs_batched']:.1f}x",
            "" if r["floor_s_per_iteration"] is None else f"{r['floor_s_per_iteration'] * 1e9:.0f}",
        ])
    return body


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", nargs="*", default=["kinova", "tiago", "xarm7", "z1"])
    ap.add_argument("--trees", nargs="*", default=list(TREES), choices=sorted(TREES),
                    help="tree robots (default talos, baxter, baxter-position; none: --trees with no name)")
    ap.add_argument("--tree-B", nargs="+", type=int, default=[100, 1000, 10000])
    ap.add_argument("--B", nargs="+", type=int, default=[1000, 10000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="B = 200, 1 repeat")
    ap.add_argument("--no-rtb", action="store_true", help="leave roboticstoolbox out even if installed")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    if args.quick:
        args.B, args.tree_B, args.repeats = [200], [200], 1
    rtb = not args.no_rtb and _rtb_available()
    env = environment()
    import numba

    env["numba"] = {"version": numba.__version__, "threading_layer": None, "threads": numba.get_num_threads()}
    rows = []
    for name in args.robots:
        for B in args.B:
            rows += bench(name, B, args.repeats, rtb)
            print(f"{name} B={B} done", file=sys.stderr)
    for name in args.trees:
        for B in args.tree_B:
            rows += bench_tree(name, B, args.repeats)
            print(f"{name} B={B} done", file=sys.stderr)
    try:
        env["numba"]["threading_layer"] = numba.threading_layer()
    except ValueError:
        pass
    notes = [
        "Targets: FK (float64) of robot.sample(B, generator=1234); solve(robot, T, generator=0, engine=...), default "
        "SolveConfig (6 seeds, 150 iterations), float32 robot; success judged by Pinocchio at 1e-5 m / 1e-4 rad.",
        f"Fastest of {args.repeats} runs, the engines interleaved in one process; every time is in the JSON.",
        "floor ns/it: the compiled kernel's time for one LM iteration of one problem on one thread (no bookkeeping).",
        "Trees: targets wholebody_peer.reachable_tree_targets(seed=0), solve(robot, T, generator=0, engine=...), "
        "float32 robot; success judged by wholebody_peer.judge_tree (every frame within 1e-5 m / 1e-4 rad, limits). "
        "talos: floating, 4 frames (the tree kernel); baxter: both grippers' full pose, solved arm by arm (each arm "
        "on the serial kernel or the batched LM); baxter-position: both arms' positions in one tree problem.",
        "rtb: roboticstoolbox ETS.ik_LM one call per target (bench_ik.py's settings), timed on a prefix and scaled."
        if rtb else "rtb: roboticstoolbox not importable here (the bench extra); left out.",
        f"numba threading layer: {env['numba']['threading_layer']}, {env['numba']['threads']} threads available.",
    ]
    write_results(args.out, "bench_compiled", "LM engines: batched, pinocchio, compiled", env, argv, HEADERS,
                  table(rows), rows, notes)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
