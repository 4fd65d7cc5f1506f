"""car1's SyncBatchNorm and ``--sync-bn``: one process against nn.BatchNorm2d; which norms each
scope converts; 2 gloo ranks against one process on the global batch."""
from __future__ import annotations

import copy
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from torch import nn

from car1_model import build_car1
from car1_model.network.ptv3 import PointBatchNorm
from car1_model.training.sync_batchnorm import BEV_PARTS, IMAGE_PARTS, SyncBatchNorm, convert_sync_batchnorm
from car1_model.network.synthetic import synthetic_batch

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("momentum, shape", [(0.1, (4, 3, 5, 6)), (None, (4, 3, 5, 6)), (0.3, (7, 3))])
def test_one_process_equals_batchnorm(momentum, shape, one_thread):
    """Outputs, input / weight / bias gradients and running statistics over three training
    steps, then the eval output, against torch's BatchNorm (an input far from zero mean)."""
    torch.manual_seed(0)
    reference = (nn.BatchNorm2d if len(shape) == 4 else nn.BatchNorm1d)(3, momentum=momentum).double()
    with torch.no_grad():
        reference.weight.uniform_(0.5, 2.0)
        reference.bias.uniform_(-1.0, 1.0)
    ours = SyncBatchNorm.from_batchnorm(copy.deepcopy(reference))
    assert ours.state_dict().keys() == reference.state_dict().keys()
    for step in range(3):
        x = (torch.randn(*shape, dtype=torch.float64) * 3 + 20).requires_grad_()
        x2 = x.detach().clone().requires_grad_()
        upstream = torch.randn(*shape, dtype=torch.float64)
        y_ref, y = reference(x), ours(x2)
        (y_ref * upstream).sum().backward()
        (y * upstream).sum().backward()
        # statistics in fp32 (as under bf16 autocast), the rest in the input's dtype
        torch.testing.assert_close(y, y_ref, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(x2.grad, x.grad, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(ours.weight.grad, reference.weight.grad, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(ours.bias.grad, reference.bias.grad, rtol=1e-6, atol=1e-6)
        for name in ("running_mean", "running_var"):
            torch.testing.assert_close(getattr(ours, name), getattr(reference, name), rtol=1e-5, atol=1e-5)
        assert int(ours.num_batches_tracked) == int(reference.num_batches_tracked) == step + 1
    reference.eval(), ours.eval()
    x = torch.randn(*shape, dtype=torch.float64)
    torch.testing.assert_close(ours(x), reference(x), rtol=1e-5, atol=1e-5)  # running stats agree to fp32


def _norms(model: nn.Module) -> dict[str, type]:
    return {name: type(m) for name, m in model.named_modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)}


def _under(name: str, parts: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in parts)


def test_scopes_convert_the_bev_norms_keep_point_batchnorm_and_the_state_dict():
    torch.manual_seed(0)
    plain = build_car1("tiny", mode="fusion")
    before = _norms(plain)
    # every norm of the model is on one side or the other: a new block cannot slip through
    point = {n for n, t in before.items() if t is PointBatchNorm}
    assert point and all(n.startswith("radar.ptv3.") for n in point)
    assert all(_under(n, BEV_PARTS + IMAGE_PARTS) for n in before if n not in point), before
    assert any(_under(n, IMAGE_PARTS) for n in before) and any(_under(n, BEV_PARTS) for n in before)
    for scope, synced in (("none", ()), ("bev", BEV_PARTS), ("all", BEV_PARTS + IMAGE_PARTS)):
        model = convert_sync_batchnorm(copy.deepcopy(plain), scope)
        after = _norms(model)
        assert after.keys() == before.keys()
        for name, kind in after.items():
            if name in point:
                assert kind is PointBatchNorm, (scope, name)  # the single-voxel guard stays
            elif _under(name, synced):
                assert kind is SyncBatchNorm, (scope, name)
            else:
                assert kind is before[name] and kind is nn.BatchNorm2d, (scope, name)
        # checkpoints move between scopes and into the plain model (car1 eval)
        state = model.state_dict()
        assert state.keys() == plain.state_dict().keys()
        copy.deepcopy(plain).load_state_dict(state)
    camera = convert_sync_batchnorm(build_car1("tiny", mode="camera"), "bev")  # no radar branch: nothing to find
    assert any(t is SyncBatchNorm for t in _norms(camera).values())
    with pytest.raises(ValueError, match="choose one of bev, all, none"):
        convert_sync_batchnorm(plain, "some")


# --------------------------------------------------------------------------- 2 gloo ranks

RANK_SCRIPT = textwrap.dedent(
    """
    import faulthandler, os, sys
    faulthandler.dump_traceback_later(240, exit=True)
    import torch
    import torch.distributed as dist
    sys.path.insert(0, os.environ["CAR1_TEST_DIR"])
    from test_sync_batchnorm import rank_step

    dist.init_process_group("gloo")
    rank = dist.get_rank()
    torch.save(rank_step(rank), os.path.join(sys.argv[1], f"rank{rank}.pt"))
    dist.destroy_process_group()
    """
)

IMAGE = (32, 96)


def _initial_model():
    torch.manual_seed(5)
    return build_car1("tiny", mode="fusion").train()


def _half(rank: int) -> dict:
    """Rank ``rank``'s sample (its half of the global batch of 2)."""
    return synthetic_batch(1, IMAGE, 120 + 40 * rank, seed=20 + rank)


def _loss_weights():
    """Mean 1, not 0: the gradients then have per-channel means of their own size, which the
    BatchNorm backward's cross-rank terms subtract (zero-mean weights would make those terms,
    and a wrong all-reduce in them, ~1/sqrt(cells) of the gradient: invisible)."""
    g = torch.Generator().manual_seed(9)
    return 1 + 0.5 * torch.randn(1, 1, 200, 200, generator=g), 1 + 0.5 * torch.randn(1, 1, 256, 256, generator=g)


def _sample_loss(out: dict, index: slice) -> torch.Tensor:
    """A loss that is a sum over samples, so the global batch's is the ranks' sum."""
    w200, w256 = _loss_weights()
    w_aux = w200 if out["aux_logits"].shape[-1] == w200.shape[-1] else w256
    return (out["logits_200"][index] * w200).sum() + (out["aux_logits"][index] * w_aux).sum()


def _state(model: nn.Module) -> dict:
    return {"buffers": {k: v.clone() for k, v in model.state_dict().items()},
            "grads": {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}}


def _toy(sync: bool) -> nn.Module:
    """conv-BN-ReLU-conv-BN in fp64: the synchronised backward against exact arithmetic."""
    torch.manual_seed(3)
    toy = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1), nn.BatchNorm2d(4), nn.ReLU(), nn.Conv2d(4, 4, 1),
                        nn.BatchNorm2d(4)).double()
    if sync:
        for i in (1, 4):
            toy[i] = SyncBatchNorm.from_batchnorm(toy[i])
    return toy


def _toy_inputs() -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(4)
    return (torch.randn(4, 3, 6, 5, generator=g, dtype=torch.float64) + 2,
            1 + torch.randn(4, 4, 6, 5, generator=g, dtype=torch.float64))


def _ddp_toy_steps(rank: int, broadcast_buffers: bool) -> dict:
    """Three SGD steps of the toy under DDP, a per-rank BatchNorm and a SyncBatchNorm in it,
    on this rank's own data; the parameters and buffers after them."""
    from torch.nn.parallel import DistributedDataParallel

    toy = _toy(sync=True)
    toy[1] = _toy(sync=False)[1]  # the first norm per rank, as the image backbone's under --sync-bn bev
    net = DistributedDataParallel(toy, broadcast_buffers=broadcast_buffers)
    optimizer = torch.optim.SGD(toy.parameters(), lr=0.1)
    g = torch.Generator().manual_seed(40 + rank)
    for _ in range(3):
        x = torch.randn(2, 3, 6, 5, generator=g, dtype=torch.float64) * (1 + rank) + rank
        net(x).square().mean().backward()
        optimizer.step()
        optimizer.zero_grad()
    return {k: v.clone() for k, v in toy.state_dict().items()}


def rank_step(rank: int) -> dict:
    """One training forward + backward of tiny with ``--sync-bn bev`` on this rank's sample;
    then the image backbone alone under ``all``; then the fp64 toy on this rank's half."""
    model = convert_sync_batchnorm(_initial_model(), "bev")
    torch.manual_seed(100 + rank)  # PTv3's order shuffles
    out = model(_half(rank))
    _sample_loss(out, slice(0, 1)).backward()
    result = {"logits": out["logits_200"].detach(), "norm_types": {k: t.__name__ for k, t in _norms(model).items()},
              **_state(model)}
    everything = convert_sync_batchnorm(_initial_model(), "all")
    everything.camera.backbone(_half(rank)["images"].flatten(0, 1))
    result["all_backbone"] = {k: v.clone() for k, v in everything.camera.backbone.state_dict().items()}
    toy, (x, w) = _toy(sync=True), _toy_inputs()
    x = x[2 * rank:2 * rank + 2].requires_grad_()
    (toy(x) * w[2 * rank:2 * rank + 2]).sum().backward()
    result["toy"] = {"input_grad": x.grad, **_state(toy)}
    result["ddp_broadcast_buffers"] = {flag: _ddp_toy_steps(rank, flag) for flag in (True, False)}
    return result


def _reference() -> dict:
    """One process: the per-rank parts (image backbone + deformable attention, PTv3 + scatter)
    on each sample alone, in a copy each (their BatchNorms see one sample, as each rank's);
    everything after the lifting on the global batch of 2 with plain BatchNorm."""
    model = _initial_model()
    per_rank = [copy.deepcopy(model) for _ in range(2)]
    levels, point_bev, halves = [], [], [_half(r) for r in range(2)]
    for rank, (copy_, half) in enumerate(zip(per_rank, halves)):
        torch.manual_seed(100 + rank)
        levels.append(copy_.camera.deformable(copy_.camera.backbone(half["images"].flatten(0, 1))))
        point_bev.append(copy_.radar.point_bev(half["radar_points"], half["radar_features"], half["radar_offsets"]))
    cat = lambda key: torch.cat([h[key] for h in halves])  # noqa: E731
    camera_bev = model.camera.view(torch.cat([lv[0] for lv in levels]), cat("intrinsics"), cat("image_transform"),
                                   cat("cam_to_ref"), IMAGE)
    out = model.decode(camera_bev, model.radar.neck(torch.cat(point_bev)))
    (_sample_loss(out, slice(0, 1)) + _sample_loss(out, slice(1, 2))).backward()
    everything = _initial_model()
    everything.camera.backbone(torch.cat([h["images"].flatten(0, 1) for h in halves]))
    return {"logits": out["logits_200"].detach(), "global": _state(model), "per_rank": [_state(m) for m in per_rank],
            "all_backbone": everything.camera.backbone.state_dict()}


def _close(a, b, what, rtol=1e-4):
    torch.testing.assert_close(a, b, rtol=rtol, atol=1e-5, msg=lambda m: f"{what}: {m}")


def test_two_gloo_ranks_equal_one_process_on_the_global_batch(tmp_path, one_thread):
    """--sync-bn bev, 2 ranks x 1 sample: the BEV norms' running statistics (and the outputs
    and gradients) equal one process running the BEV part on the global batch; the image
    backbone's and PTv3's statistics are each rank's own. Under ``all`` the backbone's are global."""
    script = tmp_path / "rank.py"
    script.write_text(RANK_SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT), "CAR1_TEST_DIR": str(Path(__file__).parent)}
    done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2",
                           str(script), str(tmp_path)], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1)]
    ref = _reference()
    kinds = ranks[0]["norm_types"]
    assert {k for k, t in kinds.items() if t == "PointBatchNorm"} and all(
        t == "PointBatchNorm" for k, t in kinds.items() if k.startswith("radar.ptv3."))
    bev_stats = [k for k in ref["global"]["buffers"] if k.endswith(("running_mean", "running_var"))
                 and _under(k.rsplit(".", 1)[0], BEV_PARTS)]
    local_stats = [k for k in ref["global"]["buffers"] if k.endswith(("running_mean", "running_var"))
                   and k.startswith(("camera.backbone.", "radar.ptv3."))]
    assert len(bev_stats) > 60 and len(local_stats) > 60
    for rank, got in enumerate(ranks):
        # logits to 1e-3: the reference runs the LSS depth net on both samples' 12 images at once,
        # each rank on its 6, and oneDNN's kernels round by batch size; after the U-Net's
        # training-mode BatchNorms that is up to 5e-4 at a few cells (measured 2 of 40,000 at
        # 1.1e-4 relative). A missing all-reduce is off by whole percents.
        _close(got["logits"], ref["logits"][rank:rank + 1], f"rank {rank} logits", rtol=1e-3)
        for key in bev_stats:
            _close(got["buffers"][key], ref["global"]["buffers"][key], f"rank {rank} {key}")
        for key in local_stats:
            _close(got["buffers"][key], ref["per_rank"][rank]["buffers"][key], f"rank {rank} {key}")
    # Gradients of tiny in fp32: the two runs' forwards differ by rounding (~1e-6), which flips a
    # few ReLU / hard-swish kinks; measured, every gradient of real size (norm > 1e-3 of the
    # largest) agrees to < 1 % in norm with car1 v1's blocks, and to 2.1 % (the image stem's
    # norm bias, whose gradient sums every pixel's through the LSS lifting) with the authors'
    # blocks: held to 5 %. Biases just before a BatchNorm have gradients that are 0 up to
    # rounding, so they are left out. The exact check of the backward is the fp64 toy below.
    pairs = []
    for rank, got in enumerate(ranks):  # per-rank parts: this rank's own gradient
        pairs += [(grad, ref["per_rank"][rank]["grads"][key], f"rank {rank} grad {key}") for key, grad in got["grads"].items()
                  if key.startswith(("camera.backbone.", "camera.deformable.", "radar.ptv3."))]
    pairs += [(ranks[0]["grads"][key] + ranks[1]["grads"][key], grad, f"grad {key}")  # DDP adds the ranks' gradients
              for key, grad in ref["global"]["grads"].items() if _under(key.rsplit(".", 1)[0], BEV_PARTS)]
    largest = max(float(b.norm()) for _, b, _ in pairs)
    checked = [(a, b, what) for a, b, what in pairs if float(b.norm()) > 1e-3 * largest]
    assert len(checked) > 400
    errors = {what: float((a - b).norm()) / float(b.norm()) for a, b, what in checked}
    worst = max(errors, key=errors.get)
    assert errors[worst] < 0.05, (worst, errors[worst])
    # the fp64 toy: 2 ranks x 2 samples == one process x 4 with nn.BatchNorm2d, to rounding
    toy, (x, w) = _toy(sync=False), _toy_inputs()
    x.requires_grad_()
    (toy(x) * w).sum().backward()
    expect = _state(toy)
    torch.testing.assert_close(torch.cat([r["toy"]["input_grad"] for r in ranks]), x.grad, rtol=1e-9, atol=1e-10)
    for key, grad in expect["grads"].items():
        torch.testing.assert_close(ranks[0]["toy"]["grads"][key] + ranks[1]["toy"]["grads"][key], grad, rtol=1e-9, atol=1e-10)
    for key, value in expect["buffers"].items():
        for got in ranks:
            torch.testing.assert_close(got["toy"]["buffers"][key], value, rtol=1e-9, atol=1e-10)
    # the test can tell: per-rank statistics differ between the ranks and from the global ones
    some_bev, some_local = bev_stats[0], local_stats[0]
    assert not torch.allclose(ref["per_rank"][0]["buffers"][some_bev], ref["global"]["buffers"][some_bev])
    assert not torch.allclose(ranks[0]["buffers"][some_local], ranks[1]["buffers"][some_local])
    # DDP broadcast_buffers=False (the trainer's): rank 0's weights and buffers, those its checkpoints
    # hold, are exactly what broadcasting gives, and the synchronised norm's statistics agree on both
    # ranks; only rank 1's per-rank statistics differ (its own rather than rank 0's, overwritten)
    with_broadcast, without = (ranks[0]["ddp_broadcast_buffers"][flag] for flag in (True, False))
    for key in with_broadcast:
        torch.testing.assert_close(without[key], with_broadcast[key], rtol=0, atol=0, msg=key)
    rank1 = ranks[1]["ddp_broadcast_buffers"][False]
    for key in ("4.running_mean", "4.running_var", "0.weight"):
        torch.testing.assert_close(rank1[key], without[key], rtol=0, atol=0, msg=key)
    assert not torch.allclose(rank1["1.running_mean"], without["1.running_mean"])
    # --sync-bn all: the image backbone's statistics are those of the 12 images of both ranks
    for rank, got in enumerate(ranks):
        for key, value in ref["all_backbone"].items():
            _close(got["all_backbone"][key], value, f"rank {rank} (all) backbone {key}")


def test_sync_bn_option_refuses_unknown_scopes(tmp_path):
    from typer.testing import CliRunner

    from car1_data.errors import Car1InputError
    from car1_model.training.run_folder import RUN_SETTINGS
    from car1_model.training.train import TrainConfig, check_train_options
    from cli.main import app

    result = CliRunner().invoke(app, ["train", "--cache", str(tmp_path), "--out", str(tmp_path / "run"), "--sync-bn", "half"])
    assert result.exit_code == 2 and "--sync-bn half: choose one of bev, all, none" in result.output
    assert not (tmp_path / "run").exists()
    with pytest.raises(Car1InputError, match="--sync-bn half"):
        check_train_options(TrainConfig(cache=str(tmp_path), out=str(tmp_path / "run"), sync_bn="half"))
    assert TrainConfig(cache="c", out="o").sync_bn == "bev" and "sync_bn" in RUN_SETTINGS  # it changes results


def test_a_run_from_before_sync_bn_resumes_and_a_changed_scope_is_refused(tmp_path):
    from car1_data.errors import Car1InputError
    from car1_model.training.run_folder import CHECKPOINT_FORMAT, checkpoint_to_resume

    identity = {"preset": "tiny", "sync_bn": "bev", "seed": 0}
    older = {k: v for k, v in identity.items() if k != "sync_bn"}  # written before --sync-bn existed
    torch.save({"format": CHECKPOINT_FORMAT, "run_identity": older}, tmp_path / "last.pt")
    assert checkpoint_to_resume(tmp_path, "auto", identity)["run_identity"] == older
    torch.save({"format": CHECKPOINT_FORMAT, "run_identity": {**identity, "sync_bn": "none"}}, tmp_path / "last.pt")
    with pytest.raises(Car1InputError, match="sync_bn 'none' there, 'bev' here"):
        checkpoint_to_resume(tmp_path, "auto", identity)
