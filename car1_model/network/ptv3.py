"""Radar branch, part 1: Point Transformer V3 in pure PyTorch (no spconv, torch_scatter, flash-attn).

The pieces of PTv3 (Wu et al. 2024), each as a small module or function:

- the first level's tokens: every point ("points", the authors' network) or one voxel of
  ``grid_size`` per occupied cell with the points' features averaged ("voxel_mean", car1 v1);
- serialisation: z-order and Hilbert codes of the voxel coordinates, plus their x/y-swapped
  ("trans") variants: four orders, shuffled between stages in training;
- serialised patch attention: points sorted by one order are cut into patches of ``patch_size``
  consecutive points per sample and attend within their patch (``scaled_dot_product_attention``);
- submanifold sparse convolution (the stem and the conditional positional encoding of every
  block) by hashing voxel keys and gathering the neighbours of each voxel;
- serialised pooling (stride 2: voxels whose coordinates agree after >> 1 merge, max-pooled) and
  unpooling (skip connection + the coarse feature of the parent voxel): a U-Net.

Points that share a cell (tokens "points")
-------------------------------------------
The authors give PTv3 ``coord`` and ``grid_size`` and no ``grid_coord``: their loader has no
GridSample transform, so Pointcept's ``Point.serialization`` / ``sparsify`` compute
``grid_coord = trunc((coord - coord.min(0)) / grid_size)`` per *point*, the minimum taken over
the whole concatenated batch, and every point stays a token. At a 3.5 m grid most cells hold
several points. What PTv3 then computes on the first level (the stem, the first encoder block
and the last decoder block; the first pooling merges a cell's points, so coarser levels have
one token per cell):

- serialisation: points of one cell get the same code; they are ordered by index within it
  (a stable sort), patches are runs of points, and attention, LayerNorm, MLP act per point;
- pooling: the max over all points of a parent cell (duplicates included);
- sparse convolution: spconv builds a hash table from coordinates to ONE point per cell (its
  last insert wins; on the GPU which one is a race: car1 takes the highest index) and, for a
  submanifold conv, queries only the kernel offsets up to the centre, filling the mirrored
  offset from the same hit. With duplicates the two halves of the kernel differ:
  * the centre: every point reads itself (not the other points of its cell);
  * kernels of at most 32 offsets (3x3x3: PTv3's positional encoding) run spconv's
    MaskImplicitGemm: at offsets before the centre (x slowest, as the weight's layout) every
    point reads the representative of the neighbour cell; at offsets after it only a cell's
    representative reads, one point of the neighbour cell (a race again: the highest index);
  * larger kernels (5x5x5: the stem) run spconv's Native algorithm, pair lists: at offsets
    before the centre only a cell's representative reads, the SUM of all the neighbour cell's
    points; at offsets after it every point reads the neighbour's representative.
  car1 reproduces these forward rules deterministically (:func:`shared_neighbour_table`) and
  takes autograd's exact gradient of them; spconv's mask backward, whose reverse table keeps
  one pair per input point and offset, does not.

Points of all samples are concatenated; ``offsets`` (B,) holds each sample's cumulative end
index (Pointcept's convention) and the batch index is part of every voxel key and code, so
samples never mix. A sample may have no points, and so may the whole batch (the output is
then empty, yet connected to every parameter: see ``zeros_through``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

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


def offsets_to_batch(offsets: torch.Tensor, total: int | None = None) -> torch.Tensor:
    """(B,) cumulative end indices -> (N,) sample index of every point. ``total`` (N, which the
    caller knows from the points' shape) spares the host read of the output size."""
    counts = offsets_to_counts(offsets)
    return torch.repeat_interleave(torch.arange(len(offsets), device=offsets.device), counts, output_size=total)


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


# Bits per coordinate in a voxel key: coordinates below 2**16 (26 km at 0.4 m voxels), the sample
# index above them. A fixed width needs no host read of the coordinates' extent, and sorted keys
# order voxels by (sample, x, y, z) whatever the width.
KEY_BITS = 16
COORD_LIMIT = 1 << KEY_BITS


def voxel_keys(batch: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Unique int64 key of (sample, x, y, z) for coordinates in [0, COORD_LIMIT)."""
    return (batch << (3 * KEY_BITS)) | (coords[..., 0] << (2 * KEY_BITS)) | (coords[..., 1] << KEY_BITS) | coords[..., 2]


def _first_of_runs(sorted_keys: torch.Tensor) -> torch.Tensor:
    first = torch.ones_like(sorted_keys, dtype=torch.bool)
    first[1:] = sorted_keys[1:] != sorted_keys[:-1]
    return first


def unique_inverse(keys: torch.Tensor) -> torch.Tensor:
    """(N,) index of each key among the sorted distinct keys: ``torch.unique``'s inverse, without
    its host read of how many distinct keys there are."""
    sorted_keys, perm = torch.sort(keys)
    rank = torch.cumsum(_first_of_runs(sorted_keys), 0) - 1
    return torch.empty_like(rank).scatter_(0, perm, rank)


@dataclass(frozen=True)
class LevelSizes:
    """The host-side sizes of one batch's U-Net levels (level s: voxel coordinates >> s)."""

    counts: tuple[tuple[int, ...], ...]  # [level][sample] voxels
    device_counts: torch.Tensor  # (levels, B) the same, on the device
    max_coord: int  # largest level-0 voxel coordinate

    def total(self, level: int) -> int:
        return sum(self.counts[level])

    def depth(self, level: int) -> int:
        """Bits per axis of the level's coordinates: its serialisation depth (at least 1)."""
        return max((self.max_coord >> level).bit_length(), 1)


def measure_levels(
    coords: torch.Tensor, batch: torch.Tensor, num_samples: int, levels: int, points_at_level0: bool = False
) -> LevelSizes:
    """Voxels per sample at every level and the largest coordinate, read from the device in ONE
    transfer: PTv3's host synchronisation of a batch. ``coords`` (N, 3), non-negative, may be
    points' voxel coordinates (duplicates count once) or the voxels themselves.
    ``points_at_level0``: level 0 counts every point (tokens "points": duplicates stay)."""
    if coords.shape[0] == 0:
        zeros = torch.zeros(levels, num_samples, dtype=torch.long, device=coords.device)
        return LevelSizes(tuple((0,) * num_samples for _ in range(levels)), zeros, 0)
    per_level = []
    for s in range(levels):
        if s == 0 and points_at_level0:
            per_level.append(torch.zeros(num_samples, dtype=torch.long, device=coords.device).index_add_(0, batch, torch.ones_like(batch)))
            continue
        sorted_keys, perm = torch.sort(voxel_keys(batch, coords >> s))
        first = _first_of_runs(sorted_keys).long()
        per_level.append(torch.zeros(num_samples, dtype=torch.long, device=coords.device).index_add_(0, batch[perm], first))
    device_counts = torch.stack(per_level)
    host = torch.cat([device_counts.flatten(), coords.max().view(1)]).tolist()
    if host[-1] >= COORD_LIMIT:
        raise ValueError(f"radar points span {host[-1] + 1} voxels along an axis, more than the {COORD_LIMIT} a voxel "
                         "key holds: check that the points are in metres (ref frame)")
    counts = tuple(tuple(host[s * num_samples:(s + 1) * num_samples]) for s in range(levels))
    return LevelSizes(counts, device_counts, host[-1])


# --------------------------------------------------------------------------- grid sampling


def grid_coordinates(xyz: torch.Tensor, grid_size: float, origin: tuple[float, float, float] | None) -> torch.Tensor:
    """(N, 3) non-negative int64 cell coordinates of points: floor((xyz - origin) / grid_size),
    in float64. ``origin`` None: the points' own minimum per axis (Pointcept's
    ``coord - coord.min(0)``, over every point given); else a fixed corner, the result shifted
    by its minimum (only differences matter to PTv3, keys and codes need them >= 0)."""
    x = xyz.double()
    if origin is None:
        return torch.floor((x - x.min(0).values) / grid_size).long()
    # the origin as Python floats: a tensor made of host values would be a host-to-device copy
    shifted = torch.stack([x[:, axis] - float(origin[axis]) for axis in range(3)], 1)
    coords = torch.floor(shifted / grid_size).long()
    return coords - coords.min(0).values


@dataclass
class Voxels:
    coords: torch.Tensor  # (M, 3) int64, >= 0
    batch: torch.Tensor  # (M,) int64
    feat: torch.Tensor  # (M, F) mean of the features of the voxel's points
    point_to_voxel: torch.Tensor | None  # (N,) voxel of every input point; None: every point is its own token
    sizes: LevelSizes  # voxels per sample at every level: what PTv3 needs to know on the host


def grid_sample_points(
    xyz: torch.Tensor, feat: torch.Tensor, batch: torch.Tensor, grid_size: float, origin: tuple[float, float, float] | None,
    num_samples: int | None = None, levels: int = 1,
) -> Voxels:
    """Voxelise points: one voxel per occupied (sample, cell); features averaged. ``levels``:
    the U-Net levels ``sizes`` describes (PTv3's stages); ``num_samples`` defaults to the
    largest sample index + 1 (a host read the training step avoids by passing it).

    Averaging (rather than keeping one random point, as Pointcept's GridSample transform does)
    keeps every radar return's information and is deterministic.
    """
    if num_samples is None:
        num_samples = int(batch.max()) + 1 if batch.numel() else 0
    coords = grid_coordinates(xyz, grid_size, origin)
    sizes = measure_levels(coords, batch, num_samples, levels)
    m = sizes.total(0)
    inverse = unique_inverse(voxel_keys(batch, coords))
    summed = feat.new_zeros((m, feat.shape[1])).index_add_(0, inverse, feat)
    counts = feat.new_zeros(m).index_add_(0, inverse, feat.new_ones(inverse.shape[0]))
    mean = summed / counts.unsqueeze(1)
    vox_coords = coords.new_zeros((m, 3)).index_copy_(0, inverse, coords)
    vox_batch = batch.new_zeros(m).index_copy_(0, inverse, batch)
    return Voxels(vox_coords, vox_batch, mean, inverse, sizes)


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


# --------------------------------------------------------------------------- sparse convolution


def kernel_offsets(kernel_size: int, device: torch.device) -> torch.Tensor:
    """(k**3, 3) int64 neighbour offsets, x slowest (the order of a dense conv3d kernel); made on
    the device (a tensor of host values would be a host-to-device copy)."""
    r = kernel_size // 2
    rng = torch.arange(-r, r + 1, device=device)
    return torch.cartesian_prod(rng, rng, rng)


def neighbour_table(coords: torch.Tensor, batch: torch.Tensor, kernel_size: int) -> torch.Tensor:
    """(N, k**3) index of the voxel at each kernel offset of each voxel, -1 where none.

    Hashing: the int64 keys of all voxels are sorted once; neighbour keys are found by binary
    search (searchsorted) and accepted only on an exact key match.
    """
    n = coords.shape[0]
    offsets = kernel_offsets(kernel_size, coords.device)
    sorted_keys, perm = torch.sort(voxel_keys(batch, coords))
    neighbours = coords.unsqueeze(1) + offsets.unsqueeze(0)  # (N, k^3, 3)
    in_range = ((neighbours >= 0) & (neighbours < COORD_LIMIT)).all(-1)
    nkeys = voxel_keys(batch.unsqueeze(1), neighbours.clamp(0, COORD_LIMIT - 1))
    pos = torch.searchsorted(sorted_keys, nkeys).clamp(max=max(n - 1, 0))
    found = in_range & (sorted_keys[pos] == nkeys)
    return torch.where(found, perm[pos], torch.full_like(pos, -1))


def _sort_points(keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(sorted keys, permutation, cell rank of every point): equal keys are one cell."""
    sorted_keys, perm = torch.sort(keys, stable=True)
    rank = torch.cumsum(_first_of_runs(sorted_keys), 0) - 1
    return sorted_keys, perm, torch.empty_like(rank).scatter_(0, perm, rank)


def uses_cell_sums(kernel_size: int) -> bool:
    """Whether spconv runs a submanifold conv of this size with its Native algorithm (pair
    lists, so a representative sums a neighbour cell's points): kernels of more than 32
    offsets; smaller ones run MaskImplicitGemm (one point per output and offset)."""
    return kernel_size**3 > 32


def shared_neighbour_table(coords: torch.Tensor, batch: torch.Tensor, kernel_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """spconv's submanifold-conv neighbours of points that may share cells (see the module doc,
    "Points that share a cell"). Returns (table (N, k**3), cells (N,)): the table indexes rows
    of [point features (N); per-cell feature sums (N rows, by cell rank); -1 = none]; ``cells``
    is each point's cell rank (what the sums are taken over). A cell's representative is its
    highest-index point."""
    n = coords.shape[0]
    k3 = kernel_size**3
    centre = k3 // 2
    offsets = kernel_offsets(kernel_size, coords.device)
    sorted_keys, perm, cells = _sort_points(voxel_keys(batch, coords))
    index = torch.arange(n, device=coords.device)
    rep_of_cell = torch.full_like(index, -1).scatter_reduce(0, cells, index, reduce="amax")
    is_rep = rep_of_cell[cells] == index
    neighbours = coords.unsqueeze(1) + offsets.unsqueeze(0)  # (N, k^3, 3)
    in_range = ((neighbours >= 0) & (neighbours < COORD_LIMIT)).all(-1)
    nkeys = voxel_keys(batch.unsqueeze(1), neighbours.clamp(0, COORD_LIMIT - 1))
    pos = torch.searchsorted(sorted_keys, nkeys).clamp(max=max(n - 1, 0))
    found = in_range & (sorted_keys[pos] == nkeys)
    nb_cell = cells[perm[pos]]
    nb_rep = rep_of_cell[nb_cell]
    none = torch.full_like(pos, -1)
    before = (torch.arange(k3, device=coords.device) < centre).unsqueeze(0)  # (1, k^3)
    rep_reads = is_rep.unsqueeze(1)
    if uses_cell_sums(kernel_size):  # Native: before the centre a representative sums the neighbour cell
        read = torch.where(before, torch.where(rep_reads, n + nb_cell, none), nb_rep)
    else:  # MaskImplicitGemm: after the centre only a representative reads (one point)
        read = torch.where(before, nb_rep, torch.where(rep_reads, nb_rep, none))
    table = torch.where(found, read, none)
    table[:, centre] = index
    return table, cells


class SubMConv3d(nn.Module):
    """Submanifold sparse 3D convolution: outputs only at occupied voxels, inputs only from them.

    weight[o] (C_in, C_out) multiplies the neighbour at offset o of :func:`kernel_offsets`.
    With ``cells`` (points that share cells, :func:`shared_neighbour_table`) the table may also
    read per-cell sums of the features.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, bias: bool = True) -> None:
        super().__init__()
        self.kernel_size = kernel_size
        volume = kernel_size**3
        self.weight = nn.Parameter(torch.empty(volume, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        bound = (1.0 / (volume * in_channels)) ** 0.5
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, feat: torch.Tensor, table: torch.Tensor, cells: torch.Tensor | None = None) -> torch.Tensor:
        n, c_in = feat.shape
        # Index -1 ("no neighbour") reads the appended zero row.
        rows = [feat]
        if cells is not None:  # rows N..2N-1: the sum of each cell's features (by cell rank)
            rows.append(feat.new_zeros((n, c_in)).index_add(0, cells, feat))
        padded = torch.cat(rows + [feat.new_zeros(1, c_in)], 0)
        gathered = padded[table].reshape(n, -1)  # (N, k^3 * C_in)
        out = gathered @ self.weight.reshape(-1, self.weight.shape[-1]).to(gathered.dtype)
        return out + self.bias.to(out.dtype) if self.bias is not None else out


# --------------------------------------------------------------------------- serialised points


@dataclass(frozen=True)
class PatchPartition:
    """Patches of one level for one patch size K (see :func:`patch_partition`)."""

    index: torch.Tensor  # (P, K) positions in the serialised sequence
    valid: torch.Tensor  # (P, K) the slot is a real key (not padding)
    kept: torch.Tensor  # (N,) flat slot (patch * K + slot) whose output each serialised position keeps


def patch_partition(counts: tuple[int, ...], device_counts: torch.Tensor, patch_size: int) -> PatchPartition:
    """Cut each sample's serialised positions into patches of ``patch_size``; ``counts``: points
    per sample on the host, ``device_counts`` the same on the device (no host read here).

    Patches are consecutive runs of K positions; a sample's last patch is its final K positions,
    overlapping the one before, so that it has K real points (PTv3 likewise fills it from the
    previous patch), and only its new points keep their output. A sample with fewer than K
    points is one patch whose padding is masked.
    """
    device = device_counts.device
    k = patch_size
    total_patches = sum((c + k - 1) // k for c in counts)
    samples = torch.arange(len(counts), device=device)
    starts = torch.cumsum(device_counts, 0) - device_counts
    n_patches = (device_counts + k - 1) // k  # 0 for an empty sample
    sample = torch.repeat_interleave(samples, n_patches, output_size=total_patches)
    first = torch.cumsum(n_patches, 0) - n_patches
    local = torch.arange(total_patches, device=device) - first[sample]  # patch number in its sample
    n = device_counts[sample]
    last = local == n_patches[sample] - 1
    begin = torch.where(last, (n - k).clamp(min=0), local * k)
    position = begin.unsqueeze(1) + torch.arange(k, device=device).unsqueeze(0)  # (P, K) position within the sample
    valid = position < n.unsqueeze(1)
    index = starts[sample].unsqueeze(1) + torch.minimum(position, (n - 1).unsqueeze(1))
    # where each serialised position keeps its output: patch pos // K, except that the last
    # patch of a sample begins at max(n - K, 0)
    point_sample = torch.repeat_interleave(samples, device_counts, output_size=sum(counts))
    pos = torch.arange(point_sample.shape[0], device=device) - starts[point_sample]
    own = pos // k
    own_begin = torch.where(own == n_patches[point_sample] - 1, (device_counts[point_sample] - k).clamp(min=0), own * k)
    kept = (first[point_sample] + own) * k + pos - own_begin
    return PatchPartition(index, valid, kept)


@dataclass
class PointLevel:
    """The voxels of one U-Net level with everything its blocks share."""

    coords: torch.Tensor  # (N, 3) int64
    batch: torch.Tensor  # (N,)
    num_samples: int
    orders: torch.Tensor  # (n_orders, N): point indices sorted by each order's code
    cpe_table: torch.Tensor  # (N, k^3) neighbour table for the positional sparse conv
    counts: tuple[int, ...]  # voxels per sample, on the host
    device_counts: torch.Tensor  # (B,) the same on the device
    cells: torch.Tensor | None = None  # (N,) cell rank of each token when tokens may share cells
    partitions: dict[int, PatchPartition] = field(default_factory=dict)

    def partition(self, patch_size: int) -> PatchPartition:
        """Patches of ``patch_size``, built once per level and size and shared by its blocks.
        Small clouds: the patch shrinks to the largest sample rather than pad every patch."""
        k = max(min(patch_size, max(self.counts, default=0)), 1)
        if k not in self.partitions:
            self.partitions[k] = patch_partition(self.counts, self.device_counts, k)
        return self.partitions[k]


def build_level(
    coords: torch.Tensor, batch: torch.Tensor, num_samples: int, order_names: tuple[str, ...], shuffle: bool, cpe_kernel: int,
    sizes: LevelSizes | None = None, level: int = 0, shared: bool = False,
) -> PointLevel:
    """Level ``level`` of a batch whose sizes :func:`measure_levels` read (measured here, one host
    read, when not given). ``shared``: tokens may share cells (tokens "points", level 0)."""
    if sizes is None:
        sizes, level = measure_levels(coords, batch, num_samples, 1, points_at_level0=shared), 0
    depth = sizes.depth(level)
    # stable: tokens of one cell (equal codes) keep their index order
    orders = torch.stack([torch.sort(serialization_code(coords, batch, name, depth), stable=True).indices for name in order_names])
    if shuffle:  # PTv3 shuffles which order each block uses, per level, in training (drawn on the device)
        orders = orders[torch.randperm(len(order_names), device=coords.device)]
    if shared:
        table, cells = shared_neighbour_table(coords, batch, cpe_kernel)
    else:
        table, cells = neighbour_table(coords, batch, cpe_kernel), None
    return PointLevel(coords, batch, num_samples, orders, table, sizes.counts[level], sizes.device_counts[level], cells)


class PointBatchNorm(nn.BatchNorm1d):
    """BatchNorm1d over points that tolerates levels with a single voxel in training (a tiny radar
    cloud pooled to the top level): batch statistics of one value are undefined, so that step
    normalises with the running statistics instead. ``eps`` and ``momentum`` come from
    PTv3Config (the authors' 1e-3 / 0.01); the state dict is BatchNorm1d's whatever they are."""

    def __init__(self, channels: int, cfg: PTv3Config) -> None:
        super().__init__(channels, eps=cfg.bn_eps, momentum=cfg.bn_momentum)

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
        part = level.partition(self.patch_size)
        points = order[part.index]  # (P, K) point indices
        k = points.shape[1]
        qkv = self.qkv(feat)[points].view(points.shape[0], k, 3, self.heads, c // self.heads)
        q, key, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each (P, heads, K, head_dim)
        attended = F.scaled_dot_product_attention(q, key, v, attn_mask=part.valid[:, None, None, :])
        attended = attended.transpose(1, 2).reshape(-1, c)  # (P * K, C)
        # every point keeps the output of exactly one slot: a gather and a permutation, no mask
        out = attended.new_empty((n, c)).index_copy(0, order, attended[part.kept])
        return self.proj(out)


class PositionalEncoding(nn.Module):
    """PTv3's conditional positional encoding: sparse conv, linear, LayerNorm (added residually)."""

    def __init__(self, channels: int, kernel_size: int) -> None:
        super().__init__()
        self.conv = SubMConv3d(channels, channels, kernel_size, bias=True)
        self.linear = nn.Linear(channels, channels)
        self.norm = nn.LayerNorm(channels)

    def forward(self, feat: torch.Tensor, level: PointLevel) -> torch.Tensor:
        return self.norm(self.linear(self.conv(feat, level.cpe_table, level.cells)))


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
    def __init__(self, in_channels: int, out_channels: int, cfg: PTv3Config) -> None:
        super().__init__(nn.Linear(in_channels, out_channels), PointBatchNorm(out_channels, cfg), nn.GELU())


def pool_clusters(
    coords: torch.Tensor, batch: torch.Tensor, num_clusters: int | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Stride-2 clusters: voxels whose coordinates agree after >> 1. Returns (cluster (N,),
    coarse coords (M, 3), coarse batch (M,)), clusters numbered in key order. ``num_clusters``
    (M, from :func:`measure_levels`) spares the host read of the cluster count."""
    coarse = coords >> 1
    cluster = unique_inverse(voxel_keys(batch, coarse))
    m = int(cluster.max()) + 1 if num_clusters is None else num_clusters
    return cluster, coarse.new_zeros((m, 3)).index_copy_(0, cluster, coarse), batch.new_zeros(m).index_copy_(0, cluster, batch)


def max_pool_features(feat: torch.Tensor, cluster: torch.Tensor, num_clusters: int) -> torch.Tensor:
    """Per-cluster channel-wise max (the buffer takes the source's dtype: autocast-safe)."""
    out = feat.new_zeros((num_clusters, feat.shape[1]))
    return out.scatter_reduce(0, cluster.unsqueeze(1).expand_as(feat), feat, reduce="amax", include_self=False)


class SerializedPooling(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, cfg: PTv3Config) -> None:
        super().__init__()
        self.proj = nn.Linear(in_channels, out_channels)
        self.norm = PointBatchNorm(out_channels, cfg)
        self.act = nn.GELU()

    def forward(self, feat: torch.Tensor, coords: torch.Tensor, batch: torch.Tensor, num_clusters: int | None = None):
        cluster, coarse_coords, coarse_batch = pool_clusters(coords, batch, num_clusters)
        pooled = max_pool_features(self.proj(feat), cluster, coarse_coords.shape[0])
        return self.act(self.norm(pooled)), coarse_coords, coarse_batch, cluster


class SerializedUnpooling(nn.Module):
    def __init__(self, in_channels: int, skip_channels: int, out_channels: int, cfg: PTv3Config) -> None:
        super().__init__()
        self.proj = LinearBnAct(in_channels, out_channels, cfg)
        self.proj_skip = LinearBnAct(skip_channels, out_channels, cfg)

    def forward(self, coarse_feat: torch.Tensor, skip_feat: torch.Tensor, cluster: torch.Tensor) -> torch.Tensor:
        return self.proj_skip(skip_feat) + self.proj(coarse_feat)[cluster]


class PointTransformerV3(nn.Module):
    """Token features in, token features (``cfg.out_channels``) at the input tokens out: voxels
    (tokens "voxel_mean") or points that may share cells (tokens "points")."""

    def __init__(self, cfg: PTv3Config) -> None:
        super().__init__()
        self.cfg = cfg
        stages = len(cfg.enc_depths)
        if not (len(cfg.enc_channels) == len(cfg.enc_heads) == len(cfg.enc_patch_size) == stages):
            raise ValueError("PTv3 encoder depths, channels, heads and patch sizes must have equal lengths")
        if not (len(cfg.dec_depths) == len(cfg.dec_channels) == len(cfg.dec_heads) == len(cfg.dec_patch_size) == stages - 1):
            raise ValueError("PTv3 decoder lists must have one entry fewer than the encoder's")
        self.stem_conv = SubMConv3d(cfg.in_channels, cfg.enc_channels[0], cfg.stem_kernel, bias=False)
        self.stem_norm = PointBatchNorm(cfg.enc_channels[0], cfg)
        self.stem_act = nn.GELU()
        total_blocks = sum(cfg.enc_depths)
        rates = torch.linspace(0, cfg.drop_path, total_blocks, device="cpu").tolist() if total_blocks > 1 else [0.0] * total_blocks
        self.pools = nn.ModuleList()
        self.enc = nn.ModuleList()
        for s in range(stages):
            if s > 0:
                self.pools.append(SerializedPooling(cfg.enc_channels[s - 1], cfg.enc_channels[s], cfg))
            first = sum(cfg.enc_depths[:s])
            self.enc.append(nn.ModuleList(
                PTv3Block(cfg.enc_channels[s], cfg.enc_heads[s], cfg.enc_patch_size[s], i, cfg, rates[first + i])
                for i in range(cfg.enc_depths[s])
            ))
        dec_in = list(cfg.dec_channels) + [cfg.enc_channels[-1]]
        dec_blocks = sum(cfg.dec_depths)
        dec_rates = torch.linspace(0, cfg.drop_path, dec_blocks, device="cpu").tolist() if dec_blocks > 1 else [0.0] * dec_blocks
        self.unpools = nn.ModuleList()
        self.dec = nn.ModuleList()
        for s in range(stages - 1):  # index s = the level it produces; run from the deepest down
            self.unpools.append(SerializedUnpooling(dec_in[s + 1], cfg.enc_channels[s], cfg.dec_channels[s], cfg))
            first = sum(cfg.dec_depths[:s])
            self.dec.append(nn.ModuleList(
                PTv3Block(cfg.dec_channels[s], cfg.dec_heads[s], cfg.dec_patch_size[s], i, cfg, dec_rates[first + i])
                for i in range(cfg.dec_depths[s])
            ))

    def forward(
        self, feat: torch.Tensor, coords: torch.Tensor, batch: torch.Tensor, num_samples: int, sizes: LevelSizes | None = None
    ) -> torch.Tensor:
        """``sizes``: the batch's level sizes (``grid_sample_points(..., levels=stages)``, or
        ``measure_levels(..., points_at_level0=True)`` for tokens "points"); measured here when
        not given. Either way one host read per batch."""
        cfg = self.cfg
        if feat.shape[0] == 0:  # zeros with a (zero) gradient path to every parameter: see zeros_through
            return zeros_through(self, feat, (0, cfg.out_channels))
        stages = len(cfg.enc_depths)
        shared = cfg.tokens == "points"
        if sizes is None:
            sizes = measure_levels(coords, batch, num_samples, stages, points_at_level0=shared)
        if len(sizes.counts) < stages:
            raise ValueError(f"level sizes of {len(sizes.counts)} levels for a PTv3 of {stages} stages")
        shuffle = cfg.shuffle_orders and self.training
        level = build_level(coords, batch, num_samples, cfg.orders, shuffle, cfg.cpe_kernel, sizes, 0, shared)
        if cfg.stem_kernel == cfg.cpe_kernel:
            stem_table, stem_cells = level.cpe_table, level.cells
        elif shared:
            stem_table, stem_cells = shared_neighbour_table(coords, batch, cfg.stem_kernel)
        else:
            stem_table, stem_cells = neighbour_table(coords, batch, cfg.stem_kernel), None
        x = self.stem_act(self.stem_norm(self.stem_conv(feat, stem_table, stem_cells)))
        skips: list[tuple[torch.Tensor, PointLevel]] = []
        clusters: list[torch.Tensor] = []
        for s, blocks in enumerate(self.enc):
            if s > 0:
                x, coords, batch, cluster = self.pools[s - 1](x, level.coords, level.batch, sizes.total(s))
                clusters.append(cluster)
                level = build_level(coords, batch, num_samples, cfg.orders, shuffle, cfg.cpe_kernel, sizes, s)
            for block in blocks:
                x = block(x, level)
            skips.append((x, level))
        for s in range(len(self.dec) - 1, -1, -1):
            skip_feat, level = skips[s]
            x = self.unpools[s](x, skip_feat, clusters[s])
            for block in self.dec[s]:
                x = block(x, level)
        return x
