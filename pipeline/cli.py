"""`facestudio`: the command line. `--json` output is the stable interface for scripts.

Commands that only read a store (status, show, lineage, report, verify) need no write access to it and change
nothing in it; those that write (run, qa, gc, unlock, rebuild-catalog) first check that they can, and name
the store where they cannot.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from .errors import UserError
from .states import DONE, RunState

console = Console(stderr=True, highlight=False, soft_wrap=True)
out = Console(highlight=False, soft_wrap=True)

STATE_STYLE = {RunState.CACHED: "green", RunState.RAN: "cyan", RunState.STALE: "yellow", RunState.MISSING: "dim",
               RunState.FAILED: "red bold", RunState.CHECK_FAILED: "red", RunState.BLOCKED: "magenta",
               RunState.AWAITING_APPROVAL: "yellow"}
COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {}


def command(name: str) -> Callable[[Callable[[argparse.Namespace], int]], Callable[[argparse.Namespace], int]]:
    def register(fn: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
        COMMANDS[name] = fn
        return fn
    return register


def _store(args: argparse.Namespace, write: str | None = None):
    """The store named by --store; with `write` (the command's name), one that this process can write."""
    from .store import ArtifactStore

    store = ArtifactStore(Path(args.store))
    if write:
        store.require_writable(write)
    return store


def _engine(args: argparse.Namespace, observer=None, write: str | None = None):
    from .runner import Engine
    from .spec import load_dataset

    dataset = load_dataset(Path(args.dataset))
    return Engine(dataset, _store(args, write), observer)


def _print_json(value: Any) -> None:
    sys.stdout.write(json.dumps(value, indent=1, sort_keys=True, default=str) + "\n")


@command("run")
def cmd_run(args: argparse.Namespace) -> int:
    from .executors import make_executor
    from .progress import RichObserver
    from .runner import run_summary

    workers = args.workers or max(1, (os.cpu_count() or 1))
    observer = RichObserver(console, quiet=args.json)
    with _engine(args, observer, write="run") as engine:
        try:
            executor = make_executor(args.executor, workers, args.scheduler)
        except (OSError, ValueError, TimeoutError) as exc:  # distributed: ValueError for an address it cannot use
            raise UserError(f"cannot reach the Dask scheduler {args.scheduler}: {exc}") from None
        try:
            with observer:
                run_id, states = engine.run(until=args.until, force=args.force, executor=executor,
                                            command=" ".join(["facestudio", *sys.argv[1:]]))
        finally:
            executor.close()
    summary = run_summary(run_id, states)
    if args.json:
        _print_json(summary)
    else:
        for s in states:
            if s.state not in DONE:
                console.print(f"[{STATE_STYLE[s.state]}]{s.stage}: {s.state}[/] {escape(s.message)}")
        console.print(f"run {run_id}: " + ("[green]ok[/]" if summary["ok"] else "[red]not complete[/]"))
    return 0 if summary["ok"] else 1


@command("status")
def cmd_status(args: argparse.Namespace) -> int:
    with _engine(args) as engine:
        plan = engine.plan()
    if args.json:
        _print_json({"dataset": engine.dataset.name, "stages": {s.stage: s.to_json() for s in plan}})
        return 0
    table = Table(title=f"{engine.dataset.name} ({args.store})")
    for col in ("stage", "state", "key", "seconds", "note"):
        table.add_column(col)
    for s in plan:
        table.add_row(s.stage, f"[{STATE_STYLE[s.state]}]{s.state}[/]", s.key or "-",
                      f"{s.seconds:.2f}" if s.state == RunState.CACHED else "", escape(s.message))
    out.print(table)
    return 0


def _current_manifest(args: argparse.Namespace) -> dict[str, Any]:
    with _engine(args) as engine:
        key = engine.require_current_key(args.stage)
        manifest = engine.store.manifest(args.stage, key)
        assert manifest is not None
        return manifest


@command("show")
def cmd_show(args: argparse.Namespace) -> int:
    manifest = _current_manifest(args)
    if args.json:
        _print_json(manifest)
        return 0
    out.print(f"[bold]{manifest['stage']}[/] key {manifest['key']} digest {manifest['digest'][:16]}")
    out.print(f"created {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(manifest['created']))} on {manifest['host']}, "
              f"{manifest['timings']['seconds']:.2f} s, code {manifest['code_version']}")
    for title, mapping in (("params", manifest["params"]), ("metrics", manifest["metrics"])):
        table = Table(title=title)
        table.add_column("name")
        table.add_column("value")
        for k, v in sorted(mapping.items()):
            table.add_row(escape(k), f"{v:.6g}" if isinstance(v, float) else escape(json.dumps(v)))
        out.print(table)
    for c in manifest["checks"]:
        out.print(("[green]pass[/] " if c["passed"] else f"[red]{c['severity']}[/] ") + escape(c["message"]))
    out.print(f"{len(manifest['files'])} files; inputs: " +
              (", ".join(f"{k} {v['key']}" for k, v in manifest["inputs"].items()) or "none"))
    return 0


@command("lineage")
def cmd_lineage(args: argparse.Namespace) -> int:
    from .lineage import lineage_tree

    with _engine(args) as engine:
        key = engine.require_current_key(args.stage)
        tree = lineage_tree(engine.catalog, engine.store, args.stage, key)
    if args.json:
        _print_json(tree)
        return 0

    def show(node: dict[str, Any], depth: int) -> None:
        sources = ", ".join(f"{n}: {s['files']} files {s['digest'][:12]}" for n, s in node["sources"].items())
        out.print("  " * depth + f"[bold]{node['stage']}[/] {node['key']}  {node['created']}"
                  + (f"  sources {sources}" if sources else ""))
        for child in node["inputs"]:
            show(child, depth + 1)

    show(tree, 0)
    return 0


@command("report")
def cmd_report(args: argparse.Namespace) -> int:
    from .report import build_site

    with _engine(args) as engine:
        index = build_site(engine, Path(args.out))
    console.print(f"QA report: {index}")
    return 0


@command("qa")
def cmd_qa(args: argparse.Namespace) -> int:
    with _engine(args, write="qa") as engine:
        key = engine.require_current_key(args.stage)
        engine.catalog.record_approval(args.stage, key, args.decision, args.note)
    console.print(f"{args.decision}d {args.stage} {key}: {escape(args.note)}")
    return 0


@command("verify")
def cmd_verify(args: argparse.Namespace) -> int:
    from .maintenance import verify

    store = _store(args)
    checked, problems = verify(store)
    for p in problems:
        console.print(f"[red]{escape(str(p))}[/]")
    console.print(f"verified {checked} files: " + (f"[red]{len(problems)} problems[/]" if problems else "[green]all intact[/]"))
    if any(p.path == store.catalog_path for p in problems):
        return 2  # a damaged catalog stops every other command: as they do, exit 2
    return 1 if problems else 0


@command("rebuild-catalog")
def cmd_rebuild_catalog(args: argparse.Namespace) -> int:
    from .maintenance import rebuild_catalog

    if not Path(args.store).is_dir():
        raise UserError(f"no store at {Path(args.store).resolve()}")
    report = rebuild_catalog(_store(args, write="rebuild-catalog"))
    for line in report.lines():
        console.print(escape(line))
    return 0


@command("gc")
def cmd_gc(args: argparse.Namespace) -> int:
    from .maintenance import gc

    result = gc(_store(args, write="gc"), args.keep_last)
    for path in result.removed:
        console.print(f"removed {escape(str(path))}")
    if result.unjudged:
        console.print(f"kept {len(result.unjudged)} artifacts made by runs the catalog has no record of "
                      "(a catalog rebuilt without its history): remove them by hand if they are not needed")
    console.print(f"gc: removed {len(result.removed)} entries, kept what the last {args.keep_last} runs used")
    return 0


@command("unlock")
def cmd_unlock(args: argparse.Namespace) -> int:
    from .lock import unlock

    if (Path(args.store) / "lock").exists():
        _store(args, write="unlock")
    console.print(unlock(Path(args.store).resolve(), force=args.force))
    return 0


@command("bench")
def cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_benchmarks

    report = run_benchmarks(only=args.only, dag_path=Path(args.dag) if args.dag else None, console=console)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, sort_keys=True))
        console.print(f"wrote {args.json}")
    table = Table(title="facestudio bench")
    for col in ("benchmark", "value", "unit", "target"):
        table.add_column(col)
    for r in report["results"]:
        table.add_row(r["name"], f"{r['value']:.4g}", r["unit"], r.get("target", ""))
    out.print(table)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="facestudio", description="multi-view capture to animatable neural face")
    sub = parser.add_subparsers(dest="command", required=True)

    def with_store(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
        p.add_argument("--store", default=".facestudio", help="artifact store (default: .facestudio)")
        return p

    def with_dataset(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
        p.add_argument("--dataset", required=True, help="dataset spec YAML, e.g. datasets/demo.yaml")
        return with_store(p)

    p = with_dataset(sub.add_parser("run", help="run the pipeline (cached stages are reused)"))
    p.add_argument("--until", help="stop after this stage")
    p.add_argument("--force", nargs="+", default=[], metavar="STAGE", help="recompute these stages")
    p.add_argument("--executor", choices=("local", "dask"), default="local")
    p.add_argument("--workers", type=int, default=0, help="worker processes (default: all cores)")
    p.add_argument("--scheduler", help="address of a running Dask scheduler (with --executor dask)")
    p.add_argument("--json", action="store_true", help="print the run summary as JSON")

    p = with_dataset(sub.add_parser("status", help="per stage: cached, stale, missing or failed"))
    p.add_argument("--json", action="store_true")
    for name, text in (("show", "the current artifact's manifest and metrics"),
                       ("lineage", "what the current artifact was made from, all the way up")):
        p = with_dataset(sub.add_parser(name, help=text))
        p.add_argument("stage")
        p.add_argument("--json", action="store_true")

    p = with_dataset(sub.add_parser("report", help="write the static QA site"))
    p.add_argument("--out", required=True, help="folder for the site; open DIR/index.html")
    p = with_dataset(sub.add_parser("qa", help="record a QA decision on a stage's current artifact"))
    p.add_argument("decision", choices=("approve", "reject"))
    p.add_argument("stage")
    p.add_argument("--note", required=True, help="what the reviewer saw")

    with_store(sub.add_parser("verify", help="re-hash artifacts, check the catalog, report corruption"))
    with_store(sub.add_parser("rebuild-catalog",
                              help="set a damaged catalog aside and rebuild it from the artifacts' manifests "
                                   "and history.jsonl"))
    p = with_store(sub.add_parser("gc", help="remove versions no recent run used"))
    p.add_argument("--keep-last", type=int, required=True, metavar="N")
    p = with_store(sub.add_parser("unlock", help="clear a dead owner's lock"))
    p.add_argument("--force", action="store_true", help="also clear a lock taken on another host")

    p = sub.add_parser("bench", help="run the benchmark suite")
    p.add_argument("--json", metavar="FILE", help="write the figures and machine description here")
    p.add_argument("--only", nargs="+", metavar="PREFIX", help="benchmarks whose names start with these")
    p.add_argument("--dag", help="dag.yaml whose `benchmarks:` modules register benchmarks (default: the project's)")
    return parser


def _extension_modules() -> list[str]:
    """Modules named by the project dag.yaml's `commands:` that add domain commands to this CLI."""
    import yaml

    from .spec import DEFAULT_DAG

    try:
        return list((yaml.safe_load(DEFAULT_DAG.read_text()) or {}).get("commands", []))
    except (OSError, yaml.YAMLError):
        return []


def _terminated(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    import importlib

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    words = sys.argv[1:] if argv is None else argv
    if not (words and words[0] in sub.choices):
        # a domain command, --help or a typo: the parser needs the domain's commands too. The engine's own
        # commands do without them (half a second of imports on every `status`).
        for module in _extension_modules():
            COMMANDS.update(importlib.import_module(module).add_commands(sub))
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, _terminated)  # a kill ends a run as Ctrl-C does: lock released, run recorded
    try:
        return COMMANDS[args.command](args)
    except UserError as exc:
        console.print(f"[red bold]error:[/] {escape(str(exc))}")
        return exc.exit_code
    except KeyboardInterrupt:
        console.print("[red]interrupted[/]")
        return 130


if __name__ == "__main__":
    sys.exit(main())
