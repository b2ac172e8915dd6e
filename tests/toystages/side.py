"""An independent branch off ingest."""

from toystages import note_execution, read_number


def run(ctx):
    note_execution("side")
    (ctx.out_dir / "side.txt").write_text(f"{read_number(ctx.inputs['ingest'].file('total.txt')) + 1}\n")
