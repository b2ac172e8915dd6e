"""QA checks declared in dag.yaml (`rms_px < 0.5`) and their evaluation against a stage's metrics."""

from __future__ import annotations

import math
import operator
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, field_validator, model_validator

_OPS = {"<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge, "==": operator.eq, "!=": operator.ne}
_CHECK_RE = re.compile(r"^\s*([A-Za-z_][\w.]*)\s*(<=|>=|==|!=|<|>)\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*$")

Severity = Literal["warn", "error"]


class CheckSpec(BaseModel):
    """`check: "metric op number"` with a severity: warn marks the report, error stops dependents."""

    model_config = ConfigDict(extra="forbid")
    check: str
    severity: Severity = "error"
    optional: bool = False  # skipped, not failed, where the metric is not recorded (e.g. ground-truth metrics)

    @model_validator(mode="before")
    @classmethod
    def _from_string(cls, value: Any) -> Any:
        return {"check": value} if isinstance(value, str) else value

    @field_validator("check")
    @classmethod
    def _parse(cls, value: str) -> str:
        if not _CHECK_RE.match(value):
            raise ValueError(f"check {value!r} is not of the form 'metric <op> number' (ops: {' '.join(_OPS)})")
        return value.strip()

    @property
    def parts(self) -> tuple[str, str, float]:
        m = _CHECK_RE.match(self.check)
        assert m is not None
        return m.group(1), m.group(2), float(m.group(3))


@dataclass(frozen=True)
class CheckResult:
    check: str
    severity: Severity
    metric: str
    value: float | None
    passed: bool
    message: str

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def evaluate(checks: list[CheckSpec], metrics: Mapping[str, Any]) -> list[CheckResult]:
    results = []
    for spec in checks:
        metric, op, threshold = spec.parts
        value = metrics.get(metric)
        missing = not isinstance(value, (int, float)) or isinstance(value, bool) or math.isnan(float(value))
        if missing and spec.optional:
            results.append(CheckResult(spec.check, spec.severity, metric, None, True,
                                       f"{spec.check}: skipped, {metric!r} is not recorded for this dataset"))
            continue
        if missing:
            results.append(CheckResult(spec.check, spec.severity, metric, None, False,
                                       f"{spec.check}: metric {metric!r} was not recorded"))
            continue
        passed = bool(_OPS[op](float(value), threshold))
        verdict = "passed" if passed else "FAILED"
        results.append(CheckResult(spec.check, spec.severity, metric, float(value), passed,
                                   f"{spec.check}: {verdict} with {metric} = {value:.6g}"))
    return results
