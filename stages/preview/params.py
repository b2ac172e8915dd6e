"""The preview stage's params: the fixed script rendered after each training."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class PreviewParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    texts: list[str] = Field(["Italien", "Regen und Wind"], description="German texts synthesised (gruut)")
    expression: list[str] = Field(["<idle>", "<smile>", "<idle>"], description="a label sequence shown in two styles")
    styles: list[tuple[float, float]] | None = Field(
        None, description="the expression's two styles; default: the styles learned for two recorded sequences of it")
    turntable_deg: float = Field(50.0, ge=0, le=180,
                                 description="the camera's swing around the face in the turntable clip (0: no such clip)")
    viewer_frames: int = Field(250, ge=1, description="frames of each clip in the 3-D viewer (their textures are embedded)")
    sheet_frames: int = Field(8, ge=2, description="frames per row of each clip's contact sheet")
