"""The ``car1`` typer application; sub-command modules register themselves on it."""
from __future__ import annotations

import typer

app = typer.Typer(
    name="car1",
    help="nuScenes camera-radar BEV data preparation, caching and training (CaR1).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """nuScenes camera-radar BEV data preparation, caching and training (CaR1)."""
