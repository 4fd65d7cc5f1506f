"""The zarr store: its layout and reader, and car1 prepare (parts, workers) that writes it."""
