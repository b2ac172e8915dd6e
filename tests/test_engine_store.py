"""The store under stress (issue 12): read-only stores, a damaged catalog and its rebuild, and why a stage stopped.

Every test runs the real command line on the toy project.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import re
import shutil
import socket
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TOY_DAG, ToyProject

PICKY = '''"""Refuses what it reads: a UserError, as a stage does for bad input."""
from pipeline.errors import UserError


def run(ctx):
    raise UserError("take b holds a number out of range")
'''


def _said(proc: subprocess.CompletedProcess) -> str:
    return " ".join((proc.stdout + proc.stderr).split())


def _snapshot(root: Path) -> dict[str, tuple]:
    """Every entry under root: a file's size, mtime and sha256; a folder's mode. Catches any write at all."""
    out: dict[str, tuple] = {}
    for path in sorted(root.rglob("*")):
        st = path.lstat()
        rel = path.relative_to(root).as_posix()
        if stat.S_ISREG(st.st_mode):
            out[rel] = (st.st_size, st.st_mtime_ns, hashlib.sha256(path.read_bytes()).hexdigest())
        else:
            out[rel] = (stat.S_IFMT(st.st_mode), st.st_mtime_ns)
    return out


def _chmod_tree(root: Path, writable: bool) -> None:
    for path in [root, *root.rglob("*")]:
        if path.is_symlink():
            continue
        mode = path.stat().st_mode
        path.chmod(mode | stat.S_IWUSR if writable else mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))


def _read_only_commands(toy: ToyProject, site: Path) -> list[list[str]]:
    ds = ["--dataset", str(toy.spec), "--store", str(toy.store)]
    return [["status", *ds, "--json"], ["show", "summary", *ds], ["lineage", "final", *ds],
            ["report", *ds, "--out", str(site)], ["verify", "--store", str(toy.store)]]


def _write_commands(toy: ToyProject) -> list[list[str]]:
    ds = ["--dataset", str(toy.spec), "--store", str(toy.store)]
    return [["run", *ds], ["qa", "approve", "summary", *ds, "--note", "looked at it"],
            ["gc", "--store", str(toy.store), "--keep-last", "1"], ["rebuild-catalog", "--store", str(toy.store)]]


def test_read_only_commands_write_nothing_into_the_store(toy):
    toy.run()
    (toy.root / "data" / "takes" / "a" / "1.txt").touch()  # a new mtime: status hashes it again, and must not save it
    _chmod_tree(toy.store, writable=False)
    before = _snapshot(toy.store)
    try:
        for args in _read_only_commands(toy, toy.root / "site"):
            proc = toy.fs(*args, check=False)
            assert proc.returncode == 0 and "Traceback" not in proc.stderr, (args, proc.stderr)
        after = _snapshot(toy.store)
    finally:
        _chmod_tree(toy.store, writable=True)
    assert after == before, sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
    assert not [p for p in toy.store.iterdir() if p.name.endswith(("-journal", "-wal", "-shm"))]
    assert (toy.root / "site" / "stages" / "summary.html").exists()


def _read_only_runner(toy: ToyProject):
    """Run the command line with the store on a read-only filesystem: a bind mount remounted read-only in a
    private mount namespace (as root, for whom permissions stop nothing), or the permissions alone otherwise."""
    env = {**os.environ, "TOY_LOG": str(toy.log)}
    cli = [sys.executable, "-m", "pipeline.cli"]
    if os.geteuid() != 0:
        _chmod_tree(toy.store, writable=False)
        return lambda args: subprocess.run([*cli, *args], cwd=toy.root, env=env, capture_output=True, text=True)
    script = 'mount --bind "$0" "$0" && mount -o remount,bind,ro "$0" && exec "$@"'
    unshare = shutil.which("unshare")
    if unshare is None:
        pytest.skip("no unshare: cannot make a read-only filesystem as root")
    probe = subprocess.run([unshare, "-m", "sh", "-c", script + " 2>/dev/null; touch \"$0/x\"", str(toy.store), "true"],
                           capture_output=True, text=True)
    if probe.returncode != 0 or (toy.store / "x").exists():
        pytest.skip(f"cannot remount the store read-only here: {probe.stderr.strip()}")
    return lambda args: subprocess.run([unshare, "-m", "sh", "-c", script, str(toy.store), *cli, *args], cwd=toy.root,
                                       env=env, capture_output=True, text=True)


def test_a_read_only_filesystem_reads_and_refuses_writes_by_name(toy):
    toy.run()
    toy.executions()
    dead = {"host": socket.gethostname(), "pid": 2**22 + 1, "started": 0, "command": "facestudio run"}
    (toy.store / "lock").write_text(json.dumps(dead))  # a dead owner's lock: unlock would remove it
    run = _read_only_runner(toy)
    try:
        for args in _read_only_commands(toy, toy.root / "site"):
            proc = run(args)
            assert proc.returncode == 0 and "Traceback" not in proc.stderr, (args, proc.stderr)
            if args[0] == "status":
                assert {v["state"] for v in json.loads(proc.stdout)["stages"].values()} == {"cached"}
        for args in [*_write_commands(toy), ["unlock", "--store", str(toy.store)]]:
            proc = run(args)
            said = _said(proc)
            assert proc.returncode == 2 and "Traceback" not in proc.stderr, (args, proc.stderr)
            assert f"the store {toy.store} is not writable" in said and f"facestudio {args[0]}" in said, (args, said)
    finally:
        _chmod_tree(toy.store, writable=True)
    assert toy.executions() == []  # nothing ran
    assert json.loads((toy.store / "lock").read_text()) == dead


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty"])
def test_a_damaged_catalog_gives_one_message_naming_it(toy, damage):
    toy.run()
    toy.executions()
    catalog = toy.store / "catalog.sqlite"
    data = catalog.read_bytes()
    catalog.write_bytes({"garbage": b"not a database\n" * 400, "truncated": data[:len(data) // 2], "empty": b""}[damage])
    commands = [*_read_only_commands(toy, toy.root / "site"), *_write_commands(toy)[:3]]
    if damage != "garbage":  # a reader, a writer and verify suffice for the other kinds
        commands = [commands[0], commands[4], commands[5]]
    for args in commands:
        proc = toy.fs(*args, check=False)
        said = _said(proc)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, (args, proc.stderr)
        assert f"{catalog}" in said and f"facestudio rebuild-catalog --store {toy.store}" in said, (args, said)
    assert toy.executions() == []


def _status(toy: ToyProject) -> dict:
    proc = toy.fs("status", "--dataset", str(toy.spec), "--store", str(toy.store), "--json")
    return json.loads(proc.stdout)["stages"]


def test_rebuilt_catalog_gives_the_same_status_and_a_no_op_run(toy):
    dag = copy.deepcopy(TOY_DAG)
    dag["stages"]["broken"] = {"run": "toystages.failing:run", "inputs": ["ingest"]}
    toy.write_dag(dag)
    spec = {"name": "toy", "dag": "dag.yaml", "sources": {"data": "data"}, "require_approval": ["summary"]}
    toy.write_spec(spec)
    assert toy.run(check=False)["stages"]["final"]["state"] == "awaiting_approval"
    toy.fs("qa", "approve", "summary", "--dataset", str(toy.spec), "--store", str(toy.store), "--note", "ok")
    assert toy.run(check=False)["stages"]["final"]["state"] == "ran"
    toy.write_spec({**spec, "params": {"summary": {"divisor": 100}}})  # summary and final stale, not run
    before = _status(toy)
    assert {s["state"] for s in before.values()} == {"cached", "stale", "failed"}
    assert before["summary"]["message"].endswith("params divisor") and before["broken"]["message"]
    toy.executions()

    catalog = toy.store / "catalog.sqlite"
    catalog.write_bytes(b"\x00garbage" * 512)
    proc = toy.fs("rebuild-catalog", "--store", str(toy.store))
    said = _said(proc)
    assert "rebuilt 5 artifacts of 5 stages" in said and "replayed history.jsonl: 2 runs" in said, said
    assert "1 QA decisions" in said and "not rebuilt: the stat cache" in said, said
    aside = list(toy.store.glob("catalog.sqlite.corrupt-*"))
    assert len(aside) == 1 and aside[0].read_bytes() == b"\x00garbage" * 512
    assert _status(toy) == before  # states, keys, messages (why stale, why failed) and seconds

    toy.write_spec(spec)
    again = toy.run("--until", "final")  # the approval came back with the history: final is not held
    assert again["ok"] and {s["state"] for s in again["stages"].values()} == {"cached"}, again
    assert toy.executions() == []


def test_rebuild_without_history_says_what_is_lost_and_gc_keeps_it(toy):
    toy.run()
    toy.write_spec({"name": "toy", "dag": "dag.yaml", "sources": {"data": "data"}, "params": {"square": {"power": 3}}})
    toy.run()
    before = {k: v["state"] for k, v in _status(toy).items()}
    (toy.store / "history.jsonl").unlink()
    (toy.store / "catalog.sqlite").write_bytes(b"")
    said = _said(toy.fs("rebuild-catalog", "--store", str(toy.store)))
    assert "not rebuilt: no history.jsonl" in said and "QA approvals are lost" in said, said
    assert {k: v["state"] for k, v in _status(toy).items()} == before
    artifacts = sorted(p for p in toy.store.glob("*/*") if (p / "manifest.json").exists())
    assert len(artifacts) == 8
    toy.run()  # a no-op run: what it used, gc may judge again
    gc = _said(toy.fs("gc", "--store", str(toy.store), "--keep-last", "1"))
    assert sorted(p for p in toy.store.glob("*/*") if (p / "manifest.json").exists()) == artifacts
    assert "kept 3 artifacts made by runs the catalog has no record of" in gc, gc  # power 2's square, summary, final


def _page(site: Path, stage: str) -> str:
    return re.sub(r"\s+", " ", (site / "stages" / f"{stage}.html").read_text())


def test_site_names_the_bad_input_that_blocked_a_stage(toy):
    toy.run()
    (toy.root / "toystages" / "picky.py").write_text(PICKY)
    dag = copy.deepcopy(TOY_DAG)
    dag["stages"]["summary"]["run"] = "toystages.picky:run"
    toy.write_dag(dag)
    proc = toy.fs("run", "--dataset", str(toy.spec), "--store", str(toy.store), check=False)
    assert proc.returncode == 2 and "take b holds a number out of range" in proc.stderr
    site = toy.root / "site"
    toy.fs("report", "--dataset", str(toy.spec), "--store", str(toy.store), "--out", str(site))
    final = _page(site, "final")
    assert 's-blocked">blocked' in final, final
    assert "not run: summary failed (bad input: take b holds a number out of range)" in final, final
    assert 's-failed">failed' in _page(site, "summary")
    assert "bad input: take b holds a number out of range" in _page(site, "summary")
    index = re.sub(r"\s+", " ", (site / "index.html").read_text())
    assert '<div class="muted reason">not run: summary failed (bad input: take b holds a number out of range)' in index
    status = _status(toy)
    assert status["summary"]["state"] == "failed" and "take b holds" in status["summary"]["message"]


def test_site_names_the_input_changed_on_disk(toy):
    first = toy.run()
    rounded = toy.store / "summary" / first["stages"]["summary"]["key"] / "rounded.txt"
    rounded.write_text("999\n")
    proc = toy.fs("run", "--dataset", str(toy.spec), "--store", str(toy.store), "--force", "final", check=False)
    assert proc.returncode == 2
    site = toy.root / "site"
    toy.fs("report", "--dataset", str(toy.spec), "--store", str(toy.store), "--out", str(site))
    final = _page(site, "final")
    assert 's-failed">failed' in final and "its input summary" in final and "rounded.txt was changed" in final, final
