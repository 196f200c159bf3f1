"""batchik.checks: every argument check written once, used by every module, errors carrying the
argument at fault."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import torch

import batchik
from batchik import InputError, InputTypeError, checks, paths, velocity

from .conftest import robot

SRC = Path(batchik.__file__).parent


def test_initial_q_follows_the_one_q_rule():
    r = robot("ur5", torch.float32)
    q = r.sample(3, generator=0)
    T = r.fk(q)
    for seed in (q.double(), q.numpy(), q.double().numpy()):
        res = batchik.solve(r, T, initial_q=seed, seeds_per_target=1, restarts=False, max_iters=5)
        assert res.success.all() and res.q.dtype == torch.float32
    with pytest.raises(InputTypeError, match="^initial_q: expected a floating-point"):
        batchik.solve(r, T, initial_q=np.zeros((3, 6), dtype=np.int64))


def test_a_seed_beyond_64_bits_is_refused_naming_the_generator():
    r = robot("panda", torch.float32)
    T = r.fk(r.sample(2, generator=0))
    for call in (lambda: batchik.solve(r, T, generator=2**70), lambda: r.sample(2, generator=2**70),
                 lambda: paths.solve_path(r, T[:, None], generator=-(2**63) - 1)):
        with pytest.raises(InputError, match=r"^generator: expected a 64-bit seed") as info:
            call()
        assert info.value.argument == "generator"
    for ok in (0, 2**64 - 1, -(2**63), np.int64(5)):
        assert isinstance(checks.check_generator("generator", ok, torch.device("cpu")), torch.Generator)
    with pytest.raises(InputTypeError, match="generator: expected a torch.Generator"):
        r.sample(2, generator=True)


def test_a_huge_robot_string_is_refused_without_being_echoed():
    with pytest.raises(InputError) as info:
        batchik.load_robot("x" * 5_000_000)
    assert info.value.argument == "robot" and len(str(info.value)) < 200
    assert "5000000 characters" in str(info.value)
    with pytest.raises(InputError, match="robot: .*empty"):
        batchik.load_robot("")
    with pytest.raises(InputTypeError, match="robot: expected a robot name or a URDF path, got 3"):
        batchik.load_robot(3)


@pytest.mark.parametrize("device, why", [("meta", "batchik runs on cpu"), ("mps", "MPS is not available"),
                                         ("tpu", ""), ("cuda:7" if not torch.cuda.is_available() else "cuda:99", "")])
def test_an_unusable_device_is_one_short_line_naming_the_argument(device, why):
    with pytest.raises(InputTypeError, match=f"^device: '{device}' is not a usable torch device here .*{why}") as info:
        batchik.load_robot("ur5", device=device)
    assert info.value.argument == "device" and "\n" not in str(info.value) and len(str(info.value)) < 200


def test_every_tensor_on_another_device_gets_the_same_wording():
    """One device check: targets, q, initial_q, waypoints, posture (meta tensors stand in for a GPU)."""
    r = robot("ur5", torch.float32)
    q = r.sample(2, generator=0)
    T = r.fk(q)
    meta = torch.zeros
    calls = {
        "targets": lambda: batchik.solve(r, meta(2, 4, 4, device="meta")),
        "q": lambda: r.fk(meta(2, 6, device="meta")),
        "initial_q": lambda: batchik.solve(r, T, initial_q=meta(2, 6, device="meta")),
        "waypoints": lambda: paths.solve_path(r, meta(2, 3, 7, device="meta")),
        "target": lambda: velocity.step(r, q, meta(2, 4, 4, device="meta"), dt=0.1),
        "posture": lambda: velocity.step(r, q, T, dt=0.1, posture=meta(6, device="meta")),
    }
    for name, call in calls.items():
        with pytest.raises(InputTypeError, match=f"^{name}: on device meta, the robot on cpu; move one of them$") as info:
            call()
        assert info.value.argument == name


@pytest.mark.parametrize("field", ["refine", "restarts", "stop_when_solved", "judge_all_seeds"])
@pytest.mark.parametrize("value", ["False", "True", 1, 0, None])
def test_flags_take_bools_only(field, value):
    """``refine="False"`` was taken as True (a non-empty string)."""
    with pytest.raises(InputTypeError, match=f"^{field}: expected True or False, got {value!r}"):
        batchik.SolveConfig(**{field: value})
    assert getattr(batchik.SolveConfig(**{field: np.bool_(False)}), field) is False


def test_flags_of_velocity_paths_and_datasets_take_bools_only():
    r = robot("ur5", torch.float32)
    q = r.sample(2, generator=0)
    with pytest.raises(InputTypeError, match="^velocity_limits: expected True or False, got 'False'"):
        velocity.step(r, q, r.fk(q), velocity_limits="False")
    with pytest.raises(InputTypeError, match="^keep_history: expected True or False, got 1"):
        velocity.track(r, q, r.fk(q), keep_history=1)
    with pytest.raises(InputTypeError, match="^refine: expected True or False"):
        paths.solve_path(r, r.fk(q)[:, None], refine="no")


def test_numbers_are_checked_and_stored_as_numbers():
    cfg = batchik.SolveConfig(seeds_per_target=np.int64(3), pos_tol=np.float32(1e-4))
    assert type(cfg.seeds_per_target) is int and type(cfg.pos_tol) is float
    for kwargs, msg in [(dict(pos_tol=True), "pos_tol: expected a finite number > 0, got True"),
                        (dict(max_iters=1.5), "max_iters: expected an int, got 1.5"),
                        (dict(rot_weight=float("nan")), "rot_weight: expected a finite number >= 0"),
                        (dict(method="gn"), "method: expected one of 'lm', 'autograd', got 'gn'")]:
        with pytest.raises((InputError, InputTypeError), match=msg):
            batchik.SolveConfig(**kwargs)
    with pytest.raises(InputError, match="posture_fraction: expected a finite number >= 0 and <= 1, got 2"):
        paths.PathConfig(posture_fraction=2)
    with pytest.raises(InputTypeError, match="weight: expected a finite number >= 0, got '1'"):
        batchik.LimitMarginCost(margin=0.1, weight="1")


@pytest.mark.parametrize(
    "targets, dims, message",
    [
        (np.zeros((2, 5)), ("B",), r"expected shape \(B, 4, 4\) or \(B, 7\)"),
        (np.zeros((2, 3, 7)), ("B",), r"expected shape \(B, 4, 4\) or \(B, 7\)"),
        (np.zeros((2, 7)), ("K", "W"), r"expected shape \(K, W, 4, 4\) or \(K, W, 7\)"),
        (np.zeros((0, 7)), ("B",), "empty batch"),
        (np.full((2, 7), np.inf), ("B",), "non-finite"),
        (np.zeros((2, 7)), ("B",), "quaternion"),
        (np.tile(np.diag([2.0, 1, 1, 1]), (2, 1, 1)), ("B",), "not a rigid transform"),
        ([[1, 2], [3]], ("B",), "expected a tensor or array of poses"),
    ],
)
def test_one_pose_validation(targets, dims, message):
    with pytest.raises((InputError, InputTypeError), match=f"^poses: .*{message}") as info:
        checks.check_poses("poses", targets, dims=dims)
    assert info.value.argument == "poses"


def test_the_pose_validation_is_the_one_every_caller_uses():
    r = robot("ur5", torch.float32)
    bad = np.zeros((2, 5))
    calls = {
        "targets": lambda: batchik.solve(r, bad),
        "waypoints": lambda: paths.solve_path(r, bad),
        "start": lambda: paths.interpolate_path(bad, bad, 3),
        "target": lambda: velocity.step(r, r.sample(2, generator=0), bad, dt=0.1),
    }
    for name, call in calls.items():
        with pytest.raises(InputError, match=f"^{name}: expected shape .*, got \\(2, 5\\)"):
            call()
    with pytest.raises(InputError, match="^targets: expected shape"):
        batchik.generate_dataset("ur5", None, "never-written", targets=bad, progress="none")
    assert not Path("never-written").exists()


def _hand_written_number_checks(path: Path) -> list[str]:
    """``isinstance(x, bool)`` tests (the "a number but not a bool" pattern) in a module."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "isinstance" and len(node.args) == 2:
            kinds = node.args[1].elts if isinstance(node.args[1], ast.Tuple) else [node.args[1]]
            if any(getattr(k, "id", None) == "bool" for k in kinds):
                found.append(f"{path.relative_to(SRC)}:{node.lineno}")
    return found


def test_number_and_flag_checks_are_written_once_in_checks_py():
    allowed = {"checks.py"}
    found = [hit for p in sorted(SRC.rglob("*.py")) if str(p.relative_to(SRC)) not in allowed
             for hit in _hand_written_number_checks(p)]
    assert found == []
