"""Radar sweeps of the synthetic world (Continental ARS408-like), in the sensor frame.

Returns come from the object faces that face the sensor, where the sensor's horizontal
plane cuts them (z = 0 in the sensor frame, as in every real file); static clutter from
building fronts and poles; and random ghosts. A return behind a nearer object (in the
2D view from the sensor) is dropped. Fields:

* vx, vy: the radial velocity of the point relative to the sensor, decomposed along the
  line of sight, in the sensor frame (the ARS408 measures Doppler only);
* vx_comp, vy_comp: the same after ego-motion compensation (radial part of the point's
  own velocity over ground), also in the sensor frame;
* dyn_prop, ambig_state, invalid_state, pdh0, rms fields: mixtures like real files, with
  object returns more often valid and unambiguous than clutter.
"""
from __future__ import annotations

import numpy as np

from car1_data.conventions import RADAR_MAX_POINTS_PER_SWEEP, invert
from car1_data.nuscenes.radar_pcd import RADAR_DTYPE
from car1_data.synth import catalog
from car1_data.synth import world as W
from car1_data.synth.render import object_corners

# Field of view: (half-angle deg, max range m), near and far beams.
FOV = ((10.0, 200.0), (45.0, 80.0), (60.0, 30.0))
RANGE_SIGMA = 0.12
AZIMUTH_SIGMA = np.radians(0.3)
VEL_SIGMA = 0.1
GHOSTS_PER_SWEEP = 25.0
REFLECTOR_DETECT_P = 0.65

_INVALID_OBJ = ((0, 0.78), (4, 0.06), (11, 0.06), (9, 0.04), (16, 0.03), (7, 0.03))
_INVALID_CLUTTER = ((0, 0.35), (4, 0.15), (11, 0.15), (9, 0.1), (16, 0.08), (7, 0.1), (15, 0.03), (3, 0.02), (10, 0.02))


def _choice(rng, table, n):
    vals = np.array([v for v, _ in table])
    p = np.array([p for _, p in table], dtype=np.float64)
    return vals[rng.choice(len(vals), size=n, p=p / p.sum())]


def _in_fov(az: np.ndarray, r: np.ndarray) -> np.ndarray:
    ok = np.zeros(az.shape, dtype=bool)
    a = np.degrees(np.abs(az))
    for half, rmax in FOV:
        ok |= (a <= half) & (r <= rmax)
    return ok & (r > 0.5)


def _object_returns(scene, rng, sensor_xy, centres, yaws, vel):
    """Candidate returns on the object faces that face the sensor:
    (xy global, velocity global, rcs, object index)."""
    objs = scene.objects
    n = len(objs)
    empty = (np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0, dtype=np.int64))
    if n == 0:
        return empty
    # Footprint loop: corners 0 (+x+y), 2 (+x-y), 6 (-x-y), 4 (-x+y) (render's corner order).
    a = object_corners(centres, yaws, objs.size)[:, [0, 2, 6, 4], :2]  # (N, 4, 2)
    b = np.roll(a, -1, axis=1)
    mid = (a + b) / 2
    outward = mid - centres[:, None, :2]
    to_sensor = sensor_xy - mid
    cos_inc = (outward * to_sensor).sum(-1) / (
        np.linalg.norm(outward, axis=-1) * np.linalg.norm(to_sensor, axis=-1) + 1e-9)
    weight = np.where(cos_inc > 0.05, np.linalg.norm(b - a, axis=-1) * cos_inc, 0.0)  # (N, 4)
    dist = np.linalg.norm(centres[:, :2] - sensor_xy, axis=1)
    base = np.array([catalog.CATEGORY_BY_NAME[c].returns_per_sweep for c in objs.category])
    wsum = weight.sum(1)
    lam = base * np.clip(40.0 / np.maximum(dist, 1.0), 0.3, 2.0) * np.minimum(1.5, 0.35 + wsum / 3.0)
    lam = np.where((wsum > 0) & (dist < 200.0), lam, 0.0)
    m = rng.poisson(lam)
    owner = np.repeat(np.arange(n), m)
    if len(owner) == 0:
        return empty
    cum = np.cumsum(weight, axis=1)[owner]
    u = rng.random(len(owner)) * wsum[owner]
    edge = np.minimum((cum < u[:, None]).sum(1), 3)
    f = rng.random(len(owner))[:, None]
    pts = a[owner, edge] + f * (b[owner, edge] - a[owner, edge])
    rcs_mean = np.array([catalog.CATEGORY_BY_NAME[c].rcs_dbsm[0] for c in objs.category])
    rcs_std = np.array([catalog.CATEGORY_BY_NAME[c].rcs_dbsm[1] for c in objs.category])
    rcs = rng.normal(rcs_mean[owner], rcs_std[owner])
    return pts, vel[owner], rcs, owner


def _occluded(sensor_xy, pts, owner, centres, yaws, sizes):
    """True where a point lies behind another object as seen from the sensor (2D)."""
    if len(pts) == 0 or len(centres) == 0:
        return np.zeros(len(pts), dtype=bool)
    fp = object_corners(centres, yaws, sizes)[:, [0, 2, 6, 4], :2] - sensor_xy  # (N, 4, 2)
    c_ang = np.arctan2(centres[:, 1] - sensor_xy[1], centres[:, 0] - sensor_xy[0])
    ang = np.arctan2(fp[..., 1], fp[..., 0])
    half = np.abs((ang - c_ang[:, None] + np.pi) % (2 * np.pi) - np.pi).max(1)
    near = np.linalg.norm(fp, axis=-1).min(1)
    rel = pts - sensor_xy
    p_ang = np.arctan2(rel[:, 1], rel[:, 0])
    p_r = np.linalg.norm(rel, axis=1)
    dang = np.abs((p_ang[:, None] - c_ang[None] + np.pi) % (2 * np.pi) - np.pi)
    behind = (dang < half[None] * 0.9) & (p_r[:, None] > near[None] + 0.4)
    behind[np.arange(len(pts))[owner >= 0], owner[owner >= 0]] = False
    return behind.any(1)


def radar_sweep(scene: W.Scene, sensor_to_ego: np.ndarray, t: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One sweep: structured RADAR_DTYPE points in the sensor frame, and the owning object
    index of every point (-1 for clutter)."""
    ego_to_global = scene.ego_pose(t)
    sensor_to_global = ego_to_global @ sensor_to_ego
    global_to_sensor = invert(sensor_to_global)
    sensor_xy = sensor_to_global[:2, 3]
    v_sensor = scene.sensor_velocity(t, sensor_to_ego)

    centres, yaws, vel = scene.object_states(t)
    p_obj, v_obj, rcs_obj, own_obj = _object_returns(scene, rng, sensor_xy, centres, yaws, vel)

    refl = scene.reflectors
    close = np.linalg.norm(refl[:, :2] - sensor_xy, axis=1) < 200.0
    refl = refl[close & (rng.random(len(refl)) < REFLECTOR_DETECT_P)]
    p_ref = refl[:, :2] + rng.normal(0.0, 0.15, (len(refl), 2))

    xy = np.concatenate([p_obj, p_ref])
    vg = np.concatenate([v_obj, np.zeros((len(p_ref), 2))])
    rcs = np.concatenate([rcs_obj, refl[:, 2]])
    owner = np.concatenate([own_obj, np.full(len(p_ref), -1)])
    occl = _occluded(sensor_xy, xy, owner, centres, yaws, scene.objects.size)
    xy, vg, rcs, owner = xy[~occl], vg[~occl], rcs[~occl], owner[~occl]

    # Into the sensor frame, on its horizontal plane.
    R = global_to_sensor[:2, :2]
    local = xy @ R.T + global_to_sensor[:2, 3]
    # Ghosts: random positions in the field of view, mostly static.
    n_ghost = rng.poisson(GHOSTS_PER_SWEEP)
    g_az = rng.uniform(-np.radians(55), np.radians(55), n_ghost)
    g_r = rng.uniform(3.0, 180.0, n_ghost)
    ghosts = np.stack([g_r * np.cos(g_az), g_r * np.sin(g_az)], 1)
    g_v = np.where(rng.random((n_ghost, 1)) < 0.2, rng.normal(0.0, 4.0, (n_ghost, 2)), 0.0)
    local = np.concatenate([local, ghosts])
    vg_local = np.concatenate([vg @ R.T, g_v])
    rcs = np.concatenate([rcs, rng.normal(0.0, 5.0, n_ghost)])
    owner = np.concatenate([owner, np.full(n_ghost, -1)])
    v_sensor_local = R @ v_sensor

    r = np.linalg.norm(local, axis=1)
    az = np.arctan2(local[:, 1], local[:, 0])
    # Measurement noise in range and azimuth.
    r = r + rng.normal(0.0, RANGE_SIGMA, len(r))
    az = az + rng.normal(0.0, AZIMUTH_SIGMA, len(az))
    keep = _in_fov(az, r)
    r, az, vg_local, rcs, owner = r[keep], az[keep], vg_local[keep], rcs[keep], owner[keep]
    order = np.argsort(r, kind="stable")
    # The sensor reports at most 125 clusters: object returns first, then the nearest clutter.
    order = np.concatenate([order[owner[order] >= 0], order[owner[order] < 0]])[:RADAR_MAX_POINTS_PER_SWEEP]
    order = order[np.argsort(r[order], kind="stable")]
    r, az, vg_local, rcs, owner = r[order], az[order], vg_local[order], rcs[order], owner[order]
    n = len(r)

    los = np.stack([np.cos(az), np.sin(az)], 1)
    v_rad_comp = (vg_local * los).sum(1) + rng.normal(0.0, VEL_SIGMA, n)
    v_rad = v_rad_comp - (v_sensor_local[None] * los).sum(1)

    out = np.zeros(n, dtype=RADAR_DTYPE)
    out["x"] = np.round(r * np.cos(az), 1)
    out["y"] = np.round(r * np.sin(az), 1)
    out["z"] = 0.0
    out["id"] = np.arange(n)
    out["rcs"] = np.round(np.clip(rcs, -10.0, 40.0) * 2) / 2
    out["vx"] = np.round(v_rad * los[:, 0] * 4) / 4
    out["vy"] = np.round(v_rad * los[:, 1] * 4) / 4
    out["vx_comp"] = v_rad_comp * los[:, 0]
    out["vy_comp"] = v_rad_comp * los[:, 1]
    out["is_quality_valid"] = 1

    is_obj = owner >= 0
    speed = np.linalg.norm(vg_local, axis=1)
    moving = speed > 0.5
    dyn = _choice(rng, ((1, 0.62), (3, 0.25), (5, 0.03), (4, 0.06), (7, 0.04)), n)
    radial_share = np.abs(v_rad_comp) / np.maximum(speed, 1e-6)
    dyn_moving = np.where(radial_share < 0.3, 6, np.where(v_rad_comp < 0, 2, 0))
    dyn = np.where(moving, np.where(rng.random(n) < 0.93, dyn_moving, 4), dyn)
    out["dyn_prop"] = dyn
    out["ambig_state"] = np.where(rng.random(n) < np.where(is_obj, 0.92, 0.72), 3, _choice(rng, ((0, 0.5), (1, 0.38), (2, 0.12)), n))
    out["invalid_state"] = np.where(is_obj, _choice(rng, _INVALID_OBJ, n), _choice(rng, _INVALID_CLUTTER, n))
    out["pdh0"] = np.where(is_obj, _choice(rng, ((1, 0.8), (3, 0.15), (6, 0.05)), n),
                           _choice(rng, ((1, 0.45), (3, 0.4), (6, 0.15)), n))
    out["x_rms"] = rng.choice([19, 20, 21, 22], n, p=[0.45, 0.3, 0.2, 0.05])
    out["y_rms"] = rng.choice([19, 20, 21, 22, 23, 24], n, p=[0.4, 0.25, 0.18, 0.1, 0.05, 0.02])
    out["vx_rms"] = rng.choice([16, 17, 18], n, p=[0.72, 0.21, 0.07])
    out["vy_rms"] = 3
    unknown = dyn == 4
    for f in ("x_rms", "y_rms", "vx_rms", "vy_rms"):
        out[f][unknown] = 0
    return out, owner
