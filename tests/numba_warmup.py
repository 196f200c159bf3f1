"""Compile batchik's slowest numba kernels into numba's on-disk cache, in a process of its own.

On a fresh clone every ``@njit(cache=True)`` kernel compiles once (each signature apart), the
compiled LM alone 15-30 s of one core, the whole set ~90-130 s. ``conftest.py`` starts this script
when the session starts, as two processes that split the stages (``GROUPS``, balanced by their
compile times on this project's 2-core machine: ``python tests/numba_warmup.py --time`` prints
them); under pytest-xdist the workers wait for both before their first test, so that no test
compiles a kernel the warm-up is compiling (two processes compiling one kernel on two cores while
the other worker waits: 105 s for one composition test), and a serial session goes on beside them
(reaching a kernel first, it compiles it itself, as without the script).

The kernels come from small public calls, so that they get the argument types the library passes
(float32 and float64 robots, one target and a batch: the serial and the parallel kernel, a generator
seed and none); a call that fails (an API that changed) is skipped. Within a group, the kernels the
session needs first are compiled first.
"""

from __future__ import annotations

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


def _compiled_lm():
    import torch

    import batchik

    for name in ("kinova", "xarm7"):  # float32 (the default) and float64 robots: one kernel signature
        r = batchik.load_robot(name)
        T = r.fk(r.sample(4, generator=0))
        batchik.solve(r, T, seeds_per_target=2, engine="compiled")  # the serial kernel (<= 8 targets)
        batchik.solve(r, T, seeds_per_target=2, engine="compiled", generator=0)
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
    import batchik
    from batchik.kinematics import base_pose7
    from batchik.solver import compiled
    from batchik.tasks import frames_task

    r = batchik.load_robot("talos")  # a floating base and four frames: the tree kernels (float64 whatever the dtype)
    solver = r.solver_robot
    x = solver.sample(4, generator=0)
    T = r.fk(x[:, 6:], base_pose7(x[:, :6]))
    batchik.solve(r, T, seeds_per_target=2, engine="compiled")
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
    from batchik.diagnostics import _singular_values64

    r = batchik.load_robot("panda")
    batchik.diagnose(r, r.sample(4, generator=0))
    _singular_values64(np.ones((2, 6, 7)))


GROUPS = (
    (_panda_closed_form, _compiled_tree, _compiled_kinematics, _closed_forms, _diagnostics, _compiled_lm_parallel),
    (_compiled_lm, _compiled_tree_collision),
)
"""The stages of each warm-up process: ~93 and ~92 s of compiling, side by side on 2 quiet cores (the
tree collision kernel alone ~57 s, the tree kernel ~42 s, the serial LM in both dtypes ~34 s)."""


def main(argv: list[str]) -> None:
    """``numba_warmup.py [GROUP] [--time] [--done PATH]``: the stages of ``GROUPS[GROUP]`` (all, in
    order, without one), each timed on stdout with ``--time``; PATH is written when it ends, however
    it ends (what the test session's workers wait for)."""
    import time
    import warnings
    from pathlib import Path

    warnings.simplefilter("ignore")
    done = Path(argv[argv.index("--done") + 1]) if "--done" in argv else None
    picked = [a for i, a in enumerate(argv) if not a.startswith("--") and (i == 0 or argv[i - 1] != "--done")]
    stages = GROUPS[int(picked[0])] if picked else tuple(st for g in GROUPS for st in g)
    try:
        for stage in stages:
            t0 = time.perf_counter()
            try:
                stage()
            except Exception:  # noqa: BLE001  (the session compiles what this did not)
                pass
            if "--time" in argv:
                print(f"{stage.__name__}: {time.perf_counter() - t0:.1f} s", flush=True)
    finally:
        if done is not None:
            done.write_text("done\n")


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
