"""Shared command-line plumbing: input errors become one line on stderr and exit code 2."""
from __future__ import annotations

import functools
import sys
from typing import Callable, TypeVar

import typer

from car1_data.errors import Car1InputError
from car1_data.nuscenes.radar_pcd import RadarPcdError

F = TypeVar("F", bound=Callable)


def fail(message: str, code: int = 2) -> "typer.Exit":
    """Print one error line and return an Exit(code) to raise (2: bad input)."""
    print(f"car1: error: {message}", file=sys.stderr)
    return typer.Exit(code=code)


def input_errors_exit_2(func: F) -> F:
    """Decorator for commands: Car1InputError (and file-format errors) -> one line, exit 2."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        try:
            return func(*args, **kwargs)
        except (Car1InputError, RadarPcdError, FileNotFoundError) as err:
            raise fail(str(err)) from None

    return wrapper  # type: ignore[return-value]
