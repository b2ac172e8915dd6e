"""The vae stage on the tiny preset: its artifact, decode() against the recorded figures, the block split; the
report's paste-back of a decoded texture and the benchmark's speed figures on small synthetic inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stages.vae.split import block_split


def test_block_split_holds_out_whole_blocks_and_refuses_short_takes():
    take = np.array(["a"] * 40 + ["b"] * 12)
    frame = np.concatenate([np.arange(40), np.arange(12)])
    held = block_split(take, frame, 5, 4)
    assert held.tolist() == [(f // 5) % 4 == 2 for f in frame]
    assert held[:40].sum() == 10 and held[40:].sum() == 2  # b's frames 10 and 11 open its third block
    with pytest.raises(ValueError, match="no block is held out"):
        block_split(np.array(["a"] * 8), np.arange(8), 5, 4)


def test_tiny_preset_vae_end_to_end(tiny):
    from stages.roi.artifact import RoiDataset
    from stages.vae.artifact import VAEArtifact
    from stages.vae.scores import psnr_db

    folder = tiny.artifact("vae")
    m = json.loads((folder / "manifest.json").read_text())["metrics"]
    print("tiny vae:", m)
    art = VAEArtifact.load(folder)
    data = RoiDataset.load(tiny.artifact("roi"))
    lat = art.latents
    assert lat.mu.shape == (len(data.textures), art.config.latent) and np.isfinite(lat.mu).all()
    assert (lat.take == data.take).all() and (lat.frame == data.frame).all()
    split = art.index["split"]
    assert lat.heldout.tolist() == block_split(data.take, data.frame, split["block_frames"], split["heldout_every"]).tolist()
    texture, b = art.decode(lat.mu[0])
    assert texture.shape == (data.size, data.size, 3) and b.shape == (data.weights.shape[1],)
    # decode() from the artifact reproduces the stage's held-out figure
    held = np.flatnonzero(lat.heldout)
    textures, _ = art.decode(lat.mu[held])
    assert float(psnr_db(textures, data.textures_float()[held]).mean()) == pytest.approx(m["psnr_test_db"], abs=0.05)
    assert m["diverged"] == 0 and m["psnr_test_db"] > 30  # measured 34.7 dB (a 20-epoch run of a small network)
    assert m["epochs"] >= m["best_epoch"] >= 1
    blocks = json.loads((folder / "report" / "report.json").read_text())["blocks"]
    images = {b["file"] for b in blocks if b["kind"] == "image"}
    assert {"reconstructions.png", "losses.png", "latent.png"} <= images
    if "psnr_render_face_db" in m:  # rendered where EGL is (measured 27.2 dB, the own texture 28.5)
        assert "rendered.png" in images and 22 < m["psnr_render_face_db"] <= m["psnr_render_face_own_db"] + 3


def test_paste_back_puts_the_decoded_texture_inside_the_roi_and_feathers_its_edge():
    """The report's paste-back (stages.compositing.paste, synthesis's): inside the ROI the decoded texture, outside
    the frame's texture untouched, a blend of the two at the ROI's edge rising towards the inside."""
    from stages.compositing import feather_mask, paste
    from stages.roi.crop import roi_pixels

    rng = np.random.default_rng(0)
    full = rng.uniform(0, 1, (64, 64, 3)).astype(np.float32)
    roi = (0.25, 0.125, 0.75, 0.625)  # u0, v0, u1, v1 (v up): rows 24..56, columns 16..48 of 64
    row0, row1, col0, col1 = roi_pixels(roi, 64)
    assert (row0, row1, col0, col1) == (24, 56, 16, 48)
    decoded = rng.uniform(0, 1, (row1 - row0, col1 - col0, 3)).astype(np.float32)  # the ROI's size: no resampling
    out = paste(full, decoded, roi)
    assert out.shape == full.shape and out.dtype == np.float32
    outside = np.ones((64, 64), bool)
    outside[row0:row1, col0:col1] = False
    assert np.array_equal(out[outside], full[outside])
    weight = feather_mask(row1 - row0, col1 - col0)
    inner = weight == 1
    assert inner.sum() > 0.5 * inner.size  # most of the ROI is the decoded texture alone
    assert np.allclose(out[row0:row1, col0:col1][inner], decoded[inner], atol=1e-6)
    edge = out[row0:row1, col0:col1][~inner]
    lo, hi = np.minimum(full[row0:row1, col0:col1], decoded)[~inner], np.maximum(full[row0:row1, col0:col1], decoded)[~inner]
    assert (edge >= lo - 1e-6).all() and (edge <= hi + 1e-6).all()  # a blend of the two
    assert 0 < weight[0, 0] < weight[1, 1] < weight[3, 3] < 1 == weight[16, 16]  # rising from the corner inwards
    # a flat texture of another size is resized into the ROI: exactly it inside, 0.2 outside, between at the edge
    flat = paste(np.full((64, 64, 3), 0.2, np.float32), np.full((8, 8, 3), 0.8, np.float32), roi)
    assert np.allclose(flat[row0:row1, col0:col1][inner], 0.8) and np.allclose(flat[outside], 0.2)
    assert ((flat[row0, col0:col1] > 0.2) & (flat[row0, col0:col1] < 0.8)).all()


def test_report_picks_crops_and_scores_the_rendered_frames():
    from stages.vae.report import face_crop, rendered_picks
    from stages.vae.scores import masked_psnr_db

    heldout = np.zeros(40, bool)
    heldout[10:15] = heldout[30:35] = True
    picks = rendered_picks(heldout, 3)
    assert heldout[picks].all() and len(picks) == 3 and picks[0] == 10 and picks[-1] == 34
    assert rendered_picks(heldout, 0).size == 0 and len(rendered_picks(heldout, 50)) == 10
    mask = np.zeros((100, 80), bool)
    mask[20:40, 10:30] = True
    rows, cols = face_crop(mask, margin=0.5)
    assert (rows.start, rows.stop, cols.start, cols.stop) == (10, 50, 0, 40)
    a, b = np.zeros((100, 80, 3)), np.zeros((100, 80, 3))
    b[mask] = 0.1  # an error of 0.1 over the mask: 20 dB there, whatever lies outside
    b[~mask] = 1.0
    assert masked_psnr_db(a, b, mask) == pytest.approx(20.0)
    assert np.isnan(masked_psnr_db(a, b, np.zeros_like(mask)))


def test_report_says_so_where_no_egl_context_can_be_made(tmp_path, monkeypatch):
    import logging
    import types

    import stages.compositing
    from pipeline.context import Report
    from stages.vae.params import VAEParams
    from stages.vae.report import write_rendered

    def no_egl():
        raise RuntimeError("eglGetDisplay failed")

    monkeypatch.setattr(stages.compositing, "unlit_renderer", no_egl)
    ctx = types.SimpleNamespace(report=Report(tmp_path), log=logging.getLogger("test"), metrics={}, inputs={},
                                out_dir=tmp_path)
    write_rendered(ctx, np.array([False, True, True]), VAEParams())
    [block] = ctx.report.blocks
    assert block["kind"] == "text" and "Not rendered" in block["text"] and "eglGetDisplay failed" in block["text"]
    assert "psnr_render_face_db" not in ctx.metrics


def test_bench_speed_gives_frames_per_second_and_milliseconds_of_a_small_model():
    from stages.vae.bench import speed_results
    from stages.vae.model import VAEConfig

    config = VAEConfig(size=16, latent=4, width=4)
    train, decode = speed_results("toy", config, batch_size=2, steps=1, threads=1, target="<= 5 ms", repeats=2)
    assert train["name"] == "vae.train_fps.toy" and train["unit"] == "frames/s"
    assert decode["name"] == "vae.decode_ms.toy" and decode["unit"] == "ms" and decode["target"] == "<= 5 ms"
    for r in (train, decode):
        assert np.isfinite(r["value"]) and r["value"] > 0
        assert r["details"]["size"] == 16 and r["details"]["latent"] == 4
    assert decode["details"]["batch"] == 1 and train["details"]["batch"] == 2
