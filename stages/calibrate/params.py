"""The calibrate stage's params, and the choices `facestudio calibrate-images` offers (the same model)."""

from __future__ import annotations

from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field

Backend = Literal["opencv", "mrcal"]
# OpenCV's distortion models by coefficient count; 3 (k1 p1 p2) and 4 (k1 k2 p1 p2) are restricted 5-models.
Coefficients = Literal[3, 4, 5, 8, 12, 14]


class CalibrateParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    backend: Backend = Field("opencv", description="whose cameras are published: the OpenCV joint rig or mrcal")
    coefficients: Coefficients = Field(8, description="distortion coefficients of the lens model")
    outlier_sigma: float = Field(4.0, ge=0, description="corners beyond this many sigmas are dropped; 0 keeps all")
    refine_intrinsics: bool = Field(True, description="let the joint rig solve refine each camera's intrinsics")
    min_views: int = Field(4, ge=3, description="usable board captures a camera needs")
    compare_mrcal: bool = Field(True, description="also solve with mrcal and report the difference")
    cross_validate: bool = Field(True, description="solve two halves of the captures and report their difference")


def choices(field: str) -> tuple:
    """The values a Literal param allows, for a command line's `choices=`."""
    return get_args(CalibrateParams.model_fields[field].annotation)
