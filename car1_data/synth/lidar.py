"""A coarse LIDAR_TOP key-frame cloud: 32 beams x 1 degree, ray-cast against the object
boxes and the ground plane. It exists so the files and num_lidar_pts are real; it is not a
model of the Velodyne HDL-32E (no intensity physics, no dropouts, no motion distortion)."""
from __future__ import annotations

import numpy as np

from car1_data.synth import world as W

ELEVATIONS = np.radians(np.linspace(-30.67, 10.67, 32))
AZIMUTHS = np.radians(np.arange(0.0, 360.0, 1.0))
MAX_RANGE = 70.0


def ray_box_entry(origins: np.ndarray, dirs: np.ndarray, centres: np.ndarray, yaws: np.ndarray,
                  sizes: np.ndarray) -> np.ndarray:
    """(R, N) ray parameter where each ray enters each box (inf where it misses); boxes are
    yawed about z, sizes (width, length, height). Rays: origins (R, 3) or (3,), dirs (R, 3)."""
    c, s = np.cos(yaws), np.sin(yaws)
    o = np.broadcast_to(origins, dirs.shape)[:, None, :] - centres[None]  # (R, N, 3)
    ox = o[..., 0] * c + o[..., 1] * s
    oy = -o[..., 0] * s + o[..., 1] * c
    oz = o[..., 2]
    dx = dirs[:, None, 0] * c + dirs[:, None, 1] * s
    dy = -dirs[:, None, 0] * s + dirs[:, None, 1] * c
    dz = np.broadcast_to(dirs[:, None, 2], dx.shape)
    half = (sizes[:, 1] / 2, sizes[:, 0] / 2, sizes[:, 2] / 2)
    t_near = np.full(ox.shape, -np.inf)
    t_far = np.full(ox.shape, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for oo, dd, h in ((ox, dx, half[0]), (oy, dy, half[1]), (oz, dz, half[2])):
            inv = 1.0 / dd
            t1 = (-h[None] - oo) * inv
            t2 = (h[None] - oo) * inv
            lo = np.minimum(t1, t2)
            hi = np.maximum(t1, t2)
            parallel = np.abs(dd) < 1e-12
            inside = np.abs(oo) <= h[None]
            lo = np.where(parallel, np.where(inside, -np.inf, np.inf), lo)
            hi = np.where(parallel, np.where(inside, np.inf, -np.inf), hi)
            t_near = np.maximum(t_near, lo)
            t_far = np.minimum(t_far, hi)
    hit = (t_near <= t_far) & (t_near > 0)
    return np.where(hit, t_near, np.inf)


def lidar_sweep(scene: W.Scene, lidar_to_ego: np.ndarray, t: float, rng: np.random.Generator):
    """(points (P, 5) float32 in the lidar frame: x y z intensity ring, hits per object (N,))."""
    lidar_to_global = scene.ego_pose(t) @ lidar_to_ego
    el, az = np.meshgrid(ELEVATIONS, AZIMUTHS, indexing="ij")
    ring = np.broadcast_to(np.arange(32)[:, None], el.shape).ravel()
    d_l = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
    d_g = d_l @ lidar_to_global[:3, :3].T
    o = lidar_to_global[:3, 3]
    t_best = np.full(len(d_g), np.inf)
    who = np.full(len(d_g), -1)
    n = len(scene.objects)
    if n:
        centres, yaws, _ = scene.object_states(t)
        near = np.linalg.norm(centres[:, :2] - o[:2], axis=1) < MAX_RANGE + 15
        idx = np.nonzero(near)[0]
        if len(idx):
            tt = ray_box_entry(o, d_g, centres[idx], yaws[idx], scene.objects.size[idx])
            j = np.argmin(tt, axis=1)
            t_best = tt[np.arange(len(tt)), j]
            who = np.where(np.isfinite(t_best), idx[j], -1)
    ground = np.where(d_g[:, 2] < -1e-6, -o[2] / np.where(d_g[:, 2] < -1e-6, d_g[:, 2], -1.0), np.inf)
    use_ground = ground < t_best
    t_hit = np.where(use_ground, ground, t_best)
    who = np.where(use_ground, -1, who)
    ok = t_hit < MAX_RANGE
    ok &= rng.random(len(ok)) < 0.9
    p_l = d_l[ok] * t_hit[ok, None]
    p_l += rng.normal(0.0, 0.02, p_l.shape)
    intensity = np.where(who[ok] >= 0, rng.uniform(10, 60, ok.sum()), rng.uniform(1, 15, ok.sum()))
    pts = np.concatenate([p_l, intensity[:, None], ring[ok, None].astype(np.float64)], axis=1).astype(np.float32)
    counts = np.bincount(who[ok][who[ok] >= 0], minlength=n)[:n]
    return pts, counts
