"""The track stage's params: the weights of Eq. 4, the solver's limits, what counts as tracked."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator


class TrackParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    gamma: float = Field(1.0, ge=0, description="L2 prior on b: px^2 per component standard deviation squared")
    huber_px: float = Field(3.0, gt=0, description="Huber scale of the landmark term: larger errors count linearly")
    iterations: int = Field(20, ge=1, description="Levenberg-Marquardt iterations per frame at most")
    tolerance: float = Field(1e-7, gt=0, description="relative decrease of the cost that ends a frame's solve")
    min_landmarks: int = Field(20, ge=6, description="triangulated landmarks a frame needs to be tracked")
    max_gap: int = Field(3, ge=0, description="untracked frames bridged by interpolation (flagged), at most")
    objective: Literal["full", "landmarks"] = Field(
        "full", description="full: E_img + landmarks + prior (Eq. 4); landmarks: without E_img")
    image_weight: float = Field(
        3.0, ge=0, description="E_img: cost of one observation at a residual of image_sigma (the landmark term as a "
        "chi-square); 3: docs/stages/track.md, the weight against the demo's errors since the samples left the mesh's "
        "border")
    image_reference: Literal["views", "neutral", "both"] = Field(
        "both", description="E_img: views: the cameras against each other (multi-view consistency); neutral: each "
        "camera against itself at the take's neutral frame (the paper's reference from the neutral registration); "
        "both: the two terms summed (the closest weights; views alone runs about 1.6 times as fast in the bench, "
        "1.35 in the stage: docs/stages/track.md, session 25)")
    landmark_level: Literal["recording", "take", "none"] = Field("recording", description=(
        "the full objective's level from the landmarks: the mean offset of its pose and weights from each frame's "
        "landmark fit, over the whole recording or per take, taken off every frame (none: the full solve as it is). "
        "E_img's optimum is shifted by the same amount in every frame (docs/stages/track.md, session 29)"))
    landmark_level_share: float = Field(0.5, ge=0, le=1, description=(
        "the share of that offset taken off: 1 the landmarks' level, 0.5 halfway between theirs and the full solve's. "
        "Both are shifted alike in every frame, by similar amounts on the demo; halfway, its vertices 0.194 to 0.184 mm, "
        "rotation 0.064 to 0.049 deg, weights 0.172 to 0.169 (docs/stages/track.md, session 29)"))
    neutral_frame: int = Field(0, ge=0, description="E_img against the neutral frame: the take's frame that is neutral")
    b_refine_weight: float = Field(
        9.0, ge=0, description="E_img: its weight in a last solve of b alone, the pose held at the full solve's (0: "
        "none). More of E_img brings the weakly moved components closer but pulls the pose off; 9 (three times "
        "image_weight) takes the demo's blend_rmse from 0.194 to 0.172 for about a fifth of the speed: "
        "docs/stages/track.md, sessions 26 and 27")
    image_sigma: float = Field(0.02, gt=0, description="E_img: grey-level scale of a residual (0-1 units)")
    image_huber: list[Annotated[float, Field(gt=0)]] = Field([2.0], min_length=1, description=(
        "E_img: Huber scales in units of image_sigma, wide to tight, one solve of pose and weights at each (a single "
        "value: one solve). [2, 0.5] brings the demo's vertices from 0.194 to 0.185 mm and its rotation from 0.064 to "
        "0.053 deg, and tiny's vertices from 1.32 to 1.18 mm, for a second solve: the bench's 12 cameras at 8.5 to "
        "10.5 frames per second against 11.7 to 17.3 (docs/stages/track.md, session 28)"))
    b_refine_huber: float = Field(2.0, gt=0, description=(
        "E_img: Huber scale in units of image_sigma in b_refine_weight's solve of b alone; the residuals a tighter "
        "scale cuts carry the weakly moved components (at 0.5 the demo's blend_rmse is 0.184 against 0.170)"))
    image_samples: int = Field(1000, ge=10, description="E_img: sample vertices over the surface the weights move")
    image_blur_px: list[float] = Field([0.5], min_length=1, description=(
        "E_img: blur of the images per level, coarse to fine; 0.5: the landmark fit starts E_img within a fraction of "
        "a pixel, and a wider blur takes the fine texture the weakly moved components show in (docs/stages/track.md, "
        "session 26)"))
    image_rounds: int = Field(1, ge=1, description="E_img: alternations of references and solve per blur level")
    image_tolerance: float = Field(1e-3, gt=0, description="E_img: relative decrease of the cost that ends a solve")
    landmark_noise_px: float = Field(0.25, gt=0, description=(
        "E_img: the least noise assumed of the landmarks when their term becomes a chi-square (the landmark fit's "
        "residual, at least this); 0.25: docs/stages/track.md"))
    overlays: int = Field(3, ge=0, description="sample frames with the projected mesh in the report")

    @field_validator("image_huber", mode="before")
    @classmethod
    def _one_scale(cls, value):
        """A single Huber scale, as the stage took before session 28, is a list of one: one solve at it."""
        return [value] if isinstance(value, (int, float)) else value
