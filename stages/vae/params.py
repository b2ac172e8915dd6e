"""The vae stage's params: the network's size, the loss weights, the split, the training run."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class VAEParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    latent: int = Field(128, ge=2, description="latent size (the paper: 1024)")
    width: int = Field(32, ge=4, description="channels of the first convolution; doubled per halving, at most 8x")
    l1_weight: float = Field(1.0, ge=0, description="L1 texture loss")
    adversarial_weight: float = Field(0.05, ge=0, description="adversarial texture loss (the generator's side; vae.md)")
    geometry_weight: float = Field(1.0, ge=0, description="MSE of the normalised PCA weights")
    kl_weight: float = Field(1e-4, ge=0, description="KL divergence to the unit Gaussian prior")
    adversarial: bool = Field(True, description="train the texture discriminator alongside (false: L1 + MSE + KL only)")
    block_frames: int = Field(25, ge=2, description="the split's blocks: this many consecutive frames")
    heldout_every: int = Field(5, ge=2, description="every n-th block of each take is held out (validation and test)")
    epochs: int = Field(36, ge=1, description="epochs at most (the demo: about 10 s each on 2 cores)")
    batch_size: int = Field(16, ge=1)
    learning_rate: float = Field(1e-3, gt=0)
    patience: int = Field(16, ge=1, description=(
        "early stopping: epochs without a better held-out loss; the held-out geometry loss jumps up to 6 times between "
        "epochs, and at 8 one run stopped at epoch 20 at 40.4 dB where 36 epochs give 42.4 (docs/stages/vae.md)"))
    seed: int = Field(0)
    threads: int = Field(2, ge=1, description="torch threads")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="auto: CUDA where there is one")
    samples: int = Field(6, ge=1, description="held-out frames in the report's reconstruction grid")
    rendered: int = Field(3, ge=0, le=8, description="held-out frames the report pastes back into their textures and "
                          "renders on the tracked mesh beside the recorded frame (0: none)")
