"""Benchmark: whole-body IK (issue 11), several frames of a kinematic tree, fixed or floating base,
batchik against a per-target Pinocchio damped-least-squares loop on the same tree, in one run, on the
same targets, judged the same way.

Robots (example-robot-data URDFs; wholebody_peer.ROBOTS):
  talos    talos_reduced.urdf, floating (free-flyer), gripper_left_base_link, gripper_right_base_link,
           left_sole_link, right_sole_link, full pose: 28 joints + the base (34 columns), 24 rows
  baxter   baxter.urdf, fixed, left_gripper, right_gripper, full pose: 14 joints, 12 rows
  allegro  allegro_right_hand.urdf, fixed, the four fingertips link_{3,7,11,15}.0_tip, POSITION only:
           16 joints, 12 rows
  g1       g1_29dof_rev_1_0.urdf, floating, left/right_rubber_hand, left/right_ankle_roll_link, full
           pose: 29 joints + the base (35 columns), 24 rows
The joints solved for are the movable joints on the root->frame paths (wholebody_peer.path_joints); the
others are held at pin.neutral.

Targets: wholebody_peer.reachable_tree_targets(model, frames, joints, B, seed=0): those joints uniform
in their URDF limits, the others neutral, a floating base at a position uniform in [-0.5, 0.5]^3 with a
uniformly random orientation; targets (B, F, 4, 4) = float64 Pinocchio FK of the frames, so every
target is exactly reachable. The first N targets of B = 1,000 and of B = 10,000 are the same.

Judge: wholebody_peer.judge_tree (float64 Pinocchio FK; a free-flyer quaternion normalised first). A
target is a success when EVERY frame is within 1e-5 m (|p - p_t|) and, full pose, 1e-4 rad
(|log3(R_t^T R)|), and the solved joints are inside their URDF limits.

Solvers:
  pin_dls        the CPU peer a user has: wholebody_peer.pin_dls_tree, per target, 10 random starts x 500
                 iterations, stacked log6 errors (position errors when position only), Jlog6 . LOCAL
                 frame Jacobians, damping 1e-6, full steps through pin.integrate (SE(3) for the base),
                 clipped to the limits, stop when every frame is within 1e-5 m / 1e-4 rad
  pin_dls_stall  the same with bench_ik's restart rule: a start is dropped when its error has not halved
                 in 50 iterations (faster, a few points of success either way)
  batchik        batchik.solve on the bundled robot (load_robot("talos"), ...) with its defaults, one call
                 for the batch; a floating base's pose from res.base_pose
The per-target loops run on the first --max-loop-targets (default 200) targets only, once per robot
(the same 200 for every B): their targets/s is measured on those 200 and "est. wall s" extrapolates it
to B; the table says so.

Run:  .venv/bin/python benchmarks/bench_wholebody.py                     # B = 1000, 10000; loops on 200
      .venv/bin/python benchmarks/bench_wholebody.py --robots allegro --sizes 1000 --max-loop-targets 50
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(ROOT))

from bench_ik import OUT, environment, header_lines, log, repeat  # noqa: E402
from wholebody_peer import (ROBOTS, judge_tree, pin_dls_tree, reachable_tree_targets, robot_setup,  # noqa: E402
                            within_limits_tree)

SOLVERS = ("pin_dls", "pin_dls_stall", "batchik")
LOOP_SOLVERS = {"pin_dls": {}, "pin_dls_stall": {"stall": 50}}  # pin_dls_tree keyword arguments
SIZES = (1000, 10000)
POS_TOL, ROT_TOL = 1e-5, 1e-4
LOOSE_TOL = (1e-3, 1e-2)
SEED = 0


# --------------------------------------------------------------------------------------------
# solvers: each returns (q_pin (n, nq) float64, claimed success (n,) bool, walls, extra)
# --------------------------------------------------------------------------------------------
def run_loop(model, frames, joints, rot_weight: float, T: np.ndarray, warm: np.ndarray, repeats: int, **kw):
    """Per target: wholebody_peer.pin_dls_tree, random starts from numpy's default_rng(0), reseeded
    before each timed run (every repeat gives the same answers)."""
    one = pin_dls_tree(model, frames, joints, rot_weight=rot_weight, **kw)
    rng = np.random.default_rng(0)
    for Tb in warm:  # warm-up, not timed
        one(Tb, rng)

    def loop():
        rng = np.random.default_rng(0)
        out = np.empty((len(T), model.nq))
        ok = np.zeros(len(T), dtype=bool)
        its = np.zeros(len(T), dtype=int)
        for b in range(len(T)):
            out[b], ok[b], its[b] = one(T[b], rng)
        return out, ok, its

    (q, ok, its), walls = repeat(loop, repeats)
    extra = {
        "median_iterations": float(np.median(its)), "mean_iterations": float(its.mean()),
        "median_iterations_successes": float(np.median(its[ok])) if ok.any() else None,
        "config": "pin_dls_tree(tries=10, it_max=500, eps=1e-6 (step), damp=1e-6, "
        f"rot_weight={rot_weight:g}, pos_tol={POS_TOL:g}, rot_tol={ROT_TOL:g}"
        + "".join(f", {k}={v!r}" for k, v in kw.items()) + ")",
    }
    return q, ok, walls, extra


def run_batchik(robot_name: str, model, frames: list[str], joints: list[str], rot_weight: float, T: np.ndarray,
                warm: np.ndarray, repeats: int):
    """``batchik.solve`` on the bundled whole-body robot, default settings (seeds, threads), one
    call for the whole batch: an untimed warm-up on ``warm``, then ``repeats`` timed calls with
    ``generator=0``. Returns Pinocchio's layout: the free flyer ``[x, y, z, qx, qy, qz, qw]`` from
    ``res.base_pose``, the joints by name, the others at ``pin.neutral``."""
    import pinocchio as pin

    import batchik

    robot = batchik.load_robot(robot_name)
    assert list(robot.frames) == list(frames), (robot.frames, frames)
    assert sorted(robot.joint_names) == sorted(joints), "batchik's variables are the peer's joints"
    idx_q = np.array([model.joints[model.getJointId(n)].idx_q for n in robot.joint_names])
    batchik.solve(robot, torch.as_tensor(warm), generator=0, rot_weight=rot_weight)
    targets = torch.as_tensor(T)
    res, walls = repeat(lambda: batchik.solve(robot, targets, generator=0, rot_weight=rot_weight), repeats)
    q = np.tile(pin.neutral(model), (len(T), 1))
    if robot.floating:
        q[:, :7] = res.base_pose.double().numpy()
    q[:, idx_q] = res.q.double().numpy()
    extra = {
        "timings": {k: round(v, 4) for k, v in res.timings.items()},
        "median_iterations": float(res.iterations.double().median()),
        "max_iterations": int(res.iterations.max()),
        "seeds_per_target": int(res.all_q.shape[1]),
        "torch_threads_default": "auto (batchik.solve threads=None)",
        "config": f"batchik.solve(robot, T, generator=0, rot_weight={rot_weight:g}) (defaults)",
    }
    return q, res.success.cpu().numpy(), walls, extra


# --------------------------------------------------------------------------------------------
# judging
# --------------------------------------------------------------------------------------------
def judge(model, frames, joints, rot_weight: float, q: np.ndarray, T: np.ndarray, claimed: np.ndarray) -> dict:
    pe, re = judge_tree(model, frames, q, T)
    lim = within_limits_tree(model, joints, q)
    pmax, rmax = pe.max(1), re.max(1)
    pose = rot_weight != 0

    def ok(pt, rt):
        return (pmax < pt) & ((rmax < rt) if pose else True) & lim

    s = ok(POS_TOL, ROT_TOL)
    return {
        "success": float(s.mean()), "failures": int((~s).sum()),
        "success_loose": float(ok(*LOOSE_TOL).mean()),
        "claimed_success": float(claimed.mean()),
        "claimed_but_not_within_tol": int((claimed & ~s).sum()),
        "median_max_pos_err": float(np.median(pmax)), "median_max_rot_err": float(np.median(rmax)),
        "within_limits": float(lim.mean()),
    }


# --------------------------------------------------------------------------------------------
# output
# --------------------------------------------------------------------------------------------
HEADERS = ["robot", "B", "solver", "targets", "success % (1e-5 m, 1e-4 rad)", "targets/s", "wall s",
           "est. wall for B s", "median iterations", "median max pos err", "median max rot err",
           "success % (1e-3 m, 1e-2 rad)"]


def table_rows(rows: list[dict]) -> list[list[str]]:
    out = []
    for r in rows:
        if "error" in r:
            out.append([r["robot"], f"{r['B']:,}", r["solver"], f"{r['n']:,}", "error: " + r["error"][:100]]
                       + [""] * (len(HEADERS) - 5))
            continue
        part = r["n"] != r["B"]
        n = f"{r['n']:,}" + (f" (first of {r['B']:,})" if part else "")
        est = f"{r['B'] / r['targets_per_s']:.1f} (extrapolated from first {r['n']:,})" if part else f"{r['wall_s']:.2f}"
        its = r["extra"].get("median_iterations")
        out.append([r["robot"], f"{r['B']:,}", r["solver"], n, f"{100 * r['success']:.2f}",
                    f"{r['targets_per_s']:,.1f}" + (f" (on the first {r['n']:,})" if part else ""), f"{r['wall_s']:.2f}",
                    est, "" if its is None else f"{its:.0f}", f"{r['median_max_pos_err']:.1e}",
                    "(position only)" if r["position_only"] else f"{r['median_max_rot_err']:.1e}",
                    f"{100 * r['success_loose']:.2f}"])
    return out


def robot_lines(robots: dict) -> list[str]:
    return [f"{name}: {r['urdf']}, {'floating (free-flyer)' if r['floating'] else 'fixed base'}, frames "
            f"{', '.join(r['frames'])}, {'position only' if r['position_only'] else 'full pose'}; "
            f"{len(r['joints'])} joints solved for ({r['columns']} columns, {r['rows']} rows), nq {r['nq']}, nv {r['nv']}"
            for name, r in robots.items()]


def render_text(env: dict, rows: list[dict], robots: dict) -> str:
    body = table_rows(rows)
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(HEADERS)]
    fmt = "  ".join("{:<%d}" % w for w in widths)
    lines = header_lines(env) + [""] + robot_lines(robots) + ["", fmt.format(*HEADERS), fmt.format(*("-" * w for w in widths))]
    lines += [fmt.format(*b) for b in body]
    return "\n".join(lines)


def render_md(env: dict, rows: list[dict], robots: dict, cmd: list[str], notes: list[str]) -> str:
    lines = ["# Whole-body IK: batchik vs a per-target Pinocchio DLS loop on the same tree", ""]
    lines += [f"- {h}" for h in header_lines(env)] + [f"- command: `{' '.join(cmd)}`", ""]
    lines += [f"- {x}" for x in robot_lines(robots)] + [""]
    lines += ["| " + " | ".join(HEADERS) + " |", "|" + "---|" * len(HEADERS)]
    lines += ["| " + " | ".join(b) + " |" for b in table_rows(rows)]
    lines += [""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


NOTES = [
    "Targets: wholebody_peer.reachable_tree_targets(model, frames, joints, B, seed=0): the solved joints uniform in "
    "their URDF limits, the others at pin.neutral, a floating base uniform in [-0.5, 0.5]^3 m with a uniformly random "
    "orientation; float64 Pinocchio FK of the frames, so every target is reachable. The first N targets of every B "
    "are the same.",
    "Judge: float64 Pinocchio FK (wholebody_peer.judge_tree); success = every frame within 1e-5 m and (full pose) "
    "1e-4 rad, and the solved joints inside their URDF limits. 'median max pos/rot err': the median over targets of "
    "the worst frame's error.",
    "pin_dls: wholebody_peer.pin_dls_tree per target (10 random starts in the limits, the base started at the mean "
    "target position with identity orientation, 500 iterations each, stacked log6 errors and Jlog6 . LOCAL "
    "Jacobians, or world position errors and LOCAL_WORLD_ALIGNED rows when position only, damping 1e-6, full "
    "pin.integrate step, clipped to the limits). pin_dls_stall: the same, a start dropped when its error has not "
    "halved in 50 iterations (bench_ik's rule).",
    "The per-target loops run ONCE per robot on the first --max-loop-targets targets (the same ones for every B): "
    "'targets/s' is measured on those, 'est. wall for B s' = B / that rate, an extrapolation, not a measurement.",
    "wall s: the solve only (targets, warm-up and judging not timed); the fastest of --repeats / --loop-repeats runs "
    "is shown (the 2-vCPU host is shared), all in the JSON.",
]


# --------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", default=",".join(ROBOTS), help=f"comma list from {','.join(ROBOTS)}")
    ap.add_argument("--sizes", default=",".join(map(str, SIZES)), help="comma list of B (default 1000,10000)")
    ap.add_argument("--solvers", default=",".join(SOLVERS), help=f"comma list from {','.join(SOLVERS)}")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    ap.add_argument("--max-loop-targets", type=int, default=200,
                    help="run the per-target loops on the first N targets only (default 200; 0 = all)")
    ap.add_argument("--repeats", type=int, default=2, help="timed runs of batchik (fastest shown)")
    ap.add_argument("--loop-repeats", type=int, default=1, help="timed runs of the per-target loops")
    ap.add_argument("--out", default=str(OUT), help="folder for bench_wholebody.json and .md (default benchmarks/out)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    robots = [r for r in args.robots.split(",") if r]
    solvers = [s for s in args.solvers.split(",") if s]
    sizes = [int(s) for s in args.sizes.split(",") if s]
    for bad, allowed, what in ((set(robots) - set(ROBOTS), ROBOTS, "robots"), (set(solvers) - set(SOLVERS), SOLVERS, "solvers")):
        if bad:
            ap.error(f"unknown {what} {sorted(bad)}; choose from {','.join(allowed)}")

    env = environment()
    log("\n".join(header_lines(env)))
    rows, robot_info = [], {}
    for name in robots:
        model, frames, joints, rw = robot_setup(name)
        urdf, floating, _, pos_only = ROBOTS[name]
        robot_info[name] = {"urdf": urdf, "floating": floating, "frames": frames, "position_only": pos_only,
                            "joints": joints, "nq": model.nq, "nv": model.nv,
                            "columns": len(joints) + 6 * floating, "rows": (3 if pos_only else 6) * len(frames)}
        _, warm = reachable_tree_targets(model, frames, joints, 2, seed=SEED + 4321)
        loop_done: dict[str, tuple] = {}  # solver -> (n, T[:n], row fields): the loops run once per robot
        for B in sizes:
            t0 = time.perf_counter()
            _, T = reachable_tree_targets(model, frames, joints, B, seed=SEED)
            log(f"[{name}] B={B}: targets in {time.perf_counter() - t0:.1f} s")
            for solver in solvers:
                loop = solver in LOOP_SOLVERS
                n = min(B, args.max_loop_targets) if loop and args.max_loop_targets else B
                row = {"robot": name, "solver": solver, "B": B, "n": n, "position_only": pos_only}
                log(f"[{name}] B={B} {solver} on {n} targets ...")
                try:
                    if loop and solver in loop_done and loop_done[solver][0] == n:
                        assert np.array_equal(loop_done[solver][1], T[:n])  # the same targets: reuse the run
                        row.update(loop_done[solver][2], reused_from_B=loop_done[solver][3])
                    else:
                        if loop:
                            q, claimed, walls, extra = run_loop(model, frames, joints, rw, T[:n], warm,
                                                                args.loop_repeats, **LOOP_SOLVERS[solver])
                        else:
                            q, claimed, walls, extra = run_batchik(name, model, frames, joints, rw, T[:n], warm,
                                                                   args.repeats)
                        fields = judge(model, frames, joints, rw, q, T[:n], claimed)
                        wall = float(np.min(walls))
                        fields.update(wall_s=wall, targets_per_s=n / wall, wall_all_s=walls, extra=extra)
                        row.update(fields)
                        if loop:
                            loop_done[solver] = (n, T[:n].copy(), fields, B)
                except Exception as exc:  # a solver that fails: its row says why, the others still run
                    row["error"] = f"{type(exc).__name__}: {exc}"
                log("   ", {k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()})
                rows.append(row)

    env["loadavg_end"] = list(os.getloadavg())
    print(render_text(env, rows, robot_info))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cmd = ["benchmarks/bench_wholebody.py", *argv]
    (out / "bench_wholebody.json").write_text(json.dumps(
        {"environment": env, "command": cmd, "args": vars(args), "tolerance": [POS_TOL, ROT_TOL],
         "loose_tolerance": LOOSE_TOL, "target_seed": SEED, "robots": robot_info, "notes": NOTES, "results": rows},
        indent=2) + "\n")
    (out / "bench_wholebody.md").write_text(render_md(env, rows, robot_info, cmd, NOTES))
    log(f"wrote {out / 'bench_wholebody.json'} and {out / 'bench_wholebody.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
