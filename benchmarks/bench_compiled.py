"""Benchmark: the LM engines of ``solve()`` side by side on robots without a closed form.

Engines: ``batched`` (the torch LM over every target x seed), ``pinocchio`` (the per-target LM on
Pinocchio's C++ kinematics), ``compiled`` (the whole LM in numba, targets in parallel), and
roboticstoolbox's C++ ``ETS.ik_LM`` one call per target at tol 1e-8 when ``import roboticstoolbox``
works (the ``bench`` extra). Robots: kinova, tiago, xarm7, z1 and iiwa14 (rtb-data's URDF, see
:data:`IIWA14`). Each chain robot also gets bench_latency.py's one-target-per-call rows (batchik's
default solve against ``ik_LM``), in a second table.

Targets: FK (float64) of ``robot.sample(B, generator=1234)``, solved with ``generator=0`` (the solve
derives its own stream from it, see ``solver_generator``). Each engine is run ``--repeats`` times,
interleaved in one process (the host is shared and noisy: engine A, B, C, A, B, C, ...), after an
untimed warm-up (numba's compilation, the oracle's library); the table shows the fastest run. Success
is Pinocchio's verdict (``batchik.Oracle.judge``) on the returned q at 1e-5 m / 1e-4 rad, limits
included. "floor": the compiled kernel's own time for one LM iteration (Jacobian, step, trial) of one
problem on one thread, without any bookkeeping (``batchik.solver.compiled.kernel_iteration_time``),
measured between the row's runs; "floor %": that time for the row's iterations over the row's wall.

Trees (``--trees``, after the chains in the same run, B = ``--tree-B``: 100, 1000, 10000): ``batched``
against ``compiled`` on Talos (floating base, 4 frames, full pose: the tree kernel), Baxter (both
grippers, full pose: solved arm by arm, ``batchik.solver.pipeline._solve_groups``, so each arm on the
serial kernel) and Baxter position only (both arms in one tree kernel); targets
``wholebody_peer.reachable_tree_targets(..., seed=0)``, success judged by ``wholebody_peer.judge_tree``
(float64 Pinocchio on the URDF, every frame within 1e-5 m / 1e-4 rad, limits included).

Run:  .venv/bin/python benchmarks/bench_compiled.py                  (kinova, tiago, xarm7, z1; B = 1000, 10000; trees)
      .venv/bin/python benchmarks/bench_compiled.py --quick          (B = 200, 1 repeat)
      .venv/bin/python benchmarks/bench_compiled.py --latency-only   (one target per call, these robots and panda, ur5)
      .venv/bin/python benchmarks/bench_compiled.py --robots --trees talos --tree-B 100 1000   (one tree only)
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

import batchik
from batchik.solver import compiled
from batchik.tasks import frame_task

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ik import OUT, RTBModel, environment, md_table, text_table, write_results  # noqa: E402

ENGINES = ("batched", "pinocchio", "compiled")
HEADERS = ["robot", "B", "engine", "success %", "wall s", "targets/s", "iterate s", "judge s", "vs batched",
           "vs rtb", "iterations", "floor ns/it", "floor %"]
RTB_TOL = 1e-8
"""rtb ``ik_LM``'s tolerance on its ``E = 0.5 |e|^2`` (the issue's baseline)."""

IIWA14 = "lbr_iiwa_14_r820"
"""rtb-data ships the KUKA iiwa14 as xacro with its URDF generated beside it; batchik's registry has no
iiwa14, so the benchmark loads that URDF file (``tool0`` its end frame)."""


def load(name: str, dtype: torch.dtype | None = None) -> batchik.Robot:
    """A registry robot, or ``iiwa14`` from rtb-data's URDF (:data:`IIWA14`)."""
    kwargs = {} if dtype is None else {"dtype": dtype}
    if name != "iiwa14":
        return batchik.load_robot(name, **kwargs)
    import rtbdata

    package = Path(rtbdata.__file__).parent / "xacro" / "kuka_description"
    try:  # rtb's URDF reader resolves the meshes' package://kuka_lbr_iiwa_support through xacrodoc
        from xacrodoc import packages

        packages.update_package_cache({"kuka_lbr_iiwa_support": str(package / "kuka_lbr_iiwa")})
    except ImportError:
        pass
    return batchik.load_robot(str(package / "kuka_lbr_iiwa" / "urdf" / f"{IIWA14}.urdf"), ee="tool0", **kwargs)


def _rtb_available() -> bool:
    try:
        import roboticstoolbox  # noqa: F401
    except Exception:  # noqa: BLE001  (absent, or broken by its numpy pins)
        return False
    return True


def _rtb_row(name: str, B: int, r64, T: np.ndarray, oracle, base: float, floor: float) -> dict:
    """rtb's ``ik_LM`` at :data:`RTB_TOL`, one call per target, on the first ``min(B, 1000)`` targets
    (its time scaled to ``B``), judged as batchik's rows."""
    from bench_latency import rtb_solve

    model = RTBModel(r64)
    n = min(B, 1000)
    rng = np.random.default_rng(0)
    rtb_solve(model, r64, T[:2], rng, RTB_TOL)  # warm-up
    iters: list[int] = []
    t0 = time.perf_counter()
    q = rtb_solve(model, r64, T[:n], rng, RTB_TOL, iters)
    wall = (time.perf_counter() - t0) * B / n
    v = oracle.judge(q, T[:n], 1e-5, 1e-4)
    label = "rtb ik_LM" + ("" if n == B else f" (first {n})")
    return {"robot": name, "B": B, "engine": label, "success": float(v.success.mean()), "wall_s": wall,
            "wall_all_s": [wall], "iterate_s": None, "judge_s": None, "speedup_vs_batched": base / wall,
            "iterations": sum(iters) * B / n, "floor_s_per_iteration": floor,
            "config": f"ik_LM(T, q0 uniform, ilimit=30, slimit=100, tol={RTB_TOL:g}, joint_limits=True)"}


def bench(name: str, B: int, repeats: int, rtb: bool) -> list[dict]:
    robot = load(name)
    r64 = load(name, dtype=torch.float64)
    T = r64.fk(r64.sample(B, generator=1234).to(torch.float64))  # exactly reachable
    T32 = T.to(robot.dtype)
    oracle = r64.oracle
    task = frame_task(T)
    for engine in ENGINES:  # warm-up: compilation, the seed library, torch's first calls
        batchik.solve(robot, T32[:16], generator=0, engine=engine)
    floor_q = r64.sample(min(B, 200), generator=5).numpy()
    floors = [compiled.kernel_iteration_time(r64, task, floor_q, repeats=20)]
    runs: dict[str, list] = {e: [] for e in ENGINES}
    for _ in range(repeats):
        for engine in ENGINES:  # interleaved: a noisy host slows every engine alike
            t0 = time.perf_counter()
            res = batchik.solve(robot, T32, generator=0, engine=engine)
            runs[engine].append((time.perf_counter() - t0, res))
        floors.append(compiled.kernel_iteration_time(r64, task, floor_q, repeats=20))  # the floor, in turn
    floor = min(floors)
    rows = []
    base = min(w for w, _ in runs["batched"])
    for engine in ENGINES:
        walls = [w for w, _ in runs[engine]]
        k = int(np.argmin(walls))
        res = runs[engine][k][1]
        v = oracle.judge(res.q.double().numpy(), T.numpy(), 1e-5, 1e-4)
        rows.append({
            "robot": name, "B": B, "engine": engine, "success": float(v.success.mean()),
            "claimed_success": float(res.success.double().mean()),
            "wall_s": walls[k], "wall_all_s": walls, "iterate_s": res.timings["iterate"],
            "judge_s": res.timings["refine"] + res.timings["judge"],
            "speedup_vs_batched": base / walls[k], "floor_s_per_iteration": floor, "floor_all_s": floors,
            "iterations": float(res.iterations.double().sum()),
            "mean_iterations": float(res.iterations.double().mean()),
        })
    if rtb:
        try:
            rows.append(_rtb_row(name, B, r64, T.numpy(), oracle, base, floor))
        except Exception as exc:  # noqa: BLE001  (a robot rtb's URDF reader refuses)
            rows.append({"robot": name, "B": B, "engine": "rtb ik_LM", "error": repr(exc)[:200]})
    rtb_wall = next((r["wall_s"] for r in rows if r["engine"].startswith("rtb") and "error" not in r), None)
    for r in rows:
        if "error" not in r:
            r["speedup_vs_rtb"] = None if rtb_wall is None else rtb_wall / r["wall_s"]
            # the kernel's own time for the row's iterations, one thread, as a share of the row's wall
            r["floor_fraction"] = r["floor_s_per_iteration"] * r["iterations"] / r["wall_s"]
    return rows


def latency(names: list[str], scale: float, rtb: bool) -> list[dict]:
    """One target per call (bench_latency.py's rows, B = 1): batchik's default solve against rtb's
    ``ik_LM`` at :data:`RTB_TOL`, call by call in turn."""
    import bench_latency

    solvers = ["batchik", "rtb_1e-8"] if rtb else ["batchik"]
    rows = []
    for name in names:
        try:
            rows += bench_latency.run(name, [1], scale, solvers, load=load)
        except Exception as exc:  # noqa: BLE001  (a robot rtb's URDF reader refuses)
            rows.append({"robot": name, "B": 1, "solver": "rtb_1e-8", "error": repr(exc)[:200]})
        print(f"{name} latency done", file=sys.stderr)
    return rows


LATENCY_NOTE = ("bench_latency.py's rows at B = 1 for these robots: batchik.solve(robot, T, generator=0) (default "
                "engine, float32 robot, Pinocchio's judge included) against rtb ik_LM at tol 1e-8, call by call in "
                "turn; x rtb ik_LM: median latency / rtb's.")
LATENCY_HEADERS = ["robot", "solver", "calls", "median ms/call", "p90 ms/call", "x rtb ik_LM", "ok% 1e-5/1e-4"]


def latency_table(rows: list[dict]) -> list[list[str]]:
    body = []
    for r in rows:
        if "error" in r:
            body.append([r["robot"], r["solver"], "error: " + r["error"][:60]] + [""] * 4)
            continue
        body.append([r["robot"], r["solver"], str(r["calls"]), f"{r['median_ms_per_call']:.3f}",
                     f"{r['p90_ms_per_call']:.3f}", f"{r.get('ratio_to_fastest_rtb', float('nan')):.2f}",
                     f"{100 * r['success_tight']:.2f}"])
    return body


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
            body.append([r["robot"], str(r["B"]), r["engine"], "error: " + r["error"][:50]] + [""] * 9)
            continue

        def opt(key, fmt):
            return "" if r.get(key) is None else fmt.format(r[key])

        body.append([
            r["robot"], str(r["B"]), r["engine"], f"{100 * r['success']:.2f}", f"{r['wall_s']:.3f}",
            f"{r['B'] / r['wall_s']:,.0f}", opt("iterate_s", "{:.3f}"), opt("judge_s", "{:.3f}"),
            f"{r['speedup_vs_batched']:.1f}x", opt("speedup_vs_rtb", "{:.1f}x"), opt("iterations", "{:,.0f}"),
            "" if r.get("floor_s_per_iteration") is None else f"{r['floor_s_per_iteration'] * 1e9:.0f}",
            "" if r.get("floor_fraction") is None else f"{100 * r['floor_fraction']:.1f}",
        ])
    return body


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", nargs="*", default=["kinova", "tiago", "xarm7", "z1", "iiwa14"])
    ap.add_argument("--trees", nargs="*", default=list(TREES), choices=sorted(TREES),
                    help="tree robots (default talos, baxter, baxter-position; none: --trees with no name)")
    ap.add_argument("--tree-B", nargs="+", type=int, default=[100, 1000, 10000])
    ap.add_argument("--B", nargs="+", type=int, default=[1000, 10000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="B = 200, 1 repeat")
    ap.add_argument("--no-rtb", action="store_true", help="leave roboticstoolbox out even if installed")
    ap.add_argument("--latency-calls", type=float, default=1.0,
                    help="scale of bench_latency.py's one-target calls (400 a robot); 0: no latency rows")
    ap.add_argument("--latency-only", action="store_true",
                    help="only the one-target table (no engine or tree rows), written as bench_compiled_latency.md")
    ap.add_argument("--latency-robots", nargs="*", default=None,
                    help="robots of the one-target rows (default: --robots, then panda and ur5, the closed forms "
                         "whose bar is rtb's own latency)")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    if args.quick:
        args.B, args.tree_B, args.repeats, args.latency_calls = [200], [200], 1, min(args.latency_calls, 0.1)
    if args.latency_only:
        args.B, args.trees, args.latency_calls = [], [], args.latency_calls or 1.0
    rtb = not args.no_rtb and _rtb_available()
    env = environment()
    import numba

    env["numba"] = {"version": numba.__version__, "threading_layer": None, "threads": numba.get_num_threads()}
    rows = []
    for name in args.robots:
        for B in args.B:
            rows += bench(name, B, args.repeats, rtb)
            print(f"{name} B={B} done", file=sys.stderr)
    latency_robots = args.latency_robots if args.latency_robots is not None else (
        args.robots + [r for r in ("panda", "ur5") if r not in args.robots])
    lat = latency(latency_robots, args.latency_calls, rtb) if args.latency_calls > 0 else []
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
        "floor ns/it: the compiled kernel's time for one LM iteration (Jacobian, damped 6 x 6 step, trial FK and "
        "error) of one problem on one thread, no bookkeeping (compiled.kernel_iteration_time, the fastest of "
        f"{args.repeats + 1} measures taken between the row's runs). iterations: the row's LM iterations, all "
        "targets (rtb: its own count, scaled to B). floor %: floor ns/it x iterations / wall s, the share of "
        "the row's wall that the same iterations take in the kernel on one thread (100% = nothing but "
        "iterating; the compiled engine may exceed it on 2 threads).",
        "vs rtb: rtb ik_LM's wall / the row's wall (throughput ratio, same targets, same process).",
        "Trees: targets wholebody_peer.reachable_tree_targets(seed=0), solve(robot, T, generator=0, engine=...), "
        "float32 robot; success judged by wholebody_peer.judge_tree (every frame within 1e-5 m / 1e-4 rad, limits). "
        "talos: floating, 4 frames (the tree kernel); baxter: both grippers' full pose, solved arm by arm (each arm "
        "on the serial kernel or the batched LM); baxter-position: both arms' positions in one tree problem.",
        f"rtb: roboticstoolbox ETS.ik_LM (C++) one call per target, tol={RTB_TOL:g} on E = 0.5|e|^2, ilimit=30, "
        "slimit=100, joint_limits=True, q0 uniform in the limits; timed on the first 1000 targets and scaled to B; "
        "judged by Pinocchio as batchik's rows." if rtb else "rtb: roboticstoolbox not importable here (the bench "
        "extra); left out.",
        "iiwa14: rtb-data's generated URDF of the KUKA LBR iiwa 14 R820 (tool0), loaded by path (not in the "
        "registry).",
        f"Load average at the end of the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (the host is shared: "
        "absolute times depend on it; the ratios are of runs interleaved in one process).",
        f"numba threading layer: {env['numba']['threading_layer']}, {env['numba']['threads']} threads available.",
    ]
    if args.latency_only:  # (its own report: the engine rows' file is left as it is)
        write_results(args.out, "bench_compiled_latency", "One target per call (median latency)", env, argv,
                      LATENCY_HEADERS, latency_table(lat), lat, [LATENCY_NOTE, notes[-2], notes[-1]])
        return 0
    write_results(args.out, "bench_compiled", "LM engines: batched, pinocchio, compiled", env, argv, HEADERS,
                  table(rows), rows + lat, notes)
    if lat:  # the one-target rows: a second table in the same report (their rows are in the JSON above)
        md = ["", "## One target per call (median latency)", ""] + md_table(LATENCY_HEADERS, latency_table(lat))
        md += ["", f"- {LATENCY_NOTE}"]
        with open(Path(args.out) / "bench_compiled.md", "a") as f:
            f.write("\n".join(md) + "\n")
        print("\n".join(text_table(LATENCY_HEADERS, latency_table(lat))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
