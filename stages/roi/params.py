"""The roi stage's params: the training set's texture resolution."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class RoiParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    size: int = Field(64, ge=16, le=1024, description="side of the square ROI texture the vae trains on (a power of two)")
    samples: int = Field(12, ge=1, description="ROI crops shown in the report")

    def model_post_init(self, _context) -> None:
        if self.size & (self.size - 1):
            raise ValueError(f"size {self.size} is not a power of two (the vae halves it per layer)")
