"""Host arrays and torch tensors: the two conversions every float64 stage makes, written once at
the bottom of the package (robots, tasks, the closed forms and the solver pipeline use them; this
module imports nothing of batchik).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["NUMPY_DTYPES", "host", "host64", "from_host", "kernel_input"]

NUMPY_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}
"""The numpy dtype of each torch float dtype the package computes in (numpy's casts round as torch's)."""


def host(t: torch.Tensor) -> np.ndarray:
    """``t``'s values as a numpy array on the host in ``t``'s dtype (detached): a host tensor's own
    memory, without the no-op conversions."""
    return t.numpy() if t.device.type == "cpu" and not t.requires_grad else t.detach().cpu().numpy()


def host64(t: torch.Tensor) -> np.ndarray:
    """``t`` as a float64 numpy array on the host (detached): its own memory where it is one already
    (a CPU float64 tensor: no copy, and none of the three no-op conversions, ~0.5 us each)."""
    if t.device.type != "cpu" or t.dtype != torch.float64 or t.requires_grad:
        t = t.detach().cpu().double()
    return t.numpy()


def from_host(x: np.ndarray, device: torch.device) -> torch.Tensor:
    """A host array as a tensor on ``device`` (sharing its memory on the CPU: ``torch.as_tensor``
    costs twice as much there, and a one-target solve makes a dozen; an array is taken as it is, without
    ``np.asarray``'s call)."""
    t = torch.from_numpy(x if type(x) is np.ndarray else np.asarray(x))
    return t if device.type == "cpu" else t.to(device)


def kernel_input(a, dtype=np.float64) -> np.ndarray:
    """``a`` as a compiled kernel's read-only input: C-contiguous, in ``dtype``, and read-only (a view;
    the caller's array keeps its flags). numba compiles a kernel once per argument type, and an
    array's type includes whether it is writable: a broadcast or cached array is read-only, a fresh
    one is not, and the same call would compile the kernel twice (the tree LM ~45 s)."""
    view = np.ascontiguousarray(a, dtype=dtype).view()
    view.flags.writeable = False
    return view
