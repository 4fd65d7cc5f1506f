"""BatchNorm synchronised across DDP ranks, and which of CaR1's norms ``--sync-bn`` converts.

Why synchronise: the BEV part (everything after the lifting, on the 256 and 200 grids) sees
only 2 samples per GPU, too few for good batch statistics; the image backbone sees 12 images
per GPU and stays per rank under the default ``bev``. PTv3's ``PointBatchNorm`` normalises
thousands of voxels per rank and has a guard that depends on the rank's own data (a level of
one voxel uses the running statistics): synchronised, ranks would disagree on whether to join
the collective and hang, so it is never converted.

One implementation on every device: ``torch.nn.SyncBatchNorm`` runs only on CUDA, so it could
never be tested here (gloo, CPU); this one is tested on CPU against ``nn.BatchNorm2d`` and, with
2 gloo ranks, against one process on the global batch, and runs unchanged on NCCL. It costs one
all-reduce of 2C + 1 numbers in the forward and one of 2C in the backward per layer (as torch's:
an all-gather and an all-reduce), and saves only the input and per-channel statistics for the
backward. Converted layers keep the state-dict keys of ``nn.BatchNorm2d``: checkpoints load into
the plain model (``car1 eval``) and across ``--sync-bn`` settings.
"""
from __future__ import annotations

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn
from torch.nn.modules.batchnorm import _BatchNorm

from car1_model.network.ptv3 import PointBatchNorm

SYNC_BN_SCOPES = ("bev", "all", "none")
# CaR1 submodules on the BEV side: the lifted camera BEV conv, the radar neck, fusion,
# U-Net and heads. The image backbone joins them under "all".
BEV_PARTS = ("camera.view", "radar.neck", "fusion", "decoder", "head", "aux_head")
IMAGE_PARTS = ("camera.backbone",)


def _channel_view(t: torch.Tensor, dim: int) -> torch.Tensor:
    return t.view(1, -1, *([1] * (dim - 2)))


def _stats_dtype(x: torch.Tensor) -> torch.dtype:
    """fp32 for fp32 / bf16 / fp16 inputs, fp64 for fp64 ones."""
    return torch.float64 if x.dtype == torch.float64 else torch.float32


class _NormaliseWithGlobalMoments(torch.autograd.Function):
    """y = (x - mean) * invstd * weight + bias with mean / invstd of the global batch; the
    backward all-reduces the two per-channel sums the input gradient needs (the standard
    BatchNorm backward, with means over every rank's elements)."""

    @staticmethod
    def forward(ctx, x, weight, bias, mean, invstd, count, group):
        dtype = _stats_dtype(x)
        scale = invstd if weight is None else invstd * weight.to(dtype)
        y = (x.to(dtype) - _channel_view(mean, x.dim())) * _channel_view(scale, x.dim())
        if bias is not None:
            y = y + _channel_view(bias.to(dtype), x.dim())
        ctx.save_for_backward(x, weight, mean, invstd, count)
        ctx.group = group
        return y.to(x.dtype)

    @staticmethod
    def backward(ctx, grad_y):
        x, weight, mean, invstd, count = ctx.saved_tensors
        dims = [0, *range(2, x.dim())]
        c = lambda t: _channel_view(t, x.dim())  # noqa: E731
        dtype = _stats_dtype(x)
        grad = grad_y.to(dtype)
        x_hat = (x.to(dtype) - c(mean)) * c(invstd)
        sum_grad = grad.sum(dims)
        sum_grad_x_hat = (grad * x_hat).sum(dims)
        grad_weight = sum_grad_x_hat.clone() if weight is not None and ctx.needs_input_grad[1] else None
        grad_bias = sum_grad.clone() if ctx.needs_input_grad[2] else None
        grad_x = None
        if ctx.needs_input_grad[0]:
            sums = torch.cat([sum_grad, sum_grad_x_hat])
            if ctx.group is not None:
                dist.all_reduce(sums, group=ctx.group)
            channels = mean.shape[0]
            mean_grad, mean_grad_x_hat = sums[:channels] / count, sums[channels:] / count
            scale = invstd if weight is None else invstd * weight.to(dtype)
            grad_x = (c(scale) * (grad - c(mean_grad) - x_hat * c(mean_grad_x_hat))).to(x.dtype)
        if grad_weight is not None:
            grad_weight = grad_weight.to(weight.dtype)
        if grad_bias is not None:
            grad_bias = grad_bias.to(weight.dtype)  # affine BatchNorms have both or neither
        return grad_x, grad_weight, grad_bias, None, None, None, None


class SyncBatchNorm(_BatchNorm):
    """BatchNorm over the batch of every rank of ``process_group`` (default: the whole world) in
    training; a plain BatchNorm on its running statistics in eval, or without a process group.

    Accepts any (N, C, ...) input. Statistics are computed in fp32 (fp64 for fp64 inputs)
    whatever the input dtype (bf16 under autocast), from sums around the running mean (less cancellation in the
    variance); running_var gets the unbiased global variance, as nn.BatchNorm does."""

    def __init__(self, num_features: int, eps: float = 1e-5, momentum: float | None = 0.1, affine: bool = True,
                 track_running_stats: bool = True, process_group=None, device=None, dtype=None) -> None:
        super().__init__(num_features, eps, momentum, affine, track_running_stats, device=device, dtype=dtype)
        self.process_group = process_group

    def _check_input_dim(self, x: torch.Tensor) -> None:
        if x.dim() < 2:
            raise ValueError(f"expected an (N, C, ...) input, got {x.dim()}D")

    @classmethod
    def from_batchnorm(cls, bn: _BatchNorm, process_group=None) -> "SyncBatchNorm":
        """A SyncBatchNorm that shares ``bn``'s parameters and buffers (same device, same tensors)."""
        sync = cls(bn.num_features, bn.eps, bn.momentum, bn.affine, bn.track_running_stats, process_group,
                   device="meta")
        for name in ("weight", "bias"):
            setattr(sync, name, getattr(bn, name))
        for name in ("running_mean", "running_var", "num_batches_tracked"):
            setattr(sync, name, getattr(bn, name))
        sync.train(bn.training)
        return sync

    def _group(self):
        if not (dist.is_available() and dist.is_initialized()):
            return None
        group = self.process_group or dist.group.WORLD
        return group if dist.get_world_size(group) > 1 else None

    # --compile: the all-reduces stay out of the compiled graphs (each SyncBatchNorm is a graph
    # break, run eagerly as tested under gloo), whatever dynamo makes of collectives in an autograd.Function
    @torch.compiler.disable
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self._check_input_dim(x)
        use_batch_stats = self.training or not self.track_running_stats
        if not use_batch_stats:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
        group = self._group()
        dims = [0, *range(2, x.dim())]
        with torch.no_grad():  # the global moments; their gradient is in the Function's backward
            xf = x.detach().to(_stats_dtype(x))
            shift = self.running_mean.to(xf.dtype) if self.track_running_stats else xf.new_zeros(self.num_features)
            centred = xf - _channel_view(shift, x.dim())
            count = xf.new_full((1,), xf.numel() / xf.shape[1])
            moments = torch.cat([centred.sum(dims), centred.square().sum(dims), count])
            del xf, centred
            if group is not None:
                dist.all_reduce(moments, group=group)
            c = self.num_features
            count = moments[2 * c]
            mean_centred = moments[:c] / count
            var = (moments[c:2 * c] / count - mean_centred.square()).clamp_min(0.0)
            mean = shift + mean_centred
            invstd = torch.rsqrt(var + self.eps)
        if self.training and self.track_running_stats:
            self._update_running_stats(mean, var, count)
        return _NormaliseWithGlobalMoments.apply(x, self.weight, self.bias, mean, invstd, count, group)

    @torch.no_grad()
    def _update_running_stats(self, mean: torch.Tensor, var: torch.Tensor, count: torch.Tensor) -> None:
        self.num_batches_tracked.add_(1)
        # momentum None: a cumulative average, as nn.BatchNorm
        factor = self.momentum if self.momentum is not None else 1.0 / self.num_batches_tracked.float()
        unbiased = var * count / (count - 1)  # count 1: inf, as the variance of one value is undefined
        self.running_mean.mul_(1 - factor).add_(factor * mean.to(self.running_mean.dtype))
        self.running_var.mul_(1 - factor).add_(factor * unbiased.to(self.running_var.dtype))


def _replace_batchnorms(module: nn.Module, process_group) -> int:
    """Swap every BatchNorm under ``module`` (PointBatchNorm excepted) for a SyncBatchNorm; the count."""
    replaced = 0
    for name, child in module.named_children():
        if isinstance(child, PointBatchNorm) or isinstance(child, SyncBatchNorm):
            continue
        if isinstance(child, _BatchNorm):
            setattr(module, name, SyncBatchNorm.from_batchnorm(child, process_group))
            replaced += 1
        else:
            replaced += _replace_batchnorms(child, process_group)
    return replaced


def sync_bn_parts(scope: str) -> tuple[str, ...]:
    """The CaR1 submodules (dotted names) whose BatchNorms ``scope`` synchronises."""
    if scope not in SYNC_BN_SCOPES:
        raise ValueError(f"sync-bn scope {scope!r}: choose one of {', '.join(SYNC_BN_SCOPES)}")
    return {"bev": BEV_PARTS, "all": BEV_PARTS + IMAGE_PARTS, "none": ()}[scope]


def convert_sync_batchnorm(model: nn.Module, scope: str, process_group=None) -> nn.Module:
    """``model`` (a CaR1) with the BatchNorms of ``scope`` synchronised, in place: ``bev`` the
    BEV side, ``all`` also the image backbone, ``none`` nothing. PTv3's PointBatchNorm stays."""
    for dotted in sync_bn_parts(scope):
        part = model
        for attr in dotted.split("."):
            part = getattr(part, attr, None) if part is not None else None
        if part is not None:  # a camera-only model has no radar neck, and so on
            _replace_batchnorms(part, process_group)
    return model
