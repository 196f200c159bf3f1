"""Benchmark: batchik against other IK solvers, on the same reachable targets, judged the same way.

Solvers ("peers"):
  batchik   batchik.solve(robot, targets, generator=0), default SolveConfig (pos_tol 1e-5 m, rot_tol 1e-4 rad)
  pk        pytorch_kinematics.PseudoInverseIK on robot.chain (float32), num_retries=10, joint_limits given,
            its own defaults otherwise (pos 1e-3 m, rot 1e-2 rad, 50 iterations)
  rtb       roboticstoolbox-python's C++ ETS.ik_LM, one call per target, its defaults
            (ilimit=30, slimit=100, tol=1e-6 on E = 0.5 e^T e, joint_limits=True)
  pin       a Pinocchio damped-least-squares loop per target (the classic Pinocchio IK example on the
            end frame, damping 1e-3, full steps), up to 10 random starts within the limits, 1000
            iterations each (a start is dropped when its error has not halved in 50), clipping to
            the limits, stopping at |log6 error| < 1e-6
Optional (not run unless named in --peers):
  pk_tight  PseudoInverseIK as above with pos_tolerance=1e-5, rot_tolerance=1e-4
  rtb_tight ik_LM as above with tol=1e-12

Targets: q = robot.sample(B, generator=1234) (the float32 robot's draw, uniform in the limits), and
T = FK(q) evaluated in float64 (batchik robot loaded with dtype=float64, equal to Pinocchio's FK to
~1e-15), so every target is exactly reachable.

Timing: each solver runs --repeats (batched) / --loop-repeats (per-target loops) times after an
untimed warm-up; the table shows the fastest run, the JSON every run (the host is shared and noisy).

Judging: every solver's q (B, dof) goes, as float64, through batchik.Oracle(robot).judge at two
tolerances: 1e-3 m / 1e-2 rad (the peers' defaults) and 1e-5 m / 1e-4 rad (batchik's defaults).
Success also needs every joint inside its URDF limits (exactly).

Run:  .venv/bin/python benchmarks/bench_ik.py            (full: panda, ur5 at B = 1000, 10000)
      .venv/bin/python benchmarks/bench_ik.py --quick    (B = 100 smoke run)
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib.metadata as _md
import json
import math
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

import batchik

HERE = Path(__file__).resolve().parent
# Where every benchmark writes by default: untracked (.gitignore). The recorded results the README
# quotes are in benchmarks/results, written only when asked (--out benchmarks/results).
OUT = HERE / "out"
TOLS = {"loose": (1e-3, 1e-2), "tight": (1e-5, 1e-4)}
ALL_PEERS = ("batchik", "pk", "rtb", "pin", "pk_tight", "rtb_tight")
DEFAULT_PEERS = ("batchik", "pk", "rtb", "pin")
LOOP_PEERS = ("rtb", "rtb_tight", "pin")  # one call per target: may be timed on a prefix


def log(*a) -> None:
    print(*a, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------
# environment
# --------------------------------------------------------------------------------------------
def _version(dist: str, module: str | None = None) -> str:
    try:
        return _md.version(dist)
    except _md.PackageNotFoundError:
        pass
    if module:
        try:
            return getattr(__import__(module), "__version__", "?")
        except Exception:
            pass
    return "not installed"


def environment() -> dict:
    cpu = "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        cpu = platform.processor() or "?"
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = os.cpu_count()
    import pinocchio
    import subprocess

    def git(*a):
        try:
            return subprocess.run(["git", *a], cwd=HERE.parent, capture_output=True, text=True, timeout=10).stdout.strip()
        except Exception:
            return "?"

    return {
        "git_commit": git("rev-parse", "--short", "HEAD"),
        "src_dirty": bool(git("status", "--porcelain", "--", "src")),
        "loadavg_start": list(os.getloadavg()),
        "date": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "cpu": cpu,
        "logical_cpus": os.cpu_count(),
        "cpus_usable": affinity,
        "torch_threads": torch.get_num_threads(),
        "platform": platform.platform(),
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "pytorch_kinematics": _version("pytorch-kinematics"),
            "pinocchio": pinocchio.__version__,
            "roboticstoolbox": _version("roboticstoolbox-python"),
            "batchik": batchik.__version__,
            "numpy": np.__version__,
        },
    }


# --------------------------------------------------------------------------------------------
# judging
# --------------------------------------------------------------------------------------------
def judge(oracle: batchik.Oracle, q: np.ndarray, targets: np.ndarray) -> dict:
    q = np.asarray(q, dtype=np.float64)
    out = {}
    for key, (pt, rt) in TOLS.items():
        j = oracle.judge(q, targets, pt, rt)
        out[f"success_{key}"] = float(j.success.mean())
        out[f"failures_{key}"] = int((~j.success).sum())
    # errors and limits do not depend on the tolerances
    out["median_pos_err"] = float(np.median(j.pos_err))
    out["median_rot_err"] = float(np.median(j.rot_err))
    out["p90_pos_err"] = float(np.quantile(j.pos_err, 0.9))
    out["p90_rot_err"] = float(np.quantile(j.rot_err, 0.9))
    out["max_pos_err"] = float(np.max(j.pos_err))
    out["max_rot_err"] = float(np.max(j.rot_err))
    out["within_limits"] = float(j.within_limits.mean())
    lo, hi = oracle.lower, oracle.upper
    viol = np.maximum(lo - q, q - hi).max(-1) if len(q) else np.zeros(0)
    out["max_limit_violation"] = float(max(viol.max(), 0.0)) if len(q) else 0.0
    out["within_limits_slack_1e-6"] = float((viol <= 1e-6).mean())
    for key, (pt, rt) in TOLS.items():  # the same success, limits checked with a 1e-6 slack
        ok = (j.pos_err <= pt) & (j.rot_err <= rt) & (viol <= 1e-6)
        out[f"success_{key}_slack_1e-6"] = float(ok.mean())
    out["nonfinite"] = int((~np.isfinite(q)).any(-1).sum())
    return out


# --------------------------------------------------------------------------------------------
# batchik
# --------------------------------------------------------------------------------------------
def repeat(fn, repeats: int):
    """Run ``fn`` ``repeats`` times (same seeds, same result); its output and every wall time."""
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        walls.append(time.perf_counter() - t0)
    return out, walls


def run_batchik(robot, targets64: np.ndarray, warm: np.ndarray, repeats: int = 1):
    batchik.solve(robot, torch.as_tensor(warm), generator=0)  # warm-up, not timed
    T = torch.as_tensor(targets64)
    res, wall = repeat(lambda: batchik.solve(robot, T, generator=0), repeats)
    extra = {
        "own_success": float(res.success.float().mean()),
        "own_timings": {k: round(v, 4) for k, v in res.timings.items()},
        "config": "SolveConfig() defaults",
    }
    return res.q.double().numpy(), wall, extra


# --------------------------------------------------------------------------------------------
# pytorch-kinematics PseudoInverseIK
# --------------------------------------------------------------------------------------------
def run_pk(robot, targets64: np.ndarray, warm: np.ndarray, tight: bool = False, repeats: int = 1):
    import pytorch_kinematics as pk

    chain = robot.chain
    dtype = chain.dtype
    limits = torch.stack([robot.lower, robot.upper], dim=1).to(dtype)
    kwargs = dict(num_retries=10, joint_limits=limits)
    if tight:
        kwargs.update(pos_tolerance=1e-5, rot_tolerance=1e-4)

    def solve(T: np.ndarray):
        ik = pk.PseudoInverseIK(chain, **kwargs)
        goal = pk.Transform3d(matrix=torch.as_tensor(T, dtype=dtype), dtype=dtype)
        sol = ik.solve(goal)
        return ik, sol

    def solve_and_pick():
        torch.manual_seed(0)  # the retry configs come from torch's global RNG
        ik, sol = solve(targets64)
        # per target: the retry it marks converged with the smallest error, else the smallest error
        score = torch.maximum(sol.err_pos / ik.pos_tolerance, sol.err_rot / ik.rot_tolerance)
        score = torch.where(torch.isfinite(score), score, torch.full_like(score, math.inf))
        score = torch.where(sol.converged, score - 1e9, score)  # converged retries first
        best = score.argmin(dim=1)
        return sol, sol.solutions[torch.arange(len(best)), best]

    torch.manual_seed(0)
    solve(warm)  # warm-up, not timed
    (sol, q), wall = repeat(solve_and_pick, repeats)
    extra = {
        "own_converged_any": float(sol.converged_any.float().mean()),
        "iterations": int(sol.iterations),
        "dtype": str(dtype),
        "config": "num_retries=10, joint_limits, "
        + ("pos_tolerance=1e-5, rot_tolerance=1e-4" if tight else "defaults (pos 1e-3, rot 1e-2, 50 it)"),
    }
    return q.double().numpy(), wall, extra


# --------------------------------------------------------------------------------------------
# roboticstoolbox-python ik_LM
# --------------------------------------------------------------------------------------------
def _sequential(ets):
    """``ets`` with its joints numbered 0, 1, ... in order. On a branch of a larger robot (Tiago's arm
    in its mobile base's URDF) rtb numbers them as in the whole robot (2, 5, 6, ...); its FK takes a
    q of the branch's length anyway, but its C++ ik_LM then iterates on the wrong joints (0% solved,
    residual ~5 from 0.01 rad away)."""
    from roboticstoolbox import ET, ETS

    if [e.jindex for e in ets.joints()] == list(range(ets.n)):
        return ets
    parts, k = [], 0
    for et in ets:
        if et.isjoint:
            new = getattr(ET, et.kind)(flip=et.isflip, qlim=et.qlim, jindex=k)
            if et.offset != 0:
                new.offset = et.offset
            et, k = new, k + 1
        parts.append(et)
    return ETS(parts)


class RTBModel:
    """The rtb ETS from robot.base to robot.ee, built from the same URDF file, with a joint map."""

    def __init__(self, robot):
        import roboticstoolbox as rtb
        from xacrodoc import packages

        # example-robot-data's URDFs name their meshes package://example-robot-data/...: register
        # that package (the folder above robots/) so rtb's xacro pass can resolve them.
        erd = batchik.example_robot_data_dir().parent
        packages.update_package_cache({erd.name: str(erd)})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # Robot.URDF is deprecated, still works
            self.robot_rtb = rtb.Robot.URDF(str(robot.urdf_path))
        self.ets = _sequential(self.robot_rtb.ets(start=robot.base, end=robot.ee))
        # joint names along the path, base to ee, = the order of the ETS's joint ETs
        links = {link.name: link for link in self.robot_rtb.links}
        path, link = [], links[robot.ee]
        while link is not None and link.name != robot.base:
            if link.isjoint:
                path.append(getattr(link, "_joint_name", None) or link.name)
            link = link.parent
        path.reverse()
        joint_ets = list(self.ets.joints())
        if len(joint_ets) != robot.dof or len(path) != robot.dof:
            raise RuntimeError(f"rtb: {len(joint_ets)} joint ETs / {len(path)} path joints for dof {robot.dof}")
        # q_ets[k] = q_batchik[index of name_k], k the joint's place in the ETS (see _sequential)
        self.to_ets = np.array([robot.joint_names.index(name) for name in path], dtype=int)  # q_ets = q_b[self.to_ets]
        self.to_batchik = np.argsort(self.to_ets)  # q_b = q_ets[self.to_batchik]
        self.names_ets = [robot.joint_names[i] for i in self.to_ets]
        self.qlim = self.ets.qlim  # (2, n) in ETS order

    def fk(self, q_b: np.ndarray) -> np.ndarray:
        return self.ets.fkine(q_b[self.to_ets]).A


def check_rtb(robot, model: RTBModel, n: int = 20) -> dict:
    """rtb ETS FK against batchik's FK and Pinocchio's for the same q (joint order by name)."""
    r64 = batchik.load_robot(robot.name, dtype=torch.float64)
    q = r64.sample(n, generator=99)
    T64 = r64.fk(q).numpy()
    T32 = robot.fk(q.to(robot.dtype)).double().numpy()
    Tpin = batchik.Oracle(r64).fk(q.numpy())
    Trtb = np.stack([model.fk(x) for x in q.numpy()])
    lo, hi = np.array(robot.lower64), np.array(robot.upper64)
    return {
        "rtb_vs_batchik_fk_float64_robot": float(np.abs(Trtb - T64).max()),
        "rtb_vs_batchik_fk_default_float32_robot": float(np.abs(Trtb - T32).max()),
        "rtb_vs_pinocchio_fk": float(np.abs(Trtb - Tpin).max()),
        "rtb_qlim_vs_urdf": float(
            max(np.abs(model.qlim[0] - lo[model.to_ets]).max(), np.abs(model.qlim[1] - hi[model.to_ets]).max())
        ),
        "rtb_joint_order": model.names_ets,
    }


def run_rtb(robot, targets64: np.ndarray, warm: np.ndarray, model: RTBModel, tight: bool = False,
            repeats: int = 1):
    rng = np.random.default_rng(0)
    lo, hi = model.qlim[0], model.qlim[1]
    kwargs = dict(ilimit=30, slimit=100, tol=1e-12 if tight else 1e-6, joint_limits=True)
    q0s = rng.uniform(lo, hi, size=(len(targets64), len(lo)))  # first search of each target
    for T in warm:  # warm-up, not timed
        model.ets.ik_LM(T, q0=rng.uniform(lo, hi), **kwargs)
    def loop():
        out = np.empty((len(targets64), robot.dof))
        ok = np.zeros(len(targets64), dtype=bool)
        searches = np.zeros(len(targets64), dtype=int)
        for b in range(len(targets64)):
            sol = model.ets.ik_LM(targets64[b], q0=q0s[b], **kwargs)
            out[b] = np.asarray(sol.q)[model.to_batchik]
            ok[b] = bool(sol.success)
            searches[b] = int(sol.searches)
        return out, ok, searches

    # (ik_LM's later searches draw from its own C++ RNG: repeats may differ; the first run is judged)
    runs, wall = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        runs.append(loop())
        wall.append(time.perf_counter() - t0)
    out, ok, searches = runs[0]
    extra = {
        "own_success": float(ok.mean()),
        "mean_searches": float(searches.mean()),
        "config": f"ilimit=30, slimit=100, tol={kwargs['tol']:g}, joint_limits=True, method='chan', q0 uniform",
    }
    return out, wall, extra


# --------------------------------------------------------------------------------------------
# Pinocchio DLS loop
# --------------------------------------------------------------------------------------------
def pin_dls(robot, oracle: batchik.Oracle, tries: int = 10, it_max: int = 1000, eps: float = 1e-6,
            dt: float = 1.0, damp: float = 1e-3, stall: int = 50):
    """The per-target Pinocchio DLS solver of ``run_pin``: ``one(T (4, 4) float64, rng) -> (q (dof,),
    converged, iterations)``, random starts drawn from ``rng`` (a numpy Generator). Also the peer of
    bench_collision.py.

    err = log6(oMdes^-1 oMf), J = Jlog6(oMdes^-1 oMf) . J_frame(LOCAL), v = -J^T (J J^T + damp I)^-1 err,
    q <- clip(q + dt v) (all the benchmark robots' chain joints are revolute with nq = nv = 1).
    A try ends at |err| < eps, after it_max iterations, or when its best |err| has not halved in
    ``stall`` iterations (stuck on a limit or in a local minimum); then the next random start.
    """
    import pinocchio as pin

    model, data, fid = oracle.model, oracle.data, oracle.ee_id
    if any(t == "continuous" for t in robot.joint_types):
        raise RuntimeError("pin loop: continuous joints are not handled by this benchmark loop")
    idx_q = np.array([model.joints[model.getJointId(n)].idx_q for n in robot.joint_names])
    idx_v = np.array([model.joints[model.getJointId(n)].idx_v for n in robot.joint_names])
    lo, hi = np.array(robot.lower64), np.array(robot.upper64)
    q_ref = pin.neutral(model)
    eye6 = np.eye(6)

    def one(Tb: np.ndarray, rng: np.random.Generator):
        oMdes = oracle.oMbase * pin.SE3(Tb)
        iters = 0
        for _ in range(tries):
            q = rng.uniform(lo, hi)
            qp = q_ref.copy()
            best, best_it = math.inf, 0
            for it in range(it_max):
                qp[idx_q] = q
                pin.computeJointJacobians(model, data, qp)
                dMf = oMdes.actInv(pin.updateFramePlacement(model, data, fid))
                err = pin.log6(dMf).vector
                iters += 1
                e = np.linalg.norm(err)
                if e < eps:
                    return q, True, iters
                if e < 0.5 * best:
                    best, best_it = e, it
                elif it - best_it > stall:
                    break
                J = pin.Jlog6(dMf) @ pin.getFrameJacobian(model, data, fid, pin.LOCAL)[:, idx_v]
                v = -J.T @ np.linalg.solve(J @ J.T + damp * eye6, err)
                q = np.clip(q + dt * v, lo, hi)
        return q, False, iters

    return one


def run_pin(robot, targets64: np.ndarray, warm: np.ndarray, oracle: batchik.Oracle, repeats: int = 1,
            tries: int = 10, it_max: int = 1000, eps: float = 1e-6, dt: float = 1.0, damp: float = 1e-3,
            stall: int = 50):
    """Per target: the classic Pinocchio CLIK example on the end frame, with restarts and clipping
    (``pin_dls``), random starts from numpy's ``default_rng(0)``, reseeded before each timed run.

    (Tried on 200 targets: without the stall test, dt=1/damp=1e-12 or the example's dt=0.1, it was
    about 10x slower for the same or 1-5 points lower success; damp 1e-3 was the best of 1e-12..1e-3.)
    """
    one = pin_dls(robot, oracle, tries=tries, it_max=it_max, eps=eps, dt=dt, damp=damp, stall=stall)
    rng = np.random.default_rng(0)
    for T in warm:  # warm-up, not timed
        one(T, rng)

    def loop():
        rng = np.random.default_rng(0)  # every repeat is the same
        out = np.empty((len(targets64), robot.dof))
        ok = np.zeros(len(targets64), dtype=bool)
        its = np.zeros(len(targets64), dtype=int)
        for b in range(len(targets64)):
            out[b], ok[b], its[b] = one(targets64[b], rng)
        return out, ok, its

    (out, ok, its), wall = repeat(loop, repeats)
    extra = {
        "own_success": float(ok.mean()),
        "mean_iterations": float(its.mean()),
        "config": f"tries={tries}, it_max={it_max}, |log6|<{eps:g}, dt={dt:g}, damp={damp:g}, "
        f"restart when stalled {stall} it, clip to limits",
    }
    return out, wall, extra


# --------------------------------------------------------------------------------------------
# table
# --------------------------------------------------------------------------------------------
HEADERS = [
    "robot", "B", "solver", "ok% 1mm/0.01rad", "ok% 1e-5m/1e-4rad", "wall s", "targets/s",
    "median pos_err [m]", "median rot_err [rad]", "in limits %", "ok% 1mm, limits+-1e-6",
]


def table_rows(rows: list[dict]) -> list[list[str]]:
    out = []
    for r in rows:
        if "error" in r:
            out.append([r["robot"], str(r["B"]), r["solver"], "error: " + r["error"][:60], "", "", "", "", "", "", ""])
            continue
        solver = r["solver"]
        if r["n"] != r["B"]:
            solver += f" (on first {r['n']})"
        out.append([
            r["robot"], str(r["B"]), solver,
            f"{100 * r['success_loose']:.2f}", f"{100 * r['success_tight']:.2f}",
            f"{r['wall_s']:.2f}", f"{r['targets_per_s']:,.0f}",
            f"{r['median_pos_err']:.1e}", f"{r['median_rot_err']:.1e}",
            f"{100 * r['within_limits']:.2f}", f"{100 * r['success_loose_slack_1e-6']:.2f}",
        ])
    return out


def header_lines(env: dict) -> list[str]:
    v = env["versions"]
    return [
        f"date: {env['date']}; batchik tree: git {env['git_commit']}"
        + (" + uncommitted src changes" if env["src_dirty"] else " (src clean)"),
        f"hardware: {env['cpu']}, {env['logical_cpus']} logical CPUs ({env['cpus_usable']} usable), "
        f"torch threads {env['torch_threads']}, no GPU (CPU only)",
        "versions: " + ", ".join(f"{k} {val}" for k, val in v.items()),
    ]


def text_table(headers, body: list[list[str]]) -> list[str]:
    """A plain-text table, columns padded to their widest cell (the benchmarks' console output)."""
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(headers)]
    fmt = "  ".join("{:<%d}" % w for w in widths)
    return [fmt.format(*headers), fmt.format(*("-" * w for w in widths))] + [fmt.format(*b) for b in body]


def md_table(headers, body: list[list[str]]) -> list[str]:
    """A Markdown table (the benchmarks' results files)."""
    return ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)] + ["| " + " | ".join(b) + " |" for b in body]


def render_text(env: dict, rows: list[dict]) -> str:
    return "\n".join(header_lines(env) + [""] + text_table(HEADERS, table_rows(rows)))


def render_md(env: dict, rows: list[dict], argv: list[str], notes: list[str]) -> str:
    lines = ["# IK benchmark: batchik vs pytorch-kinematics, roboticstoolbox, Pinocchio loop", ""]
    lines += [f"- {h}" for h in header_lines(env)]
    lines += [f"- command: `{' '.join(argv)}`", ""]
    lines += md_table(HEADERS, table_rows(rows))
    lines += [""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def write_results(out: str | Path, stem: str, title: str, env: dict, argv: list[str], headers, body: list[list[str]],
                  rows: list[dict], notes: list[str]) -> None:
    """Print a benchmark's table under the run's header and write ``out/stem.json`` (environment,
    argv, rows) and ``out/stem.md`` (title, header, command, table, notes)."""
    print("\n".join(header_lines(env) + [""] + text_table(headers, body)))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{stem}.json").write_text(json.dumps({"environment": env, "argv": argv, "rows": rows}, indent=1))
    md = [f"# {title}", ""] + [f"- {h}" for h in header_lines(env)]
    md += [f"- command: `{' '.join([f'{stem}.py', *argv])}`", ""] + md_table(headers, body)
    md += [""] + [f"- {n}" for n in notes]
    (out / f"{stem}.md").write_text("\n".join(md) + "\n")


NOTES = [
    "Targets: FK (float64) of q = robot.sample(B, generator=1234), uniform in the joint limits: all reachable.",
    "Every solver's q is judged by batchik.Oracle (Pinocchio, float64) at 1 mm / 0.01 rad and at 1e-5 m / 1e-4 rad; "
    "success also requires all joints inside the URDF limits.",
    "wall s: the solve call(s) only, after an untimed warm-up; targets/s = judged targets / wall s. "
    "Each solver is timed several times (--repeats for batchik/pk, --loop-repeats for rtb/pin; same seeds) "
    "and the FASTEST run is shown, every time is in the JSON (wall_all_s): this 2-vCPU VM is shared, and "
    "2-thread torch runs were seen to stall for seconds to minutes (a 0.25-s pk solve once took 24 s, a "
    "25-s one 147 s) while other work ran on the host; the answers judged are those of the first run.",
    "in limits %: every joint inside the exact URDF limits. pytorch-kinematics clamps to its float32 limits, "
    "which lie up to ~6e-8 rad outside the float64 ones, so a clamped joint can count as outside; the JSON "
    "has max_limit_violation and within_limits_slack_1e-6; the last column is the 1 mm / 0.01 rad success "
    "with the limits checked with a 1e-6 slack.",
    f"batchik: solve(robot, T, generator=0), default SolveConfig ({batchik.SolveConfig().seeds_per_target} "
    f"seeds, {batchik.SolveConfig().max_iters} iterations, pos_tol 1e-5, rot_tol 1e-4), float32 robot, "
    "float64 Pinocchio polish and judge included in the time.",
    "pk: pytorch_kinematics.PseudoInverseIK(robot.chain [float32], num_retries=10, joint_limits=...), "
    "its defaults otherwise (pos 1e-3 m, rot 1e-2 rad, max_iterations 50); per target the converged retry "
    "(else the smallest error) is taken.",
    "rtb: roboticstoolbox-python ETS.ik_LM (C++), one call per target, defaults (ilimit 30, slimit 100, "
    "tol 1e-6 on E = 0.5|e|^2, joint_limits=True); q0 uniform in the limits.",
    "pin: per-target Pinocchio damped least squares (log6 error, Jlog6 . LOCAL frame Jacobian, damping 1e-3, "
    "full step, clipped to limits), up to 10 random starts x 1000 iterations (a start is abandoned when its "
    "error has not halved in 50 iterations), stop at |log6| < 1e-6.",
    "pk_tight: pk with pos_tolerance=1e-5, rot_tolerance=1e-4 (batchik's); rtb_tight: rtb with tol=1e-12 "
    "(|e| < ~1.4e-6); both otherwise as pk / rtb.",
    "'(on first N)': a per-target loop timed and judged on the first N targets only (--max-loop-targets).",
    "The peers stop at their own default tolerances (1 mm-ish), so the 1e-5 column measures what they deliver "
    "by default, not what they could reach with tighter settings (see pk_tight / rtb_tight where run).",
]


# --------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", default="panda,ur5", help="comma list of batchik robot names")
    ap.add_argument("--sizes", default="1000,10000", help="comma list of batch sizes B")
    ap.add_argument("--peers", default=",".join(DEFAULT_PEERS), help=f"comma list from {','.join(ALL_PEERS)}")
    ap.add_argument("--quick", action="store_true", help="smoke run: B = 100 only")
    ap.add_argument("--max-loop-targets", type=int, default=None,
                    help="time the per-target loops (rtb, pin) on the first N targets only")
    ap.add_argument("--repeats", type=int, default=3,
                    help="timed runs of each batched solver (batchik, pk); the table shows the fastest")
    ap.add_argument("--loop-repeats", type=int, default=2,
                    help="timed runs of each per-target loop (rtb, pin); the table shows the fastest")
    ap.add_argument("--out", default=str(OUT), help="folder for bench_ik.json and bench_ik.md (default benchmarks/out)")
    args = ap.parse_args(argv)

    robots = [s for s in args.robots.split(",") if s]
    sizes = [100] if args.quick else [int(s) for s in args.sizes.split(",") if s]
    peers = [s for s in args.peers.split(",") if s]
    bad = sorted(set(peers) - set(ALL_PEERS))
    if bad:
        ap.error(f"unknown peers {bad}; choose from {ALL_PEERS}")

    env = environment()
    log("\n".join(header_lines(env)))
    rows: list[dict] = []
    checks: dict = {}
    for name in robots:
        robot = batchik.load_robot(name)  # float32, the default
        robot64 = batchik.load_robot(name, dtype=torch.float64)
        oracle = batchik.Oracle(robot)
        rtb_model = None
        if any(p.startswith("rtb") for p in peers):
            try:
                rtb_model = RTBModel(robot)
                checks[name] = check_rtb(robot, rtb_model)
                log(f"[{name}] rtb FK check: {checks[name]}")
                if checks[name]["rtb_vs_batchik_fk_float64_robot"] > 1e-9 or checks[name]["rtb_qlim_vs_urdf"] > 1e-9:
                    raise RuntimeError(f"rtb model disagrees with batchik: {checks[name]}")
            except Exception as exc:  # report it in the table rather than dying
                log(f"[{name}] rtb unavailable: {type(exc).__name__}: {exc}")
                rtb_model = exc
        warm_q = robot.sample(16, generator=4321).double()
        warm = robot64.fk(warm_q).numpy()
        for B in sizes:
            q_true = robot.sample(B, generator=1234)
            targets = robot64.fk(q_true.double()).numpy()  # (B, 4, 4) float64, exactly reachable
            for peer in peers:
                n = B
                if peer in LOOP_PEERS and args.max_loop_targets:
                    n = min(B, args.max_loop_targets)
                T = targets[:n]
                log(f"[{name} B={B}] {peer} on {n} targets ...")
                row = {"robot": name, "dof": robot.dof, "B": B, "n": n, "solver": peer}
                try:
                    if peer == "batchik":
                        q, walls, extra = run_batchik(robot, T, warm, args.repeats)
                    elif peer in ("pk", "pk_tight"):
                        q, walls, extra = run_pk(robot, T, warm, tight=peer == "pk_tight", repeats=args.repeats)
                    elif peer in ("rtb", "rtb_tight"):
                        if isinstance(rtb_model, Exception):
                            raise rtb_model
                        q, walls, extra = run_rtb(robot, T, warm[:4], rtb_model, tight=peer == "rtb_tight",
                                                     repeats=args.loop_repeats)
                    elif peer == "pin":
                        q, walls, extra = run_pin(robot, T, warm[:4], oracle, repeats=args.loop_repeats)
                    else:  # pragma: no cover
                        raise ValueError(peer)
                    row.update(judge(oracle, q, T))
                    wall = float(np.min(walls))
                    row.update(wall_s=wall, targets_per_s=n / wall, wall_all_s=walls, repeats=len(walls),
                               extra=extra)
                except Exception as exc:
                    row["error"] = f"{type(exc).__name__}: {exc}"
                log("   ", {k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()})
                rows.append(row)

    env["loadavg_end"] = list(os.getloadavg())
    text = render_text(env, rows)
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    exe = Path(sys.executable)
    try:
        exe = exe.relative_to(Path.cwd())
    except ValueError:
        pass
    cmd = [str(exe), "benchmarks/bench_ik.py", *argv]
    (out / "bench_ik.json").write_text(json.dumps(
        {"environment": env, "command": cmd, "args": vars(args), "tolerances": TOLS,
         "rtb_fk_checks": checks, "notes": NOTES, "results": rows}, indent=2) + "\n")
    (out / "bench_ik.md").write_text(render_md(env, rows, cmd, NOTES))
    log(f"wrote {out / 'bench_ik.json'} and {out / 'bench_ik.md'}")
    return 0


if __name__ == "__main__":
    rc = main()
    sys.stdout.flush()
    sys.stderr.flush()
    # spatialgeometry's nanobind module prints a screenful of 'leaked instance' lines at interpreter
    # exit when rtb was loaded; skip the interpreter's teardown (the results are written by now).
    os._exit(rc)
