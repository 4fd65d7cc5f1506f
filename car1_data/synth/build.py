"""Build a synthetic world: the scenes placed apart in their locations' frames, each scene end
to end (motion, renders, radar, lidar, records), then per location the semantic-prior PNG and
the map expansion, the tables, splits and the completion marker, in a temporary folder renamed
into place at the end, so a half-written world never looks complete."""
from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from car1_data.conventions import CAMERA_ORDER, RADAR_ORDER, REF_CHANNEL, rotation_from_euler, rotation_to_quaternion
from car1_data.errors import Car1InputError
from car1_data.nuscenes.radar_pcd import write_radar_pcd
from car1_data.synth import catalog, expansion, lidar, radar, render, tables
from car1_data.synth import world as W
from car1_data.synth.streetmap import build_street_map
from car1_data.synth.rig import CAMERA_OFFSETS_MS, RADAR_PERIOD_US, SAMPLE_PERIOD_US, make_rig

COMPLETE_MARKER = "car1_synth_complete.json"
ANNOTATION_RANGE = 60.0  # metres from the ego at which objects are annotated
_BASE_TIMESTAMP_US = 1_533_000_000_000_000  # mid 2018, like nuScenes


@dataclass(frozen=True)
class SynthConfig:
    seed: int = 0
    scenes: int = 4
    samples_per_scene: int = 10
    objects_per_scene: int = 40
    version: str = "v1.0-trainval"
    val_scenes: int | None = None  # default: a quarter of the scenes (at least 1 when there are 2+)
    workers: int = 2
    jpeg_quality: int = 90
    map: bool = True  # write maps/expansion/<location>.json (the images show the street either way)

    def validate(self) -> None:
        if self.scenes < 1:
            raise Car1InputError(f"--scenes {self.scenes}: need at least 1 scene")
        if self.samples_per_scene < 2:
            raise Car1InputError(f"--samples {self.samples_per_scene}: need at least 2 samples per scene")
        if self.objects_per_scene < 0:
            raise Car1InputError(f"--objects {self.objects_per_scene}: must be 0 or more")
        if self.workers < 1:
            raise Car1InputError(f"--workers {self.workers}: must be 1 or more")
        if not (1 <= self.jpeg_quality <= 100):
            raise Car1InputError(f"--jpeg-quality {self.jpeg_quality}: must be in 1..100")
        if not self.version or "/" in self.version or self.version.startswith("."):
            raise Car1InputError(f"--version {self.version!r}: must be a plain folder name such as v1.0-trainval")
        if self.val_scenes is not None and not (0 <= self.val_scenes <= self.scenes):
            raise Car1InputError(f"--val-scenes {self.val_scenes}: must be between 0 and --scenes ({self.scenes})")

    @property
    def n_val(self) -> int:
        if self.val_scenes is not None:
            return self.val_scenes
        return max(1, self.scenes // 4) if self.scenes >= 2 else 0


def scene_names(config: SynthConfig) -> list[str]:
    return [f"scene-{5001 + i:04d}" for i in range(config.scenes)]


def _quat_yaw(yaw: float) -> list[float]:
    return [float(v) for v in rotation_to_quaternion(rotation_from_euler(float(yaw)))]


def _pose_record(token: str, ts: int, T: np.ndarray) -> dict:
    return {"token": token, "timestamp": int(ts), "rotation": [float(v) for v in rotation_to_quaternion(T[:3, :3])],
            "translation": [float(v) for v in T[:3, 3]]}


def _forced_vehicles(index: int, n_scenes: int) -> list[str]:
    """Every vehicle category appears somewhere in the world: scene i owns categories i, i+n, ..."""
    names = [c.name for c in catalog.VEHICLE_CATEGORIES]
    return [c for j, c in enumerate(names) if j % n_scenes == index]


def make_scene(index: int, config: SynthConfig, offset: tuple[float, float] = (0.0, 0.0)) -> W.Scene:
    scene = W.generate_scene(index, config.seed, config.samples_per_scene, config.objects_per_scene,
                             _forced_vehicles(index, config.scenes))
    scene.name = scene_names(config)[index]
    scene.place(offset)
    return scene


def scene_offsets(config: SynthConfig) -> list[tuple[float, float]]:
    """Where each scene goes in its location's frame (``world.place_apart`` of the streets' footprints)."""
    scenes = [make_scene(i, config) for i in range(config.scenes)]
    return W.place_apart([s.location for s in scenes], [build_street_map(s).footprint() for s in scenes])


def build_scene(index: int, config: SynthConfig, root: Path, offset: tuple[float, float],
                progress: Callable[[], None] | None = None) -> dict:
    """Generate scene ``index`` (placed at ``offset``) into ``root`` (files) and return its table records."""
    scene = make_scene(index, config, offset)
    rng = np.random.default_rng([config.seed, index, 0xF11E])
    tok = tables.Tokens(np.random.default_rng([config.seed, index, 0x70C]))
    rig = make_rig(rng)
    raster = render.build_ground_raster(build_street_map(scene))
    noise = render.noise_field(rng, 1600, 900)

    t0_us = _BASE_TIMESTAMP_US + index * 3_600_000_000 + int(rng.integers(0, 1_000_000_000))
    date = time.strftime("%Y-%m-%d-%H-%M-%S", time.gmtime(t0_us / 1e6))
    boston = scene.location == "boston-seaport"
    vehicle = "n008" if boston else "n015"
    logfile = f"{vehicle}-{date}{'-0400' if boston else '+0800'}"

    log_token = tok()
    recs: dict[str, list[dict]] = {name: [] for name in tables.TABLE_NAMES if name not in
                                   ("category", "attribute", "visibility", "sensor", "map")}
    recs["log"].append({"token": log_token, "logfile": logfile, "vehicle": vehicle,
                        "date_captured": date[:10], "location": scene.location})

    calib = {}
    for ch, cam in rig.cameras.items():
        calib[ch] = tok()
        recs["calibrated_sensor"].append({
            "token": calib[ch], "sensor_token": tables.fixed_token("sensor", ch),
            "translation": [float(v) for v in cam.sensor_to_ego[:3, 3]],
            "rotation": [float(v) for v in rotation_to_quaternion(cam.sensor_to_ego[:3, :3])],
            "camera_intrinsic": [[float(v) for v in row] for row in cam.intrinsic]})
    for ch, T in [(REF_CHANNEL, rig.lidar_to_ego)] + [(c, r.sensor_to_ego) for c, r in rig.radars.items()]:
        calib[ch] = tok()
        recs["calibrated_sensor"].append({
            "token": calib[ch], "sensor_token": tables.fixed_token("sensor", ch),
            "translation": [float(v) for v in T[:3, 3]], "rotation": [float(v) for v in rotation_to_quaternion(T[:3, :3])],
            "camera_intrinsic": []})

    n_s = config.samples_per_scene
    sample_t = np.array([k * SAMPLE_PERIOD_US + (int(rng.integers(-8000, 8000)) if k else 0) for k in range(n_s)])
    sample_tokens = [tok() for _ in range(n_s)]
    samples = [{"token": sample_tokens[k], "timestamp": int(t0_us + sample_t[k]), "scene_token": ""} for k in range(n_s)]
    tables.link_chain(samples)
    scene_token = tok()
    for s in samples:
        s["scene_token"] = scene_token

    def sd_record(ch, kind_dir, ext, t_rel_us, k, key, width=0, height=0):
        token = tok()
        ts = int(t0_us + t_rel_us)
        rec = {"token": token, "sample_token": sample_tokens[k], "ego_pose_token": token,
               "calibrated_sensor_token": calib[ch], "timestamp": ts, "fileformat": ext.split(".")[0],
               "is_key_frame": key, "height": height, "width": width,
               "filename": f"{kind_dir}/{ch}/{logfile}__{ch}__{ts}.{ext}", "prev": "", "next": ""}
        pose = scene.ego_pose(t_rel_us * 1e-6)
        recs["ego_pose"].append(_pose_record(token, ts, pose))
        return rec, pose

    n_obj = len(scene.objects)
    own = np.zeros((n_s, n_obj))
    vis = np.zeros((n_s, n_obj))
    radar_hits = np.zeros((n_s, n_obj), dtype=np.int64)
    lidar_hits = np.zeros((n_s, n_obj), dtype=np.int64)

    # Radar chains: sweeps every ~74 ms; the key frame is the sweep nearest the sample time.
    radar_chains = {}
    for ch in RADAR_ORDER:
        phase = int(rng.integers(-RADAR_PERIOD_US // 2, RADAR_PERIOD_US // 2))
        times = []
        t = phase
        while t <= sample_t[-1] + RADAR_PERIOD_US // 2:
            times.append(t)
            t += RADAR_PERIOD_US + int(rng.integers(-600, 600))
        times = np.array(times)
        key_idx = [int(np.argmin(np.abs(times - st))) for st in sample_t]
        times = times[key_idx[0]: key_idx[-1] + 1]
        key_idx = [i - key_idx[0] for i in key_idx]
        radar_chains[ch] = (times, key_idx)

    radar_recs: dict[str, list[dict]] = {ch: [] for ch in RADAR_ORDER}

    def radar_sweeps_of_sample(k: int) -> None:
        """The sweeps that belong to sample k: those after key frame k-1 up to key frame k."""
        for ch in RADAR_ORDER:
            times, key_idx = radar_chains[ch]
            first = key_idx[k - 1] + 1 if k else 0
            for i in range(first, key_idx[k] + 1):
                key = i == key_idx[k]
                rec, _ = sd_record(ch, "samples" if key else "sweeps", "pcd", int(times[i]), k, key)
                points, owner = radar.radar_sweep(scene, rig.radars[ch].sensor_to_ego, times[i] * 1e-6, rng)
                if key:
                    radar_hits[k] += np.bincount(owner[owner >= 0], minlength=n_obj)[:n_obj]
                write_radar_pcd(root / rec["filename"], points)
                radar_recs[ch].append(rec)

    # Sample by sample: lidar and camera key frames, and the radar sweeps up to the key frame.
    for k in range(n_s):
        rec, pose = sd_record(REF_CHANNEL, "samples", "pcd.bin", int(sample_t[k]), k, True)
        pts, hits = lidar.lidar_sweep(scene, rig.lidar_to_ego, sample_t[k] * 1e-6, rng)
        lidar_hits[k] = hits
        path = root / rec["filename"]
        path.parent.mkdir(parents=True, exist_ok=True)
        pts.tofile(path)
        recs["sample_data"].append(rec)
        for ch in CAMERA_ORDER:
            t_cam = int(sample_t[k] + CAMERA_OFFSETS_MS[ch] * 1000 + rng.normal(0.0, 1500.0))
            rec, pose = sd_record(ch, "samples", "jpg", t_cam, k, True, 1600, 900)
            out = render.render_camera(scene, raster, rig.cameras[ch], pose, t_cam * 1e-6, noise, rng)
            own[k] += out.own_px
            vis[k] += out.visible_px
            path = root / rec["filename"]
            path.parent.mkdir(parents=True, exist_ok=True)
            ok, buf = cv2.imencode(".jpg", out.image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality])
            buf.tofile(str(path))
            recs["sample_data"].append(rec)
        radar_sweeps_of_sample(k)
        if progress is not None:
            progress()

    for ch in RADAR_ORDER:
        tables.link_chain(radar_recs[ch])
        recs["sample_data"].extend(radar_recs[ch])
    for ch in (REF_CHANNEL,) + CAMERA_ORDER:
        tables.link_chain([r for r in recs["sample_data"] if r["calibrated_sensor_token"] == calib[ch]])

    # Annotations: objects within range of the ego, over one contiguous run of samples.
    ego_xy = np.array([scene.ego_pose(t * 1e-6)[:2, 3] for t in sample_t])
    states = [scene.object_states(t * 1e-6) for t in sample_t]
    for j in range(n_obj):
        near = [np.linalg.norm(states[k][0][j, :2] - ego_xy[k]) <= ANNOTATION_RANGE for k in range(n_s)]
        if not any(near):
            continue
        first, last = near.index(True), n_s - 1 - near[::-1].index(True)
        inst_token = tok()
        anns = []
        for k in range(first, last + 1):
            centre, yaw = states[k][0][j], states[k][1][j]
            frac = vis[k, j] / own[k, j] if own[k, j] > 0 else 0.0
            anns.append({
                "token": tok(), "sample_token": sample_tokens[k], "instance_token": inst_token,
                "visibility_token": catalog.visibility_token(frac),
                "attribute_tokens": [tables.fixed_token("attribute", a) for a in scene.objects.attributes[j]],
                "translation": [float(v) for v in centre], "size": [float(v) for v in scene.objects.size[j]],
                "rotation": _quat_yaw(yaw), "prev": "", "next": "",
                "num_lidar_pts": int(lidar_hits[k, j]), "num_radar_pts": int(radar_hits[k, j]),
            })
        tables.link_chain(anns)
        recs["sample_annotation"].extend(anns)
        recs["instance"].append({"token": inst_token, "category_token": tables.fixed_token("category", scene.objects.category[j]),
                                 "nbr_annotations": len(anns), "first_annotation_token": anns[0]["token"],
                                 "last_annotation_token": anns[-1]["token"]})
    recs["sample"] = samples
    recs["scene"].append({"token": scene_token, "log_token": log_token, "nbr_samples": n_s,
                          "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                          "name": scene.name, "description": scene.description})
    return recs


def _scene_worker(args):
    index, config, root, offset = args
    return index, build_scene(index, config, Path(root), offset)


def write_location_maps(root: Path, config: SynthConfig, offsets: list[tuple[float, float]],
                        log_tokens: list[str]) -> list[dict]:
    """Per location (in order of first use): the semantic-prior PNG ``maps/<token>.png`` and
    with ``config.map`` the expansion ``maps/expansion/<location>.json``; returns the map table."""
    scenes = [make_scene(i, config, offsets[i]) for i in range(config.scenes)]
    records = []
    (root / "maps").mkdir(parents=True, exist_ok=True)
    for loc in dict.fromkeys(s.location for s in scenes):
        members = [s for s in scenes if s.location == loc]
        streets = [build_street_map(s) for s in members]
        prior = render.location_prior([render.build_ground_raster(st) for st in streets])
        token = tables.Tokens(np.random.default_rng([config.seed, W.LOCATIONS.index(loc), 0x3A9]))()
        filename = f"maps/{token}.png"
        cv2.imwrite(str(root / filename), prior)
        records.append({"category": "semantic_prior", "token": token, "filename": filename,
                        "log_tokens": [log_tokens[s.index] for s in members]})
        if config.map:
            height, width = prior.shape
            out = expansion.empty_expansion((width * W.MAP_RESOLUTION, height * W.MAP_RESOLUTION))
            for s, st in zip(members, streets):
                expansion.add_street(out, st, tables.Tokens(np.random.default_rng([config.seed, s.index, 0xE4A])))
            expansion.write_expansion(root / "maps" / "expansion" / f"{loc}.json", out)
    return records


def generate_world(out_dir: str | os.PathLike, config: SynthConfig, overwrite: bool = False,
                   progress: Callable[[int], None] | None = None) -> Path:
    """Write a complete synthetic nuScenes dataroot to ``out_dir``; returns its path.

    ``progress(n)`` is called with the number of key frames just finished."""
    config.validate()
    out = Path(out_dir).resolve()
    if out.exists():
        if not out.is_dir():
            raise Car1InputError(f"--out {out}: exists and is not a folder")
        if any(out.iterdir()) and not overwrite:
            raise Car1InputError(f"--out {out}: folder exists and is not empty; pass --overwrite to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f"{out.name}.tmp-{os.getpid()}-{time.time_ns() % 10**9}"
    tmp.mkdir()
    try:
        results: dict[int, dict] = {}
        offsets = scene_offsets(config)
        jobs = [(i, config, str(tmp), offsets[i]) for i in range(config.scenes)]
        if config.workers > 1 and config.scenes > 1:
            ctx = mp.get_context("spawn")
            with ctx.Pool(min(config.workers, config.scenes)) as pool:
                for index, recs in pool.imap_unordered(_scene_worker, jobs):
                    results[index] = recs
                    if progress:
                        progress(config.samples_per_scene)
        else:
            for i in range(config.scenes):
                results[i] = build_scene(i, config, tmp, offsets[i], (lambda: progress(1)) if progress else None)
        merged = {
            "category": tables.category_records(), "attribute": tables.attribute_records(),
            "visibility": tables.visibility_records(), "sensor": tables.sensor_records(),
        }
        merged["map"] = write_location_maps(tmp, config, offsets, [results[i]["log"][0]["token"] for i in range(config.scenes)])
        for name in tables.TABLE_NAMES:
            if name not in merged:
                merged[name] = [r for i in range(config.scenes) for r in results[i][name]]
        names = scene_names(config)
        n_val = config.n_val
        splits = {"train": names[: len(names) - n_val], "val": names[len(names) - n_val:]}
        tables.write_tables(tmp / config.version, merged, splits)
        settings = {k: v for k, v in asdict(config).items() if k != "workers"}  # workers do not change the world
        marker = {"generator": "car1 synth", "config": settings, "scenes": names, "splits": splits,
                  "samples": len(merged["sample"]), "annotations": len(merged["sample_annotation"])}
        tables.write_json(tmp / COMPLETE_MARKER, marker)
        if out.exists():
            old = out.parent / f"{out.name}.old-{os.getpid()}-{time.time_ns() % 10**9}"
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
