"""The composition matrix of benchmarks/composition.py inside the suite: a covering subset of robot
kind x target kind x collision x entry point x dtype (every pair of robot kind and entry point, every
value of every axis; the other axes chosen greedily to cover as many of their pairs as they can), each
case working with no false claim by the independent Pinocchio + coal judge, or refused for a reason
listed here. Any other refusal, or a crash, fails.

The sphere fits of Baxter and Talos are the session's (tests/test_collision_trees.py makes them first);
alone, this file makes them itself (~1 min)."""

from __future__ import annotations

import importlib.util
import itertools
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from .conftest import robot

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("batchik_composition", ROOT / "benchmarks" / "composition.py")
C = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = C
_spec.loader.exec_module(C)
_load = C.load


def _shared_load(robot_kind: str, dtype: str):
    """The session's robots (tests/conftest.py) where no joint is locked: loaded once, their collision
    models shared with the other tests."""
    name, locked = C.ROBOTS[robot_kind]
    return _load(robot_kind, dtype) if locked else robot(name, getattr(torch, dtype))


C.load = _shared_load

MULTI = ("baxter", "talos")

# Refusals of combinations that mean nothing, with the reason: (predicate on the case, the message's text).
MEANINGLESS: list = []

# Refusals of combinations that mean something but are not implemented yet: these cases are xfail
# (strict), so that implementing them flips the test. (predicate, the message's text, what is missing)
NOT_YET: list = []


def _design() -> list[tuple[str, str, str, str, str]]:
    """Every (robot kind, entry point) once; kind, collision and dtype picked greedily to cover the most
    pairs of axes not yet covered (ties: the first in the axes' order)."""
    covered: set = set()
    rows = []
    for rk, e in itertools.product(C.ROBOTS, C.ENTRIES):
        best, gain = None, -1
        for k, c, d in itertools.product(C.KINDS, C.COLLISIONS, C.DTYPES):
            if not C.applicable(rk, k):
                continue
            values = {"robot": rk, "kind": k, "collision": c, "entry": e, "dtype": d}
            pairs = {(a, values[a], b, values[b]) for a, b in itertools.combinations(values, 2)}
            if len(pairs - covered) > gain:
                best, gain = (rk, k, c, e, d), len(pairs - covered)
        values = dict(zip(("robot", "kind", "collision", "entry", "dtype"), best))
        covered |= {(a, values[a], b, values[b]) for a, b in itertools.combinations(values, 2)}
        rows.append(best)
    return rows


DESIGN = _design()
# cases the design does not reach, of combinations that were refused (paths of trees with collisions)
EXTRA = [("talos", "mix", "self", "solve_path", "float32"), ("baxter", "pose", "world", "solve_path", "float64")]


class NotYet(Exception):
    """A listed refusal of a meaningful combination (the xfail cases expect exactly this)."""


def _expected_refusal(rk, k, c, e):
    for pred, text, *why in MEANINGLESS + NOT_YET:
        if pred(rk, k, c, e):
            return text, (why[0] if why else None)
    return None, None


def _params():
    out = []
    for case in DESIGN + EXTRA:
        rk, k, c, e, d = case
        _, missing = _expected_refusal(rk, k, c, e)
        marks = [pytest.mark.xfail(strict=True, raises=NotYet, reason=f"not yet: {missing}")] if missing else []
        out.append(pytest.param(*case, id="-".join(case), marks=marks))
    return out


def test_the_design_covers_every_value_and_every_robot_entry_pair():
    seen = {axis: {row[i] for row in DESIGN} for i, axis in enumerate(("robot", "kind", "collision", "entry", "dtype"))}
    assert seen == {"robot": set(C.ROBOTS), "kind": set(C.KINDS), "collision": set(C.COLLISIONS),
                    "entry": set(C.ENTRIES), "dtype": set(C.DTYPES)}
    assert {(r[0], r[3]) for r in DESIGN} == set(itertools.product(C.ROBOTS, C.ENTRIES))
    assert {r[1] for r in DESIGN if r[0] in MULTI} >= {"mix"}
    for rk in C.ROBOTS:  # each robot kind meets every collision setting
        assert {r[2] for r in DESIGN if r[0] == rk} == set(C.COLLISIONS), rk


@pytest.mark.parametrize("robot_kind, kind, collision, entry, dtype", _params())
def test_composition(robot_kind, kind, collision, entry, dtype):
    out = C.run_case(robot_kind, kind, collision, entry, dtype, n=8, seeds=4)
    text, missing = _expected_refusal(robot_kind, kind, collision, entry)
    if out.status == "refused":
        assert text is not None and text in out.message, f"refused for no listed reason: {out.message}"
        if missing:  # xfail: a refusal of something meaningful
            raise NotYet(f"refused (not yet implemented: {missing}): {out.message}")
        return
    assert out.status == "works", out.message
    assert out.false_claims == 0, (out.false_claims, out.claimed)
    assert out.rows and out.verified >= 0.75 * out.rows, (out.verified, out.rows, out.notes)
    assert not out.notes, out.notes
    assert text is None or missing, f"works, but the list says it is refused: {text}"


# ----- the judge can fail ----------------------------------------------------------------------------
def test_the_judge_rejects_what_misses_its_kind_its_limits_or_collides():
    J = C.judge("panda")
    r = C.load("panda", "float64")
    p = C.make_problem("panda", "bounds", "world", 2, seed=1)
    names = r.joint_names
    ok = [J.ok(p.kinds, names, p.q[i], None, p.targets[i], p.worlds[i], False) for i in range(2)]
    assert ok == [True, True]
    moved = p.q[0].copy()
    moved[-2] += 0.01  # 1 cm-ish at the hand: outside the box's zero rotation width
    assert not J.ok(p.kinds, names, moved, None, p.targets[0], p.worlds[0], False)
    out = p.q[0].copy()
    out[3] = r.upper64[3] + 1e-6
    assert not J.inside(names, out)
    inside = C.worlds_of("panda")[0]
    hit = next(q for q in r.sample(64, generator=5).numpy() if J.collides(names, q, None, inside, False))
    T = J.poses(names, hit)[None]
    assert not J.ok(["pose"], names, hit, None, T, inside, False) and J.ok(["pose"], names, hit, None, T, None, False)
    # every kind's rule: a box's own shift is fine, twice the box's depth is not
    Tb = p.targets[0, 0].copy()
    assert J.frame_ok("bounds", J.poses(names, p.q[0])[0], Tb)
    Tb[:3, 3] -= Tb[:3, :3] @ np.array([0.0, 0.0, 0.05])
    assert not J.frame_ok("bounds", J.poses(names, p.q[0])[0], Tb)


def test_the_judge_places_locked_mimic_and_floating_robots_as_batchik_does():
    # the judge writes the locked torso, the mimic followers and the free flyer itself: its FK equals
    # batchik's on random configurations (so a disagreement on an answer is the answer's)
    for rk in ("tiago_locked", "pr2_mimic", "talos"):
        r, J = C.load(rk, "float64"), C.judge(rk)
        q = r.sample(3, generator=2)
        if r.floating:
            base = torch.as_tensor(C._base_poses(3, np.random.default_rng(0)))
            T = r.fk(q, base).numpy()
            ref = np.stack([J.poses(r.joint_names, q[i].numpy(), base[i].numpy()) for i in range(3)])
        else:
            T = r.fk(q).numpy()[:, None]
            ref = np.stack([J.poses(r.joint_names, q[i].numpy()) for i in range(3)])
        assert np.abs(T - ref).max() < 1e-10, rk


# ----- defects the matrix found ----------------------------------------------------------------------
def test_distinct_solutions_of_a_tree_solved_in_a_world_without_self_collision():
    # The re-solve of the candidates passed the recorded SRDF beside a world alone, which the collision
    # task refuses (an SRDF names self-collision pairs only): distinct_solutions raised InputError.
    import batchik

    out = C.run_case("baxter", "pose", "world", "distinct", "float64", n=4, seeds=2)
    assert out.status == "works" and out.false_claims == 0 and out.verified >= 3, (out.status, out.message)
    r = C.load("baxter", "float64")
    p = C.make_problem("baxter", "pose", "world", 2, seed=3)
    tasks = C.tasks_of(p, torch.as_tensor(p.targets), r)
    res = batchik.solve(r, tasks, generator=0, seeds_per_target=2, stop_when_solved=False)
    d = batchik.distinct_solutions(r, tasks, res)
    assert d.collision_free is not None and bool(d.success.any())
