"""The landmarks stage's params: detection, refinement, how views are checked (the predictor's: landmark_predictor)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class LandmarksParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    upsample: int = Field(1, ge=0, le=2, description="most times the HOG detector upsamples an image where it finds no face")
    threshold_px: float = Field(4.0, gt=0, description="a view whose point reprojects farther than this is an outlier")
    sigma_px: float = Field(2.0, gt=0, description="confidence falls as exp(-(r/sigma)^2/2) with the reprojection error r")
    refine_passes: int = Field(1, ge=0, le=3, description="predictor passes on the box from the triangulated points")
    box_samples: int = Field(8, ge=1, le=64, description=(
        "refine passes: the points are the mean of the predictor's in this many boxes around the box (1: the box "
        "alone); docs/stages/landmarks.md measures it"))
    box_jitter: float = Field(0.03, ge=0, le=0.2, description="those boxes' shifts and growths at most, a fraction of its size")
    overlays_per_camera: int = Field(2, ge=0, description="sample frames drawn per camera in the report")
    worst_listed: int = Field(20, ge=0, description="least confident camera-frames listed in the report")
