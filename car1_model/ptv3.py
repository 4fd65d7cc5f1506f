"""Radar branch, part 1: Point Transformer V3 in pure PyTorch (no spconv, torch_scatter, flash-attn).

The pieces of PTv3 (Wu et al. 2024), each as a small module or function:

- grid sampling: points -> voxels of ``grid_size`` (features averaged per voxel);
- serialisation: z-order and Hilbert codes of the voxel coordinates, plus their x/y-swapped
  ("trans") variants: four orders, shuffled between stages in training;
- serialised patch attention: points sorted by one order are cut into patches of ``patch_size``
  consecutive points per sample and attend within their patch (``scaled_dot_product_attention``);
- submanifold sparse convolution (the stem and the conditional positional encoding of every
  block) by hashing voxel keys and gathering the neighbours of each voxel;
- serialised pooling (stride 2: voxels whose coordinates agree after >> 1 merge, max-pooled) and
  unpooling (skip connection + the coarse feature of the parent voxel): a U-Net.

Points of all samples are concatenated; ``offsets`` (B,) holds each sample's cumulative end
index (Pointcept's convention) and the batch index is part of every voxel key and code, so
samples never mix. A sample may have no points, and so may the whole batch (the output is
then empty, yet connected to every parameter: see ``zeros_through``).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .config import PTv3Config
from .layers import DropPath

ORDER_NAMES = ("z", "z-trans", "hilbert", "hilbert-trans")


# --------------------------------------------------------------------------- batch bookkeeping


def offsets_to_counts(offsets: torch.Tensor) -> torch.Tensor:
    """(B,) cumulative end indices -> (B,) points per sample."""
    return torch.diff(offsets, prepend=offsets.new_zeros(1))


def offsets_to_batch(offsets: torch.Tensor) -> torch.Tensor:
    """(B,) cumulative end indices -> (N,) sample index of every point."""
    counts = offsets_to_counts(offsets)
    return torch.repeat_interleave(torch.arange(len(offsets), device=offsets.device), counts)


def zeros_through(module: nn.Module, like: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    """Zeros of ``shape`` (``like``'s dtype and device), the output of a branch given no points,
    that in training still reach every parameter of ``module``, each with an exactly zero
    gradient. Under DistributedDataParallel a rank whose batch has no radar points must
    still produce a gradient for every parameter its peers produce one for: DDP's reducer
    waits for all of them (or reports the unused ones), and the ranks would stall in the
    gradient all-reduce. Without autograd (evaluation) these are plain zeros."""
    zeros = like.new_zeros(shape)
    params = [p for p in module.parameters() if p.requires_grad]
    if not torch.is_grad_enabled() or not params:
        return zeros
    # the sum of no elements of each parameter: exactly 0 whatever the values (even non-finite
    # ones), and its gradient is a zero tensor of the parameter's shape
    anchor = torch.stack([p.reshape(-1)[:0].sum().to(zeros.dtype) for p in params]).sum()
    return zeros + anchor


def voxel_keys(batch: torch.Tensor, coords: torch.Tensor, extent: int) -> torch.Tensor:
    """Unique int64 key of (sample, x, y, z) for coordinates in [0, extent)."""
    return ((batch * extent + coords[..., 0]) * extent + coords[..., 1]) * extent + coords[..., 2]


# --------------------------------------------------------------------------- grid sampling


@dataclass
class Voxels:
    coords: torch.Tensor  # (M, 3) int64, >= 0
    batch: torch.Tensor  # (M,) int64
    feat: torch.Tensor  # (M, F) mean of the features of the voxel's points
    point_to_voxel: torch.Tensor  # (N,) voxel of every input point


def grid_sample_points(
    xyz: torch.Tensor, feat: torch.Tensor, batch: torch.Tensor, grid_size: float, origin: tuple[float, float, float]
) -> Voxels:
    """Voxelise points: one voxel per occupied (sample, cell); features averaged.

    Averaging (rather than keeping one random point, as Pointcept's GridSample transform does)
    keeps every radar return's information and is deterministic.
    """
    origin_t = torch.tensor(origin, dtype=torch.float64, device=xyz.device)
    coords = torch.floor((xyz[:, :3].double() - origin_t) / grid_size).long()
    coords = coords - coords.min(0).values  # non-negative for keys and codes; only differences matter
    extent = int(coords.max()) + 1
    keys = voxel_keys(batch, coords, extent)
    _, inverse, counts = torch.unique(keys, return_inverse=True, return_counts=True)
    m = counts.shape[0]
    summed = feat.new_zeros((m, feat.shape[1])).index_add_(0, inverse, feat)
    mean = summed / counts.unsqueeze(1).to(feat.dtype)
    vox_coords = coords.new_zeros((m, 3)).index_copy_(0, inverse, coords)
    vox_batch = batch.new_zeros(m).index_copy_(0, inverse, batch)
    return Voxels(vox_coords, vox_batch, mean, inverse)


# --------------------------------------------------------------------------- serialisation


def _interleave_bits(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor, depth: int) -> torch.Tensor:
    code = torch.zeros_like(x)
    for bit in range(depth):
        code |= ((x >> bit) & 1) << (3 * bit + 2)
        code |= ((y >> bit) & 1) << (3 * bit + 1)
        code |= ((z >> bit) & 1) << (3 * bit)
    return code


def z_order_encode(coords: torch.Tensor, depth: int) -> torch.Tensor:
    """Morton code of (N, 3) non-negative int64 coordinates below 2**depth."""
    return _interleave_bits(coords[:, 0], coords[:, 1], coords[:, 2], depth)


def hilbert_encode(coords: torch.Tensor, depth: int) -> torch.Tensor:
    """3D Hilbert index of (N, 3) non-negative int64 coordinates below 2**depth.

    Skilling's transpose algorithm ("Programming the Hilbert curve", 2004), vectorised: undo the
    excess rotations/reflections from the top bit down, Gray-encode, then interleave the bits.
    Consecutive indices are face-adjacent cells, which is what makes patches compact.
    """
    x = [coords[:, 0].clone(), coords[:, 1].clone(), coords[:, 2].clone()]
    q = 1 << (depth - 1)
    while q > 1:
        p = q - 1
        for i in range(3):
            high = (x[i] & q) != 0
            # Where the bit is set: invert the low bits of x0; else swap the low bits of x0, xi.
            t = (x[0] ^ x[i]) & p
            new0 = torch.where(high, x[0] ^ p, x[0] ^ t)
            if i != 0:
                x[i] = torch.where(high, x[i], x[i] ^ t)
            x[0] = new0
        q >>= 1
    x[1] = x[1] ^ x[0]
    x[2] = x[2] ^ x[1]
    t = torch.zeros_like(x[0])
    q = 1 << (depth - 1)
    while q > 1:
        t = torch.where((x[2] & q) != 0, t ^ (q - 1), t)
        q >>= 1
    x = [xi ^ t for xi in x]
    return _interleave_bits(x[0], x[1], x[2], depth)


def serialization_code(coords: torch.Tensor, batch: torch.Tensor, order: str, depth: int) -> torch.Tensor:
    """Code of one order, with the sample index in the top bits so samples stay contiguous."""
    if order.endswith("-trans"):
        coords = coords[:, [1, 0, 2]]
    base = order.removesuffix("-trans")
    if base == "z":
        code = z_order_encode(coords, depth)
    elif base == "hilbert":
        code = hilbert_encode(coords, depth)
    else:
        raise ValueError(f"unknown serialisation order {order!r}; known: {', '.join(ORDER_NAMES)}")
    return (batch << (3 * depth)) | code


def coordinate_depth(coords: torch.Tensor) -> int:
    """Bits per axis needed for these coordinates (at least 1)."""
    return max(int(coords.max()).bit_length(), 1) if coords.numel() else 1


# --------------------------------------------------------------------------- sparse convolution


def kernel_offsets(kernel_size: int, device: torch.device) -> torch.Tensor:
    """(k**3, 3) int64 neighbour offsets, x slowest (the order of a dense conv3d kernel)."""
    r = kernel_size // 2
    rng = range(-r, r + 1)
    return torch.tensor(list(itertools.product(rng, rng, rng)), dtype=torch.long, device=device)


def neighbour_table(coords: torch.Tensor, batch: torch.Tensor, kernel_size: int) -> torch.Tensor:
    """(N, k**3) index of the voxel at each kernel offset of each voxel, -1 where none.

    Hashing: the int64 keys of all voxels are sorted once; neighbour keys are found by binary
    search (searchsorted) and accepted only on an exact key match.
    """
    n = coords.shape[0]
    offsets = kernel_offsets(kernel_size, coords.device)
    extent = int(coords.max()) + 1 if n else 1
    keys = voxel_keys(batch, coords, extent)
    sorted_keys, perm = torch.sort(keys)
    neighbours = coords.unsqueeze(1) + offsets.unsqueeze(0)  # (N, k^3, 3)
    in_range = ((neighbours >= 0) & (neighbours < extent)).all(-1)
    nkeys = voxel_keys(batch.unsqueeze(1), neighbours.clamp(0, extent - 1), extent)
    pos = torch.searchsorted(sorted_keys, nkeys).clamp(max=max(n - 1, 0))
    found = in_range & (sorted_keys[pos] == nkeys)
    return torch.where(found, perm[pos], torch.full_like(pos, -1))


class SubMConv3d(nn.Module):
    """Submanifold sparse 3D convolution: outputs only at occupied voxels, inputs only from them.

    weight[o] (C_in, C_out) multiplies the neighbour at offset o of :func:`kernel_offsets`.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, bias: bool = True) -> None:
        super().__init__()
        self.kernel_size = kernel_size
        volume = kernel_size**3
        self.weight = nn.Parameter(torch.empty(volume, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        bound = (1.0 / (volume * in_channels)) ** 0.5
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, feat: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
        n, c_in = feat.shape
        # Index -1 ("no neighbour") reads the appended zero row.
        padded = torch.cat([feat, feat.new_zeros(1, c_in)], 0)
        gathered = padded[table].reshape(n, -1)  # (N, k^3 * C_in)
        out = gathered @ self.weight.reshape(-1, self.weight.shape[-1]).to(gathered.dtype)
        return out + self.bias.to(out.dtype) if self.bias is not None else out


# --------------------------------------------------------------------------- serialised points


@dataclass
class PointLevel:
    """The voxels of one U-Net level with everything its blocks share."""

    coords: torch.Tensor  # (N, 3) int64
    batch: torch.Tensor  # (N,)
    num_samples: int
    orders: torch.Tensor  # (n_orders, N): point indices sorted by each order's code
    cpe_table: torch.Tensor  # (N, k^3) neighbour table for the positional sparse conv

    @property
    def counts(self) -> torch.Tensor:
        return torch.bincount(self.batch, minlength=self.num_samples)


def build_level(
    coords: torch.Tensor, batch: torch.Tensor, num_samples: int, order_names: tuple[str, ...], shuffle: bool, cpe_kernel: int
) -> PointLevel:
    depth = coordinate_depth(coords)
    names = list(order_names)
    if shuffle:  # PTv3 shuffles which order each block uses, per level, in training
        names = [names[i] for i in torch.randperm(len(names)).tolist()]
    orders = torch.stack([torch.argsort(serialization_code(coords, batch, name, depth)) for name in names])
    return PointLevel(coords, batch, num_samples, orders, neighbour_table(coords, batch, cpe_kernel))


def patch_partition(counts: torch.Tensor, patch_size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cut each sample's serialised positions into patches of ``patch_size``.

    Returns ``index`` (P, K) into the serialised sequence, ``keep`` (P, K) (the slot writes its
    output) and ``valid`` (P, K) (the slot is a real key). Patches are consecutive runs of K
    positions; a sample's last patch is its final K positions, overlapping the one before, so that
    it has K real points (PTv3 likewise fills it from the previous patch), and only its new points
    keep their output. A sample with fewer than K points is one patch whose padding is masked.
    """
    device = counts.device
    k = patch_size
    starts = torch.cumsum(counts, 0) - counts
    n_patches = torch.where(counts > 0, (counts + k - 1) // k, torch.zeros_like(counts))
    sample = torch.repeat_interleave(torch.arange(len(counts), device=device), n_patches)
    first = torch.cumsum(n_patches, 0) - n_patches
    local = torch.arange(sample.shape[0], device=device) - first[sample]  # patch number in its sample
    n = counts[sample]
    last = local == n_patches[sample] - 1
    begin = torch.where(last, (n - k).clamp(min=0), local * k)
    slot = torch.arange(k, device=device)
    position = begin.unsqueeze(1) + slot.unsqueeze(0)  # (P, K) position within the sample
    valid = position < n.unsqueeze(1)
    keep = valid & (position >= (local * k).unsqueeze(1))
    index = starts[sample].unsqueeze(1) + torch.minimum(position, (n - 1).unsqueeze(1))
    return index, keep, valid


class PointBatchNorm(nn.BatchNorm1d):
    """BatchNorm1d over points that tolerates levels with a single voxel in training (a tiny radar
    cloud pooled to the top level): batch statistics of one value are undefined, so that step
    normalises with the running statistics instead."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training and x.shape[0] <= 1:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias, False, 0.0, self.eps)
        return super().forward(x)


class SerializedAttention(nn.Module):
    def __init__(self, channels: int, heads: int, patch_size: int, order_index: int) -> None:
        super().__init__()
        if channels % heads:
            raise ValueError(f"channels {channels} not divisible by heads {heads}")
        self.heads = heads
        self.patch_size = patch_size
        self.order_index = order_index
        self.qkv = nn.Linear(channels, channels * 3)
        self.proj = nn.Linear(channels, channels)

    def forward(self, feat: torch.Tensor, level: PointLevel) -> torch.Tensor:
        n, c = feat.shape
        order = level.orders[self.order_index % level.orders.shape[0]]
        counts = level.counts
        # Small clouds: shrink the patch to the largest sample rather than pad every patch.
        k = max(min(self.patch_size, int(counts.max())), 1)
        index, keep, valid = patch_partition(counts, k)
        points = order[index]  # (P, K) point indices
        qkv = self.qkv(feat)[points].view(points.shape[0], k, 3, self.heads, c // self.heads)
        q, key, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each (P, heads, K, head_dim)
        attended = F.scaled_dot_product_attention(q, key, v, attn_mask=valid[:, None, None, :])
        attended = attended.transpose(1, 2).reshape(points.shape[0], k, c)
        out = attended.new_empty((n, c))
        out[points[keep]] = attended[keep]
        return self.proj(out)


class PositionalEncoding(nn.Module):
    """PTv3's conditional positional encoding: sparse conv, linear, LayerNorm (added residually)."""

    def __init__(self, channels: int, kernel_size: int) -> None:
        super().__init__()
        self.conv = SubMConv3d(channels, channels, kernel_size, bias=True)
        self.linear = nn.Linear(channels, channels)
        self.norm = nn.LayerNorm(channels)

    def forward(self, feat: torch.Tensor, level: PointLevel) -> torch.Tensor:
        return self.norm(self.linear(self.conv(feat, level.cpe_table)))


class PTv3Block(nn.Module):
    def __init__(self, channels: int, heads: int, patch_size: int, order_index: int, cfg: PTv3Config, drop_path: float) -> None:
        super().__init__()
        self.cpe = PositionalEncoding(channels, cfg.cpe_kernel)
        self.norm1 = nn.LayerNorm(channels)
        self.attn = SerializedAttention(channels, heads, patch_size, order_index)
        self.norm2 = nn.LayerNorm(channels)
        hidden = int(channels * cfg.mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(channels, hidden), nn.GELU(), nn.Linear(hidden, channels))
        self.drop_path = DropPath(drop_path) if drop_path > 0 else nn.Identity()

    def forward(self, feat: torch.Tensor, level: PointLevel) -> torch.Tensor:
        feat = feat + self.cpe(feat, level)
        feat = feat + self.drop_path(self.attn(self.norm1(feat), level))
        return feat + self.drop_path(self.mlp(self.norm2(feat)))


class LinearBnAct(nn.Sequential):
    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(nn.Linear(in_channels, out_channels), PointBatchNorm(out_channels), nn.GELU())


def pool_clusters(coords: torch.Tensor, batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Stride-2 clusters: voxels whose coordinates agree after >> 1. Returns (cluster (N,),
    coarse coords (M, 3), coarse batch (M,)), clusters numbered in key order."""
    coarse = coords >> 1
    extent = int(coarse.max()) + 1
    _, cluster = torch.unique(voxel_keys(batch, coarse, extent), return_inverse=True)
    m = int(cluster.max()) + 1
    return cluster, coarse.new_zeros((m, 3)).index_copy_(0, cluster, coarse), batch.new_zeros(m).index_copy_(0, cluster, batch)


def max_pool_features(feat: torch.Tensor, cluster: torch.Tensor, num_clusters: int) -> torch.Tensor:
    """Per-cluster channel-wise max (the buffer takes the source's dtype: autocast-safe)."""
    out = feat.new_zeros((num_clusters, feat.shape[1]))
    return out.scatter_reduce(0, cluster.unsqueeze(1).expand_as(feat), feat, reduce="amax", include_self=False)


class SerializedPooling(nn.Module):
    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.proj = nn.Linear(in_channels, out_channels)
        self.norm = PointBatchNorm(out_channels)
        self.act = nn.GELU()

    def forward(self, feat: torch.Tensor, coords: torch.Tensor, batch: torch.Tensor):
        cluster, coarse_coords, coarse_batch = pool_clusters(coords, batch)
        pooled = max_pool_features(self.proj(feat), cluster, coarse_coords.shape[0])
        return self.act(self.norm(pooled)), coarse_coords, coarse_batch, cluster


class SerializedUnpooling(nn.Module):
    def __init__(self, in_channels: int, skip_channels: int, out_channels: int) -> None:
        super().__init__()
        self.proj = LinearBnAct(in_channels, out_channels)
        self.proj_skip = LinearBnAct(skip_channels, out_channels)

    def forward(self, coarse_feat: torch.Tensor, skip_feat: torch.Tensor, cluster: torch.Tensor) -> torch.Tensor:
        return self.proj_skip(skip_feat) + self.proj(coarse_feat)[cluster]


class PointTransformerV3(nn.Module):
    """Voxel features in, voxel features (``cfg.out_channels``) at the input voxels out."""

    def __init__(self, cfg: PTv3Config) -> None:
        super().__init__()
        self.cfg = cfg
        stages = len(cfg.enc_depths)
        if not (len(cfg.enc_channels) == len(cfg.enc_heads) == len(cfg.enc_patch_size) == stages):
            raise ValueError("PTv3 encoder depths, channels, heads and patch sizes must have equal lengths")
        if not (len(cfg.dec_depths) == len(cfg.dec_channels) == len(cfg.dec_heads) == len(cfg.dec_patch_size) == stages - 1):
            raise ValueError("PTv3 decoder lists must have one entry fewer than the encoder's")
        self.stem_conv = SubMConv3d(cfg.in_channels, cfg.enc_channels[0], cfg.stem_kernel, bias=False)
        self.stem_norm = PointBatchNorm(cfg.enc_channels[0])
        self.stem_act = nn.GELU()
        total_blocks = sum(cfg.enc_depths)
        rates = torch.linspace(0, cfg.drop_path, total_blocks).tolist() if total_blocks > 1 else [0.0] * total_blocks
        self.pools = nn.ModuleList()
        self.enc = nn.ModuleList()
        for s in range(stages):
            if s > 0:
                self.pools.append(SerializedPooling(cfg.enc_channels[s - 1], cfg.enc_channels[s]))
            first = sum(cfg.enc_depths[:s])
            self.enc.append(nn.ModuleList(
                PTv3Block(cfg.enc_channels[s], cfg.enc_heads[s], cfg.enc_patch_size[s], i, cfg, rates[first + i])
                for i in range(cfg.enc_depths[s])
            ))
        dec_in = list(cfg.dec_channels) + [cfg.enc_channels[-1]]
        dec_blocks = sum(cfg.dec_depths)
        dec_rates = torch.linspace(0, cfg.drop_path, dec_blocks).tolist() if dec_blocks > 1 else [0.0] * dec_blocks
        self.unpools = nn.ModuleList()
        self.dec = nn.ModuleList()
        for s in range(stages - 1):  # index s = the level it produces; run from the deepest down
            self.unpools.append(SerializedUnpooling(dec_in[s + 1], cfg.enc_channels[s], cfg.dec_channels[s]))
            first = sum(cfg.dec_depths[:s])
            self.dec.append(nn.ModuleList(
                PTv3Block(cfg.dec_channels[s], cfg.dec_heads[s], cfg.dec_patch_size[s], i, cfg, dec_rates[first + i])
                for i in range(cfg.dec_depths[s])
            ))

    def forward(self, feat: torch.Tensor, coords: torch.Tensor, batch: torch.Tensor, num_samples: int) -> torch.Tensor:
        cfg = self.cfg
        if feat.shape[0] == 0:  # zeros with a (zero) gradient path to every parameter: see zeros_through
            return zeros_through(self, feat, (0, cfg.out_channels))
        shuffle = cfg.shuffle_orders and self.training
        level = build_level(coords, batch, num_samples, cfg.orders, shuffle, cfg.cpe_kernel)
        stem_table = neighbour_table(coords, batch, cfg.stem_kernel) if cfg.stem_kernel != cfg.cpe_kernel else level.cpe_table
        x = self.stem_act(self.stem_norm(self.stem_conv(feat, stem_table)))
        skips: list[tuple[torch.Tensor, PointLevel]] = []
        clusters: list[torch.Tensor] = []
        for s, blocks in enumerate(self.enc):
            if s > 0:
                x, coords, batch, cluster = self.pools[s - 1](x, level.coords, level.batch)
                clusters.append(cluster)
                level = build_level(coords, batch, num_samples, cfg.orders, shuffle, cfg.cpe_kernel)
            for block in blocks:
                x = block(x, level)
            skips.append((x, level))
        for s in range(len(self.dec) - 1, -1, -1):
            skip_feat, level = skips[s]
            x = self.unpools[s](x, skip_feat, clusters[s])
            for block in self.dec[s]:
                x = block(x, level)
        return x
