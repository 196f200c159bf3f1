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

Motion retargeting (a :class:`batchik.RetargetResult`, with the robot it was retargeted to where
its kinematics are needed): :func:`foot_contacts` (feet heights, stances, sliding), :func:`joint_trajectories`
(joints against their URDF position and velocity limits), :func:`tracking_errors` (per task frame) and
:func:`retarget_summary` (the per-clip metrics of many clips, also from a folder ``RetargetResult.save`` wrote).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch

from .checks import check_choice, check_int, check_poses, is_real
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
    "foot_contacts",
    "joint_trajectories",
    "tracking_errors",
    "retarget_summary",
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


# ----- motion retargeting ---------------------------------------------------------------------
_FLOOR = 1e-12  # [m] tracking errors of exactly 0 are drawn here on log axes


def _retarget_result(result):
    from .retargeting import RetargetResult

    if not isinstance(result, RetargetResult):
        raise InputTypeError(f"result: expected a batchik.RetargetResult (from batchik.retarget), got "
                             f"{type(result).__name__}", argument="result")
    return result


def _clip_of(result, clip) -> tuple[int, int]:
    """``(c, T)``: the index of ``clip`` (an index or a clip name) in ``result`` and its frame count."""
    c = result.clip_index(clip)
    return c, int(result.valid[c].sum())


def _retarget_robot(robot, result):
    """The floating robot ``result`` was retargeted to (a :class:`Robot` or a bundled name) and the
    ``(dof,)`` columns of ``result.q`` in its ``joint_names`` order."""
    from .robots import Robot

    if isinstance(robot, str):
        from .loading import load_robot

        robot = load_robot(robot, list(result.frames), floating_base=True, dtype=torch.float64)
    if not isinstance(robot, Robot):
        raise InputTypeError(f"robot: expected a batchik Robot or a bundled robot's name, got {type(robot).__name__}",
                             argument="robot")
    if not robot.floating:
        raise InputError(f"robot: a retargeted clip moves a floating base; {robot.name} is loaded with a fixed one",
                         argument="robot")
    if sorted(robot.joint_names) != sorted(result.joint_names):
        missing = sorted(set(result.joint_names) - set(robot.joint_names))
        extra = sorted(set(robot.joint_names) - set(result.joint_names))
        raise InputError(f"robot: {robot.name}'s joints are not the result's (the result's it lacks: {missing}; "
                         f"its own the result lacks: {extra})", argument="robot")
    return robot, np.array([result.joint_names.index(n) for n in robot.joint_names])


def _frame_positions(robot, columns, q, base, frames) -> np.ndarray:
    """``(T, K, 3)`` world positions [m] of the named frames at ``q (T, dof)`` (the result's column
    order) and ``base (T, 7)``, by Pinocchio in float64."""
    import pinocchio as pin

    pm = robot.pinocchio
    model, data = pm.model, pm.model.createData()
    ids = []
    for name in frames:
        if not model.existFrame(name):
            raise InputError(f"robot: {robot.name} has no frame {name!r} (a frame of the result)", argument="robot")
        ids.append(model.getFrameId(name))
    out = np.zeros((len(q), len(frames), 3))
    for t in range(len(q)):
        x = pm.to_pinocchio(q[t, columns])
        x[:7] = base[t]
        pin.forwardKinematics(model, data, x)
        out[t] = [pin.updateFramePlacement(model, data, f).translation for f in ids]
    return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, stop)]`` of the runs of True in ``mask (T,)``."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.nonzero(edges == 1)[0].tolist(), np.nonzero(edges == -1)[0].tolist()))


def foot_contacts(result, robot, clip=0, *, title: str | None = None):
    """A clip's feet over time: each contact frame's height above the floor (top) with the frames
    where it stands shaded in its colour and the floor line at 0, and how far a standing foot moves
    between two standing frames (bottom, [mm]: the clip's foot sliding).

    A foot's height is its frame's world height (Pinocchio, float64, at ``q`` and ``base_pose``) less
    its standing height: where the retargeting holds that frame while the sole is on the floor (the
    height of its held targets, ``target_feet``), so that a foot standing on the floor is at 0 and a
    negative height sinks into it.

    Args:
        result: a :class:`batchik.RetargetResult`.
        robot: the robot it was retargeted to: a floating-base :class:`batchik.Robot` or a bundled
            name (``"g1"``), its joints those of the result.
        clip: the clip, by index or name.
    """
    res = _retarget_result(result)
    c, T = _clip_of(res, clip)
    robot, columns = _retarget_robot(robot, res)
    feet = res.contact_frames
    if not feet:
        raise InputError("result: it has no contact frames (its mapping has no feet)", argument="result")
    K = len(feet)
    p = _frame_positions(robot, columns, res.q[c, :T], res.base_pose[c, :T], feet)  # (T, K, 3)
    contact = res.contact[c, :T]  # (T, K)
    z_target = res.target_feet[..., 2, 3]  # (C, T, K)
    stand = np.zeros(K)
    for k in range(K):  # the held targets of any clip, else the lowest target (a clip with no stance)
        held = z_target[..., k][res.contact[..., k] & res.valid]
        stand[k] = np.median(held) if held.size else np.nanmin(z_target[..., k][res.valid])
    t = np.arange(T) / res.fps
    fig = _figure(nrows=2, size=(8.0, 2.8))
    ax_h, ax_s = fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2)
    ax_s.sharex(ax_h)
    worst = 0.0
    for k, name in enumerate(feet):
        (line,) = ax_h.plot(t, p[:, k, 2] - stand[k], label=name)
        color = line.get_color()
        for a, b in _runs(contact[:, k]):
            ax_h.axvspan(t[a] - 0.5 / res.fps, t[b - 1] + 0.5 / res.fps, color=color, alpha=0.15, lw=0,
                         gid=f"contact:{name}")
        both = contact[1:, k] & contact[:-1, k]
        slide = np.linalg.norm(np.diff(p[:, k], axis=0), axis=-1)[both]
        worst = max(worst, float(slide.max(initial=0.0)))
        ax_s.plot(t[1:][both], 1000 * slide, ls="none", marker="o", ms=3, color=color, label=name)
    ax_h.axhline(0.0, color="k", lw=1, label="floor", gid="floor")
    ax_h.set_ylabel("height above the floor [m]")
    ax_h.legend(fontsize="small", loc="upper right")
    ax_s.set_ylabel("sliding per standing frame [mm]")
    ax_s.set_xlabel("time [s]")
    ax_s.set_ylim(bottom=0)
    for ax in (ax_h, ax_s):
        ax.grid(True, alpha=0.3)
    fig.suptitle(title or f"{res.clips[c]}: feet (shaded: standing), sliding at most {1000 * worst:.2f} mm per frame")
    return fig


def joint_trajectories(result, robot, joints, clip=0, *, title: str | None = None):
    """Chosen joints of a clip over time: their values with their URDF limits (top; dashed, in the
    joint's colour) and their velocity usage ``|dq/dt| / v_max`` between frames (bottom; the limit at
    1, dotted), ``v_max`` the URDF's velocity limit (a joint without one has no usage line drawn).

    Args:
        result: a :class:`batchik.RetargetResult`.
        robot: the robot it was retargeted to (a floating-base :class:`batchik.Robot` or a bundled
            name): its limits.
        joints: a joint name or a sequence of them (``result.joint_names``).
        clip: the clip, by index or name.
    """
    res = _retarget_result(result)
    c, T = _clip_of(res, clip)
    robot, _ = _retarget_robot(robot, res)
    if isinstance(joints, str):
        joints = [joints]
    if not isinstance(joints, Sequence) or not joints or not all(isinstance(j, str) for j in joints):
        raise InputTypeError(f"joints: expected a joint name or a non-empty sequence of them, got {joints!r}",
                             argument="joints")
    from .errors import close_names

    for j in joints:
        if j not in res.joint_names:
            raise InputError(f"joints: {j!r} is not a joint of the result; close names: "
                             f"{close_names(j, res.joint_names)}", argument="joints")
    lo, hi = robot.limits64
    vmax = robot.velocity_limits.double().cpu().numpy()
    t = np.arange(T) / res.fps
    fig = _figure(nrows=2, size=(8.0, 2.8))
    ax_q, ax_v = fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2)
    ax_v.sharex(ax_q)
    for name in joints:
        q = res.q[c, :T, res.joint_names.index(name)]
        (line,) = ax_q.plot(t, q, label=name, gid=f"joint:{name}")
        color = line.get_color()
        k = robot.joint_names.index(name)
        for bound, value in (("lower", lo[k]), ("upper", hi[k])):
            if np.isfinite(value):
                ax_q.axhline(value, color=color, ls="--", lw=1, gid=f"limit:{name}:{bound}")
        usage = np.abs(np.diff(q)) * res.fps / vmax[k] if np.isfinite(vmax[k]) and vmax[k] > 0 else \
            np.full(T - 1, np.nan)
        ax_v.plot(t[1:] - 0.5 / res.fps, usage, color=color, marker=".", label=name, gid=f"usage:{name}")
    ax_v.axhline(1.0, color="k", ls=":", lw=1, gid="velocity limit")
    ax_q.set_ylabel("q [rad, m]")
    ax_v.set_ylabel("|dq/dt| / v_max")
    ax_v.set_xlabel("time [s]")
    ax_v.set_ylim(bottom=0)
    ax_q.legend(fontsize="small", loc="upper right", ncol=2 if len(joints) > 4 else 1)
    for ax in (ax_q, ax_v):
        ax.grid(True, alpha=0.3)
    fig.suptitle(title or f"{res.clips[c]}: joints (dashed: URDF limits) and velocity usage (dotted: the limit)")
    return fig


def _task_labels(res) -> list[str]:
    """The task frames' labels: a foot's frame name, a position task's keypoint (from the metrics,
    in the mapping's order) where it is known."""
    K = len(res.contact_frames)
    keypoints = list(res.metrics[0].get("tracking_error", {})) if res.metrics else []
    tasks = list(res.frames[K:])
    if len(keypoints) == len(tasks):
        tasks = [f"{kp} ({f})" for kp, f in zip(keypoints, tasks)]
    return list(res.frames[:K]) + tasks


def tracking_errors(result, clip=None, *, kind: str = "box", title: str | None = None):
    """Each task frame's position error [m] (Pinocchio, float64; the feet first, then the mapped
    keypoints), on a log axis.

    Args:
        result: a :class:`batchik.RetargetResult`.
        clip: the clip (index or name); ``None``: every frame of every clip (``kind="box"``).
        kind: ``"box"``, a box per task frame over the frames; ``"lines"``, one line per task frame
            over time (one clip).
    """
    res = _retarget_result(result)
    kind = check_choice("kind", kind, ("box", "lines"))
    if clip is None and kind == "lines":
        if len(res.clips) != 1:
            raise InputError(f"clip: kind='lines' draws one clip; pick one of {list(res.clips)}", argument="clip")
        clip = 0
    labels = _task_labels(res)
    fig = _figure(size=(8.0, 3.8))
    ax = fig.add_subplot()
    if kind == "box":
        rows = res.valid if clip is None else np.arange(len(res.clips))[:, None] == _clip_of(res, clip)[0]
        rows = rows & res.valid
        errors = [np.maximum(res.pos_err[..., f][rows], _FLOOR) for f in range(len(res.frames))]
        ax.boxplot(errors, whis=(0, 100))
        ax.set_xticks(np.arange(1, len(labels) + 1), labels)  # (boxplot's own label keyword was renamed in 3.9)
        ax.tick_params(axis="x", labelrotation=60, labelsize="small")
        ax.set_ylabel("position error [m]")
        where = "every clip" if clip is None else res.clips[_clip_of(res, clip)[0]]
    else:
        c, T = _clip_of(res, clip)
        t = np.arange(T) / res.fps
        for f, label in enumerate(labels):
            ax.plot(t, np.maximum(res.pos_err[c, :T, f], _FLOOR), label=label)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("position error [m]")
        ax.legend(fontsize="x-small", ncol=2)
        where = res.clips[c]
    ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(title or f"Tracking error per task frame: {where}")
    return fig


_SUMMARY = (("foot_sliding_max", "foot sliding, max [mm per frame]", 1000.0),
            ("floor_penetration_max", "floor penetration, max [mm]", 1000.0),
            ("jitter", "jitter, mean |q''| [rad/s^2]", 1.0),
            ("success_rate", "frames within tolerance [%]", 100.0))


def _clip_metrics(data) -> list[dict]:
    """One metrics dict per clip from a result, results, the dicts themselves, or a folder (or the
    ``metrics.json`` file) that :meth:`batchik.RetargetResult.save` wrote."""
    import json
    from pathlib import Path

    from .retargeting import RetargetResult

    if isinstance(data, RetargetResult):
        return list(data.metrics)
    if isinstance(data, (str, Path)):
        path = Path(data)
        if path.is_dir():
            path = path / "metrics.json"
        if not path.is_file():
            raise InputError(f"data: no file {str(path)!r} (RetargetResult.save writes DIR/metrics.json)",
                             argument="data")
        try:
            data = json.loads(path.read_text())
        except (ValueError, OSError) as exc:
            raise InputError(f"data: {path} is not readable JSON ({exc})", argument="data") from None
    if hasattr(data, "column_names") or hasattr(data, "to_numpy") or (isinstance(data, Mapping) and "jitter" in data):
        names, column = _columns(data)  # a table of one row per clip: read_retarget(DIR)'s metrics, say
        keys = [k for k in ("clip", "frames", "success_rate", "foot_sliding_max", "floor_penetration_max", "jitter",
                            "limit_violations", "velocity_violations") if k in names]
        cols = {k: np.asarray(column(k)) for k in keys}
        n = len(next(iter(cols.values()))) if cols else 0
        if not n:
            raise InputError(f"data: the metrics table has no rows or none of the metric columns (it has {names})",
                             argument="data")
        return [{k: v[i].item() if hasattr(v[i], "item") else v[i] for k, v in cols.items()} for i in range(n)]
    if isinstance(data, Sequence) and not isinstance(data, str) and data:
        if all(isinstance(r, RetargetResult) for r in data):
            return [m for r in data for m in r.metrics]
        if all(isinstance(m, Mapping) for m in data):
            return list(data)
    raise InputTypeError(f"data: expected a RetargetResult, a non-empty sequence of them or of per-clip metrics "
                         f"dicts, a folder RetargetResult.save wrote or a metrics table, got {type(data).__name__}",
                         argument="data")


def retarget_summary(data, *, bins: int = 20, title: str | None = None):
    """Per-clip quality over many clips: histograms of the clips' foot sliding (max, mm per frame),
    floor penetration (max, mm), jitter (mean ``|q''|``, rad/s^2) and share of frames within the
    mapping's tolerances (%), as :func:`batchik.retarget` measures them in float64.

    Args:
        data: a :class:`batchik.RetargetResult`, a sequence of them, a sequence of per-clip metrics
            dicts (``RetargetResult.metrics``), the folder (or its ``metrics.json``) written by
            :meth:`batchik.RetargetResult.save`, or a table of one row per clip with the metrics as
            columns (a pyarrow ``Table``, a pandas ``DataFrame`` or a mapping of column to array: the
            metrics table of a retargeting dataset, say).
        bins: bins per histogram.
    """
    metrics = _clip_metrics(data)
    bins = check_int("bins", bins, low=1)
    for i, m in enumerate(metrics):
        missing = [k for k, _, _ in _SUMMARY if not is_real(m.get(k))]
        if missing:
            raise InputError(f"data: clip {i} ({m.get('clip', '?')}) lacks the metric(s) {missing} (numbers)",
                             argument="data")
    fig = _figure(ncols=2, nrows=2, size=(4.2, 3.0))
    for k, (key, label, scale) in enumerate(_SUMMARY):
        ax = fig.add_subplot(2, 2, k + 1)
        values = np.array([float(m[key]) for m in metrics]) * scale
        ax.hist(values, bins=bins, color="#1f77b4", alpha=0.8)
        ax.set_xlabel(label)
        ax.set_ylabel("clips")
        ax.grid(True, alpha=0.3)
    frames = np.array([float(m.get("frames", 1)) for m in metrics])
    rate = float((np.array([m["success_rate"] for m in metrics]) * frames).sum() / max(frames.sum(), 1.0))
    slow = sum(int(m.get("velocity_violations", 0)) > 0 for m in metrics)
    out = sum(int(m.get("limit_violations", 0)) > 0 for m in metrics)
    fig.suptitle(title or f"{len(metrics)} clips: {100 * rate:.1f}% of frames within tolerance\n"
                 f"clips with velocity-limit violations: {slow}, with joint-limit violations: {out}")
    return fig
