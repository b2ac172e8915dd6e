"""The texture stage end to end on the tiny preset, its artifact reader, and the texture formats."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stages.texture.artifact import TextureArtifact, read_texture, write_texture


def test_png_and_exr_textures_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    texture = rng.uniform(0, 1, (16, 16, 3)).astype(np.float32)
    exr = write_texture(tmp_path / "a", texture, "exr")
    assert exr.suffix == ".exr" and np.array_equal(read_texture(exr), texture)  # linear float, lossless
    png = write_texture(tmp_path / "b", texture, "png")
    assert np.abs(read_texture(png) - texture).max() <= 0.5 / 255 + 1e-6  # 8 bits


def test_tiny_preset_texture_end_to_end(tiny):
    from stages.capture.session import Session
    from stages.track.artifact import TrackArtifact

    folder = tiny.artifact("texture")
    m = json.loads((folder / "manifest.json").read_text())["metrics"]
    print("tiny texture:", m)
    art = TextureArtifact.load(folder)
    session = Session.load(tiny.artifact("capture"))
    track = TrackArtifact.load(tiny.artifact("track"))
    assert art.takes == {t: int(track.take(t).tracked.sum()) for t in session.takes}
    for take in session.takes:
        labels = art.labels(take)
        assert labels.labels.shape[0] == session.takes[take] and labels.textured.all()
        cams = labels.labels[labels.labels >= 0]
        assert cams.max() < len(session.cameras) and len(np.unique(cams)) >= 3  # patches from several cameras
        assert art.texture(take, 0).shape == (art.size, art.size, 3)
    # the temporal term keeps the labels still; levelling closes the seams
    assert m["label_change_frac"] < 0.02
    assert m["seam_err"] < 0.5 * m["seam_err_before"]
    # measured 31.2 dB on tiny; the baselines are scored on the same frames
    assert m["heldout_psnr_db"] > 27
    assert abs(m["heldout_psnr_db"] - m["heldout_psnr_argmin_db"]) < 3
    # blinks are in the texture where the truth has them: the eyes' texels darken as the lids close
    assert m["eye_closure_corr"] < -0.5 and m["eye_shut_vs_open"] < 0.95
    assert m["energy"] == pytest.approx(m["energy_data"] + m["energy_smoothness"] + m["energy_temporal"], rel=1e-9)


def test_texture_report_shows_the_solve(tiny):
    blocks = json.loads((tiny.artifact("texture") / "report" / "report.json").read_text())["blocks"]
    images = {b["file"] for b in blocks if b["kind"] == "image"}
    assert {"strip.png", "solve.png", "heldout.png"} <= images
    for name in images:
        assert (tiny.artifact("texture") / "report" / name).stat().st_size > 10_000  # drawn, not blank
