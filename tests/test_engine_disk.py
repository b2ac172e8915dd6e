"""A full disk (issue 12): every write is checked, and a full disk is one clear message and no artifact.

The store sits on a tiny tmpfs, mounted as root in a private mount namespace (`unshare -m`); every command of a
test runs inside that namespace, since the filesystem goes with it. Skipped where that is not permitted.
"""

from __future__ import annotations

import copy
import json
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO, TOY_DAG, ToyProject

TINY_FS = "384k"  # room for the catalog and ingest, not for bulk's 2.5 MiB
BULK = {"run": "toystages.bulk:run", "inputs": ["ingest"], "params": {"size": 65536, "files": 40, "kind": "bytes"}}
AFTER = {"run": "toystages.side:run", "inputs": ["ingest", "bulk"]}  # depends on bulk: blocked by its failure


def _said(text: str) -> str:
    return " ".join(text.split())


def _on_tiny_fs(toy: ToyProject, run_args: list[str]) -> dict:
    """`facestudio run` then `status --json` with the store on a fresh tmpfs of TINY_FS; what they said, and the
    store's files afterwards (relative paths), read inside the namespace before the filesystem goes."""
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
    ds = ["--dataset", str(toy.spec), "--store", str(toy.store)]
    script = f'''mount -t tmpfs -o size={TINY_FS} tmpfs "$STORE" || exit 97
"$PY" -m pipeline.cli run {" ".join(ds)} {" ".join(run_args)} > "$OUT/run.out" 2> "$OUT/run.err"
echo $? > "$OUT/run.rc"
"$PY" -m pipeline.cli status {" ".join(ds)} --json > "$OUT/status.json" 2> "$OUT/status.err"
(cd "$STORE" && find . -mindepth 1) > "$OUT/files.txt"
'''
    env = {**os.environ, "TOY_LOG": str(toy.log), "PYTHONUNBUFFERED": "1", "STORE": str(toy.store),
           "PY": sys.executable, "OUT": str(out), "COLUMNS": "400"}
    proc = subprocess.run([unshare, "-m", "sh", "-c", script], cwd=toy.root, env=env, capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr
    assert not any(toy.store.iterdir()), "the tmpfs leaked out of its namespace"
    return {"rc": int((out / "run.rc").read_text()), "said": (out / "run.out").read_text() + (out / "run.err").read_text(),
            "status": json.loads((out / "status.json").read_text()),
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


def _bulk_toy(toy: ToyProject, bulk: dict) -> None:
    dag = copy.deepcopy(TOY_DAG)
    dag["stages"] = {"ingest": dag["stages"]["ingest"], "bulk": bulk, "after": AFTER}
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
