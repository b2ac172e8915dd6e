"""A full disk (issue 12): every write is checked, and a full disk is one clear message and no artifact.

The store sits on a tiny tmpfs, mounted as root in a private mount namespace (`unshare -m`); every command of a
test runs inside that namespace, since the filesystem goes with it. Skipped where that is not permitted.
"""

from __future__ import annotations

import copy
import html
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, TOY_DAG, ToyProject

TINY_FS = "384k"  # room for the catalog and ingest, not for bulk's 2.5 MiB
BULK = {"run": "toystages.bulk:run", "inputs": ["ingest"], "params": {"size": 65536, "files": 40, "kind": "bytes"}}
AFTER = {"run": "toystages.side:run", "inputs": ["ingest", "bulk"]}  # depends on bulk: blocked by its failure
LATER = {"run": "toystages.side:run", "inputs": ["ingest"]}  # after bulk in the order, not depending on it: not reached


def _said(text: str) -> str:
    return " ".join(text.split())


def _in_namespace(toy: ToyProject, script: str) -> Path:
    """Run a shell script in a private mount namespace, with STORE (an empty folder for its tmpfs), PY and OUT set;
    returns OUT, where the script leaves what it found. Skips where a tmpfs cannot be mounted."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    unshare = shutil.which("unshare")
    if unshare is None:
        pytest.skip("no unshare: cannot mount a tiny filesystem")
    toy.store.mkdir()
    probe = subprocess.run([unshare, "-m", "sh", "-c", 'mount -t tmpfs -o size=64k tmpfs "$0"', str(toy.store)],
                           capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {probe.stderr.strip()}")
    out = toy.root / "out"
    out.mkdir()
    env = {**os.environ, "TOY_LOG": str(toy.log), "PYTHONUNBUFFERED": "1", "STORE": str(toy.store),
           "PY": sys.executable, "OUT": str(out), "COLUMNS": "400"}
    proc = subprocess.run([unshare, "-m", "sh", "-c", script], cwd=toy.root, env=env, capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    assert not any(toy.store.iterdir()), "the tmpfs leaked out of its namespace"
    return out


def _on_tiny_fs(toy: ToyProject, run_args: list[str]) -> dict:
    """`facestudio run`, `status --json` and the QA site with the store on a fresh tmpfs of TINY_FS; what they said,
    the site's index and the store's files afterwards (relative paths), read before the filesystem goes."""
    ds = f'--dataset "{toy.spec}" --store "$STORE"'
    out = _in_namespace(toy, f'''mount -t tmpfs -o size={TINY_FS} tmpfs "$STORE" || exit 97
"$PY" -m pipeline.cli run {ds} {" ".join(run_args)} > "$OUT/run.out" 2> "$OUT/run.err"
echo $? > "$OUT/run.rc"
"$PY" -m pipeline.cli status {ds} --json > "$OUT/status.json" 2> "$OUT/status.err"
"$PY" -m pipeline.cli report {ds} --out "$OUT/site" > "$OUT/report.out" 2>&1
(cd "$STORE" && find . -mindepth 1) > "$OUT/files.txt"
''')
    return {"rc": int((out / "run.rc").read_text()), "said": (out / "run.out").read_text() + (out / "run.err").read_text(),
            "status": json.loads((out / "status.json").read_text()),
            "site": out / "site",
            "files": [line[2:] for line in (out / "files.txt").read_text().splitlines()]}


def _full_disk_is_one_message(toy: ToyProject, run_args: list[str]) -> None:
    result = _on_tiny_fs(toy, run_args)
    said = _said(result["said"])
    assert result["rc"] == 2, said
    assert "Traceback" not in result["said"] and "Logging error" not in result["said"], result["said"]
    found = re.findall(r"no space left on device while stage 'bulk' wrote (\S+): free space on (\S+)", said)
    assert len(found) == 1, said  # one message, naming the stage, the file and the filesystem
    wrote, mount = found[0]
    assert wrote.startswith(str(toy.store / "tmp")) and mount == str(toy.store), said
    assert "run again" in said
    files = result["files"]
    assert not [f for f in files if f.startswith("tmp/")], files  # the tmp folder (and the chunks') removed
    assert not [f for f in files if f.startswith("bulk/") and not f.startswith("bulk/.chunks")], files  # no artifact
    assert not [f for f in files if f.startswith("failed/bulk")], files
    assert [f for f in files if re.fullmatch(r"ingest/\w+/manifest\.json", f)], files  # what came before is kept
    bulk = result["status"]["stages"]["bulk"]
    assert bulk["state"] == "failed", bulk
    assert _said(bulk["message"]).startswith("no space left on device while stage 'bulk' wrote "), bulk
    assert result["status"]["stages"]["after"]["state"] == "missing"
    # the QA site: bulk failed with the message, after blocked by it, later never reached as the run stopped at bulk
    pages = {name: _said(html.unescape(re.sub(r"<[^>]+>", " ", (result["site"] / "stages" / f"{name}.html").read_text())))
             for name in ("bulk", "after", "later")}
    assert "no space left on device while stage 'bulk' wrote" in pages["bulk"], pages["bulk"]
    assert "not run: bulk failed (no space left on device" in pages["after"], pages["after"]
    assert "not run: the latest run stopped at bulk (no space left on device" in pages["later"], pages["later"]


def _bulk_toy(toy: ToyProject, bulk: dict) -> None:
    dag = copy.deepcopy(TOY_DAG)
    dag["stages"] = {"ingest": dag["stages"]["ingest"], "bulk": bulk, "after": AFTER, "later": LATER}
    toy.write_dag(dag)


def test_a_full_disk_stops_the_run_with_one_message_and_no_artifact(toy):
    _bulk_toy(toy, BULK)
    _full_disk_is_one_message(toy, ["--workers", "1"])


def test_a_full_disk_in_png_images_written_through_write_image(toy):
    bulk = copy.deepcopy(BULK)
    bulk["params"]["kind"] = "png"
    _bulk_toy(toy, bulk)
    _full_disk_is_one_message(toy, ["--workers", "1"])


@pytest.mark.parametrize("executor", [["--workers", "1"], ["--workers", "2"], ["--executor", "dask", "--workers", "2"]],
                         ids=["inline", "local", "dask"])
def test_a_full_disk_in_a_chunk_is_one_message_inline_in_worker_processes_and_on_dask(toy, executor):
    bulk = {**copy.deepcopy(BULK), "fan_out": {"item": "number", "chunk_size": 2}}
    bulk["params"]["files"] = 8  # per item: 10 items, 5 MiB in all
    _bulk_toy(toy, bulk)
    _full_disk_is_one_message(toy, executor)


# --- write_image ---

def test_write_image_raises_naming_the_path(tmp_path):
    from stages.image_io import write_image

    image = np.zeros((8, 8, 3), np.uint8)
    write_image(tmp_path / "ok.png", image)
    assert (tmp_path / "ok.png").read_bytes()[:4] == b"\x89PNG"
    for path in (tmp_path / "image.xyz",                # no encoder for the extension (cv2.imwrite raises cv2.error)
                 tmp_path / "missing" / "image.png"):   # no such folder (cv2.imwrite returns False)
        with pytest.raises(OSError) as caught:
            write_image(path, image)
        assert caught.value.filename == str(path) and str(path) in str(caught.value)
        assert not path.exists()
    full = tmp_path / "full.png"
    full.symlink_to("/dev/full")  # a device that is always full: cv2.imwrite returns False, nothing more
    with pytest.raises(OSError) as caught:
        write_image(full, image)
    assert caught.value.errno == 28 and caught.value.filename == str(full)


def test_write_image_writes_the_bytes_cv2_imwrite_writes(tmp_path):
    import cv2

    from stages.image_io import write_image

    image = (np.random.default_rng(1).random((32, 48, 3)) * 255).astype(np.uint8)
    for name, params in (("a.png", []), ("b.png", [cv2.IMWRITE_PNG_COMPRESSION, 1]),
                         ("c.jpg", [cv2.IMWRITE_JPEG_QUALITY, 88])):
        assert cv2.imwrite(str(tmp_path / ("cv2-" + name)), image, params)
        write_image(tmp_path / name, image, params)
        assert (tmp_path / name).read_bytes() == (tmp_path / ("cv2-" + name)).read_bytes()


def test_every_image_write_goes_through_write_image():
    bare = []
    for folder in ("stages", "pipeline", "calibration"):
        for path in sorted((REPO / folder).rglob("*.py")):
            if path == REPO / "stages" / "image_io.py":
                continue
            for n, line in enumerate(path.read_text().splitlines(), 1):
                if re.search(r"\bimwrite\b", line.split("#")[0]):
                    bare.append(f"{path.relative_to(REPO)}:{n}: {line.strip()}")
    assert not bare, "cv2.imwrite returns False on failure; use stages.image_io.write_image:\n" + "\n".join(bare)


@pytest.mark.parametrize(("free_kb", "doing"), [(0, "taking the store's lock"), (40, "writing the catalog")],
                         ids=["lock", "catalog"])
def test_a_full_disk_under_the_lock_or_the_catalog_is_one_message(toy, free_kb, doing):
    """A store that fills up outside any stage: with nothing left the lock cannot be written, with a little left
    SQLite cannot grow the catalog. Either is one message and exit 2; with space freed, the next run completes
    and verify finds the store intact."""
    ds = f'--dataset "{toy.spec}" --store "$STORE" --workers 1'
    toy.set_number("a", 9, 9)  # the second run has work to record: ingest and what follows rerun
    number, aside = toy.root / "data" / "takes" / "a" / "9.txt", toy.root / "9.txt"
    number.rename(aside)
    out = _in_namespace(toy, f'''mount -t tmpfs -o size=1m tmpfs "$STORE" || exit 97
"$PY" -m pipeline.cli run {ds} > "$OUT/first.out" 2>&1 || exit 98
avail=$(df -k --output=avail "$STORE" | tail -1)
dd if=/dev/zero of="$STORE/filler" bs=1k count=$((avail - {free_kb})) 2>/dev/null
mv "{aside}" "{number}"
"$PY" -m pipeline.cli run {ds} > "$OUT/full.out" 2>&1
echo $? > "$OUT/full.rc"
rm "$STORE/filler"
"$PY" -m pipeline.cli run {ds} --json > "$OUT/freed.json" 2> "$OUT/freed.err"
"$PY" -m pipeline.cli verify --store "$STORE" > "$OUT/verify.out" 2>&1
echo $? > "$OUT/verify.rc"
''')
    said = (out / "full.out").read_text()
    assert int((out / "full.rc").read_text()) == 2, said
    assert "Traceback" not in said, said
    found = re.findall(rf"no space left on device while {re.escape(doing)} (\S+): free space on (\S+) \(", _said(said))
    assert len(found) == 1, said
    assert found[0][1] == str(toy.store) and found[0][0].startswith(str(toy.store) + "/"), found
    freed = json.loads((out / "freed.json").read_text())
    assert freed["ok"] and freed["stages"]["ingest"]["state"] == "ran", freed
    assert int((out / "verify.rc").read_text()) == 0, (out / "verify.out").read_text()


def test_a_heartbeat_cut_off_by_the_workers_own_shutdown_is_not_logged():
    """The race behind a stack trace after a failed Dask run: a heartbeat in flight while the worker closes."""
    pytest.importorskip("distributed")
    import logging
    from types import SimpleNamespace

    from distributed.core import Status

    from pipeline.dask_quiet import QuietShutdown

    worker = SimpleNamespace(status=Status.running)
    plugin = QuietShutdown()
    plugin.setup(worker)
    logger = logging.getLogger("distributed.worker")
    try:
        def record(message: str) -> logging.LogRecord:
            return logger.makeRecord(logger.name, logging.ERROR, __file__, 1, message, (), None)

        heartbeat = record("Failed to communicate with scheduler during heartbeat.")
        assert plugin.keep(heartbeat)  # a running worker that lost its scheduler: logged
        for status in (Status.closing, Status.closing_gracefully, Status.closed):
            worker.status = status
            assert not plugin.keep(heartbeat), status
            assert plugin.keep(record("Unexpected exception during heartbeat. Closing worker."))  # anything else is
    finally:
        logger.removeFilter(plugin.keep)
