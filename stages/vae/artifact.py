"""The vae artifact, read with VAEArtifact: the network, its config and normalisation, and every frame's latent.

    vae.json      {config (VAEConfig), normalisation, split {block_frames, heldout_every}, history, best_epoch, stopped}
    model.pt      the FaceVAE's state_dict (the discriminator is a training aid and is not kept)
    latents.npz   mu (N, L), logvar (N, L), take (N,), frame (N,), heldout (N,) bool: the animation's training data
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

INDEX = "vae.json"


@dataclass(frozen=True)
class Latents:
    mu: np.ndarray
    logvar: np.ndarray
    take: np.ndarray
    frame: np.ndarray
    heldout: np.ndarray


@dataclass
class VAEArtifact:
    folder: Path
    index: dict = field(repr=False)

    @classmethod
    def load(cls, folder: Path) -> VAEArtifact:
        return cls(folder, json.loads((folder / INDEX).read_text()))

    @cached_property
    def config(self):
        from .model import VAEConfig

        return VAEConfig(**self.index["config"])

    @cached_property
    def normalisation(self):
        from .model import Normalisation

        return Normalisation.from_dict(self.index["normalisation"])

    @cached_property
    def model(self):
        """The FaceVAE in eval mode on the CPU."""
        import torch

        from .model import FaceVAE

        net = FaceVAE(self.config)
        net.load_state_dict(torch.load(self.folder / "model.pt", map_location="cpu", weights_only=True))
        return net.eval()

    @cached_property
    def latents(self) -> Latents:
        with np.load(self.folder / "latents.npz") as d:
            return Latents(d["mu"], d["logvar"], d["take"].astype(str), d["frame"], d["heldout"])

    def decode(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Latents (L,) or (B, L) to the ROI texture(s) (S, S, 3) float32 in [0, 1] and the PCA weights (K,)."""
        import torch

        batch = np.atleast_2d(np.asarray(z, dtype=np.float32))
        with torch.no_grad():
            texture, weights = self.model.decode(torch.from_numpy(batch))
        textures, b = self.normalisation.invert(texture, weights)
        textures = np.clip(textures, 0, 1)
        return (textures[0], b[0]) if np.ndim(z) == 1 else (textures, b)


def write_index(folder: Path, config, normalisation, split: dict, result) -> None:
    (folder / INDEX).write_text(json.dumps({"config": asdict(config), "normalisation": normalisation.to_dict(), "split": split,
                                            "history": result.history, "best_epoch": result.best_epoch,
                                            "stopped": result.stopped}, indent=1))
