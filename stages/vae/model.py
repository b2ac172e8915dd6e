"""The vae's networks and losses (the paper's Fig. 3): torch only, no file I/O.

A convolutional encoder reads the face's ROI texture; a fully connected bottleneck joins its features with
the frame's K PCA weights into one latent mean and log-variance; a convolutional decoder and an MLP rebuild
texture and weights from a latent vector. A PatchGAN-style discriminator, trained alongside, keeps the
decoded textures sharp where an L1 loss alone would blur them.

Everything here works in the normalised space (per-channel texture, per-component weights: `Normalisation`,
fitted and applied by the stage, stored in its artifact). The adversarial loss is LSGAN's (least squares:
real -> 1, fake -> 0): its gradients neither vanish nor explode when the discriminator wins, which matters
with a discriminator this small and a weight this low.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn
from torch.optim import Optimizer

GEOMETRY_HIDDEN = 256  # width of the MLPs that read and write the PCA weights
LOGVAR_RANGE = (-20.0, 10.0)  # clamp: exp() of an untrained head's output can overflow float32


@dataclass
class VAEConfig:
    size: int = 64  # ROI texture side (square), a power of two >= 16
    channels: int = 3
    components: int = 15  # PCA weights
    latent: int = 128
    width: int = 32  # channels of the first conv layer; doubles per downsampling, capped at 8*width
    l1_weight: float = 1.0
    adversarial_weight: float = 0.05
    geometry_weight: float = 1.0
    kl_weight: float = 1e-4
    adversarial: bool = True

    def __post_init__(self) -> None:
        if self.size < 16 or self.size & (self.size - 1):
            raise ValueError(f"vae size {self.size} must be a power of two >= 16")
        for name in ("channels", "components", "latent", "width"):
            if getattr(self, name) < 1:
                raise ValueError(f"vae {name} must be >= 1, not {getattr(self, name)}")

    @property
    def levels(self) -> int:
        """Stride-2 convolutions from size x size down to the 4 x 4 feature map."""
        return int(math.log2(self.size)) - 2

    def level_channels(self, level: int) -> int:
        return min(self.width * 2**level, 8 * self.width)


def _act() -> nn.Module:
    return nn.LeakyReLU(0.2)


class FaceVAE(nn.Module):
    """Texture (B, C, S, S) and PCA weights (B, K), both normalised, to one latent vector (B, L) and back."""

    def __init__(self, config: VAEConfig) -> None:
        super().__init__()
        self.config = config
        c, n = config, config.levels
        top = c.level_channels(n)
        down: list[nn.Module] = [nn.Conv2d(c.channels, c.level_channels(0), 3, padding=1), _act()]
        for i in range(n):
            down += [nn.Conv2d(c.level_channels(i), c.level_channels(i + 1), 4, stride=2, padding=1), _act()]
        self.texture_encoder = nn.Sequential(*down, nn.Flatten())
        self.geometry_encoder = nn.Sequential(nn.Linear(c.components, GEOMETRY_HIDDEN), _act())
        # the bottleneck: one hidden layer so texture and geometry mix before the two heads
        self.joint = nn.Sequential(nn.Linear(top * 16 + GEOMETRY_HIDDEN, c.latent), _act())
        self.mu = nn.Linear(c.latent, c.latent)
        self.logvar = nn.Linear(c.latent, c.latent)

        self.texture_fc = nn.Sequential(nn.Linear(c.latent, top * 16), _act())
        up: list[nn.Module] = []
        for i in reversed(range(n)):
            up += [nn.ConvTranspose2d(c.level_channels(i + 1), c.level_channels(i), 4, stride=2, padding=1), _act()]
        # no output activation: the normalised texture is unbounded
        self.texture_decoder = nn.Sequential(*up, nn.Conv2d(c.level_channels(0), c.channels, 3, padding=1))
        self.geometry_decoder = nn.Sequential(
            nn.Linear(c.latent, GEOMETRY_HIDDEN), _act(), nn.Linear(GEOMETRY_HIDDEN, GEOMETRY_HIDDEN), _act(),
            nn.Linear(GEOMETRY_HIDDEN, c.components))

    def encode(self, texture: Tensor, weights: Tensor) -> tuple[Tensor, Tensor]:
        """(mu (B, L), logvar (B, L)) of the posterior."""
        h = torch.cat([self.texture_encoder(texture), self.geometry_encoder(weights)], dim=1)
        h = self.joint(h)
        return self.mu(h), self.logvar(h).clamp(*LOGVAR_RANGE)

    def decode(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """(texture (B, C, S, S), weights (B, K)), normalised."""
        top = self.config.level_channels(self.config.levels)
        h = self.texture_fc(z).view(-1, top, 4, 4)
        return self.texture_decoder(h), self.geometry_decoder(z)

    def forward(self, texture: Tensor, weights: Tensor, sample: bool = True) -> dict[str, Tensor]:
        """Reconstruction through z = mu + sigma * eps (sample=True, eps from torch's global generator) or z = mu."""
        mu, logvar = self.encode(texture, weights)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if sample else mu
        tex, w = self.decode(z)
        return {"texture": tex, "weights": w, "mu": mu, "logvar": logvar}


class PatchDiscriminator(nn.Module):
    """PatchGAN: a score per overlapping patch (receptive field 38 px at 3 levels) rather than one per image,
    so it judges texture detail, not layout. Unbounded scores (LSGAN: real -> 1, fake -> 0)."""

    def __init__(self, config: VAEConfig, layers: int = 3) -> None:
        super().__init__()
        layers = max(1, min(layers, config.levels))  # a 16 px texture takes 2 stride-2 levels, not 3
        mods: list[nn.Module] = []
        ch_in = config.channels
        for i in range(layers):
            ch = config.level_channels(i)
            mods += [nn.Conv2d(ch_in, ch, 4, stride=2, padding=1), _act()]
            ch_in = ch
        mods.append(nn.Conv2d(ch_in, 1, 3, padding=1))
        self.net = nn.Sequential(*mods)

    def forward(self, texture: Tensor) -> Tensor:
        """(B, 1, S / 2**layers, S / 2**layers) scores."""
        return self.net(texture)


def kl_divergence(mu: Tensor, logvar: Tensor) -> Tensor:
    """KL(q(z|x) || N(0, I)), summed over the latent dimensions and averaged over the batch."""
    return (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(dim=1).mean()


def vae_losses(config: VAEConfig, batch_texture: Tensor, batch_weights: Tensor, out: dict[str, Tensor],
               discriminator: nn.Module | None) -> dict[str, Tensor]:
    """The generator's losses: "l1" (texture, per pixel), "geometry" (MSE of the weights), "kl", "adversarial"
    (generator side, LSGAN: mean((D(fake) - 1)^2); zero when config.adversarial is off or no discriminator is
    given) and the weighted "total"."""
    l1 = (out["texture"] - batch_texture).abs().mean()
    geometry = (out["weights"] - batch_weights).pow(2).mean()
    kl = kl_divergence(out["mu"], out["logvar"])
    if config.adversarial and discriminator is not None:
        adversarial = (discriminator(out["texture"]) - 1).pow(2).mean()
    else:
        adversarial = torch.zeros((), device=l1.device)
    total = (config.l1_weight * l1 + config.geometry_weight * geometry + config.kl_weight * kl
             + config.adversarial_weight * adversarial)
    return {"l1": l1, "geometry": geometry, "kl": kl, "adversarial": adversarial, "total": total}


def discriminator_loss(discriminator: nn.Module, real: Tensor, fake: Tensor) -> Tensor:
    """LSGAN's discriminator side: 0.5 * (mean((D(real) - 1)^2) + mean(D(fake)^2)); fake is detached here."""
    return 0.5 * ((discriminator(real) - 1).pow(2).mean() + discriminator(fake.detach()).pow(2).mean())


class VAETask:
    """The vae as a trainer Task (stages.learning.trainer): batches are (texture, weights), normalised."""

    def __init__(self, config: VAEConfig, betas: tuple[float, float] = (0.9, 0.999)) -> None:
        self.config = config
        # Adam's defaults: GAN practice's beta1 = 0.5 fitted worse here (32 vs 36 dB on the overfit test), the
        # discriminator's weight being small
        self.betas = betas

    def models(self) -> dict[str, nn.Module]:
        out: dict[str, nn.Module] = {"vae": FaceVAE(self.config)}
        if self.config.adversarial:
            out["discriminator"] = PatchDiscriminator(self.config)
        return out

    def optimisers(self, models: dict[str, nn.Module], lr: float) -> dict[str, Optimizer]:
        return {name: torch.optim.Adam(m.parameters(), lr=lr, betas=self.betas) for name, m in models.items()}

    def train_step(self, models: dict[str, nn.Module], optimisers: dict[str, Optimizer],
                   batch: tuple[Tensor, ...]) -> dict[str, float]:
        texture, weights = batch
        vae, disc = models["vae"], models.get("discriminator")
        out = vae(texture, weights, sample=True)
        if disc is not None:
            disc.requires_grad_(False)  # the generator step needs gradients through D, not of D
        losses = vae_losses(self.config, texture, weights, out, disc)
        optimisers["vae"].zero_grad(set_to_none=True)
        losses["total"].backward()
        optimisers["vae"].step()
        result = {k: float(v.detach()) for k, v in losses.items()}
        if disc is not None:
            disc.requires_grad_(True)
            d_loss = discriminator_loss(disc, texture, out["texture"])
            optimisers["discriminator"].zero_grad(set_to_none=True)
            d_loss.backward()
            optimisers["discriminator"].step()
            result["discriminator"] = float(d_loss.detach())
        return result

    @torch.no_grad()
    def validation_loss(self, models: dict[str, nn.Module], batch: tuple[Tensor, ...]) -> dict[str, float]:
        """Deterministic (z = mu), and without the adversarial term in "total": that term is the discriminator's
        current opinion, which moves with it, so early stopping would chase it."""
        texture, weights = batch
        out = models["vae"](texture, weights, sample=False)
        losses = vae_losses(self.config, texture, weights, out, None)
        return {k: float(v) for k, v in losses.items() if k != "adversarial"}


@dataclass
class Normalisation:
    """Per-channel texture and per-component weight mean/std: the vae's inputs and outputs live in this space."""

    texture_mean: list[float]  # (C,)
    texture_std: list[float]
    weights_mean: list[float]  # (K,)
    weights_std: list[float]

    @classmethod
    def fit(cls, textures: np.ndarray, weights: np.ndarray, floor: float = 1e-4) -> Normalisation:
        """textures (N, S, S, C) float, weights (N, K); a std below `floor` (a constant channel or an unused
        component) is raised to it so nothing is divided by zero."""
        t = np.asarray(textures, dtype=np.float64).reshape(-1, np.shape(textures)[-1])
        w = np.asarray(weights, dtype=np.float64)
        return cls([float(v) for v in t.mean(0)], [float(max(v, floor)) for v in t.std(0)],
                   [float(v) for v in w.mean(0)], [float(max(v, floor)) for v in w.std(0)])

    def apply_texture(self, textures: np.ndarray) -> Tensor:
        """(N, S, S, C) numpy -> (N, C, S, S) float32 tensor, normalised."""
        t = (np.asarray(textures, dtype=np.float32) - np.float32(self.texture_mean)) / np.float32(self.texture_std)
        return torch.from_numpy(np.ascontiguousarray(t.transpose(0, 3, 1, 2)))

    def apply_weights(self, weights: np.ndarray) -> Tensor:
        """(N, K) numpy -> (N, K) float32 tensor, normalised."""
        w = (np.asarray(weights, dtype=np.float32) - np.float32(self.weights_mean)) / np.float32(self.weights_std)
        return torch.from_numpy(np.ascontiguousarray(w))

    def invert_texture(self, texture: Tensor | np.ndarray) -> np.ndarray:
        """(N, C, S, S) normalised -> (N, S, S, C) float32 numpy."""
        t = _numpy(texture).transpose(0, 2, 3, 1)
        return (t * np.float32(self.texture_std) + np.float32(self.texture_mean)).astype(np.float32)

    def invert_weights(self, weights: Tensor | np.ndarray) -> np.ndarray:
        """(N, K) normalised -> (N, K) float32 numpy."""
        return (_numpy(weights) * np.float32(self.weights_std) + np.float32(self.weights_mean)).astype(np.float32)

    def apply(self, textures: np.ndarray, weights: np.ndarray) -> tuple[Tensor, Tensor]:
        return self.apply_texture(textures), self.apply_weights(weights)

    def invert(self, texture: Tensor | np.ndarray, weights: Tensor | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.invert_texture(texture), self.invert_weights(weights)

    def to_dict(self) -> dict[str, list[float]]:
        return {"texture_mean": list(self.texture_mean), "texture_std": list(self.texture_std),
                "weights_mean": list(self.weights_mean), "weights_std": list(self.weights_std)}

    @classmethod
    def from_dict(cls, data: dict) -> Normalisation:
        return cls(*([float(v) for v in data[k]] for k in ("texture_mean", "texture_std", "weights_mean", "weights_std")))


def _numpy(x: Tensor | np.ndarray) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float32)
