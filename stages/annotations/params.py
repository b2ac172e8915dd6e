"""The annotations stage's params: which tiers hold what, the phoneme alphabet, which file format wins."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

AnnotationFormat = Literal["eaf", "textgrid", "csv", "tsv", "txt"]


class AnnotationsParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    viseme_tier: str = Field("phonemes", description="tier of phonemes or visemes")
    expression_tier: str = Field("expressions", description="tier of expression labels")
    word_tier: str = Field("words", description="tier of words (shown, not learned)")
    alphabet: Literal["disc", "sampa", "ipa"] = Field("disc", description="the phoneme alphabet of the files")
    prefer: list[AnnotationFormat] = Field(["eaf", "textgrid", "csv", "tsv", "txt"],
                                           description="where a take has several files, the first format listed wins")
