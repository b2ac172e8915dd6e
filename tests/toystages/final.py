"""The end of the chain: reads summary."""

from toystages import note_execution, read_number


def run(ctx):
    note_execution("final")
    value = read_number(ctx.inputs["summary"].file("rounded.txt"))
    (ctx.out_dir / "final.txt").write_text(f"final {value}\n")
    ctx.metrics["final"] = value
