"""The CaR1 network: its blocks (one file per block family), the typed config and presets, the
image backbone's weights, and synthetic batches in the loader's layout."""
