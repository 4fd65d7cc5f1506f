"""A checkpoint is data, never code: what car1 writes into one and how it opens one.

``torch.load(weights_only=False)`` unpickles arbitrary objects, and unpickling can call any
function (a file shared by a colleague or downloaded could run a command when opened). car1
opens every checkpoint with ``weights_only=True``, which admits tensors, containers and plain
values only, and writes nothing else into one: :func:`plain_checkpoint` converts what numpy gives
(arrays, scalars) and refuses any other object before it is saved.
"""
from __future__ import annotations

import pickle
import re
from collections import OrderedDict
from pathlib import Path, PurePath
from typing import Any

import numpy as np
import torch

from car1_data.errors import Car1InputError
from car1_model.network.car1 import CaR1
from car1_model.network.config import config_from_dict, config_to_dict

PLAIN_TYPES = (str, int, float, bool, type(None))  # exactly these: a subclass (an IntEnum) pickles as its class


def plain_checkpoint(value: Any, where: str = "checkpoint") -> Any:
    """``value`` with numpy arrays as tensors, numpy scalars and paths as Python values, dicts,
    lists and tuples rebuilt; TypeError naming the entry for any other object (a bug: the
    trainer must not put it there, since ``weights_only`` could not open the file)."""
    if isinstance(value, np.generic) and not isinstance(value, np.object_):  # np.float64 is also a float: first
        return value.item()
    if type(value) in PLAIN_TYPES or isinstance(value, torch.Tensor):  # tensors and parameters
        return value
    if isinstance(value, np.ndarray) and value.dtype != object:
        return torch.from_numpy(np.ascontiguousarray(value))
    if isinstance(value, PurePath):
        return str(value)
    if isinstance(value, dict):  # a state dict stays an OrderedDict with its _metadata (module versions)
        plain = OrderedDict() if isinstance(value, OrderedDict) else {}
        for k, v in value.items():
            plain[plain_checkpoint(k, where)] = plain_checkpoint(v, f"{where}[{k!r}]")
        if hasattr(value, "_metadata"):
            plain._metadata = plain_checkpoint(value._metadata, f"{where}._metadata")
        return plain
    if isinstance(value, (list, tuple)):
        items = [plain_checkpoint(v, f"{where}[{i}]") for i, v in enumerate(value)]
        return items if isinstance(value, list) else tuple(items)
    raise TypeError(f"{where}: a {type(value).__module__}.{type(value).__qualname__} is neither a tensor nor a plain "
                    "value; a checkpoint holds only those (weights_only loading)")


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The contents of ``path`` as data (``weights_only=True``). A file holding any
    other object is refused with a Car1InputError naming the object, before any of it runs.
    Other errors (a damaged or foreign file) are the caller's to word."""
    try:
        data = torch.load(str(path), map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        found = re.search(r"GLOBAL ([\w.]+)", str(err))
        what = f"a pickled {found.group(1)}" if found else "pickled objects"
        raise Car1InputError(
            f"{path}: holds {what}, not only tensors and plain values; car1 opens checkpoints as data only, since "
            "unpickling an object can run code. Use a checkpoint written by car1 train (or, if you trust its origin, "
            "re-save its tensors and plain values)") from None
    if not isinstance(data, dict):
        raise Car1InputError(f"{path}: holds a {type(data).__name__}, not a car1 checkpoint (a dict)")
    return data


def save_checkpoint(model: CaR1, path: str | Path, **extra: Any) -> None:
    """Model weights plus the config that rebuilds them."""
    torch.save(plain_checkpoint({"config": config_to_dict(model.cfg), "model": model.state_dict(), **extra}), str(path))


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[CaR1, dict[str, Any]]:
    """Rebuild the model from a :func:`save_checkpoint` file (image weights come from the file,
    so the backbone is built without downloading anything). Read as data only: a file holding
    any other object is refused (Car1InputError) before it can run."""
    data = read_checkpoint(path, map_location)
    try:
        cfg = config_from_dict(data["config"])
    except (ValueError, TypeError) as error:
        raise Car1InputError(f"{path}: its model config does not build with this car1 ({error})") from None
    cfg = config_from_dict({**config_to_dict(cfg), "image": {**config_to_dict(cfg)["image"], "weights": "none"}})
    model = CaR1(cfg)
    load_model_state(model, data["model"], path)
    return model, data


def load_model_state(model: CaR1, state: dict[str, torch.Tensor], path: str | Path) -> None:
    """``model.load_state_dict(state)``, or one line naming the checkpoint when its tensors do
    not fit the network its config builds (e.g. a checkpoint edited by hand)."""
    try:
        model.load_state_dict(state)
    except RuntimeError as error:
        first = str(error).strip().splitlines()
        detail = first[1].strip() if len(first) > 1 else first[0]
        raise Car1InputError(f"{path}: its weights do not fit the network its config describes ({detail})") from None
