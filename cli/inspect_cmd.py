"""``car1 inspect``: report what a prepare run would find in a dataroot, or what a prepared
store holds (``car1 inspect X.zarr``, with ``--verify`` reading every chunk)."""
from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path

import numpy as np
import simplejpeg
import typer

from car1_data.conventions import CAMERA_ORDER, MIN_TARGET_VISIBILITY, RADAR_ORDER, VEHICLE_CATEGORY_PREFIX
from car1_data.errors import Car1InputError
from car1_data.nuscenes.index import NuScenesIndex, build_index
from car1_data.store.prepare import progress_path, store_path
from car1_data.store.layout import (SCHEMA_VERSION, ArrayReader, MapCapacity, StoreTables, check_schema, read_car1_attrs, store_arrays,
                                    store_layouts, store_reader)
from cli.common import input_errors_exit_2
from cli.app import app


def summarise_index(index: NuScenesIndex) -> dict:
    """Counts a user checks before a long prepare run: samples, boxes, files on disk."""
    columns = index.samples  # SampleColumns: counted from its columns, no SampleInfo built
    names = columns.category_names[columns.annotation_category]
    categories: Counter = Counter(names.tolist())
    is_vehicle = np.array([name.startswith(VEHICLE_CATEGORY_PREFIX) for name in columns.category_names.tolist()], dtype=bool)
    visibility: Counter = Counter(columns.annotation_visibility[is_vehicle[columns.annotation_category]].tolist())
    missing_cameras = sum(not os.path.exists(path) for path in columns.camera_paths())
    missing_key_radar = sum(not os.path.exists(path) for path in columns.radar_key_frame_paths())
    older = [path for path, _ in columns.older_sweep_paths(index.radar_sweeps)]
    sweeps = len(older)
    missing = [path for path in older if not os.path.exists(path)]
    missing_sweeps, first_missing_sweep = len(missing), (missing[0] if missing else None)
    vehicles_total = sum(visibility.values())
    return {
        "dataroot": index.dataroot,
        "version": index.version,
        "split": index.split,
        "scenes": [s.name for s in index.scenes],
        "samples": len(index),
        "annotations": sum(categories.values()),
        "vehicle_annotations": vehicles_total,
        "vehicle_visibility_tokens": {str(k): visibility[k] for k in sorted(visibility)},
        "vehicle_targets": sum(n for k, n in visibility.items() if k >= MIN_TARGET_VISIBILITY),
        "categories": dict(sorted(categories.items())),
        "missing_camera_images": missing_cameras,
        "missing_radar_key_frames": missing_key_radar,
        "radar_sweeps_before_key_frames": sweeps,
        "missing_radar_sweeps": missing_sweeps,
        "first_missing_radar_sweep": first_missing_sweep,
    }


# --------------------------------------------------------------------------- a prepared store


def _tree_bytes(path: Path) -> int:
    """Bytes of the files under ``path`` (file sizes, not allocated blocks)."""
    total = 0
    for folder, _dirs, files in os.walk(path):
        total += sum(os.path.getsize(os.path.join(folder, f)) for f in files)
    return total


def _stats(values: np.ndarray) -> dict:
    if len(values) == 0:
        return {"mean": None, "min": None, "max": None}
    return {"mean": float(np.mean(values)), "min": int(np.min(values)), "max": int(np.max(values))}


def _expected_array_names(meta: dict) -> list[str]:
    """The arrays a store of this schema must have (capacities from its attrs)."""
    try:
        map_meta = meta.get("map")
        map_capacity = MapCapacity(int(map_meta["vertex_capacity"]), int(map_meta["ring_capacity"])) if map_meta else None
        specs = store_arrays(int(meta["radar"]["capacity"]), int(meta["boxes"]["capacity"]), int(meta["jpeg_capacity"]),
                             map_capacity)
    except (KeyError, TypeError, ValueError):
        return []
    return [spec.name for spec in specs]


def _array_names(path: Path) -> list[str]:
    """Every array under the store (a folder whose zarr.json says node_type array), read from
    the zarr.json files themselves: a damaged one is named, in one line."""
    names = []
    for folder, dirs, files in os.walk(path):
        if "zarr.json" not in files or Path(folder) == path:
            continue
        metadata = Path(folder) / "zarr.json"
        try:
            node = json.loads(metadata.read_text())
        except (OSError, ValueError) as err:
            raise Car1InputError(f"{metadata}: not readable zarr metadata ({err}); prepare the store again") from None
        if isinstance(node, dict) and node.get("node_type") == "array":
            names.append(Path(folder).relative_to(path).as_posix())
            dirs.clear()  # an array's chunk folders hold no nodes
    return sorted(names)


def _readers(path: Path, meta: dict):
    """name -> ArrayReader: an array of car1's layout checked against it (store_reader), any
    other array as it describes itself."""
    layouts = store_layouts(path, meta)
    return lambda name: store_reader(path, name, layouts) if name in layouts else ArrayReader(path, name)


def _jpeg_header_sizes(rows: np.ndarray) -> np.ndarray:
    """(rows, cameras, 2) (width, height) each stored JPEG's frame header declares; -1 where
    the bytes hold no JPEG header. What libjpeg-turbo sizes its buffers by."""
    sizes = np.full((*rows.shape[:2], 2), -1, dtype=np.int64)
    for k, row in enumerate(rows):
        for cam, blob in enumerate(row):
            try:
                height, width, _, _ = simplejpeg.decode_jpeg_header(blob.tobytes())
            except ValueError:
                continue
            sizes[k, cam] = width, height
    return sizes


def _jpeg_header_problems(reader: ArrayReader, headers: np.ndarray, tables: StoreTables) -> list[dict]:
    """Stored JPEGs whose frame headers disagree with camera/image_size, as verify failures."""
    failures = []
    for row in tables.valid_rows:
        for cam in np.flatnonzero((headers[row] != tables.image_size[row]).any(axis=1)):
            k, j = divmod(int(row), reader.rows_per_file)
            width, height = headers[row, cam]
            what = "no JPEG" if width < 0 else f"a {width}x{height} JPEG"
            failures.append({"array": reader.name, "sample": int(row),
                             "error": f"{reader.file(k)}: chunk {j} camera {CAMERA_ORDER[cam]} holds {what}, "
                                      f"camera/image_size says {'x'.join(map(str, tables.image_size[row, cam]))}"})
    return failures


def _store_meta(path: Path) -> dict:
    """attrs car1 of a store of this car1's schema (another schema: one line, exit 2)."""
    meta = read_car1_attrs(path)
    check_schema(path, meta)
    return meta


def summarise_store(path: Path) -> dict:
    """What ``car1 inspect X.zarr`` reports: schema, options, completeness, samples, bytes
    on disk per array and per sample, radar point statistics. Reads only small arrays."""
    path = Path(path)
    meta = _store_meta(path)
    names = _array_names(path)
    num_samples = int(meta.get("num_samples") or 0)
    missing = [name for name in _expected_array_names(meta) if name not in names]

    reader_of = _readers(path, meta)

    def whole(name: str) -> np.ndarray:
        return reader_of(name).whole()

    valid = whole("sample/valid").astype(bool) if "sample/valid" in names else np.zeros(num_samples, bool)
    per_array = {}
    for name in names:
        reader = reader_of(name)
        size = _tree_bytes(path / name)
        per_array[name] = {"dtype": str(reader.dtype), "shape": list(reader.shape), "bytes": size,
                           "bytes_per_sample": size / max(num_samples, 1)}
    total = _tree_bytes(path)

    radar: dict = {}
    if "radar/count" in names:
        radar["points_per_sample"] = _stats(whole("radar/count")[valid])
    if "radar/sweeps" in names:
        sweeps = whole("radar/sweeps")[valid]
        radar["sweeps_per_radar"] = {name: _stats(sweeps[:, k]) for k, name in enumerate(meta.get("radar_order", RADAR_ORDER))}
    boxes = _stats(whole("boxes/count")[valid]) if "boxes/count" in names else None
    map_layers = None
    if isinstance(meta.get("map"), dict) and "map/vertex_count" in names:
        map_layers = {"classes": meta["map"].get("classes"), "protocols": meta["map"].get("protocols"),
                      "files": meta["map"].get("files"), "half_size": meta["map"].get("half_size"),
                      "vertices_per_sample": _stats(whole("map/vertex_count")[valid]),
                      "rings_per_sample": _stats(whole("map/ring_count")[valid])}

    progress = None
    split = meta.get("split")
    if not meta.get("complete") and split and store_path(path.parent, split).resolve() == path.resolve():
        progress_dir = progress_path(path.parent, split)
        per = max(int(meta.get("samples_per_shard") or 1), 1)
        progress = {"shards_finished": len(list(progress_dir.glob("shard-*.json"))) if progress_dir.is_dir() else 0,
                    "shards_total": -(-num_samples // per)}

    return {
        "store": str(path),
        "schema_version": meta.get("schema_version"),
        "schema_version_read_by_this_car1": SCHEMA_VERSION,
        "car1_version": meta.get("car1_version"),
        "complete": bool(meta.get("complete")),
        "progress": progress,
        "nuscenes_version": meta.get("nuscenes_version"),
        "split": split,
        "dataroot": meta.get("dataroot"),
        "options": meta.get("options"),
        "options_hash": meta.get("options_hash"),
        "samples": {
            "total": num_samples,
            "valid": int(valid.sum()),
            "skipped": len(meta.get("skipped") or []),
            "skipped_samples": meta.get("skipped") or [],
        },
        "bytes": {"total": total, "per_sample": total / max(num_samples, 1), "arrays": per_array},
        "missing_arrays": missing,
        "radar": radar,
        "boxes_per_sample": boxes,
        "map": map_layers,
    }


def verify_store(path: Path) -> dict:
    """Read every chunk of every array with car1's reader (store.ArrayReader: each chunk's
    and each shard index's CRC32C checked); a failing file is re-read sample by sample to
    name the samples. prepare writes every file, so a missing one in a complete store is
    lost data; in an incomplete store it is a shard not yet written."""
    path = Path(path)
    meta = _store_meta(path)
    names = _array_names(path)
    failures: list[dict] = []
    missing_shards: list[dict] = []
    unwritten_shards: list[dict] = []
    chunks_read = 0
    reader_of = _readers(path, meta)
    jpeg_headers: np.ndarray | None = None  # what each stored JPEG's header says, checked once the tables are
    for name in names:
        reader = reader_of(name)
        num_samples = reader.shape[0]
        for shard in range(reader.num_files):
            start, stop = shard * reader.rows_per_file, min((shard + 1) * reader.rows_per_file, num_samples)
            file = reader.file(shard)
            if reader.direct and not file.is_file():
                item = {"array": name, "shard": shard, "samples": [start, stop - 1], "file": file.relative_to(path).as_posix()}
                (missing_shards if meta.get("complete") else unwritten_shards).append(item)
                continue
            try:
                rows = reader.rows(start, stop)
                chunks_read += stop - start
                if name == "camera/jpeg":
                    if jpeg_headers is None:
                        jpeg_headers = np.full((num_samples, rows.shape[1], 2), -1, dtype=np.int64)
                    jpeg_headers[start:stop] = _jpeg_header_sizes(rows)
                continue
            except Exception:  # noqa: BLE001 - any decode error is a finding, located below
                pass
            for sample in range(start, stop):
                try:
                    reader.row(sample)
                except Exception as err:  # noqa: BLE001
                    failures.append({"array": name, "sample": sample, "error": f"{type(err).__name__}: {err}"})
                chunks_read += 1
    problems = []
    if not meta.get("complete"):
        problems.append("store is incomplete (prepare was interrupted); run the same car1 prepare command again")
    missing_arrays = [n for n in _expected_array_names(meta) if n not in names]
    if missing_arrays:
        problems.append(f"missing arrays: {', '.join(missing_arrays)}")
    if missing_shards:
        problems.append(f"{len(missing_shards)} shard files missing")
    if failures:
        problems.append(f"{len(failures)} chunks fail to read (checksum mismatch or corrupt data)")
    if meta.get("complete") and "sample/valid" in names and not failures and not missing_shards:
        valid = int(ArrayReader(path, "sample/valid").whole().sum())
        if meta.get("num_valid") is not None and valid != meta["num_valid"]:
            problems.append(f"sample/valid counts {valid} valid samples, attrs car1.num_valid says {meta['num_valid']}")
        try:  # what the loader checks before it trusts the counts and sizes (StoreTables.read)
            tables = StoreTables.read(path)
        except Car1InputError as err:
            problems.append(str(err))
        else:
            if jpeg_headers is not None:
                failures.extend(_jpeg_header_problems(reader_of("camera/jpeg"), jpeg_headers, tables))
            if failures:
                problems.append(f"{len(failures)} stored JPEGs are not of the size camera/image_size gives")
    return {"ok": not problems, "problems": problems, "chunks_read": chunks_read, "failures": failures,
            "missing_shards": missing_shards, "unwritten_shards": unwritten_shards}


def _print_store_summary(summary: dict) -> None:
    samples = summary["samples"]
    state = "complete" if summary["complete"] else "INCOMPLETE"
    if summary["progress"]:
        state += f" ({summary['progress']['shards_finished']}/{summary['progress']['shards_total']} shards finished)"
    print(f"{summary['store']}: car1 store, schema {summary['schema_version']} (this car1 reads "
          f"{summary['schema_version_read_by_this_car1']}), written by car1 {summary['car1_version']}, {state}")
    print(f"{summary['nuscenes_version']} {summary['split']} from {summary['dataroot']}")
    print(f"samples: {samples['total']}  valid: {samples['valid']}  skipped: {samples['skipped']}")
    for item in samples["skipped_samples"]:
        print(f"  skipped sample {item.get('index')} {item.get('token')}: {item.get('error')}")
    options = summary["options"] or {}
    print("options: " + ", ".join(f"{k}={v}" for k, v in options.items()) + f"  (hash {summary['options_hash']})")
    size = summary["bytes"]
    print(f"on disk: {size['total'] / 1e6:.1f} MB, {size['per_sample'] / 1e6:.3f} MB per sample")
    width = max(len(name) for name in size["arrays"]) if size["arrays"] else 0
    for name, info in size["arrays"].items():
        shape = "x".join(str(s) for s in info["shape"])
        print(f"  {name:<{width}}  {info['dtype']:<7} {shape:<16} {info['bytes'] / 1e6:9.3f} MB  "
              f"{info['bytes_per_sample'] / 1e3:9.1f} kB/sample")
    if summary["missing_arrays"]:
        print("missing arrays: " + ", ".join(summary["missing_arrays"]))
    radar = summary["radar"]
    if radar.get("points_per_sample"):
        p = radar["points_per_sample"]
        if p["mean"] is not None:
            print(f"radar points per sample: mean {p['mean']:.1f}, min {p['min']}, max {p['max']}")
    for name, s in radar.get("sweeps_per_radar", {}).items():
        if s["mean"] is not None:
            print(f"  {name:<18} sweeps: mean {s['mean']:.2f}, min {s['min']}, max {s['max']}")
    boxes = summary["boxes_per_sample"]
    if boxes and boxes["mean"] is not None:
        print(f"boxes per sample: mean {boxes['mean']:.1f}, min {boxes['min']}, max {boxes['max']}")
    layers = summary.get("map")
    if layers is None:
        print("map layers: none (car1 prepare --map on stores them)")
    else:
        v, r = layers["vertices_per_sample"], layers["rings_per_sample"]
        print(f"map layers: {', '.join(layers['classes'] or [])} under {', '.join(layers['protocols'] or [])}; geometry "
              f"within {layers['half_size']:.1f} m, vertices per sample mean {v['mean'] or 0:.0f} (max {v['max']}), rings "
              f"mean {r['mean'] or 0:.0f} (max {r['max']}); from {', '.join((layers['files'] or {}).values())}")


def _print_verify(result: dict) -> None:
    unwritten = len(result["unwritten_shards"])
    print(f"verify: {result['chunks_read']} chunks read" + (f"; {unwritten} shards not written yet" if unwritten else ""))
    for item in result["missing_shards"]:
        print(f"  missing shard file {item['file']} (samples {item['samples'][0]}..{item['samples'][1]})")
    for item in result["failures"]:
        print(f"  {item['array']} sample {item['sample']}: {item['error']}")
    for problem in result["problems"]:
        print(f"  FAILED: {problem}")
    if result["ok"]:
        print("verify: OK (every chunk read, checksums match, store complete)")


def inspect_store(store: Path, verify: bool, as_json: bool) -> int:
    """Report on a prepared store; returns the exit code (1 when --verify finds a problem)."""
    summary = summarise_store(store)
    result = verify_store(store) if verify else None
    if as_json:
        print(json.dumps({**summary, "verify": result}, indent=2))
    else:
        _print_store_summary(summary)
        if result is not None:
            _print_verify(result)
    return 1 if result is not None and not result["ok"] else 0


@app.command("inspect")
@input_errors_exit_2
def inspect(
    store: Path = typer.Argument(None, help="A prepared store (OUT/<split>.zarr) to report on; leave out to inspect a dataroot instead."),
    dataroot: Path = typer.Option(None, "--dataroot", help="nuScenes dataroot (holds the version folder, samples/, sweeps/)."),
    version: str = typer.Option("v1.0-trainval", "--version", help="Version folder, e.g. v1.0-trainval, v1.0-mini."),
    split: str = typer.Option("val", "--split", help="Split: train, val, test, mini_train, mini_val, ..., 'all', or a name from <version>/splits.json."),
    radar_sweeps: int = typer.Option(7, "--radar-sweeps", help="Radar sweeps per radar to follow back from each key frame."),
    verify: bool = typer.Option(False, "--verify", help="With a store: read every chunk of every array with car1's checks (docs/cache-format.md); exit 1 on a checksum failure, a chunk, count or JPEG header that fails them, a missing shard or an incomplete store."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Report on a prepared store (car1 inspect X.zarr [--verify]), or index a dataroot's split
    (car1 inspect --dataroot D) and report samples, boxes and missing files."""
    if store is not None:
        if dataroot is not None:
            raise Car1InputError(f"give either a store ({store}) or --dataroot ({dataroot}), not both")
        code = inspect_store(store, verify, as_json)
        if code:
            raise typer.Exit(code=code)
        return
    if dataroot is None:
        raise Car1InputError("give a prepared store (car1 inspect OUT/val.zarr) or --dataroot D to inspect a nuScenes dataroot")
    if verify:
        raise Car1InputError("--verify: only with a store (car1 inspect OUT/val.zarr --verify)")
    index = build_index(dataroot, version, split, radar_sweeps=radar_sweeps)
    summary = summarise_index(index)
    if as_json:
        print(json.dumps(summary, indent=2))
        return
    print(f"{summary['version']} {summary['split']}: {len(summary['scenes'])} scenes, {summary['samples']} samples")
    print(f"annotations: {summary['annotations']}  vehicles: {summary['vehicle_annotations']}  "
          f"vehicle targets (visibility >= {MIN_TARGET_VISIBILITY}): {summary['vehicle_targets']}")
    print("vehicle visibility tokens: " + ", ".join(f"{k}: {n}" for k, n in summary["vehicle_visibility_tokens"].items()))
    print(f"missing camera images: {summary['missing_camera_images']}  missing radar key frames: {summary['missing_radar_key_frames']}")
    print(f"radar sweeps before key frames: {summary['radar_sweeps_before_key_frames']}  missing: {summary['missing_radar_sweeps']}")
    if summary["first_missing_radar_sweep"]:
        print(f"first missing sweep: {summary['first_missing_radar_sweep']}")
