"""A synthetic nuScenes world (``car1 synth``): a complete nuScenes-format dataroot whose
truth is known, for tests, benchmarks and the demo.

``generate_world(out_dir, SynthConfig(...))`` is the entry point; see
docs/synthetic-world.md for what the world contains and what it does not model.

Modules, split by job:
    catalog  categories, attributes, real sizes, colours, rcs by class
    rig      the sensor rig: 6 cameras, 5 radars, LIDAR_TOP (mounts, intrinsics, timing)
    world    roads, street features, the ego trajectory and the objects, as functions of
             time; scenes placed apart in their location's frame
    streetmap  the street as polygons and lines in the global frame (map and paint)
    expansion  the nuScenes map expansion (v1.3) of a location
    radar    radar sweeps: returns on object faces, clutter, ARS408 fields
    render   camera images (ground, sky, z-buffered shaded box faces) and visibility;
             the ground raster and the semantic-prior PNG of a location
    lidar    a coarse LIDAR_TOP key-frame point cloud
    tables   the 13 nuScenes tables, splits.json
    build    one scene end to end, the maps per location, and the atomic world directory
"""
from car1_data.synth.build import COMPLETE_MARKER, SynthConfig, generate_world

__all__ = ["COMPLETE_MARKER", "SynthConfig", "generate_world"]
