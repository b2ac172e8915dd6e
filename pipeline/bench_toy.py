"""Trivial stages for the engine's own benchmarks: they measure the engine, not the work."""

from __future__ import annotations

from pipeline.context import Item, StageContext


def generate(ctx: StageContext) -> None:
    """Source stage: one item file per source file."""
    items = ctx.out_dir / "items"
    items.mkdir()
    for rel in ctx.sources["numbers"].files:
        (items / rel).write_bytes(ctx.sources["numbers"].path(rel).read_bytes())


def items(ctx: StageContext) -> list[Item]:
    return [Item(rel, d) for rel, d in ctx.inputs["generate"].files.items() if rel.startswith("items/")]


def run_chunk(ctx: StageContext, chunk: list[Item]) -> None:
    for item in chunk:
        (ctx.out_dir / "out.txt").write_text(ctx.inputs["generate"].file(item.id).read_text())


def merge(ctx: StageContext) -> None:
    (ctx.out_dir / "count.txt").write_text(f"{len(ctx.chunks)}\n")


def passthrough(ctx: StageContext) -> None:
    (previous,) = ctx.inputs.values()
    (ctx.out_dir / "count.txt").write_text(previous.file("count.txt").read_text())


def generate_frames(ctx: StageContext) -> None:
    """Source stage of the scale benchmark: `cameras` x `frames` small item files of one take, as a capture
    artifact's frames; named frame first, so that a chunk holds whole frames (every camera of each)."""
    cameras, frames = int(ctx.params["cameras"]), int(ctx.params["frames"])
    take = ctx.out_dir / "items" / "take01"
    take.mkdir(parents=True)
    for frame in range(frames):
        for cam in range(cameras):
            (take / f"{frame:06d}-cam{cam:02d}.txt").write_text(f"{cam} {frame}\n")
