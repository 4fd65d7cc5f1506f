"""The command line: help for every command, one-line errors with exit code 2."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest


def run_car1(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cli", *args], capture_output=True, text=True, timeout=300)


def test_help_lists_commands_and_each_has_help():
    import typer.main

    from cli.main import app

    commands = sorted(typer.main.get_command(app).commands)
    assert "inspect" in commands
    out = run_car1("--help")
    assert out.returncode == 0
    from typer.testing import CliRunner

    runner = CliRunner()
    for command in commands:  # each command's help in this process (the entry point is tested above)
        assert command in out.stdout
        sub = runner.invoke(app, [command, "--help"], terminal_width=200)
        assert sub.exit_code == 0, command
        assert "Usage" in sub.output and "--help" in sub.output and "default" in sub.output, command


@pytest.mark.parametrize(
    "args, message",
    [
        (["--dataroot", "/definitely/not/here"], "--dataroot /definitely/not/here: folder not found"),
        (["--version", "v9.9"], "--version v9.9: folder"),
        (["--split", "bogus"], "--split bogus: no such split"),
        (["--split", "test"], "--split test: none of its 150 scenes"),
    ],
)
def test_bad_input_is_one_line_exit_2(synth_source, args, message):
    base = {"--dataroot": str(synth_source.dataroot), "--version": synth_source.version, "--split": synth_source.split}
    for flag, value in zip(args[::2], args[1::2]):
        base[flag] = value
    out = run_car1("inspect", *[x for kv in base.items() for x in kv])
    assert out.returncode == 2
    errors = [ln for ln in out.stderr.splitlines() if ln.startswith("car1: error:")]
    assert len(errors) == 1 and message in errors[0], out.stderr
    assert "Traceback" not in out.stderr


def test_inspect_reports_the_dataroot(source):
    out = run_car1("inspect", "--dataroot", str(source.dataroot), "--version", source.version, "--split", source.split,
                   "--json")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["samples"] == sum(source.samples_per_scene) and summary["annotations"] == source.annotations
    assert summary["missing_camera_images"] == 0 and summary["missing_radar_key_frames"] == 0
    if (source.dataroot / "sweeps").is_dir():  # the synthetic world: every sweep file is there
        assert summary["missing_radar_sweeps"] == 0 and summary["first_missing_radar_sweep"] is None
    else:  # the real slice: key frames only
        assert summary["missing_radar_sweeps"] > 0 and summary["first_missing_radar_sweep"].endswith(".pcd")


def test_train_help_says_why_bevradar_is_the_default_labels():
    from typer.testing import CliRunner

    from cli.main import app

    def words(command: str) -> str:  # the help text with rich's box and line breaks taken out
        return " ".join(CliRunner().invoke(app, [command, "--help"]).output.replace("│", " ").split())

    train_help = words("train")
    assert "--labels" in train_help
    assert "bevradar (default for a new run: the CaR1 authors' labels, to reproduce their run)" in train_help
    eval_help = words("eval")
    assert "--skip-scene-start" in eval_help and "the CaR1 authors' loader evaluates" in eval_help


def test_bev_flip_and_radar_time_base_reach_their_configs(monkeypatch, tmp_path):
    """--bev-flip / --no-bev-flip / neither give bev_flip True / False / None (None: follow the
    run); --radar-time-base reaches PrepareOptions (default lidar)."""
    from typer.testing import CliRunner

    import car1_model.training.train as train_module
    import cli.prepare_cmd as prepare_module
    from cli.main import app

    seen = []
    monkeypatch.setattr(train_module, "train", lambda cfg: seen.append(cfg) or {"step": 0, "best_iou": 0.0, "best_by": "vehicle",
                                                                          "out": cfg.out})
    monkeypatch.setattr(prepare_module, "prepare", lambda options: seen.append(options) or [])
    base = ["train", "--cache", str(tmp_path), "--out", str(tmp_path / "run")]
    for extra in (["--bev-flip"], ["--no-bev-flip"], []):
        assert CliRunner().invoke(app, base + extra).exit_code == 0
    assert [cfg.bev_flip for cfg in seen] == [True, False, None]
    prepare_base = ["prepare", "--dataroot", str(tmp_path), "--out", str(tmp_path / "cache")]
    for extra in (["--radar-time-base", "radar"], []):
        assert CliRunner().invoke(app, prepare_base + extra).exit_code == 0
    assert [options.radar_time_base for options in seen[3:]] == ["radar", "lidar"]


def test_demo_runs_end_to_end_and_its_table_is_its_checkpoints_eval(tmp_path):
    """`car1 demo` (the README's main job) at its smallest: a world synthesised, prepared,
    the tiny preset trained one epoch, evaluated, pictures written. Its eval.json must be what a
    separate `car1 eval` of the checkpoint it names on the store it names gives, cell counts
    included (one epoch predicts little: the union counts tie the table to the held-out store's
    labels), on every held-out sample, and every picture must decode. The suite runs it on
    both stacks, so the demo is proven on numpy 2 without the devkit too."""
    import cv2

    out = tmp_path / "demo"
    demo = subprocess.run([sys.executable, "-m", "cli", "demo", "--out", str(out), "--scenes", "2", "--samples", "6",
                           "--epochs", "1"], capture_output=True, text=True, timeout=900,
                          env={**__import__("os").environ, "OMP_NUM_THREADS": "1"})
    assert demo.returncode == 0, demo.stderr[-2000:]
    report = json.loads((out / "eval.json").read_text())
    assert report["samples"] == 6 and report["preset"] == "tiny" and report["mode"] == "fusion"
    assert f"IoU on 6 samples of {report['store']}" in demo.stdout
    # the held-out scene's first key frame has 1 radar sweep, the others 7: both are in the table and the gallery
    assert report["samples_by_radar_history"] == {"1": 1, "2-6": 0, "7": 5} and "radar history 1 sweep (1 samples)" in demo.stdout
    for picture in ("val_sample0.png", "predictions.png", "run/curves.png"):
        image = cv2.imread(str(out / picture))
        assert image is not None and image.shape[0] > 100 and image.std() > 0, picture
    again = run_car1("eval", "--checkpoint", report["checkpoint"], "--cache", report["store"],
                     "--out", str(tmp_path / "again.json"))
    assert again.returncode == 0, again.stderr[-2000:]
    again = json.loads((tmp_path / "again.json").read_text())
    assert report["counts"]["vehicle"]["union"] > 0  # the held-out scene has vehicles: the counts are not vacuous
    assert again["counts"] == report["counts"] and again["iou"] == report["iou"] and again["samples"] == report["samples"]
