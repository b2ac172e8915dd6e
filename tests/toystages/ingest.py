"""Source stage: copies every number of the `data` source into items/, scaled."""

from toystages import note_execution, read_number


def run(ctx):
    note_execution("ingest")
    total = 0
    for rel in ctx.sources["data"].files:
        value = read_number(ctx.sources["data"].path(rel)) * ctx.params["scale"]
        target = ctx.out_dir / "items" / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(f"{value}\n")
        total += value
    (ctx.out_dir / "total.txt").write_text(f"{total}\n")
    ctx.metrics["items"] = len(ctx.sources["data"].files)
