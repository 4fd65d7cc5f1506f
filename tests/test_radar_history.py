"""Radar history: each radar's newest K sweeps (against a selection by sweep time), the history
bins and ``iou_by_radar_history`` of car1 eval, and ``car1 train --sweep-dropout`` (its own
generator stream, the run identity, kill -9 resume) on stores with real per-sweep structure."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from car1_data.conventions import CAMERA_ORDER, RADAR_POINT_COLUMNS
from car1_data.errors import Car1InputError
from car1_data.training import radar_history
from car1_data.training.dataset import Car1Dataset

SWEEPS = 7
SAMPLES = 6
SHORT_ROW = 2  # in both stores this sample's 4th sweep (index 3) is missing on every radar: history 3
DT, SENSOR = RADAR_POINT_COLUMNS.index("dt"), RADAR_POINT_COLUMNS.index("sensor")


@pytest.fixture(scope="module")
def history_cache(synth_world, tmp_path_factory) -> Path:
    """train.zarr (scene-5001) and val.zarr (scene-5002) of ``synth_world``, 6 samples each, 7
    sweeps per radar (``--missing-sweeps skip``) from a dataroot whose sweep files of index 3 of
    sample SHORT_ROW are gone: row 0 holds 1 sweep (a scene's first key frame), SHORT_ROW 3, the rest 7."""
    from car1_data.nuscenes.index import build_index
    from car1_data.store.prepare import PrepareOptions, prepare

    tmp = tmp_path_factory.mktemp("history")
    src, root = Path(synth_world.dataroot), tmp / "root"
    root.mkdir()
    for name in ("maps", "samples", synth_world.version):
        os.symlink(src / name, root / name)
    holes = set()
    for split in ("train", "val"):
        samples = build_index(src, synth_world.version, split, radar_sweeps=SWEEPS).samples
        holes |= {name.decode() for name in samples.radar_filename[SHORT_ROW, :, 3]}
    for folder in (src / "sweeps").iterdir():
        (root / "sweeps" / folder.name).mkdir(parents=True)
        for f in folder.iterdir():
            if f"sweeps/{folder.name}/{f.name}" not in holes:
                os.symlink(f, root / "sweeps" / folder.name / f.name)
    out = tmp / "cache"
    for split in ("train", "val"):
        prepare(PrepareOptions(dataroot=str(root), version=synth_world.version, split=split, out=str(out),
                               radar_sweeps=SWEEPS, missing_sweeps="skip", limit=SAMPLES, workers=1, progress=False))
    return out


def _naive_newest(points: np.ndarray, k: int) -> np.ndarray:
    """Each radar's rows of its k most recent sweep times (smallest dt = t_ref - t_sweep)."""
    keep = np.zeros(len(points), dtype=bool)
    for sensor in np.unique(points[:, SENSOR]):
        rows = points[:, SENSOR] == sensor
        newest = np.sort(np.unique(points[rows, DT]))[:k]
        keep |= rows & np.isin(points[:, DT], newest)
    return points[keep]


def test_the_stores_hold_the_histories_they_were_made_with(history_cache):
    """sample_histories (from radar/sweeps) against the sweeps the points themselves hold."""
    for split in ("train", "val"):
        store = history_cache / f"{split}.zarr"
        histories = radar_history.sample_histories(store)
        every = Car1Dataset(store, radar_filter="none")
        from_points = [max(len(np.unique(p[p[:, SENSOR] == s, DT])) for s in np.unique(p[:, SENSOR]))
                       for p in (every.radar(int(row), None)[0] for row in every.rows)]
        assert [histories[every.token(i)] for i in range(len(every))] == from_points == [1, 7, 3, 7, 7, 7]
        assert list(radar_history.sample_histories(store, cap=2).values()) == [1, 2, 2, 2, 2, 2]


def test_newest_k_sweeps_equal_a_selection_by_sweep_time(history_cache):
    store = history_cache / "val.zarr"
    every = Car1Dataset(store, radar_filter="none")
    for k in range(1, SWEEPS + 1):
        capped = Car1Dataset(store, radar_filter="none", radar_sweeps=k)
        for row in every.rows:
            points, features = capped.radar(int(row), None)
            expected = _naive_newest(every.radar(int(row), None)[0], k)
            np.testing.assert_array_equal(points, expected)
            assert len(features) == len(points)
    full, one = every.radar(int(every.rows[1]), None)[0], Car1Dataset(store, radar_sweeps=1).radar(int(every.rows[1]), None)[0]
    assert 0 < len(one) < len(full) / 3  # a real cut: 7 sweeps against 1
    with pytest.raises(Car1InputError, match=r"--radar-sweeps 8: .* holds 7 sweeps per radar; choose 1..7"):
        Car1Dataset(store, radar_sweeps=8)


def test_history_bins():
    assert radar_history.history_bins(7) == ("1", "2-6", "7")
    assert radar_history.history_bins(3) == ("1", "2", "3")
    assert radar_history.history_bins(2) == ("1", "2") and radar_history.history_bins(1) == ("1",)
    assert [radar_history.history_bin(h, 7) for h in range(1, 8)] == ["1"] + ["2-6"] * 5 + ["7"]
    assert [radar_history.history_bin(h, 3) for h in (1, 2, 3)] == ["1", "2", "3"]


def test_sweep_dropout_leaves_the_augmentation_stream_alone(history_cache):
    """P = 0 gives exactly the samples drawn from the (seed, epoch, index) generator as before the
    option (BEV, then cameras; radar whole); P = 0.5 the same images, transforms and labels, the
    radar cut to its newest k sweeps, k from the dropout's own stream."""
    from car1_data.training.augment import (BevAugConfig, ImageAugConfig, bev_transform, sample_bev_augmentation,
                                            sample_image_augmentation)

    store = history_cache / "train.zarr"
    kw = dict(augment=True, seed=5, image_dtype="uint8", radar_filter="none", max_radar_points=600)
    plain, none, half = Car1Dataset(store, **kw), Car1Dataset(store, **kw, sweep_dropout=0.0), Car1Dataset(store, **kw, sweep_dropout=0.5)
    cut = 0
    for epoch in (0, 1):
        for index in range(SAMPLES):
            rng = np.random.default_rng([5, epoch, index])  # the augmentation's generator, drawn by hand
            M = bev_transform(sample_bev_augmentation(rng, BevAugConfig()))
            params = [sample_image_augmentation(rng, ImageAugConfig()) for _ in CAMERA_ORDER]
            expected = plain.load(index, M, params, rng)
            k = radar_history.sweep_dropout_keep(5, epoch, index, 0.5, SWEEPS)
            for got in (plain[epoch, index], none[epoch, index]):
                assert got.keys() == expected.keys()
                for name, value in expected.items():
                    np.testing.assert_array_equal(got[name], value, err_msg=name)
            dropped = half[epoch, index]
            for name, value in expected.items():
                if not name.startswith("radar_"):
                    np.testing.assert_array_equal(dropped[name], value, err_msg=name)
            rng = np.random.default_rng([5, epoch, index])
            M = bev_transform(sample_bev_augmentation(rng, BevAugConfig()))
            params = [sample_image_augmentation(rng, ImageAugConfig()) for _ in CAMERA_ORDER]
            np.testing.assert_array_equal(dropped["radar_points"], plain.load(index, M, params, rng, sweeps=k)["radar_points"])
            sweep = radar_history.SWEEP_COLUMN
            cut += k is not None and dropped["radar_points"][:, sweep].max() < expected["radar_points"][:, sweep].max()
    assert cut >= 2  # the option did bite on these draws
    draws = [radar_history.sweep_dropout_keep(0, e, i, 0.5, SWEEPS) for e in range(4) for i in range(500)]
    dropped_to = [k for k in draws if k is not None]
    assert abs(len(dropped_to) / len(draws) - 0.5) < 0.04
    counts = np.bincount(dropped_to, minlength=SWEEPS + 1)[1:]
    assert counts.min() > 0.8 * len(dropped_to) / SWEEPS and counts.max() < 1.2 * len(dropped_to) / SWEEPS
    assert draws == [radar_history.sweep_dropout_keep(0, e, i, 0.5, SWEEPS) for e in range(4) for i in range(500)]
    assert all(radar_history.sweep_dropout_keep(0, 0, i, 0.0, SWEEPS) is None for i in range(100))
    assert all(radar_history.sweep_dropout_keep(0, 0, i, 1.0, SWEEPS) is not None for i in range(100))
    with pytest.raises(Car1InputError, match="--sweep-dropout 1.5"):
        Car1Dataset(store, sweep_dropout=1.5)


def test_gallery_picks_put_the_first_frame_beside_a_full_history():
    from car1_model.training.evaluate import gallery_picks

    assert gallery_picks([1, 7, 7, 7, 7, 7, 7, 7, 7, 7, 7, 7], 6) == [0, 1, 2, 4, 6, 8]
    assert gallery_picks([7, 7, 7, 1, 7, 7], 3) == [3, 0, 2]
    assert gallery_picks([7, 7, 7, 7], 2) == [0, 2] and gallery_picks([], 6) == []


def _naive_bins(model, store: Path, radar_sweeps: int | None, bins: list[str]) -> dict[str, float]:
    from car1_model.training.train import build_loader, to_device

    loader = build_loader(store, augment=False, batch_size=1, shuffle=False, drop_last=False, workers=0, seed=0,
                          radar_filter="devkit", input_scale=0.2, radar_sweeps=radar_sweeps)
    sums = {name: [0, 0] for name in set(bins)}
    with torch.no_grad():
        for batch, name in zip(loader, bins):
            batch = to_device(batch, torch.device("cpu"))
            pred = (torch.sigmoid(model(batch)["logits_200"].float()) > 0.5).numpy()[0, 0]  # the rule of VehicleIoU
            target, valid = batch["target_200"].numpy()[0, 0] > 0.5, batch["valid_200"].numpy()[0, 0] > 0.5
            sums[name][0] += int((pred & target & valid).sum())
            sums[name][1] += int(((pred | target) & valid).sum())
    return {name: 100.0 * i / u if u else float("nan") for name, (i, u) in sums.items()}


def test_eval_reports_iou_by_radar_history_and_with_k_sweeps(history_cache, tmp_path):
    """car1 eval (tiny radar model, 6 val samples): iou_by_radar_history in the JSON and the table,
    each bin recomputed from the model's own outputs; --radar-sweeps 1 re-bins and changes the
    radar input; 8 is refused with one line and exit 2."""
    from typer.testing import CliRunner

    from car1_model import build_car1, save_checkpoint
    from car1_model.training.train import build_loader, to_device
    from cli.main import app

    torch.manual_seed(0)
    model = build_car1("tiny", mode="radar")
    store = history_cache / "val.zarr"
    with torch.no_grad():  # a fresh model's output hardly depends on its input: BatchNorm statistics of one
        # full-history sample, then half its cells predicted
        batch = to_device(next(iter(build_loader(store, augment=False, batch_size=1, shuffle=False, drop_last=False,
                                                 workers=0, seed=0, radar_filter="devkit", input_scale=0.2,
                                                 sample_indices=[1]))), torch.device("cpu"))
        for module in model.modules():
            if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                module.momentum = None
        model(batch)
        model.eval()
        model.head.logits[-1].bias -= model(batch)["logits_200"].median()
    checkpoint = tmp_path / "model.pt"
    save_checkpoint(model, checkpoint, train_config={"preset": "tiny", "input_scale": 0.2, "radar_filter": "devkit"})
    for k, bins, samples in ((None, ["1", "7", "2-6", "7", "7", "7"], {"1": 1, "2-6": 1, "7": 4}),
                             (1, ["1"] * 6, {"1": 6, "2-6": 0, "7": 0})):
        out = tmp_path / f"eval-{k}.json"
        args = ["eval", "--cache", str(store), "--checkpoint", str(checkpoint), "--out", str(out), "--workers", "0",
                "--device", "cpu"] + ([] if k is None else ["--radar-sweeps", str(k)])
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 0, result.output
        results = json.loads(out.read_text())
        assert results["radar_sweeps"] == (k or SWEEPS) and results["samples_by_radar_history"] == samples
        expected = _naive_bins(model, store, k, bins)
        got = results["iou_by_radar_history"]
        assert list(got) == ["1", "2-6", "7"]
        for name in got:
            if samples[name]:
                assert got[name] == pytest.approx(expected[name], abs=1e-9), (name, got, expected)
            else:
                assert math.isnan(got[name])
        assert max(v for v in got.values() if v == v) > 0, got  # vehicles predicted: a real comparison
        assert f"radar history 1 sweep ({samples['1']} samples)" in result.output
        assert "radar history 2-6 sweeps" in result.output and Path(results["gallery"]).stat().st_size > 1000
        if k == 1:  # 1 sweep on every sample is another input than the full history
            assert got["1"] != pytest.approx(_naive_bins(model, store, None, bins)["1"], abs=1e-6)
    bad = CliRunner().invoke(app, ["eval", "--cache", str(store), "--checkpoint", str(checkpoint), "--out",
                                   str(tmp_path / "bad.json"), "--radar-sweeps", "8"])
    assert bad.exit_code == 2 and bad.output.strip().count("\n") == 0 and "--radar-sweeps 8" in bad.output
    assert not (tmp_path / "bad.json").exists()


def test_sweep_dropout_is_part_of_the_run_identity(tmp_path):
    """A run folder from before --sweep-dropout resumes as 0 and refuses 0.5."""
    from car1_model.training.run_folder import CHECKPOINT_FORMAT, RUN_SETTINGS, checkpoint_to_resume

    assert "sweep_dropout" in RUN_SETTINGS
    old = tmp_path / "old"
    old.mkdir()
    torch.save({"format": CHECKPOINT_FORMAT, "run_identity": {"preset": "tiny"}}, old / "last.pt")
    assert checkpoint_to_resume(old, "auto", {"preset": "tiny", "sweep_dropout": 0.0}) is not None
    with pytest.raises(Car1InputError, match="sweep_dropout 0.0 there, 0.5 here"):
        checkpoint_to_resume(old, "auto", {"preset": "tiny", "sweep_dropout": 0.5})


def _radar_by_token(loader, epoch: int) -> dict[str, np.ndarray]:
    loader.set_epoch(epoch)
    out = {}
    for batch in loader:
        ends = batch["radar_offsets"].tolist()
        for token, start, end in zip(batch["token"], [0, *ends[:-1]], ends):
            out[token] = batch["radar_points"][start:end].numpy()
    return out


def test_sweep_dropout_under_ddp_gives_each_sample_what_one_process_gives_it(history_cache):
    """Two ranks' training loaders (rank 1 in a worker process) cut each sample's radar as the one
    process loader does: the draw depends on (seed, epoch, index), never on rank or worker."""
    from car1_model.training.train import build_loader

    options = dict(augment=True, batch_size=1, shuffle=True, drop_last=True, seed=3, radar_filter="devkit",
                   input_scale=0.2, sweep_dropout=0.5)
    for epoch in (0, 1):
        one = _radar_by_token(build_loader(history_cache / "train.zarr", workers=0, **options), epoch)
        ranks = [_radar_by_token(build_loader(history_cache / "train.zarr", workers=r, rank=r, world_size=2, **options),
                                 epoch) for r in (0, 1)]
        assert ranks[0].keys().isdisjoint(ranks[1].keys()) and {**ranks[0], **ranks[1]}.keys() == one.keys()
        for token, points in {**ranks[0], **ranks[1]}.items():
            np.testing.assert_array_equal(points, one[token])
    full = _radar_by_token(build_loader(history_cache / "train.zarr", workers=0, **{**options, "sweep_dropout": 0.0}), 1)
    assert sum(len(one[t]) < len(full[t]) for t in one) >= 1  # some samples were cut in epoch 1


def test_kill_9_with_sweep_dropout_then_the_same_command_continues_exactly(history_cache, tmp_path, one_thread):
    """car1 train --sweep-dropout 0.5 (radar mode, a loader worker process): kill -9 one step
    into epoch 2, the same command again: the weights equal an uninterrupted run's."""
    from car1_model.training.train import train
    from tests import faults
    from tests.test_train_faults import ROOT, TIMEOUT, _assert_same_state, _cli, _config, _rows, _wait_for_step

    # the draws of this run (seed 3, 4 samples, 2 epochs) cut some samples: the option is exercised
    assert sum(radar_history.sweep_dropout_keep(3, e, i, 0.5, SWEEPS) not in (None, 7) for e in (0, 1) for i in range(4)) >= 2
    straight = train(_config(history_cache, tmp_path / "straight", workers=1, checkpoint_every=0, sweep_dropout=0.5))
    assert straight["step"] == 4
    assert json.loads((tmp_path / "straight" / "config.json").read_text())["sweep_dropout"] == 0.5
    run = tmp_path / "killed"
    command = _cli(history_cache, run, **{"--sweep-dropout": 0.5})
    env = faults.subprocess_env(tmp_path, ROOT)
    process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_step(run, 3, process)
        process.send_signal(signal.SIGKILL)
    finally:
        process.wait(timeout=60)
    assert process.returncode == -signal.SIGKILL and max(r["step"] for r in _rows(run, "train")) == 3
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=TIMEOUT)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "resuming" in done.stdout and "radar sweep dropout 0.5" in done.stdout
    _assert_same_state(tmp_path / "straight" / "last.pt", run / "last.pt")
    with pytest.raises(Car1InputError, match="sweep_dropout 0.5 there, 0.0 here"):
        train(_config(history_cache, run, workers=1, checkpoint_every=0))


def test_bench_report_states_the_goal_against_a_hand_computation():
    """bench_sweep_dropout's verdicts: 1-sweep >= half of 7-sweep, 7-sweep within 5 % of the baseline."""
    from bench.bench_sweep_dropout import report

    def evals(at7: float, at3: float, at1: float) -> dict[int, dict]:
        return {k: {"iou": {"vehicle": v}, "samples": 32, "iou_by_radar_history": {"1": 4.0, "2-6": float("nan"), "7": v},
                    "samples_by_radar_history": {"1": 2, "2-6": 0, "7": 30}} for k, v in ((7, at7), (3, at3), (1, at1))}

    config = {"preset": "tiny", "mode": "fusion", "epochs": 12, "lr": 1e-3, "effective_batch": 4, "input_scale": 0.4,
              "label_protocol": "exact", "seed": 0}
    configs = {"baseline": config, "dropout": {**config, "sweep_dropout": 0.5}}
    met = report({"baseline": evals(20.0, 12.0, 1.0), "dropout": evals(19.2, 15.0, 9.6)}, configs)
    assert "9.6 vs 9.6 — **met**" in met and "19.2 vs 20.0 (-4.0 %) — **met**" in met
    assert "| tiny/fusion, --sweep-dropout 0.5 | 19.2 | 15.0 | 9.6 | 0.50 | 4.0 (2) |" in met
    missed = report({"baseline": evals(20.0, 12.0, 1.0), "dropout": evals(18.9, 15.0, 9.0)}, configs)
    assert "9.0 vs 9.4 — **not met**" in missed and "(-5.5 %) — **not met**" in missed
