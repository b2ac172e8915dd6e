"""Cache keys, reruns and short-circuits of the engine, on toy stages through the real CLI."""

from __future__ import annotations

import json

from conftest import ran


def test_first_run_computes_everything_and_rerun_nothing(toy):
    first = toy.run()
    assert first["ok"]
    assert ran(first) == {"ingest", "square", "side", "summary", "final"}
    assert first["stages"]["square"]["chunks_computed"] == 6  # takes a and b, 5 items each, chunks of 2
    assert (toy.store / "final" / first["stages"]["final"]["key"] / "final.txt").read_text() == "final 5550\n"
    toy.executions()
    second = toy.run()
    assert ran(second) == set()
    assert toy.executions() == []
    assert set(toy.status().values()) == {"cached"}


def test_param_change_reruns_that_stage_and_dependents(toy):
    toy.run()
    toy.write_spec({"name": "toy", "dag": "dag.yaml", "sources": {"data": "data"}, "params": {"square": {"power": 3}}})
    assert toy.status() == {"ingest": "cached", "square": "stale", "side": "cached", "summary": "stale", "final": "stale"}
    why = json.loads(toy.fs("status", "--dataset", str(toy.spec), "--store", str(toy.store), "--json").stdout)["stages"]
    assert why["square"]["message"].endswith(": params power")
    assert why["summary"]["message"] == "waits for square"
    toy.executions()
    again = toy.run()
    assert ran(again) == {"square", "summary", "final"}
    assert again["stages"]["square"]["chunks_computed"] == 6
    assert "ingest" not in toy.executions()


def test_code_change_reruns_only_that_stage(toy):
    toy.run()
    side = toy.root / "toystages" / "side.py"
    side.write_text(side.read_text() + "\n# a comment is a code change\n")
    why = json.loads(toy.fs("status", "--dataset", str(toy.spec), "--store", str(toy.store), "--json").stdout)["stages"]
    assert why["side"]["state"] == "stale" and why["side"]["message"].endswith(": code")
    assert ran(toy.run()) == {"side"}


def test_code_change_with_identical_output_stops_propagation(toy):
    toy.run()
    summary = toy.root / "toystages" / "summary.py"
    summary.write_text(summary.read_text().replace("rounded = total", "rounded = 0 + total"))
    again = toy.run()
    assert ran(again) == {"summary"}
    assert again["stages"]["final"]["state"] == "cached"


def test_new_fan_out_code_with_identical_output_keeps_downstream_keys(toy):
    """Every chunk reruns under a new chunk key and makes the same files: downstream is not made again."""
    first = toy.run()
    square = toy.root / "toystages" / "square.py"
    square.write_text(square.read_text().replace("value ** ctx.params['power']", "value ** int(ctx.params['power'])"))
    toy.executions()
    again = toy.run()
    assert ran(again) == {"square"} and again["stages"]["square"]["chunks_reused"] == 0
    assert again["stages"]["square"]["chunks_computed"] == first["stages"]["square"]["chunks_computed"] == 6
    assert again["stages"]["square"]["key"] != first["stages"]["square"]["key"]
    assert again["stages"]["square"]["digest"] == first["stages"]["square"]["digest"]
    assert {s: again["stages"][s]["key"] for s in ("summary", "final")} == \
           {s: first["stages"][s]["key"] for s in ("summary", "final")}
    assert {e.split()[0] for e in toy.executions()} == {"square.chunk", "square"}  # its chunks and its gather only


def test_input_file_change_reruns_one_chunk(toy):
    first = toy.run()
    toy.set_number("a", 3, 4)
    why = json.loads(toy.fs("status", "--dataset", str(toy.spec), "--store", str(toy.store), "--json").stdout)["stages"]
    assert why["ingest"]["message"].endswith(": source data")
    toy.executions()
    again = toy.run()
    assert ran(again) == {"ingest", "square", "side", "summary", "final"}
    assert again["stages"]["square"]["chunks_computed"] == 1
    assert again["stages"]["square"]["chunks_reused"] == 5
    assert [e for e in toy.executions() if e.startswith("square.chunk")] == ["square.chunk takes/a/3 takes/a/4"]
    assert again["stages"]["final"]["digest"] != first["stages"]["final"]["digest"]


def test_identical_output_keeps_downstream_keys(toy):
    first = toy.run()
    toy.set_number("a", 1, 2)  # sum of squares 5555 -> 5558: rounded to tens it stays 5550
    again = toy.run()
    assert ran(again) == {"ingest", "square", "side", "summary"}
    assert again["stages"]["summary"]["digest"] == first["stages"]["summary"]["digest"]
    assert again["stages"]["final"]["key"] == first["stages"]["final"]["key"]
    assert again["stages"]["final"]["state"] == "cached"


def test_cosmetic_spec_change_reruns_nothing(toy):
    toy.run()
    toy.spec.write_text("# the toy dataset, reformatted\nsources:\n  data: data   # numbers\ndag: dag.yaml\nname: toy\n")
    dag = (toy.root / "dag.yaml").read_text()
    (toy.root / "dag.yaml").write_text("# stage graph\n" + dag)
    assert set(toy.status().values()) == {"cached"}
    assert ran(toy.run()) == set()


def test_adding_items_computes_only_new_chunks(toy):
    toy.run()
    for n in range(1, 4):
        toy.set_number("c", n, n)
    toy.executions()
    again = toy.run()
    assert again["stages"]["square"]["chunks_computed"] == 2
    assert again["stages"]["square"]["chunks_reused"] == 6
    assert sorted(e for e in toy.executions() if e.startswith("square.chunk")) == ["square.chunk takes/c/1 takes/c/2",
                                                                                  "square.chunk takes/c/3"]


def test_until_and_force(toy):
    partial = toy.run("--until", "square")
    assert set(partial["stages"]) == {"ingest", "square"}
    assert toy.status()["summary"] == "missing"
    full = toy.run()
    assert ran(full) == {"side", "summary", "final"}
    forced = toy.run("--force", "square")
    assert ran(forced) == {"square"}  # identical output: nothing downstream reruns
    assert forced["stages"]["square"]["chunks_computed"] == 6
    assert forced["stages"]["square"]["digest"] == full["stages"]["square"]["digest"]


def test_show_and_lineage(toy):
    toy.run()
    shown = json.loads(toy.fs("show", "summary", "--dataset", str(toy.spec), "--store", str(toy.store), "--json").stdout)
    assert shown["metrics"]["rounded"] == 5550
    assert shown["inputs"]["square"]["key"] == toy.run()["stages"]["square"]["key"]
    assert shown["checks"][0]["passed"] is True
    assert "log.txt" in shown["files"] and "report/report.json" in shown["files"]
    tree = json.loads(toy.fs("lineage", "final", "--dataset", str(toy.spec), "--store", str(toy.store), "--json").stdout)
    keys = {name: state["key"] for name, state in toy.run()["stages"].items()}
    chain = [tree]  # final <- summary <- square <- ingest: each node has exactly one input, down to the root
    for _ in range(len(keys)):  # bounded: a lineage that loops cannot hang the test
        if not chain[-1]["inputs"]:
            break
        assert len(chain[-1]["inputs"]) == 1, chain[-1]
        chain.append(chain[-1]["inputs"][0])
    assert [(n["stage"], n["key"]) for n in chain] == [(s, keys[s]) for s in ("final", "summary", "square", "ingest")]
    root = chain[-1]
    assert root["inputs"] == []  # the chain ends at ingest, which reads only its source
    assert root["sources"]["data"]["files"] == 10
    assert all(n["sources"] == {} for n in chain[:-1])
    human = toy.fs("lineage", "final", "--dataset", str(toy.spec), "--store", str(toy.store)).stdout
    assert "ingest" in human and "10 files" in human


def test_keys_do_not_depend_on_the_project_location(toy, tmp_path):
    import shutil

    first = toy.run()
    moved = tmp_path / "elsewhere"
    shutil.copytree(toy.root / "toystages", moved / "toystages")
    shutil.copytree(toy.root / "data", moved / "data")
    shutil.copy(toy.root / "dag.yaml", moved / "dag.yaml")
    shutil.copy(toy.spec, moved / "toy.yaml")
    from conftest import ToyProject

    other = ToyProject(moved).run()
    assert {k: v["key"] for k, v in other["stages"].items()} == {k: v["key"] for k, v in first["stages"].items()}
