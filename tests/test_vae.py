"""The vae stage on the tiny preset: its artifact, decode() against the recorded figures, the block split."""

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
    assert {"reconstructions.png", "losses.png", "latent.png"} <= {b["file"] for b in blocks if b["kind"] == "image"}
