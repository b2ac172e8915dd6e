"""Errors a user can cause. The CLI turns each into one message and exit code 2."""

from __future__ import annotations


class UserError(Exception):
    """A problem with the user's input (a file, a spec, a store): reported, never a traceback."""

    exit_code = 2


class SpecError(UserError):
    """A dag.yaml or dataset spec that does not validate; the message names file and line."""


class StoreLocked(UserError):
    """Another run owns the store."""


class StaleLock(UserError):
    """The store's lock names an owner that no longer runs."""
