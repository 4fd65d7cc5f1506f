"""car1 train --modality-dropout: the per-sample draw, the per-sample forward (each sample as if
run alone with its modality dropped), the run identity, kill -9 resume and DDP."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from car1_data.errors import Car1InputError
from car1_data.training.augment import MODALITY_DROPOUT_STREAM, draw_modality_dropout
from car1_data.training.dataset import Car1Dataset
from car1_data.training.loader import collate
from car1_model.network.car1 import CaR1
from car1_model.network.config import preset
from car1_model.network.synthetic import synthetic_batch
from car1_model.training.train import train
from tests import faults
from tests.test_train import _config as tiny_run_config
from tests.test_train_faults import TIMEOUT, _assert_same_state, _cli, _rows, kill_9_at_step

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cache(train_cache) -> Path:
    return train_cache


def test_the_draw_by_hand_and_its_rates():
    # by hand: the stream's generator, first a uniform against P, then which one of the two
    for index in range(20):
        rng = np.random.default_rng([7, 3, index, MODALITY_DROPOUT_STREAM])
        dropped = rng.random() < 0.4
        expect = np.ones(2, bool)
        if dropped:
            expect[rng.integers(2)] = False
        np.testing.assert_array_equal(draw_modality_dropout(7, 3, index, 0.4), expect)
    draws = np.stack([draw_modality_dropout(0, epoch, index, 0.5) for epoch in range(4) for index in range(1000)])
    assert draws.any(1).all()  # never both dropped
    rate = 1 - draws.all(1).mean()
    assert abs(rate - 0.5) < 0.03, rate  # 4000 draws: 3 % is > 3.5 sigma
    camera_share = (~draws[:, 0]).sum() / (~draws.all(1)).sum()
    assert abs(camera_share - 0.5) < 0.04, camera_share
    assert all(draw_modality_dropout(0, 0, i, 0.0).all() for i in range(200))
    assert not any(draw_modality_dropout(0, 0, i, 1.0).all() for i in range(200))
    # a function of (seed, epoch, index) alone; epochs draw afresh
    assert not np.array_equal(np.stack([draw_modality_dropout(0, 0, i, 0.5) for i in range(64)]),
                              np.stack([draw_modality_dropout(0, 1, i, 0.5) for i in range(64)]))


def test_the_dataset_marks_samples_and_leaves_the_augmentation_alone(train_cache):
    plain = Car1Dataset(train_cache / "train.zarr", augment=True, seed=5, sample_indices=range(3))
    dropping = Car1Dataset(train_cache / "train.zarr", augment=True, seed=5, sample_indices=range(3), modality_dropout=0.5)
    for index in range(3):
        a, b = plain[(2, index)], dropping[(2, index)]
        assert "modality_present" not in a  # P = 0: the sample (and batch) of today
        np.testing.assert_array_equal(b.pop("modality_present"), draw_modality_dropout(5, 2, index, 0.5))
        assert a.keys() == b.keys()
        for key in a:  # the augmentation draws from its own generator: the same sample
            if key != "token":
                np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    batch = collate([dropping[(2, i)] for i in range(3)])
    assert batch["modality_present"].shape == (3, 2) and batch["modality_present"].dtype == torch.bool
    with pytest.raises(Car1InputError, match="--modality-dropout"):
        Car1Dataset(train_cache / "train.zarr", modality_dropout=1.5)


def _one_sample(batch: dict, b: int) -> dict:
    """Sample b of a synthetic batch as a batch of one."""
    ends = batch["radar_offsets"].tolist()
    lo, hi = (ends[b - 1] if b else 0), ends[b]
    single = {k: v[b:b + 1] for k, v in batch.items() if torch.is_tensor(v) and not k.startswith("radar")}
    single.update(radar_points=batch["radar_points"][lo:hi], radar_features=batch["radar_features"][lo:hi],
                  radar_offsets=torch.tensor([hi - lo]), token=[batch["token"][b]])
    return single


@pytest.mark.parametrize("name", ["tiny", "tiny_v1"])  # gated fusion (the authors') and softmax fusion (car1 v1)
def test_each_sample_gets_what_it_gets_alone_with_its_modality_dropped(name):
    torch.manual_seed(0)
    model = CaR1(preset(name, mode="fusion")).eval()
    batch = synthetic_batch(3, (64, 160), [120, 90, 150], seed=4)
    present = torch.tensor([[True, True], [True, False], [False, True]])
    with torch.no_grad():
        together = model({**batch, "modality_present": present})
        alone = [model(_one_sample(batch, b), modality=m) for b, m in enumerate((None, "camera", "radar"))]
    for b in range(3):
        torch.testing.assert_close(together["logits_200"][b:b + 1], alone[b]["logits_200"], rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(together["aux_logits"][b:b + 1], alone[b]["aux_logits"], rtol=1e-4, atol=1e-4)
    weights = together["modality_weights"]
    torch.testing.assert_close(weights[0:1], alone[0]["modality_weights"], rtol=1e-3, atol=1e-3)  # batch vs single convs round apart
    assert (weights[1, 0] == 1).all() and (weights[1, 1] == 0).all() and (weights[2, 0] == 0).all()
    # an all-present mask is the plain forward
    with torch.no_grad():
        plain = model(batch)
        masked = model({**batch, "modality_present": torch.ones(3, 2, dtype=torch.bool)})
    torch.testing.assert_close(plain["logits_200"], masked["logits_200"], rtol=1e-5, atol=1e-5)


def test_a_dropped_branch_stays_in_the_graph_with_zero_gradient():
    """A step where every sample lacks the camera: every parameter still gets a gradient (DDP
    with find_unused_parameters off needs each to be reached), the camera's exactly 0; a NaN
    in the absent branch does not reach the output."""
    torch.manual_seed(0)
    model = CaR1(preset("tiny", mode="fusion")).train()
    batch = synthetic_batch(2, (64, 160), [100, 80], seed=5)
    batch["modality_present"] = torch.tensor([[False, True], [False, True]])
    out = model(batch)
    (out["logits_200"].float().mean() + out["aux_logits"].float().mean()).backward()  # what the loss reaches
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing, missing[:5]
    camera = [p.grad for n, p in model.named_parameters() if n.startswith(("camera.", "fusion.camera"))]
    assert camera and all(float(g.abs().max()) == 0.0 for g in camera)
    radar = [p.grad for n, p in model.named_parameters() if n.startswith("radar.")]
    assert any(float(g.abs().max()) > 0 for g in radar)
    with torch.no_grad():
        model.eval()
        poisoned = {**batch, "images": torch.full_like(batch["images"], float("nan"))}
        assert torch.isfinite(model(poisoned)["logits_200"]).all()


def test_option_checks_and_run_identity(cache, tmp_path, one_thread):
    with pytest.raises(Car1InputError, match="--modality-dropout 0.5: a camera model"):
        train(tiny_run_config(cache, tmp_path / "a", mode="camera", modality_dropout=0.5))
    with pytest.raises(Car1InputError, match="a probability"):
        train(tiny_run_config(cache, tmp_path / "b", mode="fusion", modality_dropout=-0.1))
    run = tmp_path / "run"
    train(tiny_run_config(cache, run, mode="fusion", epochs=1, max_steps=1, limit_train=2))
    assert json.loads((run / "config.json").read_text())["modality_dropout"] == 0.0
    # a folder from before the option resumes as P = 0, and refuses another P naming both
    last = torch.load(run / "last.pt", map_location="cpu", weights_only=True)
    assert last["run_identity"]["modality_dropout"] == 0.0
    del last["run_identity"]["modality_dropout"]
    torch.save(last, run / "last.pt")
    with pytest.raises(Car1InputError, match=r"modality_dropout 0.0 there, 0.5 here"):
        train(tiny_run_config(cache, run, mode="fusion", epochs=1, limit_train=2, modality_dropout=0.5))
    resumed = train(tiny_run_config(cache, run, mode="fusion", epochs=1, limit_train=2))
    assert resumed["step"] == 1  # continued (epoch 1 of 1 was done)


def test_kill_9_with_modality_dropout_continues_exactly(cache, tmp_path, one_thread):
    """Fusion with P = 0.5: kill -9 one step into epoch 2, run the same command again; the
    draws follow the sample order, so the resumed run is the uninterrupted one bit for bit."""
    options = {"--mode": "fusion", "--modality-dropout": 0.5}
    straight = tmp_path / "straight"
    env = faults.subprocess_env(tmp_path, ROOT)
    done = subprocess.run(_cli(cache, straight, **options), env=env, capture_output=True, text=True, timeout=TIMEOUT)
    assert done.returncode == 0, done.stderr[-3000:]
    run = tmp_path / "killed"
    command = _cli(cache, run, **options)
    kill_9_at_step(command, env, run, 3)
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=TIMEOUT)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "resuming" in done.stdout
    _assert_same_state(straight / "last.pt", run / "last.pt")
    assert [r["total"] for r in _rows(run, "train")] == [r["total"] for r in _rows(straight, "train")]
    # so the runs above trained on dropped modalities: the draws of their 4 samples x 2 epochs (seed 3)
    assert not all(draw_modality_dropout(3, epoch, index, 0.5).all() for epoch in range(2) for index in range(4))


DDP_SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    import car1_model.training.train as train_module
    config, report = json.loads(sys.argv[1]), sys.argv[2]
    fed = []
    real_to_device = train_module.to_device

    def to_device(batch, *args, **kwargs):
        if "modality_present" in batch:
            fed.append(batch["modality_present"].tolist())
        return real_to_device(batch, *args, **kwargs)

    train_module.to_device = to_device
    result = train_module.train(train_module.TrainConfig(**config))
    with open(os.path.join(report, f"rank{result['rank']}.json"), "w") as f:
        json.dump({**result, "fed": fed}, f)
    """
)


def test_ddp_ranks_dropping_different_modalities(cache, tmp_path):
    """2 gloo ranks x batch 1, P = 1: in a step one rank's only sample lacks the camera while
    the other's lacks the radar. DDP (unused parameters not searched; it fails at the next step
    when a rank's step left one out) must reduce every gradient: two steps run, and both
    branches' weights moved. (Not compared with one process: PTv3's order shuffles draw per rank.)"""
    script = tmp_path / "ddp.py"
    script.write_text(DDP_SCRIPT)
    report = tmp_path / "reports"
    report.mkdir()
    config = tiny_run_config(cache, tmp_path / "ddp", mode="fusion", epochs=1, max_steps=2, sync_bn="none",
                             modality_dropout=1.0, seed=1)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2",
                           str(script), json.dumps(config.__dict__), str(report)],
                          env=env, capture_output=True, text=True, timeout=TIMEOUT)
    assert done.returncode == 0, done.stderr[-3000:]
    ranks = [json.loads((report / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert all(r["step"] == 2 for r in ranks)
    fed = [[tuple(row[0]) for row in r["fed"]] for r in ranks]
    assert all(len(f) == 2 and all(sum(m) == 1 for m in f) for f in fed)
    assert any(a != b for a, b in zip(*fed)), fed  # some step had the ranks drop different modalities
    torch.manual_seed(1)  # the run's initial weights (train() seeds them so)
    initial = CaR1(preset("tiny", mode="fusion")).state_dict()
    trained = torch.load(tmp_path / "ddp" / "last.pt", map_location="cpu", weights_only=True)["model"]
    for branch in ("camera.", "radar.", "fusion.camera.", "fusion.radar."):
        names = [n for n in initial if n.startswith(branch) and n.endswith("weight")]
        assert names and any(not torch.equal(initial[n], trained[n]) for n in names), branch
