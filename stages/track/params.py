"""The track stage's params: the weights of Eq. 4, the solver's limits, what counts as tracked."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class TrackParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    gamma: float = Field(1.0, ge=0, description="L2 prior on b: px^2 per component standard deviation squared")
    huber_px: float = Field(3.0, gt=0, description="Huber scale of the landmark term: larger errors count linearly")
    iterations: int = Field(20, ge=1, description="Levenberg-Marquardt iterations per frame at most")
    tolerance: float = Field(1e-7, gt=0, description="relative decrease of the cost that ends a frame's solve")
    min_landmarks: int = Field(20, ge=6, description="triangulated landmarks a frame needs to be tracked")
    max_gap: int = Field(3, ge=0, description="untracked frames bridged by interpolation (flagged), at most")
    overlays: int = Field(3, ge=0, description="sample frames with the projected mesh in the report")
