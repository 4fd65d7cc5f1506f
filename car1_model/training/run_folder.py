"""The run folder of ``car1 train``: which settings make a run the same run, the decision to
resume it, atomic checkpoints, and its logs (metrics.jsonl, optional TensorBoard events).

A run folder holds ``config.json``, ``last.pt`` (saved every ``--checkpoint-every`` minutes and
at each epoch end), ``best.pt`` (best val vehicle IoU; map mIoU@0.5 for ``--task map``),
``metrics.jsonl`` (one row per optimiser step, validation, skipped step and resume),
``curves.png`` and, with tensorboard installed, ``tensorboard/``. Only rank 0 writes.
"""
from __future__ import annotations

import hashlib
import json
import math
import shutil
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from car1_data.errors import Car1InputError
from car1_data.files import write_atomically, write_text_atomically
from car1_data.store.layout import read_car1_attrs, stored_content_options

from .checkpoints import plain_checkpoint, read_checkpoint

# TrainConfig fields that define the run: the model, the data, the global sample order and the
# schedule. A resume must agree on all of them. The others (workers, loader, device, image warp,
# progress, --max-steps, --limit-val, checkpoint interval) may change between restarts, and so may
# the number of processes and the per-process batch, as long as the effective batch is the same.
# A new training option that changes what the network sees is one entry here and, with the value
# runs had before the option, one in VALUES_BEFORE_THE_OPTION (so older run folders resume as
# they were trained and refuse another value by name).
RUN_SETTINGS: tuple[str, ...] = (
    "preset", "mode", "image_weights", "train_split", "limit_train", "radar_filter", "input_scale", "seed",
    "epochs", "effective_batch", "lr", "weight_decay", "warmup_epochs", "grad_clip", "amp", "sync_bn", "label_protocol",
    "bev_flip", "modality_dropout", "sweep_dropout", "task", "map_labels", "map_loss",
)
# The value a run setting had before car1 had the option: a run folder from then was trained so
# (vehicles only: no map labels, no map loss).
VALUES_BEFORE_THE_OPTION: dict[str, Any] = {"label_protocol": "exact", "bev_flip": True, "modality_dropout": 0.0,
                                            "sweep_dropout": 0.0, "task": "vehicle", "map_labels": None, "map_loss": None}
# What every run of this car1 trains with and no option changes yet, recorded beside the settings
# so that config.json says it (none today: the task, the last one, became --task). An option that
# varies one joins RUN_SETTINGS (its value then replaces this one) and takes this value into
# VALUES_BEFORE_THE_OPTION.
RECIPE_CONSTANTS: dict[str, Any] = {}
CHECKPOINT_FORMAT = 2  # 2: sample position, run identity, metrics row count, skipped-step counters


def store_fingerprint(path: Path) -> str:
    """A store's identity independent of where it lies: the hash of its car1 attributes
    (options, sample count, grids, schema), which prepare writes once."""
    attrs = read_car1_attrs(path)
    return hashlib.sha256(json.dumps(attrs, sort_keys=True, default=str).encode()).hexdigest()[:16]


def recipe_fields(prefix: str, config: Any) -> dict[str, Any]:
    """Every field of dataclass ``config`` as ``prefix.field`` (tuples as lists, as JSON keeps
    them); none for ``config`` None (one that follows the run: not known before the resume)."""
    if config is None:
        return {}
    return {f"{prefix}.{k}": list(v) if isinstance(v, tuple) else v for k, v in asdict(config).items()}


def run_identity(cfg: Any, train_store: Path, recipe: dict[str, Any] | None = None) -> dict[str, Any]:
    """The settings a resumed run must share with the run in its folder, and everything else that
    makes the samples the network sees: ``recipe`` (name -> dataclass, e.g. the image and BEV
    augmentation configs in effect; None for one that follows the run) field by field, the
    training store's content options (``store.radar_sweeps``, ``store.radar_time_base``, ...)
    and its fingerprint. Settings of value None follow the run (not compared)."""
    identity = {**RECIPE_CONSTANTS, **{name: getattr(cfg, name) for name in RUN_SETTINGS}}
    for prefix, config in (recipe or {}).items():
        identity.update(recipe_fields(prefix, config))
    identity.update({f"store.{k}": v for k, v in stored_content_options(train_store).items()})
    identity["train_store"] = store_fingerprint(train_store)
    return identity


def stored_setting(identity: dict[str, Any], name: str) -> Any:
    """A setting of a stored run identity; one the run predates has its VALUES_BEFORE_THE_OPTION."""
    return identity.get(name, VALUES_BEFORE_THE_OPTION.get(name))


def _differences(stored: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """What differs. A setting the stored run predates is compared with the value it had then
    (VALUES_BEFORE_THE_OPTION), or else not at all (e.g. sync_bn: that run continues with this
    command's value); a current value None (an option not given, e.g. --labels) follows the run."""
    differs = []
    for name, value in current.items():
        if name not in stored and name not in VALUES_BEFORE_THE_OPTION or value is None:
            continue
        if stored_setting(stored, name) != value:
            differs.append(f"{name} {stored_setting(stored, name)!r} there, {value!r} here")
    return differs


def checkpoint_to_resume(out: Path, resume: str, identity: dict[str, Any]) -> dict[str, Any] | None:
    """``last.pt`` of ``out`` when this command continues that run, None for a fresh start.

    resume ``auto``: continue when last.pt exists and its run identity is this command's, start
    fresh in a folder without one; ``never``: refuse a folder that holds a run; ``require``:
    refuse a folder without one. A run of other settings is refused, naming what differs."""
    last = out / "last.pt"
    if not last.is_file():
        if resume == "require":
            raise Car1InputError(f"--resume require: no checkpoint {last}; start with --resume auto")
        return None
    if resume == "never":
        raise Car1InputError(f"--out {out}: holds a run already (last.pt); use --resume auto to continue it or choose another folder")
    try:
        checkpoint = read_checkpoint(last)  # data only: a planted object is refused before it runs
    except Car1InputError:
        raise
    except Exception as err:  # saves are atomic, so this is damage from outside
        raise Car1InputError(f"{last}: cannot be read ({type(err).__name__}: {err}); move it away to start again") from None
    if checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise Car1InputError(f"{last}: written by an older car1 (checkpoint format {checkpoint.get('format', 1)}, this car1 "
                             f"resumes {CHECKPOINT_FORMAT}); choose another --out, or evaluate it with car1 eval")
    differs = _differences(checkpoint["run_identity"], identity)
    if differs:
        raise Car1InputError(f"--out {out}: holds a run already with other settings ({'; '.join(differs)}); "
                             "repeat that run's settings to continue it, or choose another --out")
    return checkpoint


def save_atomically(payload: dict[str, Any], path: Path) -> None:
    """Write ``path`` so that it is always whole: a temporary file, fsync, then rename. Only
    tensors and plain values go in (:func:`plain_checkpoint`), so ``weights_only`` opens it."""
    payload = plain_checkpoint(payload)
    write_atomically(path, lambda f: torch.save(payload, f), fsync=True)  # a full disk: tmp removed, path as it was


def check_finite_state(model: torch.nn.Module) -> None:
    """Refuse to checkpoint non-finite weights (the step guard should make this unreachable)."""
    for name, tensor in model.state_dict().items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise RuntimeError(f"parameter or buffer {name} is not finite; not saving it over the last good checkpoint")


class MetricsLog:
    """metrics.jsonl, and TensorBoard events next to it when tensorboard is installed.

    ``keep_rows`` rows of an existing file are kept (a resumed run: the rows its checkpoint had
    seen), the rest dropped, so after any number of crashes and restarts every step has one row.
    """

    def __init__(self, out: Path, keep_rows: int, purge_step: int | None) -> None:
        """``purge_step`` None: a fresh run (whatever an earlier attempt left is dropped)."""
        self.path = out / "metrics.jsonl"
        kept = self.path.read_text().splitlines(keepends=True)[:keep_rows] if keep_rows and self.path.exists() else []
        if len(kept) < keep_rows:  # removed or cut by hand: the run goes on, its history is shorter
            print(f"car1 train: warning: {self.path} has {len(kept)} of the {keep_rows} rows its checkpoint saw",
                  file=sys.stderr)
        write_text_atomically(self.path, "".join(kept))
        self.rows = len(kept)
        self._file = open(self.path, "a")
        if purge_step is None:
            shutil.rmtree(out / "tensorboard", ignore_errors=True)
        self._tensorboard = _tensorboard_writer(out / "tensorboard", purge_step)

    def write(self, row: dict[str, Any]) -> None:
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()
        self.rows += 1
        if self._tensorboard is not None:
            for key, value in row.items():
                if key not in ("kind", "step", "epoch") and isinstance(value, (int, float)) and math.isfinite(value):
                    self._tensorboard.add_scalar(f"{row['kind']}/{key}", value, row["step"])
            self._tensorboard.flush()

    def close(self) -> None:
        self._file.close()
        if self._tensorboard is not None:
            self._tensorboard.close()


def _tensorboard_writer(log_dir: Path, purge_step: int | None):
    """A SummaryWriter when tensorboard is installed (``pip install car1[tensorboard]``), else
    None. ``purge_step``: a resumed run hides the events its checkpoint had not seen."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(log_dir), purge_step=purge_step)
