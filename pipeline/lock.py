"""One writer per store: a lock file naming host, pid and start time; stale locks are reported."""

from __future__ import annotations

import errno
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any

import psutil

from .errors import StaleLock, StoreLocked, UserError
from .store import DiskFull, disk_full_cause, disk_full_message


def _describe(owner: dict[str, Any]) -> str:
    started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(owner.get("started", 0)))
    return f"pid {owner.get('pid')} on {owner.get('host')} since {started} ({owner.get('command', '?')})"


def owner_alive(owner: dict[str, Any]) -> bool | None:
    """True/False for an owner on this host; None when it runs elsewhere and cannot be checked."""
    if owner.get("host") != socket.gethostname():
        return None
    try:
        proc = psutil.Process(int(owner["pid"]))
        # A reused pid belongs to a process started after the lock was taken.
        return proc.create_time() <= float(owner["started"]) + 1.0
    except (psutil.NoSuchProcess, KeyError, ValueError):
        return False


class StoreLock:
    def __init__(self, store_root: Path):
        self.path = store_root / "lock"
        self.store_root = store_root
        self.held = False

    def read_owner(self) -> dict[str, Any] | None:
        try:
            return json.loads(self.path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            return {"host": "?", "pid": -1, "started": 0, "command": "unreadable lock file"}

    def acquire(self) -> None:
        self.store_root.mkdir(parents=True, exist_ok=True)
        owner = {"host": socket.gethostname(), "pid": os.getpid(), "started": time.time(),
                 "command": " ".join(sys.argv[:1] + sys.argv[1:])[:300]}
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            current = self.read_owner() or {}
            alive = owner_alive(current)
            if alive is False:
                raise StaleLock(f"store {self.store_root} has a stale lock: its owner, {_describe(current)}, no longer runs. "
                                f"Clear it with: facestudio unlock --store {self.store_root}") from None
            raise StoreLocked(f"store {self.store_root} is locked by {_describe(current)}") from None
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(owner, f)
        except OSError as exc:
            self.path.unlink(missing_ok=True)  # an empty lock would stop every later run as "unreadable"
            cause = disk_full_cause(exc)
            if cause is None:
                raise
            raise DiskFull(disk_full_message(f"taking the store's lock {self.path}", self.path,
                                             cause.errno == errno.EDQUOT)) from None
        self.held = True

    def release(self) -> None:
        if self.held:
            self.path.unlink(missing_ok=True)
            self.held = False

    def __enter__(self) -> StoreLock:
        self.acquire()
        return self

    def __exit__(self, *_: Any) -> None:
        self.release()


def unlock(store_root: Path, force: bool = False) -> str:
    """Remove a dead owner's lock; refuses while the owner lives (or, without force, runs elsewhere)."""
    lock = StoreLock(store_root)
    owner = lock.read_owner()
    if owner is None:
        return f"store {store_root} is not locked"
    alive = owner_alive(owner)
    if alive:
        raise UserError(f"refusing to unlock {store_root}: its owner, {_describe(owner)}, is still running")
    if alive is None and not force:
        raise UserError(f"the lock of {store_root} belongs to another host ({_describe(owner)}); "
                        f"check that it no longer runs there, then: facestudio unlock --store {store_root} --force")
    lock.path.unlink(missing_ok=True)
    return f"removed the lock of {store_root} held by {_describe(owner)}"
