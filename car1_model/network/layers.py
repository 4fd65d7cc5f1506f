"""Small building blocks shared by the BEV blocks (radar neck, fusion, U-Net, heads)."""
from __future__ import annotations

import contextlib
import functools

import torch
import torch.nn.functional as F
from torch import nn


def float32_region(device: torch.device) -> contextlib.AbstractContextManager:
    """Autocast off, for the code that computes or applies sampling coordinates: in bf16 a pixel
    coordinate of 799.6 rounds to 800 and a 256-grid normalised coordinate moves by up to 0.05 m,
    and this torch build's CPU bf16 ``grid_sample`` at width 256 returns NaN / 1e38. Inputs
    inside the region are cast to float32 explicitly. The meta device (shape-only runs) has no
    autocast."""
    if device.type == "meta":
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, enabled=False)


def at_least_float32(x: torch.Tensor) -> torch.Tensor:
    """``x`` in float32, or as it is when it is float64 already (double-precision tests)."""
    return x if x.dtype == torch.float64 else x.float()


@functools.cache
def cpu_has_bf16_units() -> bool:
    """Whether this CPU has bf16 matrix instructions (AVX512-BF16 or AMX), which oneDNN's bf16
    convolutions need. Without them this torch's CPU bf16 convolution forward falls back to a
    scalar GEMM, 50-150x slower than float32 (docs/benchmarks.md, full_step)."""
    try:  # a private op (present in torch 2.4 to 2.14); without it, assume no bf16 units (only speed differs)
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def bf16_conv_in_float32(device: torch.device) -> bool:
    """Compute CPU autocast's bf16 convolutions in float32 here? Only on the CPU, under bf16
    autocast, on a CPU without bf16 units; never on CUDA."""
    return (device.type == "cpu" and torch.is_autocast_enabled("cpu")
            and torch.get_autocast_dtype("cpu") == torch.bfloat16 and not cpu_has_bf16_units())


class _Bf16ConvByFloat32(torch.autograd.Function):
    """conv2d of bf16 input / weight / bias with float32 sums and a bf16 result: what CPU
    autocast's bf16 convolution computes (its kernels accumulate in float32 and round once),
    through float32 kernels. Saves the bf16 tensors (the memory autocast's conv saves);
    gradients are rounded to bf16 as that conv's are."""

    @staticmethod
    def forward(ctx, x, weight, bias, stride, padding, dilation, groups):
        ctx.save_for_backward(x, weight)
        ctx.options = (stride, padding, dilation, groups, bias is not None)
        with torch.autocast("cpu", enabled=False):
            out = F.conv2d(x.float(), weight.float(), None if bias is None else bias.float(), stride, padding, dilation, groups)
        return out.to(torch.bfloat16)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        stride, padding, dilation, groups, has_bias = ctx.options
        wanted = [ctx.needs_input_grad[0], ctx.needs_input_grad[1], has_bias and ctx.needs_input_grad[2]]
        with torch.autocast("cpu", enabled=False):
            grads = torch.ops.aten.convolution_backward(
                grad.float(), x.float(), weight.float(), [weight.shape[0]] if has_bias else None,
                stride, padding, dilation, False, [0, 0], groups, wanted)
        grads = [g.to(torch.bfloat16) if g is not None else None for g in grads]
        return grads[0], grads[1], grads[2] if has_bias else None, None, None, None, None


class Conv2d(nn.Conv2d):
    """``nn.Conv2d`` (same parameters and state dict) whose CPU bf16-autocast convolution runs
    in float32 kernels on a CPU without bf16 units (:func:`bf16_conv_in_float32`): the same
    values up to summation order, without the scalar fallback. Elsewhere exactly nn.Conv2d."""

    def _conv_forward(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        if self.padding_mode == "zeros" and not isinstance(self.padding, str) and x.dtype in (torch.float32, torch.bfloat16) and bf16_conv_in_float32(x.device):
            cast = lambda t: None if t is None else t.to(torch.bfloat16)  # noqa: E731 - autocast's casts
            return _Bf16ConvByFloat32.apply(cast(x), cast(weight), cast(bias), self.stride, self.padding, self.dilation, self.groups)
        return super()._conv_forward(x, weight, bias)


def with_car1_convs(module: nn.Module) -> nn.Module:
    """Every plain ``nn.Conv2d`` inside ``module`` (e.g. timm's) made a :class:`Conv2d` in place:
    the subclass adds no state, so parameters, state dict and every other context stay as they
    are. Returns ``module``."""
    for m in module.modules():
        if type(m) is nn.Conv2d:
            m.__class__ = Conv2d
    return module


class ConvBnAct(nn.Sequential):
    """Conv2d + BatchNorm2d + activation, 'same' padding. ``bias``: a conv bias before the
    BatchNorm is redundant (the norm's shift absorbs it) but counts as parameters; the CaR1
    authors' BEV blocks have one (``bias=True``), car1's previous blocks do not. ``act``: "relu",
    "gelu" or "none"."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1,
                 bias: bool = False, act: str = "relu") -> None:
        layers: list[nn.Module] = [
            Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=kernel_size // 2, bias=bias),
            nn.BatchNorm2d(out_channels),
        ]
        if act == "relu":
            layers.append(nn.ReLU(inplace=True))
        elif act == "gelu":
            layers.append(nn.GELU())
        elif act != "none":
            raise ValueError(f"unknown activation {act!r}; choose relu, gelu or none")
        super().__init__(*layers)


class DoubleConv(nn.Sequential):
    """Two 3x3 ConvBnAct: the U-Net / fusion workhorse."""

    def __init__(self, in_channels: int, out_channels: int, mid_channels: int | None = None, bias: bool = False) -> None:
        mid = out_channels if mid_channels is None else mid_channels
        super().__init__(ConvBnAct(in_channels, mid, bias=bias), ConvBnAct(mid, out_channels, bias=bias))


class SqueezeExcitation(nn.Module):
    """Channel re-weighting from globally pooled features (Hu et al.). ``bias`` and
    ``min_hidden``: car1's previous fusion used biased 1x1 convs and at least 4 hidden channels;
    the authors' SE is two bias-free linear maps through channels // reduction."""

    def __init__(self, channels: int, reduction: int, bias: bool = True, min_hidden: int = 4) -> None:
        super().__init__()
        hidden = max(channels // reduction, min_hidden)
        self.reduce = Conv2d(channels, hidden, 1, bias=bias)
        self.expand = Conv2d(hidden, channels, 1, bias=bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scale = x.mean(dim=(2, 3), keepdim=True)
        scale = torch.sigmoid(self.expand(torch.relu(self.reduce(scale))))
        return x * scale


class DropPath(nn.Module):
    """Stochastic depth on a residual branch: each row of the first axis (a sample, or in PTv3
    a point) keeps the branch with probability 1 - ``rate``, scaled by 1 / (1 - rate) so the
    expectation is unchanged. An identity in eval mode. (Our own: importing timm's costs every
    radar-only process ~4 s of timm + torchvision import.)"""

    def __init__(self, rate: float) -> None:
        super().__init__()
        if not 0.0 <= rate < 1.0:
            raise ValueError(f"DropPath rate must be in [0, 1), got {rate}")
        self.rate = rate

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.rate == 0.0:
            return x
        keep = 1.0 - self.rate
        mask = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(keep)
        return x * mask.div_(keep)

    def extra_repr(self) -> str:
        return f"rate={self.rate}"
