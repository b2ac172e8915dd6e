"""The texture stage's params: the terms of Eq. 5, the solver's windows, the textures written, the held-out check."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class TextureParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    size: int = Field(256, ge=32, le=4096, description="texture width and height in texels")
    format: Literal["png", "exr"] = Field("png", description="png: 8-bit sRGB-as-captured; exr: linear float OpenEXR")
    data_term: Literal["area", "gmi"] = Field(
        "area", description="D: projected area (texrecon's area) or area x gradient magnitude (texrecon's gmi)")
    min_cos: float = Field(0.25, ge=0, lt=1, description="grazing-angle cut-off: cos(normal, view ray) below this is infeasible")
    smoothness: float = Field(4.0, ge=0, description="lambda: weight of the colour difference across seams")
    truncation: float = Field(0.15, gt=0, description="tau: the colour difference (RGB, 0-1) is truncated here")
    temporal: float = Field(0.5, ge=0, description="eta: cost of a triangle changing camera between frames")
    window: int = Field(16, ge=2, description="frames solved together; memory grows with this, not with the take")
    sweeps: int = Field(3, ge=1, description="alpha-expansion sweeps over the cameras per window at most")
    seam_levelling: bool = Field(True, description="texrecon's global additive correction per vertex and camera")
    seam_smoothness: float = Field(0.1, gt=0, description="seam levelling: weight of the correction's smoothness")
    heldout_camera: str = Field("auto", description="camera left out for heldout_psnr_db (auto: the most frontal)")
    eval_frames: int = Field(8, ge=0, description="frames per take scored on the held-out camera (0: none)")
    strip_frames: int = Field(8, ge=1, description="frames in the report's texture strip")
