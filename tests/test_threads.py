"""The ``threads`` setting: applied for the duration of a solve and restored after, checked, chosen
automatically from the batch size and the free cores, reachable from the command line."""

from __future__ import annotations

import importlib

import pytest
import torch

import batchik
from batchik import cli
from batchik.solver import threads as th

from .conftest import robot

solve_module = importlib.import_module("batchik.solver.pipeline")  # ``batchik.solve`` is the function
engines = importlib.import_module("batchik.solver.engines")  # where the solve calls the engines


@pytest.fixture
def seen_threads(monkeypatch) -> list[int]:
    """The torch threads each solver stage of a solve ran on (the batched LM, the per-target one, or
    the closed form's exact answers, which a few targets of a UR take without an LM)."""
    seen: list[int] = []
    for name in ("lm_solve", "pinocchio_lm", "exact_answers"):
        real = getattr(engines, name)

        def spy(*args, real=real, **kwargs):
            seen.append(torch.get_num_threads())
            return real(*args, **kwargs)

        monkeypatch.setattr(engines, name, spy)
    return seen


def _targets(n: int, name: str = "ur5") -> torch.Tensor:
    r = robot(name, torch.float32)
    return r.fk(r.sample(n, generator=3))


@pytest.mark.parametrize("threads", [1, 3])
def test_the_setting_holds_during_the_solve_and_is_restored_after(seen_threads, threads, monkeypatch):
    monkeypatch.setattr(th, "usable_cores", lambda: 4)  # so that 3 threads are not capped on a 2-core machine
    r = robot("ur5", torch.float32)
    assert torch.get_num_threads() == 2  # conftest
    res = batchik.solve(r, _targets(8), generator=0, threads=threads, seeds_per_target=2)
    assert seen_threads and set(seen_threads) == {threads}
    assert torch.get_num_threads() == 2
    assert res.config.threads == threads and bool(res.success.all())


def test_a_small_batch_runs_on_one_thread_by_default(seen_threads):
    r = robot("ur5", torch.float32)
    batchik.solve(r, _targets(8), generator=0, seeds_per_target=2)
    assert seen_threads and set(seen_threads) == {1}
    assert torch.get_num_threads() == 2


def test_the_setting_is_restored_when_the_solve_raises(monkeypatch):
    def boom(*args, **kwargs):
        assert torch.get_num_threads() == 1
        raise RuntimeError("boom")

    for name in ("lm_solve", "pinocchio_lm", "exact_answers"):
        monkeypatch.setattr(engines, name, boom)
    with pytest.raises(RuntimeError, match="boom"):
        batchik.solve(robot("ur5", torch.float32), _targets(4), threads=1)
    assert torch.get_num_threads() == 2


def test_torch_threads_context_leaves_none_alone():
    with th.torch_threads(None):
        assert torch.get_num_threads() == 2
    with th.torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == 2


@pytest.mark.parametrize("bad, kind", [(0, batchik.InputError), (-2, batchik.InputError),
                                       (1.5, batchik.InputTypeError), ("2", batchik.InputTypeError),
                                       (True, batchik.InputTypeError)])
def test_bad_threads_are_refused_naming_the_setting(bad, kind):
    with pytest.raises(kind, match=r"^threads: ") as info:
        batchik.SolveConfig(threads=bad)
    assert info.value.argument == "threads"
    with pytest.raises(kind, match=r"^threads: "):
        batchik.solve(robot("ur5", torch.float32), _targets(2), threads=bad)
    assert torch.get_num_threads() == 2


def test_the_automatic_choice_is_one_thread_for_a_small_batch(monkeypatch):
    monkeypatch.setattr(th, "other_load", lambda: 0.0)
    monkeypatch.setattr(th, "usable_cores", lambda: 2)
    assert th.auto_threads(1) == 1
    assert th.auto_threads(th.SMALL_PROBLEMS - 1) == 1


@pytest.mark.parametrize("cores, load, cap, expected", [
    (2, 0.0, 2, 2),    # a quiet machine: every core
    (2, 2.0, 2, 1),    # two CPU-bound processes beside: one thread, not two that wait on each other
    (2, 0.6, 2, 1),    # 1.4 cores free rounds to 1
    (2, 0.4, 2, 2),
    (8, 3.0, 8, 5),
    (8, 30.0, 8, 1),   # at least 1
    (8, 0.0, 3, 3),    # never more than the process's torch setting
    (8, 0.0, 1, 1),
])
def test_the_automatic_choice_for_a_large_batch_takes_the_free_cores(monkeypatch, cores, load, cap, expected):
    monkeypatch.setattr(th, "other_load", lambda: load)
    monkeypatch.setattr(th, "usable_cores", lambda: cores)
    torch.set_num_threads(cap)
    assert th.auto_threads(10 * th.SMALL_PROBLEMS) == expected


def test_the_automatic_choice_on_this_machine_is_within_its_cores():
    n = th.auto_threads(10 * th.SMALL_PROBLEMS)
    assert 1 <= n <= min(th.usable_cores(), torch.get_num_threads())
    assert th.usable_cores() >= 1 and th.other_load() >= 0


def test_other_load_leaves_out_this_process_own_share(monkeypatch):
    monkeypatch.setattr(th.os, "getloadavg", lambda: (3.0, 3.0, 3.0))
    monkeypatch.setattr(th._OWN, "update", lambda: 1.0)
    monkeypatch.setattr(th, "_others_running_now", lambda: 0.0)
    assert th.other_load() == pytest.approx(2.0)
    monkeypatch.setattr(th, "_others_running_now", lambda: 2.5)  # a load too recent for the average
    assert th.other_load() == pytest.approx(2.5)
    monkeypatch.setattr(th.os, "getloadavg", lambda: (0.5, 0.5, 0.5))
    monkeypatch.setattr(th, "_others_running_now", lambda: 0.0)
    assert th.other_load() == 0.0  # not below 0


def test_the_own_share_follows_this_process_cpu_time():
    share = th._OwnShare()
    share.wall -= 1.0  # as if the process had started a second ago, having used no CPU
    share.cpu = th.time.process_time()
    t0 = th.time.perf_counter()
    while th.time.perf_counter() - t0 < 0.2:  # busy on one core
        pass
    own = share.update()
    # ~0.2 s of CPU over ~1.2 s, averaged with a 60 s time constant: ~1.2 / 60 * 0.17
    assert 0 < own < 0.02


def test_a_gpu_solve_leaves_the_threads_alone_unless_asked(monkeypatch):
    monkeypatch.setattr(th, "usable_cores", lambda: 4)
    assert th.solve_threads(None, 10**6, torch.device("cuda")) is None
    assert th.solve_threads(3, 10**6, torch.device("cuda")) == 3
    assert th.solve_threads(None, 10, torch.device("cpu")) == 1


@pytest.mark.parametrize("shape, count", [((4, 4), 1), ((7,), 1), ((5, 7), 5), ((3, 4, 4), 3), ((), 1)])
def test_the_problem_count_reads_the_targets_shape(shape, count):
    assert solve_module._target_count(torch.zeros(shape)) == count


def test_the_cli_flag_reaches_the_solve(monkeypatch, capsys):
    calls = []
    real = batchik.solve

    def spy(*args, **kwargs):
        calls.append(kwargs.get("threads"))
        return real(*args, **kwargs)

    monkeypatch.setattr(batchik, "solve", spy)
    assert cli.main(["demo", "--robot", "ur5", "--n", "4", "--seeds", "2", "--threads", "1"]) == 0
    assert calls == [1, 1]  # the warm-up and the solve
    calls.clear()
    assert cli.main(["demo", "--robot", "ur5", "--n", "4", "--seeds", "2"]) == 0
    assert calls == [None, None]
    capsys.readouterr()


def test_the_cli_refuses_bad_threads(capsys):
    assert cli.main(["demo", "--robot", "ur5", "--n", "4", "--threads", "0"]) == 2
    assert capsys.readouterr().err.strip().startswith("batchik: error: --threads: expected an int >= 1")


def test_a_dataset_runs_one_thread_per_task(tmp_path):
    with pytest.raises(batchik.InputError, match=r"^threads: a dataset runs each task on one torch thread"):
        batchik.generate_dataset("ur5", 4, tmp_path / "d", threads=2, workers=1, progress="none")
    assert not (tmp_path / "d").exists()
    assert "--threads" not in cli._parser()._subparsers._group_actions[0].choices["dataset"].format_help()


def test_the_run_queue_is_read_at_most_once_a_second_and_never_sleeps(monkeypatch):
    """A solve's thread choice used to sample the run queue a sleep apart, several ms a solve on a
    busy host; a reading now stands for the next second's solves."""
    clock = [1000.0]
    reads = []
    monkeypatch.setattr(th.time, "monotonic", lambda: clock[0])
    monkeypatch.setattr(th.time, "sleep", lambda s: pytest.fail("the thread choice slept"))
    values = iter([1.0, 0.0, 1.0, 2.0])
    monkeypatch.setattr(th, "_read_run_queue", lambda: reads.append(clock[0]) or next(values))
    monkeypatch.setattr(th, "_READINGS", [])
    assert th._others_running_now() == 1.0 and len(reads) == 1
    clock[0] += 0.5
    assert th._others_running_now() == 1.0 and len(reads) == 1  # the cached reading
    clock[0] += 0.6
    assert th._others_running_now() == 0.0 and len(reads) == 2  # a second reading: the smaller counts
    clock[0] += 1.0
    assert th._others_running_now() == 0.0 and len(reads) == 3  # 1.0 again, but 0.0 is still recent
    clock[0] += 2.5
    assert th._others_running_now() == 2.0 and len(reads) == 4  # the older readings have expired
    monkeypatch.setattr(th, "_READINGS", [])
    monkeypatch.setattr(th, "_read_run_queue", lambda: None)  # no /proc
    assert th._others_running_now() == 0.0


def test_the_run_queue_reading_leaves_out_this_process_threads():
    assert th._read_run_queue() is None or th._read_run_queue() >= 0.0
