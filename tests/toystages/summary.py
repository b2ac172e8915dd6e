"""Rounds square's sum down to a multiple of `divisor`: small upstream changes can leave it unchanged."""

from toystages import note_execution, read_number


def run(ctx):
    note_execution("summary")
    total = read_number(ctx.inputs["square"].file("sum.txt"))
    rounded = total // ctx.params["divisor"] * ctx.params["divisor"]
    (ctx.out_dir / "rounded.txt").write_text(f"{rounded}\n")
    ctx.metrics["rounded"] = rounded
    ctx.report.text(f"sum {total} rounded to {rounded}", title="summary")
    ctx.report.table([{"sum": total, "rounded": rounded}], title="figures")
    plot(ctx, [total, rounded])


def plot(ctx, values):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(3, 2))
    ax.bar(range(len(values)), values)
    ctx.report.image("values.png", fig, caption="the numbers")
    plt.close(fig)
