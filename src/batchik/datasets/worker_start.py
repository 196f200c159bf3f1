"""What a local pool worker needs before its first piece, imported once by the pool's fork server
(``multiprocessing``'s ``forkserver``, :class:`batchik.datasets.engines.LocalPoolEngine`, and the
finish's :class:`batchik.solver.finish_pool.FinishPool`, whichever starts the server): each
worker is then forked from a process that holds it, instead of importing it again (torch, Pinocchio,
pytorch-kinematics, yourdfpy and their imports: ~2 s a worker on a 2-core host) and starting numba
(its typing registries and a compiled kernel: ~0.3 s).

Nothing here runs torch, starts a thread or touches a GPU: the fork server must stay
single-threaded for its forks to be safe.
"""

from __future__ import annotations

import pytorch_kinematics  # noqa: F401  (robots.py imports it on first use)
import yourdfpy  # noqa: F401  (the URDF reader, likewise)

import batchik  # noqa: F401
import batchik.datasets.piece  # noqa: F401  (the task functions)
import batchik.oracle  # noqa: F401  (the finish pool's workers judge on it: batchik.solver.finish_pool)
from batchik.lie import load_pose_check

try:  # numba's start: its registries and one cached kernel (every solve checks its poses with it)
    load_pose_check()
except Exception:  # noqa: BLE001  (never break the fork server: a worker then starts numba itself)
    pass
