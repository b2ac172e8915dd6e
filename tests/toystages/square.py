"""Fan-out stage: one item per number file of ingest; each chunk raises its numbers to `power`."""

import os
import time
from pathlib import Path

from pipeline.context import Item
from toystages import note_execution, read_number


def items(ctx):
    files = ctx.inputs["ingest"].files
    return [Item(rel[len("items/"):-len(".txt")], d) for rel, d in files.items() if rel.startswith("items/")]


def run_chunk(ctx, chunk):
    note_execution("square.chunk " + " ".join(i.id for i in chunk))
    marker = os.environ.get("TOY_SLOW_MARKER")
    for item in chunk:
        value = read_number(ctx.inputs["ingest"].file(f"items/{item.id}.txt"))
        target = ctx.out_dir / f"{item.id}.txt"
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(f"{value ** ctx.params['power']}\n")
        ctx.log.info("item %s -> %s", item.id, value ** ctx.params["power"])
    if any(i.id.endswith(os.environ.get("TOY_FAIL_ITEM", "~")) for i in chunk):
        raise RuntimeError("toy chunk failure")
    if marker and any(i.id.endswith(os.environ.get("TOY_SLOW_ITEM", "~")) for i in chunk):
        Path(marker).write_text("in chunk\n")
        time.sleep(60)
    ctx.metrics["numbers"] = len(chunk)


def run(ctx):
    note_execution("square")
    total = 0
    for chunk in ctx.chunks:
        for item in chunk.items:
            total += read_number(chunk.path / f"{item.id}.txt")
    (ctx.out_dir / "sum.txt").write_text(f"{total}\n")
    ctx.metrics["sum"] = total
    ctx.metrics["chunks"] = len(ctx.chunks)
