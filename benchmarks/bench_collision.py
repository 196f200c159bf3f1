"""Benchmark: collision-free IK (issue 12), batchik against a per-target Pinocchio + coal loop, in one
run, on the same targets, judged by one independent coal model.

Scenes (JSON world files in benchmarks/scenes/, obstacles in the robot's base frame):
  panda_self   Panda, self-collision only (example-robot-data's panda.srdf)
  panda_cell   Panda on a table (box under and in front of it), a shelf in front (6 boxes), two
               spheres and a capsule
  ur5_cell     UR5 (ur5.srdf) on a floor (box), a wall (box) beside it and a sphere

Targets: float64 FK of the first --n configurations of ``robot.sample(., generator=1234)`` that are
collision-free on the real collision meshes (self, under the SRDF, and world) according to the judge
below: every target has a collision-free answer.

Judge (tests/collision_reference.py, independent of batchik.collision): Pinocchio's model and
COLLISION GeometryModel of the URDF, ``addAllCollisionPairs`` minus the SRDF's disabled pairs, every
robot geometry paired with every world obstacle (coal Sphere / Box / Capsule), coal's
``computeCollisions`` (security margin 0). A solver's answer is a success when
``batchik.Oracle.judge`` passes it at 1e-5 m / 1e-4 rad inside the URDF limits AND the judge finds no
collision. "colliding successes": answers the solver itself calls successful that the judge finds
colliding; "colliding answers": every answer the judge finds colliding.

Solvers:
  pin_coll          the CPU peer a user has: bench_ik's per-target Pinocchio DLS loop (``pin_dls``: log6
                    error, Jlog6 . LOCAL Jacobian, damping 1e-3, clipping, 10 random starts, |log6| < 1e-6)
                    then coal's check on the same model as the judge; a colliding answer is re-solved
                    from new random starts, up to --attempts solves per target
  batchik           batchik.solve(robot, T, self_collision=True, world=World.from_json(scene) (None for
                    panda_self), srdf=<the judge's SRDF>, margin=0.0, generator=0)
  batchik_nocoll    batchik.solve(robot, T, generator=0): collisions not considered (how many of its
                    answers collide); its speed against earlier trees is bench_ik / bench_tasks' business

Run:  .venv/bin/python benchmarks/bench_collision.py                 # 10,000 targets per scene, peer on 1,000
      .venv/bin/python benchmarks/bench_collision.py --n 200 --peer-only
"""

from __future__ import annotations

import argparse
import collections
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

import batchik  # noqa: E402
from bench_ik import OUT, environment, header_lines, log, pin_dls, repeat  # noqa: E402
from tests.collision_reference import reference_model, srdf_path  # noqa: E402

SCENE_DIR = HERE / "scenes"
SCENES = {
    "panda_self": ("panda", "panda_self.json", "Panda, self-collision only"),
    "panda_cell": ("panda", "panda_cell.json", "Panda: table (box_0), shelf (box_1 back, box_2-3 sides, box_4-5 boards), 2 spheres, a capsule"),
    "ur5_cell": ("ur5", "ur5_cell.json", "UR5: floor (box_0), wall (box_1), a sphere"),
}
SOLVERS = ("pin_coll", "batchik", "batchik_nocoll")
POS_TOL, ROT_TOL = 1e-5, 1e-4
CUROBO_TOL = (5e-3, 0.05)  # cuRobo's published IK tolerance (5 mm, 0.05 rad)
CUROBO = ("cuRobo (GPU) publishes ~9,100 collision-free IK targets/s at 5 mm / 0.05 rad (the figure quoted "
          "in issue 12; not run here: no GPU, a different tolerance and its own world/robot spheres, no check "
          "on the real meshes)")


# --------------------------------------------------------------------------------------------
# scenes, targets, collision rates
# --------------------------------------------------------------------------------------------
def load_scene(scene: str) -> tuple[str, Path, dict]:
    robot_name, file, _ = SCENES[scene]
    path = SCENE_DIR / file
    return robot_name, path, json.loads(path.read_text())


def is_empty(world: dict) -> bool:
    return not any(world.get(k) for k in ("spheres", "boxes", "capsules"))


def collision_rates(robot, ref, samples: int, seed: int = 7) -> dict:
    """How often a configuration uniform in the limits collides: with itself (SRDF), with the world,
    at all, and with each obstacle (the share of configurations that touch it)."""
    q = robot.sample(samples, generator=seed).double().numpy()
    self_c, world_c = ref.self_collides(q), ref.world_collides(q)
    hits = collections.Counter()
    for qb in q[world_c]:
        hits.update({b for _, b in ref.colliding_pairs(qb) if b.startswith("world_")})
    return {
        "samples": samples, "seed": seed, "self": float(self_c.mean()), "world": float(world_c.mean()),
        "any": float((self_c | world_c).mean()),
        "per_obstacle": {k: hits[k] / samples for k in sorted(hits)},
    }


def make_targets(robot, robot64, ref, n: int, seed: int = 1234):
    """(q (n, dof) float64, T (n, 4, 4) float64, drawn): the first n collision-free configurations of
    robot.sample(., generator=seed) (more draws with seed + 1, ... if needed) and their float64 FK."""
    keep, drawn, k = [], 0, 0
    while sum(len(x) for x in keep) < n:
        q = robot.sample(max(2 * n, 64), generator=seed + k).double().numpy()
        drawn += len(q)
        keep.append(q[~ref.collides(q)])
        k += 1
    q = np.concatenate(keep)[:n]
    T = robot64.fk(torch.as_tensor(q)).numpy()
    return q, T, drawn


# --------------------------------------------------------------------------------------------
# solvers: each returns (q (n, dof) float64, claimed success (n,) bool, walls, extra)
# --------------------------------------------------------------------------------------------
def run_pin_coll(robot, oracle, coll, T: np.ndarray, warm: np.ndarray, attempts: int, repeats: int):
    """Per target: the DLS loop; a converged answer that coal finds colliding is solved again from
    new random starts (same numpy stream), up to ``attempts`` solves; a solve that does not converge
    in its 10 starts ends the target (failure)."""
    one = pin_dls(robot, oracle)
    collides = coll.collides

    def solve_one(Tb, rng):
        q, ok, its = one(Tb, rng)
        k = 1
        while ok and collides(q)[0]:
            if k == attempts:
                return q, False, True, its, k
            q, ok, more = one(Tb, rng)
            its += more
            k += 1
        return q, ok, False, its, k  # q, success (converged, free), gave up colliding, iterations, solves

    rng = np.random.default_rng(0)
    for Tb in warm:  # warm-up, not timed
        solve_one(Tb, rng)

    def loop():
        rng = np.random.default_rng(0)
        out = np.empty((len(T), robot.dof))
        ok = np.zeros(len(T), dtype=bool)
        gave_up = np.zeros(len(T), dtype=bool)
        its = np.zeros(len(T), dtype=int)
        solves = np.zeros(len(T), dtype=int)
        for b in range(len(T)):
            out[b], ok[b], gave_up[b], its[b], solves[b] = solve_one(T[b], rng)
        return out, ok, gave_up, its, solves

    (q, ok, gave_up, its, solves), walls = repeat(loop, repeats)
    extra = {
        "mean_iterations": float(its.mean()), "mean_solves": float(solves.mean()),
        "targets_resolved": int((solves > 1).sum()), "gave_up_colliding": int(gave_up.sum()),
        "config": f"pin_dls defaults (tries=10, it_max=1000, |log6|<1e-6, damp=1e-3, stall 50), "
        f"coal check after convergence, up to {attempts} solves per target",
    }
    return q, ok, walls, extra


def _world_class():
    world_cls = getattr(batchik, "World", None)
    if world_cls is None:
        from batchik.collision import World as world_cls  # noqa: N813
    return world_cls


def run_batchik(robot, T: np.ndarray, warm: np.ndarray, repeats: int, collision: bool, world_path: Path | None,
                srdf: Path):
    kwargs = {}
    if collision:
        kwargs = dict(self_collision=True, srdf=str(srdf), margin=0.0,
                      world=None if world_path is None else _world_class().from_json(world_path))
    batchik.solve(robot, torch.as_tensor(warm), generator=0, **kwargs)  # warm-up (and the sphere-model cache)
    Tt = torch.as_tensor(T)
    res, walls = repeat(lambda: batchik.solve(robot, Tt, generator=0, **kwargs), repeats)
    extra = {"own_timings": {k: round(float(v), 4) for k, v in (res.timings or {}).items()},
             "config": "solve(" + ", ".join(["robot", "T", "generator=0"]
                                            + [f"{k}={'World(' + world_path.name + ')' if k == 'world' and v is not None else v!r}"
                                               for k, v in kwargs.items()]) + ")"}
    cf = getattr(res, "collision_free", None)
    if cf is not None:
        extra["collision_free"] = np.asarray(cf.cpu() if isinstance(cf, torch.Tensor) else cf, dtype=bool)
    ok = res.success.cpu().numpy().astype(bool)
    return res.q.double().cpu().numpy(), ok, walls, extra


# --------------------------------------------------------------------------------------------
# judging
# --------------------------------------------------------------------------------------------
def judge(oracle, judge_ref, q: np.ndarray, T: np.ndarray, claimed: np.ndarray, extra: dict) -> dict:
    j = oracle.judge(q, T, POS_TOL, ROT_TOL)
    jc = oracle.judge(q, T, *CUROBO_TOL)
    coll = judge_ref.collides(q)
    out = {
        "success": float((j.success & ~coll).mean()),
        "failures": int((~(j.success & ~coll)).sum()),
        "pose_success": float(j.success.mean()),
        "success_curobo_tol": float((jc.success & ~coll).mean()),
        "claimed_success": float(claimed.mean()),
        "colliding_successes": int((claimed & coll).sum()),
        "colliding_answers": int(coll.sum()),
        "colliding_pose_successes": int((j.success & coll).sum()),
        "claimed_but_not_within_tol": int((claimed & ~j.success).sum()),
        "median_pos_err": float(np.median(j.pos_err)), "median_rot_err": float(np.median(j.rot_err)),
        "within_limits": float(j.within_limits.mean()),
    }
    cf = extra.pop("collision_free", None)
    if cf is not None:  # batchik's own verdict against the judge's
        out["own_free_but_judge_collides"] = int((cf & coll).sum())
        out["own_colliding_but_judge_free"] = int((~cf & ~coll).sum())
    return out


# --------------------------------------------------------------------------------------------
# output
# --------------------------------------------------------------------------------------------
HEADERS = ["scene", "solver", "targets", "success % (1e-5 m, 1e-4 rad, free)", "colliding successes",
           "colliding answers", "targets/s", "wall s", "success % (5 mm, 0.05 rad, free)"]


def table_rows(rows: list[dict]) -> list[list[str]]:
    out = []
    for r in rows:
        if "error" in r:
            out.append([r["scene"], r["solver"], f"{r['n']:,}", "error: " + r["error"][:70], "", "", "", "", ""])
            continue
        n = f"{r['n']:,}" + (f" (first of {r['B']:,})" if r["n"] != r["B"] else "")
        out.append([r["scene"], r["solver"], n, f"{100 * r['success']:.2f}", str(r["colliding_successes"]),
                    f"{r['colliding_answers']} ({100 * r['colliding_answers'] / r['n']:.1f}%)",
                    f"{r['targets_per_s']:,.0f}", f"{r['wall_s']:.2f}", f"{100 * r['success_curobo_tol']:.2f}"])
    return out


def rate_lines(scenes: dict) -> list[str]:
    lines = []
    for name, s in scenes.items():
        r = s["random_collision_rates"]
        per = ", ".join(f"{k.removeprefix('world_')} {100 * v:.1f}%" for k, v in r["per_obstacle"].items())
        lines.append(f"{name} ({s['description']}): of {r['samples']} uniform random configurations {100 * r['self']:.1f}% "
                     f"self-collide (SRDF), {100 * r['world']:.1f}% hit the world, {100 * r['any']:.1f}% collide"
                     + (f"; per obstacle: {per}" if per else "")
                     + f"; targets: {s['targets']} free of {s['drawn']} drawn")
    return lines


def render_text(env: dict, rows: list[dict], scenes: dict) -> str:
    body = table_rows(rows)
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(HEADERS)]
    fmt = "  ".join("{:<%d}" % w for w in widths)
    lines = header_lines(env) + [""] + rate_lines(scenes) + ["", fmt.format(*HEADERS), fmt.format(*("-" * w for w in widths))]
    lines += [fmt.format(*b) for b in body] + ["", CUROBO]
    return "\n".join(lines)


def render_md(env: dict, rows: list[dict], scenes: dict, cmd: list[str], notes: list[str]) -> str:
    lines = ["# Collision-free IK: batchik vs a per-target Pinocchio + coal loop", ""]
    lines += [f"- {h}" for h in header_lines(env)] + [f"- command: `{' '.join(cmd)}`", ""]
    lines += [f"- {x}" for x in rate_lines(scenes)] + [""]
    lines += ["| " + " | ".join(HEADERS) + " |", "|" + "---|" * len(HEADERS)]
    lines += ["| " + " | ".join(b) + " |" for b in table_rows(rows)]
    lines += ["", f"- {CUROBO}."] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


NOTES = [
    "Targets: float64 FK of the first N configurations of robot.sample(., generator=1234) that the judge finds "
    "collision-free (self under the SRDF, and world): every target has a collision-free answer.",
    "Judge: tests/collision_reference.py, Pinocchio + coal on the URDF's collision meshes (BVH triangle surfaces), "
    "SRDF pairs removed, every robot geometry against every obstacle, security margin 0; independent of "
    "batchik.collision. success = Oracle.judge at 1e-5 m / 1e-4 rad inside the URDF limits and no collision.",
    "colliding successes = answers the solver calls successful that the judge finds colliding (batchik_nocoll "
    "ignores collisions, so its count is what a user of plain IK gets); colliding answers = every colliding answer.",
    "pin_coll: bench_ik's Pinocchio DLS loop (pin_dls) per target, then coal's computeCollisions on the judge's "
    "model; a colliding answer is re-solved from new random starts (up to --attempts solves). Its time includes "
    "its coal checks; batchik's time includes its own coal check of every answer.",
    "wall s: the solve only (targets, warm-up and judging not timed); the fastest of --repeats / --loop-repeats "
    "runs is shown (the 2-vCPU host is shared), all in the JSON. '(first N)' in targets: the per-target loop "
    "ran on the first N targets only (--max-loop-targets).",
    "The rate of batchik without collision checking against earlier trees is measured by bench_ik / bench_tasks.",
]


# --------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=10000, help="targets per scene (default 10000)")
    ap.add_argument("--scenes", default=",".join(SCENES), help=f"comma list from {','.join(SCENES)}")
    ap.add_argument("--solvers", default=",".join(SOLVERS), help=f"comma list from {','.join(SOLVERS)}")
    ap.add_argument("--peer-only", action="store_true", help="only the Pinocchio + coal loop (= --solvers pin_coll)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    ap.add_argument("--max-loop-targets", type=int, default=1000,
                    help="run the per-target loop on the first N targets only (default 1000; 0 = all)")
    ap.add_argument("--attempts", type=int, default=10, help="pin_coll: solves per target at most (default 10)")
    ap.add_argument("--repeats", type=int, default=2, help="timed runs of batchik (fastest shown)")
    ap.add_argument("--loop-repeats", type=int, default=1, help="timed runs of the per-target loop")
    ap.add_argument("--rate-samples", type=int, default=2000, help="random configurations for the collision rates")
    ap.add_argument("--out", default=str(OUT), help="folder for bench_collision.json and .md (default benchmarks/out)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    scenes = [s for s in args.scenes.split(",") if s]
    solvers = ["pin_coll"] if args.peer_only else [s for s in args.solvers.split(",") if s]
    for bad, allowed, what in ((set(scenes) - set(SCENES), SCENES, "scenes"), (set(solvers) - set(SOLVERS), SOLVERS, "solvers")):
        if bad:
            ap.error(f"unknown {what} {sorted(bad)}; choose from {','.join(allowed)}")

    import coal

    env = environment()
    env["versions"]["coal"] = getattr(coal, "__version__", "?")
    log("\n".join(header_lines(env)))
    rows, scene_info = [], {}
    for scene in scenes:
        robot_name, world_path, world = load_scene(scene)
        srdf = srdf_path(robot_name)
        robot = batchik.load_robot(robot_name)  # float32, the default
        robot64 = batchik.load_robot(robot_name, dtype=torch.float64)
        oracle = batchik.Oracle(robot)
        ref = reference_model(robot, srdf, world)       # the judge
        peer_coll = reference_model(robot, srdf, world)  # the peer's own coal model (same construction)
        rates = collision_rates(robot, ref, args.rate_samples)
        t0 = time.perf_counter()
        q_true, T, drawn = make_targets(robot, robot64, ref, args.n)
        log(f"[{scene}] rates {rates}; {args.n} targets from {drawn} draws in {time.perf_counter() - t0:.1f} s")
        warm = robot64.fk(robot.sample(16, generator=4321).double()).numpy()
        scene_info[scene] = {"robot": robot_name, "world_file": str(world_path.relative_to(ROOT)), "world": world,
                             "srdf": str(srdf), "description": SCENES[scene][2], "random_collision_rates": rates,
                             "targets": args.n, "drawn": drawn}
        for solver in solvers:
            n = args.n
            if solver == "pin_coll" and args.max_loop_targets:
                n = min(n, args.max_loop_targets)
            row = {"scene": scene, "robot": robot_name, "solver": solver, "B": args.n, "n": n}
            log(f"[{scene}] {solver} on {n} targets ...")
            try:
                if solver == "pin_coll":
                    q, claimed, walls, extra = run_pin_coll(robot, oracle, peer_coll, T[:n], warm[:4], args.attempts,
                                                            args.loop_repeats)
                else:
                    q, claimed, walls, extra = run_batchik(robot, T[:n], warm, args.repeats, solver == "batchik",
                                                           None if is_empty(world) else world_path, srdf)
                row.update(judge(oracle, ref, q, T[:n], claimed, extra))
                wall = float(np.min(walls))
                row.update(wall_s=wall, targets_per_s=n / wall, wall_all_s=walls, extra=extra)
            except Exception as exc:  # e.g. batchik's collision API not in this tree yet: say so in the table
                row["error"] = f"{type(exc).__name__}: {exc}"
            log("   ", {k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()})
            rows.append(row)

    env["loadavg_end"] = list(os.getloadavg())
    print(render_text(env, rows, scene_info))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cmd = ["benchmarks/bench_collision.py", *argv]
    (out / "bench_collision.json").write_text(json.dumps(
        {"environment": env, "command": cmd, "args": vars(args), "tolerance": [POS_TOL, ROT_TOL],
         "curobo_tolerance": CUROBO_TOL, "curobo": CUROBO, "scenes": scene_info, "notes": NOTES, "results": rows},
        indent=2) + "\n")
    (out / "bench_collision.md").write_text(render_md(env, rows, scene_info, cmd, NOTES))
    log(f"wrote {out / 'bench_collision.json'} and {out / 'bench_collision.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
