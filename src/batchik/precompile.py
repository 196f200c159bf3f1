"""Compile batchik's numba kernels into numba's on-disk cache ahead of the first solve.

Every ``@njit(cache=True)`` kernel compiles on its first call, each signature (float32 / float64,
serial / parallel) apart: the compiled LM 15-30 s of one core, the tree collision kernel ~60 s, the
whole set ~90-130 s on each of 2 cores. ``batchik precompile`` (``make install`` runs it) pays that
once, so that no solve, dataset worker or test waits for a compiler; numba keeps the result beside
the modules (``__pycache__``), valid until a kernel's source file changes. It runs the stages in
``GROUPS``, one process per group (balanced by their compile times on this project's 2-core
machine; ``python -m batchik.precompile --time`` prints them); the test session starts the same
processes when it starts (``tests/conftest.py``: on a warm cache they only load, a few seconds).

The kernels come from small public calls, so that they get the argument types the library passes
(float32 and float64 robots, one target and a batch: the serial and the parallel kernel, a generator
seed and none). Within a group, the kernels a test session needs first are compiled first.
"""

from __future__ import annotations

__all__ = ["GROUPS", "precompile", "run_group", "group_command", "main"]

def _panda_closed_form():  # (the session's first minute needs it: first)
    import numpy as np

    import batchik
    from batchik.solver import analytic

    r = batchik.load_robot("panda")
    T = r.fk(r.sample(4, generator=0))
    analytic.panda_ik(analytic.panda_geometry(r), T.double().numpy(), np.zeros((4, 1)))
    batchik.solve(r, T, seeds_per_target=2)


def _closed_forms():
    import torch

    import batchik

    for name in ("panda", "ur5"):
        for dtype in (torch.float32, torch.float64):
            r = batchik.load_robot(name, dtype=dtype)
            T = r.fk(r.sample(16, generator=0))
            batchik.solve(r, T, seeds_per_target=2)
            batchik.solve(r, T[:4], seeds_per_target=2, generator=0)
            # the torch engine's seeds: the closed form's branches filled in the robot's dtype
            batchik.solve(r, T[:4], seeds_per_target=2, engine="batched")


def _compiled_lm():
    import torch

    import batchik

    for name in ("kinova", "xarm7"):  # float32 (the default) and float64 robots: one kernel signature
        r = batchik.load_robot(name)
        T = r.fk(r.sample(4, generator=0))
        batchik.solve(r, T, seeds_per_target=2, engine="compiled")  # the serial kernel (<= 8 targets)
        batchik.solve(r, T, seeds_per_target=2, engine="compiled", generator=0)
        batchik.solve(r, T[0], generator=0)  # one target: the host seeding and wrap, the one-row judge
    # The host seeding and the continuous joints' wrap compile a signature per dtype (Kinova has
    # continuous joints): a float64 robot's too.
    r = batchik.load_robot("kinova", dtype=torch.float64)
    batchik.solve(r, r.fk(r.sample(1, generator=0)), generator=0)


def _compiled_lm_parallel():
    import batchik

    r = batchik.load_robot("kinova")  # more than 8 targets on 2 threads: the parallel kernel (the solve's own
    T = r.fk(r.sample(16, generator=0))  # thread choice would take one thread for so few)
    batchik.solve(r, T, seeds_per_target=2, engine="compiled", threads=2)
    batchik.solve(r, T, seeds_per_target=2, engine="compiled", threads=2, generator=0)


def _compiled_kinematics():
    import torch

    import batchik
    from batchik.solver import compiled
    from batchik.tasks import frame_task

    r = batchik.load_robot("kinova", dtype=torch.float64)
    q = r.sample(4, generator=0)
    compiled.chain_states(r, q.numpy())
    compiled.lm_steps(r, frame_task(r.fk(q)), q.numpy(), q.new_full((4,), 0.1).numpy(), 0.3)


def _compiled_tree():
    import torch

    import batchik
    from batchik.kinematics import base_pose7
    from batchik.solver import compiled
    from batchik.tasks import frames_task

    r = batchik.load_robot("talos")  # a floating base and four frames: the tree kernels (float64 whatever the dtype)
    solver = r.solver_robot
    x = solver.sample(4, generator=0)
    T = r.fk(x[:, 6:], base_pose7(x[:, :6]))
    batchik.solve(r, T, seeds_per_target=2, engine="compiled")
    # (the host seeding's kernels compile a signature per dtype: a float64 robot's too)
    batchik.solve(batchik.load_robot("talos", dtype=torch.float64), T.double(), seeds_per_target=2, engine="compiled")
    task = frames_task(T.double(), r.frames, pos_tol=1e-5, rot_tol=1e-4)
    compiled.tree_states(solver, x.double().numpy())
    compiled.tree_residuals(solver, task, x.double().numpy())
    compiled.tree_steps(solver, task, x.double().numpy(), x.new_full((4,), 0.1).double().numpy(), 0.3)


def _compiled_tree_collision():
    import batchik
    from batchik.collision import World
    from batchik.kinematics import base_pose7
    from batchik.solver import compiled
    from batchik.tasks.collision import collision_task

    r = batchik.load_robot("talos")  # the tree's collision rows and pass (float64 whatever the dtype)
    solver = r.solver_robot
    x = solver.sample(4, generator=0)
    T = r.fk(x[:, 6:], base_pose7(x[:, :6]))
    world = World.from_dict({"boxes": [{"pose": [0, 0, 0, 0, 0, 0, 1], "size": [1, 1, 0.1]}]})
    task = collision_task(solver, 4, self_collision=True, world=world)
    compiled.tree_collision_rows(solver, task, x.double().numpy())
    from batchik.tasks import frames_task

    frames = frames_task(T.double(), r.frames, pos_tol=1e-5, rot_tol=1e-4)
    compiled.tree_collision_lm(solver, frames, task, x.double().numpy()[:, None], batchik.SolveConfig(max_iters=2))


def _diagnostics():
    import numpy as np

    import batchik
    from batchik.diagnostics import near_singular

    r = batchik.load_robot("panda")
    batchik.diagnose(r, r.sample(4, generator=0))
    near_singular(r, r.sample(2, generator=0), J=np.ones((2, 6, 7)))  # one frame's host path
    r = batchik.load_robot("baxter")  # several frames': every singular value on the host
    near_singular(r, r.sample(2, generator=0), J=np.ones((2, len(r.frames), 6, r.dof)))


GROUPS = (
    (_panda_closed_form, _compiled_tree, _compiled_kinematics, _closed_forms, _diagnostics, _compiled_lm_parallel),
    (_compiled_lm, _compiled_tree_collision),
)
"""The stages of each process: ~93 and ~92 s of compiling, side by side on 2 quiet cores (the
tree collision kernel alone ~57 s, the tree kernel ~42 s, the serial LM in both dtypes ~34 s)."""


def run_group(stages, *, timed: bool = False, keep_going: bool = False) -> list[str]:
    """Run ``stages`` (functions of ``GROUPS``) in this process; the names of those that failed.

    ``timed`` prints each stage's seconds; ``keep_going`` goes on past a stage that raises (the test
    session: a kernel this did not compile, the session compiles itself), else the first failure
    is raised."""
    import time
    import warnings

    failed = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for stage in stages:
            t0 = time.perf_counter()
            try:
                stage()
            except Exception:
                if not keep_going:
                    raise
                failed.append(stage.__name__.lstrip("_"))
            if timed:
                print(f"{stage.__name__.lstrip('_')}: {time.perf_counter() - t0:.1f} s", flush=True)
    return failed


def group_command(group: int | None = None, *, timed: bool = False, keep_going: bool = False,
                  done: str | None = None) -> list[str]:
    """The command line of a process compiling ``GROUPS[group]`` (every stage: None)."""
    import sys

    args = [sys.executable, "-m", "batchik.precompile"] + ([] if group is None else [str(group)])
    return args + ["--time"] * timed + ["--keep-going"] * keep_going + ([] if done is None else ["--done", done])


def precompile(jobs: int | None = None, *, timed: bool = True) -> None:
    """Compile every kernel of ``GROUPS`` into numba's cache: ``jobs`` processes side by side (None:
    one per group, at most the usable cores; 1: every stage in one process). Raises
    ``RuntimeError`` naming a group whose process failed (its stderr is the caller's)."""
    import os
    import subprocess

    from .checks import check_int

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    jobs = min(len(GROUPS), cores) if jobs is None else check_int("jobs", jobs, low=1)
    groups = [None] if jobs == 1 else list(range(len(GROUPS)))
    procs = [subprocess.Popen(group_command(g, timed=timed), stdin=subprocess.DEVNULL) for g in groups]
    failed = [g for g, proc in zip(groups, procs) if proc.wait() != 0]
    if failed:
        raise RuntimeError(f"precompile: the process of group(s) {failed} failed (its error is above)")


def main(argv: list[str]) -> None:
    """``python -m batchik.precompile [GROUP] [--time] [--keep-going] [--done PATH]``: the stages of
    ``GROUPS[GROUP]`` (all, in order, without one), each timed on stdout with ``--time``; PATH is
    written when it ends, however it ends (what the test session's workers wait for)."""
    from pathlib import Path

    done = Path(argv[argv.index("--done") + 1]) if "--done" in argv else None
    picked = [a for i, a in enumerate(argv) if not a.startswith("--") and (i == 0 or argv[i - 1] != "--done")]
    stages = GROUPS[int(picked[0])] if picked else tuple(st for g in GROUPS for st in g)
    try:
        run_group(stages, timed="--time" in argv, keep_going="--keep-going" in argv)
    finally:
        if done is not None:
            done.write_text("done\n")


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
