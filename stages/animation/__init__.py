"""animation: the auto-regressive network that learns the face's dynamics from labels (the paper's Fig. 4).

run() joins the annotations' sequences with the vae's per-frame latents (data.py: scripts of labels and
time-stamps, rest padding, a seeded test split of whole sequences), trains AnimationNet (model.py) through the
shared trainer (checkpoints in ctx.work_dir, resume, early stopping on the test sequences, deterministic from
its seed), and trains the current-label-only ablation beside it. It scores the held-out sequences decoded with
their true timing (decode.py, the decoder preview and `animate` share), in latents and in millimetres at the
mouth (scores.py), writes the network (artifact.py, read by AnimationArtifact) and draws the report (report.py).
"""

from __future__ import annotations

from pipeline.context import StageContext


def run(ctx: StageContext) -> None:
    import time

    from stages.learning import set_openmp_spin

    set_openmp_spin()
    import numpy as np
    import torch

    from pipeline.errors import UserError
    from stages.annotations.artifact import LabelledTakes
    from stages.facemodel.model import FaceModel
    from stages.learning.trainer import TrainConfig, train
    from stages.track.artifact import TrackArtifact
    from stages.vae.artifact import VAEArtifact

    from .artifact import write_index
    from .data import LatentNormalisation, assemble, split_sequences, steps
    from .decode import decode_labels, decode_script
    from .model import AnimationConfig, AnimationTask, losses
    from .params import AnimationParams
    from .report import write_report
    from .scores import mouth_error_mm, rmse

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
    test = split_sequences(corpus.kinds, [set(s.label.tolist()) for s in corpus.scripts], p.test_fraction, p.seed)
    if not test.any():
        raise UserError(f"animation: the test split is empty: {len(corpus.ids)} sequences, no kind has two to split")
    train_idx, test_idx = np.flatnonzero(~test), np.flatnonzero(test)
    norm = LatentNormalisation.fit(np.concatenate([corpus.latents[i] for i in train_idx]))
    zn = [norm.apply(z) for z in corpus.latents]
    style_of = np.full(len(corpus.ids), -1)
    style_of[train_idx] = np.arange(len(train_idx))

    def tensors(idx: np.ndarray) -> tuple[torch.Tensor, ...]:
        s = steps([corpus.scripts[i] for i in idx], [zn[i] for i in idx], [int(style_of[i]) for i in idx])
        return tuple(torch.from_numpy(a) for a in (s.z, s.timestamp, s.label, s.next_label, s.style, s.target_z,
                                                   s.target_timestamp))

    train_data, test_data = tensors(train_idx), tensors(test_idx)
    cfg = TrainConfig(epochs=p.epochs, batch_size=p.batch_size, learning_rate=p.learning_rate, lr_decay=p.lr_decay,
                      drop_last=True, seed=p.seed, patience=p.patience, threads=p.threads, device="cpu")
    runs = ["next", "current"] if p.ablation else ["next"]
    progress = ctx.progress.start(p.epochs * len(runs), "train")
    results, seconds = {}, {}
    for i, context in enumerate(runs):
        config = AnimationConfig(latent=lat.mu.shape[1], labels=len(labels), styles=len(train_idx), feature=p.feature,
                                 label_embedding=p.label_embedding, style_dim=p.style_dim, style_weight=p.style_weight,
                                 timestamp_weight=p.timestamp_weight, context=context, input_noise=p.input_noise)

        def on_epoch(epoch: int, epochs: int, losses: dict[str, float], offset: int = i * p.epochs,
                     name: str = context) -> None:
            progress.description = f"train ({name}) test z_rmse {losses['val_z_rmse_b']:.3f}"
            progress.advance(offset + epoch - progress.done)

        started = time.perf_counter()
        results[context] = train(AnimationTask(config), train_data, test_data, cfg, ctx.work_dir / context,
                                 log=ctx.log.info, progress=on_epoch)
        seconds[context] = time.perf_counter() - started
        if results[context].stopped == "diverged":
            raise UserError(f"animation: training ({context}) diverged; see the log")
    net = results["next"].models["animation"]
    styles = net.styles.weight.detach().numpy()

    def decoded(model, idx: np.ndarray, own_style: bool) -> list[np.ndarray]:
        """Latents decoded with the true timing; training sequences with their learned style where own_style."""
        return [decode_script(model, corpus.scripts[i], styles[style_of[i]] if own_style and style_of[i] >= 0 else None).z
                for i in idx]

    def onestep_rmse(model, data: tuple[torch.Tensor, ...]) -> float:
        with torch.no_grad():
            return float(losses(model.config, model.eval(), data)["z_rmse_b"])

    def weights_of(z_list: list[np.ndarray]) -> list[np.ndarray]:
        return [vae.decode(norm.invert(z))[1] for z in z_list]

    truth_test = [zn[i] for i in test_idx]
    weights_tracked = {t: track.take(t).b for t in {corpus.takes[i] for i in test_idx}}
    tracked = [weights_tracked[corpus.takes[i]][corpus.scripts[i].frames] for i in test_idx]
    predicted = {c: decoded(results[c].models["animation"], test_idx, False) for c in runs}
    metrics = {
        "sequences": len(corpus.ids), "sequences_test": int(test.sum()), "steps_train": len(train_data[0]),
        "steps_test": len(test_data[0]), "skipped": len(corpus.skipped),
        "rmse_train": rmse(decoded(net, train_idx, True), [zn[i] for i in train_idx]),
        "rmse_test": rmse(predicted["next"], truth_test),
        "rmse_test_onestep": onestep_rmse(net, test_data),
        "mouth_err_mm_test": mouth_error_mm(face.x0, face.basis, face.landmarks, weights_of(predicted["next"]), tracked),
        "mouth_err_mm_test_vae": mouth_error_mm(face.x0, face.basis, face.landmarks, weights_of(truth_test), tracked),
        "epochs": len(results["next"].history), "best_epoch": results["next"].best_epoch,
        "train_seconds": seconds["next"],
    }
    if p.ablation:
        alone = results["current"].models["animation"]
        metrics.update({
            "rmse_test_current_only": rmse(predicted["current"], truth_test),
            "rmse_test_onestep_current_only": onestep_rmse(alone, test_data),
            "mouth_err_mm_test_current_only": mouth_error_mm(face.x0, face.basis, face.landmarks,
                                                             weights_of(predicted["current"]), tracked),
            "train_seconds_current_only": seconds["current"]})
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
    ctx.metrics.update(metrics)
    torch.save(net.state_dict(), ctx.out_dir / "model.pt")
    write_index(ctx.out_dir, net.config, norm, labels, p.rest_label, labelled.fps,
                {corpus.ids[i]: styles[style_of[i]].tolist() for i in train_idx}, [corpus.ids[i] for i in test_idx],
                results["next"], results.get("current"))
    write_report(ctx, p, corpus, zn, test, predicted, results, vae, norm, labels, styles, style_of)
