"""Fault injection and recording for training tests, in this process or in every process a
test starts (``python -m cli train``, torchrun's workers): a ``sitecustomize.py`` that calls
``install_from_env`` reads ``CAR1_TEST_FAULTS`` (JSON) at interpreter start.

spec keys (all optional):
``nan_loss``: [[rank, epoch, micro], ...] the loss of that micro-step becomes NaN;
``inf_grad``: [[rank, epoch, micro], ...] at that optimiser step's clipping, one gradient
    element becomes inf (after DDP's all-reduce: only that rank sees it);
``drop_path``: a DropPath rate for the tiny preset's PTv3 (tiny has none);
``record``: a folder; each rank appends one JSON line per micro-step with its position,
    sample tokens and the DropPath masks drawn in the forward.
"""
from __future__ import annotations

import hashlib
import importlib.abc
import importlib.util
import json
import os
import sys
from pathlib import Path
from typing import Callable

ENV = "CAR1_TEST_FAULTS"

SITECUSTOMIZE = "import tests.faults\ntests.faults.install_from_env()\n"


def install_from_env() -> None:
    """Install the spec once car1_model.training.train is imported (processes that never train, such
    as torchrun's agent, never pay for importing it)."""
    if not os.environ.get(ENV):
        return
    spec = json.loads(os.environ[ENV])
    if "car1_model.training.train" in sys.modules:
        install(spec)
    else:
        sys.meta_path.insert(0, _InstallAfterImport(spec))


class _InstallAfterImport(importlib.abc.MetaPathFinder):
    def __init__(self, spec: dict) -> None:
        self.spec = spec

    def find_spec(self, name, path, target=None):
        if name != "car1_model.training.train":
            return None
        sys.meta_path.remove(self)
        module_spec = importlib.util.find_spec(name)
        execute = module_spec.loader.exec_module

        def exec_module(module):
            execute(module)
            install(self.spec)

        module_spec.loader.exec_module = exec_module
        return module_spec


def subprocess_env(tmp: Path, root: Path, spec: dict | None = None) -> dict[str, str]:
    """An environment for a test subprocess: one torch thread (bit-reproducible), the
    repository importable, and ``spec`` installed at interpreter start."""
    site = tmp / "site"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(SITECUSTOMIZE)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": f"{site}{os.pathsep}{root}"}
    env.pop(ENV, None)
    if spec:
        env[ENV] = json.dumps(spec)
    return env


def install(spec: dict) -> Callable[[], None]:
    """Patch the trainer as ``spec`` says; returns a function that undoes it."""
    import torch

    import car1_model.network.config as config
    import car1_model.training.train as train

    rank = int(os.environ.get("RANK", "0"))
    restart = int(os.environ.get("TORCHELASTIC_RESTART_COUNT", "0"))
    position = {"epoch": -1, "micro": -1}
    masks: list[str] = []
    undo: list[Callable[[], None]] = []

    def patch(owner, name, value):
        old = getattr(owner, name)
        setattr(owner, name, value)
        undo.append(lambda: setattr(owner, name, old))

    seed_layers = train.seed_stochastic_layers

    def seed_stochastic_layers(seed, rank_, epoch, micro):
        position.update(epoch=epoch, micro=micro)
        masks.clear()
        seed_layers(seed, rank_, epoch, micro)

    patch(train, "seed_stochastic_layers", seed_stochastic_layers)
    here = lambda: [rank, position["epoch"], position["micro"]]  # noqa: E731

    car1_loss = train.car1_loss
    record = Path(spec["record"]) if spec.get("record") else None

    def loss(outputs, batch, cfg):
        losses = car1_loss(outputs, batch, cfg)
        if here() in spec.get("nan_loss", []):
            losses = {**losses, "total": losses["total"] * float("nan")}
        if record is not None:
            row = {"rank": rank, "restart": restart, "epoch": position["epoch"], "micro": position["micro"],
                   "tokens": list(batch["token"]), "drop_path_masks": list(masks)}
            with open(record / f"rank{rank}.jsonl", "a") as f:
                f.write(json.dumps(row) + "\n")
        return losses

    patch(train, "car1_loss", loss)

    clip = torch.nn.utils.clip_grad_norm_

    def clip_grad_norm_(parameters, max_norm, *args, **kwargs):
        parameters = list(parameters)
        if here() in spec.get("inf_grad", []):
            parameters[3].grad.view(-1)[0] = float("inf")
        return clip(parameters, max_norm, *args, **kwargs)

    patch(torch.nn.utils, "clip_grad_norm_", clip_grad_norm_)

    if spec.get("drop_path"):
        from car1_model.network.layers import DropPath

        tiny = config.PRESETS["tiny"]
        patch(config, "PRESETS", {**config.PRESETS, "tiny": {**tiny, "ptv3": {**tiny["ptv3"], "drop_path": spec["drop_path"]}}})
        forward = DropPath.forward

        def drop_path_forward(self, x):
            y = forward(self, x)
            if self.training:  # which rows were dropped, as a short fingerprint
                dropped = (y == 0).all(dim=-1).to(torch.uint8).numpy().tobytes()
                masks.append(hashlib.sha256(dropped).hexdigest()[:16])
            return y

        patch(DropPath, "forward", drop_path_forward)

    def undo_all() -> None:
        for step in reversed(undo):
            step()

    return undo_all


def read_records(folder: Path) -> dict[tuple[int, int, int], dict]:
    """(rank, epoch, micro) -> the last record of that micro-step (a restarted run repeats
    what it redoes after its checkpoint; the last one is what the final weights saw)."""
    out = {}
    for path in sorted(folder.glob("rank*.jsonl")):
        for line in path.read_text().splitlines():
            row = json.loads(line)
            out[(row["rank"], row["epoch"], row["micro"])] = row
    return out
