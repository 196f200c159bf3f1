"""Robots as plain data: the joints from a base link to one or several end frames of a URDF, their
limits, locked and mimic joints, an optional floating base (reading a URDF into one:
:mod:`batchik.loading`).

A :class:`Robot` is one serial chain from a base link to an end frame inside a URDF, which may be
a tree (a humanoid, a mobile manipulator): only the movable joints on the path between the two
links drive it. Its kinematic constants are read once in float64 from the URDF and kept in two
equal forms: a pytorch-kinematics ``SerialChain`` (``robot.chain``, for interoperability) and a
compact list of per-joint constant transforms that ``batchik.kinematics`` evaluates fast (see
:class:`ChainConstants`).

Variables and chain joints. The chain's movable joints (``robot.chain_joint_names``, path order)
are not all variables: a locked joint is a constant, and a mimic follower (URDF ``<mimic
joint= multiplier= offset=>``) is ``multiplier * leader + offset``, its leader being the variable
(also when the leader itself is not on the chain, as for the PR2's finger tips; chains of mimics
resolve to the root leader). The variables ``robot.joint_names`` (the order of ``q``) give the
chain joints through one linear map, ``q_chain = q @ chain_map.T + chain_offset``
(:meth:`Robot.expand`). A joint whose limits have zero range (``lower == upper``) is locked at
that value when the robot is loaded.
"""

from __future__ import annotations

import copy
import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from types import MappingProxyType

import numpy as np
import torch
from numba import njit

from . import checks, kinematics
from .checks import check_number
from .errors import InputError, InputTypeError, RobotError, close_names

__all__ = ["Robot", "ChainConstants"]


@dataclass(frozen=True, eq=False)
class ChainConstants:
    """Constant transforms of a tree of joints with every joint axis turned onto local z.

    Joint ``i``'s frame is ``S[parents[i]] F[i]`` (``S[-1]``: the base link), and its segment frame
    after its motion is ``S[i] = S[parents[i]] F[i] M(q_i)``, where ``M`` is a rotation about z
    (revolute, continuous) or a translation along z (prismatic); end frame ``f`` is
    ``S[frame_parents[f]] F[n_chain + f]``. Fixed joints are folded in. For one end frame of a
    serial chain this is ``T_base_ee(q) = F[0] M(q_0) F[1] M(q_1) ... M(q_{n-1}) F[n]``. ``q`` here
    are the chain joints (``robot.chain_joint_names``, ``n = n_chain``), not the variables.

    Attributes:
        frames: ``(n_chain + F, 4, 4)`` the constant transforms ``F``: the joints', then the end frames'.
        prismatic: ``(n_chain,)`` bool, True where the joint translates.
        parents: ``(n_chain,)`` the chain joint each joint hangs from (-1: the base link);
            default the serial chain ``(-1, 0, 1, ...)``.
        frame_parents: ``(F,)`` the chain joint each end frame hangs from (default ``(n - 1,)``).
        ancestors: ``(F, n_chain)`` bool, True where the joint moves the end frame (derived).
    """

    frames: torch.Tensor
    prismatic: torch.Tensor
    parents: tuple[int, ...] = ()
    frame_parents: tuple[int, ...] = ()
    ancestors: torch.Tensor | None = None

    @property
    def prismatic_flags(self) -> tuple[bool, ...]:
        """``prismatic`` as Python bools (read without a device round trip)."""
        return self._flags

    @functools.cached_property
    def serial(self) -> bool:
        """True for one end frame at the end of a serial chain (the layout ``F[0] ... F[n]``)."""
        n = len(self._flags)
        return self.parents == tuple(range(-1, n - 1)) and self.frame_parents == (n - 1,)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_flags", tuple(bool(x) for x in self.prismatic.cpu().tolist()))
        n = len(self._flags)
        if not self.parents:  # a serial chain
            object.__setattr__(self, "parents", tuple(range(-1, n - 1)))
            object.__setattr__(self, "frame_parents", (n - 1,))
        if self.ancestors is None:
            anc = torch.zeros(len(self.frame_parents), n, dtype=torch.bool)
            for f, j in enumerate(self.frame_parents):
                while j >= 0:
                    anc[f, j] = True
                    j = self.parents[j]
            object.__setattr__(self, "ancestors", anc.to(self.prismatic.device))

    def to(self, dtype: torch.dtype, device: torch.device) -> ChainConstants:
        return ChainConstants(
            self.frames.to(dtype=dtype, device=device), self.prismatic.to(device=device), self.parents,
            self.frame_parents, self.ancestors.to(device=device),
        )


_NO_ROWS = np.empty((0, 0))
"""``Robot._inside``'s ``out64`` where the caller wants no float64 copy (no rows: never written; writable,
as the copies it stands for are, so that the kernel compiles once)."""


@dataclass(frozen=True, eq=False)
class Robot:
    """A URDF's joints from ``base`` to one end frame ``ee`` (a serial chain) or to several
    (``frames``: a tree, a shared trunk once), with its joint limits; the base fixed or floating.

    Attributes:
        name: bundled name, or the description file's stem (``"chain"`` for a pytorch-kinematics chain).
        urdf_path: the description file, URDF, xacro or MJCF (``None`` when built from a string or a chain).
        urdf_xml: the URDF text (``robot.pinocchio``, its Pinocchio model, is built from it).
        base: root link of the chain; poses are expressed in this frame.
        ee: end frame (a link name); the first of ``frames`` for a tree.
        joint_names: ``(dof,)`` the variables, the order of ``q``: the chain's movable joints that
            are neither locked nor mimic followers, and the leaders of followers (a leader off the
            chain sits where its first follower is), in path order.
        joint_types: ``(dof,)`` ``"revolute"``, ``"continuous"`` or ``"prismatic"`` (a continuous
            leader whose followers bound it, or that a non-integer multiplier drives, counts as
            ``"revolute"``: it must not be wrapped).
        lower, upper: ``(dof,)`` limits [rad or m]; ``-inf`` / ``inf`` for continuous joints. A
            leader's limits are the intersection of its own and of every follower's mapped back
            through ``(x - offset) / multiplier``, so that all of them hold. In float32 they are
            the values rounded, possibly 1 ulp outside them; ``solve`` rounds its answers so they
            stay inside the exact limits.
        lower64, upper64: the same limits exactly (float64), for the oracle.
        velocity_limits: ``(dof,)`` [rad/s or m/s] from the URDF (``inf`` where absent; a
            leader's is the least of its own and every ``|v_follower / multiplier|``).
        chain_joint_names: ``(n_chain,)`` the movable joints of the chain, base to ee (what
            ``constants`` and ``chain`` evaluate).
        chain_joint_types: ``(n_chain,)`` their URDF types.
        chain_map, chain_offset: ``(n_chain, dof)`` and ``(n_chain,)``: ``q_chain = q @ chain_map.T
            + chain_offset`` (a variable maps to itself, a follower to ``multiplier * leader +
            offset``, a locked joint to its value) [rad, m].
        locked: read-only mapping ``{chain joint name: value [rad or m]}`` of the locked joints,
            those asked for (``load_robot(..., locked=)``, :meth:`lock`) and those of zero range.
        mimic: read-only mapping ``{follower: (leader, multiplier, offset)}`` of the chain's mimic
            joints, the leader resolved to the root of a chain of mimics.
        constants: the chain's constant transforms (see :class:`ChainConstants`).
        chain: the same chain as a pytorch-kinematics ``SerialChain`` (of the chain joints: feed
            it ``robot.expand(q)``).
        dtype, device: of every tensor above; ``robot.to(...)`` makes a copy elsewhere.
        source: the float64 CPU originals ``to()`` converts from, so that no conversion loses
            precision (a float32 robot turned float64 equals one loaded as float64).
        frames: ``(F,)`` the end frames (link names): ``(ee,)`` for one; the paths base -> frame make a
            tree (``constants.parents``), every frame in one pass (``kinematics.frame_states``).
        frame_dim: the robot was loaded with a list of frames: targets, poses, Jacobians and errors
            have an ``F`` dimension (also for a list of one).
        floating: the root link floats in the world (Pinocchio's free flyer): targets and poses are
            in the world frame, ``solver_robot`` adds the base's six coordinates.
        base_coordinates: this is a floating robot's ``solver_robot``: its first six variables are
            the base's position [m] and rotation vector [rad] (:data:`BASE_COORDINATES`).
    """

    name: str
    urdf_path: Path | None
    urdf_xml: str
    base: str
    ee: str
    joint_names: tuple[str, ...]
    joint_types: tuple[str, ...]
    lower: torch.Tensor
    upper: torch.Tensor
    lower64: tuple[float, ...]
    upper64: tuple[float, ...]
    velocity_limits: torch.Tensor
    chain_joint_names: tuple[str, ...]
    chain_joint_types: tuple[str, ...]
    chain_map: torch.Tensor
    chain_offset: torch.Tensor
    locked: Mapping[str, float]
    mimic: Mapping[str, tuple[str, float, float]]
    constants: ChainConstants
    chain: object
    dtype: torch.dtype
    device: torch.device
    source: Robot | None = None
    frames: tuple[str, ...] = ()
    frame_dim: bool = False
    floating: bool = False
    base_coordinates: bool = False

    def __post_init__(self) -> None:
        if not self.frames:
            object.__setattr__(self, "frames", (self.ee,))

    @property
    def chain_is_identity(self) -> bool:
        """True when nothing is locked or mimicked: the variables are the chain joints."""
        return not self.locked and not self.mimic and not self.base_coordinates

    @property
    def n_frames(self) -> int:
        """``F``, the number of end frames."""
        return len(self.frames)

    @functools.cached_property
    def serial(self) -> bool:
        """One end frame at the end of a serial chain, on a fixed base, without an F dimension:
        the single-frame layout every part of batchik handles (read many times a solve: kept)."""
        return self.constants.serial and not self.frame_dim and not self.floating

    @functools.cached_property
    def solver_robot(self) -> Robot:
        """The robot whose variables the solvers work on: this robot, or for a floating base the same
        robot with the base's six coordinates in front of the joints (see :data:`BASE_COORDINATES`)."""
        if not self.floating or self.base_coordinates:
            return self
        inf = torch.full((6,), math.inf, dtype=self.dtype, device=self.device)
        return replace(
            self,
            joint_names=BASE_COORDINATES + self.joint_names,
            joint_types=("base_position",) * 3 + ("base_rotation",) * 3 + self.joint_types,
            lower=torch.cat([-inf, self.lower]),
            upper=torch.cat([inf, self.upper]),
            lower64=(-math.inf,) * 6 + self.lower64,
            upper64=(math.inf,) * 6 + self.upper64,
            velocity_limits=torch.cat([inf, self.velocity_limits]),
            base_coordinates=True,
            # to() converts from the float64 originals: the loaded robot's own view of them
            source=None if self.source is None else self.source.solver_robot,
        )

    @functools.cached_property
    def frame_columns(self) -> tuple[tuple[torch.Tensor, torch.Tensor, torch.Tensor | None], ...]:
        """Per end frame, what its Jacobian's non-zero columns are: ``(chain, variables, fold)``,
        the chain joints that move it ``(k,)``, the variables that drive those ``(v,)`` (a floating
        base's six first) and ``fold (k, v)``, the slice of ``chain_map`` between them (``None``
        when they are the same joints). Long tensors on the robot's device (the runs of consecutive
        variables as Python ranges: :attr:`frame_column_runs`)."""
        out = []
        nb = 6 if self.base_coordinates else 0
        cmap = self.chain_map.cpu()
        for f in range(self.n_frames):
            chain = torch.nonzero(self.constants.ancestors[f].cpu())[:, 0]
            if self.locked or self.mimic:
                used = torch.nonzero((cmap[chain] != 0).any(0))[:, 0]
                fold = cmap[chain][:, used].to(dtype=self.dtype, device=self.device)
            else:
                used, fold = chain, None
            variables = torch.cat([torch.arange(nb), used + nb])
            out.append((chain.to(self.device), variables.to(self.device), fold))
        return tuple(out)

    @functools.cached_property
    def frame_column_runs(self) -> tuple[tuple[tuple[int, int, int], ...], ...]:
        """Per end frame, its Jacobian's non-zero columns (:attr:`frame_columns`) as runs of
        consecutive variables ``(first, end, offset)``: variables ``first:end`` are the frame's
        compact columns ``offset:offset + end - first`` (a base, a trunk, a limb: a few runs)."""
        out = []
        for _, variables, _ in self.frame_columns:
            cols, runs, start = variables.cpu().tolist(), [], 0
            for k in range(1, len(cols) + 1):
                if k == len(cols) or cols[k] != cols[k - 1] + 1:
                    runs.append((cols[start], cols[k - 1] + 1, start))
                    start = k
            out.append(tuple(runs))
        return tuple(out)

    @functools.cached_property
    def frame_groups(self) -> tuple[tuple[int, ...], ...]:
        """The end frames (indices into ``frames``) in groups that share no variable: a robot's
        independent parts (Baxter's two arms, a hand's fingers; one group when a floating base or a
        trunk joins them), each solvable on its own."""
        if self.floating:
            return (tuple(range(self.n_frames)),)
        groups: list[tuple[set[int], set[int]]] = []  # (frames, variables)
        for f, (_, variables, _) in enumerate(self.frame_columns):
            mine = ({f}, set(variables.tolist()))
            for g in [g for g in groups if g[1] & mine[1]]:
                groups.remove(g)
                mine = (mine[0] | g[0], mine[1] | g[1])
            groups.append(mine)
        return tuple(sorted(tuple(sorted(fs)) for fs, _ in groups))

    @property
    def dof(self) -> int:
        """Number of joint variables."""
        return len(self.joint_names)

    @functools.cached_property
    def continuous(self) -> torch.Tensor:
        """``(dof,)`` bool: joints without limits (compare these modulo 2 pi). (Built once: every
        solve reads it; not to be modified in place.)"""
        return torch.tensor([t == "continuous" for t in self.joint_types], device=self.device)

    @functools.cached_property
    def limits64(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lower, upper)``: ``lower64``, ``upper64`` as read-only float64 numpy arrays ``(dof,)`` on
        the host, built once (the polish, the judge and the closed forms read them every call)."""
        out = np.array(self.lower64, dtype=np.float64), np.array(self.upper64, dtype=np.float64)
        for a in out:
            a.flags.writeable = False
        return out

    @functools.cached_property
    def _rounding_limits64(self) -> tuple[np.ndarray, np.ndarray]:
        """:attr:`limits64` with a continuous joint's ``[-pi, pi]`` (its wrapped range) in place of
        its infinite limits: the bounds :meth:`round_inside` keeps a rounded value within."""
        lo, hi = (np.array(a) for a in self.limits64)
        if self._continuous64 is not None:
            lo[self._continuous64], hi[self._continuous64] = -math.pi, math.pi
        for a in (lo, hi):
            a.flags.writeable = False
        return lo, hi

    @functools.cached_property
    def _wrapped(self) -> np.ndarray:
        """:attr:`_continuous64`, or a read-only all-False ``(dof,)`` mask where no joint is continuous:
        :func:`_inside_kernel`'s joints to wrap."""
        if self._continuous64 is not None:
            return self._continuous64
        mask = np.zeros(self.dof, dtype=bool)
        mask.flags.writeable = False
        return mask

    @functools.cached_property
    def _unbounded(self) -> tuple[np.ndarray, np.ndarray]:
        """``(-inf, +inf)`` ``(dof,)`` each: :meth:`round_inside`'s and :meth:`wrap_host`'s limits (no clip)."""
        lo, hi = np.full(self.dof, -np.inf), np.full(self.dof, np.inf)
        for a in (lo, hi):
            a.flags.writeable = False
        return lo, hi

    @functools.cached_property
    def _continuous64(self) -> np.ndarray | None:
        """:attr:`continuous` as a read-only host bool array, or None where no joint is continuous."""
        mask = np.array([t == "continuous" for t in self.joint_types], dtype=bool)
        mask.flags.writeable = False
        return mask if mask.any() else None

    def __repr__(self) -> str:
        extra = ""
        if self.frame_dim or self.n_frames > 1:
            extra += f", frames={list(self.frames)}"
        if self.floating:
            extra += ", floating_base=True"
        if self.locked:
            extra += f", locked={dict(self.locked)}"
        if self.mimic:
            extra += f", mimic={ {f: m[0] for f, m in self.mimic.items()} }"
        return (
            f"Robot({self.name!r}, dof={self.dof}, base={self.base!r}"
            f"{'' if self.frame_dim or self.n_frames > 1 else f', ee={self.ee!r}'}{extra}, "
            f"dtype={self.dtype}, device={self.device})"
        )

    def expand(self, q: torch.Tensor) -> torch.Tensor:
        """The chain joints ``(..., n_chain)`` [rad, m] for the variables ``q (..., dof)``:
        ``q @ chain_map.T + chain_offset`` (``q`` itself when nothing is locked or mimicked)."""
        return kinematics.chain_values(self, kinematics.check_q(self, q))

    def lock(self, locked: Mapping[str, float]) -> Robot:
        """A copy of this robot with the variables in ``locked`` (``{name: value [rad or m]}``)
        held at those values; those already locked stay locked (locking a joint again at the same
        value is allowed). A mimic follower cannot be locked: lock its leader.

        Raises:
            InputTypeError: ``locked`` is not a mapping of str to real numbers.
            InputError: an unknown or follower name, a value outside the joint's limits or not
                finite, another value for a joint already locked, or every variable locked.
        """
        if self.base_coordinates:
            raise RobotError("robot: lock joints on the robot you loaded, not on its solver view")
        values = _check_locked(self, locked)
        if not values:
            return self
        return lock_variables(self.source or self, values).to(self.dtype, self.device)

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> Robot:
        """A copy of this robot whose tensors have ``dtype`` and live on ``device``."""
        dtype = dtype or self.dtype
        device = canonical_device(device) if device is not None else self.device
        check_dtype(dtype)
        src = self.source or self
        robot = replace(
            src,
            lower=src.lower.to(dtype=dtype, device=device),
            upper=src.upper.to(dtype=dtype, device=device),
            velocity_limits=src.velocity_limits.to(dtype=dtype, device=device),
            chain_map=src.chain_map.to(dtype=dtype, device=device),
            chain_offset=src.chain_offset.to(dtype=dtype, device=device),
            constants=src.constants.to(dtype, device),
            chain=copy.deepcopy(src.chain).to(dtype=dtype, device=str(device)),
            dtype=dtype,
            device=device,
            source=src,
        )
        _forget_chain_caches()
        return robot

    def neutral(self) -> torch.Tensor:
        """``(dof,)`` the middle of the limits (0 for continuous joints)."""
        mid = (self.lower + self.upper) / 2
        return torch.where(torch.isfinite(mid), mid, torch.zeros_like(mid))

    def sampling_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(dof,)`` lower and upper bounds for random draws: the limits, ``[-pi, pi]`` when unbounded
        (built once: every solve's draws read them; not to be modified in place)."""
        return self._sampling_bounds

    @functools.cached_property
    def _sampling_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        lo = torch.where(torch.isfinite(self.lower), self.lower, torch.full_like(self.lower, -math.pi))
        hi = torch.where(torch.isfinite(self.upper), self.upper, torch.full_like(self.upper, math.pi))
        return lo, hi

    @functools.cached_property
    def _sampling_span(self) -> torch.Tensor:
        """``hi - lo`` of :meth:`sampling_bounds` (built once: every draw scales by it)."""
        lo, hi = self._sampling_bounds
        return hi - lo

    @functools.cached_property
    def _sampling_host(self) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`sampling_bounds`' ``lo`` and :attr:`_sampling_span` as host arrays (a CPU robot's: their
        memory; the seeding's host draws scale by them without two conversions a call)."""
        lo, span = self._sampling_bounds[0], self._sampling_span
        return np.ascontiguousarray(lo.cpu().numpy()), np.ascontiguousarray(span.cpu().numpy())

    def sample(self, n: int, generator: torch.Generator | int | None = None) -> torch.Tensor:
        """``(n, dof)`` configurations uniform within the limits (continuous joints in ``[-pi, pi]``).

        ``generator`` is a ``torch.Generator`` (on this robot's device) or an int seed; the same
        one gives the same draws.
        """
        n = checks.check_int("n", n, low=0)
        gen = make_generator(generator, self.device)
        u = torch.rand(n, self.dof, generator=gen, device=self.device, dtype=self.dtype)
        return self.sampling_bounds()[0] + u * self._sampling_span

    def within_limits(self, q: torch.Tensor, tol: float = 0.0) -> torch.Tensor:
        """``(...)`` bool: every joint of ``q (..., dof)`` within ``[lower - tol, upper + tol]``."""
        return ((q >= self.lower - tol) & (q <= self.upper + tol)).all(-1)

    def wrap_continuous(self, q: torch.Tensor) -> torch.Tensor:
        """``q (..., dof)`` [rad, m] with the continuous joints wrapped to ``(-pi, pi]`` (bounded
        joints untouched, even where their limits span more than 2 pi). Any device and dtype; ``q``
        itself where no joint is continuous."""
        mask = self._continuous64
        if mask is None:
            return q
        if q.device.type == "cpu" and q.dtype in _HOST_WRAP and not q.requires_grad:
            out = _host_wrap(q, mask)  # (wrap_angles' own host path, without its mask's conversions)
            if out is not None:
                return out
        return wrap_angles(q, self.continuous)

    def joint_difference(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """``a - b`` ``(..., dof)`` (broadcast) [rad, m], the continuous joints' differences taken
        the short way round (in ``(-pi, pi]``); ``batchik.velocity`` re-exports it as a function."""
        return self.wrap_continuous(a - b)

    def round_inside(self, q64: np.ndarray, dtype: torch.dtype | None = None) -> torch.Tensor:
        """``q64 (..., dof)`` float64 configurations inside the exact limits (``lower64``,
        ``upper64``) as a new CPU tensor of ``dtype`` (default the robot's), continuous joints wrapped
        to ``(-pi, pi]`` (:meth:`wrap_host`'s values) and every rounded value that lands outside its
        limit (a continuous joint's: outside ``(-pi, pi]``) moved back by one ulp, so that the result
        stays inside the limits Pinocchio judges."""
        return torch.from_numpy(self.round_inside_host(q64, dtype))

    def round_inside_host(self, q64: np.ndarray, dtype: torch.dtype | None = None) -> np.ndarray:
        """:meth:`round_inside`'s values as a new host array (of ``dtype``'s numpy type)."""
        return self._inside(q64, self._unbounded, (dtype or self.dtype) != torch.float64)

    def clipped_inside(self, q64: np.ndarray, dtype: torch.dtype | None = None) -> torch.Tensor:
        """:meth:`round_inside` of ``q64`` clipped into the exact limits first (numpy's ``minimum(maximum(.))``:
        NaN kept; a continuous joint's limits are infinite, so it is wrapped as it is), in the same
        compiled pass: the finish's rounding of an engine's candidates."""
        return torch.from_numpy(self._inside(q64, self.limits64, (dtype or self.dtype) != torch.float64))

    def clipped_inside_judged(self, q64: np.ndarray, dtype: torch.dtype | None = None) -> tuple[torch.Tensor, np.ndarray]:
        """:meth:`clipped_inside` of ``q64 (n, dof)`` and the float64 values of the result (what the
        judge reads: a float32 ``q`` widened exactly), from the same compiled pass."""
        out64 = np.empty(np.shape(q64))
        return torch.from_numpy(self._inside(q64, self.limits64, (dtype or self.dtype) != torch.float64, out64)), out64

    def wrap_host(self, q64: np.ndarray) -> np.ndarray:
        """``q64 (..., dof)`` as a new float64 array with the continuous joints wrapped to ``(-pi, pi]``
        (numpy's ``atan2(sin q, cos q)``, ``-pi`` moved to ``pi``): :meth:`round_inside`'s wrap, and the
        finish's on the candidates it clips into the limits (a few rows: a fifth of
        :meth:`wrap_continuous`'s three torch operations)."""
        if self._continuous64 is None:
            return np.array(q64, dtype=np.float64)
        return self._inside(q64, self._unbounded, False)

    def _inside(self, q64: np.ndarray, limits: tuple[np.ndarray, np.ndarray], single: bool,
                out64: np.ndarray = _NO_ROWS) -> np.ndarray:
        """``q64 (..., dof)`` clipped into ``limits`` ``(lo, hi)``, its continuous joints wrapped
        (``atan2(sin q, cos q)``, numpy's values), rounded to float32 inside the limits where ``single``: a new
        array, the rest of the work in one compiled pass (:func:`_inside_kernel`); ``out64`` (``(N, dof)``
        float64, or no rows): also given the float64 values of the result."""
        q = np.ascontiguousarray(q64, dtype=np.float64)
        flat = q.reshape(-1, q.shape[-1])
        out = np.empty(flat.shape, dtype=np.float32 if single else np.float64)
        _inside_kernel(flat, *limits, self._wrapped, single, *self._rounding_limits64, out, out64)
        return out.reshape(q.shape)

    @functools.cached_property
    def closed_form(self):
        """The robot's closed-form IK geometry, found from its kinematics once
        (:func:`batchik.solver.analytic.closed_form_geometry`: the UR family's or the Panda's), or
        None. The seeding starts from its branches (``SolveConfig.seeding="library"``)."""
        # Imported on first use (the closed forms import Robot for annotations only: the arrow
        # points one way), not at import: `import batchik.robots` stays free of the solver package.
        from .solver.analytic import closed_form_geometry

        return closed_form_geometry(self)

    @functools.cached_property
    def pinocchio(self):
        """The Pinocchio float64 model of this robot's URDF with its variables
        (:class:`batchik.pinocchio_model.PinocchioModel`: placements, Jacobians, geometry), built on
        first use."""
        from .pinocchio_model import PinocchioModel  # on first use: Pinocchio takes seconds to import

        return PinocchioModel(self)

    @functools.cached_property
    def oracle(self):
        """The Pinocchio float64 verdict on this chain (:class:`batchik.Oracle`: polish, judge,
        collisions) on :attr:`pinocchio`, built on first use."""
        from .oracle import Oracle

        return Oracle(self, self.pinocchio)

    def fk(self, q: torch.Tensor, base_pose: torch.Tensor | None = None) -> torch.Tensor:
        """End-frame poses for ``q (..., dof)`` [rad, m] (a tensor or array of any float dtype,
        computed in the robot's dtype; a tensor on another device is refused): ``(..., 4, 4)`` in the
        base frame, or ``(..., F, 4, 4)`` in ``robot.frames`` order when the robot was loaded with a
        list of frames. A floating base's pose in the world, ``base_pose (..., 7)`` ``[x, y, z, qx,
        qy, qz, qw]`` or ``(..., 4, 4)`` (default the identity), places the poses in the world frame."""
        return kinematics.fk(self, q, base_pose)

    def jacobian(self, q: torch.Tensor, base_pose: torch.Tensor | None = None) -> torch.Tensor:
        """Geometric Jacobians in LOCAL_WORLD_ALIGNED (see ``kinematics.jacobian``): ``(..., 6, dof)``,
        or ``(..., F, 6, dof)`` for a list of frames; for a floating base the joints' columns (the
        base held; :attr:`solver_robot`'s Jacobian also has the base coordinates')."""
        return kinematics.jacobian(self, q, base_pose=base_pose)


BASE_COORDINATES = ("base_x", "base_y", "base_z", "base_rx", "base_ry", "base_rz")
"""The six variables of a floating base in :attr:`Robot.solver_robot`: the root link's position in
the world [m] and its rotation vector ``w`` [rad] (``R = exp(w)``, the SO(3) exponential map)."""


def require_single_frame(robot: Robot, what: str) -> None:
    """Raise :class:`InputError` (argument ``robot``) unless ``robot`` has one end frame on a fixed
    base (``robot.serial``): ``what`` (``"solve_path"``...) is built for those only, so far.
    Public-internal (a non-Robot passes: the caller's own type check names it)."""
    if isinstance(robot, Robot) and not robot.serial:
        extra = " and a floating base" if robot.floating else ""
        raise InputError(
            f"robot: {what} takes a robot of one end frame on a fixed base; {robot.name} has frames "
            f"{list(robot.frames)}{extra} (load it with one ee to use {what})", argument="robot",
        )


def _check_locked(robot: Robot, locked: object) -> dict[str, float]:
    """``locked`` checked against ``robot``'s variables: ``{name: float}`` of the new locks."""
    if not isinstance(locked, Mapping):
        raise InputTypeError(
            f"locked: expected a mapping {{joint name: value [rad or m]}}, got {type(locked).__name__}",
            argument="locked",
        )
    out: dict[str, float] = {}
    for name, value in locked.items():
        if not isinstance(name, str):
            raise InputTypeError(f"locked: joint names must be str, got {name!r} ({type(name).__name__})",
                                 argument="locked")
        try:
            v = check_number("locked", value)
        except (InputError, InputTypeError) as exc:
            raise type(exc)(f"locked: {name!r}: {str(exc).removeprefix('locked: ')}", argument="locked") from None
        if name in robot.locked:
            if v == robot.locked[name]:
                continue  # already locked there
            raise InputError(
                f"locked: {name!r} is already locked at {robot.locked[name]!r}; a lock cannot be changed "
                "(load the robot again to lock it elsewhere)", argument="locked",
            )
        if name in robot.mimic:
            leader = robot.mimic[name][0]
            fix = f"it is locked at {robot.locked[leader]!r}" if leader in robot.locked else f"lock {leader!r} instead"
            raise InputError(
                f"locked: {name!r} is a mimic joint following {leader!r}; lock the leader: {fix}", argument="locked"
            )
        if name not in robot.joint_names:
            close = close_names(name, robot.joint_names)
            hint = f"; close names: {', '.join(close)}" if close else ""
            raise InputError(
                f"locked: {name!r} is not a joint variable of {robot.name} ({robot.base} -> {robot.ee}){hint} "
                f"(variables: {', '.join(robot.joint_names)})", argument="locked",
            )
        i = robot.joint_names.index(name)
        lo, hi = robot.lower64[i], robot.upper64[i]
        if not lo <= v <= hi:
            raise InputError(f"locked: {name!r} = {v!r} is outside its limits [{lo!r}, {hi!r}]", argument="locked")
        out[name] = v
    if out and len(out) == robot.dof:
        raise InputError(
            f"locked: locks every variable of {robot.name} ({', '.join(robot.joint_names)}); "
            "at least one must stay free", argument="locked",
        )
    return out


def lock_variables(src: Robot, values: dict[str, float]) -> Robot:
    """The float64 CPU robot ``src`` with the variables ``values`` turned into constants (checked:
    :meth:`Robot.lock` checks them; the loader locks the joints of zero range). Public-internal."""
    drop = [src.joint_names.index(n) for n in values]
    keep = [i for i in range(src.dof) if i not in drop]
    x = torch.tensor([values[n] for n in values], dtype=torch.float64)
    offset = src.chain_offset + src.chain_map[:, drop] @ x
    k = torch.tensor(keep, dtype=torch.long)
    pick = lambda seq: tuple(seq[i] for i in keep)  # noqa: E731
    return replace(
        src,
        joint_names=pick(src.joint_names),
        joint_types=pick(src.joint_types),
        lower=src.lower[k],
        upper=src.upper[k],
        lower64=pick(src.lower64),
        upper64=pick(src.upper64),
        velocity_limits=src.velocity_limits[k],
        chain_map=src.chain_map[:, k].contiguous(),
        chain_offset=offset,
        locked=MappingProxyType({**src.locked, **values}),
        source=None,
    )


def _forget_chain_caches() -> None:
    """Empty pytorch-kinematics' method caches (``functools.lru_cache`` on ``Chain`` methods, keyed
    by the chain): each holds up to 128 chains alive, ~45 KB per ``load_robot`` until full.
    batchik's kinematics never calls them; a user's own chains only recompute their names."""
    import pytorch_kinematics as pk

    for name in ("get_joint_parameter_names", "get_frame_indices"):
        cached = getattr(pk.Chain, name, None)
        if hasattr(cached, "cache_clear"):
            cached.cache_clear()


def canonical_device(device: torch.device | str) -> torch.device:
    """``device`` with its index filled in (``"cuda"`` -> ``cuda:0``), checked to be usable here
    (:func:`batchik.checks.check_device`)."""
    return checks.check_device("device", device)


def make_generator(generator: torch.Generator | int | None, device: torch.device) -> torch.Generator | None:
    """A ``torch.Generator`` on ``device`` from a generator, an int seed or ``None`` (global RNG)
    (:func:`batchik.checks.check_generator`): :meth:`Robot.sample`'s stream. A solve draws from its
    own, derived from it (:func:`batchik.solver.seeding.solver_generator`)."""
    return checks.check_generator("generator", generator, device)


def check_device(robot: Robot, x: torch.Tensor, name: str) -> None:
    """Raise :class:`InputTypeError` naming the argument ``name`` unless the tensor ``x`` is on the
    robot's device (:func:`batchik.checks.check_on_device`). Public-internal (not in ``__all__``)."""
    checks.check_on_device(name, x, robot.device)


@functools.lru_cache(maxsize=None)
def _below_pi(dtype: torch.dtype) -> float:
    """The largest value of ``dtype`` not above pi (float32's nearest to pi lies above it)."""
    t = torch.tensor(math.pi, dtype=dtype)
    if float(t) > math.pi:
        t = torch.nextafter(t, torch.zeros((), dtype=dtype))
    return float(t)


_HOST_WRAP = (torch.float32, torch.float64)
"""The dtypes :func:`wrap_angles` finishes on the host."""


def _host_wrap(q: torch.Tensor, mask: np.ndarray) -> torch.Tensor | None:
    """:func:`wrap_angles` of a host tensor ``q`` (float32 or float64, no graph) with a host ``mask
    (dof,)`` that has a True: torch's own sin, cos and atan2 on ``q`` as it is (their bits, which
    numpy's and libm's differ from, and which depend on where an element falls in torch's vector
    loop), the ends in :func:`_wrapped_ends`, whose IEEE operations in ``q``'s dtype round as torch's
    do: the same values to the bit (the tests hold them equal), a third of torch's time for a few rows.
    None for a tensor without storage (inside ``torch.func.vmap``): torch's own path takes it."""
    dof = q.shape[-1]
    try:
        x = np.ascontiguousarray(q.numpy().reshape(-1, dof))
    except RuntimeError:
        return None
    w = np.ascontiguousarray(torch.atan2(torch.sin(q), torch.cos(q)).numpy().reshape(-1, dof))
    if q.dtype == torch.float32:
        out = _wrapped_ends(w, x, mask, np.float32(-math.pi), np.float32(2 * math.pi), np.float32(_below_pi(q.dtype)),
                            True)
    else:  # (float64's pi is below pi: no end to move)
        out = _wrapped_ends(w, x, mask, -math.pi, 2 * math.pi, math.pi, False)
    return torch.from_numpy(out.reshape(q.shape))


@njit(cache=True, nogil=True)
def _wrapped_ends(w, q, mask, minus_pi, two_pi, top, below_top):
    """:func:`wrap_angles` after its ``atan2``: ``w = atan2(sin q, cos q)`` and ``q`` ``(N, dof)``, both
    float32 or float64, and the constants in that dtype (torch rounds a Python scalar to the tensor's
    dtype): ``w + 2 pi`` where ``w <= -pi``, then with ``below_top`` ``w - max(w - top, 0)`` (``top``:
    the largest value of the dtype not above pi; NaN kept as torch's ``clamp_min`` keeps it), ``q``
    where ``mask`` is False."""
    out = q.copy()
    zero = top - top
    for i in range(w.shape[0]):
        for j in range(w.shape[1]):
            if mask[j]:
                v = w[i, j]
                if v <= minus_pi:
                    v = v + two_pi
                if below_top:
                    d = v - top
                    v = v - (d if d > zero or d != d else zero)
                out[i, j] = v
    return out


def wrap_angles(q: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``q (..., dof)`` with the joints where ``mask (dof,)`` (bool) is True wrapped to ``(-pi, pi]``
    (``atan2(sin q, cos q)``, differentiable), exactly as float64 reads it: ``-pi`` becomes ``pi``, and in
    float32 (whose nearest value to pi lies above it) the ends become the largest float32 below pi
    and its negative; the others unchanged. Public-internal: the one wrapping of the package;
    :meth:`Robot.wrap_continuous` applies it to a robot's continuous joints."""
    mask = mask.to(device=q.device)
    if q.device.type == "cpu" and q.dtype in _HOST_WRAP and not q.requires_grad:
        m = np.ascontiguousarray(mask.numpy())
        if not m.any():
            return q
        m.flags.writeable = False  # (a view of its own: the robots' masks' compiled signature)
        out = _host_wrap(q, m)
        if out is not None:
            return out
    if not bool(mask.any()):
        return q
    w = torch.atan2(torch.sin(q), torch.cos(q))  # [-pi, pi] in q's dtype
    w = torch.where(w <= -math.pi, w + 2 * math.pi, w)  # (the scalar in q's dtype: -pi rounded as w is)
    top = _below_pi(w.dtype)
    if top != math.pi:  # float32's pi: one ulp down (the shift detached, the gradient kept)
        w = w - (w.detach() - top).clamp_min(0.0)
    return torch.where(mask, w, q)


# The joint-space methods as functions of the robot (``joint_difference(robot, a, b)``), the
# spelling of callers that take the robot as their first argument: the same objects, not twins.
wrap_continuous = Robot.wrap_continuous
joint_difference = Robot.joint_difference
round_inside = Robot.round_inside


@njit(cache=True, nogil=True)
def _inside_kernel(q, lo, hi, mask, single, round_lo, round_hi, out, out64):
    """:meth:`Robot.clipped_inside` into ``out (N, dof)`` (with infinite limits :meth:`Robot.round_inside`'s,
    :meth:`Robot.wrap_host`'s): each joint of ``q (N, dof)`` float64 clipped into ``[lo, hi]`` (NaN kept,
    as numpy's ``minimum(maximum(.))``), a joint where ``mask`` wrapped instead, ``atan2(sin q, cos q)``
    (the C library's functions, numpy's: the tests hold the two and torch's wrap equal), ``-pi`` moved
    to ``pi`` (a continuous joint's limits are infinite: the clip would keep it); ``single``: rounded
    to float32 with a value rounded past ``round_lo``/``round_hi`` moved back by one ulp. The clip, the
    wrap and the rounding of a one-target solve in one call, not numpy's five small operations and a
    kernel's (~15 us of a one-target solve on an arm with continuous joints). ``out64``: where it has
    rows, also each result's float64 value."""
    wide = out64.shape[0] > 0
    for i in range(q.shape[0]):
        for j in range(q.shape[1]):
            if mask[j]:
                x = q[i, j]
                v = math.atan2(math.sin(x), math.cos(x))
                if v <= -math.pi:
                    v = v + 2 * math.pi
            else:
                v = q[i, j]
                if v < lo[j]:
                    v = lo[j]
                elif v > hi[j]:
                    v = hi[j]
            if single:
                r = np.float32(v)
                if np.float64(r) > round_hi[j]:
                    r = np.nextafter(r, np.float32(-np.inf))
                elif np.float64(r) < round_lo[j]:
                    r = np.nextafter(r, np.float32(np.inf))
                out[i, j] = r
                if wide:
                    out64[i, j] = np.float64(r)
            else:
                out[i, j] = v
                if wide:
                    out64[i, j] = v


def check_dtype(dtype: torch.dtype) -> None:
    """Raise :class:`InputTypeError` unless ``dtype`` is one a robot's tensors may have (float32,
    float64). Public-internal: :func:`batchik.loading.load_robot` checks its argument with it."""
    if dtype not in (torch.float32, torch.float64):
        raise InputTypeError(f"dtype: expected torch.float32 or torch.float64, got {dtype}", argument="dtype")
