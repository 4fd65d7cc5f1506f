"""Training: DDP equals one process on the same global batch, the device image warp, image weights,
eval. Resume, restarts and faults: test_train_faults.py."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from car1_data.errors import Car1InputError
from car1_model.training.metrics import VehicleIoU, distance_band_masks, trivial_iou
from car1_model.training.train import TrainConfig, lr_factor, train

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cache(train_cache) -> Path:
    return train_cache


def _config(cache: Path, out: Path, **kw) -> TrainConfig:
    base = dict(cache=str(cache), out=str(out), preset="tiny", mode="camera", epochs=2, batch_size=1, effective_batch=2,
                workers=0, limit_train=4, limit_val=2, input_scale=0.2, progress=False, seed=3)
    base.update(kw)
    return TrainConfig(**base)


def _params(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)["model"]


def test_lr_schedule_one_cycle():
    factors = [lr_factor(s, 100, 10) for s in range(100)]
    assert factors[0] == pytest.approx(0.1) and factors[9] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(factors[10:], factors[11:]))  # cosine decay
    assert factors[-1] < 1e-3 and lr_factor(100, 100, 10) == 0.0


def test_device_image_warp_trains_like_the_loader_warp(cache, tmp_path):
    """--image-warp device (the default on CUDA) ships stored images and warps them on the
    training device; one step lands where the loader-warped step does (Adam's first step moves
    each weight by about lr, so a few sign flips of ~0 gradients differ by up to 2 lr)."""
    on_cpu = train(_config(cache, tmp_path / "cpu", epochs=1, max_steps=1, limit_train=2, image_warp="cpu"))
    on_device = train(_config(cache, tmp_path / "device", epochs=1, max_steps=1, limit_train=2, image_warp="device"))
    assert on_cpu["step"] == on_device["step"] == 1
    a, b = _params(tmp_path / "cpu" / "last.pt"), _params(tmp_path / "device" / "last.pt")
    weights = [k for k in a if a[k].is_floating_point() and "running_" not in k]  # BN statistics follow the pixels
    worst = max(float((a[k] - b[k]).abs().max()) for k in weights)
    assert worst <= 2.5 * 3e-4, worst
    with pytest.raises(Car1InputError, match="--image-warp"):
        train(_config(cache, tmp_path / "bad", image_warp="gpu"))
    # loader threads make the very batches of the in-process loader: the same step exactly
    threaded = train(_config(cache, tmp_path / "threads", epochs=1, max_steps=1, limit_train=2, image_warp="device",
                             loader="thread", workers=2))
    assert threaded["step"] == 1
    c = _params(tmp_path / "threads" / "last.pt")
    for name in b:
        torch.testing.assert_close(b[name], c[name], rtol=0, atol=0, msg=name)
    with pytest.raises(Car1InputError, match="--loader"):
        train(_config(cache, tmp_path / "bad", loader="fibers"))


DDP_SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    from car1_model.training.train import TrainConfig, train
    config = TrainConfig(**json.loads(sys.argv[1]))
    result = train(config)
    with open(os.path.join(sys.argv[2], f"rank{result['rank']}.json"), "w") as f:
        json.dump(result, f)
    """
)


def test_ddp_two_processes_equal_one_process_on_the_global_batch(cache, tmp_path):
    """gloo, 2 ranks x batch 1 == 1 process x batch 1 x 2 accumulation: the same samples,
    the same per-sample batch statistics (--sync-bn none; synchronised BatchNorm is
    tested in test_sync_batchnorm.py), gradients averaged the same way."""
    script = tmp_path / "ddp_train.py"
    script.write_text(DDP_SCRIPT)
    report = tmp_path / "reports"
    report.mkdir()
    ddp = _config(cache, tmp_path / "ddp", epochs=1, max_steps=1, limit_train=2, sync_bn="none")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2", str(script),
         json.dumps(ddp.__dict__), str(report)], env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the ranks: a thread count changes float summation order
    try:
        single = train(_config(cache, tmp_path / "single", epochs=1, max_steps=1, limit_train=2))
    finally:
        torch.set_num_threads(threads)
    ranks = [json.loads((report / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert ranks[0]["first_step_tokens"] != ranks[1]["first_step_tokens"]  # ranks see different data
    assert sorted(ranks[0]["first_step_tokens"] + ranks[1]["first_step_tokens"]) == sorted(single["first_step_tokens"])
    a, b = _params(tmp_path / "ddp" / "last.pt"), _params(tmp_path / "single" / "last.pt")
    from car1_model.network.car1 import CaR1
    from car1_model.network.config import preset

    # parameters, not BatchNorm running statistics: DDP keeps rank 0's buffers by design.
    # Adam's first step is lr * g / (|g| + eps): where a gradient is ~0, rounding in the
    # all-reduce can flip its sign, moving that element by up to 2 lr. Everything else agrees.
    names = [n for n, _ in CaR1(preset("tiny", mode="camera")).named_parameters()]
    assert len(names) > 50
    lr = ddp.lr
    total = agree = 0
    for name in names:
        diff = (a[name] - b[name]).abs()
        assert float(diff.max()) <= 2 * lr * 1.001, name
        agree += int((diff <= 1e-6 + 1e-5 * b[name].abs()).sum())
        total += diff.numel()
    assert agree / total > 0.99, agree / total
    # the averaged gradient itself: its norm (logged before clipping) is the same in both runs
    grad_ddp = [json.loads(x) for x in (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()][0]["grad_norm"]
    grad_one = [json.loads(x) for x in (tmp_path / "single" / "metrics.jsonl").read_text().splitlines()][0]["grad_norm"]
    assert grad_ddp == pytest.approx(grad_one, rel=1e-4)
    # only rank 0 wrote: one metrics row per step, no second writer
    rows = [json.loads(line) for line in (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["kind"] == "train"] == [1]
    assert rows[0]["grad_norm"] > 0 and rows[0]["lr"] > 0  # a real step was taken
    assert sorted(p.name for p in (tmp_path / "ddp").iterdir()) == ["best.pt", "config.json", "curves.png", "last.pt", "metrics.jsonl", "tensorboard"]


def test_a_cuda_rank_binds_its_gpu_before_the_process_group(monkeypatch):
    """On CUDA (recorded here, the GPU is not): set_device first, then init_process_group with
    NCCL and device_id, the rank's local GPU; the final barrier names it. On the CPU: gloo, no
    device_id, a plain barrier."""
    import torch.distributed as dist

    from car1_model.training import distributed

    calls = []
    monkeypatch.setattr(torch.cuda, "set_device", lambda device: calls.append(("set_device", device)))
    monkeypatch.setattr(dist, "init_process_group", lambda **kw: calls.append(("init", kw["backend"], kw["device_id"])))
    monkeypatch.setattr(dist, "get_rank", lambda: 3)
    monkeypatch.setattr(dist, "get_world_size", lambda: 4)
    monkeypatch.setattr(dist, "barrier", lambda **kw: calls.append(("barrier", kw)))
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert distributed.init_distributed("cuda", 1.0) == (3, 4, 1)
    distributed.barrier(distributed.rank_device("cuda", 1))
    gpu = torch.device("cuda", 1)
    assert calls == [("set_device", gpu), ("init", "nccl", gpu), ("barrier", {"device_ids": [1]})]
    calls.clear()
    assert distributed.init_distributed("cpu", 1.0) == (3, 4, 1)
    distributed.barrier(distributed.rank_device("cpu", 1))
    assert calls == [("init", "gloo", None), ("barrier", {})]


def test_vehicle_iou_protocols_by_hand():
    metric = VehicleIoU()
    logits = torch.full((1, 1, 200, 200), -5.0)
    target = torch.zeros(1, 1, 200, 200)
    valid = torch.ones(1, 1, 200, 200)
    target[0, 0, 100:110, 100:110] = 1  # 100 vehicle cells near the ego (x, y in [0, 5))
    logits[0, 0, 100:105, 100:110] = 5  # predicts half of them
    logits[0, 0, 10:12, 10:15] = 5  # and 10 cells far away (x, y ~ -44 m)
    valid[0, 0, 150:152, 150:155] = 0  # 10 ignored (visibility-1) cells
    logits[0, 0, 150:152, 150:155] = 5  # predictions there do not count in "vehicle"
    metric.update(logits, target, valid, [["night"]])
    r = metric.results()
    assert r["vehicle"] == pytest.approx(100 * 50 / 110)
    assert r["vehicle_all"] == pytest.approx(100 * 60 / 120)  # ignored cells are vehicles here
    assert r["vehicle@0-20m"] == pytest.approx(100 * 50 / 100)
    assert r["vehicle@35-50m"] == pytest.approx(0.0)
    assert r["vehicle@night"] == r["vehicle"] and "vehicle@day" not in r
    bands = distance_band_masks()
    assert sum(int(m.sum()) for m in bands.values()) == 200 * 200
    t = target[:, 0].numpy()
    assert trivial_iou(t, valid[:, 0].numpy(), np.zeros((200, 200))) == 0.0


def test_labels_option_is_part_of_the_run_identity(tmp_path):
    """--labels: a new run defaults to bevradar; a resumed run keeps its own when --labels is not
    given and refuses another; a run folder from before the option resumes as exact."""
    from car1_model.training.run_folder import CHECKPOINT_FORMAT, checkpoint_to_resume
    from car1_model.training.train import run_label_protocol

    def folder(name: str, identity: dict) -> Path:
        (tmp_path / name).mkdir()
        torch.save({"format": CHECKPOINT_FORMAT, "run_identity": identity}, tmp_path / name / "last.pt")
        return tmp_path / name

    old = folder("old", {"preset": "tiny", "seed": 0})  # written before --labels existed
    assert run_label_protocol(None, checkpoint_to_resume(old, "auto", {"preset": "tiny", "label_protocol": None})) == "exact"
    assert checkpoint_to_resume(old, "auto", {"preset": "tiny", "label_protocol": "exact"}) is not None
    with pytest.raises(Car1InputError, match="label_protocol 'exact' there, 'bevradar' here"):
        checkpoint_to_resume(old, "auto", {"preset": "tiny", "label_protocol": "bevradar"})
    new = folder("new", {"preset": "tiny", "label_protocol": "simplebev"})
    assert run_label_protocol(None, checkpoint_to_resume(new, "auto", {"preset": "tiny", "label_protocol": None})) == "simplebev"
    with pytest.raises(Car1InputError, match="label_protocol 'simplebev' there, 'exact' here"):
        checkpoint_to_resume(new, "auto", {"preset": "tiny", "label_protocol": "exact"})
    assert run_label_protocol(None, None) == "bevradar" and run_label_protocol("exact", None) == "exact"


def test_eval_command_and_bad_input(cache, tmp_path, monkeypatch):
    import shutil

    import zarr
    from typer.testing import CliRunner

    import car1_model.training.train as train_module
    from cli.main import app

    seen = []  # what the loss was given: its ignored cells are SimpleBEV's (every visibility-1 box cell)
    loss = train_module.car1_loss
    monkeypatch.setattr(train_module, "car1_loss", lambda out, batch, *a: seen.append(
        (float((1 - batch["valid_200"]).sum()), float((batch["target_200"] * (1 - batch["valid_200"])).sum()))) or loss(out, batch, *a))
    train(_config(cache, tmp_path / "run", epochs=1, max_steps=1, mode="fusion", label_protocol="simplebev"))
    assert seen and sum(ignored for ignored, _ in seen) > 0 and all(both == 0 for _, both in seen)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["label_protocol"] == "simplebev"
    checkpoint = tmp_path / "run" / "best.pt"
    runner = CliRunner()

    def car1(*args):
        return runner.invoke(app, [str(a) for a in args])

    ok = car1("eval", "--cache", cache / "val.zarr", "--checkpoint", checkpoint, "--out", tmp_path / "eval.json", "--workers", 0)
    assert ok.exit_code == 0, ok.output
    results = json.loads((tmp_path / "eval.json").read_text())
    assert results["samples"] == 6 and {"vehicle", "vehicle_all", "vehicle@0-20m"} <= set(results["iou"])
    for name, sums in results["counts"].items():
        assert 0 <= sums["intersection"] <= sums["union"], name
    assert "IoU on 6 samples" in ok.output and (tmp_path / "eval.png").stat().st_size > 10_000
    # every protocol in one pass; iou is the run's own (simplebev), --labels picks another
    by_protocol = results["iou_protocols"]
    assert set(by_protocol) == {"exact", "simplebev", "bevradar"} and results["label_protocol"] == "simplebev"
    assert results["iou"]["vehicle"] == pytest.approx(by_protocol["simplebev"]["vis40"])
    assert results["iou"]["vehicle_all"] == pytest.approx(by_protocol["simplebev"]["all"])
    assert "simplebev (iou above)" in ok.output and "bevradar" in ok.output
    other = car1("eval", "--cache", cache / "val.zarr", "--checkpoint", checkpoint, "--out", tmp_path / "bevradar.json",
                 "--workers", 0, "--labels", "bevradar", "--skip-scene-start", 2)
    assert other.exit_code == 0, other.output
    other = json.loads((tmp_path / "bevradar.json").read_text())
    assert other["samples"] == 4 and other["iou"]["vehicle"] == pytest.approx(other["iou_protocols"]["bevradar"]["all"])
    dropped = car1("eval", "--cache", cache / "val.zarr", "--checkpoint", checkpoint, "--drop", "camera",
                   "--out", tmp_path / "drop.json", "--workers", 0)
    assert dropped.exit_code == 0 and json.loads((tmp_path / "drop.json").read_text())["drop"] == "camera"

    def fails(message, *args):
        result = car1(*args)
        assert result.exit_code == 2, result.output
        assert message in result.output, result.output

    fails("a tiny checkpoint, not full", "eval", "--cache", cache / "val.zarr", "--checkpoint", checkpoint, "--preset", "full")
    fails("--drop sideways: choose camera or radar", "eval", "--cache", cache / "val.zarr", "--checkpoint", checkpoint,
          "--drop", "sideways")
    fails("not a zarr store", "eval", "--cache", tmp_path / "nowhere.zarr", "--checkpoint", checkpoint)
    fails("--checkpoint", "eval", "--cache", cache / "val.zarr", "--checkpoint", tmp_path / "missing.pt")
    torch.save({"weights": 1}, tmp_path / "foreign.pt")
    fails("not a car1 checkpoint", "eval", "--cache", cache / "val.zarr", "--checkpoint", tmp_path / "foreign.pt")
    # a store prepared with other grids, and an incomplete one
    other = tmp_path / "other.zarr"
    shutil.copytree(cache / "val.zarr", other)
    group = zarr.open_group(str(other), mode="r+")
    meta = dict(group.attrs["car1"])
    meta["grids"] = {**meta["grids"], "200": {**meta["grids"]["200"], "resolution": 0.25}}
    group.attrs["car1"] = meta
    fails("prepared with BEV grid", "eval", "--cache", other, "--checkpoint", checkpoint)
    group.attrs["car1"] = {**meta, "complete": False}
    fails("store is incomplete", "eval", "--cache", other, "--checkpoint", checkpoint)
    # today's last.pt (read as data only) reaches the identity check of resume
    fails("holds a run already", "train", "--cache", cache, "--out", tmp_path / "run", "--preset", "tiny")
    # a planted pickle that would run a command when opened: refused, for eval and for resume, and it never ran
    marker = tmp_path / "planted-code-ran"
    planted = tmp_path / "planted" / "last.pt"
    planted.parent.mkdir()
    torch.save({**torch.load(checkpoint, weights_only=True), "extra": _RunsACommand(f"touch {marker}")}, planted)
    for args in (("eval", "--cache", cache / "val.zarr", "--checkpoint", planted),
                 ("train", "--cache", cache, "--out", planted.parent, "--preset", "tiny")):
        result = car1(*args)
        assert result.exit_code == 2 and not marker.exists(), result.output
        lines = [line for line in result.output.splitlines() if line.strip()]
        assert len(lines) == 1 and f"{planted}: holds a pickled posix.system" in lines[0], result.output
    # car1's own format with a numpy RNG state in it (what weights_only cannot open): one clear line
    old_style = tmp_path / "numpy_rng.pt"
    torch.save({**torch.load(checkpoint, weights_only=True), "numpy_rng": np.random.get_state()}, old_style)
    fails(f"{old_style}: holds a pickled numpy", "eval", "--cache", cache / "val.zarr", "--checkpoint", old_style)
    fails("--mode both: choose one of", "train", "--cache", cache, "--out", tmp_path / "new", "--mode", "both")
    fails("--compile-backend nope: not a torch.compile backend here", "train", "--cache", cache, "--out", tmp_path / "new", "--compile",
          "--compile-backend", "nope")
    fails("--count-cuda-syncs -1: a number of steps", "train", "--cache", cache, "--out", tmp_path / "new",
          "--count-cuda-syncs", "-1")
    fails("--labels lss: choose one of exact, simplebev, bevradar", "train", "--cache", cache, "--out", tmp_path / "new",
          "--labels", "lss")
    fails("--labels lss: choose one of exact, simplebev, bevradar", "eval", "--cache", cache / "val.zarr",
          "--checkpoint", checkpoint, "--labels", "lss")
    fails("--skip-scene-start -1: must be 0 or more", "eval", "--cache", cache / "val.zarr", "--checkpoint", checkpoint,
          "--skip-scene-start", -1)


class _RunsACommand:
    """Pickles as a call of os.system: what a planted checkpoint would do when unpickled."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


def test_checkpoints_hold_tensors_and_plain_values_only(tmp_path):
    """What the trainer saves goes through plain_checkpoint: numpy values become tensors and
    Python numbers, any other object is refused before the file is written."""
    from car1_model.training.checkpoints import plain_checkpoint, read_checkpoint
    from car1_model.training.run_folder import save_atomically

    state = np.random.RandomState(3).get_state()  # ('MT19937', uint32 array, pos, has_gauss, cached)
    payload = {"best_iou": np.float64(12.5), "rng": state, "where": tmp_path, "steps": [np.int64(3), 4]}
    save_atomically(payload, tmp_path / "last.pt")
    back = read_checkpoint(tmp_path / "last.pt")
    assert back["best_iou"] == 12.5 and type(back["best_iou"]) is float and back["steps"] == [3, 4]
    assert back["where"] == str(tmp_path) and back["rng"][0] == "MT19937" and back["rng"][2:] == state[2:]
    assert torch.equal(back["rng"][1], torch.from_numpy(state[1]))
    restored = np.random.RandomState()
    restored.set_state((back["rng"][0], back["rng"][1].numpy(), *back["rng"][2:]))
    assert restored.randint(1 << 30) == np.random.RandomState(3).randint(1 << 30)
    with pytest.raises(TypeError, match=r"checkpoint\['extra'\]: a .*_RunsACommand is neither"):
        save_atomically({"extra": _RunsACommand("true")}, tmp_path / "other.pt")
    assert not (tmp_path / "other.pt").exists()
    assert plain_checkpoint({"a": (1, "x", None)}) == {"a": (1, "x", None)}


def test_image_weights_auto_offline_refused_before_anything_is_written(cache, tmp_path, monkeypatch):
    """The full preset's default (--image-weights auto: timm's ImageNet weights) on a machine
    that is offline and has no cached copy: one line saying how to get them, exit 2, no run folder."""
    from typer.testing import CliRunner

    from cli.main import app

    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-hub-cache"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["train", "--cache", str(cache), "--out", str(out), "--preset", "full"])
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "efficientvit_l2.r384_in1k" in lines[0], result.output
    assert "hf download timm/efficientvit_l2.r384_in1k" in lines[0] and "--image-weights none" in lines[0]
    assert not out.exists()


def test_run_records_the_image_weights_it_started_from(cache, tmp_path, one_thread):
    import hashlib

    import timm

    torch.manual_seed(11)
    weights = tmp_path / "b0.pth"
    torch.save(timm.create_model("efficientvit_b0").state_dict(), weights)
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()
    run = tmp_path / "run"
    train(_config(cache, run, epochs=1, max_steps=1, limit_train=2, image_weights=str(weights)))
    used = json.loads((run / "config.json").read_text())["image_weights_used"]
    assert used["source"] == "file" and used["sha256"] == digest and used["path"] == str(weights.resolve())
    checkpoint = torch.load(run / "last.pt", map_location="cpu", weights_only=True)
    assert checkpoint["image_weights"] == used
    train(_config(cache, tmp_path / "default", epochs=1, max_steps=1, limit_train=2))  # tiny + auto: random init
    assert json.loads((tmp_path / "default" / "config.json").read_text())["image_weights_used"]["source"] == "none"


def test_run_identity_records_the_recipe_and_refuses_another_by_name(tmp_path):
    """run_identity: every field of the augmentation configs, the store's content options, the
    task; resuming with one of them different is refused naming it; a folder from before them
    resumes (flips on: the value it was trained with)."""
    from dataclasses import fields

    from car1_data.training.augment import BevAugConfig, ImageAugConfig
    from car1_model.training.run_folder import CHECKPOINT_FORMAT, RECIPE_CONSTANTS, RUN_SETTINGS, checkpoint_to_resume, run_identity
    from car1_model.training.train import run_setting, sample_recipe

    store = tmp_path / "train.zarr"
    store.mkdir()
    options = {"radar_sweeps": 7, "radar_min_distance": 1.0, "object_motion_compensation": True}
    (store / "zarr.json").write_text(json.dumps({"attributes": {"car1": {"options": options}}}))
    cfg = TrainConfig(cache=str(tmp_path), out=str(tmp_path / "run"), input_scale=0.4, bev_flip=False)
    identity = run_identity(cfg, store, sample_recipe(cfg))
    assert identity["task"] == "vehicle" and identity["bev_flip"] is False
    assert identity["modality_dropout"] == identity["sweep_dropout"] == 0.0  # the authors' recipe
    assert not set(RECIPE_CONSTANTS) & set(RUN_SETTINGS)  # an option that varies one takes its place
    assert {k for k in identity if k.startswith("image_aug.")} == {f"image_aug.{f.name}" for f in fields(ImageAugConfig)}
    assert {k for k in identity if k.startswith("bev_aug.")} == {f"bev_aug.{f.name}" for f in fields(BevAugConfig)}
    assert identity["bev_aug.flip_x_probability"] == identity["bev_aug.flip_y_probability"] == 0.0
    assert identity["image_aug.final_size"] == [320, 128]  # 0.4 of 800x320, multiples of 32
    assert (identity["store.radar_min_distance"], identity["store.radar_time_base"]) == (1.0, "lidar")  # a store from before the option
    flips = run_identity(replace(cfg, bev_flip=True), store, sample_recipe(replace(cfg, bev_flip=True)))
    assert flips["bev_aug.flip_x_probability"] == 0.5
    unknown = run_identity(replace(cfg, bev_flip=None), store, sample_recipe(replace(cfg, bev_flip=None)))
    assert unknown["bev_flip"] is None and not any(k.startswith("bev_aug.") for k in unknown)  # follows the run

    def folder(name: str, stored: dict) -> Path:
        (tmp_path / name).mkdir()
        torch.save({"format": CHECKPOINT_FORMAT, "run_identity": stored}, tmp_path / name / "last.pt")
        return tmp_path / name

    run = folder("new", identity)
    assert checkpoint_to_resume(run, "auto", identity) is not None and checkpoint_to_resume(run, "auto", unknown) is not None
    with pytest.raises(Car1InputError, match=r"bev_flip False there, True here; .*bev_aug.flip_x_probability 0.0 there, 0.5 here"):
        checkpoint_to_resume(run, "auto", flips)
    for name, value in (("image_aug.rotation_degrees", 0.0), ("store.radar_min_distance", 0.0),
                        ("store.radar_time_base", "radar"), ("task", "map")):
        with pytest.raises(Car1InputError, match=f"{name} {identity[name]!r} there, {value!r} here"):
            checkpoint_to_resume(run, "auto", {**identity, name: value})
    old = folder("old", {k: v for k, v in identity.items()  # written before issue 27
                         if k not in ("bev_flip", "modality_dropout", "sweep_dropout", *RECIPE_CONSTANTS) and not k.startswith(("image_aug.", "bev_aug.", "store."))})
    assert run_setting("bev_flip", None, checkpoint_to_resume(old, "auto", unknown)) is True
    assert checkpoint_to_resume(old, "auto", flips) is not None
    with pytest.raises(Car1InputError, match="bev_flip True there, False here"):
        checkpoint_to_resume(old, "auto", identity)
    assert run_setting("bev_flip", None, None) is False  # a new run: the authors' recipe


def test_config_json_says_how_the_run_was_trained_and_an_old_folder_resumes_as_it_was(cache, tmp_path, one_thread):
    """End to end: config.json and the checkpoint hold the same identity (flips off, every
    augmentation field, the store's options) and the network's config (PTv3 BN 1e-3 / 0.01);
    --bev-flip on that folder is refused by name before anything is written; the same folder
    made to look older (no new fields) resumes with flips on and torch's BatchNorm settings."""
    run = tmp_path / "run"
    train(_config(cache, run, mode="radar", max_steps=1, limit_train=2))
    written = json.loads((run / "config.json").read_text())
    checkpoint = torch.load(run / "last.pt", map_location="cpu", weights_only=True)
    assert written["run_identity"] == json.loads(json.dumps(checkpoint["run_identity"]))
    assert written["bev_flip"] is False and written["run_identity"]["bev_aug.flip_y_probability"] == 0.0
    assert written["run_identity"]["store.radar_sweeps"] == 1 and written["run_identity"]["label_protocol"] == "bevradar"
    assert (written["model"]["ptv3"]["bn_eps"], written["model"]["ptv3"]["bn_momentum"]) == (1e-3, 0.01)
    before = (run / "last.pt").read_bytes()
    with pytest.raises(Car1InputError, match="bev_flip False there, True here"):
        train(_config(cache, run, mode="radar", max_steps=2, limit_train=2, bev_flip=True))
    assert (run / "last.pt").read_bytes() == before

    checkpoint["run_identity"] = {k: v for k, v in checkpoint["run_identity"].items()
                                  if k not in ("bev_flip", "task", "modality_dropout", "sweep_dropout")
                                  and not k.startswith(("image_aug.", "bev_aug.", "store."))}
    for name in ("bn_eps", "bn_momentum"):
        del checkpoint["config"]["ptv3"][name]
    torch.save(checkpoint, run / "last.pt")
    result = train(_config(cache, run, mode="radar", max_steps=2, limit_train=2))
    assert result["step"] == 2
    resumed = json.loads((run / "config.json").read_text())
    assert resumed["bev_flip"] is True and resumed["run_identity"]["bev_aug.flip_x_probability"] == 0.5
    assert (resumed["model"]["ptv3"]["bn_eps"], resumed["model"]["ptv3"]["bn_momentum"]) == (1e-5, 0.1)
