"""Plots: each figure shows exactly the numbers of its data (read back from the drawn artists)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

pytest.importorskip("matplotlib")

import batchik
from batchik import plots
from batchik.lie import matrix_to_pose7

from .conftest import robot


def synthetic_result(success, pos_err, rot_err, *, seeds=6, total=1.0, dof=7, within=None) -> batchik.IKResult:
    """An IKResult with chosen verdicts and errors (the plots only read those, the config and timings)."""
    n = len(success)
    z = torch.zeros(n, dtype=torch.int64)
    return batchik.IKResult(
        q=torch.zeros(n, dof), success=torch.tensor(success), pos_err=torch.tensor(pos_err, dtype=torch.float64),
        rot_err=torch.tensor(rot_err, dtype=torch.float64),
        within_limits=torch.ones(n, dtype=torch.bool) if within is None else torch.tensor(within),
        iterations=z, seed_index=z, all_q=torch.zeros(n, seeds, dof), all_converged=torch.zeros(n, seeds, dtype=bool),
        all_success=None, pos_tol=1e-5, rot_tol=1e-4, config=batchik.SolveConfig(seeds_per_target=seeds),
        timings={"iterate": 0.6 * total, "refine": 0.3 * total, "judge": 0.1 * total, "total": total},
    )


@pytest.fixture(scope="module")
def solved():
    """A real solve of 40 Panda targets, 8 of them out of reach (positions pushed 2 m outwards)."""
    r = robot("panda", torch.float32)
    targets = r.fk(r.sample(40, generator=3)).double()
    p = targets[:8, :3, 3]
    targets[:8, :3, 3] = p + 2.0 * p / p.norm(dim=-1, keepdim=True)
    res = batchik.solve(r, targets.float(), generator=0, restarts=False, max_iters=60)
    return res, targets


def dataset_of(res, targets, *, duplicate_failed: bool = False) -> dict:
    """The dataset columns (issue 5's layout) of a result; optionally a second, worse row per target."""
    n = len(res.q)
    cols = {
        "target_index": np.arange(n, dtype=np.int64),
        "solution_index": np.zeros(n, np.int32),
        "target": matrix_to_pose7(targets.double()).numpy(),
        "q": res.q.double().numpy(),
        "success": res.success.numpy(),
        "pos_err": res.pos_err.numpy(),
        "rot_err": res.rot_err.numpy(),
    }
    if duplicate_failed:  # each target gets a failed extra row with larger errors, listed first
        extra = dict(cols, solution_index=np.ones(n, np.int32), success=np.zeros(n, bool),
                     pos_err=cols["pos_err"] + 1.0, rot_err=cols["rot_err"] + 1.0)
        cols = {k: np.concatenate([extra[k], cols[k]]) for k in cols}
    return cols


def test_outcomes_of_a_result_are_its_verdicts_and_target_positions(solved):
    res, targets = solved
    o = plots.outcomes(res, targets)
    np.testing.assert_array_equal(o.success, res.success.numpy())
    np.testing.assert_array_equal(o.pos_err, res.pos_err.numpy())
    np.testing.assert_allclose(o.positions, targets[:, :3, 3].numpy())
    assert (o.pos_tol, o.rot_tol) == (res.pos_tol, res.rot_tol)
    assert not o.success[:8].any() and o.success[8:].mean() > 0.5  # out of reach is a failure


def test_dataset_inputs_agree_pyarrow_pandas_and_mapping(solved):
    pa = pytest.importorskip("pyarrow")
    res, targets = solved
    cols = dataset_of(res, targets)
    table = pa.table({k: (list(v) if v.ndim == 2 else v) for k, v in cols.items()})
    ref = plots.outcomes(res, targets)
    for data in (cols, table, table.to_pandas()):
        o = plots.outcomes(data)
        np.testing.assert_array_equal(o.success, ref.success)
        np.testing.assert_array_equal(o.pos_err, ref.pos_err)
        np.testing.assert_allclose(o.positions, ref.positions, atol=1e-12)


def test_dataset_with_several_rows_per_target_keeps_the_best_row(solved):
    res, targets = solved
    o = plots.outcomes(dataset_of(res, targets, duplicate_failed=True))
    assert len(o) == len(res.q)
    np.testing.assert_array_equal(o.success, res.success.numpy())  # solved when any row is
    np.testing.assert_array_equal(o.pos_err, res.pos_err.numpy())  # the better row's errors


def test_dataset_errors_name_the_missing_columns():
    with pytest.raises(batchik.InputError, match="rot_err"):
        plots.outcomes({"target_index": np.arange(3), "success": np.ones(3, bool), "pos_err": np.zeros(3)})
    with pytest.raises(batchik.InputTypeError, match="IKResult"):
        plots.outcomes(42)
    with pytest.raises(batchik.InputError, match="target"):
        plots.outcomes({"target_index": np.arange(2), "success": np.ones(2, bool), "pos_err": np.zeros(2),
                        "rot_err": np.zeros(2), "target": np.zeros((2, 3))})


def test_success_vs_seeds_draws_each_results_rate_at_its_seed_count():
    rs = [synthetic_result([True] * k + [False] * (4 - k), [0.0] * 4, [0.0] * 4, seeds=s)
          for k, s in ((1, 1), (3, 4), (2, 2))]
    fig = plots.success_vs_seeds({"a": rs, "b": rs[:2]})
    ax = fig.axes[0]
    assert [line.get_label() for line in ax.lines] == ["a", "b"]
    np.testing.assert_array_equal(ax.lines[0].get_xdata(), [1, 2, 4])
    np.testing.assert_allclose(ax.lines[0].get_ydata(), [25.0, 50.0, 75.0])
    with pytest.raises(batchik.InputTypeError, match="IKResult"):
        plots.success_vs_seeds([1, 2])


def test_success_vs_tolerance_rejudges_the_errors():
    pos = [1e-9, 1e-7, 1e-5, 1e-3]
    rot = [1e-9, 1e-9, 1e-9, 1e-1]
    res = synthetic_result([True, True, True, False], pos, rot, within=[True, True, True, True])
    grid = [1e-8, 1e-6, 1e-4, 1e-2]
    fig = plots.success_vs_tolerance(res, tolerances=grid)
    ax_p, ax_r = fig.axes[:2]
    # vs pos_tol with rot_tol 1e-4: the fourth target's rotation (0.1) always fails
    np.testing.assert_allclose(ax_p.lines[0].get_ydata(), [25.0, 50.0, 75.0, 75.0])
    # vs rot_tol with pos_tol 1e-5: the first three pass from 1e-8 on, the fourth never (pos 1e-3)
    np.testing.assert_allclose(ax_r.lines[0].get_ydata(), [75.0, 75.0, 75.0, 75.0])
    assert ax_p.get_xscale() == "log"


def test_success_vs_tolerance_counts_limit_violations_as_failures():
    res = synthetic_result([True, False], [0.0, 0.0], [0.0, 0.0], within=[True, False])
    fig = plots.success_vs_tolerance(res, tolerances=[1.0])
    assert fig.axes[0].lines[0].get_ydata()[0] == 50.0


def test_error_histograms_count_every_target_on_log_axes(solved):
    res, _ = solved
    fig = plots.error_histograms({"x": res, "y": res})
    ax_p, ax_r = fig.axes[:2]
    assert ax_p.get_xscale() == "log" and ax_p.get_yscale() == "log"
    for ax in (ax_p, ax_r):
        counts, _ = np.histogram(  # the drawn step outline holds the counts of each bin
            np.maximum(res.pos_err.numpy() if ax is ax_p else res.rot_err.numpy(), 1e-16),
            bins=np.unique(ax.patches[0].get_path().vertices[:, 0]),
        )
        assert counts.sum() == len(res.q)
    assert {p.get_label() for p in ax_p.patches} == {"x", "y"}


def test_error_histograms_put_exact_zeros_at_the_floor():
    res = synthetic_result([True, True], [0.0, 1e-6], [0.0, 1e-6])
    fig = plots.error_histograms(res)
    xs = fig.axes[0].patches[0].get_path().vertices[:, 0]
    assert xs.min() <= 1e-16 < xs.max()


def test_time_vs_batch_draws_total_time_and_throughput():
    rs = [synthetic_result([True] * b, [0.0] * b, [0.0] * b, total=t) for b, t in ((10, 0.5), (40, 1.0))]
    fig = plots.time_vs_batch(rs)
    ax_t, ax_s = fig.axes[:2]
    total = next(line for line in ax_t.lines if line.get_label() == "total")
    np.testing.assert_allclose(total.get_xdata(), [10, 40])
    np.testing.assert_allclose(total.get_ydata(), [0.5, 1.0])
    np.testing.assert_allclose(ax_s.lines[0].get_ydata(), [20.0, 40.0])
    assert {line.get_label() for line in ax_t.lines} >= {"iterate", "refine", "judge"}


def test_failures_in_workspace_scatters_exactly_the_failed_targets(solved):
    res, targets = solved
    fig = plots.failures_in_workspace(res, targets)
    failed = targets[~res.success][:, :3, 3].numpy()
    xy = fig.axes[1]  # the x-y projection: solved scatter first, failed second
    np.testing.assert_allclose(xy.collections[1].get_offsets(), failed[:, :2])
    xz = fig.axes[2]
    np.testing.assert_allclose(xz.collections[1].get_offsets(), failed[:, [0, 2]])
    assert f"{len(failed)} of {len(targets)}" in fig._suptitle.get_text()
    with pytest.raises(batchik.InputError, match="targets"):
        plots.failures_in_workspace(res)


def test_failures_from_a_dataset_need_no_targets(solved):
    res, targets = solved
    fig = plots.failures_in_workspace(dataset_of(res, targets))
    np.testing.assert_allclose(fig.axes[1].collections[1].get_offsets(), targets[~res.success][:, :2, 3].numpy())


def test_figures_save_as_png_without_pyplot(tmp_path, solved):
    res, targets = solved
    path = tmp_path / "f.png"
    plots.failures_in_workspace(res, targets).savefig(path, dpi=40)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_targets_must_match_the_result(solved):
    res, targets = solved
    with pytest.raises(batchik.InputError, match="one per result row"):
        plots.outcomes(res, targets[:3])
    assert dataclasses.is_dataclass(plots.Outcomes)


# ----- several end frames (issue 11) ----------------------------------------------------------
@pytest.fixture(scope="module")
def wholebody():
    """A real solve of 12 Baxter targets (2 frames), 3 of them with the left gripper 2 m away; the
    right gripper judged at its own 1 mm."""
    r = robot("baxter", torch.float32)
    targets = r.fk(r.sample(12, generator=5)).double()  # (12, 2, 4, 4)
    targets[:3, 0, 0, 3] += 2.0
    res = batchik.solve(r, targets.float(), generator=0, restarts=False, max_iters=40,
                        frame_options={"right_gripper": {"pos_tol": 1e-3}})
    assert res.pos_err.shape == (12, 2) and res.success[:3].tolist() == [False] * 3 and bool(res.success[3:].any())
    return res, targets


def test_whole_body_outcomes_keep_each_frame_and_judge_by_the_worst_scaled_frame(wholebody):
    res, targets = wholebody
    o = plots.outcomes(res, targets)
    assert o.frames == ("left_gripper", "right_gripper") == res.frames
    np.testing.assert_array_equal(o.frame_pos_err, res.pos_err.numpy())
    np.testing.assert_allclose(o.frame_pos_tol, [1e-5, 1e-3])
    np.testing.assert_allclose(o.frame_rot_tol, [1e-4, 1e-4])
    pe = res.pos_err.numpy()
    np.testing.assert_allclose(o.pos_err, np.maximum(pe[:, 0], pe[:, 1] * 1e-2))  # scaled to the solve's 1e-5
    np.testing.assert_array_equal(o.rot_err, res.rot_err.numpy().max(1))
    np.testing.assert_array_equal(o.success_at(o.pos_tol, o.rot_tol), res.success.numpy())  # the verdict
    assert o.positions.shape == (12, 2, 3)
    np.testing.assert_allclose(o.positions, targets[..., :3, 3].numpy())
    within = o.frame_within(o.pos_tol, o.rot_tol)
    assert not within[:3, 0].any() and (within.all(1) == o.success).all()
    looser = plots.outcomes(res, pos_tol=1e-4)  # a tolerance override moves every frame's in proportion
    np.testing.assert_allclose(looser.frame_pos_tol, [1e-4, 1e-2])
    with pytest.raises(batchik.InputError, match=r"\(B, F, 4, 4\)"):
        plots.outcomes(res, targets[:, 0])
    with pytest.raises(batchik.InputError, match=r"\(12, 2, 4, 4\).*one per result row"):
        plots.outcomes(res, targets[:3])


def test_whole_body_error_histograms_draw_one_series_per_frame(wholebody):
    res, _ = wholebody
    fig = plots.error_histograms({"baxter": res})
    for ax, errors in zip(fig.axes[:2], (res.pos_err.numpy(), res.rot_err.numpy())):
        assert [p.get_label() for p in ax.patches] == ["baxter: left_gripper", "baxter: right_gripper"]
        edges = np.unique(ax.patches[0].get_path().vertices[:, 0])
        for f, patch in enumerate(ax.patches):
            counts, _ = np.histogram(np.maximum(errors[:, f], 1e-16), bins=edges)
            assert counts.sum() == len(res.q)
    tolerances = sorted(line.get_xdata()[0] for line in fig.axes[0].lines)
    np.testing.assert_allclose(tolerances, [1e-5, 1e-3])  # each frame's own, once


def test_whole_body_success_vs_tolerance_draws_every_frame_and_all_frames(wholebody):
    res, _ = wholebody
    grid = [1e-6, 1e-3, 1.0]
    fig = plots.success_vs_tolerance(res, tolerances=grid)
    ax_p = fig.axes[0]
    lines = {line.get_label(): line for line in ax_p.lines}
    o = plots.outcomes(res)
    np.testing.assert_allclose(lines["all frames"].get_ydata(), [100 * o.success_at(t, o.rot_tol).mean() for t in grid])
    pe, re = res.pos_err.numpy(), res.rot_err.numpy()
    left = [100 * ((pe[:, 0] <= t) & (re[:, 0] <= 1e-4)).mean() for t in grid]
    np.testing.assert_allclose(lines["left_gripper"].get_ydata(), left)
    right = [100 * ((pe[:, 1] * 1e-2 <= t) & (re[:, 1] <= 1e-4)).mean() for t in grid]
    np.testing.assert_allclose(lines["right_gripper"].get_ydata(), right)


def test_whole_body_failures_are_the_frames_out_of_tolerance(wholebody):
    res, targets = wholebody
    fig = plots.failures_in_workspace(res, targets)
    red = plots.outcomes(res, targets).failed_frames()
    assert red[:3, 0].all() and not red[res.success.numpy()].any()
    np.testing.assert_allclose(fig.axes[1].collections[1].get_offsets(), targets[..., :2, 3].numpy()[red])
    assert f"{int((~res.success).sum())} of 12" in fig._suptitle.get_text()


def test_whole_body_results_in_the_seed_and_batch_plots(wholebody):
    res, _ = wholebody
    fig = plots.success_vs_seeds([res])
    np.testing.assert_allclose(fig.axes[0].lines[0].get_ydata(), [100 * res.success_rate])
    fig = plots.time_vs_batch([res])
    np.testing.assert_allclose(fig.axes[1].lines[0].get_ydata(), [12 / res.timings["total"]])
