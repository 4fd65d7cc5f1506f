"""bf16 autocast against float32, block by block; the sampling coordinates in float32; the
dense BEV blocks in channels_last and under torch.compile; ``car1 train --amp bf16`` on CPU.

Tolerance of a block under bf16 autocast: relative L2 error ||amp - fp32|| / ||fp32|| at most
REL_TOL = 0.02. bf16 keeps 8 significant bits (a rounding is up to 2**-9 = 0.2 %); the blocks
measured 0.03-0.73 % here (tiny: backbone 0.5 %, deformable 0.3 %, lifting 0.3 %, PTv3 + scatter
0.5 %, residual radar neck 0.3 %, gated fusion 0.4 %, U-Net 0.2 %, heads < 0.2 %; full deformable
encoder 0.2 %, full two-conv head 0.12 %), so 2 % leaves room for other inputs and still fails
on a real precision loss (a bf16 grid moves the head's samples by up to 0.05 m: an error of whole
percents at edges).
"""
from __future__ import annotations

import copy
import json

import pytest
import torch
import torch.nn.functional as F

from car1_model import build_car1
from car1_model.network import deformable_attention
from car1_model.network.config import preset
from car1_model.network.deformable_attention import MSDeformAttention, build_deformable
from car1_model.network.heads import GridResample, SegmentationHead
from car1_model.network.synthetic import synthetic_batch

REL_TOL = 0.02
GRID_256_HALF_EXTENT_M = 51.2  # normalised coordinate 1 = 51.2 m on the 256 grid (0.4 m x 128)


# one torch thread per test: the two cores are shared, and oversubscription makes CPU tests far slower
pytestmark = pytest.mark.usefixtures("one_thread")


def bf16():
    return torch.autocast("cpu", dtype=torch.bfloat16)


def assert_close_to_fp32(amp_out: torch.Tensor, fp32_out: torch.Tensor, name: str) -> float:
    assert torch.isfinite(amp_out.float()).all(), name
    error = float((amp_out.float() - fp32_out).norm() / fp32_out.norm())
    assert error <= REL_TOL, (name, error)
    return error


def perturb_deformable(module: torch.nn.Module) -> None:
    """Deformable attention starts with zero offset / weight matrices: give the query a say."""
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, MSDeformAttention):
                m.sampling_offsets.weight.normal_(0, 0.01)
                m.attention_weights.weight.normal_(0, 0.01)


# --------------------------------------------------------------------------- the head's resampling


def test_head_resampling_under_autocast_is_exactly_the_float32_resampling():
    resample = GridResample()
    x = torch.randn(2, 8, 256, 256)
    fp32 = resample(x)
    with bf16():
        amp = resample(x)
    assert amp.dtype == torch.float32 and torch.equal(amp, fp32)
    # the float32 resampling is the float64 one (an independent computation) within float32 rounding
    exact = F.grid_sample(x.double(), resample.grid.double().expand(2, -1, -1, -1), mode="bilinear",
                          padding_mode="border", align_corners=False)
    torch.testing.assert_close(fp32.double(), exact, rtol=0, atol=1e-5)
    # what this guards against: the grid in bf16 moves samples by up to 0.05 m
    shift_m = float((resample.grid.bfloat16().float() - resample.grid).abs().max()) * GRID_256_HALF_EXTENT_M
    assert shift_m > 0.02, shift_m
    # a bf16 input (the decoder's output under autocast) is resampled in float32, then rounded once
    xb = x.bfloat16()
    with bf16():
        amp_b = resample(xb)
    assert amp_b.dtype == torch.bfloat16 and torch.equal(amp_b, resample(xb.float()).bfloat16())


def test_full_size_head_under_autocast_is_finite_and_close_to_fp32():
    cfg = preset("full")
    torch.manual_seed(0)
    head = SegmentationHead(cfg.unet.out_channels, cfg.head.channels, cfg.head.prior_probability, cfg.head.convs).eval()
    # channels_last: the same function (tested below); on a CPU with bf16 units torch's own bf16
    # convolutions are faster in it than in NCHW (without, layers.Conv2d uses float32 kernels)
    head = head.to(memory_format=torch.channels_last)
    x = torch.randn(1, cfg.unet.out_channels, 256, 256).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        fp32 = head(x)
        with bf16():
            amp = head(x)
    assert amp.shape == (1, 1, 200, 200)
    assert_close_to_fp32(amp, fp32, "full head")


# --------------------------------------------------------------------------- deformable attention


@pytest.mark.parametrize("kind", ["fpa", "detr"])
def test_deformable_sampling_runs_in_float32_under_autocast(monkeypatch, kind):
    """The sampling core sees float32 values, locations and weights with autocast off, in every
    layer of either kind."""
    seen = []
    original = deformable_attention.ms_deform_attn_sample

    def recording(values, locations, weights):
        seen.append(({v.dtype for v in values}, locations.dtype, weights.dtype, torch.is_autocast_enabled("cpu")))
        return original(values, locations, weights)

    monkeypatch.setattr(deformable_attention, "ms_deform_attn_sample", recording)
    torch.manual_seed(0)
    cfg = preset("tiny", deformable={"kind": kind}).deformable
    enc = build_deformable(16, cfg, levels=3).eval()
    perturb_deformable(enc)
    with torch.no_grad(), bf16():
        enc([torch.randn(1, 16, 8, 20), torch.randn(1, 16, 4, 10), torch.randn(1, 16, 2, 5)])
    assert seen == [({torch.float32}, torch.float32, torch.float32, False)] * cfg.layers


def test_full_size_deformable_attention_under_autocast_is_close_to_fp32():
    """The full preset's fpa (2 blocks, 8 heads, 8 points, 256 channels) on one image's two neck
    levels at 320x800 (40x100, 20x50)."""
    cfg = preset("full")
    torch.manual_seed(0)
    enc = build_deformable(cfg.image.fpn_channels, cfg.deformable, levels=2).eval()
    perturb_deformable(enc)
    feats = [torch.randn(1, 256, 40, 100), torch.randn(1, 256, 20, 50)]
    with torch.no_grad():
        fp32 = enc(feats)
        with bf16():
            amp = enc(feats)
    for level, (a, f) in enumerate(zip(amp, fp32)):
        assert_close_to_fp32(a, f, f"full deformable level {level}")


# --------------------------------------------------------------------------- every block of tiny


def test_every_tiny_block_under_autocast_is_finite_and_close_to_fp32():
    """Each block gets the same float32 input in both runs, so the errors do not compound."""
    torch.manual_seed(0)
    model = build_car1("tiny").eval()
    perturb_deformable(model)
    b = synthetic_batch(1, (64, 160), [150], seed=1)
    cameras = (b["intrinsics"], b["image_transform"], b["cam_to_ref"], (64, 160))
    radar = (b["radar_points"], b["radar_features"], b["radar_offsets"])
    with torch.no_grad():
        features = model.camera.backbone(b["images"].flatten(0, 1))
        levels = model.camera.deformable(features)
        camera_bev = model.camera.view(levels[0], *cameras)
        point_bev = model.radar.point_bev(*radar)
        radar_bev = model.radar.neck(point_bev)
        fused, _ = model.fusion(camera_bev, radar_bev)
        decoded = model.decoder(fused)
        blocks = {
            "backbone": lambda: model.camera.backbone(b["images"].flatten(0, 1)),
            "deformable": lambda: model.camera.deformable(features),
            "view transform": lambda: model.camera.view(levels[0], *cameras),
            "ptv3 + scatter": lambda: model.radar.point_bev(*radar),
            "radar neck": lambda: model.radar.neck(point_bev),
            "fusion": lambda: model.fusion(camera_bev, radar_bev),
            "u-net": lambda: model.decoder(fused),
            "head": lambda: model.head(decoded),
            "aux head": lambda: model.aux_head(fused),
        }
        for name, run in blocks.items():
            fp32 = run()
            with bf16():
                amp = run()
            pairs = zip(amp, fp32) if isinstance(fp32, (list, tuple)) else [(amp, fp32)]
            for a, f in pairs:
                assert_close_to_fp32(a, f, name)


# --------------------------------------------------------------------------- channels_last, compile


def test_dense_bev_blocks_in_channels_last_give_the_same_outputs_and_gradients():
    """Same weights, NCHW vs channels_last, in training mode (batch statistics). In float64 the
    outputs and gradients agree to 1e-9 (measured ~1e-13): the same function. In float32 oneDNN's
    NHWC kernels round differently and training-mode BatchNorm amplifies it through the U-Net
    (measured up to 6e-4 on logits of magnitude ~7 at 256 x 256), so float32 is held to 2e-3."""
    torch.manual_seed(0)
    model = build_car1("tiny").train()
    nhwc = copy.deepcopy(model).bev_channels_last()
    weight = nhwc.decoder.down[0][0][0].weight
    assert weight.dim() == 4 and weight.is_contiguous(memory_format=torch.channels_last) and not weight.is_contiguous()
    assert list(nhwc.state_dict()) == list(model.state_dict())
    assert nhwc.decoder(torch.randn(1, 16, 32, 32)).is_contiguous(memory_format=torch.channels_last)

    def run(net, dtype):
        gen = torch.Generator().manual_seed(1)
        # 64 x 64 maps: the blocks are convolutions (any size); the head reads them at its 200 grid
        camera_bev = torch.randn(1, net.camera.out_channels, 64, 64, generator=gen, dtype=dtype)  # LSS sums
        point_bev = torch.randn(1, 16, 64, 64, generator=gen, dtype=dtype)
        return net.decode(camera_bev, net.radar.neck(point_bev))

    with torch.no_grad():
        for key, value in run(model, torch.float32).items():
            torch.testing.assert_close(run(nhwc, torch.float32)[key], value, rtol=0, atol=2e-3, msg=key)
    model, nhwc = model.double(), nhwc.double()
    outputs = []
    for net in (model, nhwc):
        out = run(net, torch.float64)
        (out["logits_200"].square().mean() + out["aux_logits"].square().mean()).backward()
        outputs.append(out)
    for key in outputs[0]:
        torch.testing.assert_close(outputs[1][key], outputs[0][key], rtol=0, atol=1e-9, msg=key)
    grads = {n: p.grad for n, p in model.named_parameters() if p.grad is not None}
    assert len(grads) > 50
    for name, p in nhwc.named_parameters():
        if name in grads:
            torch.testing.assert_close(p.grad, grads[name], rtol=1e-7, atol=1e-9, msg=name)


def test_compiled_bev_block_gives_the_same_outputs_and_gradients():
    """``compile_bev`` (``nn.Module.compile`` in place: same state dict keys) through dynamo and
    AOT autograd. Backend ``aot_eager``: inductor's C++ code generation works here (gcc 12) but
    costs ~40 s per block on this machine, too slow for the suite; its kernels would be the
    only difference. One small block (the aux head), forward and backward."""
    torch.manual_seed(0)
    model = build_car1("tiny", mode="radar").train()
    reference = copy.deepcopy(model)
    keys = list(model.state_dict())
    model.compile_bev(backend="aot_eager")
    assert list(model.state_dict()) == keys
    assert all(m._compiled_call_impl is not None for m in model.dense_bev_modules())
    x = torch.randn(2, 16, 64, 64, requires_grad=True)
    compiled_out = model.aux_head(x)
    compiled_out.square().mean().backward()
    compiled_grad = x.grad.clone()
    x.grad = None
    eager_out = reference.aux_head(x)
    eager_out.square().mean().backward()
    torch.testing.assert_close(compiled_out, eager_out, rtol=0, atol=1e-5)
    torch.testing.assert_close(compiled_grad, x.grad, rtol=0, atol=1e-6)
    for (name, p), q in zip(model.aux_head.named_parameters(), reference.aux_head.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=0, atol=1e-6, msg=name)


def test_compiled_blocks_stay_within_the_recompile_limit_in_train_and_eval():
    """What the trainer and validation feed the compiled blocks: training at batch 2 (forward
    and backward), evaluation at batch 1, both again. Exceeding dynamo's recompile limit fails
    the test (the block would silently fall back to eager); a second round compiles nothing.
    Backend ``eager``: dynamo's guards and recompiles are the backend's business only after it."""
    import torch._dynamo as dynamo

    torch.manual_seed(0)
    model = build_car1("tiny", mode="fusion").compile_bev(backend="eager")
    batches = {b: synthetic_batch(b, (32, 96), [60] * b, seed=b) for b in (2, 1)}

    def one_round():
        model.train()
        out = model(batches[2])
        (out["logits_200"].mean() + out["aux_logits"].mean()).backward()
        model.eval()
        with torch.no_grad():
            model(batches[1])

    dynamo.reset()
    with dynamo.config.patch(fail_on_recompile_limit_hit=True):
        one_round()
        compiled = dict(dynamo.utils.counters["stats"])
        one_round()
        assert dict(dynamo.utils.counters["stats"]) == compiled  # steady state: nothing compiled again
    assert compiled["unique_graphs"] >= len(model.dense_bev_modules())
    dynamo.reset()


# --------------------------------------------------------------------------- training in bf16


def test_car1_train_amp_bf16_on_cpu_has_finite_losses(train_cache, tmp_path):
    """``car1 train --amp bf16`` (in-process): two optimiser steps of tiny fusion on the
    session's cache, every logged loss part and grad norm finite, no step skipped."""
    from typer.testing import CliRunner

    from cli.main import app

    out = tmp_path / "run"
    args = ["train", "--cache", train_cache, "--out", out, "--preset", "tiny", "--mode", "fusion", "--epochs", 1,
            "--batch-size", 1, "--effective-batch", 1, "--max-steps", 2, "--limit-train", 2, "--limit-val", 1,
            "--input-scale", 0.2, "--workers", 0, "--amp", "bf16", "--seed", 3]
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in rows if r["kind"] == "train"]
    assert [r["step"] for r in steps] == [1, 2] and not [r for r in rows if r["kind"] == "skipped"]
    for row in steps:
        for part in ("total", "bce", "dice", "aux_bce", "grad_norm"):
            assert row[part] == row[part] and abs(row[part]) < 1e6, (part, row)
    assert json.loads((out / "config.json").read_text())["amp"] == "bf16"
