"""Motion retargeting: batchik (clips batched, frame by frame) beside mink (the per-frame differential
IK loop a user runs today, one clip at a time), same clips, same targets, same metrics.

The clips are ``--clips`` variants of the shipped ones (walk, turn, squat in turn, each turned about
the vertical by its own yaw and moved on the floor by its own offset), all retargeted by
batchik in one call; mink retargets ``--mink-clips`` of them one at a time (its cost per frame does
not depend on how many clips there are, so its frames/s from a few clips is its frames/s for all).
batchik's frames/s is given two ways: its per-frame solving loop (``timings["solve"]``: the solves,
their Pinocchio verdicts and the fallbacks, what mink's loop does) and the whole call (the targets,
the float64 metrics with coal's self-collision check: ``timings["total"]``), after a warm-up call
that loads what ``retarget`` keeps between calls of a robot (the model, its meshes, coal's managers;
that first call's time is reported apart).

batchik retargets the clips with the shipped mapping (``batchik.retargeting``); its per-frame targets
(``target_feet``, ``target_positions``) are then handed to mink unchanged: a ``FrameTask`` per foot
(position and orientation), a ``FrameTask`` without orientation per position target (the mapping's
weight as its cost), a small ``PostureTask``, joint limits; each frame runs ``--mink-iters`` QP steps
(``solve_ik`` with daqp, integrated at dt = 1/fps) from the previous frame's answer, as GMR does. Both
answers are measured by the same float64 code (``batchik.retargeting``'s metrics, on a Pinocchio model
of the URDF): frames within the mapping's tolerances, foot sliding, floor penetration, velocity-limit
violations, jitter, tracking error (each keypoint task's mean distance to its target over a clip's
frames, averaged over keypoints and clips). The robot is loaded into MuJoCo from the same URDF (a free
joint added at its root). The last row is batchik's metrics on the clips mink ran (from the same batched
call, not timed apart): a maximum over 64 clips is no measure beside one over 3, so the metrics are
compared on that row.

Run:  .venv/bin/python benchmarks/bench_retarget.py [--robot g1] [--clips 64] [--seconds 4] [--mink-clips 3]
Needs: pip install -e ".[bench]" (mink, a benchmark peer only). Results:
benchmarks/out/bench_retarget.md and .json for G1, bench_retarget_ROBOT.md and .json for another robot
(``--out`` to change the folder).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
OUT = HERE / "out"
CLIP_NAMES = ("walk", "turn", "squat")
BAR = 50
"""Issue 28's acceptance bar: batchik's frames/s over mink's."""


def _mujoco_model(robot, folder: Path):
    """The robot's URDF in MuJoCo, with a free joint at its root, every link a body."""
    import mujoco

    import batchik

    xml = robot.urdf_xml.replace("package://example-robot-data/robots/",
                                 str(Path(batchik.example_robot_data_dir())) + "/")
    i = xml.index(">", xml.index("<robot")) + 1
    xml = xml[:i] + '<mujoco><compiler discardvisual="true" fusestatic="false" strippath="false"/></mujoco>' + xml[i:]
    path = folder / f"{robot.name}.urdf"
    path.write_text(xml)
    spec = mujoco.MjSpec.from_file(str(path))
    spec.worldbody.first_body().add_freejoint()
    return spec.compile()


def run_mink(robot, out, mapping, clips: list[int], iters: int, folder: Path) -> dict:
    """mink on clips ``clips`` of batchik's result ``out`` (its targets): q, base poses and the time."""
    import mink
    import mujoco

    model = _mujoco_model(robot, folder)
    names = [model.joint(j).name for j in range(model.njnt)]
    adr = np.array([model.jnt_qposadr[names.index(n)] for n in out.joint_names])
    dt = 1.0 / out.fps
    qs, bases, wall = [], [], 0.0
    for c in clips:
        T = int(out.valid[c].sum())
        config = mink.Configuration(model)
        qpos = model.qpos0.copy()
        qpos[:3] = out.base_pose[c, 0, :3]
        x, y, z, w = out.base_pose[c, 0, 3:]
        qpos[3:7] = [w, x, y, z]  # MuJoCo's quaternion is scalar first
        qpos[adr] = out.q[c, 0]  # both start from batchik's first frame
        config.update(qpos)
        feet = [mink.FrameTask(f.frame, "body", position_cost=1.0, orientation_cost=1.0, lm_damping=1.0)
                for f in mapping.feet]
        points = [mink.FrameTask(f.frame, "body", position_cost=f.weight, orientation_cost=0.0, lm_damping=1.0)
                  for f in mapping.tasks]
        posture = mink.PostureTask(model, cost=1e-2)
        posture.set_target_from_configuration(config)
        limits = [mink.ConfigurationLimit(model)]
        q_c, b_c = np.zeros((T, len(adr))), np.zeros((T, 7))
        start = time.perf_counter()
        for t in range(T):
            for k, task in enumerate(feet):
                task.set_target(mink.SE3.from_matrix(out.target_feet[c, t, k]))
            for k, task in enumerate(points):
                M = np.eye(4)
                M[:3, 3] = out.target_positions[c, t, k]
                task.set_target(mink.SE3.from_matrix(M))
            for _ in range(iters):
                v = mink.solve_ik(config, [*feet, *points, posture], dt, solver="daqp", damping=1e-3, limits=limits)
                config.integrate_inplace(v, dt)
            q_c[t] = config.q[adr]
            w, x, y, z = config.q[3:7]
            b_c[t] = [*config.q[:3], x, y, z, w]
        wall += time.perf_counter() - start
        qs.append(q_c)
        bases.append(b_c)
    return {"q": qs, "base_pose": bases, "wall_s": wall}


def variants(n: int, seconds: float) -> list:
    """``n`` variants of the shipped clips: walk, turn, squat in turn, each turned about the vertical
    axis by its own yaw and moved on the floor by its own offset (a rigid motion of the world: the same
    motion, other targets). (Clips cut at another phase, a walk mid-stride or a squat at its bottom,
    are harder: frame 0 is searched from a standing robot; see docs/DESIGN.md.)"""
    from scipy.spatial.transform import Rotation

    import batchik
    from batchik.motion import synthetic_clip

    rng = np.random.default_rng(0)
    out = []
    for k in range(n):
        name = CLIP_NAMES[k % 3]
        clip, _ = synthetic_clip(name, seconds=seconds)
        turn = Rotation.from_euler("z", rng.uniform(-np.pi, np.pi))
        p = turn.apply(clip.positions.reshape(-1, 3)).reshape(clip.positions.shape)
        p[..., :2] += rng.uniform(-2.0, 2.0, size=2)
        o = (turn * Rotation.from_quat(clip.orientations.reshape(-1, 4))).as_quat().reshape(clip.orientations.shape)
        out.append(batchik.motion.Motion(f"{name}_{k}", p, clip.joint_names, clip.fps, o, clip.parents))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="g1")
    ap.add_argument("--clips", type=int, default=64, help="clips batchik retargets in one call (walk/turn/squat in turn)")
    ap.add_argument("--seconds", type=float, default=4.0, help="length of each clip [s] (30 fps)")
    ap.add_argument("--mink-clips", type=int, default=3, help="of those, how many mink retargets (one at a time)")
    ap.add_argument("--mink-iters", type=int, default=5, help="mink QP steps per frame")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args()
    import tempfile

    import torch

    import batchik
    from batchik.motion import synthetic_clip
    from batchik.retargeting import _POOL_MIN, _Body, _metrics, _ClipTargets, _self_collision_task, load_mapping, retarget

    torch.set_num_threads(min(2, os.cpu_count() or 1))
    clips = variants(args.clips, args.seconds)
    mapping = load_mapping(args.robot)
    cold = time.perf_counter()
    # warm-up: imports, numba, the model, and coal's pool of managers (built from _POOL_MIN frames)
    retarget(args.robot, [synthetic_clip("squat", seconds=(_POOL_MIN + 2) / 30)[0]])
    cold = time.perf_counter() - cold
    out = retarget(args.robot, clips)
    robot = batchik.load_robot(args.robot, [f.frame for f in mapping.feet] + [f.frame for f in mapping.tasks],
                               floating_base=True, dtype=torch.float64)
    body = _Body(robot)
    collide = _self_collision_task(robot, int(out.valid.sum(1).max()))
    frames = int(out.valid.sum())
    picked = list(range(min(args.mink_clips, len(clips))))
    with tempfile.TemporaryDirectory() as tmp:
        mk = run_mink(robot, out, mapping, picked, args.mink_iters, Path(tmp))
    tols = np.array([mapping.foot_pos_tol] * len(mapping.feet) + [f.pos_tol for f in mapping.tasks])

    def summary(label, qs, bases, wall, nframes, clip_ids):
        rows = []
        within = 0
        for c, q, b in zip(clip_ids, qs, bases):
            T = len(q)
            tg = _ClipTargets(out.target_feet[c, :T], out.target_positions[c, :T], out.contact[c, :T], None, None)
            m = _metrics(body, robot, mapping, clips[c], tg, q, b, np.ones(T, dtype=bool), collide)
            ids = [body.frame_id(f) for f in out.frames]
            K = len(mapping.feet)
            for t in range(T):
                M = body.placements(body.configuration(q[t], b[t]), ids)
                err = np.concatenate([np.linalg.norm(M[:K, :3, 3] - out.target_feet[c, t, :, :3, 3], axis=-1),
                                      np.linalg.norm(M[K:, :3, 3] - out.target_positions[c, t], axis=-1)])
                rot = [np.linalg.norm(body.pin.log3(out.target_feet[c, t, k, :3, :3].T @ M[k, :3, :3])) for k in range(K)]
                within += bool(np.all(err <= tols) and np.all(np.array(rot) <= mapping.foot_rot_tol))
            rows.append(m)
        agg = lambda k, f=max: f(r[k] for r in rows)  # noqa: E731
        return {"solver": label, "clips": len(clip_ids), "frames": nframes, "wall_s": wall,
                "frames_per_s": None if wall is None else nframes / wall, "within_tolerances": within / nframes,
                "foot_sliding_max_mm": 1000 * agg("foot_sliding_max"),
                "floor_penetration_max_mm": 1000 * agg("floor_penetration_max"),
                "velocity_violations": sum(r["velocity_violations"] for r in rows),
                "self_collisions": sum(r["self_collisions"] for r in rows),
                "jitter": float(np.mean([r["jitter"] for r in rows])),
                # (each clip's mean error over its frames, per keypoint task: the mean over keypoints and clips)
                "tracking_mean_mm": 1000 * float(np.mean([np.mean(list(r["tracking_error"].values())) for r in rows]))}

    bq = [out.q[c, : int(out.valid[c].sum())] for c in range(len(clips))]
    bb = [out.base_pose[c, : int(out.valid[c].sum())] for c in range(len(clips))]
    every = list(range(len(clips)))
    table = [summary("batchik (whole call)", bq, bb, out.timings["total"], frames, every),
             summary("batchik (solving loop)", bq, bb, out.timings["solve"], frames, every),
             summary(f"mink ({args.mink_iters} QP steps/frame)", mk["q"], mk["base_pose"], mk["wall_s"],
                     sum(len(q) for q in mk["q"]), picked),
             # (the metrics of the clips mink ran, from the same batched call: maxima and means over the same
             # clips; over every clip the maxima can only be larger)
             summary("batchik, mink's clips (same call)", [bq[c] for c in picked], [bb[c] for c in picked], None,
                     sum(len(bq[c]) for c in picked), picked)]
    ratio = table[1]["frames_per_s"] / table[2]["frames_per_s"]
    ratio_call = table[0]["frames_per_s"] / table[2]["frames_per_s"]
    env = {"date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), "cpus": os.cpu_count(),
           "robot": args.robot, "clip_seconds": args.seconds, "fps": out.fps, "torch_threads": torch.get_num_threads()}
    lines = [f"# Retargeting {args.robot}: batchik beside mink, same targets, same float64 metrics", "",
             f"- {env['date']}; {env['cpus']} CPUs; clips of {args.seconds:g} s at {out.fps:g} fps (walk, turn, "
             f"squat in turn, variants); batchik: {args.clips} clips in one call; mink: {len(picked)} of them, one at a "
             "time (its cost per frame does not depend on the number of clips)", "",
             "| solver | clips | frames | wall s | frames/s | within tolerances | foot sliding max mm | "
             "floor penetration max mm | velocity violations | self-collision frames | jitter rad/s^2 | "
             "tracking mean mm |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in table:
        wall, rate = ("-", "-") if r["wall_s"] is None else (f"{r['wall_s']:.1f}", f"{r['frames_per_s']:,.1f}")
        lines.append(f"| {r['solver']} | {r['clips']} | {r['frames']:,} | {wall} | {rate} | "
                     f"{100 * r['within_tolerances']:.1f}% | {r['foot_sliding_max_mm']:.2f} | "
                     f"{r['floor_penetration_max_mm']:.2f} | {r['velocity_violations']} | {r['self_collisions']} | "
                     f"{r['jitter']:.1f} | {r['tracking_mean_mm']:.1f} |")
    fallback = sum(m["fallback_frames"] for m in out.metrics)
    retries = sum(m.get("collision_retries", 0) for m in out.metrics)
    unsolved = int((out.valid & ~out.success).sum())
    bar = "met" if ratio_call >= BAR else f"not met: {BAR / max(ratio_call, 1e-9):,.0f}x short (whole call), " \
        f"{BAR / max(ratio, 1e-9):,.0f}x short (solving loop)"
    ours, theirs = table[3], table[2]
    compared = []
    for key, label, higher_better in (("within_tolerances", "within tolerances", True),
                                      ("foot_sliding_max_mm", "foot sliding", False),
                                      ("floor_penetration_max_mm", "penetration", False),
                                      ("velocity_violations", "velocity violations", False),
                                      ("self_collisions", "self-collisions", False), ("jitter", "jitter", False),
                                      ("tracking_mean_mm", "tracking", False)):
        a, b = (ours[key], theirs[key]) if not higher_better else (theirs[key], ours[key])
        word = "equal" if a == b else "better" if a < b else "worse"
        compared.append(f"{label} {word} ({ours[key]:.3g} vs {theirs[key]:.3g})")
    lines += ["", f"batchik / mink frames/s: {ratio:.1f}x (solving loop), {ratio_call:.1f}x (whole call); "
              f"the bar, batchik >= {BAR}x mink's frames/s at equal or better metrics: {bar}",
              "batchik's metrics on mink's clips against mink's: " + ", ".join(compared),
              "batchik's call: " + ", ".join(f"{k} {v:.2f} s" for k, v in out.timings.items())
              + f"; {fallback} frames solved again by velocity-capped differential IK, {retries} with the "
              f"self-collision task (their answers touching themselves), {unsolved} left unsolved",
              f"the warm-up call ({_POOL_MIN + 2} frames; loads the model, meshes, collision model and its pool of "
              f"managers, compiles): {cold:.1f} s"]
    text = "\n".join(lines) + "\n"
    print(text)
    folder = Path(args.out)
    folder.mkdir(parents=True, exist_ok=True)
    stem = "bench_retarget" if args.robot == "g1" else f"bench_retarget_{Path(args.robot).stem}"
    (folder / f"{stem}.md").write_text(text)
    (folder / f"{stem}.json").write_text(json.dumps({"environment": env, "rows": table, "ratio": ratio,
                                                            "metrics_on_minks_clips": compared,
                                                            "ratio_whole_call": ratio_call, "timings": out.timings,
                                                            "warm_up_s": cold},
                                                           indent=1))


if __name__ == "__main__":
    sys.exit(main())
