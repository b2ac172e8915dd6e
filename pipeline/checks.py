"""QA checks declared in dag.yaml (`rms_px < 0.5`, or against another metric: `rmse_test < rmse_baseline`) and
their evaluation against a stage's metrics."""

from __future__ import annotations

import math
import operator
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, field_validator, model_validator

_OPS = {"<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge, "==": operator.eq, "!=": operator.ne}
_CHECK_RE = re.compile(r"^\s*([A-Za-z_][\w.]*)\s*(<=|>=|==|!=|<|>)\s*"
                       r"([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[A-Za-z_][\w.]*)\s*$")

Severity = Literal["warn", "error"]


class CheckSpec(BaseModel):
    """`check: "metric op number"` (or "metric op metric") with a severity: warn marks the report, error stops
    dependents."""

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
            raise ValueError(f"check {value!r} is not of the form 'metric <op> number' or 'metric <op> metric' "
                             f"(ops: {' '.join(_OPS)})")
        return value.strip()

    @property
    def parts(self) -> tuple[str, str, float | str]:
        """(metric, operator, threshold): a number, or the name of the metric to compare with."""
        m = _CHECK_RE.match(self.check)
        assert m is not None
        bound = m.group(3)
        return m.group(1), m.group(2), bound if bound[0].isalpha() or bound[0] == "_" else float(bound)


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


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and not math.isnan(float(value))


def evaluate(checks: list[CheckSpec], metrics: Mapping[str, Any]) -> list[CheckResult]:
    results = []
    for spec in checks:
        metric, op, bound = spec.parts
        value = metrics.get(metric)
        names = [metric] + ([bound] if isinstance(bound, str) else [])
        absent = next((n for n in names if not _number(metrics.get(n))), None)
        if absent is not None and spec.optional:
            results.append(CheckResult(spec.check, spec.severity, metric, None, True,
                                       f"{spec.check}: skipped, {absent!r} is not recorded for this dataset"))
            continue
        if absent is not None:
            results.append(CheckResult(spec.check, spec.severity, metric, None, False,
                                       f"{spec.check}: metric {absent!r} was not recorded"))
            continue
        threshold = float(metrics[bound]) if isinstance(bound, str) else bound
        passed = bool(_OPS[op](float(value), threshold))
        verdict = "passed" if passed else "FAILED"
        against = f" against {bound} = {threshold:.6g}" if isinstance(bound, str) else ""
        results.append(CheckResult(spec.check, spec.severity, metric, float(value), passed,
                                   f"{spec.check}: {verdict} with {metric} = {value:.6g}{against}"))
    return results
