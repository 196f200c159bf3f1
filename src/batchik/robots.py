"""Robots: URDF reading (yourdfpy), base-to-end chain extraction, the pytorch-kinematics chain.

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
import io
import logging
import math
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING

import numpy as np
import torch
from numba import njit

from . import checks, kinematics
from .checks import check_number
from .errors import (
    EndFrameWarning,
    FrameNotFoundError,
    InputError,
    InputTypeError,
    RobotError,
    URDFError,
    UnsupportedJointError,
    close_names,
)
from .loading import (DESCRIPTION_SUFFIXES, captured_stderr, chain_to_urdf, check_description_file, is_chain,
                      parser_complaint, read_description)
from .registry import example_robot_data_dir, robot_spec

if TYPE_CHECKING:
    import pytorch_kinematics

__all__ = ["Robot", "ChainConstants", "load_robot"]

_SUPPORTED = ("revolute", "continuous", "prismatic", "fixed")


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


@dataclass(frozen=True, eq=False)
class Robot:
    """A URDF's joints from ``base`` to one end frame ``ee`` (a serial chain) or to several
    (``frames``: a tree, a shared trunk once), with its joint limits; the base fixed or floating.

    Attributes:
        name: bundled name, or the description file's stem (``"chain"`` for a pytorch-kinematics chain).
        urdf_path: the description file, URDF, xacro or MJCF (``None`` when built from a string or a chain).
        urdf_xml: the URDF text (the oracle builds its Pinocchio model from it).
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

    def sub_robot(self, frames: tuple[str, ...], frame_dim: bool) -> Robot:
        """The robot of some of this robot's end frames (a group of :attr:`frame_groups`), or of any
        links of its URDF, on the same base (floating if this one's is), its locked joints kept, in
        this robot's dtype and device: ``frame_dim=False`` for one frame on a fixed base gives the
        single-frame robot (the serial fast path). Built once per choice."""
        cache = self.__dict__.setdefault("_sub_robots", {})
        key = (tuple(frames), frame_dim)
        if key not in cache:
            if self.base_coordinates:
                raise RobotError(f"robot: {self.name}'s solver view has no sub-robots; ask the robot you loaded")
            urdf = _read_urdf(self.urdf_xml, self.name)
            paths = [_chain_path(urdf, self.base, f, self.name) for f in frames]
            part = _robot_from_paths(self.name, self.urdf_path, self.urdf_xml, self.base, tuple(frames), paths,
                                     torch.float64, torch.device("cpu"), urdf, frame_dim=frame_dim,
                                     floating=self.floating)
            locks = {n: v for n, v in self.locked.items() if n in part.joint_names}
            cache[key] = (part.lock(locks) if locks else part).to(self.dtype, self.device)
        return cache[key]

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
        return _lock_variables(self.source or self, values).to(self.dtype, self.device)

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> Robot:
        """A copy of this robot whose tensors have ``dtype`` and live on ``device``."""
        dtype = dtype or self.dtype
        device = canonical_device(device) if device is not None else self.device
        _check_dtype(dtype)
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
        return q if self._continuous64 is None else wrap_angles(q, self.continuous)

    def joint_difference(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """``a - b`` ``(..., dof)`` (broadcast) [rad, m], the continuous joints' differences taken
        the short way round (in ``(-pi, pi]``); ``batchik.velocity`` re-exports it as a function."""
        return self.wrap_continuous(a - b)

    def round_inside(self, q64: np.ndarray, dtype: torch.dtype | None = None) -> torch.Tensor:
        """``q64 (..., dof)`` float64 configurations inside the exact limits (``lower64``,
        ``upper64``) as a CPU tensor of ``dtype`` (default the robot's), continuous joints wrapped
        to ``(-pi, pi]`` and every rounded value that lands outside its limit (a continuous
        joint's: outside ``(-pi, pi]``) moved back by one ulp, so that the result stays inside the
        limits Pinocchio judges."""
        q = np.array(q64, dtype=np.float64)
        wrap = self._continuous64
        if wrap is not None:  # as wrap_angles: atan2(sin q, cos q), -pi to pi
            w = np.arctan2(np.sin(q[..., wrap]), np.cos(q[..., wrap]))
            q[..., wrap] = np.where(w <= -math.pi, w + 2 * math.pi, w)
        if (dtype or self.dtype) == torch.float64:  # nothing is rounded
            return torch.from_numpy(q)
        lo, hi = self._rounding_limits64
        return torch.from_numpy(_float32_inside(q.reshape(-1, q.shape[-1]), lo, hi).reshape(q.shape))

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
    def oracle(self):
        """The Pinocchio float64 model of this chain (:class:`batchik.Oracle`), built on first use."""
        from .oracle import Oracle  # on first use: Pinocchio takes seconds to import

        return Oracle(self)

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


def _lock_variables(src: Robot, values: dict[str, float]) -> Robot:
    """The float64 CPU robot ``src`` with the variables ``values`` turned into constants (checked)."""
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


def wrap_angles(q: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``q (..., dof)`` with the joints where ``mask (dof,)`` (bool) is True wrapped to ``(-pi, pi]``
    (``atan2(sin q, cos q)``, differentiable), exactly as float64 reads it: ``-pi`` becomes ``pi``, and in
    float32 (whose nearest value to pi lies above it) the ends become the largest float32 below pi
    and its negative; the others unchanged. Public-internal: the one wrapping of the package;
    :meth:`Robot.wrap_continuous` applies it to a robot's continuous joints."""
    mask = mask.to(device=q.device)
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
def _float32_inside(q, lo, hi):
    """``q (N, dof)`` float64 rounded to float32, a value rounded past its limit ``lo``/``hi``
    ``(dof,)`` moved back by one ulp (:meth:`Robot.round_inside`; compiled: a few rows cost a
    microsecond, not numpy's eight operations)."""
    out = np.empty(q.shape, dtype=np.float32)
    for i in range(q.shape[0]):
        for j in range(q.shape[1]):
            v = np.float32(q[i, j])
            if np.float64(v) > hi[j]:
                v = np.nextafter(v, np.float32(-np.inf))
            elif np.float64(v) < lo[j]:
                v = np.nextafter(v, np.float32(np.inf))
            out[i, j] = v
    return out


def _check_dtype(dtype: torch.dtype) -> None:
    if dtype not in (torch.float32, torch.float64):
        raise InputTypeError(f"dtype: expected torch.float32 or torch.float64, got {dtype}")


def _read_urdf(xml: str, source: str):
    import yourdfpy
    from lxml import etree

    try:
        etree.fromstring(xml.encode())
    except etree.XMLSyntaxError as exc:  # truncated, empty, not XML: say so before yourdfpy retries
        raise URDFError(f"urdf: cannot parse {source}: not well-formed XML ({exc})") from exc
    quiet = logging.getLogger("yourdfpy")  # it logs lxml's complaint, then retries: our error says it
    level = quiet.level
    quiet.setLevel(logging.CRITICAL + 1)
    try:
        urdf = yourdfpy.URDF.load(
            io.BytesIO(xml.encode()),
            build_scene_graph=False,
            load_meshes=False,
            build_collision_scene_graph=False,
            load_collision_meshes=False,
        )
    except Exception as exc:  # lxml, KeyError, ValueError...: all mean the file is not a usable URDF
        raise URDFError(f"urdf: cannot parse {source}: {type(exc).__name__}: {exc}") from exc
    finally:
        quiet.setLevel(level)
    if urdf.robot is None or not urdf.robot.links:
        raise URDFError(f"urdf: {source} has no <link>")
    return urdf


def _chain_path(urdf, base: str, ee: str, source: str) -> list:
    robot = urdf.robot
    for kind, names in (("link", [lk.name for lk in robot.links]), ("joint", [j.name for j in robot.joints])):
        dup = sorted({x for x in names if names.count(x) > 1})
        if dup:
            raise URDFError(f"urdf: {source} has duplicate {kind} names {dup}")
    links = {link.name for link in robot.links}
    parent_joint: dict[str, object] = {}
    for j in robot.joints:
        for end in (j.parent, j.child):
            if end not in links:
                raise URDFError(f"urdf: joint {j.name!r} of {source} names a missing link {end!r}")
        if j.child in parent_joint:
            raise URDFError(
                f"urdf: link {j.child!r} of {source} has two parent joints "
                f"({parent_joint[j.child].name!r}, {j.name!r}): closed kinematic loops are not supported"
            )
        parent_joint[j.child] = j
    if ee not in links:
        raise FrameNotFoundError("ee", ee, links)
    if base not in links:
        raise FrameNotFoundError("base", base, links)
    path = []
    link = ee
    seen = set()
    while link != base:
        if link in seen:
            raise URDFError(f"urdf: {source} has a cycle through link {link!r}")
        seen.add(link)
        j = parent_joint.get(link)
        if j is None:
            raise URDFError(f"base: link {base!r} is not an ancestor of ee {ee!r} in {source}")
        path.append(j)
        link = j.parent
    return path[::-1]


def _rotation_z_to(axis: np.ndarray) -> np.ndarray:
    """A rotation ``A`` with ``A @ [0, 0, 1] = axis`` (unit)."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(axis @ z)
    if c > 1 - 1e-12:
        return np.eye(3)
    if c < -1 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    v = np.cross(z, axis)
    s = np.linalg.norm(v)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / s
    ang = math.atan2(s, c)
    return np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K


def _homog(R: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    return T


def _shown(frames: tuple[str, ...]) -> str:
    return repr(frames[0]) if len(frames) == 1 else str(list(frames))


def _build_pk_chain(paths: list[list], base: str, frames: tuple[str, ...], axes: dict[str, np.ndarray]):
    """The pytorch-kinematics chain of the paths: a ``SerialChain`` for one frame, else the tree
    ``Chain`` of every link on the paths."""
    import pytorch_kinematics as pk
    from pytorch_kinematics.transforms import Transform3d

    root = pk.Frame(base, link=pk.Link(base), joint=pk.Joint())
    made = {base: root}
    for path in paths:
        parent = root
        for j in path:
            if j.child in made:
                parent = made[j.child]
                continue
            parent = made[j.child] = _pk_frame(pk, Transform3d, j, axes, parent)
    chain = pk.Chain(root, dtype=torch.float64)
    return pk.SerialChain(chain, frames[0], dtype=torch.float64) if len(frames) == 1 else chain


def _pk_frame(pk, Transform3d, j, axes: dict[str, np.ndarray], parent):
    """A pk ``Frame`` for URDF joint ``j`` under ``parent``."""
    origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=np.float64)
    kind = {"continuous": "revolute"}.get(j.type, j.type)
    axis = axes[j.name] if kind != "fixed" else (0.0, 0.0, 1.0)
    limits = None if j.limit is None or j.type == "continuous" else (j.limit.lower, j.limit.upper)
    joint = pk.Joint(
        j.name,
        offset=Transform3d(matrix=torch.tensor(origin, dtype=torch.float64), dtype=torch.float64),
        joint_type=kind,
        axis=torch.tensor(axis, dtype=torch.float64),
        dtype=torch.float64,
        limits=limits,
    )
    frame = pk.Frame(j.child, link=pk.Link(j.child), joint=joint)
    parent.children = [*parent.children, frame]
    return frame


def load_robot(
    robot: str | Path | pytorch_kinematics.Chain,
    ee: str | Sequence[str] | None = None,
    base: str | None = None,
    *,
    floating_base: bool | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
    locked: Mapping[str, float] | None = None,
    package_dirs: str | Path | list[str | Path] | None = None,
) -> Robot:
    """Load a bundled robot by name (``batchik robots`` lists them), any URDF, xacro or MJCF file,
    or a pytorch-kinematics chain.

    Args:
        robot: a bundled name (``"panda"``, ``"ur5"``...), the path of a ``.urdf`` file, a
            ``.xacro`` file (expanded) or an MJCF ``.xml`` / ``.mjcf`` file (converted: hinge and
            slide joints, named after the file), or a ``pytorch_kinematics.Chain`` (a
            ``SerialChain``: its own frames), named ``"chain"`` (see :mod:`batchik.loading`).
        ee: end frame (link name); a bundled robot's default, or the URDF's last link of the
            longest chain when not given for a plain URDF (an :class:`EndFrameWarning` lists the
            other leaf links that joints move and the links named as tool frames, ``*tool*``,
            ``*tcp*``, ``*ee*``, ``*end_effector*``..., when there are any: pass ``ee`` to choose).
            A list of link names makes a robot of several end frames of the tree (``robot.frames``,
            in that order): the variables are the movable joints on every path base -> frame, a
            shared trunk once, in order of first appearance; FK, Jacobians, targets and errors gain
            an ``F`` dimension (also for a list of one).
        base: root link of the chain; the bundled default or the URDF's root link.
        floating_base: the root link floats in the world: six more variables (its pose, see
            ``Robot.solver_robot``), targets and poses in the world frame, results with
            ``base_pose``. Needs ``base`` to be the root link. Default: the bundled robot's
            setting (``talos``, ``g1``), else False.
        dtype: ``torch.float32`` or ``torch.float64`` for the robot's tensors.
        device: where they live (``"cpu"``, ``"cuda"``, ``"cuda:1"``...).
        locked: ``{joint name: value [rad or m]}`` variables to hold fixed (see
            :meth:`Robot.lock`); joints of zero range (``lower == upper``) are locked anyway.
        package_dirs: folders holding the packages a xacro file names (``$(find PKG)``,
            ``package://PKG/...`` includes): ``PKG`` is looked up as ``DIR/PKG``.

    Raises:
        UnknownRobotError: neither a bundled name nor an existing file (close names are listed).
        FrameNotFoundError: ``ee`` or ``base`` is not a link (close names are listed).
        URDFError: the file is malformed, holds xacro without being a ``.xacro`` file, ``base`` is
            not an ancestor of ``ee``, a mimic leader's limits and its followers' have no value in
            common, or every joint has zero range.
        UnsupportedJointError: the chain holds a floating or planar joint (or a mimic of one).
        InputError, InputTypeError: a bad ``locked`` (see :meth:`Robot.lock`).
    """
    _check_dtype(dtype)
    chain = is_chain(robot)
    if not chain:
        robot = checks.check_robot_name("robot", robot)
    device = canonical_device(device)
    frame_list = None
    if ee is not None and not isinstance(ee, str):
        if not isinstance(ee, (list, tuple)) or not ee:
            raise InputTypeError(f"ee: expected a link name or a non-empty list of them, got {checks.show_value(ee)}",
                                 argument="ee")
        frame_list = tuple(ee)
        dup = sorted({f for f in frame_list if frame_list.count(f) > 1})
        if dup:
            raise InputError(f"ee: frames listed twice: {dup}", argument="ee")
    for arg, value in (("base", base), *(("ee", f) for f in (frame_list or (ee,)))):
        if value is not None and (not isinstance(value, str) or not value):
            raise InputTypeError(f"{arg}: expected a link name (non-empty str), got {value!r}", argument=arg)
    if floating_base is not None:
        floating_base = checks.check_bool("floating_base", floating_base)
    path = None if chain else Path(robot)
    if chain:  # a pytorch-kinematics Chain: no file, the URDF text it converts to
        name, urdf_path = "chain", None
        default_ee, default_base, default_floating = None, None, False
    elif path.suffix.lower() in DESCRIPTION_SUFFIXES or path.is_file():
        check_description_file(path)  # missing, a directory, a FIFO, empty: said as it is
        name, urdf_path = path.stem, path.resolve()
        default_ee, default_base, default_floating = None, None, False
    else:
        spec = robot_spec(str(robot))
        name, urdf_path = spec.name, example_robot_data_dir() / spec.urdf
        default_ee, default_base, default_floating = spec.ee, spec.base, spec.floating
    xml = chain_to_urdf(robot, "chain") if chain else read_description(urdf_path, package_dirs)
    source = "the chain" if chain else str(urdf_path)
    urdf = _read_urdf(xml, source)
    root = _root_link(urdf, source)
    floating = default_floating if floating_base is None else floating_base
    base = base or default_base or root
    if floating and base != root:
        raise InputError(
            f"base: a floating base is the URDF's root link {root!r}, got base={base!r}", argument="base"
        )
    if frame_list is None:
        if ee is None and isinstance(default_ee, tuple):
            frame_list = default_ee
        else:
            frame_list = (ee or default_ee or _deepest_link(urdf),)
    frame_dim = not isinstance(ee, str) and (ee is not None or isinstance(default_ee, tuple))
    paths = [_chain_path(urdf, base, f, source) for f in frame_list]
    robot = _robot_from_paths(name, urdf_path, xml, base, frame_list, paths, dtype, device, urdf,
                              frame_dim=frame_dim, floating=floating)
    return robot if locked is None else robot.lock(locked)


def _root_link(urdf, source: str) -> str:
    children = {j.child for j in urdf.robot.joints}
    roots = [link.name for link in urdf.robot.links if link.name not in children]
    if len(roots) != 1:
        raise URDFError(f"urdf: {source} must have exactly one root link, found {roots}")
    return roots[0]


def _deepest_link(urdf) -> str:
    children: dict[str, list[str]] = {}
    for j in urdf.robot.joints:
        children.setdefault(j.parent, []).append(j.child)

    def depth(link: str) -> tuple[int, str]:
        kids = children.get(link, [])
        if not kids:
            return 0, link
        d, leaf = max(depth(k) for k in kids)
        return d + 1, leaf

    leaf = depth(_root_link(urdf, "the URDF"))[1]
    # Leaves that movable joints drive are the candidate end frames: several means a guess.
    parent = {j.child: j for j in urdf.robot.joints}

    def driven(link: str) -> bool:
        while link in parent:
            if parent[link].type != "fixed":
                return True
            link = parent[link].parent
        return False

    leaves = sorted(lk.name for lk in urdf.robot.links if lk.name not in children and driven(lk.name))
    # A tool frame is often not a leaf (TIAGo Pro's arm_right_tool_link carries the gripper): links
    # named as one are candidates too (listed apart from the leaves).
    tools = sorted(lk.name for lk in urdf.robot.links
                   if lk.name in children and driven(lk.name) and _names_tool_frame(lk.name))
    if len(leaves) + len(tools) > 1:
        def show(names):
            return ", ".join(names[:12]) + (f" and {len(names) - 12} more" if len(names) > 12 else "")

        which = (f"the deepest of the {len(leaves)} leaf links that joints move ({show(leaves)})" if len(leaves) > 1
                 else "the only leaf link that joints move")
        named = f"; links named as tool frames: {show(tools)}" if tools else ""
        warnings.warn(f"ee: not given; took {leaf!r}, {which}{named}; pass ee= (--ee) to choose",
                      EndFrameWarning, stacklevel=3)
    return leaf


_TOOL_WORDS = frozenset({"tool", "tcp", "ee", "eef", "end", "effector", "endeffector", "flange"})
"""Words of a link name (split at ``_``, ``-``, ``.``, digits and camelCase) that name a tool frame."""


def _names_tool_frame(name: str) -> bool:
    """Whether a link's name says it is a tool frame: ``arm_tool_link``, ``tool0``, ``panda_hand_tcp``,
    ``link_eef``, ``ee_link``, ``j2s6s200_end_effector``, ``EndEffector`` (not ``gripper_finger``)."""
    words = re.split(r"[^a-z]+", re.sub(r"([a-z])([A-Z])", r"\1_\2", name).lower())
    return not _TOOL_WORDS.isdisjoint(words)


def _root_leader(urdf, j, source: str) -> tuple[object, float, float]:
    """The joint that ``j`` (a mimic follower) finally follows, and the composed ``multiplier``
    and ``offset``: ``q_j = multiplier * q_leader + offset``."""
    joints = {x.name: x for x in urdf.robot.joints}
    mult, off, seen, cur = 1.0, 0.0, [j.name], j
    while cur.mimic is not None:
        m = 1.0 if cur.mimic.multiplier is None else float(cur.mimic.multiplier)
        o = 0.0 if cur.mimic.offset is None else float(cur.mimic.offset)
        if not (math.isfinite(m) and math.isfinite(o)) or m == 0.0:
            raise URDFError(f"urdf: joint {cur.name!r} of {source} has <mimic multiplier={m} offset={o}>; "
                            "wanted finite values and a non-zero multiplier")
        mult, off = mult * m, mult * o + off  # q_cur = m q_next + o, composed into q_j
        nxt = joints.get(cur.mimic.joint)
        if nxt is None:
            raise URDFError(f"urdf: joint {cur.name!r} of {source} mimics {cur.mimic.joint!r}, which is not a joint")
        if nxt.name in seen:
            raise URDFError(f"urdf: the mimic joints {seen} of {source} follow each other in a cycle")
        seen.append(nxt.name)
        cur = nxt
    if cur.type not in ("revolute", "continuous", "prismatic"):
        raise UnsupportedJointError(f"urdf: joint {j.name!r} mimics {cur.name!r} of type {cur.type!r}; "
                                    "a leader must be revolute, continuous or prismatic")
    return cur, mult, off


def _own_limits(j) -> tuple[float, float, float]:
    """``lower, upper, velocity`` of one movable URDF joint (continuous: infinite limits)."""
    if j.type == "continuous":
        lo, hi = -math.inf, math.inf
    else:
        if j.limit is None or j.limit.lower is None or j.limit.upper is None:
            raise URDFError(f"urdf: {j.type} joint {j.name!r} has no <limit lower= upper=>")
        lo, hi = float(j.limit.lower), float(j.limit.upper)
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
            raise URDFError(f"urdf: joint {j.name!r} has limits [{lo}, {hi}]; wanted finite lower <= upper")
    v = j.limit.velocity if j.limit is not None and j.limit.velocity else math.inf
    return lo, hi, float(v)


def _tree_joints(base: str, frames: tuple[str, ...], paths: list[list]):
    """The movable joints of the paths base -> frame, each once in order of first appearance, with
    the constant transforms of :class:`ChainConstants`: ``(joints, axes, parents, offsets,
    frame_parents, frame_offsets)``."""
    index: dict[str, int] = {}
    joints, axes, parents, offsets = [], [], [], []
    frame_parents, frame_offsets = [], []
    for ee, path in zip(frames, paths):
        acc, parent = np.eye(4), -1  # the transform since the last movable joint's segment frame
        for j in path:
            if j.type not in _SUPPORTED:
                raise UnsupportedJointError(
                    f"urdf: joint {j.name!r} is of type {j.type!r} on the chain {base!r} -> {ee!r}; "
                    f"supported: {', '.join(_SUPPORTED)}"
                )
            acc = acc @ (np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=np.float64))
            if j.type == "fixed":
                continue
            if j.name not in index:
                axis = np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=np.float64)
                norm = np.linalg.norm(axis)
                if not np.isfinite(norm) or norm < 1e-9:
                    raise URDFError(f"urdf: joint {j.name!r} has a zero or invalid axis {axis.tolist()}")
                index[j.name] = len(joints)
                joints.append(j)
                axes.append(axis / norm)
                parents.append(parent)
                offsets.append(acc @ _homog(_rotation_z_to(axes[-1])))
            i = index[j.name]
            acc, parent = _homog(_rotation_z_to(axes[i])).T.copy(), i
        frame_parents.append(parent)
        frame_offsets.append(acc)
    return joints, axes, parents, offsets, frame_parents, frame_offsets


def _robot_from_paths(name, urdf_path, xml, base, frames, paths, dtype, device, urdf, frame_dim=False,
                      floating=False) -> Robot:
    ee = frames[0]
    chain_names, chain_types = [], []
    prismatic = []
    # Variables in order of the first chain joint they drive: name -> [type, lo, hi, vel, integral]
    variables: dict[str, list] = {}
    drive: list[tuple[str, float, float]] = []  # per chain joint: (variable, multiplier, offset)
    mimic: dict[str, tuple[str, float, float]] = {}
    movable, axes, parents, offsets, frame_parents, frame_offsets = _tree_joints(base, frames, paths)
    for j in movable:
        lo, hi, v = _own_limits(j)
        if j.mimic is None:
            leader, mult, off = j, 1.0, 0.0
        else:
            leader, mult, off = _root_leader(urdf, j, str(urdf_path))
            mimic[j.name] = (leader.name, mult, off)
        if leader.name not in variables:
            variables[leader.name] = [leader.type, *_own_limits(leader), True]
        var = variables[leader.name]
        if j is not leader:
            # the follower's limits, mapped back onto the leader: both must hold
            a, b = (lo - off) / mult, (hi - off) / mult
            var[1], var[2] = max(var[1], min(a, b)), min(var[2], max(a, b))
            var[3] = min(var[3], abs(v / mult))
            var[4] = var[4] and j.type == "continuous" and float(mult).is_integer()
            if var[1] > var[2]:
                raise URDFError(
                    f"urdf: joint {leader.name!r} cannot keep its mimic follower {j.name!r} inside its "
                    f"limits [{lo}, {hi}]: no value of {leader.name!r} satisfies both"
                )
        drive.append((leader.name, mult, off))
        chain_names.append(j.name)
        chain_types.append(j.type)
        prismatic.append(j.type == "prismatic")
    if not chain_names:
        raise URDFError(f"urdf: no movable joint between base {base!r} and ee {_shown(frames)}")
    names = list(variables)
    types = []
    for n in names:  # a continuous leader that must not be wrapped is a revolute joint without limits
        t, lo, hi, _, integral = variables[n]
        types.append("revolute" if t == "continuous" and not (integral and math.isinf(lo) and math.isinf(hi)) else t)
    chain_map = torch.zeros(len(chain_names), len(names), dtype=torch.float64)
    chain_offset = torch.zeros(len(chain_names), dtype=torch.float64)
    for i, (n, mult, off) in enumerate(drive):
        chain_map[i, names.index(n)] = mult
        chain_offset[i] = off
    constants = ChainConstants(
        frames=torch.tensor(np.stack(offsets + frame_offsets), dtype=torch.float64),
        prismatic=torch.tensor(prismatic, dtype=torch.bool),
        parents=tuple(parents),
        frame_parents=tuple(frame_parents),
    )
    chain = _build_pk_chain(paths, base, frames, dict(zip(chain_names, axes)))
    lower = [variables[n][1] for n in names]
    upper = [variables[n][2] for n in names]
    robot = Robot(
        name=name,
        urdf_path=urdf_path,
        urdf_xml=xml,
        base=base,
        ee=ee,
        joint_names=tuple(names),
        joint_types=tuple(types),
        lower=torch.tensor(lower, dtype=torch.float64),
        upper=torch.tensor(upper, dtype=torch.float64),
        lower64=tuple(lower),
        upper64=tuple(upper),
        velocity_limits=torch.tensor([variables[n][3] for n in names], dtype=torch.float64),
        chain_joint_names=tuple(chain_names),
        chain_joint_types=tuple(chain_types),
        chain_map=chain_map,
        chain_offset=chain_offset,
        locked=MappingProxyType({}),
        mimic=MappingProxyType(mimic),
        constants=constants,
        chain=chain,
        dtype=torch.float64,
        device=torch.device("cpu"),
        frames=tuple(frames),
        frame_dim=frame_dim,
        floating=floating,
    )
    zero = {n: lo for n, lo, hi in zip(names, lower, upper) if lo == hi}  # zero range: locked at that value
    if zero and len(zero) == len(names):
        raise URDFError(
            f"urdf: every movable joint between base {base!r} and ee {_shown(frames)} has zero range (lower == upper: "
            f"{', '.join(f'{n} = {v!r}' for n, v in zero.items())}); there is nothing to solve"
        )
    if zero:
        robot = _lock_variables(robot, zero)
    robot = robot.to(dtype=dtype, device=device)
    chatter: list[str] = []
    try:
        with captured_stderr() as chatter:  # urdfdom's own lines: the first goes into the error
            robot.oracle  # Pinocchio must read the same URDF: fail here, not at the first solve
    except RobotError:  # the oracle's own verdict (a mimic leader above the base...): as it is
        raise
    except Exception as exc:  # Pinocchio raises plain ValueError/RuntimeError for bad XML
        raise URDFError(f"urdf: Pinocchio cannot build a model of {urdf_path}: {exc}{parser_complaint(chatter)}"
                        ) from exc
    return robot
