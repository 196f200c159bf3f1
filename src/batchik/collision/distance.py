"""Batched signed distances between spheres and obstacles, with exact closed-form gradients.

Signed distance: ``> 0`` apart (the gap), ``< 0`` penetrating (minus the depth), in metres. Every
function takes any leading batch shape, broadcasts its arguments against each other, follows the
dtype and device of its inputs, and returns ``(d, grad)`` with ``grad = dd/dc`` the derivative with
respect to the (first) sphere's centre, computed in closed form (no autograd graph is built).

The gradient of a distance is a unit vector wherever the distance is differentiable. Where it is
not (coincident centres, a centre on a capsule's axis, on a box's medial surfaces), a unit
one-sided derivative is returned: the direction of a valid way out (sphere-sphere: ``+x``; a
capsule: its local ``x``; a box: the outward normal of the first of the nearest faces, x before y
before z).

For the solver, :func:`world_distances` evaluates every robot sphere against every obstacle of a
:class:`~batchik.collision.world.World` (its :class:`~batchik.collision.world.WorldTensors`) in one
pass: every obstacle is a *rounded box* (a box of half edges ``h`` grown by a radius ``rho``:
sphere ``h = 0``; box ``rho = 0``; capsule ``h = (0, 0, length / 2)``), whose exact signed
distance is ``sdf_box(p, h) - rho``, so spheres, boxes and capsules share one code path with no
``(N, K, M, 3, 3)`` intermediate. :func:`self_distances` gives robot-robot sphere pairs.
"""

from __future__ import annotations

import torch

from ..errors import InputError, InputTypeError
from .world import WorldTensors

__all__ = [
    "sphere_sphere_distance",
    "sphere_box_distance",
    "sphere_capsule_distance",
    "world_distances",
]


def sphere_sphere_distance(
    c1: torch.Tensor, r1: torch.Tensor | float, c2: torch.Tensor, r2: torch.Tensor | float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance between spheres ``(c1 (..., 3), r1 (...))`` and ``(c2, r2)`` [m]:
    ``|c1 - c2| - r1 - r2``. Returns ``d (...)`` and ``dd/dc1 (..., 3)`` (``dd/dc2 = -dd/dc1``)."""
    v = c1 - c2
    n = torch.linalg.vector_norm(v, dim=-1)
    d = n - r1 - r2
    ex = torch.zeros(3, dtype=v.dtype, device=v.device)
    ex[0] = 1
    return d, _unit(v, n, ex)


def sphere_box_distance(
    c: torch.Tensor,
    r: torch.Tensor | float,
    box_rot: torch.Tensor,
    box_pos: torch.Tensor,
    half_size: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact signed distance between the sphere ``(c (..., 3), r (...))`` and the box of rotation
    ``box_rot (..., 3, 3)`` (box to base), centre ``box_pos (..., 3)`` and half edges
    ``half_size (..., 3)`` [m]: outside the box, the Euclidean distance from ``c`` to the box minus
    ``r``; inside, minus the depth of ``c`` (distance to the nearest face) minus ``r``.
    Returns ``d (...)`` and ``dd/dc (..., 3)``."""
    p = torch.einsum("...ji,...j->...i", box_rot, c - box_pos)  # (..., 3) in the box frame
    sdf, g = _box_sdf(p, half_size, dim=-1)
    grad = torch.einsum("...ij,...j->...i", box_rot, g)
    return sdf - r, grad


def sphere_capsule_distance(
    c: torch.Tensor,
    r: torch.Tensor | float,
    cap_rot: torch.Tensor,
    cap_pos: torch.Tensor,
    cap_radius: torch.Tensor | float,
    cap_half_length: torch.Tensor | float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance between the sphere ``(c (..., 3), r (...))`` and the capsule of rotation
    ``cap_rot (..., 3, 3)`` (axis = its third column, the local z), centre ``cap_pos (..., 3)``,
    radius ``cap_radius (...)`` and half length ``cap_half_length (...)`` (half the distance
    between the hemisphere centres, coal's ``Capsule.halfLength``) [m]: the distance from ``c`` to
    the axis segment minus both radii. Returns ``d (...)`` and ``dd/dc (..., 3)``."""
    axis = cap_rot[..., :, 2]
    v = c - cap_pos
    s = (v * axis).sum(-1, keepdim=True)
    hl = torch.as_tensor(cap_half_length, dtype=v.dtype, device=v.device)[..., None]
    t = torch.minimum(torch.maximum(s, -hl), hl)
    v = v - t * axis
    n = torch.linalg.vector_norm(v, dim=-1)
    return n - cap_radius - r, _unit(v, n, cap_rot[..., :, 0])


def world_distances(
    centers: torch.Tensor,
    radii: torch.Tensor,
    world: WorldTensors,
    row: torch.Tensor | None = None,
    *,
    with_grad: bool = True,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Signed distances of every robot sphere to every obstacle of its problem's world row.

    Args:
        centers: ``(N, K, 3)`` [m] sphere centres in the robot's base frame (any leading shape
            ``(*B, K, 3)``).
        radii: ``(K,)`` (or broadcastable to ``(*B, K)``) [m] sphere radii.
        world: ``World.tensors(dtype, device)`` of the same dtype and device as ``centers``.
        row: ``(N,)`` (``(*B,)``) long, the world row of each problem; needed for a per-row world
            (values in ``[0, R)``, not checked here: the caller builds it), ignored for a shared one.
        with_grad: False skips the gradient (returned as None), for evaluations that need only ``d``.

    Returns:
        ``d (N, K, M)`` [m], columns in the world's order (spheres, boxes, capsules), ``+inf`` for
        absent (padding) obstacles; ``grad (N, K, M, 3)`` = ``dd/dcenters``, zero for absent ones.
    """
    if not isinstance(world, WorldTensors):
        raise InputTypeError(
            f"world: expected World.tensors(dtype, device), got {type(world).__name__}", argument="world"
        )
    if centers.ndim < 2 or centers.shape[-1] != 3:
        raise InputError(f"centers: expected shape (N, K, 3), got {tuple(centers.shape)}", argument="centers")
    if centers.dtype != world.dtype or centers.device != world.device:
        raise InputTypeError(
            f"world: tensors of {world.dtype} on {world.device}, centers of {centers.dtype} on {centers.device}; "
            "pass World.tensors(centers.dtype, centers.device)",
            argument="world",
        )
    lead, K, M = centers.shape[:-2], centers.shape[-2], world.n_obstacles
    c = centers.reshape(-1, K, 3)
    N = c.shape[0]
    rad = torch.as_tensor(radii, dtype=c.dtype, device=c.device)
    shared_radii = rad.ndim <= 1
    rad = rad.expand(K)[None, :, None] if shared_radii else rad.expand(*lead, K).reshape(N, K, 1)  # (1 or N, K, 1)
    r = None
    if world.per_row:
        if row is None:
            raise InputError(f"row: needed for a per-row world of {world.rows} rows, got None", argument="row")
        if tuple(row.shape) != tuple(lead):
            raise InputError(f"row: expected shape {tuple(lead)}, got {tuple(row.shape)}", argument="row")
        r = row.reshape(-1)
    d = c.new_empty(N, K, M)
    grad = c.new_empty(N, K, M, 3) if with_grad else None
    if M and N:
        # On a CPU the passes are memory-bound: blocks of problems whose intermediates stay in cache
        # are several times faster than one pass over everything. An accelerator takes all at once.
        step = N if c.device.type != "cpu" else max(1, _CPU_BLOCK // (K * 3 * M))
        G = rr = None
        if r is None:
            rr = world.roundings[0] + rad if shared_radii else None  # (1, K, M)
            if with_grad and M <= _GEMM_MAX_M:
                G = _block_diag(world.back_map[0])
        for a in range(0, N, step):
            b = min(N, a + step)
            _world_block(c[a:b], rad if shared_radii else rad[a:b], world, None if r is None else r[a:b], G, rr, d[a:b],
                         None if grad is None else grad[a:b])
    return d.reshape(*lead, K, M), None if grad is None else grad.reshape(*lead, K, M, 3)


# Elements of one (n, K, 3M) intermediate per CPU block (float32: 16 MiB). Measured on the 2-core
# dev CPU for N = 40,000, K = 60, M = 6: 2**22 takes 160 ms, 2**20 170 ms, one block 290 ms.
_CPU_BLOCK = 2**22
# Up to this many obstacles the gradients are rotated back by one block-diagonal matrix product
# (O(M^2) flops, one pass); above, by three multiply-adds (O(M)).
_GEMM_MAX_M = 8


def _block_diag(back: torch.Tensor) -> torch.Tensor:
    """``(..., 3(i), 3(j), M)`` rotation columns to the ``(..., 3M, 3M)`` matrix taking local
    gradients laid out ``(i, m)`` to base-frame ones laid out ``(m, j)``."""
    *lead, _, _, M = back.shape
    G = back.new_zeros(*lead, 3, M, M, 3)
    G.diagonal(dim1=-3, dim2=-2).copy_(back)  # G[..., i, m, m, j] = back[..., i, j, m]
    return G.reshape(*lead, 3 * M, 3 * M)


def _world_block(c, rad, world: WorldTensors, r, G, rr, d_out, g_out) -> None:
    """:func:`world_distances` for a block of ``n`` problems ``c (n, K, 3)``, written into
    ``d_out (n, K, M)`` and ``g_out (n, K, M, 3)`` (None: no gradient). ``G``: the shared world's
    block-diagonal back rotation (else built here); ``rr (1, K, M)``: the shared world's roundings
    plus the radii (else built here)."""
    n, K, _ = c.shape
    M = world.n_obstacles
    if r is None:  # local coordinates of every centre in every obstacle's frame, laid out (i, m)
        half = world.half_flat[0]  # (3M,)
        p = torch.addmm(world.local_map[0, 3], c.reshape(n * K, 3), world.local_map[0, :3]).view(n, K, 3 * M)
    else:
        half = world.half_flat[r][:, None]  # (n, 1, 3M)
        A = world.local_map[r]  # (n, 4, 3M)
        p = torch.baddbmm(A[:, 3:], c, A[:, :3])
    if rr is None:
        rr = (world.roundings[0] if r is None else world.roundings[r][:, None]) + rad  # (n, K, M)
    cl = torch.clamp(p, min=-half, max=half)  # nearest point of the inner box
    e = p.sub_(cl)  # (n, K, 3M) offset from it
    e4 = e.view(n, K, 3, M)
    out = e4[:, :, 0] * e4[:, :, 0]
    out.addcmul_(e4[:, :, 1], e4[:, :, 1]).addcmul_(e4[:, :, 2], e4[:, :, 2]).sqrt_()  # (n, K, M)
    torch.sub(out, rr, out=d_out)
    # Centres inside an inner box (rare: deep penetration of a box, a centre on a capsule's axis or at
    # a sphere's centre): minus the depth, and the first nearest face's normal. There p = cl.
    inside = (out.view(-1) == 0).nonzero().squeeze(1)
    if inside.numel():
        nk, m = inside // M, inside % M
        pl = cl.view(n * K, 3, M)[nk, :, m]  # (S, 3)
        hl = half.view(3, M)[:, m].T if r is None else half.view(n, 3, M)[nk // K, :, m]
        depth, axis = (pl.abs() - hl).max(dim=-1)
        d_out.view(-1)[inside] += depth
    if g_out is None:
        return
    inv = out.clamp_min_(torch.finfo(e.dtype).tiny).reciprocal_()
    for i in range(3):
        e4[:, :, i].mul_(inv)  # unit local gradients (0 inside)
    if M <= _GEMM_MAX_M:  # rotate back with one block-diagonal product, written in the (m, j) layout
        if r is None:
            torch.mm(e.view(n * K, 3 * M), G, out=g_out.view(n * K, 3 * M))
        else:
            torch.bmm(e, _block_diag(world.back_map[r]), out=g_out.view(n, K, 3 * M))
    else:  # O(M): three multiply-adds into the (n, K, 3, M) view of the output
        Bm = world.back_map[0][None, None] if r is None else world.back_map[r][:, None]  # (., 1, 3(i), 3(j), M)
        g = g_out.permute(0, 1, 3, 2)
        torch.mul(e4[:, :, 0:1], Bm[:, :, 0], out=g)
        g.addcmul_(e4[:, :, 1:2], Bm[:, :, 1]).addcmul_(e4[:, :, 2:3], Bm[:, :, 2])
    if inside.numel():
        sign = torch.where(pl.gather(1, axis[:, None]) >= 0, 1.0, -1.0).to(e.dtype)  # (S, 1)
        B = world.back_map[0][axis, :, m] if r is None else world.back_map[r[nk // K], axis, :, m]  # (S, 3)
        g_out.view(-1, 3)[inside] = sign * B


def _unit(v: torch.Tensor, n: torch.Tensor, fallback: torch.Tensor) -> torch.Tensor:
    """``v / n`` (``n = |v|``), ``fallback`` where ``n == 0``."""
    g = v / n.clamp_min(torch.finfo(v.dtype).tiny).unsqueeze(-1)
    return torch.where((n == 0).unsqueeze(-1), fallback.to(g.dtype).expand_as(g), g)


def _box_sdf(p: torch.Tensor, half: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact signed distance of points ``p`` (coordinates along ``dim``) to the box ``|x_i| <= half_i``
    centred at the origin, and its gradient (same layout as ``p``)."""
    q = p.abs() - half
    qmax, idx = q.max(dim=dim)
    qc = q.clamp_min(0)
    out = torch.linalg.vector_norm(qc, dim=dim)
    sdf = out + qmax.clamp_max(0)
    w = qc / out.clamp_min(torch.finfo(p.dtype).tiny).unsqueeze(dim)
    w = w.scatter_add(dim, idx.unsqueeze(dim), (out == 0).unsqueeze(dim).to(p.dtype))
    return sdf, w.copysign(p)
