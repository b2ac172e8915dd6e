"""A worker plugin for the Dask clusters that `facestudio run` starts itself (pipeline/executors.py).

When such a worker closes, a heartbeat still in flight fails as its connections shut, and distributed
logs that failure with a traceback ("Failed to communicate with scheduler during heartbeat"): after
a run that stopped on an error, the technician saw a stack trace that means nothing beside the one
message that says what went wrong. The plugin drops that record while the worker is closing, and
only then: a heartbeat that fails on a running worker (its scheduler gone) is still logged.
"""

from __future__ import annotations

import logging

from distributed import WorkerPlugin
from distributed.core import Status

HEARTBEAT_FAILED = "Failed to communicate with scheduler during heartbeat"
CLOSING = (Status.closing, Status.closing_gracefully, Status.closed)


class QuietShutdown(WorkerPlugin):
    name = "facestudio-quiet-shutdown"

    def setup(self, worker) -> None:
        self.worker = worker
        # left in place at teardown: the worker removes its plugins before it closes its connections
        logging.getLogger("distributed.worker").addFilter(self.keep)

    def keep(self, record: logging.LogRecord) -> bool:
        return not (record.getMessage().startswith(HEARTBEAT_FAILED) and self.worker.status in CLOSING)
