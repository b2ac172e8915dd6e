"""The shared trainer (determinism, resume, divergence, early stopping) and the vae's networks and normalisation.

Every run here uses one torch thread: on a busy 2-core machine two OpenMP threads can be many times slower.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.optim import Optimizer

from stages.learning.trainer import CHECKPOINT, TrainConfig, train
from stages.vae.model import FaceVAE, Normalisation, PatchDiscriminator, VAEConfig, VAETask, vae_losses


def smooth_textures(n: int, size: int, seed: int) -> np.ndarray:
    """(n, size, size, 3) in [0, 1]: 4 x 4 random colours, bicubically enlarged."""
    g = torch.Generator().manual_seed(seed)
    t = F.interpolate(torch.rand(n, 3, 4, 4, generator=g), size=size, mode="bicubic", align_corners=False)
    return t.clamp(0, 1).permute(0, 2, 3, 1).numpy()


def states(models: dict[str, nn.Module]) -> dict[str, dict[str, Tensor]]:
    return {name: {k: v.detach().clone() for k, v in m.state_dict().items()} for name, m in models.items()}


def assert_same(a: dict[str, dict[str, Tensor]], b: dict[str, dict[str, Tensor]]) -> None:
    assert a.keys() == b.keys()
    for name in a:
        assert a[name].keys() == b[name].keys()
        for k in a[name]:
            assert torch.equal(a[name][k], b[name][k]), f"{name}.{k} differs"


def losses_only(history: list[dict]) -> list[dict]:
    return [{k: v for k, v in h.items() if k != "seconds"} for h in history]


class Line:
    """A toy task: y = w . x, fitted by SGD; `nan_at` makes the training loss (and weights) NaN from that step."""

    def __init__(self, nan_at: int | None = None) -> None:
        self.nan_at, self.steps = nan_at, 0

    def models(self) -> dict[str, nn.Module]:
        return {"line": nn.Linear(4, 1, bias=False)}

    def optimisers(self, models: dict[str, nn.Module], lr: float) -> dict[str, Optimizer]:
        return {"line": torch.optim.SGD(models["line"].parameters(), lr=lr)}

    def train_step(self, models, optimisers, batch) -> dict[str, float]:
        self.steps += 1
        x, y = batch
        loss = (models["line"](x) - y).pow(2).mean()
        optimisers["line"].zero_grad()
        loss.backward()
        optimisers["line"].step()
        if self.nan_at is not None and self.steps >= self.nan_at:
            with torch.no_grad():
                models["line"].weight.fill_(math.nan)
            return {"total": math.nan}
        return {"total": float(loss.detach())}

    def validation_loss(self, models, batch) -> dict[str, float]:
        x, y = batch
        return {"total": float((models["line"](x) - y).pow(2).mean())}


def line_data(sign: float, n: int = 32) -> tuple[Tensor, Tensor]:
    x = torch.randn(n, 4, generator=torch.Generator().manual_seed(5))
    return x, sign * x @ torch.tensor([[1.0], [2.0], [-1.0], [0.5]])


def test_face_vae_overfits_eight_smooth_textures(tmp_path: Path):
    textures = smooth_textures(8, 32, seed=1)
    weights = np.random.default_rng(1).normal(size=(8, 15)).astype(np.float32)
    norm = Normalisation.fit(textures, weights)
    tex, w = norm.apply(textures, weights)
    config = VAEConfig(size=32, latent=32, width=16, adversarial=False)
    lines: list[str] = []
    result = train(VAETask(config), (tex, w), None, TrainConfig(epochs=200, batch_size=8, learning_rate=3e-3, patience=200,
                   checkpoint_every=200, threads=1, seed=1), tmp_path, log=lines.append)
    assert result.stopped == "max_epochs" and result.epochs_run == 200 and len(lines) == 200
    assert lines[-1].startswith("epoch 200/200: train total ") and "l1 " in lines[-1]
    with torch.no_grad():
        out = result.models["vae"](tex, w, sample=False)
    rec_tex, rec_w = norm.invert(out["texture"], out["weights"])
    psnr = 10 * np.log10(1 / np.mean((rec_tex - textures) ** 2))
    assert psnr > 30, f"reconstruction PSNR {psnr:.1f} dB"
    assert np.mean((rec_w - weights) ** 2) < 0.01  # the weights have unit variance
    first, last = result.history[0]["val"], result.history[result.best_epoch - 1]["val"]
    assert last["l1"] < 0.2 * first["l1"] and last["geometry"] < 0.02 * first["geometry"]


def _tiny_vae_run(folder: Path, interrupt_at: int | None = None):
    textures = smooth_textures(16, 16, seed=2)
    weights = np.random.default_rng(2).normal(size=(16, 15)).astype(np.float32)
    norm = Normalisation.fit(textures[:12], weights[:12])
    tex, w = norm.apply(textures, weights)
    task = VAETask(VAEConfig(size=16, latent=8, width=8, adversarial=True))  # sampling and two optimisers
    config = TrainConfig(epochs=6, batch_size=5, learning_rate=2e-3, patience=6, checkpoint_every=2, threads=1, seed=3)

    def progress(epoch: int, epochs: int, losses: dict[str, float]) -> None:
        assert epochs == 6 and "train_discriminator" in losses and "val_total" in losses
        if epoch == interrupt_at:
            raise KeyboardInterrupt

    return train(task, (tex[:12], w[:12]), (tex[12:], w[12:]), config, folder, progress=progress)


def test_resumed_and_repeated_runs_end_with_identical_weights(tmp_path: Path):
    a = _tiny_vae_run(tmp_path / "a")
    b = _tiny_vae_run(tmp_path / "b")
    assert a.stopped == "max_epochs" and a.epochs_run == 6 and a.resumed_from == 0
    assert_same(states(a.models), states(b.models))
    assert losses_only(a.history) == losses_only(b.history)

    with pytest.raises(KeyboardInterrupt):
        _tiny_vae_run(tmp_path / "c", interrupt_at=3)
    assert torch.load(tmp_path / "c" / CHECKPOINT, weights_only=True)["epoch"] == 2  # epoch 3 is lost and redone
    c = _tiny_vae_run(tmp_path / "c")
    assert c.resumed_from == 2 and c.epochs_run == 6 and c.best_epoch == a.best_epoch
    assert_same(states(a.models), states(c.models))
    assert losses_only(a.history) == losses_only(c.history)

    done = _tiny_vae_run(tmp_path / "c")  # a finished run's checkpoint: nothing to train
    assert done.resumed_from == 6 and done.stopped == "max_epochs" and done.seconds < 5
    assert_same(states(a.models), states(done.models))


def test_divergence_stops_and_keeps_the_last_good_weights(tmp_path: Path):
    x, y = line_data(1.0)
    config = TrainConfig(epochs=10, batch_size=32, learning_rate=0.05, checkpoint_every=1, threads=1)
    lines: list[str] = []
    result = train(Line(nan_at=3), (x, y), (x, y), config, tmp_path / "nan", log=lines.append)  # one batch an epoch
    assert result.stopped == "diverged" and result.epochs_run == 2 and result.best_epoch == 2
    assert "diverged" in lines[-1] and "epoch 3/10" in lines[-1]
    weight = result.models["line"].weight
    assert torch.isfinite(weight).all()
    two = train(Line(), (x, y), (x, y), TrainConfig(epochs=2, batch_size=32, learning_rate=0.05, threads=1), tmp_path / "two")
    assert torch.equal(weight, two.models["line"].weight)
    ck = torch.load(tmp_path / "nan" / CHECKPOINT, weights_only=True)
    assert ck["epoch"] == 2 and ck["stopped"] is None and torch.isfinite(ck["models"]["line"]["weight"]).all()


def test_early_stopping_on_a_rising_validation_loss(tmp_path: Path):
    x, y = line_data(1.0)
    _, y_val = line_data(-1.0)  # the opposite line: the better the fit, the worse the validation
    cfg = {"epochs": 50, "batch_size": 8, "learning_rate": 0.02, "patience": 3, "threads": 1}
    rising = train(Line(), (x, y), (x, y_val), TrainConfig(**cfg), tmp_path / "rising")
    assert rising.stopped == "early_stopping" and rising.best_epoch == 1 and rising.epochs_run == 4
    vals = [h["val"]["total"] for h in rising.history]
    assert vals == sorted(vals) and vals[-1] > 1.1 * vals[0]
    one = train(Line(), (x, y), (x, y_val), TrainConfig(**{**cfg, "epochs": 1}), tmp_path / "one")
    assert torch.equal(rising.models["line"].weight, one.models["line"].weight)  # the best epoch's weights

    flat = train(Line(), (x, y), (x, y_val), TrainConfig(**{**cfg, "learning_rate": 0.0}), tmp_path / "flat")
    assert flat.stopped == "converged" and flat.best_epoch == 1 and flat.epochs_run == 4


@pytest.mark.parametrize("size", [64, 128])
def test_vae_shapes(size: int):
    config = VAEConfig(size=size)
    vae, disc = FaceVAE(config), PatchDiscriminator(config)
    tex, w = torch.randn(2, 3, size, size), torch.randn(2, 15)
    mu, logvar = vae.encode(tex, w)
    assert mu.shape == logvar.shape == (2, 128)
    tex1, w1 = vae.decode(mu[:1])
    assert tex1.shape == (1, 3, size, size) and w1.shape == (1, 15)
    out = vae(tex, w)
    assert out["texture"].shape == tex.shape and out["weights"].shape == w.shape
    assert disc(tex).shape == (2, 1, size // 8, size // 8)
    losses = vae_losses(config, tex, w, out, disc)
    assert set(losses) == {"l1", "geometry", "kl", "adversarial", "total"} and all(torch.isfinite(v) for v in losses.values())
    assert float(vae_losses(VAEConfig(size=size, adversarial=False), tex, w, out, disc)["adversarial"]) == 0.0


def test_vae_config_rejects_sizes_that_are_not_powers_of_two():
    with pytest.raises(ValueError, match="power of two"):
        VAEConfig(size=48)
    with pytest.raises(ValueError, match="power of two"):
        VAEConfig(size=8)
    assert FaceVAE(VAEConfig(size=16, latent=4, width=4)).decode(torch.zeros(1, 4))[0].shape == (1, 3, 16, 16)


def test_normalisation_round_trip_and_dict():
    rng = np.random.default_rng(4)
    textures = (rng.random((5, 16, 16, 3)) * [0.5, 1.0, 2.0] + [0.1, 0.2, 0.3]).astype(np.float32)
    weights = rng.normal(3.0, 2.0, size=(5, 15)).astype(np.float32)
    weights[:, -1] = 7.0  # an unused component: constant
    norm = Normalisation.fit(textures, weights)
    tex, w = norm.apply(textures, weights)
    assert tex.shape == (5, 3, 16, 16) and tex.dtype == torch.float32 and w.shape == (5, 15)
    assert np.allclose(tex.mean(dim=(0, 2, 3)), 0, atol=1e-5)
    assert np.allclose(tex.std(dim=(0, 2, 3), unbiased=False), 1, atol=1e-4)
    assert np.allclose(w[:, :-1].std(dim=0, unbiased=False), 1, atol=1e-4) and torch.equal(w[:, -1], torch.zeros(5))
    back_tex, back_w = norm.invert(tex, w)
    assert back_tex.shape == textures.shape and back_w.shape == weights.shape
    assert np.allclose(back_tex, textures, atol=1e-5) and np.allclose(back_w, weights, atol=1e-5)
    again = Normalisation.from_dict(json.loads(json.dumps(norm.to_dict())))
    assert again == norm
    assert np.array_equal(again.invert_texture(tex.numpy()), back_tex)
