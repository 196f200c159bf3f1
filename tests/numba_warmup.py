"""Compile batchik's slowest numba kernels into numba's on-disk cache, in a process of its own.

On a fresh clone every ``@njit(cache=True)`` kernel compiles once, the compiled LM alone 15-30 s of
one core, while the test session leaves the machine's second core mostly idle (one Python thread).
``conftest.py`` starts this script when the session starts; the session then finds these kernels in
numba's cache when it reaches them (or, reaching one first, compiles it itself, as without the script).

The kernels come from small public calls, so that they get the argument types the library passes;
a call that fails (an API that changed) is skipped. Order: the kernels the session needs first are
compiled first.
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


def _compiled_lm():
    import batchik

    for name in ("kinova", "xarm7"):  # float32 (the default) and float64 robots: one kernel signature
        r = batchik.load_robot(name)
        T = r.fk(r.sample(4, generator=0))
        batchik.solve(r, T, seeds_per_target=2, engine="compiled")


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


def main() -> None:
    import warnings

    warnings.simplefilter("ignore")
    for stage in (_panda_closed_form, _compiled_lm, _compiled_kinematics, _compiled_tree, _compiled_tree_collision,
                  _diagnostics):
        try:
            stage()
        except Exception:  # noqa: BLE001  (the session compiles what this did not)
            pass


if __name__ == "__main__":
    main()
