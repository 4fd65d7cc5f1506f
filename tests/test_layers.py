"""Small shared layers, against hand computations."""
from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from car1_model.network import layers
from car1_model.network.layers import Conv2d, DropPath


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
    code = "import sys, car1_model.training.train; print('timm' in sys.modules, 'torchvision' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


def _conv_step(conv: torch.nn.Conv2d, x: torch.Tensor, grad: torch.Tensor, amp: bool):
    """(output, grad input, grad weight, grad bias) of one forward + backward."""
    conv.zero_grad()
    x = x.clone().requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
        out = conv(x)
    out.backward(grad.to(out.dtype))
    return out.detach(), x.grad, conv.weight.grad, None if conv.bias is None else conv.bias.grad


def _rounded_float64_step(conv: torch.nn.Conv2d, x: torch.Tensor, grad: torch.Tensor):
    """The independent reference: the same bf16-rounded input, weight, bias and output gradient
    convolved in float64, each result rounded to bf16 once."""
    r = lambda t: t.detach().bfloat16().double().requires_grad_(True)  # noqa: E731
    x64, w64 = r(x), r(conv.weight)
    b64 = None if conv.bias is None else r(conv.bias)
    out = torch.nn.functional.conv2d(x64, w64, b64, conv.stride, conv.padding, conv.dilation, conv.groups)
    out.backward(grad.bfloat16().double())
    return [None if t is None else t.detach().bfloat16() for t in (out, x64.grad, w64.grad, None if b64 is None else b64.grad)]


def _bf16_ulps(a: torch.Tensor, b: torch.Tensor) -> float:
    """Largest |a - b| in bf16 spacings (2**-7 relative) at b's scale (at least 1 % of its max)."""
    a, b = a.float(), b.float()
    return float(((a - b).abs() / (b.abs().clamp(min=float(b.abs().max()) * 1e-2) * 2.0**-7)).max())


@pytest.mark.parametrize("options", [
    dict(in_channels=8, out_channels=16, kernel_size=3, padding=1),
    dict(in_channels=8, out_channels=8, kernel_size=7, padding=3, bias=False),
    dict(in_channels=8, out_channels=4, kernel_size=1, stride=2),
    dict(in_channels=8, out_channels=8, kernel_size=3, padding=1, groups=2),
])
def test_conv2d_on_a_cpu_without_bf16_units_computes_autocasts_bf16_convolution(monkeypatch, one_thread, options):
    """Under bf16 autocast on a CPU without bf16 units, Conv2d computes what autocast's bf16
    convolution computes: bf16-rounded input / weight / bias, sums in float32, results rounded to
    bf16 (against the float64 sums of the same rounded values: within one rounding; against
    this torch's own bf16 kernels: the output within two roundings, the gradients, which those
    kernels round more often, within 1 %), and it saves only bf16 tensors for the backward."""
    monkeypatch.setattr(layers, "cpu_has_bf16_units", lambda: False)
    torch.manual_seed(0)
    native = torch.nn.Conv2d(**options)
    conv = Conv2d(**options)
    conv.load_state_dict(native.state_dict())
    assert list(conv.state_dict()) == list(native.state_dict())
    x = torch.randn(2, 8, 12, 20)
    grad = torch.randn_like(native(x))
    saved = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t.dtype) or t, lambda t: t):
        ours = _conv_step(conv, x, grad, amp=True)
    assert saved and set(saved) == {torch.bfloat16}
    assert ours[0].dtype == torch.bfloat16
    names = ("output", "grad input", "grad weight", "grad bias")
    for name, a, b in zip(names, ours, _rounded_float64_step(conv, x, grad)):
        if b is not None:
            assert _bf16_ulps(a, b) <= 1.01, name
    theirs = _conv_step(native, x, grad, amp=True)
    assert theirs[0].dtype == torch.bfloat16 and _bf16_ulps(ours[0], theirs[0]) <= 2.01
    for name, a, b in zip(names[1:], ours[1:], theirs[1:]):
        if b is not None:
            assert a.dtype == b.dtype and float((a - b).norm() / b.norm()) < 1e-2, name
    # what it guards: the result really is rounded like bf16 (float32 is far from it)
    fp32 = _conv_step(native, x, grad, amp=False)
    assert _bf16_ulps(ours[0], fp32[0]) > 0.05
    # outside autocast, and on a CPU with bf16 units, it is nn.Conv2d exactly
    for a, b in zip(_conv_step(conv, x, grad, amp=False), fp32):
        assert b is None or torch.equal(a, b)
    monkeypatch.setattr(layers, "cpu_has_bf16_units", lambda: True)
    for a, b in zip(_conv_step(conv, x, grad, amp=True), theirs):
        assert b is None or torch.equal(a, b)


def test_every_convolution_of_the_network_is_car1s_conv2d():
    """timm's backbone included, made so in place: the parameters and state dict keys stay."""
    from car1_model import build_car1

    torch.manual_seed(0)
    model = build_car1("tiny")
    convs = [m for m in model.modules() if isinstance(m, torch.nn.Conv2d)]
    assert convs and all(type(m) is Conv2d for m in convs)
    plain = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4))
    keys, weight = list(plain.state_dict()), plain[0].weight
    assert layers.with_car1_convs(plain) is plain and type(plain[0]) is Conv2d
    assert list(plain.state_dict()) == keys and plain[0].weight is weight
