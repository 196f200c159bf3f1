"""Plots of batch IK evaluations (matplotlib): success against seeds and tolerance, error
histograms, time against batch size, and where in the workspace the failures are.

Needs the ``plots`` extra (matplotlib); ``import batchik`` does not import it. Every function
returns a ``matplotlib.figure.Figure`` built without pyplot, so it works under any backend (Agg
included, no display needed): ``fig.savefig("x.png")`` writes it, a notebook shows it.

The data are either :class:`batchik.IKResult` objects (with their targets where positions are
needed: a result does not keep its targets) or a *dataset*: a table with the columns
``target_index`` (int), ``target`` (7 floats ``x, y, z, qx, qy, qz, qw`` in the base frame),
``success`` (bool), ``pos_err`` [m], ``rot_err`` [rad] and optionally ``within_limits``, given as a
pyarrow ``Table``, a pandas ``DataFrame`` or a mapping of column name to array. A dataset may hold
several solutions per target; a target counts as solved when any of its rows is, and its errors
are those of its best row (solved first, then the smallest ``pos_err + rot_err``). A dataset
records no tolerances: ``outcomes(table, pos_tol=1e-5, rot_tol=1e-4)`` gives :class:`Outcomes`
that carry them, and every plot takes ``Outcomes`` too.

A result of several end frames (``load_robot(ee=[...])``: ``pos_err``, ``rot_err`` ``(B, F)``,
``IKResult.frames``) keeps its per-frame errors (``Outcomes.frame_pos_err`` ...), and its
``pos_err``/``rot_err`` are the worst frame's, each frame's error scaled to the solve's tolerance
(by ``pos_tol`` over that frame's own, 1 unless ``frame_options`` set one), so that re-judging them
at the solve's tolerances gives its verdict. The histograms then draw one series per frame
(labelled by its name), the success-vs-tolerance plot every frame's own curve beside the curve of
all frames, and the failure plot the target positions of every frame (red: the frames out of
tolerance in the failed targets). Targets are then ``(B, F, 4, 4)`` or ``(B, F, 7)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch

from .checks import check_poses
from .errors import InputError, InputTypeError
from .solver.result import IKResult

__all__ = [
    "Outcomes",
    "outcomes",
    "success_vs_seeds",
    "success_vs_tolerance",
    "error_histograms",
    "time_vs_batch",
    "failures_in_workspace",
    "reach_slice",
    "reach_scatter",
]

_ERR_FLOOR = 1e-16  # errors of exactly 0 are drawn here on log axes
_FAIL, _OK = "#d62728", "#9a9a9a"


@dataclass(frozen=True)
class Outcomes:
    """One row per target: what a solve or a dataset says about it (numpy arrays).

    Attributes:
        success: ``(N,)`` bool, judged by Pinocchio in float64.
        pos_err: ``(N,)`` float64 ``|p - p_target|`` [m]; for several frames the worst frame's,
            scaled (see the module docstring).
        rot_err: ``(N,)`` float64 rotation angle of ``R_target^T R`` [rad]; likewise, over the
            frames whose rotation is judged.
        within_limits: ``(N,)`` bool (all True for a dataset without that column: batchik's
            solutions are always inside the limits).
        positions: ``(N, 3)`` float64 target positions in the base frame [m] (``(N, F, 3)`` for
            several frames), or None when unknown.
        pos_tol, rot_tol: the tolerances ``success`` was judged with [m], [rad], or None when
            unknown (a dataset) or unused (``rot_tol`` of a position-only solve).
        frames: ``(F,)`` the end frames of a result of several, else ``()``; then:
        frame_pos_err, frame_rot_err: ``(N, F)`` each frame's own errors [m], [rad] (a masked
            frame's are 0).
        frame_pos_tol: ``(F,)`` each frame's own position tolerance [m].
        frame_rot_tol: ``(F,)`` each frame's own rotation tolerance [rad], ``nan`` where the
            frame's rotation is not judged (position only).
    """

    success: np.ndarray
    pos_err: np.ndarray
    rot_err: np.ndarray
    within_limits: np.ndarray
    positions: np.ndarray | None
    pos_tol: float | None
    rot_tol: float | None
    frames: tuple[str, ...] = ()
    frame_pos_err: np.ndarray | None = None
    frame_rot_err: np.ndarray | None = None
    frame_pos_tol: np.ndarray | None = None
    frame_rot_tol: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.success)

    def frame_within(self, pos_tol: float | None, rot_tol: float | None) -> np.ndarray:
        """``(N, F)`` bool: each frame's errors within these tolerances, each frame's scaled to
        the solve's as for ``pos_err`` (``None`` ignores that error; limits not included)."""
        if not self.frames:
            raise InputError("frame_within: these outcomes have no frames (one end frame)")
        ok = np.ones(self.frame_pos_err.shape, bool)
        if pos_tol is not None:
            ok &= self.frame_pos_err * (self.pos_tol / self.frame_pos_tol) <= pos_tol
        judged = np.isfinite(self.frame_rot_tol)
        if rot_tol is not None and self.rot_tol is not None:
            scale = np.where(judged, self.rot_tol / np.where(judged, self.frame_rot_tol, 1.0), 0.0)
            ok &= self.frame_rot_err * scale <= rot_tol
        return ok

    def failed_frames(self) -> np.ndarray:
        """``(N, F)`` bool: the frames of the failed targets that are out of their own tolerance
        (every frame of a failed target that has none: it failed on its limits)."""
        out = ~self.frame_within(self.pos_tol, self.rot_tol) & ~self.success[:, None]
        none = ~self.success & ~out.any(1)
        out[none] = True
        return out

    def success_at(self, pos_tol: float | None, rot_tol: float | None) -> np.ndarray:
        """``(N,)`` bool: solved at these tolerances (``None`` ignores that error)."""
        ok = self.within_limits.copy()
        if pos_tol is not None:
            ok &= self.pos_err <= pos_tol
        if rot_tol is not None:
            ok &= self.rot_err <= rot_tol
        return ok


def outcomes(data, targets=None, *, pos_tol: float | None = None, rot_tol: float | None = None) -> Outcomes:
    """:class:`Outcomes` of an ``IKResult`` (with its ``targets (B, 4, 4) | (B, 7)`` when
    positions are wanted) or of a dataset table (see the module docstring), or an ``Outcomes``
    as it is. ``pos_tol``/``rot_tol`` override the tolerances recorded with the data.
    """
    if isinstance(data, Outcomes):
        out = data
    elif isinstance(data, IKResult):
        out = _result_outcomes(data, targets)
    else:
        out = _dataset_outcomes(data)
    if pos_tol is not None or rot_tol is not None:
        new_pos = out.pos_tol if pos_tol is None else float(pos_tol)
        new_rot = out.rot_tol if rot_tol is None else float(rot_tol)
        frame_tols = {}
        if out.frames:  # each frame's own tolerance follows in proportion
            frame_tols = {"frame_pos_tol": out.frame_pos_tol * (new_pos / out.pos_tol)}
            if out.rot_tol is not None and new_rot is not None:
                frame_tols["frame_rot_tol"] = out.frame_rot_tol * (new_rot / out.rot_tol)
        out = replace(out, pos_tol=new_pos, rot_tol=new_rot, **frame_tols)
    return out


def _numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _result_outcomes(res: IKResult, targets) -> Outcomes:
    pos_err = _numpy(res.pos_err).astype(np.float64)
    rot_err = _numpy(res.rot_err).astype(np.float64)
    several = pos_err.ndim == 2  # (B, F): a robot of several frames
    F = pos_err.shape[1] if several else 0
    positions = None
    if targets is not None:
        if isinstance(targets, torch.Tensor):
            targets = targets.detach().cpu()
        poses = check_poses("targets", targets, dims=("B", "F") if several else ("B",)).cpu().numpy()
        if len(poses) != len(res.q) or (several and poses.shape[1] != F):
            frames = f"{F}, " if several else ""
            raise InputError(
                f"targets: expected ({len(res.q)}, {frames}4, 4) or ({len(res.q)}, {frames}7) poses, one per result "
                f"row, got {tuple(np.shape(targets))}"
            )
        positions = poses[..., :3, 3]
    common = dict(success=_numpy(res.success).astype(bool), within_limits=_numpy(res.within_limits).astype(bool),
                  positions=positions, pos_tol=res.pos_tol, rot_tol=res.rot_tol)
    if not several:
        return Outcomes(pos_err=pos_err, rot_err=rot_err, **common)
    frames = tuple(res.frames) if len(res.frames) == F else tuple(f"frame {f}" for f in range(F))
    described = res.task.get("frames") or [{}] * F
    pos_scale = np.asarray(res.task.get("pos_scale") or [1.0] * F, dtype=np.float64)
    rot_scale = np.asarray(res.task.get("rot_scale") or [1.0] * F, dtype=np.float64)
    judged = np.array([float(t.get("rot_weight", 1.0)) > 0 for t in described]) & (res.rot_tol is not None)
    rot_tol = 1.0 if res.rot_tol is None else res.rot_tol
    frame_rot_tol = np.where(judged, rot_tol / rot_scale, np.nan)
    return Outcomes(
        pos_err=(pos_err * pos_scale).max(1, initial=0.0),
        rot_err=np.where(judged, rot_err * rot_scale, 0.0).max(1, initial=0.0),
        frames=frames, frame_pos_err=pos_err, frame_rot_err=rot_err,
        frame_pos_tol=res.pos_tol / pos_scale, frame_rot_tol=frame_rot_tol, **common,
    )


def _columns(data) -> tuple[list[str], object]:
    """Column names and a getter of one column as numpy, for a pyarrow Table, a DataFrame or a mapping."""
    if hasattr(data, "column_names") and hasattr(data, "column"):  # pyarrow.Table
        return list(data.column_names), lambda name: data.column(name).to_numpy(zero_copy_only=False)
    if hasattr(data, "columns") and hasattr(data, "to_numpy"):  # pandas.DataFrame
        return [str(c) for c in data.columns], lambda name: data[name].to_numpy()
    if isinstance(data, Mapping):
        return list(data), lambda name: _numpy(data[name])
    raise InputTypeError(
        "data: expected an IKResult, a dataset (pyarrow Table, pandas DataFrame or mapping of columns) "
        f"or Outcomes, got {type(data).__name__}"
    )


def _dataset_outcomes(data) -> Outcomes:
    names, column = _columns(data)
    missing = [c for c in ("target_index", "success", "pos_err", "rot_err") if c not in names]
    if missing:
        raise InputError(f"data: dataset lacks the column(s) {missing}; it has {names}")
    index = np.asarray(column("target_index")).astype(np.int64)
    n = len(index)
    success = np.asarray(column("success")).astype(bool)
    pos_err = np.asarray(column("pos_err"), dtype=np.float64)
    rot_err = np.asarray(column("rot_err"), dtype=np.float64)
    within = np.asarray(column("within_limits")).astype(bool) if "within_limits" in names else np.ones(n, bool)
    positions = None
    if "target" in names:
        raw = column("target")
        target = np.stack([np.asarray(t, dtype=np.float64) for t in raw]) if raw.dtype == object else np.asarray(raw)
        if target.shape != (n, 7):
            raise InputError(f"data: column 'target' must hold 7 numbers [x y z qx qy qz qw] per row, got {target.shape}")
        positions = target[:, :3]
    for name, col in (("success", success), ("pos_err", pos_err), ("rot_err", rot_err), ("within_limits", within)):
        if col.shape != (n,):
            raise InputError(f"data: column {name!r} has shape {col.shape}, expected ({n},) like target_index")
    # Best row of each target: sorted by target, then solved rows first, then the smallest error,
    # so a target's first row is solved exactly when any of its rows is.
    order = np.lexsort((pos_err + rot_err, ~success, index))
    first = order[np.r_[True, index[order][1:] != index[order][:-1]]] if n else order
    return Outcomes(
        success=success[first],
        pos_err=pos_err[first],
        rot_err=rot_err[first],
        within_limits=within[first],
        positions=None if positions is None else positions[first],
        pos_tol=None,
        rot_tol=None,
    )


def _labelled(data) -> list[tuple[str | None, object]]:
    """``[(label, item)]`` from one item or a mapping of labels to items."""
    if isinstance(data, Mapping) and data and all(isinstance(k, str) for k in data) and not _is_dataset(data):
        return list(data.items())
    return [(None, data)]


def _is_dataset(data) -> bool:
    return isinstance(data, Mapping) and "target_index" in data


def _figure(ncols: int = 1, nrows: int = 1, size=(5.0, 3.6)):
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:  # the optional extra is missing
        raise ImportError("batchik.plots needs matplotlib: pip install 'batchik[plots]'") from exc

    fig = Figure(figsize=(size[0] * ncols, size[1] * nrows), layout="constrained")
    return fig


def _results_list(results, name: str) -> list[IKResult]:
    items = list(results) if isinstance(results, Sequence) else None
    if not items or not all(isinstance(r, IKResult) for r in items):
        raise InputTypeError(f"{name}: expected a non-empty sequence of IKResult, got {type(results).__name__}")
    return items


# ----- the plots ------------------------------------------------------------------------------
def success_vs_seeds(results, *, title: str | None = None):
    """Success rate [%] against seeds per target.

    Args:
        results: a sequence of :class:`IKResult` from solves of the same targets with different
            ``seeds_per_target`` (read from each result's config), or a mapping of a label (a
            robot name) to such a sequence: one line each.
    """
    fig = _figure()
    ax = fig.add_subplot()
    seeds: set[int] = set()
    for label, items in _labelled(results):
        rs = sorted(_results_list(items, "results"), key=lambda r: r.config.seeds_per_target)
        x = [r.all_q.shape[1] for r in rs]
        y = [100 * r.success_rate for r in rs]
        ax.plot(x, y, marker="o", label=label)
        seeds.update(x)
    ax.set_xscale("log", base=2)
    ax.set_xticks(sorted(seeds), [str(s) for s in sorted(seeds)])
    ax.yaxis.get_major_formatter().set_useOffset(False)
    ax.set_xlabel("seeds per target")
    ax.set_ylabel("success [%]")
    ax.set_title(title or "Success rate vs seeds per target")
    ax.grid(True, which="both", alpha=0.3)
    if ax.get_legend_handles_labels()[1]:
        ax.legend()
    return fig


def success_vs_tolerance(data, targets=None, *, tolerances=None, title: str | None = None):
    """Success rate [%] of the returned solutions against the position and the rotation tolerance.

    Left: success against ``pos_tol`` (rotation judged at the data's ``rot_tol``, when known);
    right: against ``rot_tol`` (position at the data's ``pos_tol``). It re-judges the same
    solutions with other tolerances, from their float64 errors; it does not solve again.

    Several frames: the curve of all frames (the verdict) and, for one item, each frame's own
    (dashed, labelled by the frame, its errors only), the frames' errors scaled to the solve's
    tolerance (see the module docstring).

    Args:
        data: an ``IKResult``, a dataset or ``Outcomes``, or a mapping of labels to them.
        tolerances: the tolerance grid for both axes (default ``logspace(-10, -1, 91)``) [m], [rad].
    """
    grid = np.logspace(-10, -1, 91) if tolerances is None else np.asarray(tolerances, dtype=np.float64)
    fig = _figure(ncols=2)
    ax_p, ax_r = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    items = _labelled(data)
    for label, item in items:
        o = outcomes(item, targets)
        every = label if not o.frames else f"{label}: all frames" if label else "all frames"
        (line,) = ax_p.plot(grid, [100 * o.success_at(t, o.rot_tol).mean() for t in grid], label=every)
        ax_r.plot(grid, [100 * o.success_at(o.pos_tol, t).mean() for t in grid], label=every, color=line.get_color())
        if o.frames and len(items) == 1:  # each frame's own curve (its errors only, not the limits)
            # (T, F): each frame's share within every tolerance of the grid, computed once for all frames
            by_pos = 100 * np.stack([o.frame_within(t, o.rot_tol).mean(0) for t in grid])
            by_rot = 100 * np.stack([o.frame_within(o.pos_tol, t).mean(0) for t in grid])
            for f, name in enumerate(o.frames):
                (fl,) = ax_p.plot(grid, by_pos[:, f], ls="--", lw=1, label=name)
                if np.isfinite(o.frame_rot_tol[f]):
                    ax_r.plot(grid, by_rot[:, f], ls="--", lw=1, label=name, color=fl.get_color())
        for ax, tol in ((ax_p, o.pos_tol), (ax_r, o.rot_tol)):
            if tol is not None:
                ax.axvline(tol, color="k", ls=":", lw=1)
    ax_p.set_xlabel("position tolerance [m]")
    ax_r.set_xlabel("rotation tolerance [rad]")
    for ax in (ax_p, ax_r):
        ax.set_xscale("log")
        ax.set_ylabel("success [%]")
        ax.set_ylim(-2, 102)
        ax.grid(True, which="both", alpha=0.3)
    labels = ax_p.get_legend_handles_labels()[1]
    if labels:  # the curves rise on the left: the lower right is free
        ax_p.legend(loc="lower right", fontsize="small", ncol=2 if len(labels) > 6 else 1)
    fig.suptitle(title or "Success rate vs tolerance (dotted: the tolerance solved for)")
    return fig


def error_histograms(data, *, bins: int = 60, title: str | None = None):
    """Histograms of ``pos_err`` [m] and ``rot_err`` [rad] on log axes (zero errors at 1e-16).

    Several frames: one series per frame, labelled by its name (``"label: frame"`` for a mapping),
    each frame's own errors against its own tolerance (a frame whose rotation is not judged has no
    ``rot_err`` series; a masked frame's zeros sit at the floor).

    Args:
        data: an ``IKResult``, a dataset or ``Outcomes``, or a mapping of labels to them.
        bins: number of log-spaced bins per histogram.
    """
    fig = _figure(ncols=2)
    axes = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    items = [(label, outcomes(item)) for label, item in _labelled(data)]
    for ax, field, unit in ((axes[0], "pos_err", "m"), (axes[1], "rot_err", "rad")):
        series = []  # (label, errors, tolerance)
        for label, o in items:
            if not o.frames:
                series.append((label, getattr(o, field), o.pos_tol if field == "pos_err" else o.rot_tol))
                continue
            errors = o.frame_pos_err if field == "pos_err" else o.frame_rot_err
            tols = o.frame_pos_tol if field == "pos_err" else o.frame_rot_tol
            for f, name in enumerate(o.frames):
                if np.isfinite(tols[f]):
                    series.append((f"{label}: {name}" if label else name, errors[:, f], float(tols[f])))
        values = [np.maximum(v, _ERR_FLOOR) for _, v, _ in series]
        finite = np.concatenate([v[np.isfinite(v)] for v in values]) if values else np.zeros(0)
        lo, hi = (finite.min(), finite.max()) if len(finite) else (1e-10, 1.0)
        edges = np.logspace(np.log10(lo) - 0.05, np.log10(max(hi, lo * 10)) + 0.05, bins + 1)
        drawn = set()
        for (label, _, tol), v in zip(series, values):
            ax.hist(v[np.isfinite(v)], bins=edges, histtype="step", lw=1.5, label=label)
            if tol is not None and tol not in drawn:
                drawn.add(tol)
                ax.axvline(tol, color="k", ls=":", lw=1)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(f"{field} [{unit}]")
        ax.set_ylabel("targets")
        ax.grid(True, which="both", alpha=0.3)
    if axes[0].get_legend_handles_labels()[1]:
        axes[0].legend()
    fig.suptitle(title or "Final errors, Pinocchio float64 (dotted: tolerance)")
    return fig


def time_vs_batch(results, *, title: str | None = None):
    """Wall time [s] and throughput [targets/s] against batch size, from ``IKResult.timings``.

    Args:
        results: a sequence of :class:`IKResult` of different batch sizes, or a mapping of labels
            to such sequences. Left: total time (solid) and, with one line only, its parts
            (iterate, refine, judge; dashed); right: targets per second.
    """
    fig = _figure(ncols=2)
    ax_t, ax_s = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    groups = _labelled(results)
    for label, items in groups:
        rs = sorted(_results_list(items, "results"), key=lambda r: len(r.q))
        b = np.array([len(r.q) for r in rs])
        total = np.array([r.timings["total"] for r in rs])
        (line,) = ax_t.plot(b, total, marker="o", label=label or "total")
        if len(groups) == 1:
            for part in ("iterate", "refine", "judge"):
                ax_t.plot(b, [r.timings[part] for r in rs], ls="--", marker=".", label=part)
        ax_s.plot(b, b / np.maximum(total, 1e-12), marker="o", color=line.get_color(), label=label)
    ax_t.set_ylabel("wall time [s]")
    ax_s.set_ylabel("targets / s")
    for ax in (ax_t, ax_s):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("batch size B (targets)")
        ax.grid(True, which="both", alpha=0.3)
    ax_t.legend()
    if ax_s.get_legend_handles_labels()[1]:
        ax_s.legend()
    fig.suptitle(title or "Solve time vs batch size")
    return fig


def failures_in_workspace(data, targets=None, *, max_solved: int = 3000, title: str | None = None):
    """Where the failed targets are: a 3D scatter and its three projections (base frame, [m]).

    Failed targets are red; solved ones grey (at most ``max_solved`` of them, evenly
    subsampled, to keep the figure light). Several frames: every frame's target position is a
    point, red for the frames out of tolerance in a failed target (all of its frames when it
    failed on its limits alone: :meth:`Outcomes.failed_frames`), grey for the others.

    Args:
        data: an ``IKResult`` with its ``targets (B, 4, 4) | (B, 7)`` (``(B, F, ...)`` for several
            frames), or a dataset with a ``target`` column, or ``Outcomes`` with positions.
    """
    o = outcomes(data, targets)
    if o.positions is None:
        raise InputError("targets: the failure plot needs the target positions; pass targets= with an IKResult")
    if o.frames:
        red = o.failed_frames()
        failed, solved = o.positions[red], o.positions[~red]
    else:
        failed, solved = o.positions[~o.success], o.positions[o.success]
    if len(solved) > max_solved:
        solved = solved[np.linspace(0, len(solved) - 1, max_solved).astype(int)]
    fig = _figure(ncols=2, nrows=2, size=(4.2, 3.8))
    fig.get_layout_engine().set(wspace=0.12)  # room for the 3D panel's z label
    ax3 = fig.add_subplot(2, 2, 1, projection="3d")
    ax3.scatter(*solved.T, s=2, c=_OK, alpha=0.25, label="solved")
    ax3.scatter(*failed.T, s=10, c=_FAIL, label="failed")
    ax3.set_xlabel("x [m]")
    ax3.set_ylabel("y [m]")
    ax3.set_zlabel("z [m]")
    ax3.legend(loc="upper left", fontsize="small")
    for k, (i, j) in enumerate(((0, 1), (0, 2), (1, 2))):
        ax = fig.add_subplot(2, 2, k + 2)
        ax.scatter(solved[:, i], solved[:, j], s=2, c=_OK, alpha=0.25)
        ax.scatter(failed[:, i], failed[:, j], s=10, c=_FAIL)
        ax.set_xlabel(f"{'xyz'[i]} [m]")
        ax.set_ylabel(f"{'xyz'[j]} [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    n_failed = int((~o.success).sum())
    which = "; red: the frames out of tolerance" if o.frames else ""
    fig.suptitle(title or f"Failed targets: {n_failed} of {len(o)} ({100 * n_failed / max(len(o), 1):.2f}%){which}")
    return fig


# ----- reachability maps ----------------------------------------------------------------------
def _reach_map(m):
    from .reach import ReachMap

    if not isinstance(m, ReachMap):
        raise InputTypeError(f"reach_map: expected a batchik.ReachMap (ReachMap.load(DIR)), got {type(m).__name__}",
                             argument="reach_map")
    return m


def reach_slice(reach_map, axis: str = "z", value: float | None = None, *, title: str | None = None):
    """A plane of a reachability map: each voxel's reached fraction of orientations, at the plane
    of voxels nearest ``axis = value`` [m] (default: through the reach sphere's centre), base frame;
    blank where no voxel was solved (outside the reach sphere).

    Args:
        reach_map: a :class:`batchik.ReachMap`.
        axis: ``"x"``, ``"y"`` or ``"z"``, the plane's normal.
    """
    m = _reach_map(reach_map)
    frac, u, v, at = m.slice(axis, value)
    names = [a for a in "xyz" if a != axis]
    res = m.settings.resolution
    fig = _figure(size=(5.4, 4.4))
    ax = fig.add_subplot(1, 1, 1)
    img = ax.imshow(frac.T, origin="lower", cmap="viridis", vmin=0, vmax=1, interpolation="nearest",
                    extent=(u[0] - res / 2, u[-1] + res / 2, v[0] - res / 2, v[-1] + res / 2))
    fig.colorbar(img, ax=ax, label="reached fraction of orientations")
    ax.set_xlabel(f"{names[0]} [m]")
    ax.set_ylabel(f"{names[1]} [m]")
    ax.set_aspect("equal")
    fig.suptitle(title or f"Reachability of {m.settings.robot}: {axis} = {at:.3f} m "
                 f"({m.settings.resolution:g} m voxels, {m.settings.orientations} orientations)")
    return fig


def reach_scatter(reach_map, *, min_fraction: float = 0.0, max_points: int = 20_000, title: str | None = None):
    """A reachability map in 3D: the centres of the voxels reached in more than ``min_fraction`` of
    their orientations, coloured by that fraction (base frame, [m]); at most ``max_points`` of them,
    evenly subsampled."""
    m = _reach_map(reach_map)
    keep = np.nonzero(m.fraction > min_fraction)[0]
    if len(keep) > max_points:
        keep = keep[np.linspace(0, len(keep) - 1, max_points).astype(int)]
    c = m.centers[keep]
    fig = _figure(size=(5.6, 4.8))
    ax = fig.add_subplot(1, 1, 1, projection="3d")
    pts = ax.scatter(c[:, 0], c[:, 1], c[:, 2], c=m.fraction[keep], cmap="viridis", vmin=0, vmax=1, s=6,
                     alpha=0.6, depthshade=False)
    fig.colorbar(pts, ax=ax, label="reached fraction of orientations", shrink=0.7)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    fig.suptitle(title or f"Reachability of {m.settings.robot}: {len(keep):,} of {len(m.voxels):,} voxels "
                 f"(fraction > {min_fraction:g})")
    return fig
