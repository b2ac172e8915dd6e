"""Animation benchmarks on a synthetic preset (FACESTUDIO_BENCH_PRESET, default demo): the training time of both
networks (as the stage measured it in the run that made the artifact: the main one and the current-only
ablation) and decoding steps per second at batch 1, the real-time case, measured here on a long label sequence.
FACESTUDIO_BENCH_STORE reuses a store that has the preset's stages up to animation (default: a fresh temporary
one, which runs the whole preset first). The rerun after a one-take annotation fix is annotations' benchmark."""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

from pipeline.benchmarks import Result, benchmark

REPO = Path(__file__).resolve().parents[2]
STEPS = 2000  # decoding steps timed


@benchmark("animation")
def animation_benchmarks() -> list[Result]:
    import torch

    from pipeline.executors import make_executor
    from pipeline.runner import Engine
    from pipeline.spec import load_dataset
    from pipeline.store import ArtifactStore

    from .artifact import AnimationArtifact

    preset = os.environ.get("FACESTUDIO_BENCH_PRESET", "demo")
    dataset = load_dataset(REPO / "datasets" / f"{preset}.yaml")
    with tempfile.TemporaryDirectory(prefix="fs-bench-animation-") as tmp:
        store = Path(os.environ.get("FACESTUDIO_BENCH_STORE", Path(tmp) / "store"))
        with Engine(dataset, ArtifactStore(store)) as engine:
            _, states = engine.run(until="animation", executor=make_executor("local", 2, None))
            key = next(s.key for s in states if s.stage == "animation")
            folder = engine.store.artifact_dir("animation", key)
        metrics = json.loads((folder / "manifest.json").read_text())["metrics"]
        art = AnimationArtifact.load(folder)
        labels = [n for n in art.labels if not n.startswith("<")]  # the visemes, cycled
        sequence = [art.rest_label] + [labels[i % len(labels)] for i in range(STEPS // 4)] + [art.rest_label]
        torch.set_num_threads(1)
        art.animate(sequence[:8])  # warm-up
        t0 = time.perf_counter()
        decoded = art.animate(sequence)
        seconds = time.perf_counter() - t0
    steps = decoded.frames - 1
    return [
        {"name": f"animation.train_seconds.{preset}", "value": metrics["train_seconds"], "unit": "s",
         "details": {"epochs": metrics["epochs"], "best_epoch": metrics["best_epoch"], "steps_train": metrics["steps_train"],
                     "budget_s": 180, "windows_train": metrics.get("windows_train"),
                     "note": "measured by the stage in the run that made the artifact, one torch thread"}},
        {"name": f"animation.train_seconds_current_only.{preset}", "value": metrics.get("train_seconds_current_only"),
         "unit": "s", "details": {"note": "the ablation, trained in the same stage"}},
        {"name": f"animation.decode_steps_per_s.{preset}", "value": steps / seconds, "unit": "steps/s",
         "details": {"steps": steps, "batch": 1, "threads": 1, "labels": len(sequence),
                     "note": "the network alone; the vae decode and the render are preview's and animate's"}},
    ]
