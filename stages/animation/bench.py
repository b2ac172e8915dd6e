"""Animation benchmarks on a synthetic preset (FACESTUDIO_BENCH_PRESET, default demo): the training time of both
networks (as the stage measured it in the run that made the artifact: the main one and the current-only
ablation) and decoding steps per second at batch 1, the real-time case, measured here on a long label sequence.
FACESTUDIO_BENCH_STORE reuses a store that has the preset's stages up to animation (default: a fresh temporary
one, which runs the whole preset first). The rerun after a one-take annotation fix is annotations' benchmark.

`animation.script_size`: how the held-out error falls with the amount of script, on latents with no upstream error
(the synthetic actor's true controls through a seeded dense linear map): the preset's script k times over
(FACESTUDIO_BENCH_SCRIPT_SCALES, default 1,2,4), both networks trained and scored as the stage does on
FACESTUDIO_BENCH_SPLITS (default 3) seeded splits. Nothing is rendered; minutes for k = 4 on 2 cores."""

from __future__ import annotations

import json
import os
import re
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.benchmarks import Result, benchmark

if TYPE_CHECKING:
    from stages.capture.performance import ScriptSpec
    from stages.labels import LabelTable

    from .data import Corpus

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


def _clean_corpus(script: ScriptSpec, table: LabelTable, seed: int, latent: int, context: int,
                  rest: int) -> Corpus:
    """The script's takes (build_script, seeded) as annotated sequences with latents that are a fixed dense linear
    map of the actor's moved controls: what a perfect tracker, texture and vae would give if the face held only
    what the labels drive. Sequences as the annotations stage builds them from the takes' segments."""
    import numpy as np

    from stages.annotations.importer import Sequence
    from stages.capture.performance import build_script

    from .data import assemble

    takes = build_script(script, table, np.random.default_rng(seed), np.random.default_rng([seed, 1]))
    weights = np.concatenate([t.weights for t in takes])
    moved = weights.std(axis=0) > 1e-9
    mix = np.random.default_rng(0).standard_normal((int(moved.sum()), latent))
    p2v = table.phoneme_to_viseme
    sequences, annotated = [], {}
    for t in takes:
        marks = np.zeros(t.frames, bool)
        for q in t.sequences:
            segs = [(s.start, s.end, table.label_id(p2v[s.label] if s.tier == "phonemes" else s.label))
                    for s in t.segments if s.sequence == q["id"] and s.tier in ("phonemes", "expressions")]
            kind = "speech" if q["kind"] == "word" else "expression"
            sequences.append(Sequence(f"{t.name}/{q['id']}", t.name, kind, q["text"], q["start"], q["end"], segs))
            marks[q["start"]:q["end"]] = True
        annotated[t.name] = marks
    take_of = np.concatenate([[t.name] * t.frames for t in takes])
    frame_of = np.concatenate([np.arange(t.frames) for t in takes])
    return assemble(sequences, annotated, {t.name: t.frames for t in takes}, take_of, frame_of,
                    weights[:, moved] @ mix, context, rest)


@benchmark("animation.script_size")
def script_size_benchmarks() -> list[Result]:
    import numpy as np

    from pipeline.spec import load_dataset
    from stages.capture.params import CaptureParams
    from stages.labels import load_label_table

    from .params import AnimationParams
    from .scores import rmse
    from .training import seeded_splits, train_splits

    preset = os.environ.get("FACESTUDIO_BENCH_PRESET", "demo")
    scales = [int(k) for k in re.split(r"[,\s]+", os.environ.get("FACESTUDIO_BENCH_SCRIPT_SCALES", "1,2,4")) if k]
    splits = int(os.environ.get("FACESTUDIO_BENCH_SPLITS", "3"))
    dataset = load_dataset(REPO / "datasets" / f"{preset}.yaml")
    capture = CaptureParams.model_validate(dataset.params["capture"])
    if capture.synthetic is None:
        raise ValueError(f"preset {preset!r} is not synthetic: its script is unknown")
    p = AnimationParams.model_validate({**dataset.params["animation"], "splits": splits})
    table = load_label_table(REPO / "datasets" / "visemes.yaml")
    base = capture.synthetic.script
    results: list[Result] = []
    for k in scales:
        script = base.model_copy(update={"speech_takes": base.speech_takes * k,
                                         "expression_takes": base.expression_takes * k})
        corpus = _clean_corpus(script, table, capture.seed, 128, p.context_frames, table.labels.index(p.rest_label))
        seeds, tests = seeded_splits(corpus, p)
        with tempfile.TemporaryDirectory(prefix="fs-bench-script-") as tmp:
            t0 = time.perf_counter()
            runs = train_splits(corpus, tests, seeds, p, len(table.labels), [Path(tmp) / f"split{i}" for i in range(splits)])
            seconds = time.perf_counter() - t0
        scores = {c: [rmse(r.decoded(corpus, r.test_idx, c), [r.zn[i] for i in r.test_idx]) for r in runs]
                  for c in ("next", "current")}
        results.append({"name": f"animation.script_size.{preset}.x{k}.rmse_test", "value": float(np.mean(scores["next"])),
                        "unit": "normalised latent RMSE", "target": "<= 0.35 (the stage's rmse_test)",
                        "details": {"splits": [round(v, 4) for v in scores["next"]],
                                    "current_only": round(float(np.mean(scores["current"])), 4),
                                    "sequences": len(corpus.ids), "sequence_frames": int(sum(len(z) for z in corpus.latents)),
                                    "train_seconds": round(seconds, 1),
                                    "note": "latents with no upstream error: the true controls through a fixed map"}})
    return results
