"""Robustness on a synthetic world: tiny fusion trained with --modality-dropout 0 / 0.25 / 0.5,
each under car1 eval's whole corruption suite, next to camera-only and radar-only models of
the same settings (issue 26's goal: with dropout, the radar dropped >= 80 % of the camera-only
model's IoU, the camera dropped >= 80 % of the radar-only model's, clean within 5 % of the
model trained without dropout).

    .venv/bin/python -m bench.bench_robustness --store WORK/cache/val.zarr \\
        --model "fusion, P 0=WORK/run-fusion/best.pt" --model "fusion, P 0.25=WORK/run-md25/best.pt" \\
        --model "fusion, P 0.5=WORK/run-md50/best.pt" --model "camera-only=WORK/run-camera/best.pt" \\
        --model "radar-only=WORK/run-radar/best.pt" [--suite-limit N] [--write]

The runs are ``car1 train`` folders trained with bench_learnability's settings (tiny, lr 0.001,
effective batch 4, input scale 0.4, --labels exact); a fusion model's P is read from its checkpoint. Writes its
section of docs/benchmarks.md with --write, and each model's eval JSON and galleries under --out.
"""
from __future__ import annotations

import argparse
import functools
import json
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import torch

from bench.report import machine_line, publish

GOAL_DROPPED = 0.8  # a dropped modality's IoU / the single-modality model's
GOAL_CLEAN = 0.05  # clean IoU within this fraction of the no-dropout model's


def evaluate_model(label: str, checkpoint: Path, store: Path, out: Path, corruptions: str, severities: str,
                   limit: int | None, workers: int, tag: str = "") -> dict:
    from car1_data.training.corruptions import parse_corruptions, parse_severities
    from car1_model.training.evaluate import evaluate, save_results

    slug = "".join(c if c.isalnum() else "-" for c in label).strip("-") + tag
    start = time.perf_counter()
    results = evaluate(checkpoint, store, workers=workers, limit=limit, gallery=out / f"{slug}.png",
                       corruptions=parse_corruptions(corruptions), severities=parse_severities(severities),
                       progress=False)
    data = torch.load(checkpoint, map_location="cpu", weights_only=True)
    results.update(label=label, seconds=time.perf_counter() - start, epoch=data["epoch"], step=data["step"],
                   epochs=data["train_config"]["epochs"], modality_dropout=data["train_config"].get("modality_dropout", 0.0))
    save_results(results, out / f"{slug}.json")
    return results


def _job(job: tuple, store: Path, out: Path, severities: str, workers: int) -> dict:
    label, checkpoint, corruptions, limit, tag = job
    return evaluate_model(label, checkpoint, store, out, corruptions, severities, limit, workers, tag)


def ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b <= 0 else a / b


def fmt(value: float | None, digits: int = 1, suffix: str = "") -> str:
    return "n/a" if value is None or value != value else f"{value:.{digits}f}{suffix}"


def report(models: list[dict], store: Path, suite: list[dict] | None = None) -> str:
    """The section: the goal's ratios (``models``: clean and each modality dropped, whole split),
    then IoU per corruption and severity for every model (``suite``, default ``models``)."""
    suite = suite or models
    def dropped(r: dict, name: str) -> float | None:
        by = r.get("robustness", {}).get(name)
        return next(iter(by.values())) if by else None

    camera_only = next((r for r in models if r["mode"] == "camera"), None)
    radar_only = next((r for r in models if r["mode"] == "radar"), None)
    fusions = sorted((r for r in models if r["mode"] == "fusion"), key=lambda r: r["modality_dropout"])
    no_dropout = next((r for r in fusions if r["modality_dropout"] == 0), None)
    cam_iou = camera_only["robustness_clean"] if camera_only else None
    rad_iou = radar_only["robustness_clean"] if radar_only else None
    lines = [
        "## Robustness: modality dropout and the corruption suite (bench/bench_robustness.py)",
        "",
        f"`bench/bench_robustness.py`: tiny models of the learnability settings (synthetic world, "
        f"{'/'.join(sorted({str(r['epochs']) for r in models}))}-epoch schedule, "
        f"lr 0.001, effective batch 4, input scale 0.4, exact labels), each under `car1 eval --corruptions` on "
        f"{store.name}: clean and each modality dropped on its {models[0]['samples']} samples, the whole suite "
        f"(severities {','.join(map(str, suite[0]['robustness_severities']))}) on {suite[0]['samples']}. IoU: exact "
        f"labels, vis40, threshold 0.5, summed over the samples. {machine_line()}.",
        "",
        "| model | checkpoint (epoch) | clean | camera dropped | radar dropped | mRR | radar dropped / camera-only | "
        "camera dropped / radar-only | clean / no-dropout clean |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r, whole in zip(models, suite):
        cam_dropped, rad_dropped = dropped(r, "camera"), dropped(r, "radar")
        fusion = r["mode"] == "fusion"
        lines.append(" | ".join([
            f"| {r['label']}", f"{Path(r['checkpoint']).name} ({r['epoch']})", fmt(r["robustness_clean"]),
            fmt(cam_dropped), fmt(rad_dropped), fmt(100 * whole["mRR"], 1, " %"),
            fmt(100 * ratio(rad_dropped, cam_iou), 0, " %") if fusion and ratio(rad_dropped, cam_iou) is not None else "",
            fmt(100 * ratio(cam_dropped, rad_iou), 0, " %") if fusion and ratio(cam_dropped, rad_iou) is not None else "",
            fmt(100 * ratio(r["robustness_clean"], no_dropout["robustness_clean"]), 0, " %")
            if fusion and no_dropout else "",
        ]) + " |")
    names = list(dict.fromkeys(n for r in suite for n in r["robustness"]))
    severities = suite[0]["robustness_severities"]
    lines += ["", f"IoU per corruption and severity on {suite[0]['samples']} samples (blank: not applicable to the model):",
              "", "| corruption | severity | " + " | ".join(r["label"] for r in suite) + " |",
              "| --- | --- | " + " | ".join("---" for _ in suite) + " |",
              "| clean | | " + " | ".join(fmt(r["robustness_clean"]) for r in suite) + " |"]
    for name in names:
        for s in (severities if name not in ("camera", "radar") else severities[:1]):
            cells = [fmt(r["robustness"][name][str(s)]) if name in r["robustness"] else "" for r in suite]
            lines.append(f"| {name if name not in ('camera', 'radar') else name + ' dropped'} | "
                         f"{s if name not in ('camera', 'radar') else ''} | " + " | ".join(cells) + " |")
    goal = []
    for r in fusions:
        if r["modality_dropout"] == 0:
            continue
        checks = [("radar dropped", ratio(dropped(r, "radar"), cam_iou), GOAL_DROPPED, "of camera-only"),
                  ("camera dropped", ratio(dropped(r, "camera"), rad_iou), GOAL_DROPPED, "of radar-only")]
        parts = [f"{what} {fmt(100 * v, 0, ' %') if v is not None else 'n/a'} {whose} "
                 f"({'meets' if v is not None and v >= need else 'misses'} >= {100 * need:.0f} %)" for what, v, need, whose in checks]
        if no_dropout:
            rel = ratio(r["robustness_clean"], no_dropout["robustness_clean"])
            parts.append(f"clean {fmt(100 * rel, 0, ' %')} of no-dropout "
                         f"({'meets' if rel is not None and abs(rel - 1) <= GOAL_CLEAN else 'misses'} within {100 * GOAL_CLEAN:.0f} %)")
        goal.append(f"- {r['label']}: " + "; ".join(parts))
    lines += ["| mRR | | " + " | ".join(fmt(100 * r["mRR"], 1, " %") for r in suite) + " |"]
    if goal:
        lines += ["", "The goal, per dropout model:", "", *goal]
    lines += ["", "Seconds per model: " + ", ".join(
        f"{a['label']} {a['seconds']:.0f} + {b['seconds']:.0f}" if a is not b else f"{a['label']} {a['seconds']:.0f}"
        for a, b in zip(models, suite)) + "."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", type=Path, required=True, help="the val store, e.g. WORK/cache/val.zarr")
    parser.add_argument("--model", action="append", required=True, help="LABEL=CHECKPOINT (repeat)")
    parser.add_argument("--out", type=Path, default=Path("/tmp/car1-robustness"))
    parser.add_argument("--corruptions", default="all")
    parser.add_argument("--severities", default="1,2,3")
    parser.add_argument("--suite-limit", type=int, default=None,
                        help="the whole suite on the first N samples only (clean and each modality dropped: every sample)")
    parser.add_argument("--workers", type=int, default=1, help="loader workers per evaluation (--parallel 1)")
    parser.add_argument("--parallel", type=int, default=1, help="evaluations at once (one process each)")
    parser.add_argument("--note", default="", help="a paragraph to append (what the numbers say)")
    parser.add_argument("--write", action="store_true", help="write the section of docs/benchmarks.md")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = []  # (label, checkpoint, corruptions, limit, tag): the goal's numbers on every sample, the suite on the first N
    for spec in args.model:
        label, _, path = spec.partition("=")
        if args.suite_limit is None:
            jobs.append((label, Path(path), args.corruptions, None, ""))
        else:
            jobs += [(label, Path(path), "camera,radar", None, "-dropped"),
                     (label, Path(path), args.corruptions, args.suite_limit, "-suite")]
    workers = args.workers if args.parallel == 1 else 0  # pool processes load in process (no nested workers)
    run = functools.partial(_job, store=args.store, out=args.out, severities=args.severities, workers=workers)
    if args.parallel == 1:
        done = [run(job) for job in jobs]
    else:
        with ProcessPoolExecutor(args.parallel, mp_context=multiprocessing.get_context("spawn")) as pool:
            done = list(pool.map(run, jobs))
    for r in done:
        print(json.dumps({k: r[k] for k in ("label", "robustness_clean", "mRR", "seconds")}), flush=True)
    models, suite = (done, done) if args.suite_limit is None else (done[0::2], done[1::2])
    markdown = report(models, args.store, suite) + (f"\n\n{args.note}" if args.note else "")
    return publish("robustness", markdown, args.write)


if __name__ == "__main__":
    main()
