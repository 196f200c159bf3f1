"""Benchmark: whole-body IK with collisions, Talos floating with 4 frames (both grippers, both soles),
self-collision (talos.srdf) + a floor its soles stand on (allowed) + a table in front, batchik (one
call) against a per-target Pinocchio DLS loop that re-solves colliding answers, in one run, on the same
targets, judged by one independent Pinocchio + coal model on the meshes.

Scene (world frame; the floor's top at z = 0):
  floor   box 4 x 4 x 0.1 m, top at z = 0, allowed_links = both soles (their feet stand on it)
  table   box 0.5 x 1.2 x 0.05 m centred at (0.55, 0, 0.72): in front of the robot at hand height,
          so that a hand in it or under it is a collision (the rates are printed)

Targets (``make_targets``): the legs in a stance with both soles flat, 0.3 m apart laterally, at a random
squat depth (hip pitch -a, knee 2a, ankle pitch -a, a uniform in [0.1, 0.6] rad, hip and ankle roll
+-0.12), the torso and both arms uniform in their URDF limits, the base unrotated and placed so that
both soles are at z = 0; the first N of them that the judge finds collision-free (self, floor, table);
T = float64 FK of the four frames. The floor matters: the soles touch it (allowed) and the solver must
not put a knee, a shin or a hand into it; the table: 9% of the drawn stances put an arm into it or the
floor, 23% collide with themselves (printed), and a plain IK answer to a clear target collides 24% of
the time (its legs or an arm elsewhere: --plain).

Judge (tests/collision_reference.py, independent of batchik.collision): Pinocchio's free-flyer model of
the URDF and its COLLISION GeometryModel, addAllCollisionPairs minus talos.srdf, every robot geometry
against both boxes except the soles' feet against the floor, coal's computeCollisions. A target is a
success when every frame is within 1e-5 m / 1e-4 rad (wholebody_peer.judge_tree), the joints are
inside their limits, and the judge finds no collision. "colliding claims": answers the solver calls
successful that the judge finds colliding.

Solvers:
  peer     wholebody_peer.pin_dls_tree per target (10 random starts x 500 iterations, stall 50) then
           coal's computeCollisions on its own copy of the judge's model; a colliding answer is
           re-solved from new random starts, up to --attempts solves per target
  batchik  batchik.solve(talos, T, self_collision=True, world=<floor, table>, generator=0), one call
           (float32 robot; the compiled engine: the frame task, the colliding answers again from fresh
           seeds, then the collision task stacked for the few left; coal judges every answer)
  --plain  batchik.solve(talos, T, generator=0) on the same targets: the machine's speed at the time
           (collisions not checked: its "colliding answers" are what plain IK gives)
The walls are one run each (warm: kernels compiled, sphere fits cached); targets and judging not timed.

cuRoboV2's published figure (quoted, not run: GPU, another machine, its own spheres and tolerance):
Unitree G1 collision-free IK, 527 ms per 100 targets, 98.4% success.

Run:  .venv/bin/python benchmarks/bench_wholebody_collision.py --sizes 100,1000,10000 --peer-n 100 --plain
      .venv/bin/python benchmarks/bench_wholebody_collision.py --sizes 100 --profile  # cProfile of batchik
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(ROOT))

import batchik  # noqa: E402
from bench_ik import OUT, environment, header_lines, log  # noqa: E402
from tests.collision_reference import reference_model  # noqa: E402
from wholebody_peer import judge_tree, path_joints, pin_dls_tree  # noqa: E402

POS_TOL, ROT_TOL = 1e-5, 1e-4
SOLES = ["left_sole_link", "right_sole_link"]
FLOOR = {"pose": [0.0, 0.0, -0.05, 0.0, 0.0, 0.0, 1.0], "size": [4.0, 4.0, 0.1], "allowed_links": SOLES}
TABLE = {"pose": [0.55, 0.0, 0.72, 0.0, 0.0, 0.0, 1.0], "size": [0.5, 1.2, 0.05]}
WORLD = {"boxes": [FLOOR, TABLE]}
CUROBO = ("cuRoboV2 (GPU, published, not run here: another machine, its own spheres, 5 mm / 0.05 rad): Unitree G1 "
          "collision-free IK 527 ms per 100 targets (190 targets/s), 98.4% success")


def srdf():
    return batchik.example_robot_data_dir() / "talos_data/srdf/talos.srdf"


def stance(robot, n: int, seed: int) -> np.ndarray:
    """``(n, 6 + dof)`` solver variables: base unrotated with both soles at z = 0, legs in a squat
    stance, torso and arms uniform in their limits."""
    g = np.random.default_rng([seed, 7])
    q = robot.sample(n, generator=seed).double().numpy()
    idx = {name: i for i, name in enumerate(robot.joint_names)}
    for name, i in idx.items():
        if name.startswith("leg"):
            q[:, i] = 0.0
    a = g.uniform(0.1, 0.6, n)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        q[:, idx[f"leg_{side}_2_joint"]], q[:, idx[f"leg_{side}_6_joint"]] = sign * 0.12, -sign * 0.12
        q[:, idx[f"leg_{side}_3_joint"]], q[:, idx[f"leg_{side}_4_joint"]] = -a, 2 * a
        q[:, idx[f"leg_{side}_5_joint"]] = -a
    T = robot.fk(torch.as_tensor(q)).numpy()  # (n, F, 4, 4), base at the origin
    sole_z = T[:, 2:, 2, 3].mean(1)
    x = np.zeros((n, 6 + robot.dof))
    x[:, 2] = -sole_z
    x[:, 6:] = q
    return x


def make_targets(robot, ref, n: int, seed: int = 1234):
    """``(x (n, 6 + dof), T (n, F, 4, 4), drawn, rates)``: collision-free stances and their FK."""
    keep, drawn, k = [], 0, 0
    hits = {"self": 0, "world": 0}
    while sum(len(a) for a in keep) < n:
        x = stance(robot, max(2 * n, 64), seed + k)
        drawn += len(x)
        s, w = ref.self_collides(x), ref.world_collides(x)
        hits["self"] += int(s.sum())
        hits["world"] += int(w.sum())
        keep.append(x[~(s | w)])
        k += 1
    x = np.concatenate(keep)[:n]
    T = world_fk(robot, x)
    return x, T, drawn, {key: v / drawn for key, v in hits.items()}


def world_fk(robot, x: np.ndarray) -> np.ndarray:
    """``(n, F, 4, 4)`` the frames in the world of solver variables ``x``."""
    from batchik.kinematics import frame_states

    R, p = frame_states(robot.solver_robot, torch.as_tensor(x), jacobian=False)[:2]
    T = np.zeros((len(x), R.shape[1], 4, 4))
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R.numpy(), p.numpy(), 1.0
    return T


def pin_collides(ref, model, data, gm, gd, q_pin: np.ndarray) -> np.ndarray:
    return np.array([pin.computeCollisions(model, data, gm, gd, q, True) for q in q_pin], dtype=bool)


def run_peer(ref, frames, T: np.ndarray, attempts: int):
    model = ref.model
    joints = path_joints(model, frames)
    one = pin_dls_tree(model, frames, joints, stall=50)
    data, gm = model.createData(), ref.geom_model.copy()
    gd = gm.createData()
    rng = np.random.default_rng(0)
    out = np.empty((len(T), model.nq))
    ok = np.zeros(len(T), dtype=bool)
    solves = np.zeros(len(T), dtype=int)
    t0 = time.perf_counter()
    for b in range(len(T)):
        q, good, _ = one(T[b], rng)
        k = 1
        while good and pin.computeCollisions(model, data, gm, gd, q, True):
            if k == attempts:
                good = False
                break
            q, good, _ = one(T[b], rng)
            k += 1
        out[b], ok[b], solves[b] = q, good, k
    wall = time.perf_counter() - t0
    return out, ok, wall, {"mean_solves": float(solves.mean()), "resolved": int((solves > 1).sum())}


def run_batchik(robot, T: np.ndarray, warm: np.ndarray, profile: bool = False, collisions: bool = True):
    kw = dict(self_collision=True, world=WORLD, generator=0) if collisions else dict(generator=0)
    batchik.solve(robot, torch.as_tensor(warm), **kw)  # warm-up: kernels, sphere fits, the judge's model
    Tt = torch.as_tensor(T)
    prof = cProfile.Profile() if profile else None
    t0 = time.perf_counter()
    if prof:
        prof.enable()
    res = batchik.solve(robot, Tt, **kw)
    if prof:
        prof.disable()
    wall = time.perf_counter() - t0
    from batchik.kinematics import base_coordinates

    x = torch.cat([base_coordinates(res.base_pose.double()), res.q.double()], dim=-1).numpy()
    extra = {"timings": {k: round(float(v), 3) for k, v in res.timings.items()}}
    if prof:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("cumulative").print_stats(45)
        extra["profile"] = s.getvalue()
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(25)
        extra["profile_tottime"] = s.getvalue()
    return x, res.success.numpy().astype(bool), wall, extra


def judge(ref, frames, q_pin: np.ndarray, T: np.ndarray, claimed: np.ndarray) -> dict:
    from wholebody_peer import within_limits_tree

    pe, re = judge_tree(ref.model, frames, q_pin, T)
    pose = (pe <= POS_TOL).all(1) & (re <= ROT_TOL).all(1)
    inside = within_limits_tree(ref.model, path_joints(ref.model, frames), q_pin, tol=0.0)
    coll = pin_collides(ref, ref.model, ref.data, ref.geom_model, ref.geom_data, q_pin)
    ok = pose & inside & ~coll
    return {"success": float(ok.mean()), "colliding_claims": int((claimed & coll).sum()),
            "colliding_answers": int(coll.sum()), "claimed_not_success": int((claimed & ~ok).sum())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="100,1000", help="batch sizes for batchik (comma separated)")
    ap.add_argument("--peer-n", type=int, default=50, help="targets the per-target loop solves (its rate is B-free)")
    ap.add_argument("--attempts", type=int, default=5, help="peer: solves per target while colliding")
    ap.add_argument("--profile", action="store_true", help="cProfile batchik's solve at the first size")
    ap.add_argument("--plain", action="store_true", help="also batchik without collisions at the largest size")
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    sizes = [int(s) for s in args.sizes.split(",") if s]
    env = environment()
    log("\n".join(header_lines(env)))
    robot = batchik.load_robot("talos")  # float32, the default
    robot64 = batchik.load_robot("talos", dtype=torch.float64)
    ref = reference_model(robot64, srdf(), WORLD)
    frames = list(robot.frames)
    n_max = max(sizes + [args.peer_n])
    t0 = time.perf_counter()
    x_true, T, drawn, rates = make_targets(robot64, ref, n_max)
    log(f"{n_max} targets from {drawn} stances in {time.perf_counter() - t0:.1f} s; collision rates {rates}")
    # Warm-up targets: 120 stances, some colliding (the compiled engine's size, and every pass of it)
    warm = world_fk(robot64, stance(robot64, 120, 99))
    rows = []
    if args.peer_n:
        q, ok, wall, extra = run_peer(ref, frames, T[:args.peer_n], args.attempts)
        row = {"solver": "peer (pin DLS + coal re-solve)", "n": args.peer_n, "wall_s": wall,
               "targets_per_s": args.peer_n / wall, **judge(ref, frames, q, T[:args.peer_n], ok), "extra": extra}
        log(row)
        rows.append(row)
    runs = [(n, True) for n in sizes] + [(n, False) for n in sizes[-1:] if args.plain]
    for i, (n, coll) in enumerate(runs):
        x, ok, wall, extra = run_batchik(robot, T[:n], warm, profile=args.profile and i == 0, collisions=coll)
        q_pin = np.stack([ref.to_pinocchio(xb) for xb in x])
        name = "batchik" if coll else "batchik, collisions not checked (for scale)"
        row = {"solver": name, "n": n, "wall_s": wall, "targets_per_s": n / wall,
               **judge(ref, frames, q_pin, T[:n], ok), "extra": {k: v for k, v in extra.items() if "profile" not in k}}
        log(row)
        if "profile" in extra:
            log(extra["profile"])
            log(extra["profile_tottime"])
        rows.append(row)
    lines = header_lines(env) + [
        f"load average at the end: {os.getloadavg()}", f"scene: {json.dumps(WORLD)}",
        f"targets: {n_max} collision-free stances of {drawn} drawn; rates among the drawn: {rates}", "",
        "| solver | targets | targets/s | success % | colliding claims | colliding answers | wall s |",
        "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['solver']} | {r['n']:,} | {r['targets_per_s']:,.1f} | {100 * r['success']:.1f} | "
                     f"{r['colliding_claims']} | {r['colliding_answers']} | {r['wall_s']:.2f} |")
    lines += ["", CUROBO]
    text = "\n".join(lines)
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_wholebody_collision.md").write_text(text + "\n")
    (out / "bench_wholebody_collision.json").write_text(json.dumps({"env": env, "rows": rows, "rates": rates},
                                                                    indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
