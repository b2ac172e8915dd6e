"""The animation stage's pieces: scripts and time-stamps, the split, the network's training and its decoding.

The network here learns a toy recording: five labels, each with its own latent target and duration, the latent
easing towards the current label's target while the next label pulls it a little (coarticulation). One torch
thread, as in test_learning.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from conftest import facestudio, tiny_variant

from pipeline.checks import CheckSpec, evaluate
from pipeline.errors import UserError
from stages.animation.data import (
    Corpus,
    LatentNormalisation,
    Script,
    assemble,
    label_script,
    padded_segments,
    split_sequences,
    steps,
)
from stages.animation.decode import decode_labels, decode_script
from stages.animation.model import AnimationConfig, AnimationTask, losses
from stages.animation.params import AnimationParams
from stages.animation.scores import independent_floor, latent_spectrum, noise_floor
from stages.animation.training import prepare_split, train_splits
from stages.learning.trainer import CHECKPOINT, TrainConfig, train

LATENT, LABELS, REST = 6, 5, 4
DURATION = {0: 3, 1: 5, 2: 7, 3: 4, REST: 6}
TARGETS = np.random.default_rng(7).normal(size=(LABELS, LATENT)).astype(np.float32)


def test_script_time_stamps_reset_per_segment_and_reach_one_where_the_next_opens():
    s = Script.from_segments([(3, 6, 1), (6, 10, 2)], REST)
    assert s.frames.tolist() == list(range(3, 10))
    assert s.label.tolist() == [1, 1, 1, 2, 2, 2, 2]
    assert s.next_label.tolist() == [2, 2, 2, REST, REST, REST, REST]
    np.testing.assert_allclose(s.timestamp, [0, 1 / 3, 2 / 3, 0, 0.25, 0.5, 0.75])
    np.testing.assert_allclose(s.target_timestamp, [1 / 3, 2 / 3, 1, 0.25, 0.5, 0.75, 1])
    assert s.segments() == [(3, 6, 1), (6, 10, 2)]
    with pytest.raises(ValueError, match="contiguous"):
        Script.from_segments([(3, 6, 1), (7, 10, 2)], REST)


def test_rest_padding_stops_at_other_sequences_and_at_the_take():
    annotated = np.zeros(20, bool)
    annotated[5:9] = annotated[12:15] = True
    assert padded_segments([(5, 7, 1), (7, 9, 2)], annotated, 3, REST) == [(2, 5, REST), (5, 7, 1), (7, 9, 2), (9, 12, REST)]
    assert padded_segments([(12, 15, 3)], annotated, 6, REST) == [(9, 12, REST), (12, 15, 3), (15, 20, REST)]
    assert padded_segments([(12, 13, 3), (14, 15, 1)], annotated, 0, REST) == [(12, 13, 3), (13, 14, REST), (14, 15, 1)]


def test_split_holds_out_a_quarter_of_each_kind_keeping_labels_trained_and_is_seeded():
    kinds = ["speech"] * 12 + ["expression"] * 4
    labels = [{i % 5, (i + 1) % 5} for i in range(12)] + [{13}, {14}, {13}, {15}]
    test = split_sequences(kinds, labels, 0.25, seed=3)
    assert test[:12].sum() == 3
    assert test[12:].tolist() in ([True, False, False, False], [False, False, True, False])  # {14}, {15}: never
    trained = set().union(*(lab for lab, t in zip(labels, test) if not t))
    assert all(lab <= trained for lab, t in zip(labels, test) if t)
    assert np.array_equal(test, split_sequences(kinds, labels, 0.25, seed=3))
    assert len({tuple(np.flatnonzero(split_sequences(kinds, labels, 0.25, seed=s))) for s in range(6)}) > 1
    # a small recording: no word's labels are all in the others, one is held out all the same; a lone kind never
    small = split_sequences(["speech", "speech", "expression"], [{1, 2}, {3}, {13}], 0.25, seed=0)
    assert small[:2].sum() == 1 and not small[2]


def toy_sequence(order: list[int]) -> tuple[Script, np.ndarray]:
    """A script of `order` (rest around it) and its latents: easing towards the label's target, pulled by the next."""
    labels = [REST] + order + [REST]
    script = label_script(labels, [DURATION[k] for k in labels], REST)
    z = np.zeros((len(script.frames), LATENT), np.float32)
    for t in range(1, len(z)):
        goal = 0.8 * TARGETS[script.label[t - 1]] + 0.2 * TARGETS[script.next_label[t - 1]]
        z[t] = z[t - 1] + 0.5 * (goal - z[t - 1])
    return script, z


ORDERS = [[0, 1, 2], [2, 0, 3], [1, 3, 0], [3, 2, 1], [0, 3, 1, 2]]


def toy_data(context: str = "next"):
    scripts, latents = zip(*(toy_sequence(o) for o in ORDERS))
    s = steps(list(scripts), list(latents), list(range(len(ORDERS))))
    data = tuple(torch.from_numpy(a) for a in s.arrays())
    config = AnimationConfig(latent=LATENT, labels=LABELS, styles=len(ORDERS), feature=32, label_embedding=16,
                             context=context, style_weight=0.001)
    return scripts, latents, data, config


def test_training_windows_chain_consecutive_steps_of_each_script():
    scripts, latents = zip(*(toy_sequence(o) for o in ORDERS[:2]))
    one, three = steps(list(scripts), list(latents), [0, 1]), steps(list(scripts), list(latents), [0, 1], window=3)
    frames = [len(s.frames) for s in scripts]
    assert len(one.z) == sum(f - 1 for f in frames) and len(three.z) == sum(f - 3 for f in frames)
    assert three.timestamp.shape == (len(three.z), 3) and three.target_z.shape == (len(three.z), 3, LATENT)
    row = frames[0] - 3 + 5  # the second script's window from its frame 5
    np.testing.assert_array_equal(three.z[row], latents[1][5])
    np.testing.assert_array_equal(three.target_z[row], latents[1][6:9])
    np.testing.assert_array_equal(three.label[row], scripts[1].label[5:8])
    np.testing.assert_allclose(three.target_timestamp[row], scripts[1].target_timestamp[5:8], rtol=1e-6)
    assert three.style[row] == 1
    # a window of one step is a row of one-step training
    np.testing.assert_array_equal(one.target_z[:, 0], np.concatenate([z[1:] for z in latents]))
    assert len(steps(list(scripts), list(latents), [0, 1], window=max(frames)).z) == 0
    corpus = Corpus(["a", "b"], ["speech"] * 2, ["t"] * 2, list(scripts), list(latents), [])
    with pytest.raises(UserError, match=f"no training window of {max(frames)} steps: the longest training sequence has"):
        prepare_split(corpus, np.array([True, False]), max(frames))


def test_a_window_feeds_the_network_its_own_latent_after_the_first_step():
    scripts, latents, _, config = toy_data()
    s = steps(list(scripts), list(latents), list(range(len(ORDERS))), window=2)
    batch = tuple(torch.from_numpy(a) for a in s.arrays())
    torch.manual_seed(0)
    net = AnimationTask(config).models()["animation"].eval()
    z, ts, lab, nxt, sid, target, target_ts = batch
    with torch.no_grad():
        out = losses(config, net, batch)
        style = net.style_vectors(sid)
        _, b1 = net(z, ts[:, 0], lab[:, 0], nxt[:, 0], style)
        _, b2 = net(b1[:, :-1], ts[:, 1], lab[:, 1], nxt[:, 1], style)
    first, second = ((b1[:, :-1] - target[:, 0]) ** 2).mean(), ((b2[:, :-1] - target[:, 1]) ** 2).mean()
    assert float(out["z_rmse_b_1"]) == pytest.approx(float(first.sqrt()), rel=1e-5)
    assert float(out["z_rmse_b"]) == pytest.approx(float(((first + second) / 2).sqrt()), rel=1e-5)
    # fed the recorded latent instead, the second step would score differently
    with torch.no_grad():
        _, forced = net(target[:, 0], ts[:, 1], lab[:, 1], nxt[:, 1], style)
    assert abs(float(((forced[:, :-1] - target[:, 1]) ** 2).mean()) - float(second)) > 1e-4


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    scripts, latents, data, config = toy_data()
    cfg = TrainConfig(epochs=150, batch_size=16, learning_rate=0.005, lr_decay=0.98, drop_last=True, patience=150,
                      threads=1, seed=1)
    result = train(AnimationTask(config), data, None, cfg, tmp_path_factory.mktemp("anim"))
    return result.models["animation"], scripts, latents, data


def test_the_network_overfits_a_few_sequences(trained):
    net, scripts, latents, data = trained
    with torch.no_grad():
        z, ts, lab, nxt, sid, target, target_ts = data
        _, b = net(z, ts[:, 0], lab[:, 0], nxt[:, 0], net.style_vectors(sid))
    assert float(((b[:, :-1] - target[:, 0]) ** 2).mean().sqrt()) < 0.05  # latents spread about 1
    assert float(((b[:, -1] - target_ts[:, 0]) ** 2).mean().sqrt()) < 0.03
    # fed its own output with the true timing, from the recorded first frame, it stays on the recorded path
    styles = net.styles.weight.detach().numpy()
    for i, (script, z_true) in enumerate(zip(scripts, latents)):
        z_pred = decode_script(net, script, styles[i], start=z_true[0]).z
        assert np.sqrt(np.mean((z_pred - z_true) ** 2)) < 0.1


def test_free_decoding_keeps_the_label_order_resets_time_stamps_and_learns_the_durations(trained):
    net = trained[0]
    labels = [REST, 0, 3, 1, REST]
    d = decode_labels(net, labels, REST)
    starts = np.flatnonzero(d.timestamp == 0)
    assert d.label[starts].tolist() == labels  # one reset per label, in order
    assert (np.diff(d.label)[np.diff(d.timestamp) >= 0] == 0).all()  # the label changes only where tau resets
    error = np.array(d.durations()) - [DURATION[k] for k in labels]
    assert np.abs(error).max() <= 1 and abs(error.sum()) <= 1
    again = decode_labels(net, labels, REST)
    assert np.array_equal(d.z, again.z) and np.array_equal(d.timestamp, again.timestamp)


@pytest.mark.parametrize("speed", [0.5, 2.0])
def test_the_speed_factor_scales_the_number_of_frames(trained, speed):
    net = trained[0]
    labels = [REST, 2, 0, 3, 1, 2, REST]
    normal = decode_labels(net, labels, REST).frames
    scaled = decode_labels(net, labels, REST, speed=speed).frames
    assert scaled / normal == pytest.approx(1 / speed, rel=0.15)
    with pytest.raises(ValueError, match="speed"):
        decode_labels(net, labels, REST, speed=0)
    with pytest.raises(ValueError, match="built for ids 0-4"):
        decode_labels(net, [0, 7], REST)


def test_style_moves_the_decoded_face_and_zero_style_is_the_default(trained):
    net = trained[0]
    plain = decode_labels(net, [REST, 2, REST], REST)
    zero = decode_labels(net, [REST, 2, REST], REST, style=np.zeros(2, np.float32))
    assert np.array_equal(plain.z, zero.z)
    styled = decode_script(net, label_script([REST, 2, REST], [6, 7, 6], REST), style=np.array([2.0, -2.0], np.float32))
    unstyled = decode_script(net, label_script([REST, 2, REST], [6, 7, 6], REST))
    assert np.abs(styled.z - unstyled.z).max() > 1e-3


def test_training_resumes_exactly_with_a_decaying_learning_rate(tmp_path: Path):
    _, _, data, config = toy_data()
    cfg = TrainConfig(epochs=6, batch_size=16, learning_rate=0.01, lr_decay=0.5, drop_last=True, patience=6,
                      checkpoint_every=2, threads=1, seed=2)
    whole = train(AnimationTask(config), data, None, cfg, tmp_path / "whole")
    assert [h["lr"] for h in whole.history] == pytest.approx([0.01 * 0.5**e for e in range(6)])

    def stop_at_3(epoch, epochs, losses):
        if epoch == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(AnimationTask(config), data, None, cfg, tmp_path / "part", progress=stop_at_3)
    assert torch.load(tmp_path / "part" / CHECKPOINT, weights_only=True)["epoch"] == 2
    resumed = train(AnimationTask(config), data, None, cfg, tmp_path / "part")
    assert resumed.resumed_from == 2
    for k, v in whole.models["animation"].state_dict().items():
        assert torch.equal(v, resumed.models["animation"].state_dict()[k]), k


def test_the_splits_train_the_same_networks_in_one_process_or_two(tmp_path: Path):
    scripts, latents = zip(*(toy_sequence(o) for o in ORDERS))
    corpus = Corpus([f"s{i}" for i in range(len(ORDERS))], ["speech"] * len(ORDERS), ["t"] * len(ORDERS),
                    list(scripts), list(latents), [])
    tests = [np.isin(np.arange(len(ORDERS)), held) for held in ([4], [1])]
    p = AnimationParams(feature=16, label_embedding=8, epochs=3, batch_size=8, patience=3, window=2, splits=2)
    done: list[tuple[int, str]] = []
    one = train_splits(corpus, tests, [0, 1], p.model_copy(update={"workers": 1}), LABELS,
                       [tmp_path / "one" / str(k) for k in range(2)], lambda k, c, r, s, log: done.append((k, c)))
    two = train_splits(corpus, tests, [0, 1], p, LABELS, [tmp_path / "two" / str(k) for k in range(2)])
    assert sorted(done) == [(0, "current"), (0, "next"), (1, "current"), (1, "next")]
    for a, b in zip(one, two):
        assert np.array_equal(a.test, b.test) and a.results.keys() == {"next", "current"} == b.results.keys()
        for context in ("next", "current"):
            for name, value in a.network(context).state_dict().items():
                assert torch.equal(value, b.network(context).state_dict()[name]), (context, name)
    # each split's networks are its own: the held-out sequence and the seed differ
    assert not torch.equal(one[0].network().lift.weight, one[1].network().lift.weight)


def test_current_only_network_ignores_the_next_label():
    _, _, data, config = toy_data("current")
    torch.manual_seed(0)
    net = AnimationTask(config).models()["animation"].eval()
    z, ts, lab, nxt, sid, _, _ = data
    with torch.no_grad():
        a = net(z, ts[:, 0], lab[:, 0], nxt[:, 0], net.style_vectors(sid))[1]
        b = net(z, ts[:, 0], lab[:, 0], (nxt[:, 0] + 1) % LABELS, net.style_vectors(sid))[1]
    assert torch.equal(a, b)


def test_assemble_refuses_latents_of_another_recording_and_skips_untextured_sequences():
    q = SimpleNamespace(id="t/speech/0", take="t", kind="speech", segments=[(2, 5, 1)])
    annotated = {"t": np.isin(np.arange(10), [2, 3, 4])}
    frame = np.arange(10)
    mu = np.arange(30, dtype=np.float32).reshape(10, 3)
    corpus = assemble([q], annotated, {"t": 10}, np.array(["t"] * 10), frame, mu, 2, REST)
    assert corpus.ids == ["t/speech/0"] and corpus.scripts[0].frames.tolist() == [0, 1, 2, 3, 4, 5, 6]
    np.testing.assert_array_equal(corpus.latents[0], mu[:7])
    with pytest.raises(ValueError, match="reach frame 9, the annotations say the take has 8 frames"):
        assemble([q], annotated, {"t": 8}, np.array(["t"] * 10), frame, mu, 2, REST)
    with pytest.raises(ValueError, match="has no latents"):
        assemble([q], annotated, {"t": 10}, np.array(["u"] * 10), frame, mu, 2, REST)
    keep = frame != 6
    skipped = assemble([q], annotated, {"t": 10}, np.array(["t"] * 9), frame[keep], mu[keep], 2, REST)
    assert skipped.ids == [] and skipped.skipped == ["t/speech/0"]


def test_latent_normalisation_round_trips():
    z = np.random.default_rng(0).normal(3, 2, size=(50, 4)).astype(np.float32)
    norm = LatentNormalisation.fit(z)
    zn = norm.apply(z)
    np.testing.assert_allclose(zn.mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(zn.std(0), 1, atol=1e-4)
    back = LatentNormalisation.from_dict(norm.to_dict())
    np.testing.assert_allclose(back.invert(zn), z, atol=1e-5)


def test_checks_compare_a_metric_with_another():
    checks = [CheckSpec(check="rmse_test < rmse_test_current_only"),
              CheckSpec(check="mouth < mouth_alone", optional=True)]
    passed, skipped = evaluate(checks, {"rmse_test": 0.3, "rmse_test_current_only": 0.4})
    assert passed.passed and "against rmse_test_current_only = 0.4" in passed.message
    assert skipped.passed and "skipped" in skipped.message
    failed = evaluate(checks[:1], {"rmse_test": 0.5, "rmse_test_current_only": 0.4})[0]
    assert not failed.passed
    missing = evaluate(checks[:1], {"rmse_test": 0.5})[0]
    assert not missing.passed and "rmse_test_current_only" in missing.message


def test_tiny_preset_animation_end_to_end(tiny):
    from pipeline.errors import UserError
    from stages.animation.artifact import AnimationArtifact
    from stages.annotations.artifact import LabelledTakes

    folder = tiny.artifact("animation")
    m = json.loads((folder / "manifest.json").read_text())["metrics"]
    print("tiny animation:", m)
    labelled = LabelledTakes.load(tiny.artifact("annotations"))
    art = AnimationArtifact.load(folder)
    assert art.labels == list(labelled.labels) and art.fps == labelled.fps
    assert m["sequences"] == len(labelled.sequences) and m["sequences_test"] >= 1
    assert set(art.index["test"]) | set(art.styles) == {q.id for q in labelled.sequences}
    assert not set(art.index["test"]) & set(art.styles)
    for key in ("rmse_train", "rmse_test", "rmse_test_current_only", "mouth_err_mm_test", "mouth_err_mm_test_current_only"):
        assert np.isfinite(m[key]) and m[key] >= 0, key
    assert m["rmse_train"] < m["rmse_test"]  # four sequences: it learns its training ones, not the held-out word
    decoded = art.animate(["<idle>", "A", "P", "<idle>"])
    assert decoded.label[np.flatnonzero(decoded.timestamp == 0)].tolist() == art.label_ids(["<idle>", "A", "P", "<idle>"])
    assert art.latents(decoded).shape == (decoded.frames, art.config.latent)
    with pytest.raises(UserError, match=r"unknown label 'Q'.*knows: P T - L F I E A O U R S \$ <openmouth>"):
        art.animate(["A", "Q"])
    blocks = json.loads((folder / "report" / "report.json").read_text())["blocks"]
    assert {"curves.png", "trajectories.png", "strip.png", "styles.png", "style_grid.png"} <= \
        {b["file"] for b in blocks if b["kind"] == "image"}
    # the synthetic recording's ground truth reaches the floor figures (their numbers: the test of independent_floor;
    # 95 frames are too few for the state to explain much of the latents)
    assert 0 <= m["rmse_floor_pose_eyes"] < 1.5 and np.isfinite(m["latent_state_explained"])
    assert m["latent_state_explained"] <= 1


def test_split_means_are_those_of_runs_with_the_next_seeds(tiny_copy, tmp_path):
    """tiny scores 2 splits (seeds 0 and 1): its `*_splits` figures are the means of its own figures and of a run of the
    stage with seed 1 and one split (the same training, the same decoding, in another work folder)."""
    first = json.loads((tiny_copy.artifact("animation") / "manifest.json").read_text())["metrics"]
    assert first["splits"] == 2
    path = tiny_variant(tmp_path / "seed1.yaml", lambda doc: doc["params"].update(animation={"seed": 1, "splits": 1}))
    summary = json.loads(facestudio("run", "--dataset", str(path), "--store", str(tiny_copy.store), "--until", "animation",
                                    "--json").stdout)
    assert summary["stages"]["vae"]["state"] == "cached" and summary["stages"]["animation"]["state"] == "ran"
    second = json.loads((tiny_copy.store / "animation" / summary["stages"]["animation"]["key"] / "manifest.json")
                        .read_text())["metrics"]
    assert second["splits"] == 1 and second["rmse_test_splits"] == second["rmse_test"]
    for name in ("rmse_test", "rmse_test_current_only", "mouth_err_mm_test", "mouth_err_mm_test_current_only"):
        assert first[f"{name}_splits"] == pytest.approx((first[name] + second[name]) / 2, rel=1e-9, abs=1e-12), name


def test_noise_floor_and_spectrum_find_white_noise_beside_smooth_motion():
    """Two sequences of latents: a slow sine in dimension 0 and white noise of std 0.3 in dimension 1. The floor is
    the noise's std (the sine's curvature adds little), and the spectrum puts the sine first, autocorrelated, and the
    noise second, not."""
    rng = np.random.default_rng(4)
    seqs = []
    for length in (400, 300):
        t = np.arange(length)
        seqs.append(np.stack([2.0 * np.sin(2 * np.pi * t / 80), 0.3 * rng.standard_normal(length)], axis=1))
    # per element: the noise dimension gives 0.3, the sine's second differences (amplitude 2 (2 pi / 80)^2) almost 0
    assert noise_floor(seqs) == pytest.approx(0.3 / np.sqrt(2), rel=0.06)
    share, lag1 = latent_spectrum(seqs)
    assert share[0] == pytest.approx(2.0**2 / 2 / (2.0**2 / 2 + 0.09), rel=0.03)
    assert lag1[0] == pytest.approx(np.cos(2 * np.pi / 80), abs=0.01)
    assert abs(lag1[1]) < 0.1
    assert np.isnan(noise_floor([np.zeros((2, 3))]))


def test_independent_floor_is_the_variance_that_the_independent_state_adds():
    """z = (w0 + 0.5 p0, tanh w1, w2 (1 + 0.3 p1), noise) with w and p independent standard normals: a predictor that
    knows w but not p keeps E Var_p z = (0.25 + 0.09) / 4 per element; the cross-fitted kernel ridge recovers it (a
    little below, as a fit shrinks). Where p moves nothing, the floor stays near zero even with noise of 0.6 beside
    it (the null run, with p shuffled first, measures what the fit's noise puts along p, and is taken off), and
    one fold gives no figure."""
    rng = np.random.default_rng(1)
    n = 600
    w, p = rng.standard_normal((n, 3)), rng.standard_normal((n, 2))
    z = np.stack([w[:, 0] + 0.5 * p[:, 0], np.tanh(w[:, 1]), w[:, 2] * (1 + 0.3 * p[:, 1]), 0.1 * rng.standard_normal(n)], 1)
    independent = np.array([False, False, False, True, True])
    folds = np.arange(n) // 20 % 5
    out = independent_floor(z, np.hstack([w, p]), independent, folds)
    assert out["floor_rmse"] == pytest.approx(np.sqrt((0.25 + 0.09) / 4), rel=0.05)
    assert out["state_explained"] > 0.97
    still = z.copy()
    still[:, 0], still[:, 2] = w[:, 0], w[:, 2]  # p moves nothing now
    still[:, 1:] += 0.6 * rng.standard_normal((n, 3))
    quiet = independent_floor(still, np.hstack([w, p]), independent, folds)
    assert quiet["floor_rmse"] < 0.05 < quiet["null_rmse"] + 0.01 and 0.3 < quiet["state_explained"] < 0.8
    # the floor over some rows only: those where p0 is large carry more of it
    assert independent_floor(z, np.hstack([w, p]), independent, folds, scored=np.abs(w[:, 2]) > 1)["floor_rmse"] > \
        out["floor_rmse"]
    assert np.isnan(independent_floor(z, np.hstack([w, p]), independent, np.zeros(n))["floor_rmse"])
