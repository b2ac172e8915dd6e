"""The params of the landmark_predictor and landmarks stages: which predictor, how it trains, how views are checked."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class TrainerOptions(BaseModel):
    """dlib's shape_predictor_training_options (Kazemi & Sullivan's ERT), the ones worth setting."""

    model_config = ConfigDict(extra="forbid")
    cascade_depth: int = Field(12, ge=1, le=30, description="regressors in the cascade")
    tree_depth: int = Field(4, ge=1, le=8, description="depth of each regression tree")
    num_trees_per_cascade_level: int = Field(300, ge=1, description="trees per cascade level")
    nu: float = Field(0.1, gt=0, le=1, description="shrinkage (learning rate)")
    oversampling_amount: int = Field(20, ge=1, description="random initial shapes per training face")
    oversampling_translation_jitter: float = Field(0.1, ge=0, le=1, description="box jitter of those initialisations")
    feature_pool_size: int = Field(400, ge=10, description="pixels sampled per cascade level")
    num_test_splits: int = Field(20, ge=1, description="candidate splits tried per tree node")


class PredictorParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    predictor: Literal["auto", "pretrained", "actor"] = Field(
        "auto", description="auto: the actor-specific predictor when the recording has landmark annotations")
    min_faces: int = Field(20, ge=2, description="annotated faces the actor predictor needs")
    heldout_fraction: float = Field(0.2, ge=0.0, lt=0.9, description="annotated frames kept out of training for its figures")
    seed: int = Field(0, description="the trainer's random seed and the held-out split")
    threads: int = Field(2, ge=1, description="trainer threads")
    trainer: TrainerOptions = Field(default_factory=TrainerOptions)


class LandmarksParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    upsample: int = Field(1, ge=0, le=2, description="most times the HOG detector upsamples an image where it finds no face")
    threshold_px: float = Field(4.0, gt=0, description="a view whose point reprojects farther than this is an outlier")
    sigma_px: float = Field(2.0, gt=0, description="confidence falls as exp(-(r/sigma)^2/2) with the reprojection error r")
    refine_passes: int = Field(1, ge=0, le=3, description="predictor passes on the box from the triangulated points")
    overlays_per_camera: int = Field(2, ge=0, description="sample frames drawn per camera in the report")
    worst_listed: int = Field(20, ge=0, description="least confident camera-frames listed in the report")
