"""vae benchmarks (`facestudio bench vae`), on the CPU.

`vae.speed`: training throughput (frames/s of the stage's train step: encoder, decoders, discriminator, both optimiser
steps) and decode latency (ms per frame at batch 1, what synthesis calls) at the preset's size (the roi size and the
vae's latent and width from its dataset params; the demo's is the issue's 5 ms budget) and at the paper's size
(ROI 256 x 256, latent 1024, the default width), on random inputs of the right shapes: no store needed.

`vae.sharpness`: `sharpness_ratio` (gradient energy of held-out reconstructions over their targets') of the stage's
model trained on the preset's roi training set with and without the adversarial term (the params' `adversarial`), the
stage's own training (stages/vae/training.py) with the preset's vae params otherwise; needs roi's artifact, which
the engine makes (or finds) in FACESTUDIO_BENCH_STORE (default: a fresh temporary store).

Knobs (environment):
    FACESTUDIO_BENCH_PRESET           the dataset preset (default demo; tiny: some 30 s in all on 2 idle cores)
    FACESTUDIO_BENCH_STORE            a store to reuse for the sharpness runs (roi and the stages before it)
    FACESTUDIO_BENCH_VAE_EPOCHS       epochs of each sharpness run (default: the preset's vae `epochs`)
    FACESTUDIO_BENCH_VAE_STEPS        timed training steps per size (default 3; one untimed warm-up step before)
    FACESTUDIO_BENCH_VAE_PAPER        0: leave the paper size out (default 1; it takes some 10 s of `vae.speed`)
    FACESTUDIO_BENCH_VAE_PAPER_BATCH  the batch of the paper-size training steps (default 2: a step of 16 frames of
                                      256 x 256 takes some 15 s on 2 cores; frames/s hardly depends on it)

A cheap smoke test on tiny: FACESTUDIO_BENCH_PRESET=tiny FACESTUDIO_BENCH_VAE_EPOCHS=2 FACESTUDIO_BENCH_VAE_STEPS=1
FACESTUDIO_BENCH_VAE_PAPER=0 (a few seconds besides the roi it needs).

torch's OpenMP threads wait as in the stages (stages.learning.set_openmp_spin, when this module is imported before
torch): a short spin, unless the environment says otherwise (OMP_WAIT_POLICY=PASSIVE where other work shares the cores).
"""

from __future__ import annotations

import os

from stages.learning import set_openmp_spin

set_openmp_spin()

import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

from pipeline.benchmarks import Result, benchmark  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
PAPER = {"size": 256, "latent": 1024}  # the paper's ROI texture and latent
DECODE_REPEATS = 10
DECODE_BUDGET_MS = 5.0


def _preset() -> tuple[str, object]:
    from pipeline.spec import load_dataset

    preset = os.environ.get("FACESTUDIO_BENCH_PRESET", "demo")
    return preset, load_dataset(REPO / "datasets" / f"{preset}.yaml")


def speed_results(label: str, config, batch_size: int, steps: int, threads: int, target: str | None = None,
                  repeats: int = DECODE_REPEATS) -> list[Result]:
    """Two results for a VAEConfig: `vae.train_fps.<label>` (frames/s) and `vae.decode_ms.<label>` (ms per frame at
    batch 1), measured on random inputs of its shapes on the CPU (stages.vae.speed.measure)."""
    from .speed import measure

    speed = measure(config, batch_size=batch_size, steps=steps, repeats=repeats, threads=threads)
    details = {"size": config.size, "latent": config.latent, "width": config.width, "threads": threads,
               "device": "cpu", "inputs": "random, normalised"}
    return [
        {"name": f"vae.train_fps.{label}", "value": speed.train_frames_per_s, "unit": "frames/s",
         "details": {**details, "batch": batch_size, "steps_timed": steps, "adversarial": config.adversarial}},
        {"name": f"vae.decode_ms.{label}", "value": speed.decode_ms, "unit": "ms", "target": target,
         "details": {**details, "batch": 1, "repeats": repeats}},
    ]


@benchmark("vae.speed")
def vae_speed_benchmarks() -> list[Result]:
    from .model import VAEConfig
    from .params import VAEParams

    preset, dataset = _preset()
    p = VAEParams.model_validate(dataset.params["vae"])
    size = int(dataset.params["roi"]["size"])
    steps = int(os.environ.get("FACESTUDIO_BENCH_VAE_STEPS", 3))
    paper_batch = int(os.environ.get("FACESTUDIO_BENCH_VAE_PAPER_BATCH", 2))
    here = VAEConfig(size=size, latent=p.latent, width=p.width, adversarial=p.adversarial)
    paper = VAEConfig(size=PAPER["size"], latent=PAPER["latent"], width=VAEParams().width, adversarial=p.adversarial)
    results = speed_results(preset, here, p.batch_size, steps, p.threads,
                            f"<= {DECODE_BUDGET_MS:g} ms (the issue's budget, at the demo size)")
    if os.environ.get("FACESTUDIO_BENCH_VAE_PAPER", "1") != "0":
        results += speed_results("paper", paper, paper_batch, steps, p.threads)
    return results


@benchmark("vae.sharpness")
def vae_sharpness_benchmarks() -> list[Result]:
    from pipeline.executors import make_executor
    from pipeline.runner import Engine
    from pipeline.store import ArtifactStore
    from stages.roi.artifact import RoiDataset

    from .params import VAEParams
    from .scores import psnr_db, sharpness_ratio
    from .training import fit

    preset, dataset = _preset()
    p = VAEParams.model_validate(dataset.params["vae"])
    epochs = int(os.environ.get("FACESTUDIO_BENCH_VAE_EPOCHS", p.epochs))
    results: list[Result] = []
    with tempfile.TemporaryDirectory(prefix="fs-bench-vae-") as tmp:
        store = Path(os.environ.get("FACESTUDIO_BENCH_STORE", Path(tmp) / "store"))
        with Engine(dataset, ArtifactStore(store)) as engine:
            _, states = engine.run(until="roi", executor=make_executor("local", 2, None))
            key = next(s.key for s in states if s.stage == "roi")
            data = RoiDataset.load(engine.store.artifact_dir("roi", key))
        ratios = {}
        for adversarial in (True, False):
            q = p.model_copy(update={"adversarial": adversarial, "epochs": epochs})
            run = fit(data, q, Path(tmp) / f"work-{'adversarial' if adversarial else 'l1'}")
            held = run.heldout
            ratios[adversarial] = sharpness_ratio(run.reconstructions[held], run.textures[held])
            frames_trained = len(run.result.history) * int((~held).sum())
            results.append({
                "name": f"vae.sharpness_ratio.{preset}.{'adversarial' if adversarial else 'no_adversarial'}",
                "value": ratios[adversarial], "unit": "ratio",
                "target": "toward 1, above the model without the adversarial term" if adversarial else None,
                "details": {"adversarial": adversarial, "adversarial_weight": p.adversarial_weight, "epochs": epochs,
                            "epochs_run": len(run.result.history), "best_epoch": run.result.best_epoch,
                            "stopped": run.result.stopped, "heldout_frames": int(held.sum()),
                            "psnr_test_db": float(psnr_db(run.reconstructions[held], run.textures[held]).mean()),
                            "train_seconds": run.train_seconds,
                            "train_fps_with_validation": frames_trained / run.train_seconds,
                            "size": data.size, "latent": p.latent, "width": p.width, "device": run.result.device}})
    results[0]["details"]["over_no_adversarial"] = ratios[True] / ratios[False]
    return results
