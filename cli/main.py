"""The ``car1`` command. Each sub-command lives in its own module under cli/ and registers
itself on ``app``; this file only assembles them and turns input errors into exit code 2."""
from __future__ import annotations

import sys

import typer

app = typer.Typer(
    name="car1",
    help="nuScenes camera-radar BEV data preparation, caching and training (CaR1).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# Sub-commands register themselves on import.
from cli import inspect_cmd  # noqa: E402,F401


def main() -> None:
    app()


if __name__ == "__main__":
    sys.exit(main())
