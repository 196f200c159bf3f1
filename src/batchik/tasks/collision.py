"""Collision avoidance as an inequality task: the robot's spheres clear of each other and of the
world by ``margin``.

For one problem (a configuration ``q`` and its row of the world), every checked sphere pair has a
signed distance ``d`` [m] (robot-robot: the collision model's sphere pairs; robot-world: every
sphere against every obstacle of the row), and the inequality ``d >= margin`` (``d >= 0`` for
robot-robot pairs) becomes the hinge ``h = max(0, margin - d)``: zero when clear, the missing
clearance otherwise. Candidate rows are one per checked link pair and one per (link, obstacle),
each the hinge of its deepest sphere pair; a pair whose bounding spheres are clear is skipped
without looking at its spheres. The task's cost is ``weight^2 sum h^2`` over the rows; its
residual rows, for a Gauss-Newton step, are the ``_MAX_ROWS`` largest (``weight * h``) with their
exact Jacobians ``-weight * grad_d . (J_a - J_b)`` (``J_a``, ``J_b`` the point Jacobians of the two
sphere centres, ``batchik.kinematics.point_jacobians``, a floating base's coordinates included;
``J_b = 0`` for an obstacle). A (link, obstacle) row whose obstacle allows the link
(``World`` ``allowed_links``: a floor under the soles) is not a candidate. ``depth`` is
the largest hinge: 0 means the spheres are clear, and so the real geometry (the spheres cover it).

The float64 judgement is not here but in the oracle (Pinocchio + coal on the real meshes,
:meth:`batchik.Oracle.collisions`), which reads the model, world, rows and margin of this task.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
import torch

from ..collision.distance import world_distances
from ..collision.model import CollisionModel
from ..collision.world import World
from ..kinematics import SegmentFrames, point_jacobians

__all__ = ["CollisionTask", "CollisionEvaluation", "CollisionArguments", "SphereGeometry", "check_collision_arguments",
           "collision_task", "sphere_centers", "collision_score"]

_MAX_ROWS = 12  # residual rows per problem: the deepest contacts (more rarely help one step)


class CollisionEvaluation(NamedTuple):
    """A collision task at ``N`` configurations.

    Attributes:
        residual: ``(N, m)`` the ``m`` largest weighted hinges [m] (``None`` when not asked).
        jacobian: ``(N, m, dof)`` their Jacobians (``None`` when not asked).
        cost: ``(N,)`` ``weight^2 sum h^2`` over every checked pair [m^2].
        depth: ``(N,)`` the largest hinge ``max(0, margin - d)`` [m]: 0 when clear.
    """

    residual: torch.Tensor | None
    jacobian: torch.Tensor | None
    cost: torch.Tensor
    depth: torch.Tensor


@dataclass(frozen=True, eq=False)
class CollisionTask:
    """Clearance of ``N`` problems' spheres (see the module docstring).

    Attributes:
        model: the robot's :class:`~batchik.collision.CollisionModel` (float64, for the oracle).
        world: the obstacles (:class:`~batchik.collision.World`, float64) or ``None``.
        self_collision: whether the model's robot-robot pairs are checked.
        margin: required clearance from the world's obstacles [m] (the oracle judges with it too);
            robot-robot pairs must not touch (no margin: a robot's own links sit millimetres apart by
            design).
        world_row: ``(N,)`` long, the world row of every problem (0 for a shared world).
        geometry: the spheres and their grouping in the solver's dtype and device
            (:class:`SphereGeometry`).
        obstacles: ``world.tensors(dtype, device)`` or ``None``.
        weight: weight of the hinge rows (dimensionless: a hinge in metres weighs as a position
            error does with ``pos_weight = 1``).
        allowed: ``(R, L, M)`` bool, the world's row, link (``geometry``'s order) and obstacle
            column where the obstacle allows the link's contact (``World`` ``allowed_links``: a
            floor under the soles), or ``None`` where no obstacle allows any.
    """

    model: CollisionModel
    world: World | None
    self_collision: bool
    margin: float
    world_row: torch.Tensor
    geometry: SphereGeometry
    obstacles: object | None
    weight: float = 1.0
    allowed: torch.Tensor | None = None

    @property
    def rows(self) -> int:
        return int(self.world_row.shape[0])

    def take(self, index) -> CollisionTask:
        """The problems ``index`` (an index tensor, a bool mask or a slice)."""
        if not isinstance(index, slice):
            index = torch.as_tensor(index, device=self.world_row.device)
        return replace(self, world_row=self.world_row[index])

    def cat(self, other: CollisionTask) -> CollisionTask:
        return replace(self, world_row=torch.cat([self.world_row, other.world_row]))

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> CollisionTask:
        dtype = dtype or self.geometry.radii.dtype
        device = torch.device(device) if device is not None else self.geometry.radii.device
        return replace(
            self,
            world_row=self.world_row.to(device),
            geometry=self.geometry.to(dtype, device),
            obstacles=None if self.world is None else self.world.tensors(dtype, device),
            allowed=_allowed_mask(self.model, self.world, self.geometry.link_names, device),
        )

    def world_rows64(self) -> np.ndarray:
        """``(N,)`` the world rows as numpy (for the oracle)."""
        return self.world_row.cpu().numpy()

    def describe(self) -> dict:
        """JSON-able: what is checked (recorded in results, npz files and dataset settings)."""
        return {
            "self_collision": self.self_collision,
            "world": None if self.world is None else self.world.describe(),
            "margin": self.margin,
            "srdf": None if self.model.srdf is None else str(self.model.srdf),
            "spheres": self.model.n_spheres,
        }

    @property
    def n_rows(self) -> int:
        """Candidate rows per problem: one per checked link pair, one per link and obstacle."""
        M = 0 if self.obstacles is None else self.obstacles.n_obstacles
        g = self.geometry
        return int(g.pair_a.numel()) + int(g.link_segment.numel()) * M

    @property
    def residual_rows(self) -> int:
        """Width ``m`` of :attr:`CollisionEvaluation.residual`."""
        return min(_MAX_ROWS, self.n_rows)

    # ----- what the solvers use --------------------------------------------------------------
    def evaluate(self, robot, frames: SegmentFrames, jacobian: bool = True) -> CollisionEvaluation:
        """The task at the configurations whose segment frames are ``frames`` (``N`` = ``rows``).

        One candidate row per checked link pair and per (link, obstacle): its hinge is that of the
        pair's deepest sphere pair. A pair whose bounding spheres are clear by the margin is clear
        (every sphere of a link lies in its bounding sphere), so only the others are evaluated
        sphere by sphere.
        """
        g = self.geometry
        x = sphere_centers(frames, g.segment, g.centers, g.sphere_groups)  # (N, K, 3)
        n = x.shape[0]
        L, Lp = int(g.link_segment.numel()), int(g.pair_a.numel())
        M = 0 if self.obstacles is None else self.obstacles.n_obstacles
        G = Lp + L * M
        h_rows = x.new_zeros(n, G)
        if jacobian:
            row_a = torch.zeros(n, G, dtype=torch.long, device=x.device)
            row_b = torch.zeros_like(row_a)
            row_g = x.new_zeros(n, G, 3)
        if G:
            bc = sphere_centers(frames, g.link_segment, g.link_center, g.link_groups)  # (N, L, 3) bounding spheres
        if Lp:
            gap = (bc[:, g.pair_a] - bc[:, g.pair_b]).norm(dim=-1) - g.link_radius[g.pair_a] - g.link_radius[g.pair_b]
            pn, pl = torch.nonzero(gap < 0, as_tuple=True)  # (A,) problem, link pair
            if pn.numel():
                pn, pl, a, b = _deepest_sphere_pairs(g, x, bc, pn, pl)
                diff = x[pn, a] - x[pn, b]
                h = (g.radii[a] + g.radii[b] - diff.norm(dim=-1)).clamp_min(0.0)
                h_rows = h_rows.index_put((pn, pl), h)
                if jacobian:
                    row_a[pn, pl], row_b[pn, pl] = a, b
                    row_g[pn, pl] = diff / diff.norm(dim=-1, keepdim=True).clamp_min(1e-12)  # dd/dx_a
        if M:
            with torch.no_grad():  # the broad phase only selects the pairs to look at
                gap_w, _ = world_distances(bc, g.link_radius, self.obstacles, self.world_row, with_grad=False)
            near = (gap_w < self.margin) & g.link_moves[:, None]
            if self.allowed is not None:  # contacts the obstacle allows are no collision
                near = near & ~self.allowed[self.world_row]
            wn, wl, wm = torch.nonzero(near, as_tuple=True)  # (A,) problem, link, obstacle
            if wn.numel():
                sph = g.link_spheres[wl]  # (A, Kmax)
                xs = x[wn[:, None], sph]
                if xs.requires_grad and torch.is_grad_enabled():  # the autograd solver's loss
                    d_all, g_all = _WorldDistance.apply(xs, g.radii[sph], self.obstacles, self.world_row[wn]), None
                else:
                    d_all, g_all = world_distances(xs, g.radii[sph], self.obstacles, self.world_row[wn],
                                                   with_grad=jacobian)  # (A, Kmax, M)
                pick = wm[:, None, None].expand(-1, sph.shape[1], 1)
                d = torch.where(g.link_valid[wl], d_all.gather(2, pick)[..., 0], torch.inf)
                h, arg = (self.margin - d).clamp_min(0.0).max(dim=-1)
                col = Lp + wl * M + wm
                h_rows = h_rows.index_put((wn, col), h)
                if jacobian:
                    a = sph.gather(1, arg[:, None])[:, 0]
                    row_a[wn, col] = a
                    row_b[wn, col] = a
                    row_g[wn, col] = g_all[torch.arange(len(wn), device=x.device), arg, wm]
        w = self.weight
        h_rows = torch.nan_to_num(h_rows, nan=torch.inf, posinf=torch.inf)  # a diverged q is not clear
        cost = (w * w) * (h_rows * h_rows).sum(-1)
        depth = h_rows.amax(-1) if G else x.new_zeros(n)
        if not jacobian:
            return CollisionEvaluation(None, None, cost, depth)
        m = min(_MAX_ROWS, G)
        if m == 0:
            return CollisionEvaluation(x.new_zeros(n, 0), x.new_zeros(n, 0, robot.dof), cost, depth)
        val, idx = h_rows.topk(m, dim=1)  # (N, m) the deepest contacts
        a, b = row_a.gather(1, idx), row_b.gather(1, idx)
        grad = row_g.gather(1, idx[..., None].expand(n, m, 3))
        is_self = (idx < Lp)[..., None, None]
        Ja = point_jacobians(robot, frames, x.gather(1, a[..., None].expand(n, m, 3)), g.segment[a])  # (N, m, 3, dof)
        Jb = point_jacobians(robot, frames, x.gather(1, b[..., None].expand(n, m, 3)), g.segment[b])
        dd = (grad[..., None] * torch.where(is_self, Ja - Jb, Ja)).sum(-2)  # (N, m, dof)
        active = (val > 0)[..., None]
        return CollisionEvaluation(w * val, torch.where(active, -w * dd, 0.0), cost, depth)

    def loss(self, robot, frames: SegmentFrames) -> torch.Tensor:
        """``(N,)`` the cost ``weight^2 sum h^2``, differentiable by autograd (the autograd solver's term)."""
        return self.evaluate(robot, frames, jacobian=False).cost


@dataclass(frozen=True, eq=False)
class SphereGeometry:
    """The collision model's spheres as the solver evaluates them (one dtype and device).

    Attributes:
        segment: ``(K,)`` long sphere segments, sorted; ``centers (K, 3)`` [m] in their segment
            frames; ``radii (K,)`` [m].
        link_segment: ``(L,)`` long, sorted; ``link_center (L, 3)`` [m] and ``link_radius (L,)``
            [m]: every link's bounding sphere (it holds all of the link's spheres).
        link_spheres: ``(L, Kmax)`` long sphere indices of every link, ``link_valid (L, Kmax)``
            bool (False: padding), ``link_radii (L, Kmax)`` their radii [m] (padding: ``-1e6``, so
            that a padded sphere is never near anything).
        link_moves: ``(L,)`` bool, a variable moves the link; the others (the base and what is
            rigid with it) are not checked against the world here: no step can change their contact,
            which the oracle still judges on the meshes.
        sphere_groups, link_groups: ``(segment, start, end)`` of the runs of ``segment`` and of
            ``link_segment``, read once so that an evaluation needs no device round trip.
        link_names: ``(L,)`` the links in this order.
        pair_a, pair_b: ``(Lp,)`` long link indices of the checked link pairs (empty without
            self-collision); ``pair_radii (Lp, Kmax, Kmax)`` [m] the sums of their spheres' radii
            (padding: ``-2e6``).
    """

    segment: torch.Tensor
    centers: torch.Tensor
    radii: torch.Tensor
    link_segment: torch.Tensor
    link_center: torch.Tensor
    link_radius: torch.Tensor
    link_spheres: torch.Tensor
    link_valid: torch.Tensor
    link_radii: torch.Tensor
    link_moves: torch.Tensor
    pair_a: torch.Tensor
    pair_b: torch.Tensor
    pair_radii: torch.Tensor
    sphere_groups: tuple
    link_groups: tuple
    link_names: tuple = ()

    def to(self, dtype: torch.dtype, device: torch.device) -> SphereGeometry:
        return SphereGeometry(
            **{
                f: v if not isinstance(v, torch.Tensor)
                else v.to(dtype=dtype, device=device) if v.is_floating_point() else v.to(device)
                for f, v in self.__dict__.items()
            }
        )

    @classmethod
    def of(cls, model: CollisionModel, self_collision: bool) -> SphereGeometry:
        """From the float64 model: spheres sorted by segment, links by segment, padded tables."""
        order = np.argsort(model.sphere_segment, kind="stable")
        seg, cen, rad = model.sphere_segment[order], model.centers[order], model.radii[order]
        link_of = model.sphere_link[order]
        L = len(model.links)
        link_seg = np.array([seg[link_of == li][0] for li in range(L)], dtype=np.int64)
        link_order = np.argsort(link_seg, kind="stable")
        new_link = np.empty_like(link_order)
        new_link[link_order] = np.arange(L)
        link_of = new_link[link_of]
        members = [np.nonzero(link_of == li)[0] for li in range(L)]
        kmax = max(len(m) for m in members)
        link_spheres = np.zeros((L, kmax), dtype=np.int64)
        link_valid = np.zeros((L, kmax), dtype=bool)
        link_center, link_radius = np.zeros((L, 3)), np.zeros(L)
        for li, m in enumerate(members):
            link_spheres[li, : len(m)], link_valid[li, : len(m)] = m, True
            c = (cen[m].min(0) + cen[m].max(0)) / 2
            link_center[li] = c
            link_radius[li] = (np.linalg.norm(cen[m] - c, axis=1) + rad[m]).max()
        index = {name: new_link[i] for i, name in enumerate(model.links)}
        pairs = [(index[a], index[b]) for a, b in model.link_pairs if a in index and b in index] if self_collision else []
        link_r = np.where(link_valid, rad[link_spheres], -1e6)
        t = torch.as_tensor
        return cls(
            segment=t(seg), centers=t(cen), radii=t(rad),
            link_segment=t(link_seg[link_order]), link_center=t(link_center), link_radius=t(link_radius),
            link_spheres=t(link_spheres), link_valid=t(link_valid),
            link_radii=t(link_r),
            link_moves=t(np.array(model.link_moves, dtype=bool)[link_order]),
            sphere_groups=_segment_groups(seg), link_groups=_segment_groups(link_seg[link_order]),
            link_names=tuple(model.links[i] for i in link_order),
            pair_a=t(np.array([a for a, _ in pairs], dtype=np.int64)),
            pair_b=t(np.array([b for _, b in pairs], dtype=np.int64)),
            pair_radii=t(np.stack([link_r[a][:, None] + link_r[b][None, :] for a, b in pairs])
                         if pairs else np.zeros((0, kmax, kmax))),
        )


class _WorldDistance(torch.autograd.Function):
    """``world_distances`` as a differentiable function of the sphere centres, its backward the
    closed-form gradient (the kernel itself writes into preallocated outputs, which autograd cannot
    trace)."""

    @staticmethod
    def forward(ctx, centers, radii, obstacles, row):
        d, grad = world_distances(centers.detach(), radii, obstacles, row, with_grad=True)
        ctx.save_for_backward(grad)
        return d

    @staticmethod
    def backward(ctx, d_out):
        (grad,) = ctx.saved_tensors  # (..., K, M, 3): zero for absent obstacles
        d_out = torch.nan_to_num(d_out, nan=0.0, posinf=0.0, neginf=0.0)
        return (d_out[..., None] * grad).sum(-2), None, None, None


def _deepest_sphere_pairs(g: SphereGeometry, x: torch.Tensor, bc: torch.Tensor, pn: torch.Tensor, pl: torch.Tensor):
    """The link pairs ``pl (A,)`` of problems ``pn (A,)`` (bounding spheres overlapping) whose spheres
    overlap, and the deepest sphere pair of each: ``(pn, pl, a, b)`` (sphere indices ``a``, ``b``).

    A sphere of one link farther from the other link's bounding sphere than its radius cannot touch
    any of that link's spheres (they lie inside it), so only the sphere pairs near both are measured,
    as one flat list (Talos: ~70 of a pair's 32 x 32 on average): the minimum of every pair, at a
    fraction of the padded ``(A, Kmax, Kmax)`` table's memory traffic. Selection only (no graph):
    the callers recompute the chosen pairs' distances."""
    with torch.no_grad():
        K, L = x.shape[1], bc.shape[1]
        A = pn.shape[0]
        pa, pb = g.pair_a[pl], g.pair_b[pl]
        flat, bflat = x.reshape(-1, 3), bc.reshape(-1, 3)

        def near(link, other):  # (E,) pair, sphere index of ``link``'s spheres near ``other``'s bounding sphere
            s = g.link_spheres[link]  # (A, Kmax)
            xs = flat.index_select(0, (pn[:, None] * K + s).reshape(-1)).reshape(A, -1, 3)
            c = bflat.index_select(0, pn * L + other)[:, None]
            ok = (xs - c).norm(dim=-1) < g.link_radii[link] + g.link_radius[other][:, None]  # (padding: never)
            i, j = torch.nonzero(ok, as_tuple=True)
            return i, s[i, j], ok.sum(1)

        ia, sa, _ = near(pa, pb)
        ib, sb, nb = near(pb, pa)
        # every (sphere of a, sphere of b) of the same pair: a's entries repeated, b's run of the pair
        rep = nb[ia]
        ea = torch.repeat_interleave(torch.arange(ia.shape[0], device=x.device), rep)  # (T,)
        start_b = torch.cumsum(nb, 0) - nb
        within = torch.arange(ea.shape[0], device=x.device) - torch.repeat_interleave(torch.cumsum(rep, 0) - rep, rep)
        eb = start_b[ia[ea]] + within
        ti, a_t, b_t = ia[ea], sa[ea], sb[eb]
        p_t = pn[ti]
        d_t = (flat.index_select(0, p_t * K + a_t) - flat.index_select(0, p_t * K + b_t)).norm(dim=-1) \
            - g.radii[a_t] - g.radii[b_t]
        best = d_t.new_full((A,), torch.inf).scatter_reduce(0, ti, d_t, "amin")
        at_best = torch.nonzero(d_t <= best[ti])[:, 0]  # the first candidate at each pair's minimum
        first = torch.full((A,), max(d_t.shape[0] - 1, 0), dtype=torch.long, device=x.device).scatter_reduce(
            0, ti[at_best], at_best, "amin")
        hit = torch.nonzero(best < 0)[:, 0]
        pick = first[hit]
    return pn[hit], pl[hit], a_t[pick], b_t[pick]


def _allowed_mask(model: CollisionModel, world: World | None, links: tuple, device) -> torch.Tensor | None:
    """``(R, L, M)`` bool :attr:`CollisionTask.allowed` of ``world`` for the links ``links``, or
    ``None`` where no obstacle allows a contact."""
    if world is None:
        return None
    from ..collision.world import nonempty

    columns = world.allowed_columns()  # (R, M) tuples of names
    given = nonempty(columns)
    if not given.any():
        return None
    out = np.zeros((columns.shape[0], len(links), columns.shape[1]), dtype=bool)
    index = {name: i for i, name in enumerate(links)}
    for r, m in zip(*np.nonzero(given)):
        for link in model.allowed_geometry_links(columns[r, m]):
            if link in index:
                out[r, index[link], m] = True
    return torch.as_tensor(out, device=device)


def check_allowed_links(model: CollisionModel, world: World | None, robot_name: str) -> None:
    """Refuse a world whose ``allowed_links`` name a link without collision geometry (of its own or
    welded to it: ``CollisionModel.welded``): a misspelt link would silently allow nothing."""
    if world is None:
        return
    from ..collision.world import nonempty

    known = set(model.geometry_links) | set(model.welded)
    columns = world.allowed_columns()
    for names in set(columns[nonempty(columns)].tolist()):
        for link in names:
            if link not in known:
                from ..errors import InputError, close_names

                close = close_names(link, sorted(known), n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise InputError(f"world: allowed_links names {link!r}{hint}, which is no link of {robot_name} with "
                                 "collision geometry (of its own or welded to it by fixed joints)", argument="world")


def _segment_groups(segment) -> tuple[tuple[int, int, int], ...]:
    """``(segment, start, end)`` of every run of equal values of the sorted ``segment (K,)``."""
    ks = [int(k) for k in segment]
    groups, start = [], 0
    while start < len(ks):
        end = start
        while end < len(ks) and ks[end] == ks[start]:
            end += 1
        groups.append((ks[start], start, end))
        start = end
    return tuple(groups)


def sphere_centers(
    frames: SegmentFrames, segment: torch.Tensor, centers: torch.Tensor, groups: tuple | None = None
) -> torch.Tensor:
    """``(N, K, 3)`` base-frame sphere centres for spheres ``centers (K, 3)`` in the frames of their
    segments ``segment (K,)`` (sorted, so that each segment is one product); ``groups``: its runs
    (``SphereGeometry.sphere_groups``), derived from ``segment`` when not given."""
    if groups is None:
        groups = _segment_groups(segment.tolist())
    out = [frames.p[:, k, None, :] + centers[start:end] @ frames.R[:, k].transpose(-1, -2)
           for k, start, end in groups]
    if not out:
        return frames.p.new_zeros(frames.p.shape[0], 0, 3)
    return torch.cat(out, dim=1)


def collision_score(score: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """A frame task's tolerance score made worse by a collision: clear configurations keep theirs,
    colliding ones rank after every clear one within tolerance, the deeper the worse."""
    return torch.where(depth > 0, score.clamp_min(1.0) + 1.0 + 100.0 * depth, score)


@dataclass(frozen=True)
class CollisionArguments:
    """What a solve checks for collisions, validated (:func:`check_collision_arguments`).

    Attributes:
        self_collision: the robot's own link pairs must not touch.
        world: the obstacles, or ``None``.
        margin: clearance from the world's obstacles [m].
        srdf: the SRDF of the self-collision pairs (``None``: the bundled one, or automatic).
    """

    self_collision: bool
    world: World | None
    margin: float
    srdf: object

    def solve_kwargs(self) -> dict:
        """As keyword arguments of :func:`batchik.solve` (and ``solve_path``, ``generate_dataset``)."""
        return {"self_collision": self.self_collision, "world": self.world, "margin": self.margin, "srdf": self.srdf}


def check_collision_arguments(
    self_collision: object = False,
    world: object = None,
    margin: object = 0.0,
    srdf: object = None,
    min_distance: object = False,
    *,
    rows: int | None = None,
    rows_are: str = "targets",
) -> CollisionArguments | None:
    """The collision arguments every entry point takes (``solve``, ``solve_path``, datasets, the
    command line), checked once: ``self_collision`` a bool; ``world`` a :class:`World`, its dict or
    list of dicts, or a JSON path (:func:`batchik.collision.check_world`), with one row or ``rows``
    rows when a per-row world is given; ``margin`` in ``[0, 1]`` m, only with a world (it is a
    clearance from obstacles); ``srdf`` only with ``self_collision``; ``min_distance`` a bool, only
    with something to measure. Returns ``None`` when nothing is checked."""
    if self_collision is False and world is None and srdf is None and min_distance is False and (
            type(margin) in (int, float) and margin == 0):
        return None  # (the defaults: a one-target solve asks this every call)
    from ..checks import check_bool, check_number
    from ..collision.world import check_world
    from ..errors import InputError

    self_collision = check_bool("self_collision", self_collision)
    margin = check_number("margin", margin, low=0.0, high=1.0)
    min_distance = check_bool("min_distance", min_distance)
    world = check_world("world", world)
    if srdf is not None and not self_collision:
        raise InputError("srdf: given without self_collision (it only names self-collision pairs)", argument="srdf")
    if margin and world is None:
        raise InputError(f"margin: {margin:g} m given without a world (it is the clearance from obstacles; the "
                         "robot's own links only must not touch)", argument="margin")
    if min_distance and not self_collision and world is None:
        raise InputError("min_distance: asked without self_collision or a world (no pairs to measure)",
                         argument="min_distance")
    if world is not None and world.per_row and rows is not None and world.rows != rows:
        raise InputError(f"world: {world.rows} rows of obstacles for {rows} {rows_are}; give one world for all "
                         f"of them or one per {rows_are.rstrip('s')}", argument="world")
    if not self_collision and world is None:
        return None
    return CollisionArguments(self_collision, world, margin, srdf)


def collision_task(
    robot,
    rows: int,
    *,
    self_collision: bool = False,
    world: World | None = None,
    margin: float = 0.0,
    srdf=None,
    tolerance: float = 0.01,
) -> CollisionTask | None:
    """The collision task of ``rows`` problems of ``robot`` (its dtype and device), or ``None`` when
    nothing is checked. ``world`` has one row (shared) or ``rows`` rows (one per problem)."""
    from ..collision.model import collision_model

    if not self_collision and world is None:
        return None
    model = collision_model(robot, srdf=srdf, tolerance=tolerance)
    check_allowed_links(model, world, robot.name)
    dev = robot.device
    if world is not None and world.per_row:
        if world.rows != rows:
            from ..errors import InputError

            raise InputError(f"world: {world.rows} rows of obstacles for {rows} problems", argument="world")
        world_row = torch.arange(rows, device=dev)
    else:
        world_row = torch.zeros(rows, dtype=torch.long, device=dev)
    task = CollisionTask(
        model=model,
        world=world,
        self_collision=bool(self_collision),
        margin=float(margin),
        world_row=world_row,
        geometry=SphereGeometry.of(model, self_collision),
        obstacles=None,
    )
    return task.to(robot.dtype, dev)
