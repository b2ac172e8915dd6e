"""Writes `files` files of `size` bytes each (raw bytes, or PNG images through stages.image_io): disk-full tests.

`run` writes them into the stage's artifact; as a fan-out stage (`items`, `run_chunk`), each chunk writes them
for every item of ingest.
"""

import numpy as np

from pipeline.context import Item
from toystages import note_execution


def _write(ctx, folder, label):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for n in range(ctx.params["files"]):
        data = rng.integers(0, 256, ctx.params["size"], dtype=np.uint8)  # random: a PNG cannot compress it
        if ctx.params["kind"] == "png":
            from stages.image_io import write_image

            write_image(folder / f"{label}-{n:03d}.png", data.reshape(-1, 64))
        else:
            with open(folder / f"{label}-{n:03d}.bin", "wb") as f:
                f.write(data.tobytes())
        ctx.log.info("wrote %s %d", label, n)


def items(ctx):
    files = ctx.inputs["ingest"].files
    return [Item(rel[len("items/"):-len(".txt")], d) for rel, d in files.items() if rel.startswith("items/")]


def run_chunk(ctx, chunk):
    note_execution("bulk.chunk " + " ".join(i.id for i in chunk))
    for item in chunk:
        _write(ctx, ctx.out_dir / item.id.replace("/", "-"), "item")


def run(ctx):
    note_execution("bulk")
    if not ctx.chunks:
        _write(ctx, ctx.out_dir / "blobs", "blob")
    ctx.metrics["chunks"] = len(ctx.chunks)
