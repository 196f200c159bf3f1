"""Evaluation reports: solve random reachable targets for some robots, plot, write HTML or Markdown.

``batchik report --robot panda ur5`` is :func:`evaluate` then :func:`write_report`. Per robot:
``n`` targets are the FK of configurations drawn uniformly in the limits (so every one is
reachable); they are solved once per entry of ``seeds`` with plain multi-start (uniform seeds, no
restarts: :data:`SEED_SWEEP`), so that the success-vs-seeds curve shows what the seeds alone do
(the solver's defaults add library seeds and restarts, and solve nearly all of them with any
count); the solve with the most seeds that still fails some targets shows where the hard ones are. Prefixes of the targets of the
``batch_sizes`` are solved with the default settings (the time-vs-batch curve, and the table). The report has the four plot kinds of
:mod:`batchik.plots` as PNG files, a table of numbers and the settings; ``report.json`` holds the
numbers too. Needs the ``plots`` extra (matplotlib).

A robot of several end frames (``load_robot(ee=[...])``, the bundled ``talos``, ``baxter`` ...):
its targets are every frame's pose ``(n, F, 4, 4)`` at the random configurations (a floating base
at the identity, targets in the world frame); the table's errors are each target's worst frame's,
the histograms and the tolerance curves per frame, and the failure plot shows every frame's target
position (red: the frames out of tolerance). See :mod:`batchik.plots`.
"""

from __future__ import annotations

import html
import json
import os
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from types import MappingProxyType

import numpy as np
import torch

from .checks import check_choice, check_int
from .errors import InputError, InputTypeError, StorageError
from .loading import load_robot
from .robots import Robot
from .solver import IKResult, SolveConfig, solve

__all__ = ["RobotEvaluation", "evaluate_robot", "evaluate", "write_report", "check_report_dir", "REPORT_FORMATS"]

REPORT_FORMATS = ("html", "md")
DEFAULT_SEEDS = (1, 2, 4, 8)
SEED_SWEEP = MappingProxyType({"seeding": "uniform", "restarts": False})  # settings of the seeds sweep's solves


@dataclass(frozen=True, eq=False)
class RobotEvaluation:
    """The solves behind one robot's part of a report.

    Attributes:
        robot: the robot solved for.
        targets: ``(n, 4, 4)`` float64 target poses in the base frame (FK of random ``q``);
            ``(n, F, 4, 4)`` for a robot of several end frames.
        by_seeds: one :class:`IKResult` per seeds-per-target setting, all on ``targets``, in
            increasing seeds, solved with :data:`SEED_SWEEP` on top of the settings.
        by_batch: one :class:`IKResult` per batch size (the first ``B`` targets, default seeds).
        main: the result with the solver's default seeds on all targets (also in ``by_batch``).
        wall: seconds the whole evaluation took.
    """

    robot: Robot
    targets: torch.Tensor
    by_seeds: tuple[IKResult, ...]
    by_batch: tuple[IKResult, ...]
    main: IKResult
    wall: float

    def summary(self) -> dict:
        """The numbers of the report for this robot, as plain values (for several end frames the
        errors' percentiles are of each target's worst frame; ``frames`` lists them, ``floating``
        says whether the base floats)."""
        s = self.main.stats()
        if self.main.pos_err.ndim == 2:  # (B, F): the worst frame of each target
            from .plots import outcomes

            o = outcomes(self.main)
            for name, v in (("pos_err", o.pos_err), ("rot_err", o.rot_err)):
                if len(v):
                    s[f"{name}_median"] = float(np.median(v))
                    s[f"{name}_p99"] = float(np.quantile(v, 0.99))
        return {
            "robot": self.robot.name,
            "dof": self.robot.dof,
            "frames": list(self.robot.frames),
            "floating": self.robot.floating,
            "targets": len(self.targets),
            "success_rate": s["success_rate"],
            "pos_err_median": s.get("pos_err_median"),
            "pos_err_p99": s.get("pos_err_p99"),
            "rot_err_median": s.get("rot_err_median"),
            "rot_err_p99": s.get("rot_err_p99"),
            "seconds": self.main.timings["total"],
            "targets_per_s": len(self.targets) / max(self.main.timings["total"], 1e-12),
            "success_by_seeds": {str(r.all_q.shape[1]): r.success_rate for r in self.by_seeds},
            "seconds_by_batch": {str(len(r.q)): r.timings["total"] for r in self.by_batch},
        }


def _check_sizes(name: str, values, n: int | None = None) -> tuple[int, ...]:
    if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
        raise InputTypeError(f"{name}: expected a sequence of positive ints, got {type(values).__name__}")
    out = tuple(check_int(name, v, low=1) for v in values)
    if not out:
        raise InputError(f"{name}: expected a non-empty sequence of positive ints, got {list(values)}")
    if n is not None and max(out) > n:
        raise InputError(f"{name}: batch sizes must be at most n={n}, got {list(out)}")
    return tuple(sorted(set(out)))


def evaluate_robot(
    robot: Robot | str,
    n: int = 1000,
    *,
    seeds: Sequence[int] = DEFAULT_SEEDS,
    batch_sizes: Sequence[int] | None = None,
    generator: int = 0,
    **settings,
) -> RobotEvaluation:
    """Solve ``n`` reachable random targets for ``robot`` at each of ``seeds`` seeds per target,
    and prefixes of them at each of ``batch_sizes`` (default: ``n/16, n/4, n`` rounded, at least 1).

    ``robot`` is a :class:`Robot` or a name/URDF for :func:`load_robot`; ``settings`` are
    :class:`SolveConfig` fields for every solve (``seeds_per_target`` is set by ``seeds``);
    ``generator`` seeds the targets and the solver (reproducible).
    """
    if isinstance(robot, str):
        robot = load_robot(robot)
    elif not isinstance(robot, Robot):
        raise InputTypeError(f"robot: expected a Robot or a robot name, got {type(robot).__name__}")
    n = check_int("n", n, low=1)
    if "seeds_per_target" in settings:
        raise InputError("settings: seeds_per_target is set by seeds=")
    sweep = {**settings, **SEED_SWEEP}
    seeds = _check_sizes("seeds", seeds)
    sizes = _check_sizes("batch_sizes", batch_sizes if batch_sizes is not None else
                         {max(1, n // 16), max(1, n // 4), n}, n)
    t0 = time.perf_counter()
    targets = robot.fk(robot.sample(n, generator=generator + 1)).double()
    poses = targets.to(robot.dtype)
    solve(robot, poses[: min(n, 32)], generator=generator, **settings)  # warm-up: the times are of warm solves
    by_seeds = tuple(solve(robot, poses, generator=generator, seeds_per_target=s, **sweep) for s in seeds)
    by_batch = tuple(solve(robot, poses[:b], generator=generator, **settings) for b in sizes)
    return RobotEvaluation(robot, targets.cpu(), by_seeds, by_batch, by_batch[-1] if sizes[-1] == n else
                           solve(robot, poses, generator=generator, **settings), time.perf_counter() - t0)


def evaluate(robots: Sequence[Robot | str], n: int = 1000, **kwargs) -> list[RobotEvaluation]:
    """:func:`evaluate_robot` for each robot (same ``n`` and settings)."""
    if isinstance(robots, (str, Robot)):
        robots = [robots]
    if not robots:
        raise InputError("robots: expected at least one robot")
    return [evaluate_robot(r, n, **kwargs) for r in robots]


def _plots(evaluations: list[RobotEvaluation], out: Path, dpi: int) -> list[tuple[str, str]]:
    """Write the figures as PNG into ``out``; returns ``[(file name, caption)]``."""
    from . import plots

    by_name = {e.robot.name: e for e in evaluations}
    figures = [
        ("success_vs_seeds.png", "Success rate against seeds per target (the same targets; uniform seeds, no restarts)",
         plots.success_vs_seeds({k: e.by_seeds for k, e in by_name.items()})),
        ("success_vs_tolerance.png", "Success rate of the default solve re-judged at other tolerances",
         plots.success_vs_tolerance({k: e.main for k, e in by_name.items()})),
        ("error_histograms.png", "Final position and rotation errors of the default solve (Pinocchio float64)",
         plots.error_histograms({k: e.main for k, e in by_name.items()})),
        ("time_vs_batch.png", "Solve time and throughput against batch size",
         plots.time_vs_batch({k: e.by_batch for k, e in by_name.items()})),
    ]
    for k, e in by_name.items():
        # the most seeds that still leave failures: where the hard targets are
        hard = next((r for r in reversed(e.by_seeds) if not bool(r.success.all())), e.by_seeds[0])
        figures.append((
            f"failures_{k}.png", f"{k}: targets failed with {hard.all_q.shape[1]} uniform seed(s) per target, no restarts",
            plots.failures_in_workspace(hard, e.targets, title=f"{k}: failed targets with {hard.all_q.shape[1]} "
                                        f"seed(s): {int((~hard.success).sum())} of {len(hard.q)}"),
        ))
    for name, _, fig in figures:
        fig.savefig(out / name, dpi=dpi)
    return [(name, caption) for name, caption, _ in figures]


def _rows(evaluations: list[RobotEvaluation]) -> tuple[list[str], list[list[str]]]:
    head = ["robot", "dof", "targets", "success %", "median pos_err [m]", "p99 pos_err [m]",
            "median rot_err [rad]", "p99 rot_err [rad]", "time [s]", "targets/s"]
    rows = []
    for e in evaluations:
        s = e.summary()
        name = s["robot"]
        if e.robot.frame_dim:
            name += f" ({len(s['frames'])} frames{', floating' if s['floating'] else ''})"
        rows.append([name, str(s["dof"]), str(s["targets"]), f"{100 * s['success_rate']:.2f}",
                     f"{s['pos_err_median']:.1e}", f"{s['pos_err_p99']:.1e}", f"{s['rot_err_median']:.1e}",
                     f"{s['rot_err_p99']:.1e}", f"{s['seconds']:.2f}", f"{s['targets_per_s']:,.0f}"])
    return head, rows


_REPORT_FILES = ("index.html", "report.md", "report.json")


def check_report_dir(out_dir: str | os.PathLike) -> Path:
    """``out_dir`` as :func:`write_report` takes it: a folder to create (its parent must exist), an
    empty folder, or a previous report's (``report.json`` beside nothing but ``index.html``,
    ``report.md`` and PNG files), which is written over. Any other folder is refused
    (:class:`InputError`): the figures written among a dataset's shards made pandas fail to read
    the dataset. A folder that cannot be written raises :class:`StorageError`."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"out_dir: {str(out)!r} is a file; give a folder for the report", argument="out_dir")
    if not out.exists() and not out.parent.is_dir():
        raise InputError(f"out_dir: the folder {str(out.parent)!r} does not exist; create it first, "
                         f"or give another place for the report {str(out)!r}", argument="out_dir")
    writes = out if out.exists() else out.parent
    if not os.access(writes, os.W_OK):  # known now, not after the evaluation
        raise StorageError(f"cannot write the report into {str(out)!r}: the folder {str(writes)!r} is not writable",
                           path=out)
    if not out.exists():
        return out
    names = sorted(p.name for p in out.iterdir())
    previous = "report.json" in names and all(n in _REPORT_FILES or n.endswith(".png") for n in names)
    if names and not previous:
        shown = ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")
        raise InputError(f"out_dir: {str(out)!r} already holds other files ({shown}); give a new or empty "
                         "folder (or a previous report's, which is written over)", argument="out_dir")
    return out


def write_report(
    evaluations: Sequence[RobotEvaluation], out_dir: str | os.PathLike, *, fmt: str = "html", dpi: int = 90
) -> Path:
    """Write the report for ``evaluations`` into ``out_dir`` (see :func:`check_report_dir`: a new,
    empty or previous report's folder): ``index.html`` (``fmt="html"``) or ``report.md``
    (``fmt="md"``), the PNG figures beside it and ``report.json``. Returns the report file's path.
    A file that cannot be written (a read-only folder, a full disk) raises :class:`StorageError`."""
    check_choice("fmt", fmt, REPORT_FORMATS)
    evaluations = list(evaluations)
    if not evaluations or not all(isinstance(e, RobotEvaluation) for e in evaluations):
        raise InputTypeError("evaluations: expected a non-empty sequence of RobotEvaluation (from evaluate)")
    out = check_report_dir(out_dir)
    try:
        return _write(evaluations, out, fmt, dpi)
    except OSError as exc:
        where = exc.filename if exc.filename is not None else out
        raise StorageError(f"cannot write the report into {str(out)!r}: {exc.strerror or exc} ({where})",
                           path=where) from exc


def _write(evaluations: list[RobotEvaluation], out: Path, fmt: str, dpi: int) -> Path:
    out.mkdir(exist_ok=True)
    figures = _plots(evaluations, out, dpi)
    config: SolveConfig = evaluations[0].main.config
    meta = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} logical CPUs, "
                   f"torch {torch.__version__}, {torch.get_num_threads()} threads",
        "device": str(evaluations[0].robot.device),
        "dtype": str(evaluations[0].robot.dtype).replace("torch.", ""),
        "pos_tol": config.pos_tol,
        "rot_tol": config.rot_tol,
        "default_seeds": config.seeds_per_target,
    }
    (out / "report.json").write_text(json.dumps({"meta": meta, "robots": [e.summary() for e in evaluations]},
                                                indent=2))
    head, rows = _rows(evaluations)
    intro = (f"{meta['date']}; {meta['machine']}; device {meta['device']}, {meta['dtype']}. Targets are the FK "
             f"of uniform random configurations (all reachable); success means pos_err <= {meta['pos_tol']:g} m, "
             f"rot_err <= {meta['rot_tol']:g} rad and inside the limits, judged by Pinocchio in float64. "
             f"Default solve: {meta['default_seeds']} seeds per target (library seeding, restarts); the seeds sweep "
             "uses plain multi-start (uniform seeds, no restarts) to show what the seeds alone do.")
    if any(e.robot.frame_dim for e in evaluations):
        intro += (" For a robot of several end frames every frame must be within the tolerances; the table's "
                  "errors are each target's worst frame's, the plots show each frame.")
    if fmt == "md":
        lines = ["# batchik evaluation report", "", intro, "",
                 "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        for name, caption in figures:
            lines += ["", f"## {caption}", "", f"![{caption}]({name})"]
        path = out / "report.md"
        path.write_text("\n".join(lines) + "\n", encoding="utf-8")
        return path
    esc = html.escape
    table = ("<table><tr>" + "".join(f"<th>{esc(h)}</th>" for h in head) + "</tr>"
             + "".join("<tr>" + "".join(f"<td>{esc(c)}</td>" for c in r) + "</tr>" for r in rows) + "</table>")
    body = "".join(f'<figure><img src="{esc(name)}" alt="{esc(caption)}"><figcaption>{esc(caption)}</figcaption>'
                   "</figure>" for name, caption in figures)
    page = f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>batchik evaluation report</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}} img{{max-width:100%}}
figure{{margin:2em 0}}</style></head>
<body><h1>batchik evaluation report</h1><p>{esc(intro)}</p>{table}{body}</body></html>
"""
    path = out / "index.html"
    path.write_text(page, encoding="utf-8")
    return path
