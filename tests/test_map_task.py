"""The map task (issue 25): heads per task, configs from before the task, the map losses against
hand computations and torchvision, MapIoU against a naive count, and train / resume / eval of a
multitask run on the map layers car1 prepare stores from the synthetic world's map expansion
(tests/conftest.py's train_cache).
"""
from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch

from car1_data.conventions import MAP_CLASSES
from car1_data.errors import Car1InputError
from car1_model.network.car1 import CaR1, build_car1
from car1_model.network.config import LossConfig, config_from_dict, config_to_dict, preset
from car1_model.network.synthetic import synthetic_batch
from car1_model.training.losses import car1_loss, map_loss, task_loss
from car1_model.training.metrics import MAP_THRESHOLDS, MapIoU, distance_band_masks
from car1_model.training.train import TrainConfig, train


# --------------------------------------------------------------------------- network


@pytest.mark.parametrize("task", ["vehicle", "map", "multitask"])
def test_heads_follow_the_task(task):
    torch.manual_seed(0)
    model = build_car1("tiny", mode="radar", task=task).eval()
    with torch.no_grad():
        out = model(synthetic_batch(2, map_layers=True))
    keys = {"vehicle": {"logits_200", "aux_logits"}, "map": {"map_logits", "map_aux_logits"}}
    expect = keys["vehicle"] | keys["map"] if task == "multitask" else keys[task]
    assert set(out) == expect
    if "map_logits" in out:
        assert out["map_logits"].shape == out["map_aux_logits"].shape == (2, len(MAP_CLASSES), 200, 200)
        prior = torch.tensor(model.cfg.head.map_prior_probability)
        for head in (model.map_head.logits, model.map_aux_head.logits):
            torch.testing.assert_close(torch.sigmoid(head[-1].bias), prior)
    names = set(model.state_dict())
    assert any(n.startswith("map_head.") for n in names) == (task != "vehicle")
    assert any(n.startswith(("head.", "aux_head.")) for n in names) == (task != "map")


def test_a_vehicle_model_is_the_one_before_the_task_and_old_configs_read_as_vehicle():
    """The vehicle model's state dict has the keys (and, seeded alike, the values) of the vehicle
    side of a multitask model, which adds only map_head / map_aux_head; a config saved before the
    field (no ``task``) reads as vehicle and loads its weights strictly."""
    torch.manual_seed(1)
    vehicle = build_car1("tiny", mode="radar")
    torch.manual_seed(1)
    both = build_car1("tiny", mode="radar", task="multitask")
    extra = {k for k in both.state_dict() if k not in vehicle.state_dict()}
    assert extra and all(k.startswith(("map_head.", "map_aux_head.")) for k in extra)
    for name, value in vehicle.state_dict().items():
        torch.testing.assert_close(both.state_dict()[name], value, rtol=0, atol=0, msg=name)
    saved = config_to_dict(vehicle.cfg)
    del saved["task"]
    old = config_from_dict(saved)
    assert old.task == "vehicle" and old == vehicle.cfg
    CaR1(old).load_state_dict(vehicle.state_dict(), strict=True)
    assert config_from_dict(config_to_dict(both.cfg)).task == "multitask"
    with pytest.raises(ValueError, match="task"):
        preset("tiny", task="lanes")


def test_docs_parameter_table_matches_count_parameters():
    """docs/model.md's parameters per preset and task, counted on the meta device: the
    multitask model, less its map heads (vehicle) or its vehicle heads (map); the vehicle model
    is the multitask one without its map heads (test above)."""
    import re

    from car1_model.network.car1 import count_parameters
    from car1_model.network.config import PRESETS

    text = (Path(__file__).resolve().parents[1] / "docs" / "model.md").read_text()
    table = {m[1]: [int(v.replace(",", "")) for v in m.groups()[1:]]
             for m in re.finditer(r"^\| `(\w+)` \| ([\d,]+) \| ([\d,]+) \| ([\d,]+) \|$", text, re.M)}
    assert set(table) == set(PRESETS)
    for name, documented in table.items():
        with torch.device("meta"):
            model = build_car1(name, task="multitask")
        total = count_parameters(model)
        vehicle_heads, map_heads = (sum(count_parameters(h) for h in heads) for heads in
                                    ((model.head, model.aux_head), (model.map_head, model.map_aux_head)))
        assert [total - map_heads, total - vehicle_heads, total] == documented, name


# --------------------------------------------------------------------------- losses


def _map_outputs(seed: int, aux: int = 200) -> tuple[dict, dict]:
    gen = torch.Generator().manual_seed(seed)
    batch = synthetic_batch(2, map_layers=True, seed=seed)
    out = {"map_logits": 3 * torch.randn(2, 6, 200, 200, generator=gen),
           "map_aux_logits": 3 * torch.randn(2, 6, aux, aux, generator=gen)}
    return out, batch


@pytest.mark.parametrize("aux", [200, 256])
def test_map_bce_is_the_per_class_mean_averaged_plus_0_4_aux(aux):
    out, batch = _map_outputs(0, aux)

    def by_hand(logits, target):  # per class: mean of -[t log p + (1 - t) log(1 - p)], in float64
        p = torch.sigmoid(logits.double())
        t = target.double()
        per_class = [(-(t[:, c] * p[:, c].log() + (1 - t[:, c]) * (1 - p[:, c]).log())).mean() for c in range(6)]
        return sum(per_class) / 6

    parts = map_loss(out, batch)
    main, extra = by_hand(out["map_logits"], batch["map_200"]), by_hand(out["map_aux_logits"], batch[f"map_{aux}"])
    assert set(parts) == {"map_bce", "map_aux", "map"}
    assert float(parts["map_bce"]) == pytest.approx(float(main), rel=1e-5)
    assert float(parts["map_aux"]) == pytest.approx(float(extra), rel=1e-5)
    assert float(parts["map"]) == pytest.approx(float(main + 0.4 * extra), rel=1e-5)


def test_map_focal_is_torchvisions_per_class_focal_loss_without_alpha_summed():
    from torchvision.ops import sigmoid_focal_loss

    out, batch = _map_outputs(1)
    cfg = LossConfig(map_loss="focal")

    def reference(logits, target):  # BEVFusion: one loss per class, mmdet adds them
        return sum(sigmoid_focal_loss(logits[:, c], target[:, c].float(), alpha=-1, gamma=2, reduction="mean")
                   for c in range(6))

    parts = map_loss(out, batch, cfg)
    main, extra = reference(out["map_logits"], batch["map_200"]), reference(out["map_aux_logits"], batch["map_200"])
    assert set(parts) == {"map_focal", "map_aux", "map"}
    torch.testing.assert_close(parts["map_focal"], main, rtol=1e-5, atol=0)
    torch.testing.assert_close(parts["map_aux"], extra, rtol=1e-5, atol=0)
    torch.testing.assert_close(parts["map"], main + 0.4 * extra, rtol=1e-5, atol=0)


def test_multitask_loss_is_the_vehicle_loss_plus_the_map_loss():
    out, batch = _map_outputs(2)
    gen = torch.Generator().manual_seed(5)
    out.update(logits_200=torch.randn(2, 1, 200, 200, generator=gen), aux_logits=torch.randn(2, 1, 200, 200, generator=gen))
    parts = task_loss(out, batch)
    vehicle, maps = car1_loss(out, batch), map_loss(out, batch)
    assert set(parts) == (set(vehicle) | set(maps))
    torch.testing.assert_close(parts["total"], vehicle["total"] + maps["map"])
    only_map = task_loss({k: out[k] for k in ("map_logits", "map_aux_logits")}, batch)
    torch.testing.assert_close(only_map["total"], maps["map"])
    assert "bce" not in only_map


# --------------------------------------------------------------------------- metric


def naive_map_iou(probs: list[np.ndarray], targets: list[np.ndarray], region: np.ndarray) -> np.ndarray:
    """(classes, thresholds) IoU fractions: BEVFusion's evaluate_map counted cell by class by
    threshold with plain loops over samples (pred = p >= t, every cell of ``region``)."""
    classes, thresholds = probs[0].shape[0], len(MAP_THRESHOLDS)
    tp, fp, fn = (np.zeros((classes, thresholds)) for _ in range(3))
    for prob, target in zip(probs, targets):
        for c in range(classes):
            for k, t in enumerate(MAP_THRESHOLDS):
                pred = prob[c][region] >= np.float32(t)
                truth = target[c][region] > 0
                tp[c, k] += np.sum(pred & truth)
                fp[c, k] += np.sum(pred & ~truth)
                fn[c, k] += np.sum(~pred & truth)
    return tp / (tp + fp + fn + 1e-7)


def test_map_iou_equals_a_naive_count_and_merges_like_one_pass():
    gen = torch.Generator().manual_seed(3)
    logits = [torch.randn(2, 6, 200, 200, generator=gen) * 2 for _ in range(2)]
    targets = [synthetic_batch(2, map_layers=True, seed=s)["map_200"] for s in (4, 5)]
    targets[1][:, 3] = 0  # an empty class: 0 (BEVFusion's epsilon), not nan
    whole = MapIoU()
    halves = [MapIoU(), MapIoU()]
    for k, (lg, tg) in enumerate(zip(logits, targets)):
        whole.update(lg, tg)
        halves[k].update(lg, tg)
    halves[0].merge_counts(halves[1].counts())
    np.testing.assert_array_equal(halves[0].counts(), whole.counts())
    probs = [p.numpy() for lg in logits for p in torch.sigmoid(lg)]
    truths = [t.numpy() for tg in targets for t in tg]
    everything = np.ones((200, 200), dtype=bool)
    naive = 100 * naive_map_iou(probs, truths, everything)
    results = whole.results()
    got = np.array([[results["map_iou"][name][f"{t:.2f}"] for t in MAP_THRESHOLDS] for name in MAP_CLASSES])
    np.testing.assert_allclose(got, naive, rtol=1e-12)
    assert results["mIoU@0.5"] == pytest.approx(naive[:, MAP_THRESHOLDS.index(0.5)].mean(), rel=1e-12)
    assert results["mIoU@max"] == pytest.approx(naive.max(axis=1).mean(), rel=1e-12)
    assert results["map_best_threshold"] == {n: MAP_THRESHOLDS[int(np.argmax(naive[c]))] for c, n in enumerate(MAP_CLASSES)}
    assert results["map_thresholds"] == [0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65]
    for band, mask in distance_band_masks().items():
        in_band = 100 * naive_map_iou(probs, truths, mask.numpy())
        shown = results["map_iou_by_distance"][band]
        np.testing.assert_allclose([shown["iou@0.5"][n] for n in MAP_CLASSES], in_band[:, 3], rtol=1e-12)
        best = [MAP_THRESHOLDS.index(results["map_best_threshold"][n]) for n in MAP_CLASSES]
        assert shown["mIoU@max"] == pytest.approx(np.mean([in_band[c, best[c]] for c in range(6)]), rel=1e-12)


# --------------------------------------------------------------------------- training and eval


def _config(cache: Path, out: Path, **kw) -> TrainConfig:
    base = dict(cache=str(cache), out=str(out), preset="tiny", mode="radar", task="multitask", epochs=1, batch_size=1,
                effective_batch=1, workers=0, limit_train=2, limit_val=2, input_scale=0.2, progress=False, seed=3,
                checkpoint_every=0.0)
    base.update(kw)
    return TrainConfig(**base)


def _cli(cache: Path, out: Path) -> list[str]:
    """``_config``'s run as a car1 train command line."""
    args = {"--cache": cache, "--out": out, "--preset": "tiny", "--mode": "radar", "--task": "multitask", "--epochs": 1,
            "--batch-size": 1, "--effective-batch": 1, "--workers": 0, "--limit-train": 3, "--limit-val": 2,
            "--input-scale": 0.2, "--seed": 3, "--checkpoint-every": 0}
    return [sys.executable, "-m", "cli", "train", *[str(x) for kv in args.items() for x in kv]]


def test_multitask_trains_resumes_exactly_after_kill_9_and_evaluates(train_cache, tmp_path, one_thread):
    """Three steps of --task multitask: map parts in every train row, both figures in the val row,
    best.pt by vehicle IoU; the same run killed (kill -9) after step 2 and run again continues
    from its last.pt and ends with the weights and rows of the uninterrupted run, bit for bit;
    car1 eval then scores both tasks."""
    from car1_model.training.evaluate import evaluate, format_table
    from tests import faults
    from tests.test_train_faults import ROOT as REPO, TIMEOUT, kill_9_at_step

    straight = train(_config(train_cache, tmp_path / "straight", limit_train=3))
    assert straight["step"] == 3 and straight["best_by"] == "vehicle"
    rows = [json.loads(line) for line in (tmp_path / "straight" / "metrics.jsonl").read_text().splitlines()]
    steps, vals = [r for r in rows if r["kind"] == "train"], [r for r in rows if r["kind"] == "val"]
    assert all({"bce", "dice", "aux_bce", "map_bce", "map_aux", "map", "total"} <= set(r) for r in steps)
    assert all(r["total"] == pytest.approx(r["bce"] + r["dice"] + 0.4 * r["aux_bce"] + r["map"], rel=1e-5) for r in steps)
    assert vals and {"vehicle", "mIoU@0.5", "mIoU@max", "map_iou@0.5/divider"} <= set(vals[-1])
    written = json.loads((tmp_path / "straight" / "config.json").read_text())
    assert (written["task"], written["map_labels"], written["map_loss"]) == ("multitask", "bevfusion", "bce")
    assert written["run_identity"]["task"] == "multitask" and written["model"]["task"] == "multitask"

    run = tmp_path / "resumed"
    env = faults.subprocess_env(tmp_path, REPO, {})
    kill_9_at_step(_cli(train_cache, run), env, run, 2)
    done = subprocess.run(_cli(train_cache, run), env=env, capture_output=True, text=True, timeout=TIMEOUT)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "resuming" in done.stdout and "task multitask (bevfusion map labels, bce map loss)" in done.stdout
    a = torch.load(tmp_path / "straight" / "last.pt", map_location="cpu", weights_only=True)["model"]
    b = torch.load(run / "last.pt", map_location="cpu", weights_only=True)["model"]
    assert a.keys() == b.keys() and any(k.startswith("map_head.") for k in a)
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)
    again = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["map"] for r in again if r["kind"] == "train"] == [r["map"] for r in steps]
    with pytest.raises(Car1InputError, match="task 'multitask' there, 'map' here"):
        train(_config(train_cache, run, task="map", limit_train=3))
    with pytest.raises(Car1InputError, match="map_labels 'bevfusion' there, 'exact' here"):
        train(_config(train_cache, run, map_labels="exact", limit_train=3))

    results = evaluate(tmp_path / "straight" / "best.pt", train_cache / "val.zarr", workers=0, limit=2, progress=False,
                       gallery=tmp_path / "eval.png", gallery_count=2)
    assert {"iou", "map_iou", "mIoU@0.5", "mIoU@max", "map_best_threshold", "map_iou_by_distance", "map_thresholds",
            "map_counts", "map_labels", "map_gallery"} <= set(results)
    assert results["map_labels"] == "bevfusion" and set(results["map_iou"]) == set(MAP_CLASSES)
    assert set(results["map_iou_by_distance"]) == {"0-20m", "20-35m", "35-50m"}
    assert Path(results["map_gallery"]).stat().st_size > 0 and Path(results["gallery"]).is_file()
    counts = results["map_counts"]["drivable_area"]["0.50"]
    assert results["map_iou"]["drivable_area"]["0.50"] == pytest.approx(
        100 * counts["tp"] / (counts["tp"] + counts["fp"] + counts["fn"] + 1e-7))
    table = format_table(results)
    assert "mean (mIoU)" in table and "chosen on this split itself" in table and "vehicle (" in table
    from typer.testing import CliRunner

    from cli.main import app

    ran = CliRunner().invoke(app, ["eval", "--cache", str(train_cache / "val.zarr"), "--checkpoint",
                                   str(tmp_path / "straight" / "best.pt"), "--out", str(tmp_path / "cli.json"),
                                   "--workers", "0", "--limit", "1", "--map-labels", "exact"])
    assert ran.exit_code == 0, ran.output
    written = json.loads((tmp_path / "cli.json").read_text())
    assert written["map_labels"] == "exact" and written["map_thresholds"] == [0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65]
    assert "mean (mIoU)" in ran.output and (tmp_path / "cli_map.png").is_file() and "map gallery:" in ran.output


def test_map_run_keeps_best_by_miou_and_a_vehicle_checkpoint_refuses_map_labels(train_cache, tmp_path, one_thread):
    from car1_model.training.evaluate import evaluate, format_table

    result = train(_config(train_cache, tmp_path / "map", task="map", map_loss="focal", max_steps=1))
    assert result["best_by"] == "mIoU@0.5"
    checkpoint = torch.load(tmp_path / "map" / "best.pt", map_location="cpu", weights_only=True)
    assert checkpoint["best_iou"] == pytest.approx(
        [json.loads(r) for r in (tmp_path / "map" / "metrics.jsonl").read_text().splitlines()][-1]["mIoU@0.5"])
    assert checkpoint["config"]["loss"]["map_loss"] == "focal" and checkpoint["run_identity"]["map_loss"] == "focal"
    results = evaluate(tmp_path / "map" / "best.pt", train_cache / "val.zarr", workers=0, limit=1, progress=False,
                       map_labels="exact")
    assert results["map_labels"] == "exact" and "iou" not in results and "mIoU@max" in results
    assert "vehicle" not in format_table(results)

    train(_config(train_cache, tmp_path / "vehicle", task="vehicle", max_steps=1))
    with pytest.raises(Car1InputError, match="no map heads"):
        evaluate(tmp_path / "vehicle" / "last.pt", train_cache / "val.zarr", workers=0, limit=1, progress=False,
                 map_labels="bevfusion")


def test_map_task_refused_on_a_store_without_map_layers_and_map_options_without_a_map_task(train_cache, no_map_cache,
                                                                                          tmp_path):
    """A store prepared with --map off: one line naming the store and the prepare option, nothing
    written. --map-labels / --map-loss need a map task."""
    with pytest.raises(Car1InputError, match=r"train\.zarr: this store has no map layers.*car1 prepare --map on"):
        train(_config(no_map_cache, tmp_path / "run", task="map"))
    assert not (tmp_path / "run").exists()
    from typer.testing import CliRunner

    from cli.main import app

    refused = CliRunner().invoke(app, ["train", "--cache", str(no_map_cache), "--out", str(tmp_path / "cli"), "--preset",
                                       "tiny", "--task", "multitask", "--workers", "0"])
    assert refused.exit_code == 2 and "has no map layers" in refused.output and "car1 prepare --map on" in refused.output
    assert not (tmp_path / "cli").exists()
    for option in ({"map_labels": "exact"}, {"map_loss": "focal"}):
        with pytest.raises(Car1InputError, match="for a map task only"):
            train(_config(train_cache, tmp_path / "run", task="vehicle", **option))
    with pytest.raises(Car1InputError, match="--task lanes"):
        train(_config(train_cache, tmp_path / "run", task="lanes"))
    with pytest.raises(Car1InputError, match="--map-labels devkit"):
        train(_config(train_cache, tmp_path / "run", map_labels="devkit"))


def test_an_old_run_folder_resumes_as_vehicle_and_refuses_a_map_task_by_name(tmp_path):
    from car1_model.training.run_folder import CHECKPOINT_FORMAT, checkpoint_to_resume, run_identity
    from car1_model.training.train import run_settings, sample_recipe

    store = tmp_path / "train.zarr"
    store.mkdir()
    (store / "zarr.json").write_text(json.dumps({"attributes": {"car1": {"options": {"radar_sweeps": 1}}}}))
    cfg = TrainConfig(cache=str(tmp_path), out=str(tmp_path / "run"))
    identity = run_identity(cfg, store, sample_recipe(cfg))
    assert (identity["task"], identity["map_labels"], identity["map_loss"]) == ("vehicle", None, None)
    (tmp_path / "run").mkdir()
    old = {k: v for k, v in identity.items() if k not in ("task", "map_labels", "map_loss")}
    torch.save({"format": CHECKPOINT_FORMAT, "run_identity": old}, tmp_path / "run" / "last.pt")
    checkpoint = checkpoint_to_resume(tmp_path / "run", "auto", identity)
    assert checkpoint is not None and run_settings(cfg, checkpoint).task == "vehicle"
    multitask = TrainConfig(cache=str(tmp_path), out=str(tmp_path / "run"), task="multitask")
    with pytest.raises(Car1InputError, match="task 'vehicle' there, 'multitask' here"):
        checkpoint_to_resume(tmp_path / "run", "auto", run_identity(multitask, store, sample_recipe(multitask)))
    resolved = run_settings(multitask, None)
    assert (resolved.map_labels, resolved.map_loss) == ("bevfusion", "bce")  # a new map run: BEVFusion's labels, the authors' loss
    assert asdict(run_settings(cfg, None))["map_labels"] is None


def test_ddp_validation_adds_every_ranks_map_counts(train_cache, tmp_path, one_thread):
    """2 ranks (gloo) validate 3 samples unevenly (2 + 1): the val row's map and vehicle figures
    are those of one process evaluating the same checkpoint on all 3 (counts are integers, so
    equal exactly)."""
    from car1_model.training.evaluate import evaluate
    from tests import faults
    from tests.test_train_faults import ROOT as REPO, TIMEOUT

    run = tmp_path / "ddp"
    command = [*_cli(train_cache, run), "--nproc-per-node", "2", "--limit-train", "2", "--effective-batch", "2",
               "--limit-val", "3", "--sync-bn", "none"]
    done = subprocess.run(command, env=faults.subprocess_env(tmp_path, REPO, {}),
                          capture_output=True, text=True, timeout=TIMEOUT)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "2 process(es)" in done.stdout
    val = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if '"kind": "val"' in line][-1]
    one = evaluate(run / "last.pt", train_cache / "val.zarr", workers=0, limit=3, progress=False)
    assert one["samples"] == 3
    assert val["mIoU@0.5"] == one["mIoU@0.5"] and val["mIoU@max"] == one["mIoU@max"]
    assert all(val[f"map_iou@0.5/{name}"] == one["map_iou"][name]["0.50"] for name in MAP_CLASSES)
    assert val["vehicle"] == one["iou"]["vehicle"]
