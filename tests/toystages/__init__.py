"""Toy stages for the engine's tests: numbers in text files, no face code."""

import os
from pathlib import Path


def note_execution(what: str) -> None:
    """Append to $TOY_LOG so tests can count real executions independently of the engine's report."""
    path = os.environ.get("TOY_LOG")
    if path:
        with open(path, "a") as f:
            f.write(what + "\n")


def read_number(path: Path) -> int:
    return int(path.read_text().strip())
