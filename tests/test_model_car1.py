"""The assembled CaR1 network: shapes for the presets and all modes, gradients, determinism,
losses with the ignore mask, the authors' parameter counts, checkpoints (also car1 v1's) and
backbone weight options."""
from __future__ import annotations

import pytest
import timm
import torch

from car1_data.errors import Car1InputError
from car1_model import build_car1, car1_loss, count_parameters, load_checkpoint, preset, save_checkpoint
from car1_model.network.car1 import CameraBranch
from car1_model.network.config import PROSE_CAMERA, ImageBackboneConfig, config_from_dict, config_to_dict
from car1_model.network.deformable_attention import MSDeformAttention
from car1_model.network.image_backbone import create_backbone
from car1_model.training.losses import masked_bce, masked_dice
from car1_model.training.profiling import meta_model, split_forward
from car1_model.network.synthetic import synthetic_batch

IMAGE = (64, 160)
# The authors' network (santimontiel/bevradar, configs/models/camera_radar.yaml), counted from
# their modules (instantiated with shape-exact stand-ins for spconv / flash-attn); docs/model.md
# lists the blocks.
FULL_PARAMETERS = 101_865_354
AUTHORS_BEV_BLOCKS = {  # block -> trainable parameters in the authors' code
    "radar.ptv3": 5_588_064,  # layers/ptv3/model.py, ptv3_resconv.py's config
    "radar.neck": 6_424_832,  # ptv3_resconv.py: radar_bev_encoder 4,818,432 + radar_bev_bottleneck 1,606,400
    "fusion": 4_327_424,  # gated_fusion.py, in_channels [80, 256] -> 256
    "decoder": 32_084_930,  # attention_unet.py, 256 -> [384, 512, 768] -> 256
    "head": 1_180_929,  # segmentation_head.py at 256 channels
    "aux_head": 1_180_929,
}
# The camera branch (backbone, neck, image self-attention, LSS view transform), block by block
# (bevradar configs/models/camera_radar.yaml; docs/model.md): 51,078,246, the rest of the total.
AUTHORS_CAMERA_BLOCKS = {"backbone": 49_090_208, "neck": 1_476_608, "fpa": 460_544, "lss": 50_886}
AUTHORS_CAMERA = FULL_PARAMETERS - sum(AUTHORS_BEV_BLOCKS.values())
assert sum(AUTHORS_CAMERA_BLOCKS.values()) == AUTHORS_CAMERA == 51_078_246
FULL_V1_PARAMETERS = PROSE_FULL_PARAMETERS = 98_817_818  # car1's previous full (the paper's prose)
PROSE_CAMERA_COUNTS = {"backbone": 49_090_208, "neck": 2_000_384, "fpa": 1_465_152, "lss": 1_196_608}


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """The machine's two cores are shared with other work: one intra-op thread avoids the
    oversubscription that made these CPU-heavy tests 10-20x slower."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def tiny(mode: str = "fusion", seed: int = 0):
    torch.manual_seed(seed)
    return build_car1("tiny", mode=mode)


@pytest.fixture(scope="module")
def batch():
    return synthetic_batch(2, IMAGE, [150, 0], seed=1)  # the second sample has no radar points


@pytest.fixture(scope="module")
def small_batch():
    # The 256x256 BEV part costs the same at any image size; one sample halves it.
    return synthetic_batch(1, (32, 96), 120, seed=2)


@pytest.mark.parametrize("mode", ["fusion", "camera", "radar"])
def test_tiny_output_shapes_every_mode(mode, batch):
    model = tiny(mode).eval()
    if mode == "camera":  # a camera-only model has no radar parts and reads no radar keys
        assert model.radar is None
        batch = {k: v for k, v in batch.items() if not k.startswith("radar")}
    if mode == "radar":
        assert model.camera is None
        batch = {k: v for k, v in batch.items() if k.startswith("radar")}
    with torch.no_grad():
        out = model(batch)
    assert out["logits_200"].shape == (2, 1, 200, 200)
    assert out["aux_logits"].shape == (2, 1, 200, 200)  # the authors' aux head predicts at the 200 grid
    assert ("modality_weights" in out) == (mode == "fusion")
    assert all(torch.isfinite(v).all() for v in out.values())
    if mode == "fusion":  # the gates' channel means: a sigmoid after a ReLU lies in [0.5, 1)
        w = out["modality_weights"]
        assert w.shape == (2, 2, 256, 256) and bool((w >= 0.5).all()) and bool((w < 1).all())


def test_tiny_v1_keeps_car1_v1s_blocks(batch):
    torch.manual_seed(0)
    model = build_car1("tiny_v1").eval()
    assert type(model.radar.neck).__name__ == "PyramidAggregation" and type(model.fusion).__name__ == "AdaptiveFusion"
    assert type(model.decoder).__name__ == "AttentionUNet" and model.cfg.ptv3.tokens == "voxel_mean"
    with torch.no_grad():
        out = model(batch)
    assert out["logits_200"].shape == (2, 1, 200, 200) and out["aux_logits"].shape == (2, 1, 256, 256)
    w = out["modality_weights"]
    torch.testing.assert_close(w.sum(1), torch.ones_like(w[:, 0]))
    parts = car1_loss(out, batch, model.cfg.loss)  # the aux term against target_256
    torch.testing.assert_close(parts["aux_bce"], masked_bce(out["aux_logits"], batch["target_256"], batch["valid_256"]))


def test_fusion_model_runs_on_one_sensor_and_with_no_radar_at_all(batch):
    model = tiny().eval()
    empty = dict(batch, radar_points=torch.zeros(0, 3), radar_features=torch.zeros(0, 42), radar_offsets=torch.zeros(2, dtype=torch.long))
    with torch.no_grad():
        camera_only = model(batch, modality="camera")
        radar_only = model(batch, modality="radar")
        no_points = model(empty)
    assert "modality_weights" not in camera_only and "modality_weights" not in radar_only
    assert camera_only["logits_200"].shape == radar_only["logits_200"].shape == no_points["logits_200"].shape
    # untrained and in eval mode the logits sit at the prior within ~1e-5; batch statistics show the difference
    model.train()
    with torch.no_grad():
        difference = (model(batch, modality="camera")["logits_200"] - model(batch, modality="radar")["logits_200"]).abs()
    assert float(difference.mean()) > 0.01
    with pytest.raises(ValueError):
        tiny("camera")(batch, modality="radar")


def test_every_parameter_gets_a_gradient(batch):
    model = tiny().train()
    # Deformable attention starts with zero offset and attention-weight matrices, so the query
    # (and the level embedding inside it) has exactly zero gradient at initialisation: perturb them.
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, MSDeformAttention):
                m.sampling_offsets.weight.normal_(0, 0.01)
                m.attention_weights.weight.normal_(0, 0.01)
    loss = car1_loss(model(batch), batch)["total"]
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0]
    assert missing == []


def test_same_seed_same_model_and_outputs_in_training(small_batch):
    # Training mode exercises the random parts: PTv3's order shuffling (and drop path in full).
    outs = []
    for seed in (3, 3, 4):
        model = tiny(seed=seed).train()
        torch.manual_seed(100)
        with torch.no_grad():
            outs.append(model(small_batch)["logits_200"])
    assert torch.equal(outs[0], outs[1])
    assert not torch.allclose(outs[0], outs[2])


def test_radar_voxelisation_is_queued_before_the_camera_branch_same_outputs(small_batch):
    """forward voxelises the radar (the step's one host read) before it runs the camera branch,
    and gives exactly what camera branch, then the whole radar branch, give (training mode:
    the random draws of PTv3 and DropPath happen in the same order)."""
    model = tiny(seed=5).train()
    calls = []
    prepare, camera = model.radar.prepare, model.camera.forward
    model.radar.prepare = lambda *a: calls.append("radar.prepare") or prepare(*a)
    model.camera.forward = lambda *a: calls.append("camera") or camera(*a)
    torch.manual_seed(100)
    with torch.no_grad():
        out = model(small_batch)
    assert calls == ["radar.prepare", "camera"]
    del model.radar.prepare, model.camera.forward
    torch.manual_seed(100)
    with torch.no_grad():  # the order before: camera, then radar voxelised and encoded in one
        camera_bev = model.encode_camera(small_batch)
        radar_bev = model.radar(small_batch["radar_points"], small_batch["radar_features"], small_batch["radar_offsets"])
        expect = model.decode(camera_bev, radar_bev)
    for key in expect:
        assert torch.equal(out[key], expect[key]), key


def test_full_preset_bev_blocks_have_the_authors_parameter_counts():
    """Each BEV-side block of ``full`` at full width, counted on the meta device; the fusion with
    the authors' 80 camera channels (the LSS view transform's output)."""
    from car1_model.network.fusion import build_fusion

    cfg = preset("full")
    with torch.device("meta"):
        model = build_car1(cfg, mode="radar")  # the BEV side without the camera branch
        fusion = build_fusion(80, cfg.radar_bev.out_channels, cfg.fusion)
    counts = {"radar.ptv3": count_parameters(model.radar.ptv3), "radar.neck": count_parameters(model.radar.neck),
              "fusion": count_parameters(fusion), "decoder": count_parameters(model.decoder),
              "head": count_parameters(model.head), "aux_head": count_parameters(model.aux_head)}
    assert counts == AUTHORS_BEV_BLOCKS


def test_full_preset_shapes_and_parameter_count():
    model = build_car1("full").eval()
    assert count_parameters(model.camera) == AUTHORS_CAMERA
    assert count_parameters(model) == FULL_PARAMETERS
    b = synthetic_batch(2, IMAGE, [300, 0], seed=2)
    out = split_forward(model, meta_model(model), b)  # dense parts shape-only, PTv3 for real
    assert out["logits_200"].shape == (2, 1, 200, 200)
    assert out["aux_logits"].shape == (2, 1, 200, 200)
    assert out["modality_weights"].shape == (2, 2, 256, 256)


def test_full_v1_preset_is_car1s_previous_network():
    with torch.device("meta"):
        assert count_parameters(build_car1("full_v1")) == FULL_V1_PARAMETERS


def camera_block_counts(branch: CameraBranch) -> dict[str, int]:
    return {
        "backbone": count_parameters(branch.backbone.backbone),
        "neck": count_parameters(branch.backbone.fpn),
        "fpa": count_parameters(branch.deformable),
        "lss": count_parameters(branch.view),
    }


def test_full_camera_blocks_have_the_authors_parameter_counts():
    """Built on the meta device (shapes only): the authors' counts block by block, and the
    blocks of the paper's prose (the old `full`) still selectable with theirs."""
    with torch.device("meta"):
        authors = CameraBranch(preset("full"))
        prose = CameraBranch(preset("full", **PROSE_CAMERA))
    assert camera_block_counts(authors) == AUTHORS_CAMERA_BLOCKS
    assert all(p.requires_grad for p in authors.parameters())
    assert authors.out_channels == 80 and authors.backbone.out_levels == 2
    assert camera_block_counts(prose) == PROSE_CAMERA_COUNTS and prose.out_channels == 256
    # the authors' out_indices (-3, -2, -1) are the same three of efficientvit_l2's four levels
    with torch.device("meta"):
        theirs = create_backbone(ImageBackboneConfig(out_indices=(-3, -2, -1)))
    assert theirs.feature_info.channels() == authors.backbone.backbone.feature_info.channels() == [128, 256, 512]
    assert theirs.feature_info.reduction() == [8, 16, 32]


TINY_PROSE_CAMERA = {"image": {"neck": "fpn"}, "deformable": {"kind": "detr", "layers": 1},
                     "view": {"kind": "projection", "z_bins": 4, "out_channels": 16}}  # PROSE_CAMERA at tiny widths


@pytest.mark.parametrize("overrides", [TINY_PROSE_CAMERA, {"view": TINY_PROSE_CAMERA["view"]}])
def test_tiny_with_the_prose_camera_blocks_runs(overrides, small_batch):
    model = tiny_with(mode="camera", **overrides)
    bev = model.encode_camera(small_batch)
    assert bev.shape == (1, model.cfg.view.out_channels, 256, 256)
    out = model(small_batch)
    out["logits_200"].mean().backward()
    assert all(p.grad is not None for p in model.camera.parameters())


def tiny_with(**overrides):
    torch.manual_seed(0)
    return build_car1("tiny", **overrides)


def test_configs_written_before_the_camera_choices_rebuild_the_prose_blocks():
    """An old checkpoint's config (no schema, no image.neck / deformable.kind / view.kind) is the
    old `full`, camera included; full_v1 is the old full with the prose camera."""
    old = config_to_dict(preset("full_v1"))
    del old["schema"], old["image"]["neck"], old["deformable"]["kind"], old["view"]["kind"]
    assert config_from_dict(old) == preset("full_v1")
    assert preset("full_v1").view.kind == "projection" and preset("full_v1").image.neck == "fpn"
    assert preset("full_v1").deformable.kind == "detr" and preset("tiny_v1").view.kind == "projection"
    assert config_from_dict(config_to_dict(preset("full"))) == preset("full")


def test_bf16_autocast_forward_is_finite(small_batch):
    model = tiny().eval()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(small_batch)
    assert out["logits_200"].shape == (1, 1, 200, 200) and torch.isfinite(out["logits_200"].float()).all()


# --------------------------------------------------------------------------- losses


def test_loss_ignores_masked_cells_and_rewards_the_truth(batch):
    target, valid = batch["target_200"], batch["valid_200"]
    logits = torch.randn_like(target)
    changed = torch.where(valid > 0, logits, logits + 50.0)  # only ignored cells change
    assert torch.equal(masked_bce(logits, target, valid), masked_bce(changed, target, valid))
    assert torch.equal(masked_dice(logits, target, valid), masked_dice(changed, target, valid))
    assert masked_bce(changed, target, torch.ones_like(valid)) != masked_bce(logits, target, torch.ones_like(valid))
    perfect = {"logits_200": (target * 2 - 1) * 20, "aux_logits": (batch["target_256"] * 2 - 1) * 20}
    wrong = {"logits_200": -perfect["logits_200"], "aux_logits": -perfect["aux_logits"]}
    parts = car1_loss(perfect, batch)
    assert float(parts["total"]) < 0.01 and float(car1_loss(wrong, batch)["total"]) > 10
    torch.testing.assert_close(parts["total"], parts["bce"] + 0.4 * parts["aux_bce"] + parts["dice"])


# --------------------------------------------------------------------------- config, checkpoints, weights


def test_config_round_trips_and_rejects_unknown_fields():
    cfg = preset("tiny", mode="radar")
    assert config_from_dict(config_to_dict(cfg)) == cfg
    with pytest.raises(ValueError):
        preset("tiny", image={"nmae": "x"})
    with pytest.raises(ValueError):
        preset("tiny", mode="lidar")


# The config fields of car1 before schema 2 (today's v1 checkpoints hold exactly these).
V1_FIELDS = {
    "image": ("name", "out_indices", "pretrained", "weights", "fpn_channels"),
    "deformable": ("layers", "heads", "points", "ffn_channels", "dropout"),
    "view": ("z_bins", "z_range", "depth_range", "lift_channels", "out_channels"),
    "ptv3": ("in_channels", "grid_size", "z_min", "orders", "shuffle_orders", "stem_kernel", "cpe_kernel", "enc_depths",
             "enc_channels", "enc_heads", "enc_patch_size", "dec_depths", "dec_channels", "dec_heads", "dec_patch_size",
             "mlp_ratio", "drop_path"),
    "radar_bev": ("pyramid_channels", "neck_channels", "kernel_size", "out_channels"),
    "fusion": ("channels", "weight_hidden", "se_reduction"),
    "unet": ("channels",),
    "head": ("channels", "aux_channels", "prior_probability"),
    "loss": ("aux_weight", "dice_weight"),
}


def test_a_v1_checkpoint_loads_as_the_network_it_was_saved_from(tmp_path, small_batch):
    """A checkpoint of car1 v1 (config without schema or any new field, the radar neck's
    weights under "radar.pyramid") rebuilds car1 v1 and gives its outputs; weights that do not
    fit their config give one line naming the file."""
    torch.manual_seed(4)
    model = build_car1("tiny_v1").eval()
    full_dict = config_to_dict(model.cfg)
    old_config = {"mode": full_dict["mode"], **{block: {k: full_dict[block][k] for k in keys} for block, keys in V1_FIELDS.items()}}
    old_state = {k.replace("radar.neck.", "radar.pyramid."): v for k, v in model.state_dict().items()}
    torch.save({"config": old_config, "model": old_state, "step": 3}, tmp_path / "v1.pt")
    loaded, extra = load_checkpoint(tmp_path / "v1.pt")
    assert loaded.cfg == model.cfg and extra["step"] == 3
    with torch.no_grad():
        assert torch.equal(model(small_batch)["logits_200"], loaded.eval()(small_batch)["logits_200"])
    # a v1 config whose weights are of another network
    torch.save({"config": old_config, "model": tiny().state_dict()}, tmp_path / "mixed.pt")
    with pytest.raises(Car1InputError, match="mixed.pt: its weights do not fit") as error:
        load_checkpoint(tmp_path / "mixed.pt")
    assert "\n" not in str(error.value)


def test_checkpoint_round_trip(tmp_path, small_batch):
    model = tiny().eval()
    save_checkpoint(model, tmp_path / "m.pt", step=7)
    loaded, extra = load_checkpoint(tmp_path / "m.pt")
    loaded.eval()
    assert extra["step"] == 7 and loaded.cfg.mode == "fusion"
    with torch.no_grad():
        assert torch.equal(model(small_batch)["logits_200"], loaded(small_batch)["logits_200"])


def test_backbone_loads_a_local_checkpoint_file(tmp_path):
    torch.manual_seed(5)
    plain = timm.create_model("efficientvit_b0", pretrained=False)
    torch.save(plain.state_dict(), tmp_path / "b0.pth")
    loaded = create_backbone(ImageBackboneConfig(name="efficientvit_b0", weights=str(tmp_path / "b0.pth")))
    random = create_backbone(ImageBackboneConfig(name="efficientvit_b0", weights="none"))
    first_conv = plain.state_dict()["stem.in_conv.conv.weight"]
    got = [p for n, p in loaded.named_parameters() if n.endswith("in_conv.conv.weight")][0]
    assert torch.equal(got, first_conv)
    assert not torch.equal([p for n, p in random.named_parameters() if n.endswith("in_conv.conv.weight")][0], first_conv)


def test_backbone_weight_errors_are_clear(tmp_path, monkeypatch):
    with pytest.raises(Car1InputError, match="not found"):
        create_backbone(ImageBackboneConfig(name="efficientvit_b0", weights=str(tmp_path / "missing.pth")))
    import huggingface_hub.constants

    # Force huggingface_hub offline so this test is quick (and the same) with or without network.
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-cache"))
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "empty-cache"))
    with pytest.raises(Car1InputError, match="offline"):
        create_backbone(ImageBackboneConfig(name="efficientvit_b0", weights="timm"))


def test_untrained_model_predicts_the_prior_and_reads_uint8_images(small_batch):
    """The heads start at the configured prior (RetinaNet-style bias), and uint8 RGB images give
    the outputs of their ImageNet-normalised float version."""
    from car1_model.network.image_backbone import normalise_images

    model = tiny("camera").eval()
    mean = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)
    as_uint8 = (small_batch["images"] * std + mean).mul(255).round().clamp(0, 255).to(torch.uint8)
    reference = ((as_uint8.double() / 255 - mean.double()) / std.double()).float()  # independent formula
    torch.testing.assert_close(normalise_images(as_uint8), reference, atol=1e-5, rtol=0)
    with torch.no_grad():
        from_uint8 = model(dict(small_batch, images=as_uint8))
        from_float = model(dict(small_batch, images=reference))
    torch.testing.assert_close(from_uint8["logits_200"], from_float["logits_200"], atol=1e-4, rtol=0)
    prior = model.cfg.head.prior_probability
    for key in ("logits_200", "aux_logits"):
        assert abs(float(torch.sigmoid(from_uint8[key]).median()) - prior) < 0.5 * prior, key
    with pytest.raises(TypeError, match="uint8"):
        normalise_images(reference)
