"""facestudio's generic pipeline engine: DAG model, cache keys, artifact store, catalog, runner.

Nothing in this package knows about faces; stages live in `stages/`.
"""

__version__ = "0.1.0"
