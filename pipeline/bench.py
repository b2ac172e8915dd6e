"""`facestudio bench`: registered benchmarks, run in turn, written as one JSON with the machine."""

from __future__ import annotations

import importlib
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import psutil
from rich.console import Console

from . import engine_bench  # noqa: F401  (importing it registers the engine's own benchmarks)
from .benchmarks import BENCHMARKS, Result


def machine() -> dict[str, Any]:
    cpu = platform.processor()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"platform": platform.platform(), "cpu": cpu, "cores": os.cpu_count(),
            "memory_gib": round(psutil.virtual_memory().total / 2**30, 1), "python": sys.version.split()[0]}


def _load_modules(dag_path: Path | None) -> None:
    """Import the modules dag.yaml's `benchmarks:` names, which register their benchmarks."""
    from .dag import load_dag
    from .spec import DEFAULT_DAG

    path = dag_path or DEFAULT_DAG
    if path.exists():
        for module in load_dag(path).file.benchmarks:
            importlib.import_module(module)


def run_benchmarks(only: list[str] | None, dag_path: Path | None, console: Console) -> dict[str, Any]:
    _load_modules(dag_path)
    results: list[Result] = []
    started = time.time()
    for name, fn in BENCHMARKS.items():
        if only and not any(name.startswith(p) for p in only):
            continue
        console.print(f"bench {name} ...")
        t0 = time.perf_counter()
        for r in fn():
            r.setdefault("benchmark", name)
            results.append(r)
        console.print(f"bench {name} done in {time.perf_counter() - t0:.1f} s")
    return {"machine": machine(), "started": started, "results": results}
