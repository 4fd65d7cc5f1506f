"""Image backbone weights, resolved to one local file (or random init) before a run writes anything.

:func:`resolve_image_weights` turns what the user asked for (``auto``, ``none``, ``timm``,
``timm:<tag>`` or a file path) into an :class:`ImageWeights`: the local weight file, its sha256
and where it came from. timm's pretrained weights are looked up in the local Hugging Face cache
first (no network), then downloaded when the hub is reachable; offline and not cached, it raises
one :class:`Car1InputError` line that says what is missing, where it looked and how to get it.
The resolved file is checked against the backbone (every tensor present, same shape), so a wrong
file fails here, not after the run folder has been written.

:func:`load_backbone_weights` loads such a file (a state dict of the *plain* timm model, as
``timm.create_model(name)`` has it, ``.safetensors`` or a torch file) strictly into the
``features_only`` backbone.
"""
from __future__ import annotations

import hashlib
import inspect
import os
import re
import threading
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from car1_data.errors import Car1InputError

from .config import ImageBackboneConfig

# timm's file names on the hub, in the order timm tries them (safetensors first).
HUB_FILENAMES = ("model.safetensors", "pytorch_model.bin")
# One metadata request to the hub before a download: its timeout, and the hard limit on the
# whole probe (DNS included). huggingface_hub's own download retries for ~25 s when offline.
HUB_PROBE_TIMEOUT_S = 4.0
HUB_PROBE_DEADLINE_S = 5.0
HUB_CLI = "hf download"  # huggingface_hub's CLI (>= 0.34; `huggingface-cli` before)
_CHUNK = 1 << 20
_TRUE = {"1", "ON", "YES", "TRUE"}


@dataclass(frozen=True)
class ImageWeights:
    """Resolved image backbone weights."""

    spec: str  # what the user asked for: "auto", "none", "timm", "timm:<tag>" or a file path
    source: str  # "none" (random init) | "file" (a local file) | "timm" (timm / Hugging Face cache)
    name: str  # the timm pretrained tag, the file path, or "random"
    path: str | None  # the resolved local weight file (None for random init)
    sha256: str | None  # sha256 hex of that file

    def describe(self) -> dict[str, Any]:
        """Plain JSON-able dict of the fields (for config.json and checkpoints)."""
        return asdict(self)


def resolve_image_weights(spec: str, image_cfg: ImageBackboneConfig) -> ImageWeights:
    """``spec`` -> :class:`ImageWeights` for the backbone ``image_cfg`` (its ``name``,
    ``out_indices`` and ``pretrained`` tag; its ``weights`` field is not read).

    ``auto``: ``image_cfg.pretrained`` if set, else random init. ``none``: random init.
    ``timm``: ``image_cfg.pretrained`` (error if empty). ``timm:<tag>``: that timm pretrained tag.
    Anything else: a local weight file, which must exist.
    """
    spec = os.fspath(spec).strip() if spec is not None else ""
    if not spec:
        raise Car1InputError("image weights are empty; use auto, none, timm, timm:<tag> or a weight file")
    if spec == "none" or (spec == "auto" and not image_cfg.pretrained):
        return ImageWeights(spec=spec, source="none", name="random", path=None, sha256=None)
    if spec in ("auto", "timm"):
        if not image_cfg.pretrained:
            raise Car1InputError(
                f"image weights 'timm': this preset's image backbone {image_cfg.name} has no pretrained weights "
                f"(its config's pretrained tag is empty); use --image-weights timm:<tag>{_tags_hint(image_cfg.name)}, "
                "a weight file, or none"
            )
        return _resolve_timm(spec, image_cfg.pretrained, image_cfg)
    if spec.startswith("timm:"):
        tag = spec[len("timm:"):].strip()
        if not tag:
            raise Car1InputError(f"image weights {spec!r} name no timm tag; use timm:<tag>{_tags_hint(image_cfg.name)}")
        return _resolve_timm(spec, tag, image_cfg)
    return _resolve_file(spec, image_cfg)


# --------------------------------------------------------------------------- local files


def _resolve_file(spec: str, image_cfg: ImageBackboneConfig) -> ImageWeights:
    path = os.path.abspath(os.path.expanduser(spec))
    if not os.path.isfile(path):
        what = "is a folder, not a file" if os.path.isdir(path) else "not found"
        raise Car1InputError(
            f"image weights file {path!r} {what} (--image-weights takes auto, none, timm, timm:<tag> or a weight file)"
        )
    check_weights_fit(path, image_cfg)
    return ImageWeights(spec=spec, source="file", name=path, path=path, sha256=sha256_file(path))


def sha256_file(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def read_weight_file(path: str | Path) -> dict[str, torch.Tensor]:
    """A state dict from a ``.safetensors`` or torch file (timm's reader: unwraps ``state_dict`` /
    ``model`` / EMA entries and a DDP ``module.`` prefix; torch files load with weights_only)."""
    from timm.models import load_state_dict

    try:
        state = load_state_dict(str(path), device="cpu")
    except Exception as err:  # torch / safetensors raise many types for a bad file
        message = f"could not read image weights file {str(path)!r} as a state dict ({_one_line(err)})"
        raise Car1InputError(message) from err
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise Car1InputError(f"image weights file {str(path)!r} is not a state dict of tensors")
    return state


# --------------------------------------------------------------------------- plain -> features_only


def _plain_name(feature_name: str, plain_names: set[str] | dict[str, Any]) -> str | None:
    """The plain-model name of a ``features_only`` tensor name: timm's feature wrapper flattens
    top-level Sequentials, so ``stages_0.blocks.1.x`` is ``stages.0.blocks.1.x`` in the plain model."""
    if feature_name in plain_names:
        return feature_name
    head, dot, rest = feature_name.partition(".")
    for i, ch in enumerate(head):
        if ch == "_":
            candidate = head[:i] + "." + head[i + 1:] + dot + rest
            if candidate in plain_names:
                return candidate
    return None


def map_to_backbone(
    plain_shapes: dict[str, Any], backbone_state: dict[str, torch.Tensor], label: str, arch: str
) -> dict[str, str]:
    """{backbone tensor name: plain-model name} for every backbone tensor, checking shapes.
    ``plain_shapes`` maps the file's names to tensors (or shapes). Raises one Car1InputError
    line when any backbone tensor is missing from the file or has another shape
    (``num_batches_tracked`` counters may be absent)."""
    mapping: dict[str, str] = {}
    bad: list[str] = []
    for name, tensor in backbone_state.items():
        plain = _plain_name(name, plain_shapes)
        if plain is None:
            if not name.endswith("num_batches_tracked"):
                bad.append(f"{name} missing")
            continue
        got = tuple(getattr(plain_shapes[plain], "shape", plain_shapes[plain]))
        if got != tuple(tensor.shape):
            bad.append(f"{plain} has shape {got}, the backbone needs {tuple(tensor.shape)}")
            continue
        mapping[name] = plain
    if bad:
        raise Car1InputError(
            f"image weights {label} do not fit timm's {arch} backbone: {len(bad)} of {len(backbone_state)} tensors "
            f"missing or of another shape (first: {bad[0]}); the file must be a state dict of "
            f"timm.create_model({arch!r})"
        )
    return mapping


def _feature_model(image_cfg: ImageBackboneConfig, device: str | torch.device) -> nn.Module:
    import timm

    with torch.device(device):
        return timm.create_model(
            image_cfg.name, pretrained=False, features_only=True, out_indices=tuple(image_cfg.out_indices)
        )


def check_weights_fit(path: str | Path, image_cfg: ImageBackboneConfig) -> None:
    """Raise Car1InputError unless the file holds every tensor of the backbone with its shape
    (the backbone is built on the meta device: no memory, no time)."""
    state = read_weight_file(path)
    map_to_backbone(state, _feature_model(image_cfg, "meta").state_dict(), f"file {str(path)!r}", image_cfg.name)


def load_backbone_weights(model: nn.Module, path: str | Path, arch: str) -> None:
    """Load a plain-model weight file into the ``features_only`` backbone ``model``, strictly:
    every backbone tensor comes from the file (num_batches_tracked counters may be absent)."""
    state = read_weight_file(path)
    own = model.state_dict()
    mapping = map_to_backbone(state, own, f"file {str(path)!r}", arch)
    result = model.load_state_dict({name: state[plain] for name, plain in mapping.items()}, strict=False)
    left = [k for k in result.missing_keys if not k.endswith("num_batches_tracked")]
    if left or result.unexpected_keys:  # cannot happen after map_to_backbone; keep the load honest
        raise RuntimeError(f"backbone load left {left[:3]} missing, {result.unexpected_keys[:3]} unexpected")


# --------------------------------------------------------------------------- timm / Hugging Face hub


def hub_cache_dir() -> str:
    """The Hugging Face hub cache as huggingface_hub resolves it, read from os.environ now
    (huggingface_hub.constants reads it once, at import)."""
    env = os.environ
    path = env.get("HF_HUB_CACHE") or env.get("HUGGINGFACE_HUB_CACHE")
    if not path:
        home = env.get("HF_HOME") or os.path.join(
            env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "huggingface"
        )
        path = os.path.join(home, "hub")
    return os.path.expandvars(os.path.expanduser(path))


def hub_offline() -> bool:
    """HF_HUB_OFFLINE (or TRANSFORMERS_OFFLINE) in os.environ now; huggingface_hub's import-time
    value when neither is set."""
    value = os.environ.get("HF_HUB_OFFLINE") or os.environ.get("TRANSFORMERS_OFFLINE")
    if value is not None:
        return value.strip().upper() in _TRUE
    import huggingface_hub.constants

    return bool(huggingface_hub.constants.HF_HUB_OFFLINE)


def _tags_hint(arch: str) -> str:
    import timm

    tags = timm.list_pretrained(f"{arch}.*")
    return f" (timm has: {', '.join(tags)})" if tags else f" (timm has no pretrained {arch})"


def _timm_cfg(tag: str, image_cfg: ImageBackboneConfig) -> Any:
    """timm's PretrainedCfg for ``tag`` ("arch.tag", a bare tag of the backbone's architecture,
    or an architecture name for its default tag)."""
    from timm.models import get_pretrained_cfg

    candidates = [tag] if "." in tag else [f"{image_cfg.name}.{tag}", tag]
    for name in candidates:
        try:
            cfg = get_pretrained_cfg(name)
        except RuntimeError:  # a known architecture with an unknown tag
            cfg = None
        if cfg is not None:
            return cfg
    raise Car1InputError(f"timm has no pretrained weights {tag!r}{_tags_hint(image_cfg.name)}")


def _resolve_timm(spec: str, tag: str, image_cfg: ImageBackboneConfig) -> ImageWeights:
    cfg = _timm_cfg(tag, image_cfg)
    full = f"{cfg.architecture}.{cfg.tag}" if cfg.tag else cfg.architecture
    if cfg.architecture != image_cfg.name:
        raise Car1InputError(
            f"image weights {spec!r} are timm's {full}, for {cfg.architecture}, but the image backbone is "
            f"{image_cfg.name}; use timm:<tag>{_tags_hint(image_cfg.name)}"
        )
    if not cfg.hf_hub_id or cfg.custom_load:
        raise Car1InputError(
            f"timm's pretrained {full} is not a Hugging Face hub state dict car1 can fetch"
            f"{' (url ' + cfg.url + ')' if cfg.url else ''}; download it yourself and pass --image-weights FILE, "
            "or --image-weights none to train from random init"
        )
    repo, _, revision = cfg.hf_hub_id.partition("@")
    revision = revision or None
    filenames = _hub_filenames(cfg.hf_hub_filename)
    cache = hub_cache_dir()

    path = _find_in_cache(repo, filenames, cache, revision)
    if path is None:
        if hub_offline():
            reason = "HF_HUB_OFFLINE is set"
        else:
            path, reason = _download(repo, filenames, cache, revision)
        if path is None:
            raise Car1InputError(
                f"image weights {spec!r}: timm's pretrained {full} (Hugging Face repo {repo}, file "
                f"{' or '.join(filenames)}) is not in the Hugging Face cache {cache} and could not be downloaded "
                f"({reason}); on a machine with network run `{HUB_CLI} {repo} {filenames[0]}` and copy the folder "
                f"models--{repo.replace('/', '--')} from its cache (default ~/.cache/huggingface/hub) into {cache} "
                f"(or point HF_HUB_CACHE at a copy), or pass --image-weights FILE (a weight file of timm's "
                f"{image_cfg.name}), or --image-weights none to train from random init"
            )
    sha = sha256_file(path)
    _check_blob_hash(path, sha)
    check_weights_fit(path, image_cfg)
    return ImageWeights(spec=spec, source="timm", name=full, path=path, sha256=sha)


def _hub_filenames(hf_hub_filename: str | None) -> tuple[str, ...]:
    if not hf_hub_filename:
        return HUB_FILENAMES
    if hf_hub_filename.endswith(".bin"):  # timm tries a safetensors twin first
        twin = "model.safetensors" if hf_hub_filename == "pytorch_model.bin" else hf_hub_filename[:-4] + ".safetensors"
        return (twin, hf_hub_filename)
    return (hf_hub_filename,)


def _find_in_cache(repo: str, filenames: tuple[str, ...], cache: str, revision: str | None) -> str | None:
    from huggingface_hub import try_to_load_from_cache

    for filename in filenames:
        found = try_to_load_from_cache(repo, filename, cache_dir=cache, revision=revision)
        if isinstance(found, str) and os.path.isfile(found):
            return found
    return None


def _download(repo: str, filenames: tuple[str, ...], cache: str, revision: str | None) -> tuple[str | None, str]:
    """(path, "") after a download, or (None, why not). One bounded metadata request per file
    name first: huggingface_hub's own download retries for ~25 s when the hub is unreachable."""
    from huggingface_hub import hf_hub_download

    reason = "not found on the hub"
    for filename in filenames:
        status, reason = _probe(repo, filename, revision)
        if status == "missing":
            continue
        if status != "ok":
            return None, reason
        try:
            path = hf_hub_download(
                repo, filename, revision=revision, cache_dir=cache, etag_timeout=HUB_PROBE_TIMEOUT_S
            )
        except Exception as err:  # network, disk, auth: all mean "not downloaded"
            return None, f"download failed: {_one_line(err)}"
        return str(path), ""
    return None, reason


def _probe(repo: str, filename: str, revision: str | None) -> tuple[str, str]:
    """("ok" | "missing" | "unreachable", reason) from one HEAD request, in a daemon thread so
    that even a hanging DNS lookup cannot hold the caller past HUB_PROBE_DEADLINE_S."""
    from huggingface_hub import get_hf_file_metadata, hf_hub_url

    try:
        from huggingface_hub.errors import EntryNotFoundError
    except ImportError:  # older huggingface_hub
        from huggingface_hub.utils import EntryNotFoundError

    kwargs: dict[str, Any] = {"timeout": HUB_PROBE_TIMEOUT_S}
    if "retry_on_errors" in inspect.signature(get_hf_file_metadata).parameters:
        kwargs["retry_on_errors"] = False
    url = hf_hub_url(repo, filename, revision=revision)
    outcome: list[tuple[str, str]] = []

    def run() -> None:
        try:
            get_hf_file_metadata(url, **kwargs)
            outcome.append(("ok", ""))
        except EntryNotFoundError:
            outcome.append(("missing", f"{filename} not found in {repo}"))
        except Exception as err:  # connection, DNS, timeout, HTTP errors
            outcome.append(("unreachable", f"the hub request failed: {_one_line(err)}"))

    thread = threading.Thread(target=run, name="car1-hub-probe", daemon=True)
    thread.start()
    thread.join(HUB_PROBE_DEADLINE_S)
    if not outcome:
        return "unreachable", f"the hub did not answer within {HUB_PROBE_DEADLINE_S:g} s"
    return outcome[0]


def _check_blob_hash(path: str, sha: str) -> None:
    """The hub cache stores LFS files as blobs/<sha256>: a mismatch means a damaged file."""
    blob = os.path.basename(os.path.realpath(path))
    if re.fullmatch(r"[0-9a-f]{64}", blob) and blob != sha:
        raise Car1InputError(
            f"cached image weights {path!r} are damaged (sha256 {sha}, the hub's is {blob}); delete the file and "
            "its blob and resolve again"
        )


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    text = text if len(text) <= 200 else text[:197] + "..."
    return f"{type(err).__name__}: {text}" if text else type(err).__name__
