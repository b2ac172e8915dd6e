"""The words for a stage's state and a run's status, one enum each, shared by runner, catalog, CLI and report.

Both are StrEnums: a member is its own string, so `--json` output and the catalog's stored values are the
plain words, and a state read back from the catalog compares equal to its member.
"""

from __future__ import annotations

from enum import StrEnum


class RunState(StrEnum):
    """One stage's standing: a plan (`facestudio status`) gives the first four, a run the others and `failed`."""

    CACHED = "cached"
    RAN = "ran"
    STALE = "stale"
    MISSING = "missing"
    FAILED = "failed"
    CHECK_FAILED = "check_failed"
    BLOCKED = "blocked"
    AWAITING_APPROVAL = "awaiting_approval"


# A current artifact that passed its checks: dependents may run on it, and a run is ok when all stages are.
DONE = frozenset({RunState.CACHED, RunState.RAN})
# The stage has an artifact at the key its run recorded, its checks passed or not.
PRODUCED = frozenset({RunState.CACHED, RunState.RAN, RunState.CHECK_FAILED})


class RunStatus(StrEnum):
    """A whole run's outcome, stored in the catalog's `runs.status`."""

    RUNNING = "running"
    OK = "ok"
    FAILED = "failed"
    ERROR = "error"  # stopped by a UserError (bad input)
