"""The ``car1`` command: assembles the sub-commands. Each lives in its own module under
cli/ and registers itself on ``cli.app.app`` when imported here."""
from __future__ import annotations

from cli.app import app
from cli import inspect_cmd  # noqa: E402,F401
from cli import synth_cmd  # noqa: E402,F401
from cli import prepare_cmd  # noqa: E402,F401
from cli import train_cmd  # noqa: E402,F401
from cli import show_cmd  # noqa: E402,F401
from cli import demo_cmd  # noqa: E402,F401


def main() -> None:
    app()


if __name__ == "__main__":
    main()
