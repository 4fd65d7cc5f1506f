"""``car1 eval --corruptions``: the checkpoint scored under each sensor corruption and severity
(car1_data.training.corruptions), in the run's protocol (vis40) like the clean split, and the
mean resilience rate mRR = mean over corruptions and severities of corrupted / clean IoU
(RoboBEV's "RR"). docs/robustness.md defines the corruptions and gives the sources."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from tqdm import tqdm

from car1_data.files import save_figure_atomically
from car1_data.training.corruptions import CAMERA_CORRUPTIONS, MODALITY_CORRUPTIONS, RADAR_CORRUPTIONS, Corruption

from car1_model.network.car1 import CaR1
from .metrics import ProtocolIoU


def applicable(model: CaR1, name: str) -> bool:
    """Whether ``name`` changes what this model sees: a camera corruption needs a camera branch,
    a radar one a radar branch; dropping a modality needs the other one to fall back on."""
    has_camera, has_radar = model.camera is not None, model.radar is not None
    if name in CAMERA_CORRUPTIONS:
        return has_camera
    if name in RADAR_CORRUPTIONS:
        return has_radar
    return has_camera and has_radar  # "camera" / "radar": the branch dropped


def resilience(robustness: dict[str, dict[str, float]], clean: float) -> dict[str, Any]:
    """RoboBEV's resilience rate per corruption (mean over its severities of IoU / clean IoU)
    and mRR, their mean over every corruption and severity scored."""
    if not clean > 0:  # nothing to keep a rate of
        return {"rr": {name: float("nan") for name in robustness}, "mRR": float("nan")}
    rates = {name: [iou / clean for iou in by_severity.values()] for name, by_severity in robustness.items()}
    every = [r for values in rates.values() for r in values]
    return {"rr": {name: float(np.mean(values)) for name, values in rates.items()},
            "mRR": float(np.mean(every)) if every else float("nan")}


def run_suite(model: CaR1, names: tuple[str, ...], severities: tuple[int, ...], clean_iou: float, protocol: str,
              loader_for: Callable[[Corruption | None], Any], score: Callable[..., tuple[float, list]],
              modality_for: Callable[[str], str], progress: bool = True) -> dict[str, Any]:
    """Score every applicable corruption x severity. ``loader_for(corruption)`` gives the
    evaluation loader with the dataset corrupting each sample; ``score(loader, modality, desc)``
    the IoU (the run's protocol, vis40) and the gallery items; ``modality_for(name)`` the
    branch a whole-modality corruption leaves. The whole-modality ones have no severity: they
    are scored once and entered at every severity (so they weigh in mRR like the others)."""
    robustness: dict[str, dict[str, float]] = {}
    gallery_rows: dict[str, list] = {}
    skipped = [n for n in names if not applicable(model, n)]
    todo = [n for n in names if n not in skipped]
    for name in todo:
        if name in MODALITY_CORRUPTIONS:
            iou, shown = score(loader_for(None), modality_for(name), f"{name} dropped")
            robustness[name] = {str(s): iou for s in severities}
            gallery_rows[f"{name} dropped"] = shown
            continue
        robustness[name] = {}
        for severity in severities:
            iou, shown = score(loader_for(Corruption(name, severity)), None, f"{name} {severity}")
            robustness[name][str(severity)] = iou
            if severity == max(severities):
                gallery_rows[f"{name} {severity}"] = shown
    rates = resilience(robustness, clean_iou)
    return {"robustness": robustness, "robustness_clean": clean_iou, "robustness_protocol": f"{protocol} vis40",
            "robustness_severities": list(severities), "robustness_not_applicable": skipped,
            "resilience_rate": rates["rr"], "mRR": rates["mRR"], "_gallery_rows": gallery_rows}


def score_loader(model: CaR1, loader, device: torch.device, amp_dtype, protocol: str, to_device: Callable,
                 gallery_positions: set[int], modality: str | None = None, desc: str = "eval",
                 progress: bool = True) -> tuple[float, list[dict[str, np.ndarray]]]:
    """IoU (%) of ``protocol`` vis40 over the loader (batch 1), and the gallery items of the
    samples at ``gallery_positions``."""
    metric = ProtocolIoU((protocol,))
    shown = []
    final_size = loader.dataset.image_aug.final_size
    with torch.no_grad():
        for k, batch in enumerate(tqdm(loader, desc=desc, unit="sample", disable=not progress, leave=False,
                                       dynamic_ncols=True)):
            batch = to_device(batch, device, final_size)
            with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
                out = model(batch, modality=modality)
            metric.update(out["logits_200"], batch)
            if k in gallery_positions:
                shown.append(gallery_item(out, batch))
    return metric.results()[protocol]["vis40"], shown


def gallery_item(out: dict[str, torch.Tensor], batch: dict[str, Any]) -> dict[str, Any]:
    """What a gallery shows of a sample: probability, target, valid, token."""
    return {"prob": torch.sigmoid(out["logits_200"][0, 0].float()).cpu().numpy(),
            "target": batch["target_200"][0, 0].cpu().numpy(), "valid": batch["valid_200"][0, 0].cpu().numpy(),
            "token": batch["token"][0]}


def format_robustness(results: dict[str, Any]) -> str:
    """The console table: IoU per corruption and severity, its resilience rate, mRR."""
    severities = results["robustness_severities"]
    clean = results["robustness_clean"]
    width = max([len(n) for n in results["robustness"]] + [10])
    header = f"{'corruption':<{width}}  " + "  ".join(f"{'sev ' + str(s):>6}" for s in severities) + "      RR"
    lines = [f"robustness ({results['robustness_protocol']} IoU; clean {clean:.2f})", header, "-" * len(header)]
    for name, by_severity in results["robustness"].items():
        cells = "  ".join(f"{by_severity[str(s)]:6.2f}" for s in severities)
        lines.append(f"{name:<{width}}  {cells}  {100 * results['resilience_rate'][name]:5.1f}%")
    lines.append(f"mRR (mean corrupted / clean IoU over corruptions and severities): {100 * results['mRR']:.1f}%")
    if results["robustness_not_applicable"]:
        lines.append(f"not applicable to this {results.get('mode', '')} model: {', '.join(results['robustness_not_applicable'])}")
    return "\n".join(lines)


def write_robustness_gallery(rows: dict[str, list[dict[str, Any]]], path: Path, title: str) -> None:
    """One row per corruption (clean first): the predicted probability of the same samples,
    the truth outlined in cyan (forward up, left to the left, as write_gallery)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from car1_data.conventions import GRID_200

    rows = {label: items for label, items in rows.items() if items}
    columns = max(len(items) for items in rows.values())
    extent = (GRID_200.y_range[0], GRID_200.y_range[1], GRID_200.x_range[0], GRID_200.x_range[1])
    fig, axes = plt.subplots(len(rows), columns, figsize=(2.4 * columns, 2.5 * len(rows)), squeeze=False)
    for r, (label, items) in enumerate(rows.items()):
        for c in range(columns):
            ax = axes[r, c]
            ax.set_xticks([])
            ax.set_yticks([])
            if c >= len(items):
                ax.axis("off")
                continue
            item = items[c]
            ax.imshow(item["prob"], origin="lower", extent=extent, vmin=0, vmax=1, cmap="magma")
            ax.contour(GRID_200.cell_centers_y(), GRID_200.cell_centers_x(), item["target"], levels=[0.5],
                       colors="cyan", linewidths=0.4)
            ax.invert_xaxis()
            if r == 0:
                ax.set_title(item["token"][:8], fontsize=8)
        axes[r, 0].set_ylabel(label, fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure_atomically(fig, path, dpi=80)  # a full disk leaves no half PNG
    plt.close(fig)
