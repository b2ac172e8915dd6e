"""A stage that raises, for failure handling tests."""


def run(ctx):
    ctx.log.info("about to fail")
    raise RuntimeError("toy failure")
