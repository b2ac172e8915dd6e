"""The facemodel stage's params: which files of the rig folder, the PCA size, the ROI, decimation."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator


class FacemodelParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    components: int = Field(15, ge=1, description="PCA components of the blendshape basis B")
    rig_neutral: str = Field("neutral.obj", description="the neutral mesh, relative to the rig folder")
    rig_targets: str = Field("targets/*.obj", description="glob of the expression targets")
    rig_exclude: list[str] = Field([], description="target names left out")
    rig_landmarks: list[int] = Field([], description="68 landmark vertex ids; empty: the rig's landmarks.json")
    rig_scale: float | None = Field(
        None, gt=0, description="rig units to metres; unset: the recording's units (session.yaml `units`, metres by default)")
    roi: list[float] = Field([], description="texture-space ROI [u0, v0, u1, v1]; empty: around the landmarks")
    reduce_faces: int = Field(0, ge=0, description="decimate to this many faces as well (0: no)")

    @field_validator("roi")
    @classmethod
    def _roi(cls, roi: list[float]) -> list[float]:
        if roi and (len(roi) != 4 or not (0 <= roi[0] < roi[2] <= 1 and 0 <= roi[1] < roi[3] <= 1)):
            raise ValueError(f"roi {roi} must be [u0, v0, u1, v1] with 0 <= u0 < u1 <= 1, 0 <= v0 < v1 <= 1")
        return roi

    @field_validator("rig_landmarks")
    @classmethod
    def _landmarks(cls, ids: list[int]) -> list[int]:
        if ids and len(ids) != 68:
            raise ValueError(f"rig_landmarks lists {len(ids)} vertex ids; the iBUG convention has 68")
        return ids
