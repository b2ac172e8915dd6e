"""The animation artifact, read with AnimationArtifact: the network, its config, the latents' normalisation,
the label names and the learned styles. `animate()` is the label-sequence-to-latents call of preview and
`facestudio animate`.

    animation.json  {config (AnimationConfig), normalisation {mean, std}, labels [name by id], rest_label,
                     fps, styles {sequence id: [x, y]}, test [sequence ids], history, best_epoch, stopped,
                     ablation {history, best_epoch, stopped} or null}
    model.pt        the AnimationNet's state_dict (the current-label-only ablation is a figure, not kept)
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from pipeline.errors import UserError

from .data import LatentNormalisation
from .decode import Decoded, decode_labels

INDEX = "animation.json"


@dataclass
class AnimationArtifact:
    folder: Path
    index: dict = field(repr=False)

    @classmethod
    def load(cls, folder: Path) -> AnimationArtifact:
        return cls(folder, json.loads((folder / INDEX).read_text()))

    @cached_property
    def config(self):
        from .model import AnimationConfig

        return AnimationConfig(**self.index["config"])

    @property
    def labels(self) -> list[str]:
        return list(self.index["labels"])

    @property
    def fps(self) -> float:
        return float(self.index["fps"])

    @property
    def rest_label(self) -> str:
        return self.index["rest_label"]

    @cached_property
    def normalisation(self) -> LatentNormalisation:
        return LatentNormalisation.from_dict(self.index["normalisation"])

    @property
    def styles(self) -> dict[str, list[float]]:
        """The style vector learned for each training sequence, by sequence id."""
        return dict(self.index["styles"])

    @cached_property
    def net(self):
        """The AnimationNet in eval mode on the CPU."""
        import torch

        from .model import AnimationNet

        net = AnimationNet(self.config)
        net.load_state_dict(torch.load(self.folder / "model.pt", map_location="cpu", weights_only=True))
        return net.eval()

    def label_ids(self, names: list[str]) -> list[int]:
        """Label names to ids; an unknown name is a UserError listing the valid ones."""
        known = {n: i for i, n in enumerate(self.labels)}
        unknown = [n for n in names if n not in known]
        if unknown:
            raise UserError(f"unknown label {unknown[0]!r}; the animation network knows: {' '.join(self.labels)}")
        return [known[n] for n in names]

    def animate(self, labels: list[str], style: tuple[float, float] | None = None, speed: float = 1.0) -> Decoded:
        """A label sequence (names) to decoded normalised latents, the network's own timing scaled by speed."""
        return decode_labels(self.net, self.label_ids(labels), self.label_ids([self.rest_label])[0],
                             None if style is None else np.asarray(style, np.float32), speed)

    def latents(self, decoded: Decoded) -> np.ndarray:
        """The decoded sequence's latents in the vae's space (T, L): what VAEArtifact.decode takes."""
        return self.normalisation.invert(decoded.z)


def write_index(folder: Path, config, normalisation: LatentNormalisation, labels: list[str], rest_label: str,
                fps: float, styles: dict[str, list[float]], test: list[str], result, ablation) -> None:
    def run(r) -> dict:
        return {"history": r.history, "best_epoch": r.best_epoch, "stopped": r.stopped}

    (folder / INDEX).write_text(json.dumps({
        "config": asdict(config), "normalisation": normalisation.to_dict(), "labels": labels, "rest_label": rest_label,
        "fps": fps, "styles": styles, "test": test, **run(result),
        "ablation": run(ablation) if ablation is not None else None}, indent=1))
