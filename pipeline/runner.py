"""The runner: computes keys in topological order, reuses cached artifacts and chunks, runs the rest.

Keys flow downstream as *output digests*: the key an input contributes is the digest of its content,
so a rerun that reproduces identical files leaves every downstream key unchanged.
"""

from __future__ import annotations

import logging
import platform
import shutil
import socket
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from typing import Any

from . import __version__
from .catalog import BAD_INPUT, Catalog
from .checks import evaluate
from .context import ChunkResult, InputArtifact, Item, Progress, StageContext
from .dag import Stage
from .errors import UserError
from .executors import ChunkTask, Executor, InlineExecutor, load_function, read_chunk_meta
from .keys import chunk_key, code_version, stage_key
from .lock import StoreLock
from .maintenance import mismatched_files
from .sources import SourceSet, glob_regex, select_sources
from .spec import Dataset
from .states import DONE, RunState, RunStatus
from .store import (
    CHUNK_META,
    CHUNKS_DIR,
    LOG,
    ArtifactLogHandler,
    ArtifactStore,
    DiskFull,
    content_digest,
    disk_full_cause,
    disk_full_error,
    hash_tree,
    link_tree,
)

log = logging.getLogger("facestudio")


@dataclass
class StageState:
    """One stage's standing in a plan or a run."""

    stage: str
    state: RunState
    key: str | None = None
    digest: str | None = None
    seconds: float = 0.0
    message: str = ""
    chunks_computed: int = 0
    chunks_reused: int = 0
    checks: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


class Observer:
    """What the runner tells the outside world (the CLI draws progress bars from these)."""

    def stage_started(self, stage: str, index: int, total: int) -> None: ...
    def stage_finished(self, state: StageState) -> None: ...
    def chunks_started(self, stage: str, total: int, reused: int) -> None: ...
    def chunk_done(self, stage: str) -> None: ...
    def stage_progress(self, stage: str, description: str, done: int, total: int) -> None: ...


class Engine:
    def __init__(self, dataset: Dataset, store: ArtifactStore, observer: Observer | None = None):
        self.dataset = dataset
        self.dag = dataset.dag
        self.store = store
        self.catalog = Catalog(store.catalog_path)
        self.observer = observer or Observer()
        self._code: dict[str, str] = {}
        self._sources: dict[tuple[str, str], SourceSet] = {}

    def close(self) -> None:
        self.catalog.close()

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- keys ---
    def code(self, stage: Stage) -> str:
        if stage.name not in self._code:
            self._code[stage.name] = code_version(stage)
        return self._code[stage.name]

    def sources_of(self, stage: Stage) -> dict[str, SourceSet]:
        out = {}
        for name, use in stage.spec.sources.items():
            memo = (stage.name, name)
            if memo not in self._sources:
                root = self.dataset.source_roots.get(name)
                self._sources[memo] = select_sources(name, root, use.include, use.exclude, self.catalog)
            out[name] = self._sources[memo]
        return out

    def key_for(self, stage: Stage, input_digests: dict[str, str]) -> str:
        sources = {n: s.digest for n, s in self.sources_of(stage).items()}
        return stage_key(stage, self.code(stage), self.dataset.params[stage.name], input_digests, sources)

    def _cached_digest(self, stage: str, key: str) -> str | None:
        manifest = self.store.manifest(stage, key)
        return manifest["digest"] if manifest else None

    def _input_digests(self, stage: Stage, states: dict[str, Any]) -> dict[str, str]:
        """What each input contributes to the key: its content digest, or that of its selected files."""
        out = {}
        for inp in stage.spec.inputs:
            key, digest = states[inp]
            patterns = stage.spec.select.get(inp)
            if patterns:
                manifest = self.store.manifest(inp, key) or {"files": {}}
                regexes = [glob_regex(p) for p in patterns]
                digest = content_digest({r: d for r, d in manifest["files"].items() if any(x.match(r) for x in regexes)})
            out[inp] = digest
        return out

    # --- status ---
    def plan(self) -> list[StageState]:
        """Each stage's state without running anything: cached, stale, missing or failed."""
        done: dict[str, tuple[str, str]] = {}
        seen = {r["stage"] for r in self.catalog.artifacts()}
        out = []
        for name in self.dag.order:
            stage = self.dag.stages[name]
            if not all(i in done for i in stage.spec.inputs):
                out.append(StageState(name, RunState.STALE if name in seen else RunState.MISSING,
                                      message="waits for " + ", ".join(i for i in stage.spec.inputs if i not in done)))
                continue
            key = self.key_for(stage, self._input_digests(stage, done))
            digest = self._cached_digest(name, key)
            if digest is not None:
                done[name] = (key, digest)
                row = self.catalog.artifact(name, key)
                out.append(StageState(name, RunState.CACHED, key, digest, seconds=row["seconds"] if row else 0.0))
                continue
            last = self.catalog.last_state(name, key)
            if last is not None and last["state"] == RunState.FAILED:
                out.append(StageState(name, RunState.FAILED, key, message=last["message"]))
            elif name in seen:
                current = {i: done[i][1] for i in stage.spec.inputs}
                out.append(StageState(name, RunState.STALE, key, message=self._why_stale(stage, key, current)))
            else:
                out.append(StageState(name, RunState.MISSING, key))
        self.catalog.flush_stats()
        return out

    def _why_stale(self, stage: Stage, key: str, input_digests: dict[str, str]) -> str:
        """What differs from the stage's latest artifact: code, params, inputs or sources."""
        previous = self.catalog.previous_key(stage.name, self.dataset.name, key)
        old = self.store.manifest(stage.name, previous) if previous else None
        if old is None:
            return ""
        changed = []
        if old["code_version"] != self.code(stage):
            changed.append("code")
        params = self.dataset.params[stage.name]
        names = sorted(k for k in set(params) | set(old["params"]) if params.get(k) != old["params"].get(k))
        if names:
            changed.append("params " + ", ".join(names))
        absent = SourceSet("", None).digest
        for name, source in self.sources_of(stage).items():
            if old["sources"].get(name, {}).get("digest", absent) != source.digest:
                changed.append(f"source {name}")
        for name, digest in input_digests.items():
            if old["inputs"].get(name, {}).get("digest") != digest:
                changed.append(f"input {name}")
        return "changed since " + previous + ": " + ", ".join(changed) if changed else ""

    def current_key(self, name: str) -> str | None:
        if name not in self.dag.stages:
            raise UserError(f"unknown stage {name!r} (stages: {', '.join(self.dag.order)})")
        for state in self.plan():
            if state.stage == name:
                return state.key if state.state == RunState.CACHED else None
        return None

    def require_current_key(self, name: str) -> str:
        """The current key of a cached stage, or a UserError saying how to make it."""
        key = self.current_key(name)
        if key is None:
            raise UserError(f"stage {name!r} has no current artifact in {self.store.root}: "
                            f"run `facestudio run --dataset {self.dataset.path} --until {name}` first")
        return key

    # --- running ---
    def run(self, until: str | None = None, force: list[str] | None = None,
            executor: Executor | None = None, command: str = "") -> tuple[int, list[StageState]]:
        force = list(force or [])
        for name in force + ([until] if until else []):
            if name not in self.dag.stages:
                raise UserError(f"unknown stage {name!r} (stages: {', '.join(self.dag.order)})")
        wanted = self.dag.order
        if until:
            keep = self.dag.ancestors(until) | {until}
            wanted = [n for n in self.dag.order if n in keep]
        executor = executor or InlineExecutor()
        with StoreLock(self.store.root):
            run_id = self.catalog.begin_run(self.dataset.name, str(self.dataset.path), command)
            states: dict[str, StageState] = {}
            status = RunStatus.FAILED
            try:
                for index, name in enumerate(wanted):
                    self.observer.stage_started(name, index, len(wanted))
                    try:
                        state = self._run_stage(self.dag.stages[name], states, name in force, executor, run_id)
                    except UserError as exc:
                        # bad input (or a full disk) stops the run: record where and why, so status and the QA
                        # site say it
                        downstream = self.dag.dependents(name)
                        blocked = [n for n in wanted[index + 1:] if n in downstream]
                        # a full disk is not bad input: its message stands alone, without the "bad input: " mark
                        message = str(exc) if isinstance(exc, DiskFull) else BAD_INPUT + str(exc)
                        self.catalog.record_stop(run_id, name, self._key_of(name, states), message, blocked)
                        raise
                    states[name] = state
                    self.catalog.record_stage(run_id, name, state.key, state.state, state.seconds, state.message,
                                              state.chunks_computed, state.chunks_reused)
                    self.observer.stage_finished(state)
                ok = all(s.state in DONE for s in states.values())
                status = RunStatus.OK if ok else RunStatus.FAILED
            except UserError:
                status = RunStatus.ERROR
                raise
            finally:
                self.catalog.flush_stats()
                self.catalog.end_run(run_id, status)
        return run_id, [states[n] for n in wanted if n in states]

    def _key_of(self, name: str, states: dict[str, StageState]) -> str | None:
        """The stage's key from its inputs' states, or None where an input did not finish or the key itself fails."""
        stage = self.dag.stages[name]
        if not all(i in states and states[i].state in DONE for i in stage.spec.inputs):
            return None
        try:
            return self.key_for(stage, self._input_digests(stage, {i: (states[i].key, states[i].digest)
                                                                   for i in stage.spec.inputs}))
        except UserError:
            return None

    def _run_stage(self, stage: Stage, states: dict[str, StageState], forced: bool,
                   executor: Executor, run_id: int) -> StageState:
        name = stage.name
        blockers = [i for i in stage.spec.inputs if states[i].state not in DONE]
        if blockers:
            why = "; ".join(f"{b} {states[b].state}" + (f" ({states[b].message})" if states[b].message else "")
                            for b in blockers)
            return StageState(name, RunState.BLOCKED, message=f"not run: {why}")
        for inp in stage.spec.inputs:
            if inp in self.dataset.spec.require_approval:
                decision = self.catalog.approval(inp, states[inp].key)
                if decision is None or decision["decision"] != "approve":
                    return StageState(name, RunState.AWAITING_APPROVAL,
                                      message=f"{inp} {states[inp].key} needs a QA approval: facestudio qa approve {inp}")
        input_digests = self._input_digests(stage, {i: (states[i].key, states[i].digest) for i in stage.spec.inputs})
        key = self.key_for(stage, input_digests)
        manifest = None if forced else self.store.manifest(name, key)
        if manifest is not None:
            state = StageState(name, RunState.CACHED, key, manifest["digest"], seconds=0.0)
        else:
            state, manifest = self._execute(stage, key, states, input_digests, forced, executor, run_id)
            if manifest is None:
                return state
        results = [r.to_json() for r in evaluate(stage.spec.checks, manifest["metrics"])]
        self.catalog.record_checks(run_id, name, key, results)
        state.checks = results
        failed = [r for r in results if not r["passed"] and r["severity"] == "error"]
        if failed:
            state.state = RunState.CHECK_FAILED
            state.message = "; ".join(r["message"] for r in failed)
        return state

    def _inputs(self, stage: Stage, states: dict[str, StageState]) -> dict[str, InputArtifact]:
        return {i: InputArtifact(i, states[i].key, states[i].digest, self.store.artifact_dir(i, states[i].key))
                for i in stage.spec.inputs}

    def check_inputs(self, stage: Stage, states: dict[str, StageState]) -> None:
        """Refuse to run on an input artifact whose files no longer match the digests its manifest recorded: size
        and mtime first (the stat cache), a re-hash where they changed."""
        for i in stage.spec.inputs:
            folder = self.store.artifact_dir(i, states[i].key)
            files = (self.store.manifest(i, states[i].key) or {}).get("files", {})
            bad = mismatched_files(folder, files, self.catalog)
            if bad:
                rel, now = bad[0]
                changed = "is missing" if now is None else "was changed after it was made"
                raise UserError(f"stage {stage.name!r}: its input {i} ({folder}) is not as recorded: {rel} {changed}. "
                                f"`facestudio verify --store {self.store.root}` lists every such file; "
                                f"`facestudio run --force {i}` makes the artifact again")
        self.catalog.flush_stats()

    def _execute(self, stage: Stage, key: str, states: dict[str, StageState], input_digests: dict[str, str],
                 forced: bool, executor: Executor, run_id: int) -> tuple[StageState, dict[str, Any] | None]:
        name = stage.name
        self.check_inputs(stage, states)
        tmp = None
        try:
            tmp = self.store.new_tmp(name)
            handler = ArtifactLogHandler(tmp / LOG, encoding="utf-8")
        except OSError as exc:
            cause = disk_full_cause(exc)
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)
            if cause is None:
                raise
            raise disk_full_error(name, cause, tmp or self.store.tmp_root) from None
        logger = logging.getLogger(f"facestudio.stage.{name}")
        logger.setLevel(logging.INFO)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        logger.addHandler(handler)
        started = time.perf_counter()
        progress = Progress(lambda d, n, t: self.observer.stage_progress(name, d, n, t))
        ctx = StageContext(stage=name, params=dict(self.dataset.params[name]), inputs=self._inputs(stage, states),
                           sources=self.sources_of(stage), out_dir=tmp, log=logger, progress=progress,
                           work_dir=self.store.work_dir(name, key))
        previous = self.catalog.previous_key(name, self.dataset.name, key)
        earlier = self.store.manifest(name, previous) if previous else None
        if previous and earlier:
            ctx.previous = InputArtifact(name, previous, earlier["digest"], self.store.artifact_dir(name, previous), earlier)
        state = StageState(name, RunState.RAN, key)
        try:
            logger.info("stage %s key %s (code %s) on %s", name, key, self.code(stage), socket.gethostname())
            known: dict[str, str] = {}
            if stage.spec.fan_out is not None:
                known = self._run_chunks(stage, ctx, input_digests, forced, executor, state)
            load_function(stage.module, stage.function, self.dag.pythonpath)(ctx)
            ctx.report.save()
            seconds = time.perf_counter() - started
            logger.info("finished in %.3f s", seconds)
            handler.close()
            files = hash_tree(tmp, known)
            manifest = {
                "stage": name, "key": key, "digest": content_digest(files),
                "inputs": {i: {"key": states[i].key, "digest": states[i].digest} for i in stage.spec.inputs},
                "sources": {n: {"files": len(s.files), "digest": s.digest} for n, s in ctx.sources.items()},
                "params": ctx.params, "code_version": self.code(stage), "pipeline_version": __version__,
                "files": files, "metrics": ctx.metrics,
                "checks": [r.to_json() for r in evaluate(stage.spec.checks, ctx.metrics)],
                "timings": {"seconds": seconds, "chunks_computed": state.chunks_computed,
                            "chunks_reused": state.chunks_reused},
                "host": socket.gethostname(), "platform": platform.platform(), "python": sys.version.split()[0],
                "created": time.time(), "run_id": run_id,
            }
            self.store.publish(tmp, manifest)
            self.catalog.record_artifact(manifest, run_id)
            shutil.rmtree(ctx.work_dir, ignore_errors=True)
            state.digest, state.seconds = manifest["digest"], seconds
            return state, manifest
        except UserError:
            handler.close()
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        except Exception as exc:
            cause = disk_full_cause(exc)
            if cause is not None:
                # a full disk: one message and no artifact. Nothing is kept in failed/ (there is no room for
                # it); the tmp folder goes first, so that the catalog has room to record the failure
                handler.close()
                shutil.rmtree(tmp, ignore_errors=True)
                raise disk_full_error(name, cause, tmp) from None
            logger.error("stage failed:\n%s", traceback.format_exc())
            handler.close()
            failed = self.store.failed_dir(name, key)
            shutil.rmtree(failed, ignore_errors=True)
            failed.mkdir(parents=True)
            shutil.copyfile(tmp / LOG, failed / LOG)
            shutil.rmtree(tmp, ignore_errors=True)
            state.state, state.seconds = RunState.FAILED, time.perf_counter() - started
            state.message = f"{type(exc).__name__}: {exc} (log: {failed / LOG})"
            return state, None
        finally:
            logger.removeHandler(handler)

    def _run_chunks(self, stage: Stage, ctx: StageContext, input_digests: dict[str, str], forced: bool,
                    executor: Executor, state: StageState) -> dict[str, str]:
        """Compute the missing chunks, link every chunk into the artifact; returns their known digests."""
        fan = stage.spec.fan_out
        assert fan is not None
        items = load_function(stage.module, fan.items, self.dag.pythonpath)(ctx)
        chunks = make_chunks(items, fan.chunk_size)
        fixed = {i: d for i, d in input_digests.items() if i not in stage.over}
        sources = {n: s.digest for n, s in ctx.sources.items()}
        code = self.code(stage)
        keys = [chunk_key(stage, code, ctx.params, fixed, sources, [(i.id, i.digest) for i in c]) for c in chunks]
        if len(set(keys)) != len(keys):
            raise UserError(f"stage {stage.name}: items(ctx) returned duplicate items")
        todo = []
        for chunk, ck in zip(chunks, keys):
            final = self.store.chunk_dir(stage.name, ck)
            if forced or not (final / CHUNK_META).exists():
                if forced:
                    shutil.rmtree(final, ignore_errors=True)
                todo.append(ChunkTask(
                    stage=stage.name, module=stage.module, function=fan.chunk, params=ctx.params,
                    inputs={n: (a.key, a.digest, str(a.path)) for n, a in ctx.inputs.items()},
                    sources={n: (str(s.root) if s.root else None, s.files) for n, s in ctx.sources.items()},
                    items=tuple((i.id, i.digest) for i in chunk), key=ck,
                    tmp_root=str(self.store.tmp_root), final_dir=str(final), pythonpath=tuple(self.dag.pythonpath)))
        state.chunks_computed, state.chunks_reused = len(todo), len(chunks) - len(todo)
        ctx.log.info("%d chunks of %d %s items: %d reused, %d to compute on %s", len(chunks), len(items),
                     fan.item, state.chunks_reused, len(todo), executor.name)
        self.observer.chunks_started(stage.name, len(chunks), state.chunks_reused)
        try:
            executor.run(todo, lambda meta: self.observer.chunk_done(stage.name))
        except Exception as exc:
            if disk_full_cause(exc) is not None:  # the executor stopped the other chunks: remove what they left
                for task in todo:
                    for left in self.store.tmp_root.glob(f"chunk-{task.stage}-{task.key}-*"):
                        shutil.rmtree(left, ignore_errors=True)
            raise
        known: dict[str, str] = {}
        for chunk, ck in zip(chunks, keys):
            src = self.store.chunk_dir(stage.name, ck)
            dst = ctx.out_dir / CHUNKS_DIR / ck
            link_tree(src, dst)
            meta = read_chunk_meta(src)
            known.update({f"{CHUNKS_DIR}/{ck}/{rel}": d for rel, d in meta["files"].items()})
            ctx.chunks.append(ChunkResult(ck, chunk, dst, meta["metrics"]))
        return known


def make_chunks(items: list[Item], chunk_size: int) -> list[list[Item]]:
    """Items grouped by `Item.group` (order of first appearance), then cut into runs of chunk_size.

    Grouping keeps chunk boundaries stable: a new take adds only its own chunks.
    """
    groups: dict[str, list[Item]] = {}
    for item in items:
        groups.setdefault(item.group, []).append(item)
    return [g[i:i + chunk_size] for g in groups.values() for i in range(0, len(g), chunk_size)]


def run_summary(run_id: int, states: list[StageState]) -> dict[str, Any]:
    return {"run_id": run_id, "stages": {s.stage: s.to_json() for s in states},
            "ok": all(s.state in DONE for s in states)}
