"""The animation stage's params: the network's sizes, the split, the training run (the paper's settings)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class AnimationParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    feature: int = Field(64, ge=4, description="width of the residual blocks (the paper: 64)")
    label_embedding: int = Field(32, ge=1, description="size of each label's embedding, current and next (the paper: 32)")
    style_dim: int = Field(2, ge=1, description="size of a sequence's style vector (the paper's style figure: 2)")
    style_weight: float = Field(0.01, ge=0, description="pull of the style vectors towards a standard normal (L2)")
    timestamp_weight: float = Field(1.0, ge=0, description="weight of the time-stamp's squared error beside the latent's")
    input_noise: float = Field(0.5, ge=0, description="std of the noise added to the input latent in training: decoding "
                               "feeds the network its own, imperfect, predictions")
    window: int = Field(4, ge=1, description="steps per training window: the network is run through each window fed its "
                        "own predicted latent after the first (1: one-step training); early stopping scores the test "
                        "sequences' windows the same way")
    rest_label: str = Field("<idle>", description="the label of the unannotated rest around a sequence (a label of the table)")
    context_frames: int = Field(6, ge=0, description="rest frames before and after each sequence that it trains on")
    test_fraction: float = Field(0.25, gt=0, lt=1, description="whole sequences held out for the test, per kind")
    splits: int = Field(5, ge=1, description="seeded test splits trained and scored (seed, seed + 1, ...): the means "
                        "over them beside the first's figures; the artifact's network is the first's")
    epochs: int = Field(175, ge=1, description="epochs at most (the paper: about 175)")
    batch_size: int = Field(32, ge=2, description="the paper: 32")
    learning_rate: float = Field(0.005, gt=0, description="Adam's initial learning rate (the paper: 0.005)")
    lr_decay: float = Field(0.95, gt=0, le=1, description="exponential decay of the learning rate per epoch (the paper: 0.95)")
    patience: int = Field(25, ge=1, description="early stopping: epochs without a better test loss")
    ablation: bool = Field(True, description="also train the current-label-only network (the paper's Fig. 7)")
    seed: int = Field(0)
    workers: int = Field(2, ge=1, description="trainings run side by side, each in its own process at one torch thread")
    samples: int = Field(3, ge=1, description="held-out sequences drawn in the report's trajectories")
    style_grid: list[str] = Field(["A", "<smile>"], description="labels of the report's style grid (paper Fig. 8)")
