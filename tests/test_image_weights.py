"""Image backbone weights: resolution (auto / none / timm / timm:<tag> / a file) to one local
file before anything is written, the Hugging Face cache looked up without network, one-line
errors offline, and the backbone built from the resolved file holding exactly its tensors."""
from __future__ import annotations

import hashlib
import json
import re
import time

import pytest
import timm
import torch
from safetensors.torch import save_file

from car1_data.errors import Car1InputError
from car1_model import preset
from car1_model.network.config import ImageBackboneConfig
from car1_model.network.image_backbone import create_backbone
from car1_model.network.image_weights import ImageWeights, resolve_image_weights

B0 = ImageBackboneConfig(name="efficientvit_b0", pretrained="")
B0_TAG = "efficientvit_b0.r224_in1k"


@pytest.fixture(scope="module")
def b0_state() -> dict[str, torch.Tensor]:
    """A state dict of the plain timm efficientvit_b0, seeded away from timm's default init."""
    torch.manual_seed(1234)
    model = timm.create_model("efficientvit_b0", pretrained=False)
    with torch.no_grad():  # BN statistics and affine parameters too, so every tensor is distinctive
        for name, tensor in model.state_dict().items():
            if name.endswith("running_var"):
                tensor.copy_(torch.rand_like(tensor) + 0.5)
            elif tensor.is_floating_point():
                tensor.copy_(torch.randn_like(tensor) * 0.1)
    return {k: v.clone() for k, v in model.state_dict().items()}


@pytest.fixture
def offline_empty_cache(tmp_path, monkeypatch):
    cache = tmp_path / "hf-cache"
    cache.mkdir()
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    return cache


def sha256(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def plain_name(feature_name: str) -> str:
    """timm's feature wrapper flattens the top-level Sequentials: stages_0 is stages.0, stem_res0 is stem.res0."""
    return re.sub(r"^(stages|stem)_", r"\1.", feature_name)


def assert_backbone_holds(backbone: torch.nn.Module, state: dict[str, torch.Tensor]) -> None:
    matched = 0
    for name, tensor in backbone.state_dict().items():
        if name.endswith("num_batches_tracked"):
            continue
        expected = state[plain_name(name)]
        assert torch.equal(tensor, expected), name
        matched += 1
    params = dict(backbone.named_parameters())
    assert all(torch.equal(p, state[plain_name(n)]) for n, p in params.items())
    assert len(params) > 100 and matched > 150, (len(params), matched)  # b0: 129 parameters, 180 tensors


def one_line_error(excinfo) -> str:
    message = str(excinfo.value)
    assert "\n" not in message and message.strip() == message
    return message


# --------------------------------------------------------------------------- local files


def test_local_file_is_resolved_and_loaded(tmp_path, b0_state):
    path = tmp_path / "b0.pth"
    torch.save(b0_state, path)
    resolved = resolve_image_weights(str(path), B0)
    assert (resolved.source, resolved.name, resolved.path) == ("file", str(path), str(path))
    described = resolved.describe()
    assert json.loads(json.dumps(described)) == described
    assert described == {"spec": str(path), "source": "file", "name": str(path), "path": str(path),
                         "sha256": sha256(path)}
    backbone = create_backbone(ImageBackboneConfig(name="efficientvit_b0", weights=resolved.path))
    assert_backbone_holds(backbone, b0_state)


def test_safetensors_file_and_wrong_files(tmp_path, b0_state):
    path = tmp_path / "b0.safetensors"
    save_file(b0_state, str(path))
    assert_backbone_holds(create_backbone(ImageBackboneConfig(name="efficientvit_b0", weights=str(path))), b0_state)
    # A file that does not fit the backbone fails at resolution (before a run writes anything),
    # not silently (timm's own features_only load is non-strict).
    broken = {k: v for k, v in b0_state.items() if not k.startswith("stages.3.")}
    torch.save(broken, tmp_path / "broken.pth")
    with pytest.raises(Car1InputError) as excinfo:
        resolve_image_weights(str(tmp_path / "broken.pth"), B0)
    assert "do not fit timm's efficientvit_b0" in one_line_error(excinfo)
    with pytest.raises(Car1InputError, match="do not fit"):
        create_backbone(ImageBackboneConfig(name="efficientvit_b0", weights=str(tmp_path / "broken.pth")))
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(Car1InputError) as excinfo:
        resolve_image_weights(str(tmp_path / "junk.pth"), B0)
    assert "could not read image weights file" in one_line_error(excinfo)


# --------------------------------------------------------------------------- timm / Hugging Face cache


def test_auto_offline_without_cache_is_one_quick_line(offline_empty_cache):
    full = preset("full").image
    assert full.pretrained == "efficientvit_l2.r384_in1k"
    start = time.perf_counter()
    with pytest.raises(Car1InputError) as excinfo:
        resolve_image_weights("auto", full)
    assert time.perf_counter() - start < 10
    message = one_line_error(excinfo)
    assert "efficientvit_l2.r384_in1k" in message and "--image-weights none" in message
    assert str(offline_empty_cache) in message and "hf download timm/efficientvit_l2.r384_in1k" in message
    assert "--image-weights FILE" in message


def test_hub_probe_that_hangs_is_cut_off(tmp_path, monkeypatch):
    """Online but the hub never answers (e.g. a DNS lookup that hangs): bounded, one line."""
    import huggingface_hub

    import car1_model.network.image_weights as iw

    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path))
    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    monkeypatch.setattr(iw, "HUB_PROBE_DEADLINE_S", 0.3)
    monkeypatch.setattr(huggingface_hub, "get_hf_file_metadata", lambda *a, **k: time.sleep(5))
    start = time.perf_counter()
    with pytest.raises(Car1InputError) as excinfo:
        resolve_image_weights("auto", preset("full").image)
    assert time.perf_counter() - start < 3
    assert "did not answer" in one_line_error(excinfo)


def fake_hub_cache(root, tag: str, state: dict[str, torch.Tensor]):
    """The layout huggingface_hub writes: models--timm--<tag>/refs/main and snapshots/<commit>/."""
    commit = "0123456789abcdef0123456789abcdef01234567"
    repo = root / f"models--timm--{tag}"
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(commit)
    snapshot = repo / "snapshots" / commit
    snapshot.mkdir(parents=True)
    save_file(state, str(snapshot / "model.safetensors"))
    return snapshot / "model.safetensors"


def test_timm_tag_resolves_from_the_hub_cache_without_network(tmp_path, monkeypatch, b0_state):
    import huggingface_hub

    def no_network(*args, **kwargs):
        raise AssertionError("the cache lookup must not touch the network")

    monkeypatch.setattr(huggingface_hub, "get_hf_file_metadata", no_network)
    monkeypatch.setattr(huggingface_hub, "hf_hub_download", no_network)
    file = fake_hub_cache(tmp_path / "hub", B0_TAG, b0_state)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))  # after huggingface_hub's import
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    resolved = resolve_image_weights(f"timm:{B0_TAG}", B0)
    assert resolved == ImageWeights(spec=f"timm:{B0_TAG}", source="timm", name=B0_TAG, path=str(file),
                                    sha256=sha256(file))
    backbone = create_backbone(ImageBackboneConfig(name="efficientvit_b0", weights=resolved.path))
    assert_backbone_holds(backbone, b0_state)
    # HF_HOME is honoured the same way (its hub/ folder), and a bare tag of the backbone's architecture works.
    monkeypatch.delenv("HF_HUB_CACHE")
    monkeypatch.setenv("HF_HOME", str(tmp_path))
    assert resolve_image_weights("timm:r224_in1k", B0).path == str(file)
    # The preset's tag, when it has one, is what auto and timm resolve to.
    with_tag = ImageBackboneConfig(name="efficientvit_b0", pretrained=B0_TAG)
    assert resolve_image_weights("auto", with_tag).path == str(file)
    assert resolve_image_weights("timm", with_tag).name == B0_TAG


def test_online_download_goes_through_hf_hub_download(tmp_path, monkeypatch, b0_state):
    """Not cached and online: one probe, then huggingface_hub's download into the same cache."""
    import huggingface_hub

    calls = []
    monkeypatch.setattr(huggingface_hub, "get_hf_file_metadata", lambda url, **kwargs: calls.append(url))

    def download(repo, filename, *, revision, cache_dir, etag_timeout):
        calls.append((repo, filename, cache_dir))
        return str(fake_hub_cache(tmp_path / "hub", B0_TAG, b0_state))

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", download)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    resolved = resolve_image_weights(f"timm:{B0_TAG}", B0)
    assert resolved.source == "timm" and resolved.path.endswith("model.safetensors")
    assert calls[1] == (f"timm/{B0_TAG}", "model.safetensors", str(tmp_path / "hub"))


# --------------------------------------------------------------------------- presets and errors


def test_tiny_auto_is_random_init_and_errors_are_one_line(tmp_path, offline_empty_cache):
    tiny = preset("tiny").image
    assert tiny.pretrained == ""
    assert resolve_image_weights("auto", tiny).describe() == {
        "spec": "auto", "source": "none", "name": "random", "path": None, "sha256": None}
    assert resolve_image_weights("none", preset("full").image).source == "none"
    with pytest.raises(Car1InputError) as excinfo:
        resolve_image_weights("timm", tiny)
    assert "no pretrained weights" in one_line_error(excinfo) and "efficientvit_b0" in str(excinfo.value)
    missing = tmp_path / "nowhere" / "b0.pth"
    with pytest.raises(Car1InputError) as excinfo:
        resolve_image_weights(str(missing), tiny)
    assert str(missing) in one_line_error(excinfo) and "not found" in str(excinfo.value)
    with pytest.raises(Car1InputError) as excinfo:  # weights of another architecture
        resolve_image_weights("timm:efficientvit_l2.r384_in1k", tiny)
    assert "efficientvit_b0" in one_line_error(excinfo)
    with pytest.raises(Car1InputError) as excinfo:
        resolve_image_weights("timm:no_such_tag", tiny)
    assert B0_TAG in one_line_error(excinfo)
    with pytest.raises(Car1InputError) as excinfo:  # create_backbone no longer downloads
        create_backbone(ImageBackboneConfig(name="efficientvit_b0", weights="timm"))
    assert "resolve_image_weights" in one_line_error(excinfo)
