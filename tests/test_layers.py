"""Small shared layers, against hand computations."""
from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from car1_model.layers import DropPath


def test_drop_path_drops_whole_rows_and_keeps_the_expectation():
    torch.manual_seed(0)
    layer = DropPath(0.25).train()
    x = torch.rand(20000, 8) + 1.0
    y = layer(x)
    kept = (y != 0).all(dim=1)
    assert ((y == 0).all(dim=1) | kept).all()  # a row is dropped whole or kept whole
    torch.testing.assert_close(y[kept], x[kept] / 0.75)  # kept rows rescaled by 1 / (1 - rate)
    assert abs(kept.float().mean().item() - 0.75) < 0.02
    assert abs(y.mean().item() - x.mean().item()) < 0.02 * x.mean().item()
    assert layer.eval()(x) is x and DropPath(0.0).train()(x) is x
    with pytest.raises(ValueError, match="rate"):
        DropPath(1.0)


def test_the_trainer_imports_without_timm():
    """A radar-only process (every torchrun worker of a radar run) never pays timm's import."""
    code = "import sys, car1_model.train; print('timm' in sys.modules, 'torchvision' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]
