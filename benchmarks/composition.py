"""The composition matrix: every robot kind x target kind x collision x entry point x dtype, each
answer judged by an independent Pinocchio float64 + coal check.

Robot kinds: serial (Panda, UR5), a tree of two grippers (Baxter), a floating base with four frames
(Talos), a locked joint (Tiago, torso at 0.15 m), mimic joints (the PR2 finger). Target kinds: a full
pose, a position, a free axis z, a box (``Bounds``), and for a robot of several frames a mix (one kind
per frame). Collision: none, self, one world, one world per row. Entry points: ``solve``,
``solve(differentiable=True)`` + backward, ``solve_path``, ``velocity.track``, ``generate_dataset`` +
``verify_dataset``, ``distinct_solutions``, the CLI (``batchik solve --problem``). Targets are the
frame poses of random in-limit configurations that the reference finds clear (for the kind: turned
about z, a random rotation for a position, shifted into a box).

Per combination: ``works`` (the verified success rate, the false claims: a success the reference
rejects), ``refused`` (an InputError / exit 2, its message) or ``error`` (anything else: the
traceback's last frames). The reference (``Judge``) builds Pinocchio from the URDF text itself
(tests/wholebody_reference.py maps the variables by name, writes locked values and mimic followers)
and coal from the collision meshes (tests/collision_reference.py).

    .venv/bin/python benchmarks/composition.py [--targets 8] [--seeds 4] [--robots panda ...]
        [--entries solve ...] [--out benchmarks/out]

writes benchmarks/out/composition.md and .json. tests/test_composition.py runs a covering subset.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import sys
import tempfile
import time
import traceback
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import batchik  # noqa: E402
from batchik import Bounds, FreeAxis, Obstacles, Pose, Position, SelfCollision  # noqa: E402
from batchik.errors import InputError, InputTypeError  # noqa: E402

ROBOTS = {  # kind -> (bundled name, locked joints)
    "panda": ("panda", None),
    "ur5": ("ur5", None),
    "baxter": ("baxter", None),
    "talos": ("talos", None),
    "tiago_locked": ("tiago", {"torso_lift_joint": 0.15}),
    "pr2_mimic": ("pr2_right_finger", None),
}
KINDS = ("pose", "position", "free_axis", "bounds", "mix")
COLLISIONS = ("none", "self", "world", "world_per_row")
ENTRIES = ("solve", "differentiable", "solve_path", "track", "dataset", "distinct", "cli")
DTYPES = ("float32", "float64")
MIX_CYCLE = ("pose", "position", "free_axis", "bounds")
POS_TOL, ROT_TOL = 1e-5, 1e-4
BOX_LO, BOX_HI = (-0.03, -0.03, 0.0), (0.03, 0.03, 0.04)  # the Bounds box, the target 2 cm short in z
SLACK = 1e-9  # float64 round-off between two Pinocchio evaluations of the same q
TALOS_BASE = (0.0, 0.0, 1.0)


def applicable(robot_kind: str, kind: str) -> bool:
    """A mix needs several frames."""
    return kind != "mix" or robot_kind in ("baxter", "talos")


def frame_kinds(robot, kind: str) -> list[str]:
    if kind == "mix":
        cycle = MIX_CYCLE if len(robot.frames) >= 4 else ("free_axis", "bounds")
        return [cycle[k % len(cycle)] for k in range(len(robot.frames))]
    return [kind] * len(frame_names(robot))


def frame_names(robot) -> list[str]:
    return list(robot.frames) if robot.frames else [robot.ee]


# ----- the independent reference ----------------------------------------------------------------------
class Judge:
    """Pinocchio float64 (the URDF text, a free flyer for a floating base) and coal (the collision
    meshes, the robot's SRDF) for one robot; worlds cached by their JSON."""

    def __init__(self, robot):
        import pinocchio as pin

        from tests.wholebody_reference import reference_model

        self.robot = robot
        self.floating = bool(robot.floating)
        self.model = reference_model(robot.urdf_path, self.floating)
        self.data = self.model.createData()
        self.frames = frame_names(robot)
        self.frame_ids = [self.model.getFrameId(f, pin.BODY) for f in self.frames]
        self.base_id = None if self.floating else self.model.getFrameId(robot.base, pin.BODY)
        self.locked = dict(robot.locked or {})
        self._refs: dict[str, object] = {}
        spec = batchik.BUNDLED_ROBOTS[robot.name]
        self.srdf = batchik.example_robot_data_dir() / spec.srdf if spec.srdf else self._pairs_srdf()

    def _pairs_srdf(self) -> Path:
        """A URDF without an SRDF (Tiago): batchik picks the pairs to skip as MoveIt's setup assistant
        does (adjacent, rigid, in contact at neutral or in most random configurations); the judge takes
        that pair list, written as an SRDF, and decides contact on the meshes itself."""
        from batchik.collision import collision_model

        excluded = collision_model(self.robot).excluded
        lines = [f'  <disable_collisions link1="{a}" link2="{b}" reason="{why}"/>' for (a, b), why in excluded.items()]
        path = Path(tempfile.mkdtemp(prefix="batchik-composition-srdf-")) / f"{self.robot.name}.srdf"
        path.write_text(f'<robot name="{self.robot.name}">\n' + "\n".join(lines) + "\n</robot>\n")
        return path

    def x(self, joint_names, q, base_pose=None) -> np.ndarray:
        from tests.wholebody_reference import to_pinocchio_q

        names = [*joint_names, *self.locked]
        values = np.concatenate([np.asarray(q, np.float64), np.array(list(self.locked.values()), np.float64)])
        return to_pinocchio_q(self.model, names, values, None if base_pose is None else np.asarray(base_pose))

    def poses(self, joint_names, q, base_pose=None) -> np.ndarray:
        """(F, 4, 4) the frames' poses in the base link (the world for a floating base)."""
        import pinocchio as pin

        pin.framesForwardKinematics(self.model, self.data, self.x(joint_names, q, base_pose))
        base = pin.SE3.Identity() if self.base_id is None else self.data.oMf[self.base_id]
        return np.stack([(base.actInv(self.data.oMf[f])).homogeneous for f in self.frame_ids])

    def inside(self, joint_names, q) -> bool:
        for name, v in zip(joint_names, np.asarray(q, np.float64)):
            j = self.model.joints[self.model.getJointId(name)]
            if j.nq == 2:
                continue
            if not (self.model.lowerPositionLimit[j.idx_q] <= v <= self.model.upperPositionLimit[j.idx_q]):
                return False
        return True

    def collision_ref(self, world: dict | None, self_collision: bool):
        from tests.collision_reference import reference_model

        key = json.dumps([world, self_collision], sort_keys=True)
        if key not in self._refs:
            self._refs[key] = reference_model(self.robot, self.srdf, world, self_collision=self_collision)
        return self._refs[key]

    def collides(self, joint_names, q, base_pose, world, self_collision) -> bool:
        import pinocchio as pin

        if world is None and not self_collision:
            return False
        ref = self.collision_ref(world, self_collision)
        q = np.asarray(q, np.float64)
        if tuple(joint_names) != tuple(self.robot.joint_names):
            raise AssertionError(f"collision judge: variables {joint_names} are not the robot's")
        if self.floating:
            b = np.asarray(base_pose, np.float64)
            R = pin.Quaternion(b[6], b[3], b[4], b[5]).normalized().toRotationMatrix()
            q = np.concatenate([b[:3], pin.log3(R), q])
        return bool(ref.collides(q)[0])

    def frame_ok(self, kind: str, T: np.ndarray, target: np.ndarray) -> bool:
        import pinocchio as pin

        p, R, pt, Rt = T[:3, 3], T[:3, :3], target[:3, 3], target[:3, :3]
        if kind == "pose":
            return (np.linalg.norm(p - pt) <= POS_TOL + SLACK
                    and np.linalg.norm(pin.log3(Rt.T @ R)) <= ROT_TOL + SLACK)
        if kind == "position":
            return np.linalg.norm(p - pt) <= POS_TOL + SLACK
        if kind == "free_axis":
            # the angle between the directions (a float32 target's axis is a hair off unit length, and
            # acos near 1 would turn that into 1e-4 rad)
            a, b = R[:, 2], Rt[:, 2]
            angle = math.atan2(np.linalg.norm(np.cross(a, b)), float(a @ b))
            return np.linalg.norm(p - pt) <= POS_TOL + SLACK and angle <= ROT_TOL + SLACK
        if kind == "bounds":
            dp, w = Rt.T @ (p - pt), pin.log3(Rt.T @ R)
            lo, hi = np.array(BOX_LO), np.array(BOX_HI)
            return bool((dp >= lo - POS_TOL - SLACK).all() and (dp <= hi + POS_TOL + SLACK).all()
                        and (np.abs(w) <= ROT_TOL + SLACK).all())
        raise ValueError(kind)

    def ok(self, kinds, joint_names, q, base_pose, targets, world, self_collision) -> bool:
        """Every frame within its kind's tolerance, the variables inside their limits, no collision."""
        T = self.poses(joint_names, q, base_pose)
        targets = as_matrices(np.asarray(targets, np.float64)).reshape(len(self.frames), 4, 4)
        return (all(self.frame_ok(k, T[i], targets[i]) for i, k in enumerate(kinds))
                and self.inside(joint_names, q)
                and not self.collides(joint_names, q, base_pose, world, self_collision))


def as_matrices(T: np.ndarray) -> np.ndarray:
    """(..., 7) xyzquat or (..., 4, 4) -> (..., 4, 4)."""
    import pinocchio as pin

    if T.shape[-2:] == (4, 4):
        return T
    flat = T.reshape(-1, 7)
    return np.stack([pin.XYZQUATToSE3(t).homogeneous for t in flat]).reshape(*T.shape[:-1], 4, 4)


# ----- the problems ---------------------------------------------------------------------------------
_ROBOT_CACHE: dict = {}
_JUDGES: dict = {}


def load(robot_kind: str, dtype: str):
    key = (robot_kind, dtype)
    if key not in _ROBOT_CACHE:
        name, locked = ROBOTS[robot_kind]
        _ROBOT_CACHE[key] = batchik.load_robot(name, dtype=getattr(torch, dtype), locked=locked)
    return _ROBOT_CACHE[key]


def judge(robot_kind: str) -> Judge:
    if robot_kind not in _JUDGES:
        _JUDGES[robot_kind] = Judge(load(robot_kind, "float64"))
    return _JUDGES[robot_kind]


def _base_poses(n: int, rng: np.random.Generator) -> np.ndarray:
    """Talos's root near (0, 0, 1) m, tilted by at most ~0.2 rad."""
    import pinocchio as pin

    out = np.empty((n, 7))
    for i in range(n):
        out[i, :3] = np.array(TALOS_BASE) + rng.uniform(-0.1, 0.1, 3)
        out[i, 3:] = pin.Quaternion(pin.exp3(rng.uniform(-0.12, 0.12, 3))).coeffs()  # xyzw
    return out


# What find_worlds() finds (rounded to the millimetre): sphere centres [m] in the base frame (the
# world for Talos), radius 0.1 m.
_WORLDS: dict = {rk: [{"spheres": [{"center": c, "radius": 0.1}]} for c in centres] for rk, centres in {
    "panda": ([0.196, 0.038, 0.470], [-0.338, 0.269, 0.312]),
    "ur5": ([0.025, 0.267, 0.143], [0.226, -0.037, 0.114]),
    "baxter": ([0.019, -0.624, 0.275], [-0.194, -0.309, 0.639]),
    "talos": ([-0.180, 0.049, 0.289], [0.060, -0.007, 0.449]),
    "tiago_locked": ([0.285, -0.153, 0.447], [0.234, -0.222, 0.628]),
    "pr2_mimic": ([0.173, 0.033, -0.015], [-0.227, -0.430, -0.047]),
}.items()}


def worlds_of(robot_kind: str) -> list[dict]:
    """The two worlds of a robot kind (the first one is 'world'; rows alternate them for
    'world_per_row')."""
    return _WORLDS[robot_kind] if robot_kind in _WORLDS else find_worlds(robot_kind)


def find_worlds(robot_kind: str) -> list[dict]:
    """Two worlds of one sphere each, each in the way of 10-60 % of random configurations: a sphere
    where a random configuration puts a frame, or halfway there from the base."""
    r, J = load(robot_kind, "float64"), judge(robot_kind)
    rng = np.random.default_rng(99)
    probe_q = r.sample(24, generator=98).numpy()
    probe_b = _base_poses(24, rng) if r.floating else [None] * 24
    out = []
    for s in range(1000, 1100):
        q = r.sample(1, generator=s)
        base = torch.as_tensor(_base_poses(1, np.random.default_rng(s))) if r.floating else None
        T = (r.fk(q, base) if r.floating else r.fk(q)).reshape(-1, 4, 4)
        p = T[s % T.shape[0], :3, 3].numpy()
        if s % 2 and not r.floating:
            p = p / 2  # halfway from the base link's origin
        world = {"spheres": [{"center": [float(v) for v in p], "radius": 0.1}]}
        hits = np.mean([J.collides(r.joint_names, probe_q[k], probe_b[k], world, False) for k in range(24)])
        if 0.1 <= hits <= 0.6:
            out.append(world)
            if len(out) == 2:
                break
    if len(out) < 2:
        raise RuntimeError(f"{robot_kind}: no sphere in the way of 10-60 % of configurations")
    return out


@dataclass
class Problem:
    """Reachable clear targets of one robot kind, target kind and collision setting."""

    robot_kind: str
    kind: str
    collision: str
    kinds: list[str]
    q: np.ndarray           # (N, dof) float64, the configurations the targets come from
    base_pose: np.ndarray | None  # (N, 7)
    targets: np.ndarray     # (N, F, 4, 4) float64, the frames' targets of that kind
    worlds: list | None     # per row (N,) dicts, or None
    self_collision: bool
    shared_world: dict | None = None


def _kind_targets(T: np.ndarray, kinds: list[str], rng: np.random.Generator) -> np.ndarray:
    """(N, F, 4, 4) FK poses -> targets of each frame's kind (still reachable by the same q)."""
    import pinocchio as pin

    out = T.copy()
    for f, k in enumerate(kinds):
        for i in range(T.shape[0]):
            if k == "position":
                out[i, f, :3, :3] = pin.exp3(rng.uniform(-3, 3, 3))
            elif k == "free_axis":
                out[i, f, :3, :3] = T[i, f, :3, :3] @ pin.exp3(np.array([0.0, 0.0, rng.uniform(-math.pi, math.pi)]))
            elif k == "bounds":
                out[i, f, :3, 3] = T[i, f, :3, 3] - T[i, f, :3, :3] @ np.array([0.0, 0.0, 0.02])
    return out


def make_problem(robot_kind: str, kind: str, collision: str, n: int, seed: int = 0, path_w: int = 0) -> Problem:
    """``n`` targets (or, ``path_w > 0``, ``n`` paths of ``path_w`` waypoints along short joint lines,
    every waypoint clear), the configurations they come from clear for the reference."""
    r = load(robot_kind, "float64")
    J = judge(robot_kind)
    rng = np.random.default_rng(seed)
    kinds = frame_kinds(r, kind)
    worlds = worlds_of(robot_kind)
    self_col = collision == "self"
    keep_q, keep_b, keep_w = [], [], []
    tries = 0
    while len(keep_q) < n:
        tries += 1
        if tries > 400:
            raise RuntimeError(f"{robot_kind}/{collision}: no clear configurations found")
        q0 = r.sample(1, generator=int(rng.integers(1 << 30)))[0].numpy()
        b0 = _base_poses(1, rng)[0] if r.floating else None
        i = len(keep_q)
        world = {"none": None, "self": None, "world": worlds[0], "world_per_row": worlds[i % 2]}[collision]
        if path_w:
            q1 = r.sample(1, generator=int(rng.integers(1 << 30)))[0].numpy()
            t = np.linspace(0, 1, path_w)[:, None]
            qs = q0 + 0.08 * t * (q1 - q0)
            bs = None if b0 is None else np.repeat(b0[None], path_w, 0)
        else:
            qs, bs = q0[None], None if b0 is None else b0[None]
        if any(J.collides(r.joint_names, qs[k], None if bs is None else bs[k], world, self_col)
               for k in range(len(qs))):
            continue
        keep_q.append(qs)
        keep_b.append(bs)
        keep_w.append(world)
    q = np.stack(keep_q)  # (n, W, dof)
    base = None if not r.floating else np.stack(keep_b)
    T = np.stack([np.stack([J.poses(r.joint_names, q[i, k], None if base is None else base[i, k])
                            for k in range(q.shape[1])]) for i in range(n)])  # (n, W, F, 4, 4)
    targets = _kind_targets(T.reshape(-1, *T.shape[2:]), kinds, rng).reshape(T.shape)
    if not path_w:
        q, targets = q[:, 0], targets[:, 0]
        base = None if base is None else base[:, 0]
    row_worlds = None if collision in ("none", "self") else keep_w
    return Problem(robot_kind, kind, collision, kinds, q, base, targets, row_worlds, self_col,
                   shared_world=worlds[0] if collision == "world" else None)


def tasks_of(p: Problem, targets, robot, with_targets: bool = True) -> list:
    """The task list: a frame task per frame (``targets`` (N, [W,] F, 4, 4) as given: array or tensor),
    then the collision tasks."""
    out = []
    for f, (name, k) in enumerate(zip(frame_names(robot), p.kinds)):
        T = targets[..., f, :, :] if with_targets else None
        if k == "pose":
            out.append(Pose(name, T))
        elif k == "position":
            out.append(Position(name, T))
        elif k == "free_axis":
            out.append(FreeAxis(name, T, axis="z"))
        else:
            out.append(Bounds(name, T, pos_bounds=(BOX_LO, BOX_HI)))
    if p.self_collision:
        out.append(SelfCollision())
    if p.collision == "world":
        out.append(Obstacles(p.shared_world))
    elif p.collision == "world_per_row":
        out.append(Obstacles(list(p.worlds)))
    return out


# ----- the entry points -------------------------------------------------------------------------------
@dataclass
class Outcome:
    status: str            # works | refused | error
    rows: int = 0
    verified: int = 0      # claimed successes the reference confirms
    claimed: int = 0
    false_claims: int = 0
    message: str = ""
    seconds: float = 0.0
    notes: list = field(default_factory=list)

    @property
    def rate(self) -> float:
        return self.verified / self.rows if self.rows else 0.0


def _np(x):
    return None if x is None else (x.detach().double().cpu().numpy() if isinstance(x, torch.Tensor)
                                   else np.asarray(x, np.float64))


def _judge_rows(p: Problem, J: Judge, joint_names, q, base, success, targets, worlds) -> tuple[int, int, int]:
    """(claimed, verified, false claims) over the rows, against ``targets``: those the entry point was
    handed (a float32 robot's: the float64 targets rounded to float32, what batchik was asked to reach)."""
    claimed = verified = false = 0
    for i in range(len(q)):
        if not bool(success[i]):
            continue
        claimed += 1
        ok = J.ok(p.kinds, joint_names, q[i], None if base is None else base[i], targets[i],
                  worlds[i] if worlds is not None else None, p.self_collision)
        verified += ok
        false += not ok
    return claimed, verified, false


def run_solve(p, robot, J, seeds, differentiable=False):
    targets = torch.as_tensor(p.targets, dtype=robot.dtype)
    if differentiable:
        targets = targets.clone().requires_grad_(True)
    res = batchik.solve(robot, tasks_of(p, targets, robot), generator=0, seeds_per_target=seeds,
                        differentiable=differentiable)
    out = Outcome("works", rows=len(p.q))
    out.claimed, out.verified, out.false_claims = _judge_rows(
        p, J, res.joint_names or robot.joint_names, _np(res.q), _np(res.base_pose), _np(res.success).astype(bool),
        _np(targets), p.worlds)
    if differentiable:
        loss = res.q.sum() + (res.base_pose.sum() if res.base_pose is not None and res.base_pose.requires_grad else 0)
        loss.backward()
        g = targets.grad
        if g is None or not torch.isfinite(g).all():
            out.status = "error"
            out.message = f"backward: the targets' gradient is {'missing' if g is None else 'not finite'}"
        elif res.success.any() and not (g.abs().sum() > 0):
            out.notes.append("zero gradient")
    return out


def run_path(p, robot, J, seeds):
    targets = torch.as_tensor(p.targets, dtype=robot.dtype)  # (K, W, F, 4, 4)
    res = batchik.solve_path(robot, tasks_of(p, targets, robot), generator=0, seeds_per_target=seeds)
    K, W = p.q.shape[:2]
    q = _np(res.q).reshape(K * W, -1)
    base = None if res.base_pose is None else _np(res.base_pose).reshape(K * W, 7)
    worlds = None if p.worlds is None else [p.worlds[k] for k in range(K) for _ in range(W)]
    out = Outcome("works", rows=K * W)
    out.claimed, out.verified, out.false_claims = _judge_rows(
        p, J, getattr(res, "joint_names", None) or robot.joint_names, q, base,
        _np(res.success).reshape(-1).astype(bool), _np(targets).reshape(K * W, *p.targets.shape[2:]), worlds)
    return out


def run_track(p, robot, J, seeds):
    # Each robot starts near its target's configuration (joints +-0.03 rad, base +-1 cm), at a start the
    # reference finds clear too (drawn again, up to 20 times, where it is not): tracking from inside an
    # obstacle is another problem than reaching a clear target.
    g = np.random.default_rng(7)
    lo, hi = np.array(robot.lower64), np.array(robot.upper64)
    q0, b0 = p.q.copy(), None if p.base_pose is None else p.base_pose.copy()
    for i in range(len(p.q)):
        for _ in range(20):
            qi = np.clip(p.q[i] + g.uniform(-0.03, 0.03, p.q.shape[1:]), lo, hi)
            bi = None if b0 is None else np.concatenate([p.base_pose[i, :3] + g.uniform(-0.01, 0.01, 3),
                                                          p.base_pose[i, 3:]])
            if not J.collides(robot.joint_names, qi, bi, p.worlds[i] if p.worlds is not None else p.shared_world,
                              p.self_collision):
                break
        q0[i] = qi
        if b0 is not None:
            b0[i] = bi
    kw = {} if b0 is None else {"base_pose": torch.as_tensor(b0, dtype=robot.dtype)}
    targets = torch.as_tensor(p.targets, dtype=robot.dtype)
    res = batchik.velocity.track(robot, torch.as_tensor(q0, dtype=robot.dtype), tasks_of(p, targets, robot),
                                 max_steps=100, **kw)
    ok = _np(res.converged).astype(bool)
    if res.collision_free is not None:
        ok &= _np(res.collision_free).astype(bool)
    out = Outcome("works", rows=len(p.q))
    out.claimed, out.verified, out.false_claims = _judge_rows(
        p, J, robot.joint_names, _np(res.q), _np(res.base_pose), ok, _np(targets), p.worlds)
    return out


def run_distinct(p, robot, J, seeds):
    targets = torch.as_tensor(p.targets, dtype=robot.dtype)
    tasks = tasks_of(p, targets, robot)
    res = batchik.solve(robot, tasks, generator=0, seeds_per_target=seeds, stop_when_solved=False)
    d = batchik.distinct_solutions(robot, tasks, res)
    idx = np.asarray(d.target_index)
    worlds = None if p.worlds is None else [p.worlds[i] for i in idx]
    claimed, verified, false = _judge_rows(p, J, res.joint_names or robot.joint_names, np.asarray(d.q),
                                           None if d.base_pose is None else np.asarray(d.base_pose),
                                           np.asarray(d.success, bool), p.targets[idx], worlds)
    out = Outcome("works", rows=len(p.q), claimed=claimed, false_claims=false)
    # a target counts as solved once one of its solutions is confirmed
    solved = set()
    for r_, i in enumerate(idx):
        if d.success[r_] and i not in solved:
            b = None if d.base_pose is None else np.asarray(d.base_pose)[r_]
            if J.ok(p.kinds, res.joint_names or robot.joint_names, np.asarray(d.q)[r_], b, p.targets[i],
                    None if worlds is None else worlds[r_], p.self_collision):
                solved.add(int(i))
    out.verified = len(solved)
    return out


def run_dataset(p, robot, J, seeds, tmp: Path):
    name, locked = ROBOTS[p.robot_kind]
    out_dir = tmp / "ds"
    tasks = tasks_of(p, None, robot, with_targets=False)
    info = batchik.generate_dataset(name, len(p.q), out_dir, tasks=tasks, seed=0, shard_size=len(p.q),
                                    batch_size=len(p.q), seeds_per_target=seeds, workers=1, progress="none",
                                    dtype=robot.dtype, locked=locked)
    report = batchik.verify_dataset(out_dir)
    rows = batchik.read_dataset(out_dir, format="numpy")
    st = info.settings
    targets = as_matrices(np.asarray(rows["target"], np.float64))
    if targets.ndim == 3:
        targets = targets[:, None]
    order = [list(st.frames or [st.ee]).index(f) for f in frame_names(robot)]
    targets = targets[:, order]
    worlds = None
    if p.collision == "world":
        worlds = [p.shared_world] * len(targets)
    elif p.collision == "world_per_row":  # target i in row i of the task list's per-row world
        worlds = [p.worlds[int(t)] for t in rows["target_index"]]
    base = rows.get("base_pose")
    out = Outcome("works", rows=len(p.q))
    out.claimed, out.verified, out.false_claims = _judge_rows(
        p, J, list(st.joint_names), np.asarray(rows["q"], np.float64), base, np.asarray(rows["success"], bool),
        targets, worlds)
    if not report.ok:
        out.notes.append("verify_dataset: " + "; ".join(report.lines()[:3]))
    return out


def run_cli(p, robot, J, seeds, tmp: Path):
    from batchik import cli

    name, locked = ROBOTS[p.robot_kind]
    entries = []
    for f, (frame, k) in enumerate(zip(frame_names(robot), p.kinds)):
        np.save(tmp / f"T{f}.npy", p.targets[:, f])
        e = {"kind": k, "frame": frame, "targets": f"T{f}.npy"}
        if k == "free_axis":
            e["axis"] = "z"
        if k == "bounds":
            e["pos_bounds"] = [list(BOX_LO), list(BOX_HI)]
        entries.append(e)
    if p.self_collision:
        entries.append({"kind": "self_collision"})
    if p.collision == "world":
        entries.append({"kind": "obstacles", "world": p.shared_world})
    elif p.collision == "world_per_row":
        entries.append({"kind": "obstacles", "world": list(p.worlds)})
    (tmp / "P.json").write_text(json.dumps({"tasks": entries, "settings": {"seeds_per_target": seeds}}))
    argv = ["solve", "--robot", name, "--problem", str(tmp / "P.json"), "--out", str(tmp / "S.npz"),
            "--dtype", str(robot.dtype).replace("torch.", ""), "--seed", "0"]
    for j, v in (locked or {}).items():
        argv += ["--lock", f"{j}={v}"]
    err, outs = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(outs):
        rc = cli.main(argv)
    if rc == 2:
        return Outcome("refused", message=err.getvalue().strip().splitlines()[-1] if err.getvalue().strip() else "")
    if rc != 0:
        return Outcome("error", message=f"exit {rc}: {err.getvalue().strip()[-300:]}")
    S = np.load(tmp / "S.npz")
    out = Outcome("works", rows=len(p.q))
    base = S["base_pose"] if "base_pose" in S.files else None
    out.claimed, out.verified, out.false_claims = _judge_rows(
        p, J, [str(n) for n in S["joint_names"]], S["q"].astype(np.float64), base, S["success"].astype(bool),
        p.targets, p.worlds)
    return out


def run_case(robot_kind: str, kind: str, collision: str, entry: str, dtype: str, n: int = 8, seeds: int = 4,
             seed: int = 0) -> Outcome:
    """One combination: works (judged), refused (InputError / exit 2: its message) or error."""
    t0 = time.perf_counter()
    try:
        robot = load(robot_kind, dtype)
        J = judge(robot_kind)
        path_w = 3 if entry == "solve_path" else 0
        p = make_problem(robot_kind, kind, collision, max(2, n // 2) if path_w else n, seed=seed, path_w=path_w)
    except Exception as exc:  # the benchmark's own set-up: not batchik's answer
        return Outcome("error", message=f"set-up: {_summary(exc)}", seconds=time.perf_counter() - t0)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with tempfile.TemporaryDirectory(prefix="batchik-composition-") as tmp:
                if entry == "solve":
                    out = run_solve(p, robot, J, seeds)
                elif entry == "differentiable":
                    out = run_solve(p, robot, J, seeds, differentiable=True)
                elif entry == "solve_path":
                    out = run_path(p, robot, J, seeds)
                elif entry == "track":
                    out = run_track(p, robot, J, seeds)
                elif entry == "dataset":
                    out = run_dataset(p, robot, J, seeds, Path(tmp))
                elif entry == "distinct":
                    out = run_distinct(p, robot, J, seeds)
                elif entry == "cli":
                    out = run_cli(p, robot, J, seeds, Path(tmp))
                else:
                    raise ValueError(entry)
    except (InputError, InputTypeError) as exc:
        out = Outcome("refused", message=f"{type(exc).__name__}: {exc}")
    except Exception as exc:
        out = Outcome("error", message=_summary(exc))
    out.seconds = time.perf_counter() - t0
    return out


def _summary(exc: BaseException) -> str:
    frames = traceback.extract_tb(exc.__traceback__)[-2:]
    where = " <- ".join(f"{Path(f.filename).name}:{f.lineno} {f.name}" for f in reversed(frames))
    return f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''} [{where}]"


# ----- the matrix -------------------------------------------------------------------------------------
def combinations(robots=ROBOTS, kinds=KINDS, collisions=COLLISIONS, entries=ENTRIES, dtypes=DTYPES):
    for rk in robots:
        for k in kinds:
            if not applicable(rk, k):
                continue
            for c in collisions:
                for e in entries:
                    for d in dtypes:
                        yield rk, k, c, e, d


def _table(results: list[dict]) -> list[str]:
    lines = ["| entry point | combinations | works | >= 90 % | refused | errors | false claims |",
             "|---|---|---|---|---|---|---|"]
    for e in ENTRIES:
        rows = [r for r in results if r["entry"] == e]
        if not rows:
            continue
        works = [r for r in rows if r["status"] == "works"]
        lines.append(f"| {e} | {len(rows)} | {len(works)} | {sum(r['rate'] >= 0.9 for r in works)} | "
                     f"{sum(r['status'] == 'refused' for r in rows)} | {sum(r['status'] == 'error' for r in rows)} | "
                     f"{sum(r['false_claims'] for r in rows)} |")
    return lines


def _grouped(results: list[dict], status: str) -> list[str]:
    groups: dict[str, list[str]] = {}
    for r in results:
        if r["status"] == status:
            msg = r["message"]
            groups.setdefault(msg, []).append(f"{r['robot']}/{r['kind']}/{r['collision']}/{r['entry']}/{r['dtype']}")
    out = []
    for msg, cases in sorted(groups.items(), key=lambda kv: -len(kv[1])):
        out.append(f"- ({len(cases)}) {msg}")
        out.append(f"    {', '.join(cases[:12])}{' ...' if len(cases) > 12 else ''}")
    return out


def report(results: list[dict], seconds: float, n: int, seeds: int) -> str:
    low = [r for r in results if r["status"] == "works" and r["rate"] < 0.9]
    false = [r for r in results if r["false_claims"]]
    lines = [f"# Composition matrix ({len(results)} combinations, {n} targets x {seeds} seeds, "
             f"{seconds / 60:.1f} min on {os.cpu_count()} cores)", "", *_table(results), "",
             "## Refused (grouped by message)", *(_grouped(results, "refused") or ["(none)"]), "",
             "## Errors (grouped by message)", *(_grouped(results, "error") or ["(none)"]), "",
             "## Working but under 90 %", *([f"- {r['robot']}/{r['kind']}/{r['collision']}/{r['entry']}/{r['dtype']}: "
                                            f"{100 * r['rate']:.0f} % ({r['verified']}/{r['rows']})"
                                            for r in low] or ["(none)"]), "",
             "## False claims", *([f"- {r['robot']}/{r['kind']}/{r['collision']}/{r['entry']}/{r['dtype']}: "
                                   f"{r['false_claims']} of {r['claimed']}" for r in false] or ["(none)"])]
    notes = [r for r in results if r["notes"]]
    if notes:
        lines += ["", "## Notes", *[f"- {r['robot']}/{r['kind']}/{r['collision']}/{r['entry']}/{r['dtype']}: "
                                    f"{'; '.join(r['notes'])}" for r in notes]]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=8)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--robots", nargs="+", default=list(ROBOTS), choices=list(ROBOTS))
    ap.add_argument("--kinds", nargs="+", default=list(KINDS), choices=list(KINDS))
    ap.add_argument("--collisions", nargs="+", default=list(COLLISIONS), choices=list(COLLISIONS))
    ap.add_argument("--entries", nargs="+", default=list(ENTRIES), choices=list(ENTRIES))
    ap.add_argument("--dtypes", nargs="+", default=list(DTYPES), choices=list(DTYPES))
    ap.add_argument("--out", type=Path, default=HERE / "out")
    ap.add_argument("--name", default="composition")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    t0 = time.perf_counter()
    for rk, k, c, e, d in combinations(args.robots, args.kinds, args.collisions, args.entries, args.dtypes):
        o = run_case(rk, k, c, e, d, n=args.targets, seeds=args.seeds)
        row = {"robot": rk, "kind": k, "collision": c, "entry": e, "dtype": d, "status": o.status, "rows": o.rows,
               "claimed": o.claimed, "verified": o.verified, "rate": o.rate, "false_claims": o.false_claims,
               "message": o.message, "seconds": round(o.seconds, 2), "notes": o.notes}
        results.append(row)
        shown = (f"{100 * o.rate:5.1f}% false {o.false_claims}" if o.status == "works" else o.message[:110])
        print(f"{rk:12} {k:9} {c:13} {e:14} {d:7} {o.status:7} {o.seconds:6.1f}s  {shown}", flush=True)
        (args.out / f"{args.name}.json").write_text(json.dumps(results, indent=1))
    seconds = time.perf_counter() - t0
    text = report(results, seconds, args.targets, args.seeds)
    (args.out / f"{args.name}.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
