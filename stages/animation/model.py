"""The auto-regressive animation network (the paper's Fig. 4) and its training Task: torch only, no file I/O.

(z_t, tau_t) -> linear lift -> residual block 1 -> + [embedding(label_t), embedding(next_t)] -> residual block 2
-> head A: (z_{t+1}, tau_{t+1}) -> + linear(style) -> residual block 3 -> head B: head A's output + a residual.
Each head predicts the next latent itself and the next time-stamp as tau_t + softplus(increment), so time never
stands still; head B adds its residual to head A's output before that.
Both heads are trained on the same targets, so the label path alone (head A) already predicts a plausible next
frame and the style only adds to it. With context "current" the next label's embedding is left out: the
ablation of the paper's Fig. 7, which shows what coarticulation context buys.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn
from torch.optim import Optimizer


@dataclass
class AnimationConfig:
    latent: int  # L, the vae's latent size
    labels: int  # label ids the network is built for
    styles: int  # learned style vectors: one per training sequence
    feature: int = 64
    label_embedding: int = 32
    style_dim: int = 2
    style_weight: float = 0.01
    timestamp_weight: float = 1.0
    context: Literal["next", "current"] = "next"
    input_noise: float = 0.0  # std of Gaussian noise on the input latent in training (robustness to its own errors)

    def __post_init__(self) -> None:
        for name in ("latent", "labels", "styles", "feature", "label_embedding", "style_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"animation {name} must be >= 1, not {getattr(self, name)}")
        if self.context not in ("next", "current"):
            raise ValueError(f"animation context must be 'next' or 'current', not {self.context!r}")


class ResidualBlock(nn.Module):
    """Two fully connected layers (linear, batch-norm, leaky-ReLU 0.01) whose output is added to the input."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.layers = nn.Sequential(nn.Linear(width, width), nn.BatchNorm1d(width), nn.LeakyReLU(0.01),
                                    nn.Linear(width, width), nn.BatchNorm1d(width), nn.LeakyReLU(0.01))

    def forward(self, x: Tensor) -> Tensor:
        return x + self.layers(x)


class AnimationNet(nn.Module):
    def __init__(self, config: AnimationConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.lift = nn.Linear(c.latent + 1, c.feature)
        self.block1 = ResidualBlock(c.feature)
        self.current = nn.Embedding(c.labels, c.label_embedding)
        self.next = nn.Embedding(c.labels, c.label_embedding) if c.context == "next" else None
        # the paper's sizes (32 + 32 = 64) add the two embeddings to the feature as they are
        same = 2 * c.label_embedding == c.feature
        self.labels_in = nn.Identity() if same else nn.Linear(2 * c.label_embedding, c.feature)
        self.block2 = ResidualBlock(c.feature)
        self.head_a = nn.Linear(c.feature, c.latent + 1)
        self.styles = nn.Embedding(c.styles, c.style_dim)
        nn.init.zeros_(self.styles.weight)  # every style starts at the prior's mean; the data move them
        self.style_in = nn.Linear(c.style_dim, c.feature)
        self.block3 = ResidualBlock(c.feature)
        self.head_b = nn.Linear(c.feature, c.latent + 1)

    def style_vectors(self, style_id: Tensor) -> Tensor:
        """(B,) style ids to (B, style_dim); id -1 (a sequence not trained on, or none chosen) is the zero style."""
        known = style_id >= 0
        vectors = self.styles(style_id.clamp(min=0))
        return vectors * known[:, None].to(vectors.dtype)

    def forward(self, z: Tensor, timestamp: Tensor, label: Tensor, next_label: Tensor,
                style: Tensor) -> tuple[Tensor, Tensor]:
        """z (B, L), timestamp (B,), label and next_label (B,) ids, style (B, style_dim) vectors. Returns head A's
        and head B's predictions, each (B, L + 1): the next normalised latent and, last, the next time-stamp."""
        h = self.block1(self.lift(torch.cat([z, timestamp[:, None]], dim=1)))
        nxt = self.next(next_label) if self.next is not None else torch.zeros_like(self.current(label))
        h = self.block2(h + self.labels_in(torch.cat([self.current(label), nxt], dim=1)))
        raw_a = self.head_a(h)
        raw_b = raw_a + self.head_b(self.block3(h + self.style_in(style)))
        return self._next(raw_a, timestamp), self._next(raw_b, timestamp)

    @staticmethod
    def _next(raw: Tensor, timestamp: Tensor) -> Tensor:
        """A head's output as the next frame: the latent itself, the time-stamp as the current one plus a positive
        increment (softplus): time only moves on, so decoding never stalls inside a label."""
        return torch.cat([raw[:, :-1], timestamp[:, None] + nn.functional.softplus(raw[:, -1:])], dim=1)


def losses(config: AnimationConfig, net: AnimationNet, batch: tuple[Tensor, ...]) -> dict[str, Tensor]:
    """Squared errors of both heads over a batch of training windows (data.Steps): the network run through each
    window's K steps from its first latent (noised in training), fed head B's latent after each step, as decoding
    does, with the gradient through the chain. The "_1" figures are the first step's alone: the one-step error."""
    z, ts, label, nxt, style_id, target_z, target_ts = batch
    if net.training and config.input_noise > 0:
        z = z + config.input_noise * torch.randn_like(z)
    style = net.style_vectors(style_id)
    out: dict[str, Tensor] = {}
    total = torch.zeros((), device=z.device)
    sums = {f"{q}_{name}": torch.zeros((), device=z.device) for q in ("z", "t") for name in ("a", "b")}
    window = ts.shape[1]
    for k in range(window):
        a, b = net(z, ts[:, k], label[:, k], nxt[:, k], style)
        for name, pred in (("a", a), ("b", b)):
            z_mse = ((pred[:, :-1] - target_z[:, k]) ** 2).mean()
            t_mse = ((pred[:, -1] - target_ts[:, k]) ** 2).mean()
            total = total + (z_mse + config.timestamp_weight * t_mse) / window
            sums[f"z_{name}"] = sums[f"z_{name}"] + z_mse.detach() / window
            sums[f"t_{name}"] = sums[f"t_{name}"] + t_mse.detach() / window
            if k == 0:
                out[f"z_rmse_{name}_1"] = z_mse.detach().sqrt()
        z = b[:, :-1]
    for name in ("a", "b"):
        out[f"z_rmse_{name}"], out[f"t_rmse_{name}"] = sums[f"z_{name}"].sqrt(), sums[f"t_{name}"].sqrt()
    out["style"] = (style**2).sum(dim=1).mean()
    out["total"] = total + config.style_weight * out["style"]
    return out


class AnimationTask:
    """The network as a trainer Task (stages.learning.trainer): batches are Steps' arrays (data.Steps.arrays) as
    tensors."""

    def __init__(self, config: AnimationConfig) -> None:
        self.config = config

    def models(self) -> dict[str, nn.Module]:
        return {"animation": AnimationNet(self.config)}

    def optimisers(self, models: dict[str, nn.Module], lr: float) -> dict[str, Optimizer]:
        return {"animation": torch.optim.Adam(models["animation"].parameters(), lr=lr)}

    def train_step(self, models: dict[str, nn.Module], optimisers: dict[str, Optimizer],
                   batch: tuple[Tensor, ...]) -> dict[str, float]:
        out = losses(self.config, models["animation"], batch)
        optimisers["animation"].zero_grad(set_to_none=True)
        out["total"].backward()
        optimisers["animation"].step()
        return {k: float(v.detach()) for k, v in out.items()}

    @torch.no_grad()
    def validation_loss(self, models: dict[str, nn.Module], batch: tuple[Tensor, ...]) -> dict[str, float]:
        """Test sequences have no style of their own (id -1: the zero style), as in use."""
        return {k: float(v) for k, v in losses(self.config, models["animation"], batch).items()}
