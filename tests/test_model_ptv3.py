"""PTv3 parts against naive references: sparse conv vs dense conv3d, the sparse conv of points
that share cells vs a loop over spconv's algorithms, patch attention vs a per-patch loop,
serialisation codes vs slow per-point code, pooling, grid sampling and grid coordinates vs
loops."""
from __future__ import annotations

import itertools
import math

import pytest
import torch
import torch.nn.functional as F

from car1_model.network.config import PTv3Config, preset
from car1_model.network.ptv3 import (
    PointTransformerV3,
    SerializedAttention,
    SubMConv3d,
    build_level,
    grid_coordinates,
    grid_sample_points,
    hilbert_encode,
    max_pool_features,
    measure_levels,
    neighbour_table,
    offsets_to_batch,
    pool_clusters,
    serialization_code,
    shared_neighbour_table,
    z_order_encode,
)


def random_voxels(counts: list[int], extent: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Distinct random voxel coordinates per sample: (coords (N, 3), batch (N,))."""
    gen = torch.Generator().manual_seed(seed)
    coords, batch = [], []
    for b, n in enumerate(counts):
        flat = torch.randperm(extent**3, generator=gen)[:n]
        coords.append(torch.stack([flat // extent**2, (flat // extent) % extent, flat % extent], 1))
        batch.append(torch.full((n,), b, dtype=torch.long))
    return torch.cat(coords), torch.cat(batch)


# --------------------------------------------------------------------------- serialisation


def slow_morton(x: int, y: int, z: int, depth: int) -> int:
    code = 0
    for bit in range(depth):
        code |= ((x >> bit) & 1) << (3 * bit + 2)
        code |= ((y >> bit) & 1) << (3 * bit + 1)
        code |= ((z >> bit) & 1) << (3 * bit)
    return code


def test_z_order_matches_per_point_reference():
    coords, _ = random_voxels([300], 32, seed=1)
    codes = z_order_encode(coords, 5)
    expected = [slow_morton(*map(int, c), 5) for c in coords]
    assert codes.tolist() == expected


@pytest.mark.parametrize("depth", [1, 2, 3, 4])
def test_hilbert_is_a_face_adjacent_bijection(depth):
    side = 2**depth
    cube = torch.tensor(list(itertools.product(range(side), repeat=3)))
    codes = hilbert_encode(cube, depth)
    # Every index exactly once...
    assert torch.equal(codes.sort().values, torch.arange(side**3))
    # ...and walking the indices in order steps to a face neighbour every time (the Hilbert
    # property; the z-order curve fails it, which the next assert checks the test can see).
    walk = cube[codes.argsort()]
    assert (walk[1:] - walk[:-1]).abs().sum(1).eq(1).all()
    if depth > 1:
        z_walk = cube[z_order_encode(cube, depth).argsort()]
        assert not (z_walk[1:] - z_walk[:-1]).abs().sum(1).eq(1).all()


def test_hilbert_codes_nest_across_levels():
    # A parent cell's index is its children's index >> 3: pooled levels stay on the same curve.
    coords, _ = random_voxels([400], 16, seed=2)
    assert torch.equal(hilbert_encode(coords, 4) >> 3, hilbert_encode(coords >> 1, 3))


def test_trans_orders_swap_x_and_y_and_batch_is_the_top_key():
    coords, batch = random_voxels([50, 60], 16, seed=3)
    for base in ("z", "hilbert"):
        swapped = serialization_code(coords[:, [1, 0, 2]], batch, base, 4)
        assert torch.equal(serialization_code(coords, batch, base + "-trans", 4), swapped)
        order = serialization_code(coords, batch, base, 4).argsort()
        assert torch.equal(batch[order], batch.sort().values)  # samples stay contiguous


# --------------------------------------------------------------------------- sparse conv


@pytest.mark.parametrize("kernel", [3, 5])
def test_sparse_conv_matches_dense_conv3d_at_occupied_voxels(kernel):
    torch.manual_seed(0)
    extent, c_in, c_out = 7, 5, 4
    coords, batch = random_voxels([70, 40], extent, seed=4)
    feat = torch.randn(coords.shape[0], c_in, dtype=torch.float64)
    conv = SubMConv3d(c_in, c_out, kernel, bias=True).double()
    with torch.no_grad():
        conv.bias.normal_()
    sparse = conv(feat, neighbour_table(coords, batch, kernel))

    dense = torch.zeros(2, c_in, extent, extent, extent, dtype=torch.float64)
    dense[batch, :, coords[:, 0], coords[:, 1], coords[:, 2]] = feat
    weight = conv.weight.detach().view(kernel, kernel, kernel, c_in, c_out).permute(4, 3, 0, 1, 2)
    out = F.conv3d(dense, weight, conv.bias.detach(), padding=kernel // 2)
    expected = out[batch, :, coords[:, 0], coords[:, 1], coords[:, 2]]
    torch.testing.assert_close(sparse, expected, rtol=1e-10, atol=1e-10)


def spconv_subm_by_loops(coords: torch.Tensor, batch: torch.Tensor, feat: torch.Tensor, weight: torch.Tensor, kernel: int) -> torch.Tensor:
    """spconv 2's submanifold conv written as loops, for coordinates that may repeat
    (spconv/csrc/sparse/indices.py): a hash table coordinate -> point filled in index order, a
    later insert overwriting (the GPU's last writer, taken as the highest index); only the
    filter offsets up to the centre are queried, each hit also filling the mirrored offset.
    Kernels of more than 32 offsets run the Native algorithm (pair lists: an input hit by several
    queries joins every one), smaller ones MaskImplicitGemm (one input per output and offset,
    a later write overwriting). ``weight`` (k^3, C_in, C_out), offsets x slowest."""
    pad = kernel // 2
    offsets = list(itertools.product(range(-pad, pad + 1), repeat=3))
    kv, centre = len(offsets), len(offsets) // 2
    keys = [(int(b), *map(int, c)) for b, c in zip(batch, coords)]
    table = {}
    for i, key in enumerate(keys):
        table[key] = i
    n = len(keys)
    out = torch.zeros(n, weight.shape[2], dtype=feat.dtype)
    if kv > 32:  # Native: input i at filter k reaches the output at c_i - d_k
        for i, key in enumerate(keys):
            for k in range(centre + 1):
                if k == centre:
                    out[i] += feat[i] @ weight[k]
                    continue
                v = table.get((key[0], *(key[1 + a] - offsets[k][a] for a in range(3))))
                if v is not None:
                    out[v] += feat[i] @ weight[k]  # pair (input i, output v) at k
                    out[i] += feat[v] @ weight[kv - 1 - k]  # its mirror (input v, output i)
    else:  # MaskImplicitGemm: output i at filter k reads the point at c_i + d_k
        pairs = [[-1] * n for _ in range(kv)]
        for k in range(centre + 1):
            for i, key in enumerate(keys):
                if k == centre:
                    pairs[k][i] = i
                    continue
                v = table.get((key[0], *(key[1 + a] + offsets[k][a] for a in range(3))))
                if v is not None:
                    pairs[k][i] = v
                    pairs[kv - 1 - k][v] = i
        for k in range(kv):
            for i in range(n):
                if pairs[k][i] >= 0:
                    out[i] += feat[pairs[k][i]] @ weight[k]
    return out


@pytest.mark.parametrize("kernel", [3, 5])
def test_sparse_conv_of_points_sharing_cells_matches_spconvs_algorithm_by_loops(kernel):
    """The first PTv3 level of the authors' network: points, several per cell (a 4-cell cube per
    sample, so most cells hold several points, some one)."""
    gen = torch.Generator().manual_seed(11)
    coords = torch.randint(0, 4, (90, 3), generator=gen)
    batch = (torch.arange(90) >= 50).long()
    feat = torch.randn(90, 3, dtype=torch.float64, generator=gen)
    conv = SubMConv3d(3, 2, kernel, bias=False).double()
    table, cells = shared_neighbour_table(coords, batch, kernel)
    expected = spconv_subm_by_loops(coords, batch, feat, conv.weight.detach(), kernel)
    torch.testing.assert_close(conv(feat, table, cells), expected, rtol=1e-10, atol=1e-10)
    # distinct coordinates: the same as the ordinary submanifold conv
    unique, ub = random_voxels([40, 30], 6, seed=12)
    uf = torch.randn(70, 3, dtype=torch.float64, generator=gen)
    t2, c2 = shared_neighbour_table(unique, ub, kernel)
    torch.testing.assert_close(conv(uf, t2, c2), conv(uf, neighbour_table(unique, ub, kernel)), rtol=1e-10, atol=1e-10)


def test_grid_coordinates_start_at_the_batch_minimum_or_a_fixed_corner():
    gen = torch.Generator().manual_seed(13)
    xyz = torch.rand(200, 3, generator=gen, dtype=torch.float64).float() * 80 - 40
    low = [min(float(p[a]) for p in xyz) for a in range(3)]
    coords = grid_coordinates(xyz, 3.5, None)
    assert coords.tolist() == [[math.floor((float(p[a]) - low[a]) / 3.5) for a in range(3)] for p in xyz]
    corner = (-51.2, -51.2, -5.0)
    fixed = [[math.floor((float(p[a]) - corner[a]) / 3.5) for a in range(3)] for p in xyz]
    shift = [min(c[a] for c in fixed) for a in range(3)]
    assert grid_coordinates(xyz, 3.5, corner).tolist() == [[c[a] - shift[a] for a in range(3)] for c in fixed]


def test_level_sizes_count_points_at_level0_for_point_tokens():
    coords, batch = random_voxels([30, 0, 20], 8, seed=14)
    coords, batch = torch.cat([coords, coords[:7]]), torch.cat([batch, batch[:7]])
    sizes = measure_levels(coords, batch, 3, 3, points_at_level0=True)
    assert sizes.counts[0] == (37, 0, 20)
    assert sizes.counts[1] == measure_levels(coords, batch, 3, 3).counts[1]


def test_point_tokens_equal_voxel_means_when_no_cell_is_shared_and_merge_at_the_first_pooling():
    """With one point per cell, PTv3 on points is PTv3 on voxel means (same weights); with
    shared cells the output is per point, finite, and samples still do not mix."""
    torch.manual_seed(0)
    cfg = preset("tiny").ptv3
    points_net = PointTransformerV3(cfg).eval()
    voxel_net = PointTransformerV3(PTv3Config(**{**cfg.__dict__, "tokens": "voxel_mean"})).eval()
    voxel_net.load_state_dict(points_net.state_dict())
    coords, batch = random_voxels([60, 45], 12, seed=15)
    feat = torch.randn(105, cfg.in_channels)
    with torch.no_grad():
        a = points_net(feat, coords, batch, 2)
        b = voxel_net(feat, coords, batch, 2)
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    shared_coords, shared_batch = torch.cat([coords, coords[:30]]), torch.cat([batch, batch[:30]])
    shared_feat = torch.cat([feat, torch.randn(30, cfg.in_channels)])
    with torch.no_grad():
        out = points_net(shared_feat, shared_coords, shared_batch, 2)
        first = shared_batch == 0
        alone = points_net(shared_feat[first], shared_coords[first], torch.zeros(int(first.sum()), dtype=torch.long), 1)
    assert out.shape == (135, cfg.out_channels) and torch.isfinite(out).all()
    torch.testing.assert_close(out[first], alone, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(out[:30], out[105:])  # two tokens of one cell keep their own features


# --------------------------------------------------------------------------- patch attention


def naive_patch_attention(attn: SerializedAttention, feat: torch.Tensor, order: torch.Tensor, batch: torch.Tensor, k: int) -> torch.Tensor:
    """Loop over samples and patches: each run of K serialised points attends within its patch; a
    short last patch attends to the sample's final K points; a sample under K points is one patch."""
    n, c = feat.shape
    heads, dh = attn.heads, c // attn.heads
    q, key, v = attn.qkv(feat).split(c, dim=1)
    out = torch.zeros(n, c, dtype=feat.dtype)
    for b in batch.unique().tolist():
        seq = [int(i) for i in order if batch[i] == b]
        for start in range(0, len(seq), k):
            chunk = seq[start : start + k]
            context = chunk if len(chunk) == k or len(seq) < k else seq[len(seq) - k :]
            for h in range(heads):
                sl = slice(h * dh, (h + 1) * dh)
                scores = q[chunk, sl] @ key[context, sl].T / math.sqrt(dh)
                out[chunk, sl] = scores.softmax(-1) @ v[context, sl]
    return attn.proj(out)


def test_patch_attention_matches_per_patch_loop():
    torch.manual_seed(0)
    counts = [21, 5, 0, 16]  # a partial last patch, a sample below K, an empty one, an exact multiple
    coords, batch = random_voxels(counts, 8, seed=5)
    level = build_level(coords, batch, len(counts), ("hilbert", "z"), shuffle=False, cpe_kernel=3)
    attn = SerializedAttention(channels=12, heads=3, patch_size=8, order_index=1).double()
    feat = torch.randn(coords.shape[0], 12, dtype=torch.float64)
    with torch.no_grad():
        got = attn(feat, level)
        expected = naive_patch_attention(attn, feat, level.orders[1], batch, 8)
    torch.testing.assert_close(got, expected, rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------- pooling, grid sampling


def test_pooling_matches_loop():
    torch.manual_seed(0)
    coords, batch = random_voxels([80, 50], 9, seed=6)
    feat = torch.randn(coords.shape[0], 6)
    cluster, coarse, coarse_batch = pool_clusters(coords, batch)
    pooled = max_pool_features(feat, cluster, coarse.shape[0])
    groups: dict[tuple, list[int]] = {}
    for idx, (b, c) in enumerate(zip(batch.tolist(), (coords // 2).tolist())):
        groups.setdefault((b, *c), []).append(idx)
    assert coarse.shape[0] == len(groups)
    for m in range(coarse.shape[0]):
        members = groups[(int(coarse_batch[m]), *coarse[m].tolist())]
        assert sorted(torch.nonzero(cluster == m).flatten().tolist()) == members
        torch.testing.assert_close(pooled[m], feat[members].max(0).values)


def test_grid_sampling_averages_points_per_voxel():
    gen = torch.Generator().manual_seed(7)
    xyz = torch.rand(300, 3, generator=gen) * torch.tensor([4.0, 4.0, 1.0]) - 2.0
    feat = torch.randn(300, 3, generator=gen)
    batch = offsets_to_batch(torch.tensor([180, 180, 300]))  # middle sample empty
    vox = grid_sample_points(xyz, feat, batch, 0.5, (-2.0, -2.0, -1.0))
    groups: dict[tuple, list[int]] = {}
    for idx in range(300):
        cell = tuple(int(v) for v in torch.floor((xyz[idx].double() - torch.tensor([-2.0, -2.0, -1.0]).double()) / 0.5))
        groups.setdefault((int(batch[idx]), *cell), []).append(idx)
    assert vox.feat.shape[0] == len(groups)
    for members in groups.values():
        voxel = vox.point_to_voxel[members]
        assert voxel.unique().numel() == 1
        torch.testing.assert_close(vox.feat[voxel[0]], feat[members].mean(0), rtol=1e-5, atol=1e-6)
        assert int(vox.batch[voxel[0]]) == int(batch[members[0]])


def test_level_sizes_match_a_set_of_cells_per_level_and_refuse_a_too_wide_cloud():
    """measure_levels (the batch's one host read) against Python sets of (sample, coords >> s)."""
    coords, batch = random_voxels([70, 0, 45], 20, seed=10)
    coords = torch.cat([coords, coords[:9]])  # duplicates (points of one voxel) count once
    batch = torch.cat([batch, batch[:9]])
    sizes = measure_levels(coords, batch, 3, 5)
    for s in range(5):
        cells = {(int(b), *(c >> s).tolist()) for b, c in zip(batch, coords)}
        expected = tuple(sum(1 for cell in cells if cell[0] == b) for b in range(3))
        assert sizes.counts[s] == expected and sizes.device_counts[s].tolist() == list(expected)
    assert sizes.max_coord == int(coords.max()) and sizes.depth(0) == int(coords.max()).bit_length()
    far = coords.clone()
    far[0, 0] = 1 << 16
    with pytest.raises(ValueError, match="voxels along an axis"):
        measure_levels(far, batch, 3, 1)


# --------------------------------------------------------------------------- the whole PTv3


def test_ptv3_small_has_upstream_parameter_count():
    # Pointcept's PTv3 with the same small config has 5,588,064 parameters.
    assert sum(p.numel() for p in PointTransformerV3(PTv3Config()).parameters()) == 5_588_064


def test_ptv3_samples_do_not_mix_and_tiny_clouds_work():
    torch.manual_seed(0)
    cfg = preset("tiny").ptv3
    net = PointTransformerV3(cfg)
    coords_a, _ = random_voxels([90], 40, seed=8)
    coords_b, _ = random_voxels([1], 40, seed=9)  # one voxel: every level has a single point
    feat_a, feat_b = torch.randn(90, cfg.in_channels), torch.randn(1, cfg.in_channels)
    coords = torch.cat([coords_a, coords_b])
    batch = torch.cat([torch.zeros(90, dtype=torch.long), torch.ones(1, dtype=torch.long)])
    feat = torch.cat([feat_a, feat_b])
    net.train()
    out = net(feat, coords, batch, 2)
    assert out.shape == (91, cfg.out_channels) and torch.isfinite(out).all()
    net.eval()
    with torch.no_grad():
        together = net(feat, coords, batch, 2)
        alone = net(feat_a, coords_a, torch.zeros(90, dtype=torch.long), 1)
    torch.testing.assert_close(together[:90], alone, rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------------- a batch with no points


def test_no_points_gives_zeros_with_a_zero_gradient_for_every_parameter():
    """A batch without radar points (a DDP rank can get one) outputs the zeros it always did,
    yet every PTv3 parameter receives an exactly zero gradient, so DDP's reducer, which waits
    for a gradient of every parameter on every rank, completes on that rank too."""
    from car1_model.network.radar_bev import RadarBranch

    torch.manual_seed(0)
    cfg = preset("tiny")
    branch = RadarBranch(cfg.ptv3, cfg.radar_bev).train()
    points, features, offsets = torch.zeros(0, 3), torch.zeros(0, cfg.ptv3.in_channels), torch.zeros(2, dtype=torch.long)
    # PTv3 alone: an empty output
    empty = branch.ptv3(features, torch.zeros(0, 3, dtype=torch.long), torch.zeros(0, dtype=torch.long), 2)
    assert empty.shape == (0, cfg.ptv3.out_channels) and empty.dtype == features.dtype
    empty.sum().backward()
    assert all(p.grad is not None and not p.grad.any() for p in branch.ptv3.parameters())
    branch.zero_grad(set_to_none=True)
    # the branch: the scattered map is exactly zeros, the output what the neck makes of zeros
    bev = branch.point_bev(points, features, offsets)
    assert torch.equal(bev, torch.zeros(2, cfg.ptv3.out_channels, 256, 256))
    with torch.no_grad():
        expected = branch.neck(torch.zeros_like(bev))
    out = branch(points, features, offsets)
    assert torch.equal(out, expected)
    out.square().mean().backward()
    missing = [n for n, p in branch.named_parameters() if p.grad is None]
    assert missing == []
    nonzero = [n for n, p in branch.ptv3.named_parameters() if p.grad.any()]
    assert nonzero == []
    assert any(p.grad.any() for p in branch.neck.parameters())  # the neck trains as before
    with torch.no_grad():  # evaluation: plain zeros, no graph
        assert not branch.point_bev(points, features, offsets).requires_grad


# --------------------------------------------------------------------------- point BatchNorm settings


def test_point_batchnorms_take_the_authors_eps_and_momentum_and_older_configs_keep_torchs():
    """full and tiny: eps 1e-3, momentum 0.01 in every PointBatchNorm (the authors' PTv3); one
    training forward moves the running statistics by 1 % of the batch's, by hand. A checkpoint's
    config from before the fields is read with torch's 1e-5 / 0.1 (what it was trained with), and
    the state dicts of both are the same keys and shapes: either loads into the other."""
    from car1_model.network.car1 import CaR1
    from car1_model.network.config import config_from_dict, config_to_dict
    from car1_model.network.ptv3 import PointBatchNorm

    def point_norms(model):
        return [m for m in model.modules() if isinstance(m, PointBatchNorm)]

    for name in ("full", "tiny"):
        norms = point_norms(PointTransformerV3(preset(name).ptv3))
        assert len(norms) == 1 + 4 + 2 * 4  # the stem, 4 poolings, 2 per unpooling
        assert {(m.eps, m.momentum) for m in norms} == {(1e-3, 0.01)}
    assert (preset("tiny_v1").ptv3.bn_eps, preset("tiny_v1").ptv3.bn_momentum) == (1e-5, 0.1)  # car1 v1 had torch's

    norm = PointBatchNorm(3, PTv3Config())
    x = torch.randn(50, 3, generator=torch.Generator().manual_seed(2)) * 3 + 1
    norm.train()
    y = norm(x)
    torch.testing.assert_close(norm.running_mean, 0.01 * x.mean(0))
    torch.testing.assert_close(norm.running_var, 0.99 + 0.01 * x.var(0, unbiased=True))
    torch.testing.assert_close(y, (x - x.mean(0)) / torch.sqrt(x.var(0, unbiased=False) + 1e-3))

    saved = config_to_dict(preset("tiny"))
    for field_name in ("bn_eps", "bn_momentum"):
        del saved["ptv3"][field_name]  # a checkpoint written before the fields existed
    older = config_from_dict(saved)
    assert (older.ptv3.bn_eps, older.ptv3.bn_momentum) == (1e-5, 0.1)
    torch.manual_seed(0)
    old_model, new_model = CaR1(older), CaR1(preset("tiny"))
    assert {(m.eps, m.momentum) for m in point_norms(old_model)} == {(1e-5, 0.1)}
    old_state, new_state = old_model.state_dict(), new_model.state_dict()
    assert {k: v.shape for k, v in old_state.items()} == {k: v.shape for k, v in new_state.items()}
    new_model.load_state_dict(old_state)  # strict: an old checkpoint loads
    old_model.load_state_dict(new_state)
    with pytest.raises(ValueError, match="bn_eps"):
        PTv3Config(bn_eps=0.0)
