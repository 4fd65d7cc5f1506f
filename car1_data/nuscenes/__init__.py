"""nuScenes tables, the plain-data index, radar PCD files, sweep accumulation, camera images."""
