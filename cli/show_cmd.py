"""``car1 show``: one prepared sample as a PNG (6 cameras with box outlines, and the BEV)."""
from __future__ import annotations

from pathlib import Path

import typer

from car1_data.conventions import GRIDS, GRID_200
from car1_data.errors import Car1InputError
from cli.app import app
from cli.common import input_errors_exit_2


@app.command("show")
@input_errors_exit_2
def show(
    store: Path = typer.Argument(..., help="A prepared store (OUT/<split>.zarr)."),
    index: int = typer.Option(0, "--index", help="Sample index in the store (0-based)."),
    out: Path = typer.Option(..., "--out", help="PNG file to write."),
    grid: str = typer.Option(GRID_200.name, "--grid", help=f"BEV grid to draw: {', '.join(GRIDS)}."),
) -> None:
    """Draw sample INDEX of a store: the 6 camera images with projected boxes, and the BEV
    (vehicle mask, ignored visibility-1 cells, box footprints, radar points coloured by speed,
    ego; forward up, left to the left)."""
    from car1_data.training.visualize import save_sample_png

    if grid not in GRIDS:
        raise Car1InputError(f"--grid {grid}: choose one of {', '.join(GRIDS)}")
    path = save_sample_png(store, index, out, grid)
    print(f"wrote {path}")
