"""The command line with collision checking (issue 12): ``solve``/``demo``/``inspect`` flags, the
npz fields, and one-line errors; answers judged by the independent reference (tests/collision_reference.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import batchik

from .collision_reference import reference_model, srdf_path
from .conftest import robot, run_cli_cases

SCENE = Path(__file__).resolve().parents[1] / "benchmarks" / "scenes" / "panda_cell.json"


def run(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "batchik.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=300
    )


def clear_targets(n: int, generator: int) -> tuple[np.ndarray, object]:
    """``(n, 4, 4)`` FK of random Panda configurations the reference judge finds collision-free in
    the cell (drawn with a generator other than the solve's), and the judge."""
    r = robot("panda")
    ref = reference_model(r, srdf_path("panda"), world=SCENE)
    q = r.sample(4 * n, generator=generator).numpy()
    q = q[~ref.collides(q)][:n]
    assert len(q) == n
    return r.fk(torch.from_numpy(q)).numpy(), ref


def test_solve_writes_collision_fields_that_the_reference_confirms(tmp_path):
    T, ref = clear_targets(30, generator=101)
    np.save(tmp_path / "T.npy", T)
    out = run("solve", "--robot", "panda", "--targets", str(tmp_path / "T.npy"), "--out", str(tmp_path / "S.npz"),
              "--seeds", "4", "--self-collision", "--srdf", str(srdf_path("panda")), "--world", str(SCENE),
              "--min-distance")
    assert out.returncode == 0, out.stderr
    assert "collision  self and world (margin 0 m" in out.stdout and "collision-free on the meshes" in out.stdout
    S = np.load(tmp_path / "S.npz")
    assert S["collision_free"].shape == S["min_distance"].shape == S["success"].shape == (30,)
    assert S["collision_free"].dtype == bool and S["min_distance"].dtype == np.float64
    rec = json.loads(str(S["collision"]))
    assert rec["self_collision"] is True and rec["margin"] == 0.0
    assert Path(rec["srdf"]) == srdf_path("panda").resolve()
    assert rec["world"] == batchik.World.from_json(SCENE).to_dict()
    collides = ref.collides(S["q"])
    assert not (S["success"] & collides).any()  # no claimed success that collides on the real meshes
    assert np.array_equal(S["collision_free"], ~collides)
    assert not (S["success"] & ~S["collision_free"]).any()
    assert S["success"].mean() >= 0.9
    clear = S["collision_free"]
    np.testing.assert_allclose(S["min_distance"][clear], ref.min_distance(S["q"][clear]), atol=1e-6)
    assert (S["min_distance"][clear] > 0).all()


@pytest.fixture(scope="module")
def plain_and_demo(tmp_path_factory) -> tuple:
    """``(folder, solve without collision flags, demo with them)``: the two commands of the tests
    below, in one real process (the imports are paid once)."""
    d = tmp_path_factory.mktemp("plain")
    r = robot("ur5")
    np.save(d / "T.npy", r.fk(r.sample(5, generator=3)).numpy())
    plain, demo = run_cli_cases([
        (["solve", "--robot", "ur5", "--targets", d / "T.npy", "--out", d / "S.npz", "--seeds", "2"], d),
        (["demo", "--robot", "panda", "--n", "20", "--seeds", "4", "--self-collision", "--world", SCENE], d),
    ])
    return d, plain, demo


def test_solve_without_collision_flags_records_none(plain_and_demo):
    tmp_path, out, _ = plain_and_demo
    assert out.returncode == 0, out.stderr
    S = np.load(tmp_path / "S.npz")
    assert json.loads(str(S["collision"])) is None
    assert "collision_free" not in S.files and "min_distance" not in S.files
    assert "  collision  " not in out.stdout


_BAD_COLLISION = [
    (["--world", "missing.json"], "--world: no such file 'missing.json'"),
    (["--world", "bad.json"], "--world: 'bad.json' is not valid JSON"),
    (["--world", "wrong.json"], "--world:"),
    (["--srdf", "panda.srdf"], "--srdf: given without self_collision"),
    (["--self-collision", "--margin", "-0.01"], "--margin:"),
    (["--margin", "0.01"], "--margin: 0.01 m given without a world"),
    (["--self-collision", "--margin", "0.01"], "--margin: 0.01 m given without a world"),
    (["--min-distance"], "--min-distance: asked without"),
    (["--self-collision", "--srdf", "nope.srdf"], "--srdf: no file 'nope.srdf'"),
]


@pytest.fixture(scope="module")
def bad_collision_runs(tmp_path_factory) -> list:
    """Every case of the test below, each in a folder of its own, run in one real process:
    ``[(folder, the command's CompletedProcess), ...]``."""
    cases = []
    for extra, _ in _BAD_COLLISION:
        cwd = tmp_path_factory.mktemp("bad_collision")
        np.save(cwd / "T.npy", np.tile(np.eye(4), (2, 1, 1)))
        (cwd / "bad.json").write_text('{"spheres": [')
        (cwd / "wrong.json").write_text('{"spheres": [{"center": [0, 0], "radius": 0.1}]}')
        (cwd / "panda.srdf").write_text("<robot/>")
        cases.append((["solve", "--robot", "panda", "--targets", "T.npy", "--out", "S.npz", *extra], cwd))
    return list(zip([cwd for _, cwd in cases], run_cli_cases(cases)))


@pytest.mark.parametrize("case", range(len(_BAD_COLLISION)),
                         ids=[f"extra{k}-{m}" for k, (_, m) in enumerate(_BAD_COLLISION)])
def test_bad_collision_input_is_one_line_and_exit_2(bad_collision_runs, case):
    message = _BAD_COLLISION[case][1]
    tmp_path, out = bad_collision_runs[case]
    assert out.returncode == 2, (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("batchik: error:"), out.stderr
    assert message in lines[0], lines[0]
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "S.npz").exists()


def test_inspect_prints_the_collision_model_and_collisions_at_q():
    q = ["0", "-0.8", "0", "-2.4", "0", "1.6", "0.8"]
    # one process for the three commands (the imports are paid once)
    out, only, none = run_cli_cases([
        (["inspect", "--robot", "panda", "--self-collision", "--world", SCENE, "--q", *q], "."),
        (["inspect", "--robot", "panda", "--self-collision"], "."),
        (["inspect", "--robot", "panda"], "."),
    ])
    assert out.returncode == 0, out.stderr
    model = batchik.collision_model(robot("panda")).describe()
    assert f"{model['spheres']} spheres on {len(model['spheres_per_link'])} links" in out.stdout
    assert f"overshoot {model['overshoot']:.4f} m" in out.stdout
    assert f"checked    {len(model['pairs_checked'])} link pairs" in out.stdout
    assert f"excluded   {len(model['pairs_excluded'])} link pairs" in out.stdout
    assert "srdf" in out.stdout and "panda_link0 " in out.stdout
    assert "2 spheres, 6 boxes, 1 capsules" in out.stdout
    assert "collision_free" in out.stdout and "sigma_min" in out.stdout  # both tables
    ref = reference_model(robot("panda"), srdf_path("panda"), world=SCENE)
    verdict = "yes" if not ref.collides(np.array([[float(v) for v in q]]))[0] else "NO"
    assert out.stdout.strip().splitlines()[-1].split()[1] == verdict
    # Without q: the model only; without anything to show: an error line.
    assert only.returncode == 0 and "collision model of panda" in only.stdout and "sigma_min" not in only.stdout
    assert none.returncode == 2 and none.stderr.startswith("batchik: error:") and "--q" in none.stderr


def test_demo_draws_collision_free_targets_and_reports_them(plain_and_demo):
    _, _, out = plain_and_demo
    assert out.returncode == 0, out.stderr
    assert "20 targets" in out.stdout and "collision  self and world" in out.stdout
    success = float(out.stdout.split("success")[1].split("%")[0])
    assert success >= 90.0
