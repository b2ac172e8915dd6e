"""The capture stage's params: ingest a recording, or render the synthetic studio from its recipe."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from .synthetic import SyntheticSpec


class CaptureParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    mode: Literal["synthetic", "recording"] = Field(
        "synthetic", description="render the synthetic studio, or ingest the dataset's `recording` folder")
    seed: int = Field(0, description="the synthetic studio's random draw")
    decode_workers: int = Field(2, ge=1, description="processes decoding videos into the frame store")
    synthetic: SyntheticSpec | None = Field(None, description="the synthetic recording's recipe (mode synthetic)")

    @model_validator(mode="after")
    def _recipe_for_synthetic(self) -> CaptureParams:
        if self.mode == "synthetic" and self.synthetic is None:
            raise ValueError("mode 'synthetic' needs a `synthetic` recipe (at least `studio: {rings: [...]}`)")
        return self
