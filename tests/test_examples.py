"""The runnable example trains an MLP through differentiable IK, its loss falling."""

from __future__ import annotations

import importlib.util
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
    assert "loss" in capsys.readouterr().out
    first, last = sum(losses[:5]) / 5, sum(losses[-10:]) / 10
    assert last < 0.6 * first, (first, last)
