"""Crash safety, the store lock, Dask, failures, checks, verify and gc."""

from __future__ import annotations

import copy
import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time

import pytest
from conftest import TOY_DAG, ToyProject, digests


def _start_slow_run(toy: ToyProject, slow_item: str) -> tuple[subprocess.Popen, str]:
    marker = toy.root / "in-chunk.marker"
    env = {**os.environ, "TOY_LOG": str(toy.log), "TOY_SLOW_MARKER": str(marker), "TOY_SLOW_ITEM": slow_item}
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "run", "--dataset", str(toy.spec), "--store",
                             str(toy.store), "--workers", "1"], cwd=toy.root, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not marker.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.time() < deadline, "the slow chunk never started"
        time.sleep(0.05)
    return proc, str(marker)


def _artifacts(store, stage):
    folder = store / stage
    return sorted(p.name for p in folder.iterdir() if not p.name.startswith(".")) if folder.exists() else []


def test_sigkill_mid_chunk_leaves_no_partial_artifact_and_resumes(toy, tmp_path):
    proc, _ = _start_slow_run(toy, "takes/b/3")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert _artifacts(toy.store, "ingest")  # finished before the kill
    assert _artifacts(toy.store, "square") == []
    finished_chunks = list((toy.store / "square" / ".chunks").iterdir())
    assert len(finished_chunks) == 4  # a/1-2, a/3-4, a/5, b/1-2 were done; b/3-4 was being written

    locked = toy.fs("run", "--dataset", str(toy.spec), "--store", str(toy.store), check=False)
    assert locked.returncode == 2
    assert "stale lock" in locked.stderr and f"pid {proc.pid}" in locked.stderr
    assert "facestudio unlock --store" in locked.stderr
    toy.fs("unlock", "--store", str(toy.store))

    resumed = toy.run()
    assert resumed["stages"]["square"]["chunks_reused"] == 4
    assert resumed["stages"]["square"]["chunks_computed"] == 2
    clean = ToyProject(toy.root)
    clean_store = tmp_path / "clean-store"
    uninterrupted = clean.fs("run", "--dataset", str(toy.spec), "--store", str(clean_store), "--json")
    import json

    assert digests(json.loads(uninterrupted.stdout)) == digests(resumed)
    assert toy.fs("verify", "--store", str(toy.store)).returncode == 0


def test_sigterm_ends_a_run_as_ctrl_c_does(toy):
    proc, _ = _start_slow_run(toy, "takes/a/1")
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "interrupted" in err
    assert not (toy.store / "lock").exists()  # released: the next run needs no unlock
    with sqlite3.connect(toy.store / "catalog.sqlite") as db:
        assert db.execute("SELECT status FROM runs ORDER BY id DESC LIMIT 1").fetchone()[0] != "running"
    assert toy.run()["ok"]


def test_user_text_is_printed_literally(toy):
    toy.run()
    note = "checked [/] and [noise] by hand"
    proc = toy.fs("qa", "approve", "summary", "--dataset", str(toy.spec), "--store", str(toy.store), "--note", note)
    assert note in " ".join(proc.stderr.split())
    assert "Traceback" not in proc.stderr


def test_non_finite_params_are_refused_with_their_line(toy):
    toy.spec.write_text("name: toy\ndag: dag.yaml\nsources: {data: data}\nparams:\n  ingest:\n    scale: .nan\n")
    proc = toy.fs("run", "--dataset", str(toy.spec), "--store", str(toy.store), check=False)
    said = " ".join(proc.stderr.split())
    assert proc.returncode == 2 and "ingest.scale must be a finite number" in said and "toy.yaml:6:" in said, said
    assert "Traceback" not in proc.stderr


def test_second_run_on_a_locked_store_fails_at_once(toy):
    proc, _ = _start_slow_run(toy, "takes/a/1")
    try:
        t0 = time.time()
        second = toy.fs("run", "--dataset", str(toy.spec), "--store", str(toy.store), check=False)
        assert second.returncode == 2
        assert time.time() - t0 < 30
        assert f"locked by pid {proc.pid}" in second.stderr
        refused = toy.fs("unlock", "--store", str(toy.store), check=False)
        assert refused.returncode == 2 and "still running" in refused.stderr
    finally:
        proc.kill()
        proc.wait()


def test_dask_executor_gives_the_same_digests_as_local(toy):
    local = toy.run("--workers", "2")
    toy_dask = ToyProject(toy.root)
    dask_store = toy.root / "dask-store"
    import json

    proc = toy_dask.fs("run", "--dataset", str(toy.spec), "--store", str(dask_store), "--executor", "dask",
                       "--workers", "2", "--json", timeout=300)
    on_dask = json.loads(proc.stdout)
    assert on_dask["stages"]["square"]["chunks_computed"] == 6
    assert digests(on_dask) == digests(local)


def test_failing_stage_blocks_dependents_only(toy):
    dag = copy.deepcopy(TOY_DAG)
    dag["stages"]["side"]["run"] = "toystages.failing:run"
    dag["stages"]["after_side"] = {"run": "toystages.final:run", "inputs": ["side"]}
    toy.write_dag(dag)
    summary = toy.run(check=False)
    assert not summary["ok"]
    assert summary["stages"]["side"]["state"] == "failed"
    assert "toy failure" in summary["stages"]["side"]["message"]
    assert summary["stages"]["after_side"]["state"] == "blocked"
    assert summary["stages"]["final"]["state"] == "ran"
    log = toy.store / "failed" / "side" / summary["stages"]["side"]["key"] / "log.txt"
    assert "RuntimeError: toy failure" in log.read_text()
    assert toy.status()["side"] == "failed"
    assert not list((toy.store / "tmp").iterdir())


def test_a_failing_chunk_stops_the_chunks_still_running(toy, tmp_path):
    """One chunk fails while another sleeps for a minute: the run ends without waiting for the sleeper."""
    marker = tmp_path / "slow"
    items = sorted(p.stem for p in (toy.root / "data" / "takes").rglob("*.txt"))
    env = {"TOY_SLOW_MARKER": str(marker), "TOY_SLOW_ITEM": items[0], "TOY_FAIL_ITEM": items[-1]}
    proc = toy.fs("run", "--dataset", str(toy.spec), "--store", str(toy.store), "--json", "--workers", "2",
                  check=False, env=env, timeout=45)  # the sleeping chunk alone would take 60 s
    summary = json.loads(proc.stdout)
    assert summary["stages"]["square"]["state"] == "failed"
    assert "toy chunk failure" in summary["stages"]["square"]["message"]


def test_error_check_stops_dependents_and_warn_does_not(toy):
    toy.write_spec({"name": "toy", "dag": "dag.yaml", "sources": {"data": "data"}, "params": {"ingest": {"scale": 0}}})
    proc = toy.fs("run", "--dataset", str(toy.spec), "--store", str(toy.store), check=False)
    assert proc.returncode == 1
    assert "rounded > 0: FAILED with rounded = 0" in proc.stderr
    summary = toy.run(check=False)
    assert summary["stages"]["summary"]["state"] == "check_failed"
    assert summary["stages"]["final"]["state"] == "blocked"
    assert "rounded > 0" in summary["stages"]["final"]["message"]
    dag = copy.deepcopy(TOY_DAG)
    dag["stages"]["summary"]["checks"] = [{"check": "rounded > 0", "severity": "warn"}]
    toy.write_dag(dag)
    warned = toy.run()
    assert warned["stages"]["final"]["state"] == "ran"
    assert warned["stages"]["summary"]["checks"][0]["passed"] is False


def test_verify_names_a_corrupted_file(toy):
    summary = toy.run()
    assert toy.fs("verify", "--store", str(toy.store)).returncode == 0
    target = toy.store / "final" / summary["stages"]["final"]["key"] / "final.txt"
    target.write_text("tampered\n")
    proc = toy.fs("verify", "--store", str(toy.store), check=False)
    assert proc.returncode == 1
    assert str(target) in proc.stderr.replace("\n", "") and "corrupted" in proc.stderr


def test_gc_keeps_what_the_latest_run_uses(toy):
    toy.run()
    toy.write_spec({"name": "toy", "dag": "dag.yaml", "sources": {"data": "data"}, "params": {"square": {"power": 3}}})
    latest = toy.run()
    assert len(_artifacts(toy.store, "square")) == 2
    proc = toy.fs("gc", "--store", str(toy.store), "--keep-last", "1")
    assert "removed" in proc.stderr
    assert _artifacts(toy.store, "square") == [latest["stages"]["square"]["key"]]
    assert len(list((toy.store / "square" / ".chunks").iterdir())) == 6
    assert set(toy.status().values()) == {"cached"}
    assert toy.fs("verify", "--store", str(toy.store)).returncode == 0
    assert toy.fs("gc", "--store", str(toy.store), "--keep-last", "0", check=False).returncode == 2


def test_symbolic_links_stay_inside_the_source_folder(toy, tmp_path):
    takes = toy.root / "data" / "takes"
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "1.txt").write_text("7\n")
    (takes / "c").symlink_to(takes / "a", target_is_directory=True)  # inside the folder: followed
    summary = toy.run()
    assert summary["ok"] and summary["stages"]["ingest"]["state"] == "ran"
    assert (toy.store / "ingest" / summary["stages"]["ingest"]["key"] / "items" / "takes" / "c" / "3.txt").read_text() == "3\n"
    for link, target, message in ((takes / "evil", outside, "a symbolic link out of the source folder"),
                                  (takes / "a" / "loop", takes, "a symbolic link loop"),
                                  (takes / "gone", tmp_path / "nothing", "a symbolic link out of the source folder")):
        link.symlink_to(target, target_is_directory=True)
        for command in ("run", "status"):
            proc = toy.fs(command, "--dataset", str(toy.spec), "--store", str(toy.store), check=False)
            said = " ".join((proc.stdout + proc.stderr).split())
            assert proc.returncode == 2 and message in said and f"takes/{link.relative_to(takes)}" in said, (command, said)
            assert "Traceback" not in proc.stderr
        link.unlink()
    assert not list((toy.store / "ingest").glob("*/items/takes/evil"))


def test_a_stage_refuses_an_input_changed_on_disk(toy):
    first = toy.run()
    folder = toy.store / "summary" / first["stages"]["summary"]["key"]
    rel = next(r for r in json.loads((folder / "manifest.json").read_text())["files"] if not r.startswith("report"))
    toy.run("--force", "final")  # untouched inputs: runs
    original = (folder / rel).read_text()
    (folder / rel).write_text("999\n")
    proc = toy.fs("run", "--dataset", str(toy.spec), "--store", str(toy.store), "--force", "final", check=False)
    said = " ".join((proc.stdout + proc.stderr).split())
    assert proc.returncode == 2 and "input summary" in said and f"{rel} was changed after it was made" in said
    assert "facestudio verify" in said and "Traceback" not in proc.stderr
    (folder / rel).write_text(original)  # the same content again (a new mtime): re-hashed, and accepted
    assert toy.run("--force", "final")["ok"]


def test_gc_after_a_failed_run_keeps_the_latest_successful_state(toy):
    first = toy.run()
    number = toy.root / "data" / "takes" / "a" / "3.txt"
    number.write_text("three\n")  # the ingest stage fails on it: the latest run made nothing current
    assert toy.run(check=False)["ok"] is False
    toy.fs("gc", "--store", str(toy.store), "--keep-last", "1")
    for stage, state in first["stages"].items():
        assert _artifacts(toy.store, stage) == [state["key"]], stage
    number.write_text("3\n")  # fixed: everything the successful run made is still there
    assert set(toy.status().values()) == {"cached"}
    assert toy.fs("verify", "--store", str(toy.store)).returncode == 0


def _line_in_stage(text: str, stage: str, needle: str) -> int:
    """The 1-based line of the first line holding `needle` inside stage's block of a dumped dag.yaml."""
    lines = text.splitlines()
    start = lines.index(f"  {stage}:")
    return next(n for n, line in enumerate(lines[start + 1:], start + 2) if needle in line)


CYCLE = ["ingest", "final", "summary", "square"]  # ingest reads final, which reads summary, which reads square, ...


@pytest.mark.parametrize("mutate, expected, where", [
    (lambda d: d["stages"]["final"].update(inputs=["sumary"]), "unknown input 'sumary'", ("final", "- sumary")),
    (lambda d: d["stages"]["ingest"].update(inputs=["final"]), "cycle in the stage graph", None),
    (lambda d: d["stages"]["side"].update(run="toystages.side:nope"), "has no function 'nope'", ("side", "run:")),
    (lambda d: d["stages"]["side"].update(run="toystages.missing:run"), "module 'toystages.missing' not found",
     ("side", "run:")),
    (lambda d: d["stages"]["side"].update(run="no colon"), "must be 'package.module:function'", ("side", "run:")),
    (lambda d: d["stages"]["side"].update(colour="red"), "Extra inputs are not permitted", ("side", "colour: red")),
    (lambda d: d["stages"]["summary"].update(checks=["rounded >> 3"]), "not of the form", ("summary", "- rounded >> 3")),
    (lambda d: d["stages"]["square"]["fan_out"].update(chunk_size=0), "greater than or equal to 1",
     ("square", "chunk_size: 0")),
])
def test_bad_dag_gives_one_clear_error_with_line(toy, mutate, expected, where):
    dag = copy.deepcopy(TOY_DAG)
    mutate(dag)
    toy.write_dag(dag)
    text = (toy.root / "dag.yaml").read_text()
    proc = toy.fs("run", "--dataset", str(toy.spec), "--store", str(toy.store), check=False)
    said = " ".join(proc.stderr.split())
    assert proc.returncode == 2, proc.stderr
    assert expected in said and "Traceback" not in proc.stderr
    if where is None:  # the cycle's path: its stages in input order, from one of them back to it
        found = re.search(r"cycle in the stage graph: (\w+(?: -> \w+)+)", said)
        assert found, said
        path = found.group(1).split(" -> ")
        assert path[0] == path[-1] and len(path) == len(CYCLE) + 1, path
        turn = CYCLE.index(path[0])
        assert path[:-1] == CYCLE[turn:] + CYCLE[:turn], path
        where = (path[0], "inputs:")  # the line of the inputs that close the cycle
    line = _line_in_stage(text, *where)
    assert f"dag.yaml:{line}: " in said, (line, said)
    assert len(re.findall(r"dag\.yaml:\d+:", said)) == 1, said  # one error, one line
    assert not toy.store.exists()


@pytest.mark.parametrize("spec_text, expected", [
    ("name: toy\ndag: dag.yaml\nsources: {data: data}\nparams:\n  square: {power: two}\n",
     "toy.yaml:5: param square.power must be int"),
    ("name: toy\ndag: dag.yaml\nsources: {data: data}\nparams:\n  square: {powr: 2}\n", "has no param 'powr'"),
    ("name: toy\ndag: dag.yaml\nsources: {data: data}\nparams:\n  nostage: {a: 1}\n", "params for unknown stage 'nostage'"),
    ("name: toy\ndag: dag.yaml\nsources: {data: nowhere}\n", "toy.yaml:3: source 'data':"),
    ("name: toy\ndag: dag.yaml\n", "reads source 'data', which this dataset does not give"),
    ("name: toy\ndag: missing.yaml\nsources: {data: data}\n", "toy.yaml:2: dag file"),
    ("name: [toy\n", "invalid YAML"),
    ("dag: dag.yaml\n", "name: Field required"),
])
def test_bad_dataset_spec_gives_one_clear_error(toy, spec_text, expected):
    toy.spec.write_text(spec_text)
    proc = toy.fs("status", "--dataset", str(toy.spec), "--store", str(toy.store), check=False)
    assert proc.returncode == 2, proc.stderr
    assert expected in proc.stderr
    assert "Traceback" not in proc.stderr


def test_missing_dataset_file(toy):
    proc = toy.fs("run", "--dataset", "nope.yaml", "--store", str(toy.store), check=False)
    assert proc.returncode == 2 and "nope.yaml: no such file" in proc.stderr
