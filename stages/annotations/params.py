"""The annotations stage's params: which tiers hold what, the phoneme alphabet, which file format wins, how large
an annotation file may be."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from stages.annotation_files import DEFAULT_MAX_FILE_MB

AnnotationFormat = Literal["eaf", "textgrid", "csv", "tsv", "txt"]


class AnnotationsParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    viseme_tier: str = Field("phonemes", description="tier of phonemes or visemes")
    expression_tier: str = Field("expressions", description="tier of expression labels")
    word_tier: str = Field("words", description="tier of words (shown, not learned)")
    alphabet: Literal["disc", "sampa", "ipa"] = Field("disc", description="the phoneme alphabet of the files")
    prefer: list[AnnotationFormat] = Field(["eaf", "textgrid", "csv", "tsv", "txt"],
                                           description="where a take has several files, the first format listed wins")
    max_file_mb: float = Field(DEFAULT_MAX_FILE_MB, gt=0,
                               description="the largest annotation file read, in MB (10**6 bytes); a larger one is "
                                           "refused before it is read (the parsers need many times its size in memory)")
