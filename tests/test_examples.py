"""The runnable example trains an MLP through differentiable IK, its loss falling."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import torch

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "train_ik_mlp.py"


def test_train_ik_mlp_example_loss_falls(capsys):
    spec = importlib.util.spec_from_file_location("train_ik_mlp", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        losses = module.main(["--steps", "40", "--batch", "48"])
    finally:
        torch.set_num_threads(n)
    out = capsys.readouterr().out
    assert "loss" in out
    first, last = sum(losses[:5]) / 5, sum(losses[-10:]) / 10
    assert last < 0.6 * first, (first, last)
    # the learned base offset is printed beside the true one, and is close to it
    twists = {}
    for line in out.splitlines():
        m = re.match(r"(true|learned) offset +\[([^|]+)\|([^\]]+)\]", line)
        if m:
            twists[m.group(1)] = torch.tensor([float(x) for x in (m.group(2) + m.group(3)).split()])
    assert set(twists) == {"true", "learned"}, out
    true, learned = twists["true"], twists["learned"]
    assert torch.allclose(true, torch.tensor([0.02, 0.01, -0.01, 0.0, 0.0349, 0.0]), atol=1e-4)
    assert (learned - true).norm() < 0.3 * true.norm(), (learned, true)
