"""The benchmark registry: `@benchmark(name)` adds a function to BENCHMARKS for `facestudio bench` to run.

Benchmark modules (the engine's, and those dag.yaml's `benchmarks:` names) import this module, not
`pipeline.bench`, which imports them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

Result = dict[str, Any]
BENCHMARKS: dict[str, Callable[[], list[Result]]] = {}


def benchmark(name: str) -> Callable[[Callable[[], list[Result]]], Callable[[], list[Result]]]:
    """Register a benchmark; it returns results {name, value, unit[, target, details]}."""
    def register(fn: Callable[[], list[Result]]) -> Callable[[], list[Result]]:
        BENCHMARKS[name] = fn
        return fn
    return register
