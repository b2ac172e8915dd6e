"""The texture-space crop and the roi stage's training set on the tiny preset."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stages.roi.crop import crop, roi_pixels


def test_crop_cuts_the_rectangle_with_v_up():
    size = 64
    rows, cols = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    texture = np.stack([cols / size, 1 - rows / size, np.zeros((size, size))], axis=-1).astype(np.float32)  # (u, v, 0)
    roi = (0.25, 0.5, 0.75, 1.0)  # the upper half in v: the texture's top rows
    assert roi_pixels(roi, size) == (0, 32, 16, 48)
    out = crop(texture, roi, 16)
    assert out.shape == (16, 16, 3)
    assert out[..., 0].min() >= 0.25 - 1e-6 and out[..., 0].max() <= 0.75
    assert out[..., 1].min() >= 0.5 and out[..., 1].max() <= 1.0 + 1e-6
    assert out[0, 0, 1] > out[-1, 0, 1]  # row 0 is the top: v falls down the rows


def test_crop_refuses_bad_input():
    texture = np.zeros((32, 32, 3), np.float32)
    with pytest.raises(ValueError, match="not inside the texture"):
        crop(texture, (0.5, 0.2, 1.2, 0.8), 16)
    with pytest.raises(ValueError, match="square RGB"):
        crop(np.zeros((32, 16, 3), np.float32), (0.1, 0.1, 0.9, 0.9), 16)
    bad = texture.copy()
    bad[3, 4, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        crop(bad, (0.1, 0.1, 0.9, 0.9), 16)
    with pytest.raises(ValueError, match="fewer than 2x2"):
        crop(texture, (0.5, 0.5, 0.51, 0.51), 16)


def test_tiny_preset_roi_training_set(tiny):
    from stages.roi.artifact import RoiDataset
    from stages.texture.artifact import TextureArtifact
    from stages.track.artifact import TrackArtifact

    data = RoiDataset.load(tiny.artifact("roi"))
    textures = TextureArtifact.load(tiny.artifact("texture"))
    track = TrackArtifact.load(tiny.artifact("track"))
    assert len(data.textures) == sum(textures.takes.values())
    assert data.textures.shape[1:] == (data.size, data.size, 3) and data.textures.dtype == np.uint8
    for i in (0, len(data.textures) // 2, len(data.textures) - 1):
        assert np.allclose(data.weights[i], track.take(str(data.take[i])).b[data.frame[i]], atol=1e-6)
    # the crop is the face's lower half: lips are redder than the skin around them somewhere in every crop
    red = data.textures_float()[..., 0] / np.maximum(data.textures_float()[..., 1], 1e-3)
    assert (red.reshape(len(red), -1).max(axis=1) > 1.6).all()
    assert json.loads((tiny.artifact("roi") / "manifest.json").read_text())["metrics"]["frames"] == len(data.textures)
