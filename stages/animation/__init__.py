"""animation: the auto-regressive network that learns the face's dynamics from labels (the paper's Fig. 4).

run() joins the annotations' sequences with the vae's per-frame latents (data.py: scripts of labels and
time-stamps, rest padding, a seeded test split of whole sequences), trains AnimationNet (model.py) through the
shared trainer (checkpoints in ctx.work_dir, resume, early stopping on the test sequences, deterministic from
its seed), and trains the current-label-only ablation beside it. It scores the held-out sequences decoded with
their true timing (decode.py, the decoder preview and `animate` share), in latents and in millimetres at the
mouth (scores.py), writes the network (artifact.py, read by AnimationArtifact) and draws the report (report.py).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from pipeline.context import StageContext

if TYPE_CHECKING:
    from stages.animation.data import Corpus, LatentNormalisation
    from stages.vae.artifact import Latents


def run(ctx: StageContext) -> None:
    import time

    from stages.learning import set_openmp_spin

    set_openmp_spin()
    import numpy as np
    import torch

    from pipeline.errors import UserError
    from stages.annotations.artifact import LabelledTakes
    from stages.facemodel.model import FaceModel
    from stages.track.artifact import TrackArtifact
    from stages.vae.artifact import VAEArtifact

    from .artifact import write_index
    from .data import assemble
    from .decode import decode_labels
    from .model import losses
    from .params import AnimationParams
    from .report import write_report
    from .scores import mouth_error_mm, noise_floor, rmse, test_figures
    from .training import seeded_splits, train_splits

    p = AnimationParams.model_validate(ctx.params)
    labelled = LabelledTakes.load(ctx.inputs["annotations"].path)
    vae = VAEArtifact.load(ctx.inputs["vae"].path)
    face = FaceModel.load(ctx.inputs["facemodel"].file("model.npz"))
    track = TrackArtifact.load(ctx.inputs["track"].path)
    labels = list(labelled.labels)
    for name in [p.rest_label, *p.style_grid]:
        if name not in labels:
            raise UserError(f"animation: label {name!r} (params rest_label / style_grid) is not in the label table: "
                            f"{' '.join(labels)}")
    rest = labels.index(p.rest_label)
    lat = vae.latents
    try:
        corpus = assemble(labelled.sequences, {t: tl.labels >= 0 for t, tl in labelled.takes.items()},
                          {t: tl.frames for t, tl in labelled.takes.items()}, lat.take, lat.frame, lat.mu,
                          p.context_frames, rest)
    except ValueError as exc:
        raise UserError(f"animation: {exc}") from None
    if corpus.skipped:
        ctx.log.warning("%d sequences have frames without a latent (untextured) and are left out: %s",
                        len(corpus.skipped), ", ".join(corpus.skipped))
    # the stage's own split (its seed) gives the artifact's network; the others, seed + 1, ..., the means
    seeds, tests = seeded_splits(corpus, p)
    test = tests[0]
    if not test.any():
        raise UserError(f"animation: the test split is empty: {len(corpus.ids)} sequences, no kind has two to split")
    runs = ["next", "current"] if p.ablation else ["next"]
    for k, (seed, held_out) in enumerate(zip(seeds, tests)):
        ctx.log.info("split %d of %d (seed %d): %d held-out sequences", k + 1, p.splits, seed, int(held_out.sum()))
    progress = ctx.progress.start(len(seeds) * len(runs), "train")

    def on_done(k: int, context: str, result, seconds: float, lines: list[str]) -> None:
        for line in lines:
            ctx.log.info("split %d (%s): %s", k + 1, context, line)
        best = result.history[result.best_epoch - 1]["val"] if result.best_epoch else {}
        ctx.log.info("split %d (%s): %d epochs, stopped: %s, best epoch %d (test windows' z_rmse %.4f), %.1f s", k + 1,
                     context, len(result.history), result.stopped, result.best_epoch, best.get("z_rmse_b", float("nan")),
                     seconds)
        progress.description = f"train: split {k + 1} ({context}) done"
        progress.advance(1)

    split, *others = train_splits(corpus, tests, seeds, p, len(labels),
                                  [ctx.work_dir] + [ctx.work_dir / f"split{k}" for k in range(1, p.splits)], on_done)
    norm, zn, style_of, results, seconds = split.norm, split.zn, split.style_of, split.results, split.seconds
    train_idx, test_idx, train_data = split.train_idx, split.test_idx, split.train_data
    net = split.network()
    styles = split.styles()

    def onestep_rmse(model, data: tuple[torch.Tensor, ...]) -> float:
        with torch.no_grad():
            return float(losses(model.config, model.eval(), data)["z_rmse_b"])

    def weights_of(z: np.ndarray) -> np.ndarray:
        """One sequence's PCA weights (T, K) from its normalised latents."""
        return vae.decode(norm.invert(z))[1]

    weights_tracked: dict[str, np.ndarray] = {}

    def tracked_weights(idx: np.ndarray) -> list[np.ndarray]:
        for take in {corpus.takes[i] for i in idx} - set(weights_tracked):
            weights_tracked[take] = track.take(take).b
        return [weights_tracked[corpus.takes[i]][corpus.scripts[i].frames] for i in idx]

    truth_test = [zn[i] for i in test_idx]
    tracked = tracked_weights(test_idx)
    predicted = {c: split.decoded(corpus, test_idx, c) for c in runs}
    metrics = {
        "sequences": len(corpus.ids), "sequences_test": int(test.sum()),
        "steps_train": sum(len(corpus.scripts[i].frames) - 1 for i in train_idx), "steps_test": len(split.test_steps[0]),
        "windows_train": len(train_data[0]), "skipped": len(corpus.skipped),
        "rmse_train": rmse(split.decoded(corpus, train_idx, own_style=True), [zn[i] for i in train_idx]),
        **test_figures(predicted, truth_test, weights_of, tracked, face.x0, face.basis, face.landmarks),
        "rmse_test_onestep": onestep_rmse(net, split.test_steps),
        "mouth_err_mm_test_vae": mouth_error_mm(face.x0, face.basis, face.landmarks, [weights_of(z) for z in truth_test],
                                                tracked),
        "latent_noise_floor": noise_floor(zn),
        "epochs": len(results["next"].history), "best_epoch": results["next"].best_epoch,
        "train_seconds": seconds["next"],
    }
    if p.ablation:
        alone = results["current"].models["animation"]
        metrics.update({"rmse_test_onestep_current_only": onestep_rmse(alone, split.test_steps),
                        "train_seconds_current_only": seconds["current"]})
    metrics.update(_split_means(corpus, others, p, ctx, metrics, face, tracked_weights, vae))
    # the network's own timing against the annotation's, on the held-out sequences
    true_durations, free_durations = [], []
    started, steps_run = time.perf_counter(), 0
    for i in test_idx:
        segments = corpus.scripts[i].segments()
        free = decode_labels(net, [lab for _, _, lab in segments], rest)
        steps_run += free.frames - 1
        if len(free.durations()) == len(segments):
            true_durations += [e - s for s, e, _ in segments]
            free_durations += free.durations()
    elapsed = time.perf_counter() - started
    true_d, free_d = np.asarray(true_durations), np.asarray(free_durations)
    metrics.update({"duration_err_frames": float(np.abs(free_d - true_d).mean()) if len(true_d) else float("nan"),
                    "length_ratio_test": float(free_d.sum() / true_d.sum()) if len(true_d) else float("nan"),
                    "decode_steps_per_s": steps_run / elapsed if elapsed > 0 else float("nan")})
    metrics.update(_floor_figures(ctx, lat, norm, corpus))
    ctx.metrics.update(metrics)
    torch.save(net.state_dict(), ctx.out_dir / "model.pt")
    write_index(ctx.out_dir, net.config, norm, labels, p.rest_label, labelled.fps,
                {corpus.ids[i]: styles[style_of[i]].tolist() for i in train_idx}, [corpus.ids[i] for i in test_idx],
                results["next"], results.get("current"))
    write_report(ctx, p, corpus, zn, test, predicted, results, vae, norm, labels, styles, style_of)


def _split_means(corpus, others: list, p, ctx: StageContext, first: dict, face, tracked_weights, vae) -> dict:
    """The test figures over the stage's own split (`first`'s) and the `others` (training.SplitRun of seeds
    seed + 1, ...): their means (`*_splits`; each split's in the log), so that "the network beats the ablation" is not
    one draw of 7 sequences."""
    import numpy as np

    from .scores import CONTEXT_SUFFIX, test_figures

    runs = ["next", "current"] if p.ablation else ["next"]
    per_split = {f"{name}{CONTEXT_SUFFIX[c]}": [first[f"{name}{CONTEXT_SUFFIX[c]}"]]
                 for c in runs for name in ("rmse_test", "mouth_err_mm_test")}
    for run in others:
        idx = run.test_idx
        figures = test_figures({c: run.decoded(corpus, idx, c) for c in runs}, [run.zn[i] for i in idx],
                               lambda z, norm=run.norm: vae.decode(norm.invert(z))[1], tracked_weights(idx),
                               face.x0, face.basis, face.landmarks)
        for name, value in figures.items():
            per_split[name].append(value)
    for name, values in per_split.items():
        ctx.log.info("%s on each split: %s", name, " ".join(f"{v:.3f}" for v in values))
    return {"splits": p.splits, **{f"{name}_splits": float(np.mean(values)) for name, values in per_split.items()}}


def _floor_figures(ctx: StageContext, latents: Latents, norm: LatentNormalisation, corpus: Corpus) -> dict[str, float]:
    """With ground truth: `rmse_floor_pose_eyes`, an estimate of the least latent RMSE a predictor from the labels can
    reach on the corpus's frames, as the synthetic actor's head pose and eyes move independently of them
    (scores.independent_floor; folds of 25-frame blocks), and `latent_state_explained`, how much of the latents the
    whole true state (controls, pose, eyes) explains there."""
    import numpy as np

    from stages.ground_truth import ground_truth

    from .scores import independent_floor

    truth = ground_truth(ctx.inputs["capture"].path)
    if truth is None:
        return {}
    takes = list(dict.fromkeys(latents.take.tolist()))
    missing = [t for t in takes if not (truth.folder / f"{t}.npz").exists()]
    if missing:
        ctx.log.warning("no ground truth for takes %s: no floor figures", ", ".join(missing))
        return {}
    rows = np.concatenate([np.flatnonzero(latents.take == t) for t in takes])
    state, fields = [], set()
    for take in takes:
        gt, frames = truth.take(take), latents.frame[latents.take == take]
        state.append(np.hstack([gt["weights"][frames], gt["pose"][frames]] + ([gt["eyes"][frames]] if "eyes" in gt else [])))
        fields.add((gt["weights"].shape[1], "eyes" in gt))
    if len(fields) > 1:
        ctx.log.warning("the takes' ground truth differ in their fields: no floor figures")
        return {}
    (controls, eyes), = fields
    independent = np.arange(state[0].shape[1]) >= controls
    in_corpus = {(corpus.takes[i], int(f)) for i in range(len(corpus.ids)) for f in corpus.scripts[i].frames}
    scored = np.array([(t, int(f)) in in_corpus for t, f in zip(latents.take[rows], latents.frame[rows])])
    folds = latents.frame[rows] // 25 % 5  # 25-frame blocks of each take, in turn (as the vae's block split)
    floor = independent_floor(norm.apply(latents.mu[rows]), np.concatenate(state), independent, folds, scored)
    ctx.log.info("latents: the true state explains %.2f of their variance on the corpus's frames (cross-validated); "
                 "the head's pose%s, which the labels do not drive, leave a predictor from the labels an RMSE of about "
                 "%.3f at least (the fit's own noise along them, %.3f, taken off)", floor["state_explained"],
                 " and eyes" if eyes else "", floor["floor_rmse"], floor["null_rmse"])
    return {"rmse_floor_pose_eyes": floor["floor_rmse"], "latent_state_explained": floor["state_explained"]}
