"""The centre of mass of a floating-base robot: at a target point, or over a support polygon.

Mass model (:func:`mass_model`). The CoM is ``pinocchio.centerOfMass``'s: every body of the whole
URDF (fixed links merged into their parent joint's body, as Pinocchio's parser does), the joints that
are no variable held at their neutral values, hence rigid with the nearest variable joint above them
(or with the base). So the robot is a few rigid groups, one per segment of the solver's tree
(``robots.ChainConstants``): group ``i`` of mass ``m_i`` with its CoM at ``c_i`` in segment ``i``'s
frame (measured once, from Pinocchio's body CoMs and the tree's segment frames at the neutral
configuration). Then ``c = sum_i (m_i / M) x_i`` with ``x_i = p_i + R_i c_i``, and its Jacobian is the
mass-weighted sum of the groups' point Jacobians: joint ``j``'s column is ``z_j x (X_j - mu_j o_j)``
(revolute; ``mu_j z_j`` prismatic) with ``mu_j`` the mass fraction below joint ``j`` and ``X_j`` the
mass-weighted sum of its groups' CoMs; the floating base's columns ``[I, -[c - p_b]x J_l(w)]``.

Tasks (:class:`CenterOfMassTask`):

* a target point ``c_t (N, 3)`` [m]: ``e = w (c - c_t)``, ``pos_err = |c - c_t|``;
* a support polygon: the convex hull, in the ground plane (world xy), of the sole rectangles of
  the contact frames at their current placements (a rectangle is the bottom face of the link's
  URDF collision box when it has one, else the bottom points of its contact spheres where its
  collision geometry is three or more spheres, else :data:`DEFAULT_SOLE` centred on the frame, in
  its xy plane), shrunk by ``margin``. With ``d`` the signed distance of the CoM's projection to the hull
  (negative inside: the largest of the edges' line distances; outside: the distance to the nearest
  edge), the residual is the inequality ``e = w max(0, d + margin)`` (zero inside), its Jacobian
  ``w u^T (J_c - (1 - s) J_i - s J_j)`` (xy rows): ``u`` the unit direction from the nearest
  boundary point ``(1 - s) x_i + s x_j`` of edge ``(i, j)`` (for the line distance inside: the edge's
  outward normal, ``s`` the projection's parameter), ``J_i`` the corners' Jacobians, exact where the
  hull's edges stay the same. ``pos_err = max(0, d + margin)``.

``rot_err`` is 0. The judge recomputes the CoM with ``pinocchio.centerOfMass`` and the hull from
Pinocchio's placements (Andrew's monotone chain, point-in-polygon and segment distances), in float64.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin
import torch

from ..kinematics import tree_segments
from ..lie import so3_left_jacobian
from .frame import Evaluation

__all__ = ["MassModel", "mass_model", "CenterOfMassTask", "sole_corners", "DEFAULT_SOLE", "com_and_jacobian"]

DEFAULT_SOLE = (0.20, 0.10)
"""Length (along the frame's x) and width (y) [m] of a contact frame's sole rectangle, centred on
the frame's origin in its xy plane, where the link has no collision box (a humanoid's foot: Talos'
is about 0.21 x 0.13 m)."""


@dataclass(frozen=True, eq=False)
class MassModel:
    """The rigid groups of a floating robot's mass (see the module docstring).

    Attributes:
        segment: ``(G,)`` the tree segment (chain joint index, -1: the base) each group rides on.
        weights: ``(G,)`` ``m_i / M``.
        offsets: ``(G, 3)`` the group's CoM in its segment's frame [m].
        moves: ``(G, n_chain)`` True where chain joint ``j`` moves group ``i``.
        total_mass: ``M`` [kg].
    """

    segment: tuple[int, ...]
    weights: torch.Tensor
    offsets: torch.Tensor
    moves: torch.Tensor
    total_mass: float

    def to(self, dtype=None, device=None) -> MassModel:
        return replace(self, weights=self.weights.to(dtype=dtype, device=device),
                       offsets=self.offsets.to(dtype=dtype, device=device), moves=self.moves.to(device=device))


def _segments(robot, x: torch.Tensor):
    """Every segment frame of ``robot``'s tree at ``x (N, n)`` (its variables, the floating base's
    coordinates first): ``R (N, n_chain, 3, 3)``, ``p (N, n_chain, 3)``, the joint axes and origins
    ``(N, n_chain, 3)``, the base's ``R_b (N, 3, 3)``, ``p_b (N, 3)`` (the pass of
    ``kinematics.frame_states``, keeping the segments)."""
    seg_R, seg_p, axes, origins, Rb, pb, _ = tree_segments(robot, x)
    return torch.stack(seg_R, 1), torch.stack(seg_p, 1), torch.stack(axes, 1), torch.stack(origins, 1), Rb, pb


def mass_model(robot) -> MassModel:
    """The :class:`MassModel` of a floating robot's ``solver_robot`` (built once per robot, in its
    dtype and device)."""
    cache = robot.__dict__.setdefault("_mass_model", {})
    if "m" in cache:
        return cache["m"]
    r64 = robot if robot.dtype == torch.float64 else robot.to(dtype=torch.float64)
    oracle = robot.oracle
    model = oracle.model
    data = model.createData()
    x0 = r64.neutral().cpu()[None]
    pin.forwardKinematics(model, data, oracle.to_pinocchio(x0[0].numpy()))
    R, p, _, _, Rb, pb = _segments(r64.to(device="cpu"), x0)
    chain = {name: i for i, name in enumerate(robot.chain_joint_names)}
    groups: dict[int, list] = {}
    for j in range(1, model.njoints):
        inertia = model.inertias[j]
        if inertia.mass <= 0:
            continue
        k = j
        while k > 0 and model.names[k] not in chain:
            k = model.parents[k]
        seg = chain[model.names[k]] if k > 0 else -1
        Rs, ps = (Rb[0], pb[0]) if seg < 0 else (R[0, seg], p[0, seg])
        world = data.oMi[j].act(inertia.lever)
        local = Rs.numpy().T @ (np.asarray(world) - ps.numpy())
        groups.setdefault(seg, []).append((inertia.mass, local))
    M = sum(m for g in groups.values() for m, _ in g)
    segs = sorted(groups)
    weights = [sum(m for m, _ in groups[s]) for s in segs]
    offsets = [sum(m * c for m, c in groups[s]) / w for s, w in zip(segs, weights)]
    n_chain = len(robot.constants.parents)
    moves = torch.zeros(len(segs), n_chain, dtype=torch.bool)
    for g, s in enumerate(segs):
        while s >= 0:
            moves[g, s] = True
            s = robot.constants.parents[s]
    out = MassModel(tuple(segs), torch.tensor(weights, dtype=torch.float64) / M,
                    torch.tensor(np.stack(offsets), dtype=torch.float64), moves, float(M))
    cache["m"] = out.to(robot.dtype, robot.device)
    return cache["m"]


def com_and_jacobian(robot, mass: MassModel, x: torch.Tensor, jacobian: bool = True):
    """The CoM ``c (N, 3)`` [m] (world frame) of the floating ``solver_robot`` at ``x (N, n)`` and,
    if asked, its Jacobian ``(N, 3, n)`` (see the module docstring)."""
    R, p, z, o, Rb, pb = _segments(robot, x)
    segR = torch.cat([Rb[:, None], R], 1)  # (N, 1 + n_chain, ...): index 0 the base
    segp = torch.cat([pb[:, None], p], 1)
    idx = torch.tensor([s + 1 for s in mass.segment], device=x.device)
    X = segp[:, idx] + (segR[:, idx] @ mass.offsets[None, :, :, None])[..., 0]  # (N, G, 3)
    wX = mass.weights[None, :, None] * X
    c = wX.sum(1)
    if not jacobian:
        return c, None
    moves = mass.moves.to(x.dtype)  # (G, n_chain)
    Xj = torch.einsum("ngk,gj->njk", wX, moves)  # (N, n_chain, 3)
    mu = mass.weights @ moves  # (n_chain,)
    cols = torch.cross(z, Xj - mu[None, :, None] * o, dim=-1)
    if any(robot.constants.prismatic_flags):
        cols = torch.where(robot.constants.prismatic[None, :, None], mu[None, :, None] * z, cols)
    Jc = cols.transpose(1, 2)  # (N, 3, n_chain)
    if robot.locked or robot.mimic:  # (as kinematics.chain_values maps a floating robot's joints)
        Jc = Jc @ robot.chain_map
    Jl = so3_left_jacobian(x[:, 3:6])
    d = (c - pb)[:, :, None].expand_as(Jl)
    eye = torch.eye(3, dtype=x.dtype, device=x.device).expand_as(Jl)
    return c, torch.cat([eye, torch.cross(Jl, d, dim=1), Jc], dim=-1)


def sole_corners(robot, frame: str) -> np.ndarray:
    """``(K, 3)`` the corners [m] of ``frame``'s sole in the frame's axes: the bottom face of the
    link's URDF collision box if it has one (``K = 4``); else, for a link whose collision geometry
    holds three or more spheres, the bottom points of its lowest spheres (G1's feet: four 5 mm contact
    spheres, 17 x 5-6 cm, 12 cm of it ahead of the ankle, which a rectangle centred on the frame
    misplaces); else :data:`DEFAULT_SOLE` centred on its origin."""
    root = ET.fromstring(robot.urdf_xml)
    for link in root.iter("link"):
        if link.get("name") != frame:
            continue
        spheres = _contact_spheres(link)
        for col in link.findall("collision"):
            box = col.find("geometry/box")
            if box is None:
                continue
            sx, sy, sz = (float(v) for v in box.get("size").split())
            origin = col.find("origin")
            xyz = np.zeros(3) if origin is None else np.array([float(v) for v in origin.get("xyz", "0 0 0").split()])
            rpy = np.zeros(3) if origin is None else np.array([float(v) for v in origin.get("rpy", "0 0 0").split()])
            Rb = pin.rpy.rpyToMatrix(*rpy)
            local = np.array([[sx / 2 * a, sy / 2 * b, -sz / 2] for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))])
            return xyz + local @ Rb.T
        if len(spheres) >= 3:
            return spheres
    lx, ly = DEFAULT_SOLE
    return np.array([[lx / 2 * a, ly / 2 * b, 0.0] for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))])


def _contact_spheres(link) -> np.ndarray:
    """``(K, 3)`` the bottom points (in the link's axes) of a URDF link's collision spheres that lie
    lowest (within 1 mm of the lowest), none where it has other collision geometry."""
    points = []
    for col in link.findall("collision"):
        sphere = col.find("geometry/sphere")
        if sphere is None:
            return np.zeros((0, 3))
        origin = col.find("origin")
        xyz = np.zeros(3) if origin is None else np.array([float(v) for v in origin.get("xyz", "0 0 0").split()])
        points.append(xyz - [0.0, 0.0, float(sphere.get("radius"))])
    if not points:
        return np.zeros((0, 3))
    points = np.array(points)
    return points[points[:, 2] <= points[:, 2].min() + 1e-3]


def _polygon_distance(c: torch.Tensor, P: torch.Tensor):
    """Signed distance ``d (N,)`` of points ``c (N, 2)`` to the convex hull of ``P (N, K, 2)``
    (negative inside) with its derivative's pieces: the unit direction ``u (N, 2)``, the nearest
    edge's corners ``i, j (N,)`` and parameter ``s (N,)`` (see the module docstring). Batched: an
    ordered pair of corners is a hull edge where every corner lies on its left."""
    N, K, _ = P.shape
    ii, jj = torch.meshgrid(torch.arange(K, device=P.device), torch.arange(K, device=P.device), indexing="ij")
    keep = ii != jj
    ii, jj = ii[keep], jj[keep]  # (E,)
    Pi, Pj = P[:, ii], P[:, jj]  # (N, E, 2)
    e = Pj - Pi
    L = e.norm(dim=-1)
    scale = P.detach().abs().amax(dim=(1, 2)).clamp_min(1.0)[:, None]
    eps = 64 * torch.finfo(P.dtype).eps * scale
    Ls = L.clamp_min(torch.finfo(P.dtype).tiny)
    t = e / Ls[..., None]
    nrm = torch.stack([t[..., 1], -t[..., 0]], dim=-1)  # right of the edge: outward for a hull edge
    side = ((P[:, None] - Pi[:, :, None]) * nrm[:, :, None]).sum(-1)  # (N, E, K)
    edge = (L > eps) & (side <= eps[..., None]).all(-1)
    rel = c[:, None] - Pi  # (N, E, 2)
    h = (rel * nrm).sum(-1)
    a = (rel * t).sum(-1)
    inf = torch.full_like(h, math.inf)
    # (argmax and a gather: min/max with indices over a dimension cost milliseconds on these small tensors)
    h_edges = torch.where(edge, h, -inf)
    e_in = h_edges.argmax(1)
    h_max = h_edges.gather(1, e_in[:, None])[:, 0]
    s_seg = (a / Ls).clamp(0, 1)
    near = Pi + s_seg[..., None] * e
    dist = (c[:, None] - near).norm(dim=-1)
    d_edges = torch.where(edge, dist, inf)
    e_out = d_edges.argmin(1)
    d_out = d_edges.gather(1, e_out[:, None])[:, 0]
    inside = h_max <= 0
    k = torch.where(inside, e_in, e_out)
    rows = torch.arange(N, device=P.device)
    d = torch.where(inside, h_max, d_out)
    diff = c - near[rows, k]
    u_out = diff / d_out.clamp_min(torch.finfo(P.dtype).tiny)[:, None]
    u = torch.where(inside[:, None], nrm[rows, k], u_out)
    s = torch.where(inside, a[rows, k] / Ls[rows, k], s_seg[rows, k])
    return d, u, ii[k], jj[k], s


@dataclass(frozen=True, eq=False)
class CenterOfMassTask:
    """The CoM at a target point or inside a support polygon (see the module docstring).

    Attributes:
        mass: the robot's :class:`MassModel`.
        target: ``(N, 3)`` target points [m], or None for a support polygon.
        support: the support frames' indices in the robot's end frames.
        corners: ``(len(support), K, 3)`` each support frame's sole corners in its axes [m]
            (:func:`sole_corners`).
        margin: [m] the CoM's projection at least this far inside the polygon.
        weight: the residual's weight [1/m].
        n_rows: ``N`` (a polygon's task has no per-row data).
        pos_scale: the solve's pos_tol over this task's own.
    """

    mass: MassModel
    target: torch.Tensor | None = None
    support: tuple[int, ...] = ()
    corners: torch.Tensor | None = None
    margin: float = 0.0
    weight: float = 1.0
    n_rows: int = 0
    pos_scale: float = 1.0
    rot_scale: float = 1.0
    name: str = "com"

    judges_rotation = False

    # ----- torch ----------------------------------------------------------------------------------
    def evaluate(self, R, p, J=None, x=None, robot=None) -> Evaluation:
        from .relative import dense_jacobian

        c, Jc = com_and_jacobian(robot, self.mass, x, J is not None)
        zero = c.new_zeros(c.shape[0])
        if self.target is not None:
            diff = c - self.target
            return Evaluation(self.weight * diff, None if Jc is None else self.weight * Jc,
                              diff.detach().norm(dim=-1), zero)
        P, Jp = self._corners(R, p, None if J is None else [dense_jacobian(J, f) for f in self.support])
        r, Jr = _support_residual(c, Jc, P, Jp, self.margin)
        return Evaluation(self.weight * r, None if Jr is None else self.weight * Jr, r.detach()[:, 0], zero)

    def _corners(self, R, p, Js):
        """World corners ``(N, K, 3)`` of the support soles and, given the frames' Jacobians, theirs
        ``(N, K, 3, n)`` (``J_v - [R s]x J_w``)."""
        from ..lie import skew

        pts, jacs = [], []
        for k, f in enumerate(self.support):
            off = (R[:, f][:, None] @ self.corners[k][None, :, :, None])[..., 0]  # (N, 4, 3)
            pts.append(p[:, f][:, None] + off)
            if Js is not None:
                Jf = Js[k]
                jacs.append(Jf[:, None, :3] - skew(off) @ Jf[:, None, 3:])
        return torch.cat(pts, 1), (None if Js is None else torch.cat(jacs, 1))

    # ----- float64, Pinocchio ----------------------------------------------------------------------
    def _com64(self, q, oracle, jacobian: bool):
        data = oracle.__dict__.get("_com_data")
        if data is None:  # (its own data: the oracle's holds the frames' pass)
            data = oracle.__dict__["_com_data"] = oracle.model.createData()
        n = len(q)
        c = np.empty((n, 3))
        Jc = np.empty((n, 3, q.shape[1])) if jacobian else None
        for b in range(n):
            qp = oracle.to_pinocchio(q[b])
            if jacobian:
                Jm = pin.jacobianCenterOfMass(oracle.model, data, qp)
                c[b] = data.com[0]
                J6 = np.zeros((6, Jm.shape[1]))
                J6[:3] = Jm
                Jc[b] = oracle.fold(J6, q[b])[:3]
            else:
                c[b] = pin.centerOfMass(oracle.model, data, qp)
        return c, Jc

    def residual64(self, R, p, J=None, q=None, oracle=None):
        c, Jc = self._com64(q, oracle, J is not None)
        if self.target is not None:
            e = self.weight * (c - self._target64())
            return e, None if Jc is None else self.weight * Jc
        t = lambda a: None if a is None else torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
        Js = None if J is None else [t(J[:, f]) for f in self.support]
        P, Jp = self.to(torch.float64, "cpu")._corners(t(R), t(p), Js)
        r, Jr = _support_residual(t(c), t(Jc), P, Jp, self.margin)
        return self.weight * r.numpy(), None if Jr is None else self.weight * Jr.numpy()

    def _target64(self) -> np.ndarray:
        return self.target.detach().double().cpu().numpy()

    def judge(self, R, p, q=None, oracle=None) -> tuple[np.ndarray, np.ndarray]:
        """``pos_err (N,)``: ``|c - c_t|``, or how far the CoM's ground projection lies outside the
        support polygon shrunk by the margin [m]; ``rot_err`` 0. From ``pinocchio.centerOfMass`` and
        Pinocchio's placements ``R``, ``p`` of the support frames, float64."""
        c, _ = self._com64(q, oracle, False)
        zero = np.zeros(len(c))
        if self.target is not None:
            return np.linalg.norm(c - self._target64(), axis=-1), zero
        corners = self.corners.detach().double().cpu().numpy()
        out = np.empty(len(c))
        for b in range(len(c)):
            pts = np.concatenate([p[b, f] + corners[k] @ R[b, f].T for k, f in enumerate(self.support)])[:, :2]
            out[b] = max(0.0, _signed_distance_ref(c[b, :2], _hull(pts)) + self.margin)
        return out, zero

    # ----- rows, dtype, device ------------------------------------------------------------------
    @property
    def rows(self) -> int:
        return self.n_rows

    def take(self, index) -> CenterOfMassTask:
        n = len(torch.arange(self.n_rows)[index.cpu() if isinstance(index, torch.Tensor) else index])
        return replace(self, n_rows=n, target=None if self.target is None else self.target[index])

    def cat(self, other: CenterOfMassTask) -> CenterOfMassTask:
        target = None if self.target is None else torch.cat([self.target, other.target.to(self.target.device)])
        return replace(self, n_rows=self.n_rows + other.n_rows, target=target)

    def to(self, dtype=None, device=None) -> CenterOfMassTask:
        return replace(self, mass=self.mass.to(dtype, device),
                       target=None if self.target is None else self.target.to(dtype=dtype, device=device),
                       corners=None if self.corners is None else self.corners.to(dtype=dtype, device=device))

    def describe(self) -> dict:
        out = {"kind": "com", "weight": self.weight}
        if self.target is None:
            out.update(support=list(self.support), margin=self.margin)
        return out


def _support_residual(c, Jc, P, Jp, margin: float):
    """``r (N, 1) = max(0, d + margin)`` and its Jacobian ``(N, 1, n)`` for the CoM ``c (N, 3)``
    (Jacobian ``Jc (N, 3, n)``) and the sole corners ``P (N, K, 3)`` (``Jp (N, K, 3, n)``)."""
    d, u, i, j, s = _polygon_distance(c[:, :2], P[..., :2])
    over = d + margin
    r = over.clamp_min(0)[:, None]
    if Jc is None:
        return r, None
    rows = torch.arange(len(c), device=c.device)
    Jb = (1 - s)[:, None, None] * Jp[rows, i, :2] + s[:, None, None] * Jp[rows, j, :2]  # (N, 2, n)
    Jr = (u[:, None, :] @ (Jc[:, :2] - Jb)) * (over > 0).to(c.dtype)[:, None, None]
    return r, Jr


def _hull(pts: np.ndarray) -> np.ndarray:
    """The convex hull ``(H, 2)`` of ``pts (K, 2)``, counter-clockwise (Andrew's monotone chain)."""
    pts = sorted(map(tuple, pts))

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for pt in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], pt) <= 0:
            lower.pop()
        lower.append(pt)
    for pt in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], pt) <= 0:
            upper.pop()
        upper.append(pt)
    return np.array(lower[:-1] + upper[:-1])


def _signed_distance_ref(x: np.ndarray, hull: np.ndarray) -> float:
    """Signed distance [m] of ``x (2,)`` to the counter-clockwise convex polygon ``hull``: minus the
    distance to the boundary inside, the distance to the polygon outside."""
    n = len(hull)
    inside = True
    best = math.inf
    for k in range(n):
        a, b = hull[k], hull[(k + 1) % n]
        e = b - a
        if e[0] * (x[1] - a[1]) - e[1] * (x[0] - a[0]) < 0:  # right of a counter-clockwise edge
            inside = False
        t = min(1.0, max(0.0, float(np.dot(x - a, e) / np.dot(e, e))))
        best = min(best, float(np.linalg.norm(x - (a + t * e))))
    return -best if inside else best


def center_of_mass_task(robot, spec, rows: int, *, pos_tol: float, where: str = "extra_tasks") -> CenterOfMassTask:
    """The :class:`CenterOfMassTask` of a ``batchik.problem.CenterOfMass`` ``spec`` for a floating
    ``robot``'s ``solver_robot`` (whose end frames hold the support frames), ``rows`` targets."""
    from ..errors import InputError

    if not robot.floating:
        raise InputError(f"{where}: CenterOfMass: {robot.name} has a fixed base, which holds any centre of mass; "
                         "balance is a floating base's task (load the robot with floating_base=True)", argument=where)
    solver = robot.solver_robot
    mass = mass_model(solver)
    target = None
    if spec.targets is not None:
        t = spec.targets
        target = (t.detach() if isinstance(t, torch.Tensor) else torch.as_tensor(np.asarray(t)))
        target = target.to(dtype=torch.float64, device=robot.device)
        if target.ndim == 1:
            target = target[None]
        if target.shape[0] == 1:  # one point for every row
            target = target.expand(rows, 3).contiguous()
        if target.shape[0] != rows:
            raise InputError(f"{where}: CenterOfMass has {target.shape[0]} targets, the solve {rows}", argument=where)
    support, corners = (), None
    if spec.support is not None:
        missing = [f for f in spec.support if f not in robot.frames]
        if missing:
            raise InputError(f"{where}: CenterOfMass: support frame {missing[0]!r} is no end frame of this robot "
                             f"(frames: {list(robot.frames)}); give the task in a task list", argument=where)
        support = tuple(robot.frames.index(f) for f in spec.support)
        soles = [sole_corners(robot, f) for f in spec.support]
        K = max(len(s) for s in soles)  # (a sole of fewer corners padded with its last: the hull is the same)
        soles = [np.concatenate([s, np.repeat(s[-1:], K - len(s), 0)]) for s in soles]
        corners = torch.tensor(np.stack(soles), dtype=torch.float64, device=robot.device)
    weight = 1.0 if spec.weight is None else float(spec.weight)
    return CenterOfMassTask(mass.to(torch.float64), target, support, corners, float(spec.margin), weight, rows,
                            pos_tol / (spec.tol or pos_tol))
