"""The landmark_predictor stage's params: which predictor, and how dlib's trainer trains the actor's."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from .ert import UPSCALE


class TrainerOptions(BaseModel):
    """dlib's shape_predictor_training_options (Kazemi & Sullivan's ERT), the ones worth setting. The cascade, the
    pixel pool and the candidate splits are above dlib's defaults (10, 400, 20): on the demo they bring the points
    from 0.0031 to 0.0027 nme_io and track's vertex error from 0.261 to 0.229 mm; so is the oversampling (dlib's 20):
    80 initial shapes per face take the points from 0.0021 to 0.0018, the vertex error from 0.221 to 0.197 mm and
    blend_rmse from 0.284 to 0.234, for 3.3 times the training (docs/stages/landmarks.md)."""

    model_config = ConfigDict(extra="forbid")
    cascade_depth: int = Field(15, ge=1, le=30, description="regressors in the cascade")
    tree_depth: int = Field(4, ge=1, le=8, description="depth of each regression tree")
    num_trees_per_cascade_level: int = Field(300, ge=1, description="trees per cascade level")
    nu: float = Field(0.1, gt=0, le=1, description="shrinkage (learning rate)")
    oversampling_amount: int = Field(80, ge=1, description="random initial shapes per training face")
    oversampling_translation_jitter: float = Field(0.1, ge=0, le=1, description="box jitter of those initialisations")
    feature_pool_size: int = Field(800, ge=10, description="pixels sampled per cascade level")
    num_test_splits: int = Field(40, ge=1, description="candidate splits tried per tree node")


class PredictorParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    predictor: Literal["auto", "pretrained", "actor"] = Field(
        "auto", description="auto: the actor-specific predictor when the recording has landmark annotations")
    min_faces: int = Field(20, ge=2, description="annotated faces the actor predictor needs")
    heldout_fraction: float = Field(0.2, ge=0.0, lt=0.9, description="annotated frames kept out of training for its figures")
    seed: int = Field(0, description="the trainer's random seed and the held-out split")
    workers: int = Field(2, ge=1, description=(
        "trainings (the learning curve's and the final one) run side by side, each in its own process on one dlib "
        "thread"))
    upscale: int = Field(UPSCALE, ge=1, le=8, description=(
        "the trainer and the trained model see each face this many times finer than the image: dlib holds points as "
        "whole pixels, so the points come to 1/upscale px"))
    trainer: TrainerOptions = Field(default_factory=TrainerOptions)
