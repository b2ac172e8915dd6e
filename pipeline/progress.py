"""Progress bars and per-stage lines for `facestudio run`, drawn with rich."""

from __future__ import annotations

from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

from .runner import Observer, StageState
from .states import RunState

# What a run can make of a stage; `stale` and `missing` are plan states only.
MARK = {RunState.CACHED: "[green]cached[/]", RunState.RAN: "[cyan]ran[/]", RunState.FAILED: "[red bold]FAILED[/]",
        RunState.CHECK_FAILED: "[red]check failed[/]", RunState.BLOCKED: "[magenta]blocked[/]",
        RunState.AWAITING_APPROVAL: "[yellow]awaiting approval[/]"}


class RichObserver(Observer):
    def __init__(self, console: Console, quiet: bool = False):
        self.console = console
        self.quiet = quiet
        self.bars = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                             TimeElapsedColumn(), console=console, transient=True, disable=quiet)
        self.stage_task: TaskID | None = None
        self.work_task: TaskID | None = None

    def __enter__(self) -> RichObserver:
        self.bars.start()
        return self

    def __exit__(self, *_: Any) -> None:
        self.bars.stop()

    def stage_started(self, stage: str, index: int, total: int) -> None:
        if self.stage_task is None:
            self.stage_task = self.bars.add_task("stages", total=total)
        self.bars.update(self.stage_task, completed=index, description=f"stage {stage}")

    def _work(self, description: str, total: int, completed: int) -> None:
        if self.work_task is None:
            self.work_task = self.bars.add_task(description, total=total, completed=completed)
        else:
            self.bars.reset(self.work_task, total=total, completed=completed, description=description)
        self.bars.update(self.work_task, visible=True)

    def chunks_started(self, stage: str, total: int, reused: int) -> None:
        self._work(f"  {stage} chunks", total, reused)

    def chunk_done(self, stage: str) -> None:
        if self.work_task is not None:
            self.bars.advance(self.work_task)

    def stage_progress(self, stage: str, description: str, done: int, total: int) -> None:
        if done == 0:
            self._work(f"  {stage}: {description}", total, 0)
        elif self.work_task is not None:
            self.bars.update(self.work_task, completed=done)

    def stage_finished(self, state: StageState) -> None:
        if self.work_task is not None:
            self.bars.update(self.work_task, visible=False)
        if self.stage_task is not None:
            self.bars.advance(self.stage_task)
        if self.quiet:
            return
        extra = ""
        if state.chunks_computed or state.chunks_reused:
            extra = f", chunks {state.chunks_computed} computed / {state.chunks_reused} reused"
        warn = [c for c in state.checks if not c["passed"] and c["severity"] == "warn"]
        self.console.print(f"{state.stage:<14} {MARK.get(state.state, state.state)} {state.key or ''}"
                           + (f" {state.seconds:.2f} s" if state.state == RunState.RAN else "") + extra
                           + "".join(f"\n  [yellow]warn[/] {escape(c['message'])}" for c in warn))
