"""The ``batchik`` command line: argument parsing and printing only; the library does the work.

    batchik robots
    batchik solve --robot panda --targets T.npy --out S.npz [--ee FRAME] [--seeds 8] [--lock NAME=VALUE] ...
                  [--self-collision] [--world W.json] [--srdf S.srdf] [--margin M] [--min-distance]
    batchik solve --robot talos --problem P.json --out S.npz   (tasks and settings in a file: batchik.problem)
    batchik demo --robot panda --n 10000 [--threads N]
    batchik targets --robot panda --n 1000 --out T.npy [--q-out Q.npy] [--world W.json] [--seed S]
    batchik dataset --robot panda --n 1000000 --out DIR [--shard-size 100000] [--solutions all|best] ...
    batchik reach --robot panda --resolution 0.05 --orientations 50 --out DIR [--workers N] ...
    batchik verify DIR
    batchik report --robot panda ur5 [--out DIR] [--n 1000] [--format html|md]
    batchik inspect --robot panda --q 0 -0.8 0 -2.4 0 1.6 0.8 | --q-file Q.npy
    batchik inspect --robot panda --self-collision [--world W.json] [--q ...]   (the collision model)
    batchik precompile [--jobs N]   (numba's kernels compiled into its cache ahead of the first solve)

Errors in the input are printed as one line (``batchik: error: ...``, naming the flag at fault)
with exit status 2; a failure of the run itself (a missing optional package, a torch or CUDA
error, a worker process that died, a file that cannot be written: a full disk) as one line with
exit status 1; Ctrl-C as one line (``batchik: interrupted``) with exit status 130, and SIGTERM the
same way (``batchik: terminated``) with exit status 143.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
from pathlib import Path

import numpy as np

__all__ = ["main"]


class _CliError(Exception):
    pass


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread where Ctrl-C raises KeyboardInterrupt: the same clean stop."""


def _on_sigterm(signum, frame):
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second SIGTERM ends the process at once
    raise _Terminated


def _interrupt_behind(exc: BaseException) -> KeyboardInterrupt | None:
    """The Ctrl-C or SIGTERM that ``exc`` stands for, or None: ``exc`` itself, or the one at the root of
    a ``SystemError`` from a numba kernel (a signal that lands while compiled code calls back into
    Python, numba's ``_numba_unpickle``, comes out of the kernel as ``SystemError: ... returned a result
    with an exception set``, the ``KeyboardInterrupt`` its cause)."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def _stopped(interrupt: KeyboardInterrupt, args) -> int:
    """The one line and the exit status of a run stopped by Ctrl-C (130) or SIGTERM (143)."""
    resume = ("; run the same command again to resume"
              if args is not None and args.command in ("dataset", "reach", "retarget") else "")
    what, status = ("terminated", 143) if isinstance(interrupt, _Terminated) else ("interrupted", 130)
    print(f"batchik: {what}{resume}", file=sys.stderr)
    return status


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("batchik")
    except PackageNotFoundError:  # run from a source tree that is not installed
        from . import __version__

        return __version__


class _Parser(argparse.ArgumentParser):
    """argparse with its usage errors raised (printed by ``main`` as one line, exit status 2)."""

    def error(self, message: str):
        raise _CliError(f"{message} (see {self.prog} --help)")


# Defaults shown in the --seeds help (tests check them against SolveConfig and DEFAULT_SEEDS_ALL).
_SEEDS_DEFAULT = 6
_SEEDS_DEFAULT_ALL = 32


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="batchik", description="Batched, verified inverse kinematics.")
    p.add_argument("--version", action="version", version=f"batchik {_version()}")
    sub = p.add_subparsers(dest="command", required=True)

    sub.add_parser("robots", help="list the bundled robots: name, dof, base and default end frame, "
                   "locked (zero-range) and mimic joints")

    def robot_args(sp, package_dirs=True, dtype_help="solver dtype"):
        sp.add_argument("--robot", required=True, help="bundled robot name, URDF, xacro or MJCF path")
        sp.add_argument("--ee", default=None, nargs="+", metavar="FRAME",
                        help="end frame (link name), or several: a whole-body robot whose targets are (B, F, 4, 4) "
                        "or (B, F, 7) in this order; default: the robot's")
        sp.add_argument("--base", default=None, help="root link of the chain; default: the robot's")
        sp.add_argument("--floating-base", action=argparse.BooleanOptionalAction, default=None,
                        help="the root link floats in the world (its pose is solved too; targets in the world "
                        "frame); default: the robot's (talos and g1 float)")
        sp.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1 ...")
        sp.add_argument("--dtype", default="float32", choices=["float32", "float64"], help=dtype_help)
        sp.add_argument("--lock", action="append", default=None, metavar="NAME=VALUE",
                        help="hold a joint fixed at VALUE [rad or m] (repeatable): e.g. --lock torso_lift_joint=0.15")
        if package_dirs:
            sp.add_argument("--package-dir", action="append", default=None, metavar="DIR",
                            help="folder holding the packages a xacro file names ($(find PKG), package://PKG); "
                            "repeatable")

    def solve_args(sp, seeds_default=f"default {_SEEDS_DEFAULT}", threads=True):
        sp.add_argument("--seeds", type=int, default=None, help=f"seeds per target ({seeds_default})")
        sp.add_argument("--pos-tol", type=float, default=None, help="position tolerance [m] (default 1e-5)")
        sp.add_argument("--rot-tol", type=float, default=None, help="rotation tolerance [rad] (default 1e-4)")
        sp.add_argument("--max-iters", type=int, default=None, help="LM iteration budget (default 150)")
        sp.add_argument("--rot-weight", type=float, default=None, help="0 solves for position only")
        sp.add_argument("--no-refine", action="store_true", help="skip the Pinocchio float64 polish")
        sp.add_argument("--seed", type=int, default=0, help="random seed (reproducible results)")
        sp.add_argument("--lm-engine", choices=["auto", "batched", "pinocchio", "compiled"], default=None,
                        help="where the LM iterates (SolveConfig.engine): the batched torch LM, the per-target "
                             "Pinocchio LM, the compiled per-target LM (CPU; one frame, pose or position), or auto "
                             "(default: per-target for few targets and closed-form arms, compiled for the rest)")
        if threads:
            sp.add_argument("--threads", type=int, default=None,
                            help="torch threads of the solve (default: 1 for small batches, else the free cores)")

    def task_args(sp):
        sp.add_argument("--free-axis", choices=["x", "y", "z"], default=None,
                        help="rotation about this axis of the target frame is free (success: position and "
                             "the angle between the axes)")
        sp.add_argument("--pos-bounds", type=float, nargs=6, default=None, metavar=("XLO", "XHI", "YLO", "YHI", "ZLO", "ZHI"),
                        help="the position in the target frame may lie anywhere in this box [m]")
        sp.add_argument("--rot-bounds", type=float, nargs=6, default=None, metavar=("XLO", "XHI", "YLO", "YHI", "ZLO", "ZHI"),
                        help="log3(R_target^T R) may lie anywhere in this box [rad]")

    def collision_args(sp, distances=True):
        sp.add_argument("--self-collision", action="store_true",
                        help="answers must keep the robot clear of itself (the SRDF's pairs, adjacent links excluded)")
        sp.add_argument("--world", default=None, metavar="W.json",
                        help='obstacles in the base frame: {"spheres": [...], "boxes": [...], "capsules": [...]}')
        sp.add_argument("--srdf", default=None, help="SRDF of the self-collision pairs to skip (default: the one "
                        "example-robot-data ships for a bundled robot, else chosen automatically); needs --self-collision")
        sp.add_argument("--margin", type=float, default=None,
                        help="clearance required from the world's obstacles [m] (default 0; needs --world)")
        if distances:
            sp.add_argument("--min-distance", action="store_true",
                            help="also report the smallest distance over the checked pairs [m] (coal; slower)")

    s = sub.add_parser("solve", help="solve IK for the poses in a .npy file and write a .npz")
    robot_args(s)
    what = s.add_mutually_exclusive_group(required=True)
    what.add_argument("--targets", help=".npy of (B, 4, 4) poses or (B, 7) [x y z qx qy qz qw]")
    what.add_argument("--problem", metavar="P.json", help="a problem file: {\"tasks\": [{\"kind\": \"pose\", \"frame\": "
                      "NAME, \"targets\": \"T.npy\"}, ...], \"settings\": {...}} (see batchik.problem.load_problem)")
    s.add_argument("--out", required=True, help="output .npz: q, success, pos_err, rot_err, joint_names ... "
                   "(collision_free with collision checking)")
    solve_args(s)
    task_args(s)
    collision_args(s)

    sampled_problem = ("a problem file whose frame tasks carry no \"targets\" (they are drawn): {\"tasks\": "
                       "[{\"kind\": \"pose\", \"frame\": NAME}, ...], \"settings\": {...}}")
    d = sub.add_parser("demo", help="solve n reachable random targets (FK of random q) and print a summary")
    robot_args(d)
    d.add_argument("--problem", metavar="P.json", default=None, help=sampled_problem)
    d.add_argument("--n", type=int, default=10000, help="number of targets (with collision checking: FK of "
                   "collision-free random q)")
    solve_args(d)
    task_args(d)
    collision_args(d)

    t = sub.add_parser("targets", help="write n reachable targets: the float64 FK of random configurations in "
                       "the limits, as a .npy that solve --targets reads")
    robot_args(t, dtype_help="dtype the configurations are drawn in (their FK is float64)")
    t.add_argument("--n", type=int, required=True, help="number of targets")
    t.add_argument("--out", required=True, metavar="T.npy", help="output .npy: (n, 7) [x y z qx qy qz qw] in the base frame, "
                   "(n, F, 7) for several end frames (a floating base at the identity: the world frame)")
    t.add_argument("--q-out", default=None, metavar="Q.npy", help="also write the configurations, (n, dof) float64")
    t.add_argument("--seed", type=int, default=0, help="random seed (the targets demo --seed solves)")
    t.add_argument("--self-collision", action="store_true",
                   help="only configurations clear of the robot itself (the SRDF's pairs, adjacent links excluded)")
    t.add_argument("--world", default=None, metavar="W.json",
                   help="only configurations clear of these obstacles and of the robot itself (Pinocchio + coal "
                        'on the meshes): {"spheres": [...], "boxes": [...], "capsules": [...]} in the base frame')
    t.add_argument("--srdf", default=None, help="SRDF of the self-collision pairs to skip (default: the one "
                   "example-robot-data ships for a bundled robot, else chosen automatically)")
    t.add_argument("--margin", type=float, default=None,
                   help="clearance required from the world's obstacles [m] (default 0; needs --world)")

    ds = sub.add_parser("dataset", help="solve n targets into a sharded Parquet dataset (resumable)")
    robot_args(ds, package_dirs=False)  # workers reload the robot by its path alone
    ds.add_argument("--n", type=int, default=None, help="number of targets (default: all of --targets)")
    ds.add_argument("--out", required=True, help="dataset directory; run the same command again to resume")
    ds_what = ds.add_mutually_exclusive_group()
    ds_what.add_argument("--targets", default=None, help=".npy of (N, 4, 4) or (N, 7) poses; default: FK of random q")
    ds_what.add_argument("--problem", metavar="P.json", default=None, help=sampled_problem)
    ds.add_argument("--shard-size", type=int, default=100_000, help="targets per Parquet shard (default 100000)")
    ds.add_argument("--batch-size", type=int, default=5_000, help="targets per task (default 5000)")
    ds.add_argument("--solutions", choices=["best", "all"], default="best",
                    help="best: one row per target; all: every distinct solution found")
    ds.add_argument("--distinct-tol", type=float, default=1e-3,
                    help="with --solutions all, solutions closer than this are one [rad or m] (default 1e-3)")
    ds.add_argument("--engine", choices=["local", "ray"], default="local", help="local process pool or Ray")
    ds.add_argument("--workers", type=int, default=None, help="local processes (1: in this process) or local Ray CPUs")
    ds.add_argument("--address", default=None, help="with --engine ray: address of an existing Ray cluster")
    ds.add_argument("--progress", choices=["auto", "bar", "log", "none"], default="auto",
                    help="a bar on a terminal, log lines otherwise (auto)")
    ds.add_argument("--base-box", type=float, nargs=6, default=None, metavar=("XLO", "XHI", "YLO", "YHI", "ZLO", "ZHI"),
                    help="a floating base's drawn position is uniform in this box of the world [m] (default +-0.5)")
    ds.add_argument("--base-rotation", choices=["uniform", "yaw", "identity"], default=None,
                    help="a floating base's drawn orientation: uniform on SO(3) (default), a yaw about the world's "
                         "z axis, or the identity")
    ds.add_argument("--worlds", default=None, metavar="W",
                    help="per-row worlds, each target its own obstacles (beside --world's): a JSON file of a list of "
                         "world dicts, a directory of world JSON files, or a sampler spec (a JSON file or inline: "
                         '\'{"sampler": "spheres", "count": [1, 3], "radius": [0.05, 0.1], "box": [[lo], [hi]]}\')')
    solve_args(ds, f"default {_SEEDS_DEFAULT} with --solutions best, {_SEEDS_DEFAULT_ALL} with --solutions all",
               threads=False)  # each task runs on one torch thread; --workers sets the parallelism
    task_args(ds)
    collision_args(ds, distances=False)

    rt = sub.add_parser("retarget", help="retarget human motion clips to a humanoid (floating base): resumable "
                                         "Parquet shards of a row per frame and per-clip metrics, with a manifest")
    rt.add_argument("--robot", required=True, help="a robot with a shipped mapping (g1, talos) or any with --mapping")
    rt.add_argument("--motion", required=True, nargs="+",
                    help="clips: shipped names (walk, turn, squat), .bvh or .npz keypoint files, folders of them, "
                         "or the generated library library:N, library:NxT or library:NxT:SEED (N clips of T frames)")
    rt.add_argument("--mapping", default=None, help="a mapping YAML (default: the robot's shipped one)")
    rt.add_argument("--out", required=True, help="dataset directory; run the same command again to resume")
    rt.add_argument("--clips-per-shard", type=int, default=10, help="clips per Parquet shard and per task (default 10)")
    rt.add_argument("--seed", type=int, default=0, help="random seed of the solves (reproducible shards)")
    rt.add_argument("--engine", choices=["local", "ray"], default="local", help="local process pool or Ray")
    rt.add_argument("--workers", type=int, default=None, help="local processes (1: in this process) or local Ray CPUs")
    rt.add_argument("--address", default=None, help="with --engine ray: address of an existing Ray cluster")
    rt.add_argument("--progress", choices=["auto", "bar", "log", "none"], default="auto",
                    help="a bar on a terminal, log lines otherwise (auto); counts clips")
    rt.add_argument("--com", nargs="?", const=True, default=None, type=_margin, metavar="MARGIN",
                    help="where both feet stand, the centre of mass over their soles' support polygon, MARGIN [m] "
                         "inside it (default 0.02; batchik.retarget's com)")
    rm = sub.add_parser("reach", help="a reachability map: every (voxel, orientation) of a grid over the arm's reach "
                        "solved and judged, written as resumable Parquet shards (batchik.reachability)")
    rm.add_argument("--robot", required=True, help="bundled robot name or URDF path (one end frame, a fixed base)")
    rm.add_argument("--ee", default=None, help="end frame (link name); default: the robot's")
    rm.add_argument("--base", default=None, help="root link of the chain; default: the robot's")
    rm.add_argument("--lock", action="append", default=None, metavar="NAME=VALUE",
                    help="hold a joint fixed at VALUE [rad or m] (repeatable)")
    rm.add_argument("--resolution", type=float, default=0.05, help="voxel edge [m] (default 0.05)")
    rm.add_argument("--orientations", type=int, default=50, help="orientations per voxel (default 50)")
    rm.add_argument("--out", required=True, help="map directory; run the same command again to resume")
    rm.add_argument("--seed", type=int, default=0, help="random seed of the solves (reproducible maps)")
    rm.add_argument("--seeds", type=int, default=None, help="seeds per cell (default 2)")
    rm.add_argument("--max-iters", type=int, default=None, help="LM iteration budget per cell (default 20)")
    rm.add_argument("--pos-tol", type=float, default=None, help="position tolerance [m] (default 1e-5)")
    rm.add_argument("--rot-tol", type=float, default=None, help="rotation tolerance [rad] (default 1e-4)")
    rm.add_argument("--shard-size", type=int, default=2000, help="voxels per Parquet shard (default 2000)")
    rm.add_argument("--batch-size", type=int, default=200, help="voxels per task (default 200)")
    rm.add_argument("--engine", choices=["local", "ray"], default="local", help="local process pool or Ray")
    rm.add_argument("--workers", type=int, default=None, help="local processes (1: in this process) or local Ray CPUs")
    rm.add_argument("--address", default=None, help="with --engine ray: address of an existing Ray cluster")
    rm.add_argument("--progress", choices=["auto", "bar", "log", "none"], default="auto",
                    help="a bar on a terminal, log lines otherwise (auto)")

    v = sub.add_parser("verify", help="re-check every row of a dataset with Pinocchio in float64 (a reachability "
                       "map: its rows, and a sample of cells re-solved)")
    v.add_argument("dir", help="dataset or reachability map directory")
    r = sub.add_parser("report", help="evaluate robots on random reachable targets; write an HTML/Markdown report "
                       "with plots (needs batchik[plots])")
    r.add_argument("--robot", required=True, nargs="+", help="bundled robot names or URDF paths")
    r.add_argument("--out", default="batchik-report", help="output folder (default batchik-report)")
    r.add_argument("--n", type=int, default=1000, help="targets per robot (default 1000)")
    r.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 4, 8], help="seeds-per-target sweep (default 1 2 4 8)")
    r.add_argument("--format", default="html", choices=["html", "md"], help="html (index.html) or md (report.md)")
    r.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1 ...")
    r.add_argument("--dtype", default="float32", choices=["float32", "float64"], help="solver dtype")
    r.add_argument("--seed", type=int, default=0, help="random seed (reproducible results)")
    i = sub.add_parser("inspect", help="singular values, manipulability, condition number and limit distances at q; "
                       "with --self-collision / --world the collision model (and collisions at q)")
    robot_args(i)
    collision_args(i, distances=False)
    group = i.add_mutually_exclusive_group()
    group.add_argument("--q", type=float, nargs="+", help="one configuration: dof joint values [rad or m]")
    group.add_argument("--q-file", default=None, help=".npy of (N, dof) configurations")
    i.add_argument("--threshold", type=float, default=None, help="near-singular threshold on sigma_min (default 1e-2)")
    pc = sub.add_parser("precompile", help="compile batchik's numba kernels into numba's on-disk cache now (1-2 min), "
                        "so that no later solve waits for the compiler (make install runs it)")
    pc.add_argument("--jobs", type=int, default=None,
                    help="processes side by side (default: one per group of kernels, at most the usable cores)")
    return p


def _settings(args) -> dict:
    out = {}
    for arg, name in [
        ("seeds", "seeds_per_target"),
        ("pos_tol", "pos_tol"),
        ("rot_tol", "rot_tol"),
        ("max_iters", "max_iters"),
        ("rot_weight", "rot_weight"),
        ("threads", "threads"),
        ("lm_engine", "engine"),
    ]:
        v = getattr(args, arg, None)
        if v is not None:
            out[name] = v
    if args.no_refine:
        out["refine"] = False
    return out


def _locked(args) -> dict[str, float] | None:
    """``--lock NAME=VALUE`` (repeated) as ``{name: value}``, or None when not given."""
    if not args.lock:
        return None
    out: dict[str, float] = {}
    for text in args.lock:
        name, sep, value = text.partition("=")
        name, value = name.strip(), value.strip()
        try:
            v = float(value)
        except ValueError:
            v = None
        if not sep or not name or v is None:
            raise _CliError(f"--lock: expected NAME=VALUE (a joint name and a number, e.g. "
                            f"torso_lift_joint=0.15), got {text!r}")
        if name in out and out[name] != v:
            raise _CliError(f"--lock: {name!r} given twice ({out[name]!r} and {v!r})")
        out[name] = v
    return out


def _task(args) -> dict:
    """The target kind asked for: ``free_axis``, ``pos_bounds``, ``rot_bounds`` keyword arguments."""
    out = {}
    if args.free_axis is not None:
        out["free_axis"] = args.free_axis
    for flag in ("pos_bounds", "rot_bounds"):
        v = getattr(args, flag)
        if v is not None:  # XLO XHI YLO YHI ZLO ZHI -> (lo, hi)
            out[flag] = (v[0::2], v[1::2])
    return out


def _collision(args) -> dict:
    """The collision checks asked for: ``self_collision``, ``world`` (a :class:`batchik.World`,
    read and checked here, before the robot loads), ``margin``, ``srdf`` keyword arguments
    (``{}`` when none), and ``min_distance`` where the command has the flag."""
    from .tasks.collision import check_collision_arguments

    checked = check_collision_arguments(
        args.self_collision, args.world, 0.0 if args.margin is None else args.margin, args.srdf,
        getattr(args, "min_distance", False),
    )
    if checked is None:
        return {}
    out = checked.solve_kwargs()
    if getattr(args, "min_distance", False):
        out["min_distance"] = True
    return out


def _load(args):
    import torch

    import batchik

    return batchik.load_robot(
        args.robot, ee=_ee(args.ee), base=args.base, floating_base=getattr(args, "floating_base", None),
        dtype=getattr(torch, args.dtype), device=_device(args.device), locked=_locked(args),
        package_dirs=getattr(args, "package_dir", None),
    )


def _ee(ee):
    """``--ee``: None, one frame (a string: shapes as for one end frame) or a list of them."""
    if ee is None:
        return None
    return ee[0] if len(ee) == 1 else list(ee)


def _frames_text(robot) -> str:
    """``base -> ee`` or ``base -> [f1, f2, ...]`` (and ``floating``)."""
    ends = robot.ee if not (robot.frame_dim or robot.n_frames > 1) else "[" + ", ".join(robot.frames) + "]"
    return f"{robot.base}{' (floating)' if robot.floating else ''} -> {ends}"


def _joints_note(robot, locked: bool = True) -> str:
    """``locked: a=0.15; mimic: b, c follow d`` (empty when nothing is locked or mimicked; the
    mimic part only without ``locked``)."""
    parts = []
    if locked and robot.locked:
        parts.append("locked: " + ", ".join(f"{n}={v:g}" for n, v in robot.locked.items()))
    if robot.mimic:
        leaders: dict[str, list[str]] = {}
        for follower, (leader, _, _) in robot.mimic.items():
            leaders.setdefault(leader, []).append(follower)
        parts.append("mimic: " + "; ".join(f"{', '.join(f)} follow {ld}" for ld, f in leaders.items()))
    return "; ".join(parts)


def _device(name: str):
    from .checks import check_device

    return check_device("device", name)


def _print_summary(robot, res, solved_on: str | None = None) -> None:
    """``solved_on``: the dof and frames of the robot solved on, where they are not ``robot``'s."""
    print(f"robot {robot.name} ({solved_on or f'{robot.dof} dof, {_frames_text(robot)}'}), {len(res.q)} targets, "
          f"{res.all_q.shape[1]} seeds each, {robot.dtype}, {robot.device}")
    if robot.mimic:  # the locked joints are in the summary
        print(f"  joints     {_joints_note(robot, locked=False)}")
    print(res.summary(header=False))


def _bundled_row(spec) -> tuple[str, str, str, str, str]:
    """``(name, dof, base, ends, description)`` of a bundled robot for ``batchik robots``, read from
    its URDF with the standard library: loading every robot (torch, pytorch-kinematics, Pinocchio)
    took seconds for a table. The variables are counted as ``load_robot`` makes them (movable
    joints on the base-to-frame paths, a mimic follower driven by its root leader, a variable of
    zero range locked); tests/test_field_cli.py holds every row equal to the loaded robot's."""
    import math
    import xml.etree.ElementTree as ET

    from .registry import example_robot_data_dir

    urdf = ET.parse(example_robot_data_dir() / spec.urdf).getroot()
    joints = {j.get("name"): j for j in urdf.findall("joint")}
    parent_joint = {j.find("child").get("link"): j for j in joints.values()}
    root = next(link.get("name") for link in urdf.findall("link") if link.get("name") not in parent_joint)
    base = spec.base or root
    frames = spec.ee if isinstance(spec.ee, tuple) else (spec.ee,)

    def limits(j) -> list[float]:
        if j.get("type") == "continuous":
            return [-math.inf, math.inf]
        lim = j.find("limit")
        return [float(lim.get("lower", 0)), float(lim.get("upper", 0))]

    movable: dict[str, object] = {}  # the chain's movable joints, each once, in path order
    for frame in frames:
        path, link = [], frame
        while link != base:
            path.append(parent_joint[link])
            link = path[-1].find("parent").get("link")
        movable.update((j.get("name"), j) for j in reversed(path) if j.get("type") != "fixed")
    variables: dict[str, list[float]] = {}
    mimic: dict[str, str] = {}  # follower -> root leader
    for name, j in movable.items():
        leader, mult, off = j, 1.0, 0.0
        while leader.find("mimic") is not None:
            m = leader.find("mimic")
            k, o = float(m.get("multiplier", 1)), float(m.get("offset", 0))
            mult, off = mult * k, mult * o + off
            leader = joints[m.get("joint")]
        var = variables.setdefault(leader.get("name"), limits(leader))
        if leader is not j:
            mimic[name] = leader.get("name")
            a, b = ((v - off) / mult for v in limits(j))  # the follower's limits on the leader
            var[0], var[1] = max(var[0], min(a, b)), min(var[1], max(a, b))
    locked = {n: lo for n, (lo, hi) in variables.items() if lo == hi}
    parts = []
    if locked:
        parts.append("locked: " + ", ".join(f"{n}={v:g}" for n, v in locked.items()))
    if mimic:
        leaders: dict[str, list[str]] = {}
        for follower, leader in mimic.items():
            leaders.setdefault(leader, []).append(follower)
        parts.append("mimic: " + "; ".join(f"{', '.join(f)} follow {ld}" for ld, f in leaders.items()))
    note = "; ".join(parts)
    return (spec.name, str(len(variables) - len(locked)), base + (" (floating)" if spec.floating else ""),
            ", ".join(frames), spec.description + (f" [{note}]" if note else ""))


def _cmd_robots(args) -> None:
    from .registry import BUNDLED_ROBOTS

    rows = [_bundled_row(spec) for spec in BUNDLED_ROBOTS.values()]
    widths = [max(len(row[i]) for row in rows + [("name", "dof", "base", "ee", "")]) for i in range(4)]
    print(f"{'name':{widths[0]}}  {'dof':>{widths[1]}}  {'base':{widths[2]}}  {'ee':{widths[3]}}  description")
    for row in rows:
        print(f"{row[0]:{widths[0]}}  {row[1]:>{widths[1]}}  {row[2]:{widths[2]}}  {row[3]:{widths[3]}}  {row[4]}")


def _out_file(flag: str, path: str, suffix: str) -> Path:
    """The file an output flag names, with ``suffix`` added as numpy adds it, checked before any
    work: not a folder, in a folder that exists (a mistyped parent is not created) and that can be
    written (:class:`StorageError` otherwise: the run's failure, not its input). An existing file
    is replaced, as ``np.save`` does."""
    from .errors import StorageError

    out = Path(path)
    if out.suffix != suffix:
        out = out.with_name(out.name + suffix)
    for p in dict.fromkeys((Path(path), out)):
        if p.is_dir():
            raise _CliError(f"{flag}: {str(p)!r} is a directory; give the path of the {suffix} file to write")
    folder = out.parent
    if not folder.is_dir():
        what = "is a file" if folder.exists() else "does not exist; create it first"
        raise _CliError(f"{flag}: the folder {str(folder)!r} of {str(out)!r} {what}")
    if not os.access(folder, os.W_OK):
        raise StorageError(f"cannot write {str(out)!r}: the folder {str(folder)!r} is not writable", path=out)
    return out


def _write_atomic(out: Path, write) -> None:
    """``write(tmp)`` into a temporary file beside ``out``, then renamed to ``out``: a complete file
    or none. A failure raises :class:`StorageError` naming ``out`` (the file the user asked for)."""
    from .errors import StorageError

    tmp = out.with_name(out.name + ".part" + out.suffix)
    try:
        write(tmp)
        tmp.replace(out)
    except OSError as exc:
        reason = str(exc.strerror or exc).replace(str(tmp), str(out))
        raise StorageError(f"cannot write {str(out)!r}: {reason}", path=out) from exc
    finally:
        with contextlib.suppress(OSError):  # a read-only file system refuses even to unlink a missing file
            tmp.unlink(missing_ok=True)


def _cmd_solve(args) -> None:
    import batchik

    from .checks import check_poses
    from .io import load_npy

    out = _out_file("--out", args.out, ".npz")  # refused now if it cannot be written, not after the solve
    if args.problem is not None:
        robot, res = _solve_problem(args)
    else:
        targets = check_poses("targets", load_npy(args.targets, "--targets"), dims=None)  # before the robot loads
        collision = _collision(args)
        robot = _load(args)
        res = batchik.solve(robot, targets.to(robot.device), generator=args.seed, **_settings(args), **_task(args),
                            **collision)
    extra = {}
    if res.collision_free is not None:
        extra["collision_free"] = res.collision_free.cpu().numpy()
    if res.min_distance is not None:
        extra["min_distance"] = res.min_distance.double().cpu().numpy()
    if res.frames:
        extra["frames"] = np.array(res.frames)
    if res.base_pose is not None:
        extra["base_pose"] = res.base_pose.double().cpu().numpy()
    if res.goal_index is not None:  # a goal set: which goal each row reached (-1: none)
        extra["goal_index"] = res.goal_index.cpu().numpy()
    _write_atomic(out, lambda tmp: np.savez(
        tmp,
        q=res.q.double().cpu().numpy(),
        success=res.success.cpu().numpy(),
        pos_err=res.pos_err.cpu().numpy(),
        rot_err=res.rot_err.cpu().numpy(),
        within_limits=res.within_limits.cpu().numpy(),
        iterations=res.iterations.cpu().numpy(),
        joint_names=np.array(res.joint_names or robot.joint_names),
        locked_names=np.array(list(res.locked), dtype=str),
        locked_values=np.array(list(res.locked.values()), dtype=np.float64),
        ee=np.array(res.frames[0] if args.problem is not None else robot.ee),
        base=np.array(robot.base),
        pos_tol=np.array(res.pos_tol),
        rot_tol=np.array(np.nan if res.rot_tol is None else res.rot_tol),
        task=np.array(json.dumps(res.task)),
        collision=np.array(json.dumps(res.collision)),  # "null": no collision checked
        **extra,
    ))
    solved_on = None
    if args.problem is not None:
        solved_on = (f"{len(res.joint_names)} dof, {robot.base}{' (floating)' if robot.floating else ''} -> "
                     f"[{', '.join(res.frames)}]")
    _print_summary(robot, res, solved_on)
    print(f"  wrote      {out}")


_PROBLEM_STATES = ("self_collision", "srdf", "world", "margin", "costs", "frame_options", "frame_mask", "free_axis",
                   "pos_bounds", "rot_bounds")
"""The keywords of ``solve`` that a problem file's tasks give: an error about one is about the file."""


def _read_problem(args, sampled: bool = False):
    """``--problem P.json``'s tasks and settings (``sampled``: frame tasks without targets), the
    flags the file states refused."""
    from .problem import load_problem

    for flag in ("free_axis", "pos_bounds", "rot_bounds", "world", "srdf", "margin"):
        if getattr(args, flag) is not None:
            raise _CliError(f"--{flag.replace('_', '-')}: with --problem, the problem file states it (as a task)")
    if args.self_collision:
        raise _CliError("--self-collision: with --problem, the problem file states it (a 'self_collision' task)")
    if getattr(args, "ee", None) is not None:
        raise _CliError("--ee: with --problem, the problem file's frame tasks name the frames")
    return load_problem(args.problem, name="problem", sampled=sampled)


@contextlib.contextmanager
def _problem_errors(args):
    """A task's frame or values that the robot refuses: the problem file's fault, said as such."""
    from .errors import BatchikError, InputError

    try:
        yield
    except BatchikError as exc:
        arg = str(getattr(exc, "argument", None) or "")
        if not (arg.startswith("tasks") or arg in _PROBLEM_STATES):
            raise
        raise InputError(f"problem: {str(args.problem)!r}: {_one_short_line(exc)}", argument="problem") from None


def _solve_problem(args):
    """``batchik solve --problem P.json``: the file's tasks and settings (the flags' settings over
    them) solved on the robot; returns the robot as loaded and the result."""
    import batchik

    tasks, settings = _read_problem(args)  # before the robot loads
    robot = _load(args)
    with _problem_errors(args):
        res = batchik.solve(robot, tasks, generator=args.seed, min_distance=args.min_distance,
                            **{**settings, **_settings(args)})
    return robot, res


def _demo_problem(args):
    """``batchik demo --problem P.json``: ``n`` targets drawn for the file's frame tasks (the float64
    FK of random configurations of the robot of those frames, clear of the file's collision tasks),
    solved as the task list; returns the robot as loaded and the result."""
    from dataclasses import replace

    import batchik

    from .problem import FrameTask, to_arguments

    tasks, settings = _read_problem(args, sampled=True)
    robot = _load(args)
    with _problem_errors(args):
        drawn = to_arguments(robot, tasks, form="sampled", entry="demo")
        sub = drawn.robot
        kw = drawn.keywords
        seed = (args.seed + 1) % 2**64
        if kw.get("self_collision") or kw.get("world") is not None:  # targets a collision-free answer reaches
            from .datasets.piece import clear_configurations

            collision = {"self_collision": bool(kw.get("self_collision")), "world": kw.get("world"),
                         "margin": kw.get("margin", 0.0), "srdf": kw.get("srdf")}
            q = clear_configurations(sub, collision, args.n, seed)
        else:
            q = sub.sample(args.n, generator=seed)
        T = sub.fk(q)
        T = T if sub.frame_dim else T[:, None]  # (n, F, 4, 4) in sub.frames order
        full = [replace(t, targets=T[:, sub.frames.index(t.frame)]) if isinstance(t, FrameTask) else t for t in tasks]
        options = {**settings, **_settings(args)}
        warm = [replace(t, targets=t.targets[: min(64, args.n)]) if isinstance(t, FrameTask) else t for t in full]
        batchik.solve(robot, warm, generator=args.seed, **options)  # warm-up
        res = batchik.solve(robot, full, generator=args.seed, **options)
    return robot, res, sub


def _cmd_demo(args) -> None:
    import batchik

    if args.n < 1:
        raise _CliError(f"--n: expected a positive number of targets, got {args.n}")
    if args.problem is not None:
        robot, res, sub = _demo_problem(args)
        _print_summary(robot, res, f"{sub.dof} dof, {robot.base}{' (floating)' if robot.floating else ''} -> "
                                   f"[{', '.join(res.frames)}]")
        return
    collision = _collision(args)
    robot = _load(args)
    if collision:  # targets a collision-free answer reaches
        from .datasets.piece import clear_configurations

        q = clear_configurations(robot, collision, args.n, (args.seed + 1) % 2**64)
    else:
        q = robot.sample(args.n, generator=(args.seed + 1) % 2**64)
    targets = robot.fk(q)
    batchik.solve(robot, targets[: min(64, args.n)], generator=args.seed, **_settings(args), **_task(args),
                  **collision)  # warm-up
    res = batchik.solve(robot, targets, generator=args.seed, **_settings(args), **_task(args), **collision)
    _print_summary(robot, res)


def _cmd_targets(args) -> None:
    import torch

    from .checks import check_int
    from .lie import matrix_to_pose7
    from .tasks.collision import check_collision_arguments

    n = check_int("n", args.n, low=1)
    out = _out_file("--out", args.out, ".npy")
    q_out = None if args.q_out is None else _out_file("--q-out", args.q_out, ".npy")
    if q_out is not None and q_out.resolve() == out.resolve():
        raise _CliError(f"--q-out: the same file as --out ({str(out)!r})")
    # A target should come from a configuration the robot can take: with obstacles, clear of itself too.
    checked = check_collision_arguments(
        args.self_collision or args.world is not None, args.world, 0.0 if args.margin is None else args.margin,
        args.srdf,
    )
    collision = {} if checked is None else checked.solve_kwargs()
    robot = _load(args)
    draws = (args.seed + 1) % 2**64  # as demo and report draw theirs: not the solver's own stream
    if collision:
        from .datasets.piece import clear_configurations

        q = clear_configurations(robot, collision, n, draws)
    else:
        q = robot.sample(n, generator=draws)
    q = q.double().cpu()
    poses = matrix_to_pose7(robot.to(dtype=torch.float64, device="cpu").fk(q)).numpy()  # (n, 7) or (n, F, 7)
    _write_atomic(out, lambda tmp: np.save(tmp, poses))
    if q_out is not None:
        _write_atomic(q_out, lambda tmp: np.save(tmp, q.numpy()))
    clear = ""
    if collision:
        what = " and ".join(x for x in ("itself" if collision["self_collision"] else "",
                                        "the world" if collision["world"] is not None else "") if x)
        clear = f", clear of {what} (margin {collision['margin']:g} m)"
    frames = f"{robot.n_frames} frames " if poses.ndim == 3 else ""
    also = "" if q_out is None else (f"; and {q_out}: those {tuple(q.shape)} float64 configurations (columns: "
                                     "the joint_names solve writes)")
    print(f"wrote {out}: {poses.shape} float64 {frames}[x y z qx qy qz qw] poses of {robot.name} "
          f"({_frames_text(robot)}), the FK of random configurations in the limits (seed {args.seed}){clear}{also}")


def _worlds(text: str | None):
    """``--worlds``: a path, or a sampler spec given inline as JSON (it starts with ``{``)."""
    from .errors import InputError

    if text is None or not text.lstrip().startswith("{"):
        return text
    try:
        return json.loads(text)
    except ValueError as exc:
        raise InputError(f"worlds: the inline sampler spec is not valid JSON ({exc})", argument="worlds") from None


def _cmd_dataset(args) -> None:
    import torch

    import batchik

    from .datasets.progress import plural

    box = None if args.base_box is None else (args.base_box[0::2], args.base_box[1::2])  # XLO XHI ... -> (lo, hi)
    if args.problem is not None:
        tasks, settings = _read_problem(args, sampled=True)
        described = {"tasks": tasks, **settings, **_settings(args)}
    else:
        described = {"ee": _ee(args.ee), **_settings(args), **_task(args), **_collision(args)}
    with _problem_errors(args) if args.problem is not None else contextlib.nullcontext():
        info = batchik.generate_dataset(
            args.robot, args.n, args.out, targets=args.targets, shard_size=args.shard_size,
            batch_size=args.batch_size, solutions=args.solutions, seed=args.seed, base=args.base,
            floating_base=args.floating_base, base_box=box, base_rotation=args.base_rotation,
            dtype=getattr(torch, args.dtype), device=_device(args.device), engine=args.engine,
            workers=args.workers, address=args.address, distinct_tol=args.distinct_tol, progress=args.progress,
            locked=_locked(args), worlds=_worlds(args.worlds), **described,
        )
    st = info.settings
    ends = "[" + ", ".join(st.frames) + "]" if st.whole_body else st.ee
    print(f"dataset {info.path}: robot {st.robot} ({len(st.joint_names)} dof, "
          f"{st.base}{' (floating)' if st.floating_base else ''} -> {ends}), "
          f"solutions {st.solutions}, {plural(st.solve.seeds_per_target, 'seed')} per target")
    if st.base_sampling:
        lo, hi = st.base_sampling["box"]
        print(f"  base       drawn in [{', '.join(f'{v:g}' for v in lo)}] .. [{', '.join(f'{v:g}' for v in hi)}] m, "
              f"rotation {st.base_sampling['rotation']}")
    if st.locked:
        print("  locked     " + ", ".join(f"{n}={v:g}" for n, v in st.locked.items()))
    if st.collision:
        c = st.collision
        what = " and ".join(x for x in ("self" if c["self_collision"] else "",
                                        "world" if c["world"] is not None else "",
                                        "per-row worlds" if c.get("worlds") else "") if x)
        print(f"  collision  {what} (margin {c['margin']:g} m{', srdf ' + c['srdf'] if c['srdf'] else ''}): "
              "a row succeeds only collision-free (Pinocchio + coal)")
    print(f"  targets    {info.targets:,} in {plural(st.n_shards, 'shard')}, {plural(info.rows, 'row')}, "
          f"success {100 * info.success_rate:.2f}% (judged by Pinocchio in float64)")
    rate = f"{info.rows_per_s:,.0f} rows/s" if info.rows_written else "nothing left to do"
    print(f"  this run   {plural(info.shards_written, 'shard')} written, {info.shards_kept:,} kept from before, "
          f"{plural(info.rows_written, 'row')} in {info.elapsed_s:.1f} s ({rate})")


def _cmd_reach(args) -> None:
    import batchik

    from .datasets.progress import plural

    settings = {k: v for k, v in (("seeds_per_target", args.seeds), ("max_iters", args.max_iters),
                                  ("pos_tol", args.pos_tol), ("rot_tol", args.rot_tol)) if v is not None}
    m = batchik.reachability(args.robot, args.resolution, args.orientations, args.out, args.seed, ee=args.ee,
                             base=args.base, locked=_locked(args), shard_size=args.shard_size,
                             batch_size=args.batch_size, engine=args.engine, workers=args.workers,
                             address=args.address, progress=args.progress, **settings)
    st, run = m.settings, m.run
    cells = len(m.voxels) * st.orientations
    print(f"reachability map {m.path}: robot {st.robot} ({len(st.joint_names)} dof, {st.base} -> {st.ee}), "
          f"{st.resolution:g} m voxels, {st.orientations} orientations each")
    print(f"  voxels     {len(m.voxels):,} inside the reach sphere (radius {st.radius:.3f} m about "
          f"[{', '.join(f'{v:.3f}' for v in st.centre)}]), {100 * m.reached.mean() if cells else 0:.2f}% of "
          f"{plural(cells, 'cell')} reached (judged by Pinocchio in float64)")
    rate = f"{run.cells_per_s:,.0f} cells/s" if run.cells_written else "nothing left to do"
    print(f"  this run   {plural(run.shards_written, 'shard')} written, {run.shards_kept:,} kept from before, "
          f"{plural(run.cells_written, 'cell')} in {run.elapsed_s:.1f} s ({rate})")


def _margin(text: str) -> float:
    """``--com``'s margin [m]: a number >= 0 (argparse reports anything else in one line)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a margin [m] >= 0, got {text!r}") from None
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"expected a margin [m] >= 0, got {text!r}")
    return value


def _cmd_retarget(args) -> None:
    from .datasets.progress import plural
    from .datasets.retarget import read_retarget, retarget_dataset, summary

    motion = args.motion[0] if len(args.motion) == 1 else list(args.motion)
    run = retarget_dataset(args.robot, motion, args.out, mapping=args.mapping, clips_per_shard=args.clips_per_shard,
                           workers=args.workers, engine=args.engine, address=args.address, progress=args.progress,
                           seed=args.seed, **({} if args.com is None else {"com": args.com}))
    _, metrics = read_retarget(run.path)
    s = summary(metrics)
    w = s["worst"]
    rate = f"{run.frames_per_s:,.1f} frames/s" if run.frames_written else "nothing left to do"
    print(f"retargeting dataset {run.path}: {plural(s['clips'], 'clip')}, {plural(s['frames'], 'frame')} to "
          f"{args.robot}; {100 * s['success_rate']:.2f}% of frames within the mapping's tolerances (Pinocchio, "
          "float64)")
    print(f"  this run   {plural(run.shards_written, 'shard')} written, {run.shards_kept:,} kept from before, "
          f"{plural(run.frames_written, 'frame')} in {run.elapsed_s:.1f} s ({rate})")
    print(f"  worst clip foot sliding {1000 * w['foot_sliding_max']['value']:.2f} mm, floor penetration "
          f"{1000 * w['floor_penetration_max']['value']:.2f} mm, jitter {w['jitter']['value']:.1f} rad/s^2, "
          f"tracking error {1000 * w['tracking_error']['value']:.1f} mm; {s['sum']['limit_violations']:,} "
          f"joint-limit and {s['sum']['velocity_violations']:,} velocity-limit violations in all")
    if "com_frames" in s["sum"]:
        print(f"  centre of mass over the soles on {s['sum']['com_met']:,} of the {s['sum']['com_frames']:,} frames "
              f"where both feet stand; worst {1000 * w['com_outside_max']['value']:.2f} mm outside")


def _cmd_verify(args) -> int:
    import batchik
    from .reach import is_reach_map

    if is_reach_map(args.dir):
        report = batchik.reach.verify_reachability(args.dir)
        print("\n".join(report.lines()))
        return 0 if report.ok else 1
    from .datasets.retarget import is_retarget_dataset, verify_retarget

    if is_retarget_dataset(args.dir):
        report = verify_retarget(args.dir)
        print("\n".join(report.lines()))
        return 0 if report.ok else 1
    report = batchik.verify_dataset(args.dir)
    print("\n".join(report.lines()))
    return 0 if report.ok else 1


def _cmd_report(args) -> None:
    import importlib.util

    import torch

    import batchik
    from batchik import report

    if importlib.util.find_spec("matplotlib") is None:
        raise _CliError("report: needs matplotlib; pip install 'batchik[plots]'")
    out = report.check_report_dir(args.out)  # before the evaluation, not after
    device = _device(args.device)
    robots = [batchik.load_robot(name, dtype=getattr(torch, args.dtype), device=device) for name in args.robot]
    evaluations = []
    for robot in robots:
        e = report.evaluate_robot(robot, args.n, seeds=args.seeds, generator=args.seed)
        s = e.summary()
        print(f"{robot.name}: {100 * s['success_rate']:.2f}% of {s['targets']} targets, "
              f"{s['targets_per_s']:,.0f} targets/s (evaluation {e.wall:.1f} s)")
        evaluations.append(e)
    path = report.write_report(evaluations, out, fmt=args.format)
    print(f"wrote {path}, {out / 'report.json'} and the PNG figures beside them")


def _cmd_precompile(args) -> None:
    from .precompile import precompile

    precompile(args.jobs)


def _cmd_inspect(args) -> None:
    import torch

    from . import diagnostics
    from .io import load_npy

    collision = _collision(args)
    if args.q is None and args.q_file is None and not collision:
        raise _CliError("inspect: one of the arguments --q, --q-file, --self-collision or --world is required")
    robot = _load(args)
    if collision:
        _print_collision_model(robot, collision)
    if args.q is None and args.q_file is None:
        return
    if args.q_file is not None:
        flag = "--q-file"
        q = load_npy(args.q_file, flag)
        if q.ndim == 1:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != robot.dof:
            raise _CliError(f"--q-file: expected an (N, {robot.dof}) array of numbers for {robot.name}, got shape {q.shape}")
    else:
        flag = "--q"
        if len(args.q) != robot.dof:
            raise _CliError(
                f"--q: expected {robot.dof} values for {robot.name}'s joints {list(robot.joint_names)}, got {len(args.q)}"
            )
        q = np.array([args.q])
    if not np.isfinite(q).all():
        raise _CliError(f"{flag}: holds NaN or inf")
    threshold = diagnostics.NEAR_SINGULAR_THRESHOLD if args.threshold is None else args.threshold
    d = diagnostics.diagnose(robot, torch.as_tensor(q, dtype=robot.dtype, device=robot.device), threshold)
    if d.frames:
        _print_frames_diagnostics(robot, d, len(q))
    else:
        _print_diagnostics(robot, d, len(q))
    outside = ~robot.within_limits(torch.as_tensor(q, dtype=robot.dtype, device=robot.device))
    if bool(outside.any()):
        print(f"  note: {int(outside.sum())} configuration(s) outside the joint limits (negative limit_dist)")
    print(f"  near_singular: sigma_min < {threshold:g}")
    if collision:
        from .tasks.collision import collision_task

        task = collision_task(robot, len(q), **{k: v for k, v in collision.items() if k != "min_distance"})
        free, dist = robot.oracle.collisions(q, task, distances=True)
        print(f"collisions on the meshes (Pinocchio + coal, margin {collision['margin']:g} m)")
        print(f"{'#':>4}  {'collision_free':>14}  {'min_distance':>12}")
        for k in range(len(q)):
            print(f"{k:>4}  {'yes' if free[k] else 'NO':>14}  {dist[k]:12.4f}")


def _print_diagnostics(robot, d, n: int) -> None:
    """The single-frame table of :func:`batchik.diagnostics.diagnose`: one row per configuration."""
    print(f"robot {robot.name} ({robot.dof} dof, {robot.base} -> {robot.ee}); geometric Jacobian (LOCAL / "
          "LOCAL_WORLD_ALIGNED: same singular values), rows [m/rad; rad/rad]")
    head = (f"{'#':>4}  {'sigma_max':>9}  {'sigma_min':>9}  {'lin_min':>9}  {'ang_min':>9}  {'manip':>9}  "
            f"{'cond':>9}  {'limit_dist':>10}  nearest_joint  near_singular")
    print(head)
    for k in range(n):
        s = d.singular_values[k]
        print(f"{k:>4}  {float(s[0]):9.3e}  {float(s[-1]):9.3e}  {float(d.linear_singular_values[k, -1]):9.3e}  "
              f"{float(d.angular_singular_values[k, -1]):9.3e}  {float(d.manipulability[k]):9.3e}  "
              f"{float(d.condition_number[k]):9.3e}  {float(d.min_limit_distance[k]):10.4f}  "
              f"{robot.joint_names[int(d.nearest_limit_joint[k])]:13}  {'YES' if bool(d.near_singular[k]) else 'no'}")


def _print_frames_diagnostics(robot, d, n: int) -> None:
    """The tables of :func:`batchik.diagnostics.diagnose` for a robot of several frames: per
    configuration one row per frame (its own singular values) and one for the frames' Jacobians
    stacked, then the joint limits' table."""
    F = len(d.frames)
    base = f"{robot.base} (floating: held, the values do not depend on its pose)" if robot.floating else robot.base
    print(f"robot {robot.name} ({robot.dof} dof, base {base}, {F} frames); geometric Jacobians (LOCAL / "
          "LOCAL_WORLD_ALIGNED: same singular values), the joints' columns, rows [m/rad; rad/rad]")
    for f, (name, v) in enumerate(zip(d.frames, d.frame_dof)):
        print(f"  frame {f}  {name}: {v} joint{'s' if v != 1 else ''} on its path")
    stacked = f"stacked ({6 * F} x {robot.dof})"
    width = max(len(stacked), *(len(name) for name in d.frames))
    print(f"{'#':>4}  {'frame':{width}}  {'sigma_max':>9}  {'sigma_min':>9}  {'lin_min':>9}  {'ang_min':>9}  "
          f"{'manip':>9}  {'cond':>9}  near_singular")
    lin, ang, smin = d.linear_sigma_min, d.angular_sigma_min, d.sigma_min
    for k in range(n):
        for f, name in enumerate(d.frames):
            print(f"{k:>4}  {name:{width}}  {float(d.singular_values[k, f, 0]):9.3e}  {float(smin[k, f]):9.3e}  "
                  f"{float(lin[k, f]):9.3e}  {float(ang[k, f]):9.3e}  {float(d.manipulability[k, f]):9.3e}  "
                  f"{float(d.condition_number[k, f]):9.3e}  {'YES' if bool(d.near_singular[k, f]) else 'no'}")
        s = d.stacked_singular_values[k]
        cond = float(s[0] / s[-1]) if float(s[-1]) > 0 else float("inf")
        print(f"{k:>4}  {stacked:{width}}  {float(s[0]):9.3e}  {float(s[-1]):9.3e}  {'-':>9}  {'-':>9}  "
              f"{float(s.prod()):9.3e}  {cond:9.3e}  {'YES' if float(s[-1]) < d.threshold else 'no'}")
    print(f"{'#':>4}  {'limit_dist':>10}  nearest_joint")
    for k in range(n):
        print(f"{k:>4}  {float(d.min_limit_distance[k]):10.4f}  {robot.joint_names[int(d.nearest_limit_joint[k])]}")


def _print_collision_model(robot, collision: dict) -> None:
    """The collision model as the solver sees it: spheres per link, overshoot, the pairs checked
    and the pairs excluded with their reasons, and the world's obstacles."""
    from .collision import collision_model

    d = collision_model(robot, srdf=collision["srdf"]).describe()
    print(f"collision model of {robot.name}: {d['spheres']} spheres on {len(d['spheres_per_link'])} links "
          f"(tolerance {d['tolerance']:g} m, overshoot {d['overshoot']:.4f} m), srdf {d['srdf'] or 'none (automatic)'}")
    print("  spheres    " + ", ".join(f"{link} {n}" for link, n in d["spheres_per_link"].items()))
    if d["skipped_links"]:
        print("  not in the spheres (moved by an off-chain variable; the oracle checks them) " + ", ".join(d["skipped_links"]))
    if collision["self_collision"]:
        print(f"  checked    {len(d['pairs_checked'])} link pairs: "
              + ", ".join(f"{a}-{b}" for a, b in d["pairs_checked"]))
        reasons: dict[str, list[str]] = {}
        for pair, why in d["pairs_excluded"].items():
            reasons.setdefault(why, []).append(pair.replace(" ", "-"))
        print(f"  excluded   {len(d['pairs_excluded'])} link pairs")
        for why, pairs in sorted(reasons.items()):
            print(f"    {why:9} {len(pairs):3}: {', '.join(pairs)}")
    else:
        print("  self-collision not checked (no --self-collision)")
    w = collision["world"]
    if w is not None:
        print(f"  world      {int(w.sphere_present.sum())} spheres, {int(w.box_present.sum())} boxes, "
              f"{int(w.capsule_present.sum())} capsules "
              f"(margin {collision['margin']:g} m)")


# Library argument names whose flag is spelt otherwise (the rest: ``n`` -> ``--n``, ``shard_size``
# -> ``--shard-size``, when the command has that flag).
_FLAG_OF = {"seeds_per_target": "seeds", "fmt": "format", "locked": "lock", "package_dirs": "package_dir",
            "urdf": "robot", "out_dir": "out", "clips": "motion"}


def _one_line(exc: BaseException) -> str:
    """The exception's message on one line (its type's name when it has none)."""
    return " ".join(str(exc).split()) or type(exc).__name__


def _one_short_line(exc: BaseException, limit: int = 400) -> str:
    """:func:`_one_line`, cut to ``limit`` characters (torch's dispatcher errors run to kilobytes)."""
    text = _one_line(exc)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _as_flag(exc: BaseException, args) -> str:
    """The message of a library error about an argument the command takes as a flag, with that
    flag in front (``"--pos-tol: expected ..."``), from the error's ``argument`` (its data, not
    its wording): the user sees the flag to fix."""
    message = _one_short_line(exc)
    arg = getattr(exc, "argument", None)
    dest = _FLAG_OF.get(arg, arg)
    if not dest or args is None or dest not in vars(args) or dest in ("command", "dir"):
        return message
    flag = f"--{dest.replace('_', '-')}"
    head = f"{arg}: "
    return f"{flag}: {message[len(head):]}" if message.startswith(head) else f"{flag}: {message}"


_WARNED: set[str] = set()


def _warning_line(message, category, filename, lineno, file=None, line=None) -> None:
    """Warnings as one line each on stderr (``batchik: warning: ...``), without source lines, each
    text once per run."""
    text = " ".join(str(message).split())
    if text not in _WARNED:
        _WARNED.add(text)
        print(f"batchik: warning: {text}", file=sys.stderr)


def _check_common(args) -> None:
    """Flags that several commands share, checked before any work (the seed: a 64-bit int)."""
    if getattr(args, "seed", None) is not None:
        from .checks import check_seed  # not at the top: it imports torch, which `robots` does without

        check_seed("seed", args.seed)


def _resume_hint(args) -> str:
    """The hint after a ``dataset`` run that failed, only when there is something to resume (its
    settings recorded in the folder): a folder that could not be written holds nothing."""
    if args is None or args.command not in ("dataset", "reach", "retarget"):
        return ""
    from .datasets.manifest import manifest_path

    try:
        started = manifest_path(args.out) is not None
    except OSError:
        started = False
    return "; run the same command again to resume" if started else ""


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``batchik`` command; returns the exit status.

    0: done (``verify``: every row passed; 1 otherwise); 2: bad input (a one-line
    ``batchik: error: ...`` on stderr); 1: the run failed (optional package missing, torch or
    CUDA error, worker process died, a file that cannot be written), also one line; 130:
    interrupted (Ctrl-C); 143: terminated (SIGTERM).
    """
    import warnings

    from .errors import BatchikError, StorageError

    args = None
    _WARNED.clear()
    previous = signal.getsignal(signal.SIGTERM)
    try:
        signal.signal(signal.SIGTERM, _on_sigterm)
        handled = True
    except ValueError:  # not the main thread (main() called from a thread): SIGTERM keeps its handler
        handled = False
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _warning_line
            args = _parser().parse_args(argv)
            _check_common(args)
            commands = {"robots": _cmd_robots, "solve": _cmd_solve, "demo": _cmd_demo, "targets": _cmd_targets,
                        "dataset": _cmd_dataset, "reach": _cmd_reach, "retarget": _cmd_retarget,
                        "verify": _cmd_verify, "report": _cmd_report, "inspect": _cmd_inspect,
                        "precompile": _cmd_precompile}
            return commands[args.command](args) or 0
    except BrokenPipeError:  # `batchik ... | head`: the reader is gone, as for any Unix filter
        # Python would report the broken pipe again when it flushes stdout at exit.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, what a shell reports for a filter its reader left
    except StorageError as exc:  # a full disk, a read-only folder: the run failed, not its input
        resume = _resume_hint(args)
        print(f"batchik: error: {_one_short_line(exc)}{resume}", file=sys.stderr)
        return 1
    except BatchikError as exc:
        print(f"batchik: error: {_as_flag(exc, args)}", file=sys.stderr)
        return 2
    except (_CliError, ValueError, TypeError, OSError) as exc:
        print(f"batchik: error: {_one_short_line(exc)}", file=sys.stderr)
        return 2
    except ImportError as exc:  # an optional extra (matplotlib, meshcat, ray) is missing
        print(f"batchik: error: {_one_short_line(exc)} (a missing optional package? see the extras: "
              "pip install 'batchik[plots,viz,ray,xacro,mjcf]')", file=sys.stderr)
        return 1
    except RuntimeError as exc:  # torch / CUDA, BrokenProcessPool, Ray
        print(f"batchik: error: {type(exc).__name__}: {_one_short_line(exc)}", file=sys.stderr)
        return 1
    except SystemError as exc:  # (a Ctrl-C or SIGTERM that a numba kernel wrapped; anything else goes on)
        interrupt = _interrupt_behind(exc)
        if interrupt is None:
            raise
        return _stopped(interrupt, args)
    except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (_Terminated)
        return _stopped(exc, args)
    finally:
        if handled:
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


if __name__ == "__main__":
    sys.exit(main())
