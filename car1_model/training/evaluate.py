"""Evaluate a checkpoint on a prepared store: the standard vehicle IoU protocol and more.

IoU = sum of intersections / sum of unions over the whole split at threshold 0.5, batch
size 1, on the run's label protocol (``iou``: its train variant; exact and simplebev ignore
visibility-1 vehicle cells as SimpleBEV / BEVCar, bevradar counts every vehicle as the CaR1
authors), every label protocol for vis40 and all (``iou_protocols``); also every vehicle
("vehicle_all"), distance bands, day / night / rain, sensor dropout (``drop``), the headline
IoU at thresholds 0.40 / 0.45 / 0.50 (GaussianCaR reports the best of them), and with
``timing`` the forward time per sample as the field reports FPS; by radar history (1, 2-6, 7
sweeps: car1_data.training.radar_history), and with ``radar_sweeps`` K on each radar's newest K
sweeps only.

A checkpoint with map heads (``car1 train --task map | multitask``) also scores the map layers
(metrics.MapIoU: per class at thresholds 0.35..0.65 summed over the split, ``mIoU@0.5`` and
BEVFusion's ``mIoU@max`` with each class's threshold chosen on this split, by distance band) on
its training map labels unless ``map_labels`` says otherwise, and draws them into a gallery
(``*_map.png``); a map-only checkpoint has no vehicle figures.
"""
from __future__ import annotations

import json
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from car1_data.conventions import GRID_200, GRID_256, MAP_CLASSES
from car1_data.labels import LABEL_PROTOCOLS, protocol_by_name
from car1_data.errors import Car1InputError
from car1_data.files import save_figure_atomically, write_text_atomically
from car1_data.store.layout import decode_token, read_whole_array, readable_store_attrs, store_layouts
from car1_data.training import radar_history

from car1_model.network.car1 import CaR1
from .checkpoints import load_checkpoint
from .metrics import IoUCounter, MapIoU, ProtocolIoU, ThresholdIoU, VehicleIoU, condition_of
from .robustness import run_suite, score_loader, write_robustness_gallery
from .train import MAP_LABEL_PROTOCOLS, build_loader, check_store_grids, to_device, use_fast_cuda_kernels

DROPS = ("camera", "radar")


def load_checkpoint_checked(path: str | Path, expect_preset: str | None = None) -> tuple[CaR1, dict[str, Any]]:
    path = Path(path)
    if not path.is_file():
        raise Car1InputError(f"--checkpoint {path}: file not found")
    try:
        model, data = load_checkpoint(path)
    except (KeyError, RuntimeError, ValueError, TypeError) as err:
        raise Car1InputError(f"--checkpoint {path}: not a car1 checkpoint or built for another model ({str(err).splitlines()[0]})") from None
    grids = data.get("grids")
    for grid in (GRID_200, GRID_256):
        if grids is not None and grids.get(grid.name, {}).get("resolution") != grid.resolution:
            raise Car1InputError(f"--checkpoint {path}: trained for other BEV grids ({grids}); car1 uses {grid.describe()}")
    trained_preset = data.get("train_config", {}).get("preset")
    if expect_preset and trained_preset and trained_preset != expect_preset:
        raise Car1InputError(f"--checkpoint {path}: a {trained_preset} checkpoint, not {expect_preset}; pass --preset {trained_preset}")
    return model, data


def _store_columns(store_path: Path, *names: str) -> tuple[dict, list[np.ndarray]]:
    """attrs car1 and whole small arrays of a store, read by car1's checked reader."""
    meta = readable_store_attrs(store_path)
    layouts = store_layouts(store_path, meta)
    return meta, [read_whole_array(store_path, name, layouts) for name in names]


def _scene_index(store_path: Path, meta: dict, scene: np.ndarray) -> np.ndarray:
    """sample/scene, each an index into attrs car1.scenes (checked: a crafted one is named)."""
    scenes = meta.get("scenes")
    count = len(scenes) if isinstance(scenes, list) else 0
    bad = (scene < 0) | (scene >= count)
    if bad.any():
        raise Car1InputError(f"{store_path}/sample/scene: row {int(np.flatnonzero(bad)[0])} holds "
                             f"{int(scene[bad][0])}, not an index into the {count} scenes of attrs car1.scenes (corrupt store)")
    return scene.astype(np.int64)


def sample_conditions(store_path: Path) -> dict[str, list[str]]:
    """token -> its condition subsets, from the store's scene list."""
    meta, (tokens, scene) = _store_columns(store_path, "sample/token", "sample/scene")
    scene_index, scenes = _scene_index(store_path, meta, scene), meta["scenes"]
    try:
        return {decode_token(t): condition_of(scenes[int(s)]["night"], scenes[int(s)]["rain"])
                for t, s in zip(tokens, scene_index)}
    except (KeyError, TypeError, UnicodeDecodeError) as err:
        raise Car1InputError(f"{store_path}: attrs car1.scenes or sample/token unreadable ({err!r}; corrupt store)") from None


def positions_after_scene_start(store_path: Path, skip: int) -> list[int]:
    """Positions among the store's valid samples of those that are not among the first ``skip``
    key frames of their scene (by timestamp, counting every stored sample of the scene): the
    CaR1 authors' loader keys each sample on the last of a window of 3 consecutive samples of one
    scene, so the first 2 of every scene are never evaluated (docs/reproduce.md)."""
    if skip < 0:
        raise Car1InputError(f"--skip-scene-start {skip}: must be 0 or more")
    meta, (scene, timestamp, valid) = _store_columns(store_path, "sample/scene", "sample/timestamp", "sample/valid")
    scene, valid = _scene_index(store_path, meta, scene), valid == 1
    rank = np.empty(len(scene), dtype=np.int64)
    for s in np.unique(scene):
        rows = np.flatnonzero(scene == s)
        rank[rows[np.argsort(timestamp[rows], kind="stable")]] = np.arange(len(rows))
    return np.flatnonzero(rank[valid] >= skip).tolist()


def modality_for_drop(model: CaR1, drop: str | None) -> str | None:
    if drop is None:
        return None
    if drop not in DROPS:
        raise Car1InputError(f"--drop {drop}: choose camera or radar")
    keep = "radar" if drop == "camera" else "camera"
    has = {"camera": model.camera is not None, "radar": model.radar is not None}
    if not has[keep]:
        raise Car1InputError(f"--drop {drop}: this {model.cfg.mode} model has no {keep} branch to fall back on")
    return keep


def evaluate(checkpoint: str | Path, store_path: str | Path, drop: str | None = None, workers: int = 2,
             limit: int | None = None, device: str = "auto", expect_preset: str | None = None,
             gallery: str | Path | None = None, gallery_count: int = 6, progress: bool = True,
             radar_filter: str | None = None, timing: bool = False, timing_samples: int = 50,
             timing_warmup: int = 10, label_protocol: str | None = None, skip_scene_start: int = 0,
             corruptions: tuple[str, ...] = (), severities: tuple[int, ...] = (1, 2, 3),
             radar_sweeps: int | None = None, map_labels: str | None = None) -> dict[str, Any]:
    """IoU of ``checkpoint`` over ``store_path`` (see the module doc); ``timing``: also
    :func:`time_forward` on the store's first samples. ``label_protocol``: the protocol of
    ``iou`` (its bands and conditions), None: the run's own (exact for a checkpoint from before
    car1 train --labels); every protocol is in ``iou_protocols`` whatever it is.
    ``skip_scene_start``: leave out the first N samples of every scene (the authors' loader: 2).
    ``corruptions`` (car1_data.training.corruptions names): also the robustness suite at
    ``severities`` (car1_model.training.robustness), its gallery next to ``gallery``.
    ``radar_sweeps``: each radar's newest K sweeps only (K <= the store's sweeps).
    ``map_labels``: the map layers' protocol for a checkpoint with map heads (None: its run's)."""
    if timing and (timing_samples < 1 or timing_warmup < 0):
        raise Car1InputError(f"--timing-samples {timing_samples} / --timing-warmup {timing_warmup}: at least 1 / 0")
    if label_protocol is not None and label_protocol not in LABEL_PROTOCOLS:
        raise Car1InputError(f"--labels {label_protocol}: choose one of {', '.join(LABEL_PROTOCOLS)}")
    if corruptions and drop:
        raise Car1InputError("--corruptions scores the whole model (dropping each modality among them); leave out --drop")
    store_path = Path(store_path)
    check_store_grids(store_path)
    radar_sweeps = radar_history.check_radar_sweeps(radar_sweeps, store_path)
    positions = positions_after_scene_start(store_path, skip_scene_start) if skip_scene_start else None
    model, data = load_checkpoint_checked(checkpoint, expect_preset)
    vehicles = model.cfg.predicts_vehicles
    map_protocol = checkpoint_map_labels(model, data, map_labels)
    if corruptions and not vehicles:
        raise Car1InputError("--corruptions scores vehicle IoU; this checkpoint has map heads only (task map)")
    protocol = protocol_by_name(label_protocol or data.get("train_config", {}).get("label_protocol") or "exact")
    dev = torch.device("cuda" if (device == "auto" and torch.cuda.is_available()) else ("cpu" if device == "auto" else device))
    model.to(dev).eval()
    use_fast_cuda_kernels(model, dev)  # the kernels training used (and --timing times)
    modality = modality_for_drop(model, drop)
    filter_name = radar_filter or data.get("train_config", {}).get("radar_filter", "devkit")
    input_scale = data.get("train_config", {}).get("input_scale", 1.0)
    loader_options = dict(augment=False, batch_size=1, shuffle=False, drop_last=False, workers=workers, seed=0,
                          radar_filter=filter_name, input_scale=input_scale, limit=limit,
                          warp_on_device=dev.type == "cuda", label_protocol=protocol.name, sample_indices=positions,
                          radar_sweeps=radar_sweeps)
    loader = build_loader(store_path, extra_label_protocols=LABEL_PROTOCOLS, map_protocol=map_protocol,
                          map_grids=(GRID_200.name,), **loader_options)  # the map is scored on the 200 grid
    final_size = loader.dataset.image_aug.final_size
    conditions = sample_conditions(store_path)
    histories = radar_history.sample_histories(store_path, radar_sweeps)
    held = radar_history.stored_sweeps(store_path)
    by_history = {name: IoUCounter() for name in radar_history.history_bins(held)}
    history_samples = dict.fromkeys(by_history, 0)
    metric = VehicleIoU()
    map_metric = MapIoU() if map_protocol else None
    shown_map: list[dict[str, Any]] = []
    by_threshold = ThresholdIoU()
    by_protocol = ProtocolIoU(LABEL_PROTOCOLS)
    timing_batches: list[dict[str, Any]] = []
    shown: list[dict[str, np.ndarray]] = []
    total = len(loader)
    picks = gallery_picks([histories[loader.dataset.token(k)] for k in range(total)], gallery_count) if gallery else []
    amp = torch.bfloat16 if dev.type == "cuda" else None
    with torch.no_grad():
        for k, batch in enumerate(tqdm(loader, desc="eval", unit="sample", disable=not progress, dynamic_ncols=True)):
            batch = to_device(batch, dev, final_size)
            with torch.autocast(dev.type, dtype=amp, enabled=amp is not None):
                out = model(batch, modality=modality)
            if timing and len(timing_batches) < min(timing_samples, TIMING_BATCHES_KEPT):
                timing_batches.append(batch)
            if map_metric is not None:
                map_metric.update(out["map_logits"], batch["map_200"])
                if k in picks:
                    shown_map.append(map_gallery_item(out, batch, histories, picks.index(k)))
            if not vehicles:
                continue
            metric.update(out["logits_200"], batch["target_200"], batch["valid_200"],
                          [conditions[t] for t in batch["token"]])
            by_threshold.update(out["logits_200"], batch["target_200"], batch["valid_200"])
            by_protocol.update(out["logits_200"], batch)
            for b, token in enumerate(batch["token"]):
                name = radar_history.history_bin(histories[token], held)
                by_history[name].add(torch.sigmoid(out["logits_200"][b, 0].float()) > metric.threshold,
                                     batch["target_200"][b, 0] > 0.5, batch["valid_200"][b, 0] > 0.5)
                history_samples[name] += 1
            if k in picks:
                shown.append({"sweeps": histories[batch["token"][0]], "pick": picks.index(k),
                              "prob": torch.sigmoid(out["logits_200"][0, 0].float()).cpu().numpy(),
                              "target": batch["target_200"][0, 0].cpu().numpy(),
                              "valid": batch["valid_200"][0, 0].cpu().numpy(), "token": batch["token"][0]})
    results = {
        "checkpoint": str(checkpoint),
        "store": str(store_path),
        "samples": total,
        "drop": drop,
        "preset": data.get("train_config", {}).get("preset"),
        "mode": model.cfg.mode,
        "task": model.cfg.task,
        "skip_scene_start": skip_scene_start,
        "radar_sweeps": radar_sweeps or held,
    }
    title = f"{results['preset']}/{results['mode']}" + (f", {drop} dropped" if drop else "")
    title += f", newest {radar_sweeps} radar sweeps" if radar_sweeps else ""
    if map_metric is not None:
        results.update(map_labels=map_protocol, map_classes=list(MAP_CLASSES), **map_metric.results(),
                       map_counts=map_counts(map_metric))
        if gallery and shown_map:
            path = Path(gallery).with_name(Path(gallery).stem + "_map.png")
            write_map_gallery(sorted(shown_map, key=lambda item: item["pick"]), path,
                              title=f"{title}, {map_protocol} map labels")
            results["map_gallery"] = str(path)
    if vehicles:
        results.update({
            "threshold": metric.threshold,
            "label_protocol": protocol.name,
            "label_variant": protocol.train_variant,
            "iou": metric.results(),
            "iou_protocols": by_protocol.results(),
            "iou_at_threshold": by_threshold.results(),
            "iou_by_radar_history": {name: 100.0 * c.iou for name, c in by_history.items()},
            "samples_by_radar_history": history_samples,
            "radar_history": radar_history.HISTORY_DEFINITION,
            "counts": {k: {"intersection": i, "union": u} for k, (i, u) in metric.counts().items()},
        })
    if timing:
        results["timing"] = time_forward(model, timing_batches, dev, amp, modality, timing_samples, timing_warmup)
    if gallery and shown:
        shown.sort(key=lambda item: item["pick"])
        write_gallery(shown, Path(gallery), title=title)
        results["gallery"] = str(gallery)
    if corruptions:
        shown_at = set(picks)
        suite = run_suite(
            model, corruptions, severities, results["iou_protocols"][protocol.name]["vis40"], protocol.name,
            loader_for=lambda corruption: build_loader(store_path, extra_label_protocols=(protocol.name,),
                                                       corruption=corruption, **loader_options),
            score=lambda loader, modality, desc: score_loader(model, loader, dev, amp, protocol.name, to_device, shown_at,
                                                              modality, desc, progress),
            modality_for=lambda name: modality_for_drop(model, name))
        rows = suite.pop("_gallery_rows")
        results.update(suite)
        if gallery and shown:
            path = Path(gallery).with_name(Path(gallery).stem + "_robustness.png")
            clean = sorted(shown, key=lambda item: picks[item["pick"]])  # loader order, as the suite's rows
            write_robustness_gallery({"clean": clean, **rows}, path, title=f"{results['preset']}/{results['mode']} "
                                     f"under corruptions (severity {max(severities)})")
            results["robustness_gallery"] = str(path)
    return results


TIMING_BATCHES_KEPT = 8  # device-resident samples the timing loop cycles through


def checkpoint_map_labels(model: CaR1, data: dict[str, Any], asked: str | None) -> str | None:
    """The map layers' protocol to score: ``asked`` (--map-labels), else the run's own; None for
    a checkpoint without map heads (which refuses --map-labels)."""
    if asked is not None and asked not in MAP_LABEL_PROTOCOLS:
        raise Car1InputError(f"--map-labels {asked}: choose one of {', '.join(MAP_LABEL_PROTOCOLS)}")
    if not model.cfg.predicts_map:
        if asked is not None:
            raise Car1InputError(f"--map-labels {asked}: this checkpoint has no map heads (task {model.cfg.task}); "
                                 "train one with --task map or multitask")
        return None
    return asked or data.get("train_config", {}).get("map_labels") or "bevfusion"


def map_counts(metric: MapIoU) -> dict[str, dict[str, dict[str, int]]]:
    """The whole grid's summed counts: class -> threshold -> {tp, fp, fn} (cells)."""
    counts = metric.counts()[:, 0]  # (3, classes, thresholds)
    return {name: {f"{t:.2f}": dict(zip(("tp", "fp", "fn"), map(int, counts[:, c, k])))
                   for k, t in enumerate(metric.thresholds)} for c, name in enumerate(metric.classes)}


def map_gallery_item(out: dict[str, torch.Tensor], batch: dict[str, Any], histories: dict[str, int], pick: int) -> dict[str, Any]:
    """The first sample of a batch for the map gallery: its true and predicted (at 0.5) layers."""
    token = batch["token"][0]
    return {"pick": pick, "token": token, "sweeps": histories[token], "target": batch["map_200"][0].cpu().numpy() > 0,
            "predicted": (torch.sigmoid(out["map_logits"][0].float()) >= 0.5).cpu().numpy()}


# the map gallery's colour per class (MAP_CLASSES order), painted in this order: later ones on top
MAP_COLOURS: tuple[tuple[float, float, float], ...] = (
    (0.80, 0.80, 0.80), (1.00, 0.55, 0.10), (0.30, 0.75, 0.30), (0.85, 0.10, 0.10), (0.55, 0.35, 0.75), (0.10, 0.35, 0.95))


def composite_layers(layers: np.ndarray) -> np.ndarray:
    """(C, H, W) bool layers -> (H, W, 3) RGB on white, each class in its MAP_COLOURS colour."""
    image = np.ones((*layers.shape[1:], 3))
    for layer, colour in zip(layers, MAP_COLOURS):
        image[layer] = colour
    return image


def write_map_gallery(items: list[dict[str, Any]], path: Path, title: str) -> None:
    """A row per sample: the true map layers beside the predicted ones (probability >= 0.5),
    classes composited in colours; forward up, left to the left (as write_gallery)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    extent = (GRID_200.y_range[0], GRID_200.y_range[1], GRID_200.x_range[0], GRID_200.x_range[1])
    fig, axes = plt.subplots(len(items), 2, figsize=(6.4, 3.2 * len(items) + 0.8), squeeze=False)
    for row, item in enumerate(items):
        for col, (key, what) in enumerate((("target", "true"), ("predicted", "predicted at 0.5"))):
            ax = axes[row, col]
            ax.imshow(composite_layers(item[key]), origin="lower", extent=extent)
            ax.invert_xaxis()
            ax.plot(0, 0, marker="^", color="black", markersize=5)
            ax.set_title(f"{item['token'][:8]}: {what}", fontsize=8)
            ax.set_xlabel("y (m, left)", fontsize=7)
            ax.set_ylabel("x (m, forward)", fontsize=7)
    fig.legend(handles=[Patch(color=c, label=n) for n, c in zip(MAP_CLASSES, MAP_COLOURS)], loc="lower center",
               ncol=3, fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure_atomically(fig, path, dpi=90)
    plt.close(fig)


def gallery_picks(histories: list[int], count: int) -> list[int]:
    """Positions of the samples a gallery shows, in the order shown: the first sample of the
    shortest radar history (a scene's first key frame) beside the first of the longest (full
    history) when they differ, then samples evenly spaced through the split."""
    if not histories or count < 1:
        return []
    picks = [histories.index(min(histories)), histories.index(max(histories))]
    picks += range(0, len(histories), max(1, len(histories) // count))
    return list(dict.fromkeys(picks))[:count]


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    try:  # the CPU model, as /proc/cpuinfo names it
        model = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        model = platform.processor() or platform.machine()
    return f"{model} (CPU, {torch.get_num_threads()} threads)"


def time_forward(model: CaR1, batches: list[dict[str, Any]], device: torch.device, amp_dtype, modality: str | None,
                 samples: int, warmup: int) -> dict[str, Any]:
    """Milliseconds per sample as the field reports FPS: the forward alone (inputs already on
    the device, images warped), batch 1, no gradients, after ``warmup`` forwards, each timed
    between device synchronisations; ``samples`` forwards cycling through ``batches``."""
    if not batches:
        raise Car1InputError("--timing: the store has no samples to time")
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    times = []
    with torch.no_grad():
        for k in range(warmup + samples):
            batch = batches[k % len(batches)]
            sync()
            start = time.perf_counter()
            with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
                model(batch, modality=modality)
            sync()
            if k >= warmup:
                times.append(1000.0 * (time.perf_counter() - start))
    mean = statistics.fmean(times)
    h, w = batches[0]["images"].shape[-2:] if "images" in batches[0] else (None, None)
    return {"device": device_name(device), "ms_per_sample": mean, "ms_per_sample_median": statistics.median(times),
            "fps": 1000.0 / mean, "samples": samples, "warmup": warmup, "batch_size": 1,
            "amp": "bf16" if amp_dtype is torch.bfloat16 else "off", "image_size": [h, w], "torch": torch.__version__}


def write_gallery(items: list[dict[str, Any]], path: Path, title: str) -> None:
    """Prediction against ground truth per sample: forward up, left to the left."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # imshow draws mask[i, j] with rows i (x, forward) upwards (origin lower) and columns j (y)
    # along the horizontal axis, inverted so that +y (left) is on the left.
    extent = (GRID_200.y_range[0], GRID_200.y_range[1], GRID_200.x_range[0], GRID_200.x_range[1])
    fig, axes = plt.subplots(2, len(items), figsize=(3.2 * len(items), 6.6), squeeze=False)
    for col, item in enumerate(items):
        gt = np.ones((*GRID_200.shape, 3))
        gt[item["target"] > 0.5] = (0.1, 0.5, 1.0)
        gt[item["valid"] < 0.5] = (0.6, 0.6, 0.6)
        axes[0, col].imshow(gt, origin="lower", extent=extent)
        axes[1, col].imshow(item["prob"], origin="lower", extent=extent, vmin=0, vmax=1, cmap="magma")
        axes[1, col].contour(GRID_200.cell_centers_y(), GRID_200.cell_centers_x(), item["target"], levels=[0.5],
                             colors="cyan", linewidths=0.5)
        sweeps = item.get("sweeps")
        axes[0, col].set_title(item["token"][:8] + ("" if sweeps is None else f", {sweeps} radar sweep{'s' * (sweeps != 1)}"),
                               fontsize=8)
        for row in range(2):
            axes[row, col].invert_xaxis()
            axes[row, col].plot(0, 0, marker="^", color="red", markersize=5)
            axes[row, col].set_xlabel("y (m, left)")
            axes[row, col].set_ylabel("x (m, forward)")
    axes[0, 0].annotate("ground truth (grey: ignored)", (0, 1.12), xycoords="axes fraction", fontsize=9)
    axes[1, 0].annotate("prediction (cyan: truth outline)", (0, 1.04), xycoords="axes fraction", fontsize=9)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure_atomically(fig, path, dpi=90)
    plt.close(fig)


VARIANT_WORDS = {"vis40": "visibility >= 2, token-1 cells ignored", "all": "all visibilities, nothing ignored"}


def format_map_table(results: dict[str, Any]) -> str:
    """The map layers' IoU per class: at 0.5 and at the class's best threshold (chosen on this
    split), the means, and at 0.5 by distance band."""
    iou, best, bands = results["map_iou"], results["map_best_threshold"], results["map_iou_by_distance"]
    header = (f"map IoU (%) on {results['samples']} samples of {results['store']}, {results['map_labels']} map labels"
              + (f" ({results['drop']} dropped)" if results.get("drop") else ""))
    width = max(len("mean (mIoU)"), *(len(name) for name in iou))
    lines = [header, "-" * len(header),
             f"{'class':<{width}}  {'@0.50':>6}  {'@max':>6}  {'at':>4}  " + "  ".join(f"{b:>7}" for b in bands)]

    def cell(value: float) -> str:
        return f"{value:6.2f}" if value == value else "   n/a"

    for name, by_threshold in iou.items():
        lines.append(f"{name:<{width}}  {cell(by_threshold['0.50'])}  {cell(by_threshold[f'{best[name]:.2f}'])}  "
                     f"{best[name]:4.2f}  " + "  ".join(f" {cell(b['iou@0.5'][name])}" for b in bands.values()))
    lines.append(f"{'mean (mIoU)':<{width}}  {cell(results['mIoU@0.5'])}  {cell(results['mIoU@max'])}        "
                 + "  ".join(f" {cell(b['mIoU@0.5'])}" for b in bands.values()))
    lines.append("@0.50: probability >= 0.5 (the CaR1 authors' metric); bands at 0.5, distance max(|x|, |y|)")
    lines.append("@max: each class at its best threshold of " + ", ".join(f"{t:.2f}" for t in results["map_thresholds"])
                 + ", chosen on this split itself (BEVFusion's headline; optimistic)")
    return "\n".join(lines)


def format_table(results: dict[str, Any]) -> str:
    """The vehicle table, and the map table below it for a checkpoint with map heads."""
    tables = [format_vehicle_table(results)] if "iou" in results else []
    return "\n\n".join(tables + ([format_map_table(results)] if "map_iou" in results else []))


def format_vehicle_table(results: dict[str, Any]) -> str:
    iou = results["iou"]
    protocol, variant = results.get("label_protocol", "exact"), results.get("label_variant", "vis40")
    rows = [(f"vehicle ({protocol} labels, {VARIANT_WORDS[variant]})", iou.get("vehicle")),
            (f"vehicle ({protocol} labels, all visibilities)", iou.get("vehicle_all"))]
    rows += [(f"  distance {k.split('@')[1]}", v) for k, v in iou.items() if k.startswith("vehicle@") and k.endswith("m")]
    rows += [(f"  {k.split('@')[1]}", v) for k, v in iou.items() if k.startswith("vehicle@") and not k.endswith("m")]
    samples = results.get("samples_by_radar_history", {})
    rows += [(f"  radar history {name} sweep{'s' * (name != '1')} ({samples.get(name, 0)} samples)", v)
             for name, v in results.get("iou_by_radar_history", {}).items()]
    width = max(len(name) for name, _ in rows)
    header = f"IoU on {results['samples']} samples of {results['store']}" + (f" ({results['drop']} dropped)" if results["drop"] else "")
    if results.get("radar_sweeps") is not None:
        header += f", newest {results['radar_sweeps']} radar sweep{'s' * (results['radar_sweeps'] != 1)}"
    lines = [header, "-" * len(header)]
    lines += [f"{name:<{width}}  {value:6.2f}" if value == value else f"{name:<{width}}     n/a" for name, value in rows]
    by_protocol = results.get("iou_protocols", {})
    if by_protocol:
        lines.append(f"{'label protocol':<{width}}  {'vis40':>6}  {'all':>6}")
        for name, values in by_protocol.items():
            cells = "  ".join(f"{values[v]:6.2f}" if values[v] == values[v] else "   n/a" for v in ("vis40", "all"))
            label = f"{name} (iou above)" if name == protocol else name
            lines.append(f"  {label:<{width - 2}}  {cells}")
    at = results.get("iou_at_threshold", {})
    if at:
        lines.append("vehicle at threshold " + " / ".join(at) + ":  " + " / ".join(
            f"{v:.2f}" if v == v else "n/a" for v in at.values()) + f"  (headline: {results['threshold']:.2f})")
    timing = results.get("timing")
    if timing:
        lines.append(f"forward: {timing['ms_per_sample']:.1f} ms/sample ({timing['fps']:.2f} FPS), median "
                     f"{timing['ms_per_sample_median']:.1f} ms; batch 1, {timing['amp']}, {timing['samples']} samples after "
                     f"{timing['warmup']} warm-up, on {timing['device']}")
    return "\n".join(lines)


def save_results(results: dict[str, Any], path: str | Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_text_atomically(path, json.dumps(results, indent=2))
