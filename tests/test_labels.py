"""Label rasterisation against shapely, on random boxes of both orientations."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import shapely

from car1_data.conventions import GRID_200, GRID_256
from car1_data.labels import rasterise_max, rasterise_vehicle_labels


def _random_footprints(rng, n):
    c = rng.uniform(-60, 60, (n, 2))
    yaw = rng.uniform(-np.pi, np.pi, n)
    l, w = rng.uniform(0.3, 12, n), rng.uniform(0.3, 3, n)
    corners = []
    for sx, sy in ((1, -1), (1, 1), (-1, 1), (-1, -1)):
        dx, dy = sx * l / 2, sy * w / 2
        corners.append(c + np.stack([np.cos(yaw) * dx - np.sin(yaw) * dy, np.sin(yaw) * dx + np.cos(yaw) * dy], -1))
    return np.stack(corners, 1).astype(np.float32)


@pytest.mark.parametrize("grid", [GRID_200, GRID_256], ids=["200", "256"])
def test_rasterise_max_equals_shapely(grid):
    rng = np.random.default_rng(1)
    cx, cy = grid.cell_centers()
    for trial in range(6):
        footprints = _random_footprints(rng, 25)
        if trial % 2:
            footprints = footprints[:, ::-1]  # clockwise: flips in augmentation reverse the order
        values = rng.integers(0, 5, 25)
        expect = np.zeros(grid.shape, np.uint8)
        for polygon, value in zip(footprints.astype(np.float64), values):
            inside = shapely.intersects_xy(shapely.Polygon(polygon), cx, cy)
            expect = np.maximum(expect, np.where(inside, value, 0).astype(np.uint8))
        got = rasterise_max(footprints, values, grid)
        differ = np.argwhere(got != expect)
        # only a centre within rounding distance of an edge may go either way
        for i, j in differ:
            point = shapely.Point(cx[i, j], cy[i, j])
            assert min(shapely.Polygon(p).boundary.distance(point) for p in footprints.astype(np.float64)) < 1e-9
        assert len(differ) <= 2 and (got > 0).sum() > 100


def test_cell_centre_rule_no_half_cell_shift():
    # a 1 m x 1 m square [0, 1) x [0, 1) covers exactly the 2 x 2 cells whose centres are inside
    square = np.array([[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]], np.float32)
    got = rasterise_max(square, np.array([3]), GRID_200)
    assert np.argwhere(got).tolist() == [[100, 100], [100, 101], [101, 100], [101, 101]]
    # shifted by a quarter cell it still covers the centres at 0.25 and 0.75 only
    got = rasterise_max(square + np.float32(0.125), np.array([3]), GRID_200)
    assert np.argwhere(got).tolist() == [[100, 100], [100, 101], [101, 100], [101, 101]]
    vis, target = rasterise_vehicle_labels(np.concatenate([square, square + 5]), np.array([1, 4]),
                                           np.array([True, True]), GRID_200)
    assert vis[100, 100] == 1 and target[100, 100] == 0 and target[110, 110] == 1
    empty = rasterise_max(np.zeros((0, 4, 2), np.float32), np.zeros(0), GRID_256)
    assert empty.shape == (256, 256) and not empty.any()


# --------------------------------------------------------------------------- label protocols
#
# Independent references: each rule written out here with cv2.fillPoly as the sources draw it
# (SimpleBEV nuscenesdataset.get_seg_bev, bevradar dataset/labels.py), not with car1's code.

from car1_data.labels import LABEL_PROTOCOLS, protocol_by_name, protocol_cover, protocol_labels  # noqa: E402

AUTHORS_VEHICLES = {"vehicle.bicycle", "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.car", "vehicle.construction",
                    "vehicle.motorcycle", "vehicle.trailer", "vehicle.truck"}  # bevradar SINGLE_NAME_TO_CLASS


def _cv2_points(xy: np.ndarray) -> list[np.ndarray]:
    """[i, j] vertex indices -> the (x = column j, y = row i) int32 points cv2 takes."""
    return [np.ascontiguousarray(xy[:, ::-1]).astype(np.int32)]


def reference_simplebev(footprints, visibility, categories, grid):
    """SimpleBEV: every category with 'vehicle' in it; corners in cell-centre units truncated
    (numpy astype: toward zero); seg filled for every box; valid 0 on every visibility-1 box."""
    seg, val = np.zeros(grid.shape, np.float64), np.ones(grid.shape, np.float64)
    for fp, vis, cat in zip(np.asarray(footprints, np.float64), visibility, categories):
        if "vehicle" not in cat:
            continue
        mem = (fp - np.array([grid.x0, grid.y0])) / grid.resolution - 0.5
        cv2.fillPoly(seg, _cv2_points(mem.astype(np.int32)), 1.0)
        if vis == 1:
            cv2.fillPoly(val, _cv2_points(mem.astype(np.int32)), 0.0)
    return {"vis40": (seg * val, val), "all": (seg, np.ones(grid.shape))}


def reference_bevradar(footprints, visibility, categories, points, grid):
    """The CaR1 authors: their 8 vehicle classes with lidar + radar points > 0; corners in
    cell-edge units, np.round; no visibility filter ("all"). vis40 (car1's addition): targets
    from visible boxes, a visibility-1 cell ignored unless a visible box covers it."""
    every, visible, faint = (np.zeros(grid.shape, np.uint8) for _ in range(3))
    for fp, vis, cat, n in zip(np.asarray(footprints, np.float64), visibility, categories, points):
        if cat not in AUTHORS_VEHICLES or n <= 0:
            continue
        edge = np.round((fp - np.array([grid.x0, grid.y0])) / grid.resolution)
        for canvas in (every, visible if vis >= 2 else faint):
            cv2.fillPoly(canvas, _cv2_points(edge.astype(np.int32)), 1)
    ignored = (faint == 1) & (visible == 0)
    return {"vis40": (visible * ~ignored, (~ignored).astype(np.float64)), "all": (every, np.ones(grid.shape))}


def car1_protocol_labels(name, footprints, visibility, categories, points, grid):
    from car1_data.labels import protocol_boxes

    protocol = protocol_by_name(name)
    selected = protocol_boxes(protocol, np.asarray(categories), np.asarray(points),
                              np.char.startswith(np.asarray(categories).astype(str), "vehicle."))
    cover = protocol_cover(protocol, footprints, np.asarray(visibility), selected, grid)
    return {v: protocol_labels(protocol, *cover, variant=v) for v in ("vis40", "all")}


def _box(cx, cy, length, width, yaw=0.0):
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[length / 2, -width / 2], [length / 2, width / 2], [-length / 2, width / 2], [-length / 2, -width / 2]])
    return local @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])


def awkward_boxes(grid):
    """Corners exactly on cell edges, exactly on cell centres (ties of the rounding), boxes across
    every border of the grid (also just outside, where truncation toward zero pulls corners in),
    rotated thin boxes, a box inside another, boxes of every visibility."""
    r, lo, hi = grid.resolution, grid.x0, grid.x0 + grid.extent
    boxes = [
        _box(0.0, 0.0, 2 * r, 2 * r),  # corners on cell edges
        _box(5 * r, 3 * r, 3 * r, 2 * r),  # corners on cell centres (half-integers in edge units)
        _box(7.25 * r, -9.75 * r, 2.5 * r, 1.5 * r),
        _box(hi - r, 0.0, 4 * r, 2 * r), _box(lo + 0.4 * r, 10 * r, 3 * r, 2 * r),  # across the x borders
        _box(12 * r, hi, 2 * r, 5 * r), _box(-12 * r, lo - 0.2 * r, 2 * r, 1.2 * r),  # across the y borders
        _box(lo - 0.6 * r, lo - 0.6 * r, 0.3 * r, 0.3 * r),  # outside, within a cell of the corner
        _box(hi + 3 * r, 0.0, 2 * r, 2 * r),  # wholly outside
        _box(20 * r, 20 * r, 10 * r, 0.2 * r, np.deg2rad(30)), _box(-20 * r, 25 * r, 12 * r, 0.1 * r, np.deg2rad(45)),
        _box(-30 * r, -30 * r, 9 * r, 0.3 * r, np.deg2rad(-71)), _box(33 * r, -14 * r, 0.05 * r, 0.05 * r),
        _box(40 * r, 40 * r, 8 * r, 4 * r), _box(40 * r, 40 * r, 4 * r, 2 * r, 0.3),  # nested, other visibility
        _box(-41 * r, 37 * r, 6 * r, 3 * r, 1.0), _box(-40 * r, 38 * r, 6 * r, 3 * r, -0.5),  # overlapping
    ]
    n = len(boxes)
    visibility = np.array([4, 2, 1, 3, 1, 2, 4, 2, 3, 1, 2, 4, 3, 2, 1, 1, 3])[:n]
    categories = np.array(["vehicle.car", "vehicle.truck", "vehicle.bicycle", "vehicle.emergency.police", "vehicle.car",
                           "vehicle.bus.rigid", "vehicle.trailer", "vehicle.car", "vehicle.car", "vehicle.motorcycle",
                           "vehicle.car", "human.pedestrian.adult", "vehicle.construction", "vehicle.car",
                           "vehicle.emergency.ambulance", "vehicle.car", "movable_object.barrier"])[:n]
    points = np.array([3, 0, 1, 5, 2, 9, 1, 4, 0, 7, 1, 2, 3, 8, 1, 2, 5])[:n]
    return np.stack(boxes).astype(np.float32), visibility, categories, points


@pytest.mark.parametrize("grid", [GRID_200, GRID_256], ids=["200", "256"])
@pytest.mark.parametrize("flip", [False, True], ids=["ccw", "cw"])
def test_protocols_equal_independent_fillpoly_on_awkward_boxes(grid, flip):
    footprints, visibility, categories, points = awkward_boxes(grid)
    if flip:
        footprints = footprints[:, ::-1]
    references = {"simplebev": reference_simplebev(footprints, visibility, categories, grid),
                  "bevradar": reference_bevradar(footprints, visibility, categories, points, grid)}
    for name, reference in references.items():
        got = car1_protocol_labels(name, footprints, visibility, categories, points, grid)
        for variant in ("vis40", "all"):
            np.testing.assert_array_equal(got[variant][0], reference[variant][0], err_msg=f"{name} {variant} target")
            np.testing.assert_array_equal(got[variant][1], reference[variant][1], err_msg=f"{name} {variant} valid")
    # what the rules do, by hand on the 200 grid: a 2 x 2-cell box on cell edges is 2 x 2 exact
    # cells, 3 x 3 for both fills (fillPoly fills its boundary: one cell more along each axis)
    if grid is GRID_200 and not flip:
        exact = car1_protocol_labels("exact", footprints, visibility, categories, points, grid)["all"][0]
        simple = references["simplebev"]["all"][0]
        authors = references["bevradar"]["all"][0]
        assert exact[99:101, 99:101].all() and exact[98:102, 98:102].sum() == 4
        assert simple[98:101, 98:101].all() and simple[97:102, 97:102].sum() == 9  # truncation: one cell lower
        assert authors[99:102, 99:102].all() and authors[97:103, 97:103].sum() == 9  # edges rounded, then filled
        # a corner just outside the low border: truncation toward zero pulls it onto row 0
        assert simple[0, 0] == 1 and exact[0, 0] == 0


def test_simplebev_ignores_every_faint_cell_and_the_others_only_uncovered_ones():
    outer, inner = _box(10.0, 10.0, 4.0, 2.0), _box(10.0, 10.0, 2.0, 1.0)
    footprints = np.stack([outer, inner]).astype(np.float32)
    cats, pts = np.array(["vehicle.car", "vehicle.car"]), np.array([5, 5])
    for visibility, simplebev_ignores_inner in ((np.array([3, 1]), True), (np.array([1, 3]), True)):
        labels = car1_protocol_labels("simplebev", footprints, visibility, cats, pts, GRID_200)
        i, j = GRID_200.metric_to_index(10.0, 10.0)[:2]
        assert (labels["vis40"][1][i, j] == 0) == simplebev_ignores_inner
        for name in ("exact", "bevradar"):
            target, valid = car1_protocol_labels(name, footprints, visibility, cats, pts, GRID_200)["vis40"]
            assert valid[i, j] == 1 and target[i, j] == 1  # a visible box covers the centre either way
    with pytest.raises(ValueError, match="exact, simplebev, bevradar"):
        protocol_by_name("lss")
    assert LABEL_PROTOCOLS == ("exact", "simplebev", "bevradar")


def _devkit_footprints_in_ref(nusc, token):
    """Bottom corners (n, 4, 2) float32 of every annotation of a sample, in the ego frame of its
    LIDAR_TOP key frame, from the devkit's Box; with categories, visibility, lidar + radar points."""
    from nuscenes.utils.data_classes import Box
    from pyquaternion import Quaternion

    sample = nusc.get("sample", token)
    pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
    corners, visibility, categories, points = [], [], [], []
    for ann_token in sample["anns"]:
        ann = nusc.get("sample_annotation", ann_token)
        box = Box(ann["translation"], ann["size"], Quaternion(ann["rotation"]))
        box.translate(-np.array(pose["translation"]))
        box.rotate(Quaternion(pose["rotation"]).inverse)
        corners.append(box.bottom_corners()[:2].T)
        visibility.append(int(ann["visibility_token"]))
        categories.append(ann["category_name"])
        points.append(ann["num_lidar_pts"] + ann["num_radar_pts"])
    return np.asarray(corners, np.float32), np.array(visibility), np.array(categories), np.array(points)


@pytest.mark.parametrize("name", ["simplebev", "bevradar"])
def test_dataset_protocols_equal_independent_fillpoly(source_train_cache, source_nusc, name):
    """Car1Dataset's targets under each protocol, un-augmented and under a BEV transform, equal the
    independent rasterisation of the devkit's boxes (moved by the same M here), cell for cell."""
    from car1_data.training.augment import BevAugParams, bev_transform, eval_image_augmentation
    from car1_data.training.dataset import Car1Dataset
    from car1_data.store.layout import open_store

    ds = Car1Dataset(source_train_cache / "val.zarr", label_protocol=name, extra_label_protocols=LABEL_PROTOCOLS)
    own_variant = protocol_by_name(name).train_variant
    M = bev_transform(BevAugParams(rotation=0.61, scale=1.07, flip_x=False, flip_y=True, translation=(0.3, -0.45, 0.1)))
    params = [eval_image_augmentation(ds.image_aug)] * 6
    checked = 0
    for index in range(3):
        fp, vis, cats, pts = _devkit_footprints_in_ref(source_nusc, ds.token(index))
        for transform in (np.eye(4), M):
            sample = ds.load(index, transform, params)
            moved = (fp.astype(np.float64) @ transform[:2, :2].T + transform[:2, 3]) if transform is M else fp
            for grid in (GRID_200, GRID_256):
                if name == "simplebev":
                    reference = reference_simplebev(moved, vis, cats, grid)
                else:
                    reference = reference_bevradar(moved, vis, cats, pts, grid)
                target, valid = reference[own_variant]
                np.testing.assert_array_equal(sample[f"target_{grid.name}"][0], target)
                np.testing.assert_array_equal(sample[f"valid_{grid.name}"][0], valid)
                if grid is GRID_200:
                    np.testing.assert_array_equal(sample[f"target_200@{name}"][0], reference["vis40"][0])
                    np.testing.assert_array_equal(sample[f"valid_200@{name}"][0], reference["vis40"][1])
                checked += int(target.sum())
        stored = np.asarray(open_store(source_train_cache / "val.zarr")["bev/visibility_200"][ds.rows[index]])
        exact = ds.load(index, np.eye(4), params)  # exact, un-augmented: the stored map's labels
        np.testing.assert_array_equal(exact["target_200@exact"][0], stored >= 2)
        np.testing.assert_array_equal(exact["valid_200@exact"][0], stored != 1)
    assert checked > 500  # vehicles were compared, not empty maps
