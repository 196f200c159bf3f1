"""The CPU peer of the whole-body benchmark (issue 11): a per-target Pinocchio damped-least-squares loop
on several frames of a kinematic tree, fixed or floating base, and the float64 Pinocchio judge and
target generator that the benchmark shares with it. No batchik import: this is what a Pinocchio user
writes on their own.

    model  = tree_model(urdf, floating=True)                 # free-flyer root when floating
    joints = path_joints(model, frames)                      # the movable joints on the root->frame paths
    q_true, T = reachable_tree_targets(model, frames, joints, n, seed=0)   # T (n, F, 4, 4)
    one = pin_dls_tree(model, frames, joints)
    q, ok, iters = one(T[0], np.random.default_rng(0))       # q (nq,) in Pinocchio's layout
    pos_err, rot_err = judge_tree(model, frames, q[None], T[:1])

Configurations are Pinocchio ``q`` vectors (nq,): a free-flyer is [x, y, z, qx, qy, qz, qw] first, a
continuous joint takes two entries (cos, sin); joints not in ``joint_names`` stay at ``pin.neutral``.

Smoke run (100 reachable targets per robot, seed 0):  python benchmarks/wholebody_peer.py [--n 100] [--stall 50]

Smoke run, 2026-12-15, Xeon 2 vCPU (shared), pinocchio 4.1.0, one thread, 100 targets (seed 0), starts
from default_rng(0); success judged at 1e-5 m / 1e-4 rad (position only: allegro) inside the limits:

    robot    columns x rows   stall=None (default)                 stall=50
    talos    34 x 24          98%   20.7 targets/s  median 218 it   99%   51.0 targets/s  median 186 it
    baxter   14 x 12          93%   43.9 targets/s  median 294 it   90%  105.0 targets/s  median 158 it
    allegro  16 x 12 (pos)    99%  271.8 targets/s  median   9 it   99%  614.3 targets/s  median   9 it
    g1       35 x 24          98%   13.1 targets/s  median 728 it   95%   33.6 targets/s  median 367 it

(iterations: over all tries of a target; about 75-85 us an iteration on the floating humanoids.)
"""

from __future__ import annotations

import math
import os
import sys
import time

import numpy as np
import pinocchio as pin

def _erd_root() -> str:
    """example-robot-data/robots of the cmeel prefix Pinocchio is installed in (or sys.prefix's)."""
    here = os.path.dirname(os.path.abspath(pin.__file__))
    while os.path.basename(here) != "cmeel.prefix" and os.path.dirname(here) != here:
        here = os.path.dirname(here)
    if os.path.basename(here) != "cmeel.prefix":
        here = os.path.join(sys.prefix, "lib", f"python{sys.version_info[0]}.{sys.version_info[1]}", "site-packages",
                            "cmeel.prefix")
    return os.path.join(here, "share", "example-robot-data", "robots")


ERD = _erd_root()


def erd_path(rel: str) -> str:
    """A file of example-robot-data (installed with Pinocchio's cmeel wheels)."""
    p = os.path.join(ERD, rel)
    if not os.path.exists(p):
        raise FileNotFoundError(f"example-robot-data file {rel!r} not found under {ERD}")
    return p


# The benchmark robots: URDF (relative to example-robot-data/robots), floating base, frames, position only.
ROBOTS = {
    "talos": ("talos_data/robots/talos_reduced.urdf", True,
              ["gripper_left_base_link", "gripper_right_base_link", "left_sole_link", "right_sole_link"], False),
    "baxter": ("baxter_description/urdf/baxter.urdf", False, ["left_gripper", "right_gripper"], False),
    "allegro": ("allegro_hand_description/urdf/allegro_right_hand.urdf", False,
                ["link_3.0_tip", "link_7.0_tip", "link_11.0_tip", "link_15.0_tip"], True),
    "g1": ("g1_description/urdf/g1_29dof_rev_1_0.urdf", True,
           ["left_rubber_hand", "right_rubber_hand", "left_ankle_roll_link", "right_ankle_roll_link"], False),
}


# --------------------------------------------------------------------------------------------
# model, joints
# --------------------------------------------------------------------------------------------
def tree_model(urdf_path: str, floating: bool) -> pin.Model:
    """Pinocchio model of the URDF; a free-flyer root joint (named ``root_joint``) when ``floating``.
    Mimic joints are not coupled (``mimic=False``, Pinocchio's default): each is its own joint."""
    if floating:
        return pin.buildModelFromUrdf(str(urdf_path), pin.JointModelFreeFlyer())
    return pin.buildModelFromUrdf(str(urdf_path))


def _is_free_flyer(model: pin.Model, jid: int) -> bool:
    return model.joints[jid].shortname() == "JointModelFreeFlyer"


def _is_continuous(model: pin.Model, jid: int) -> bool:
    j = model.joints[jid]
    return j.nq == 2 and j.nv == 1  # JointModelRUBX/Y/Z, RevoluteUnboundedUnaligned: (cos, sin)


def frame_ids(model: pin.Model, frames: list[str]) -> list[int]:
    out = []
    for name in frames:
        if not model.existFrame(name):
            raise KeyError(f"frame {name!r} not in the model")
        out.append(model.getFrameId(name))
    return out


def path_joints(model: pin.Model, frames: list[str]) -> list[str]:
    """The movable joints on the root->frame paths (model.supports of each frame's parent joint), a
    shared trunk once, in the order of the frames then root to tip; the universe and a free-flyer
    root are left out (the free-flyer is always solved for in a floating model)."""
    seen, out = set(), []
    for fid in frame_ids(model, frames):
        for jid in model.supports[model.frames[fid].parentJoint]:
            if jid == 0 or jid in seen or _is_free_flyer(model, jid) or model.joints[jid].nv == 0:
                continue
            seen.add(jid)
            out.append(model.names[jid])
    return out


class _Layout:
    """Index arrays of the named joints in q / v, their limits, the kept velocity columns."""

    def __init__(self, model: pin.Model, joint_names: list[str]):
        self.model = model
        jids = []
        for n in joint_names:
            if not model.existJointName(n):
                raise KeyError(f"joint {n!r} not in the model")
            jid = model.getJointId(n)
            if _is_free_flyer(model, jid):
                raise ValueError(f"joint {n!r} is the free-flyer: it is always solved for in a floating model")
            if model.joints[jid].nv != 1 or model.joints[jid].nq not in (1, 2):
                raise ValueError(f"joint {n!r} ({model.joints[jid].shortname()}): only 1-dof joints are handled")
            jids.append(jid)
        self.ff = [j for j in range(1, model.njoints) if _is_free_flyer(model, j)]
        if self.ff and (self.ff != [1] or model.joints[1].idx_q != 0):
            raise ValueError("a free-flyer is handled only as the root joint")
        self.floating = bool(self.ff)
        bounded = [j for j in jids if model.joints[j].nq == 1]
        cont = [j for j in jids if model.joints[j].nq == 2]
        self.q_bounded = np.array([model.joints[j].idx_q for j in bounded], dtype=np.intp)
        self.lo = model.lowerPositionLimit[self.q_bounded].copy()
        self.hi = model.upperPositionLimit[self.q_bounded].copy()
        if not (np.all(np.isfinite(self.lo)) and np.all(np.isfinite(self.hi)) and np.all(self.lo <= self.hi)):
            raise ValueError("a bounded joint without finite limits in the URDF")
        self.q_cont = np.array([model.joints[j].idx_q for j in cont], dtype=np.intp)  # cos at i, sin at i + 1
        v = [model.joints[j].idx_v for j in jids]
        self.cols = np.array(([0, 1, 2, 3, 4, 5] if self.floating else []) + v, dtype=np.intp)  # kept columns
        self.neutral = pin.neutral(model)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """Neutral q with the named joints uniform in their limits (continuous: angle in [-pi, pi])."""
        q = self.neutral.copy()
        q[self.q_bounded] = rng.uniform(self.lo, self.hi)
        if len(self.q_cont):
            a = rng.uniform(-math.pi, math.pi, len(self.q_cont))
            q[self.q_cont], q[self.q_cont + 1] = np.cos(a), np.sin(a)
        return q


# --------------------------------------------------------------------------------------------
# the peer
# --------------------------------------------------------------------------------------------
def pin_dls_tree(model: pin.Model, frames: list[str], joint_names: list[str], tries: int = 10, it_max: int = 500,
                 eps: float = 1e-6, damp: float = 1e-6, rot_weight: float = 1.0, pos_tol: float = 1e-5,
                 rot_tol: float = 1e-4, seed_base=None, stall: int | None = None):
    """Per-target multi-frame Pinocchio DLS: ``one(targets (F, 4, 4) float64, rng) -> (q (nq,), ok, iters)``.

    Each try starts from the named joints uniform in their limits (``rng``, a numpy Generator), the other
    joints at pin.neutral (their velocity columns dropped) and, floating, the free-flyer at the mean of the
    target positions with identity orientation (``seed_base``: a fixed (7,) free-flyer start instead).
    One iteration: computeJointJacobians + updateFramePlacements; per frame the error
    e_f = log6(oMt^-1 oMf) with J_f = Jlog6(oMt^-1 oMf) . J_LOCAL (rotation rows times ``rot_weight``), or,
    rot_weight = 0, e_f = p_f - p_t with J_f = J_LOCAL_WORLD_ALIGNED[:3]; the stacked e, J over the kept
    columns (free-flyer's 6 included); dv = -J^T (J J^T + damp I)^-1 e; q = pin.integrate(q, dv) (the
    free-flyer by the SE(3) exponential, its quaternion renormalised); the named bounded joints clipped to
    the URDF limits. A try succeeds when every frame has |p - p_t| < pos_tol and |log3(R_t^T R)| < rot_tol
    (rotation not checked when rot_weight = 0); it ends after ``it_max`` iterations or when the step
    actually taken (after clipping) is below ``eps`` in norm (stuck on the limits or in a local minimum),
    and, with ``stall`` = k (bench_ik's pin_dls uses 50; default None = off), when the best |e| of the try
    has not halved in k iterations. ``iters``: iterations over all tries. ``ok`` False returns the last
    try's q.

    Measured on 100 reachable targets (seed 0), stall=50 against None: 2.3-2.7x the targets/s (fewer
    iterations spent creeping along a joint limit, where the clipped full step shrinks the error by ~1%
    an iteration) for -3..+1 points of success (the module docstring has the numbers).
    """
    lay = _Layout(model, joint_names)
    data = model.createData()
    fids = frame_ids(model, frames)
    F, nv = len(fids), model.nv
    pos_only = rot_weight == 0
    r = 3 if pos_only else 6
    cols, qb, lo, hi = lay.cols, lay.q_bounded, lay.lo, lay.hi
    damp_eye = damp * np.eye(r * F)
    w = np.ones(6)
    w[3:] = rot_weight
    e = np.empty(r * F)
    J = np.empty((r * F, len(cols)))
    pos_e = np.empty(F)
    rot_e = np.zeros(F)
    dv = np.zeros(nv)
    LOCAL, LWA = pin.ReferenceFrame.LOCAL, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    oMf = data.oMf
    seed_base = None if seed_base is None else np.asarray(seed_base, dtype=float).copy()
    if seed_base is not None and (not lay.floating or seed_base.shape != (7,)):
        raise ValueError("seed_base: a (7,) free-flyer start, floating models only")

    def one(targets: np.ndarray, rng: np.random.Generator):
        targets = np.asarray(targets, dtype=float)
        if targets.shape != (F, 4, 4):
            raise ValueError(f"targets: expected ({F}, 4, 4), got {targets.shape}")
        oMt = [pin.SE3(T) for T in targets]
        p_t = targets[:, :3, 3]
        base0 = None
        if lay.floating:
            base0 = seed_base if seed_base is not None else np.r_[p_t.mean(0), 0.0, 0.0, 0.0, 1.0]
        iters = 0
        q = lay.neutral
        for _ in range(tries):
            q = lay.sample(rng)
            if base0 is not None:
                q[:7] = base0
            best, best_it = math.inf, 0
            for it in range(it_max):
                pin.computeJointJacobians(model, data, q)
                pin.updateFramePlacements(model, data)
                iters += 1
                if pos_only:
                    for k, fid in enumerate(fids):
                        d = oMf[fid].translation - p_t[k]
                        e[3 * k:3 * k + 3] = d
                        pos_e[k] = math.sqrt(d @ d)
                        J[3 * k:3 * k + 3] = pin.getFrameJacobian(model, data, fid, LWA)[:3, cols]
                    done = np.all(pos_e < pos_tol)
                else:
                    for k, fid in enumerate(fids):
                        dM = oMt[k].actInv(oMf[fid])
                        err = pin.log6(dM).vector
                        t = dM.translation  # R_t^T (p - p_t): same norm as p - p_t
                        pos_e[k] = math.sqrt(t @ t)
                        rot_e[k] = math.sqrt(err[3:] @ err[3:])  # = |log3(R_t^T R)|
                        e[6 * k:6 * k + 6] = w * err
                        Jf = pin.getFrameJacobian(model, data, fid, LOCAL)[:, cols]
                        J[6 * k:6 * k + 6] = w[:, None] * (pin.Jlog6(dM) @ Jf)
                    done = np.all(pos_e < pos_tol) and np.all(rot_e < rot_tol)
                if done:
                    return q, True, iters
                if stall is not None:
                    en = math.sqrt(e @ e)
                    if en < 0.5 * best:
                        best, best_it = en, it
                    elif it - best_it > stall:
                        break
                dv[cols] = -J.T @ np.linalg.solve(J @ J.T + damp_eye, e)
                q_new = pin.integrate(model, q, dv)
                q_new[qb] = np.clip(q_new[qb], lo, hi)
                step = pin.difference(model, q, q_new)
                q = q_new
                if math.sqrt(step @ step) < eps:
                    break
        return q, False, iters

    return one


# --------------------------------------------------------------------------------------------
# judge, targets
# --------------------------------------------------------------------------------------------
def judge_tree(model: pin.Model, frames: list[str], q_pin: np.ndarray, targets: np.ndarray):
    """Float64 Pinocchio FK of q_pin (N, nq): pos_err (N, F) = |p - p_t| (m), rot_err (N, F) =
    |log3(R_t^T R)| (rad). A free-flyer quaternion is normalised before FK (an un-normalised one is a
    scaled rotation to Pinocchio)."""
    q_pin = np.asarray(q_pin, dtype=float)
    targets = np.asarray(targets, dtype=float)
    fids = frame_ids(model, frames)
    N, F = len(q_pin), len(fids)
    if targets.shape != (N, F, 4, 4):
        raise ValueError(f"targets: expected ({N}, {F}, 4, 4), got {targets.shape}")
    floating = model.njoints > 1 and _is_free_flyer(model, 1)
    data = model.createData()
    pos = np.empty((N, F))
    rot = np.empty((N, F))
    for b in range(N):
        q = q_pin[b].copy()
        if floating:
            q[3:7] /= np.linalg.norm(q[3:7])
        pin.framesForwardKinematics(model, data, q)
        for k, fid in enumerate(fids):
            M = data.oMf[fid]
            R_t, p_t = targets[b, k, :3, :3], targets[b, k, :3, 3]
            pos[b, k] = np.linalg.norm(M.translation - p_t)
            rot[b, k] = np.linalg.norm(pin.log3(R_t.T @ M.rotation))
    return pos, rot


def within_limits_tree(model: pin.Model, joint_names: list[str], q_pin: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """(N,) bool: the named bounded joints of q_pin (N, nq) inside the URDF limits (+- tol)."""
    lay = _Layout(model, joint_names)
    q = np.asarray(q_pin, dtype=float)[:, lay.q_bounded]
    return np.all((q >= lay.lo - tol) & (q <= lay.hi + tol), axis=1)


def random_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 4) unit quaternions [x, y, z, w] (Pinocchio's order), uniform on SO(3) (normalised 4-d normals)."""
    g = rng.standard_normal((n, 4))
    return g / np.linalg.norm(g, axis=1, keepdims=True)


TARGET_STREAM = 11  # issue 11


def reachable_tree_targets(model: pin.Model, frames: list[str], joint_names: list[str], n: int, seed: int = 0):
    """(q_pin (n, nq), targets (n, F, 4, 4)): the named joints uniform in their limits (continuous:
    angle uniform in [-pi, pi]), the others at pin.neutral, a free-flyer at a position uniform in
    [-0.5, 0.5]^3 with a uniformly random orientation; targets = float64 FK of the frames.

    The draws come from ``np.random.default_rng([seed, TARGET_STREAM])``, not ``default_rng(seed)``: a
    solver whose random starts come from ``default_rng(0)`` would otherwise start its first try on the
    answer of every target (same stream, same draws)."""
    rng = np.random.default_rng([seed, TARGET_STREAM])
    lay = _Layout(model, joint_names)
    fids = frame_ids(model, frames)
    data = model.createData()
    q_all = np.empty((n, model.nq))
    T = np.empty((n, len(fids), 4, 4))
    for b in range(n):
        q = lay.sample(rng)
        if lay.floating:
            q[:3] = rng.uniform(-0.5, 0.5, 3)
            q[3:7] = random_quaternions(rng, 1)[0]
        q_all[b] = q
        pin.framesForwardKinematics(model, data, q)
        for k, fid in enumerate(fids):
            T[b, k] = data.oMf[fid].homogeneous
    return q_all, T


def robot_setup(name: str):
    """(model, frames, joint_names, rot_weight) of a ROBOTS entry."""
    rel, floating, frames, pos_only = ROBOTS[name]
    model = tree_model(erd_path(rel), floating)
    return model, frames, path_joints(model, frames), 0.0 if pos_only else 1.0


# --------------------------------------------------------------------------------------------
# smoke run
# --------------------------------------------------------------------------------------------
def _smoke(argv: list[str]) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="smoke run of the whole-body Pinocchio DLS peer")
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--robots", default=",".join(ROBOTS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stall", type=int, default=None, help="pin_dls_tree(stall=...) (default off)")
    args = ap.parse_args(argv)
    for name in args.robots.split(","):
        model, frames, joints, rw = robot_setup(name)
        q_true, T = reachable_tree_targets(model, frames, joints, args.n, seed=args.seed)
        pe, re = judge_tree(model, frames, q_true, T)
        assert pe.max() < 1e-12 and re.max() < 1e-12, (pe.max(), re.max())  # the generator and the judge agree
        one = pin_dls_tree(model, frames, joints, rot_weight=rw, stall=args.stall)
        rng = np.random.default_rng(0)
        out = np.empty((args.n, model.nq))
        ok = np.zeros(args.n, dtype=bool)
        its = np.zeros(args.n, dtype=int)
        t0 = time.perf_counter()
        for b in range(args.n):
            out[b], ok[b], its[b] = one(T[b], rng)
        wall = time.perf_counter() - t0
        pe, re = judge_tree(model, frames, out, T)
        lim = within_limits_tree(model, joints, out)
        good = (pe < 1e-5).all(1) & lim & ((re < 1e-4).all(1) if rw else True)
        print(f"{name:8s} nq={model.nq:2d} nv={model.nv:2d} kept={len(joints) + (6 if model.nq != model.nv else 0):2d} "
              f"F={len(frames)} {'pos' if rw == 0 else 'pose'}: judged success {100 * good.mean():5.1f}% "
              f"(own {100 * ok.mean():5.1f}%), {args.n / wall:7.1f} targets/s ({wall:.2f} s), "
              f"iterations median {np.median(its):.0f} mean {its.mean():.0f}, "
              f"successes' iterations median {np.median(its[ok]) if ok.any() else float('nan'):.0f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_smoke(sys.argv[1:]))
