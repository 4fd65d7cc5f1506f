"""Errors that mean "the user gave us bad input": the command line prints them as one line
and exits with code 2. Everything else is a bug and keeps its traceback."""
from __future__ import annotations


class Car1InputError(Exception):
    """Bad input: a missing or malformed file, folder, option or split. The message names it
    and says what to do."""
