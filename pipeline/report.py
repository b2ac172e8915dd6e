"""`facestudio report`: a static QA site (index with the DAG, a page per stage, run history).

The site needs no server and loads nothing from the network: styles are inline, images are copied in.
A stage's state is the latest run's where that run says more than the plan (failed, blocked, awaiting
approval), with its reason: a stage that stopped the run on bad input names the error, its dependents
name it, and the stages the run never reached say where it stopped. The site only reads the store.
"""

from __future__ import annotations

import html
import json
import shutil
import time
from pathlib import Path
from typing import Any

from jinja2 import Environment, FileSystemLoader, select_autoescape

from .runner import Engine, StageState
from .states import DONE, PRODUCED, RunState, RunStatus
from .store import LOG, REPORT_DIR

TEMPLATES = Path(__file__).parent / "templates"
STATE_COLOURS = {RunState.CACHED: "#2e8540", RunState.RAN: "#1f6fb5", RunState.FAILED: "#c62828",
                 RunState.CHECK_FAILED: "#e65100", RunState.BLOCKED: "#7b1fa2", RunState.STALE: "#b58900",
                 RunState.MISSING: "#8a939c", RunState.AWAITING_APPROVAL: "#b58900"}
LABELS = {RunState.RAN: "rerun", RunState.CHECK_FAILED: "check failed", RunState.AWAITING_APPROVAL: "awaiting approval"}
HISTORY_RUNS = 12


def _when(t: float | None) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t)) if t else "—"


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return json.dumps(v) if not isinstance(v, str) else v


def dag_svg(engine: Engine, states: dict[str, RunState], reasons: dict[str, str] | None = None) -> str:
    """The stage graph in layers by depth, each box linking to its page, coloured by state, its tooltip the reason."""
    reasons = reasons or {}
    dag = engine.dag
    depth: dict[str, int] = {}
    for name in dag.order:
        depth[name] = 1 + max((depth[i] for i in dag.stages[name].spec.inputs), default=-1)
    layers: dict[int, list[str]] = {}
    for name in dag.order:
        layers.setdefault(depth[name], []).append(name)
    w, h, gx, gy = 130, 40, 60, 22
    pos = {n: (20 + d * (w + gx), 20 + i * (h + gy)) for d, names in layers.items() for i, n in enumerate(names)}
    width = 40 + len(layers) * (w + gx)
    height = 40 + max(len(v) for v in layers.values()) * (h + gy) if layers else 80
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" role="img" aria-label="stage graph">',
             '<defs><marker id="arrow" viewBox="0 0 10 10" refX="10" refY="5" markerWidth="7" markerHeight="7" orient="auto">'
             '<path d="M0,0 L10,5 L0,10 z" fill="#56606b"/></marker></defs>']
    for name in dag.order:
        x2, y2 = pos[name]
        for inp in dag.stages[name].spec.inputs:
            x1, y1 = pos[inp]
            parts.append(f'<line x1="{x1 + w}" y1="{y1 + h / 2}" x2="{x2}" y2="{y2 + h / 2}" '
                         'stroke="#56606b" marker-end="url(#arrow)"/>')
    for name in dag.order:
        x, y = pos[name]
        state = states.get(name, RunState.MISSING)
        label = html.escape(LABELS.get(state, state))
        why = html.escape(reasons.get(name, ""))
        parts.append(f'<a href="stages/{name}.html"><g class="node s-{state}"><title>{html.escape(name)}: {label}'
                     f'{": " + why if why else ""}</title>'
                     f'<rect x="{x}" y="{y}" width="{w}" height="{h}" rx="6" fill="{STATE_COLOURS[state]}"/>'
                     f'<text x="{x + w / 2}" y="{y + 17}" text-anchor="middle" fill="#fff" font-weight="600">'
                     f'{html.escape(name)}</text>'
                     f'<text x="{x + w / 2}" y="{y + 32}" text-anchor="middle" fill="#fff" font-size="11">{label}</text></g></a>')
    parts.append("</svg>")
    return "".join(parts)


def _checks(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for r in rows:
        css = "pass" if r["passed"] else ("warn" if r["severity"] == "warn" else "fail")
        out.append({**r, "css": css, "value_text": "—" if r["value"] is None else f"{r['value']:.4g}"})
    return out


def _approval(engine: Engine, stage: str, key: str | None) -> dict[str, Any] | None:
    row = engine.catalog.approval(stage, key) if key else None
    if row is None:
        return None
    return {**dict(row), "at_text": _when(row["at"]), "label": {"approve": "approved", "reject": "rejected"}[row["decision"]]}


def _blocks(manifest: dict[str, Any] | None, art_dir: Path | None, site_dir: Path, stage: str) -> list[dict[str, Any]]:
    if manifest is None or art_dir is None or not (art_dir / REPORT_DIR / "report.json").exists():
        return []
    blocks = json.loads((art_dir / REPORT_DIR / "report.json").read_text())["blocks"]
    media = site_dir / "stages" / stage
    out = []
    for b in blocks:
        if b["kind"] in ("image", "video"):
            media.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(art_dir / REPORT_DIR / b["file"], media / b["file"])
            out.append({**b, "src": f"{stage}/{b['file']}"})
        elif b["kind"] == "page":
            shutil.copytree(art_dir / REPORT_DIR / b["file"], media / b["file"], dirs_exist_ok=True)
            out.append({**b, "src": f"{stage}/{b['file']}/index.html"})
        elif b["kind"] == "table":
            columns = list(dict.fromkeys(k for row in b["rows"] for k in row))
            out.append({**b, "columns": columns, "rows": [{c: _fmt(row.get(c, "")) for c in columns} for row in b["rows"]]})
        else:
            out.append({**b, "paragraphs": [p for p in b["text"].split("\n\n") if p.strip()]})
    return out


def build_site(engine: Engine, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    (out / "stages").mkdir(exist_ok=True)
    env = Environment(loader=FileSystemLoader(TEMPLATES), autoescape=select_autoescape(["html"]))
    plan = {s.stage: s for s in engine.plan()}
    runs = engine.catalog.runs(limit=HISTORY_RUNS)
    last = runs[0] if runs else None
    last_states = {r["stage"]: r for r in engine.catalog.run_stages(last["id"])} if last else {}
    # a run that ended in error stopped at the stage recorded failed last (catalog.record_stop): bad input or a full
    # disk; a stage that failed on its own does not stop the run
    stopped = [r for r in last_states.values() if r["state"] == RunState.FAILED] \
        if last and last["status"] == RunStatus.ERROR else []
    stopped_at = stopped[-1] if stopped else None
    common = {"dataset": engine.dataset.name, "state_colours": STATE_COLOURS}

    stages = []
    for name in engine.dag.order:
        stage = engine.dag.stages[name]
        planned: StageState = plan[name]
        in_last = last_states.get(name)
        state = planned.state
        if in_last is not None and planned.state == RunState.CACHED and in_last["key"] == planned.key:
            state = RunState(in_last["state"])
        elif in_last is not None and in_last["state"] not in PRODUCED:  # failed, blocked or awaiting approval
            state = RunState(in_last["state"])
        key = planned.key if planned.state == RunState.CACHED else (in_last["key"] if in_last else planned.key)
        manifest = engine.store.manifest(name, key) if key else None
        art_dir = engine.store.artifact_dir(name, key) if manifest else None
        checks = _checks(engine.catalog.check_results(last["id"], name)) if last else []
        if not checks and manifest:
            checks = _checks(manifest["checks"])
        log_path = (art_dir / LOG) if art_dir else (engine.store.failed_dir(name, key) / LOG if key else None)
        log = log_path.read_text(errors="replace") if log_path and log_path.exists() else "(no log)"
        message = (in_last["message"] if in_last else "") or planned.message
        if stopped_at is not None and in_last is None and state not in DONE and last["status"] == RunStatus.ERROR:
            note = f"not run: the latest run stopped at {stopped_at['stage']} ({stopped_at['message']})"
            message = f"{message}; {note}" if message else note
        stages.append({
            "name": name, "description": stage.spec.description, "state": state, "state_label": LABELS.get(state, state),
            "key": key, "manifest": manifest, "created": _when(manifest["created"]) if manifest else "",
            "message": message,
            "checks": checks, "approval": _approval(engine, name, key),
            "seconds": manifest["timings"]["seconds"] if manifest else None,
            "metrics": sorted((k, _fmt(v)) for k, v in (manifest or {}).get("metrics", {}).items()),
            "params": sorted((k, _fmt(v)) for k, v in (manifest["params"] if manifest else engine.dataset.params[name]).items()),
            "inputs": [{"name": n, **v} for n, v in (manifest or {}).get("inputs", {}).items()],
            "sources": sorted((manifest or {}).get("sources", {}).items()),
            "blocks": _blocks(manifest, art_dir, out, name), "log": log,
        })
    run_info = {**dict(last), "started_text": _when(last["started"])} if last else None
    (out / "index.html").write_text(env.get_template("index.html").render(
        title="pipeline", root="", stages=stages, run=run_info, written=_when(time.time()),
        dag_svg=dag_svg(engine, {s["name"]: s["state"] for s in stages}, {s["name"]: s["message"] for s in stages}),
        **common))
    for s in stages:
        (out / "stages" / f"{s['name']}.html").write_text(env.get_template("stage.html").render(
            title=s["name"], root="../", s=s, **common))
    _write_history(engine, env, out, runs, common)
    return out / "index.html"


def _write_history(engine: Engine, env: Environment, out: Path, runs: list, common: dict[str, Any]) -> None:
    chronological = list(reversed(runs))
    per_run = {r["id"]: {x["stage"]: x for x in engine.catalog.run_stages(r["id"])} for r in chronological}
    rows = [{**dict(r), "started_text": _when(r["started"]),
             "states": {n: per_run[r["id"]][n]["state"] if n in per_run[r["id"]] else "" for n in engine.dag.order}}
            for r in runs]
    tables = []
    for name in engine.dag.order:
        series: dict[str, list[float | None]] = {}
        run_ids = [r["id"] for r in chronological if per_run[r["id"]].get(name) and per_run[r["id"]][name]["key"]]
        for i, rid in enumerate(run_ids):
            metrics = engine.catalog.metrics_of(name, per_run[rid][name]["key"])
            for metric, value in metrics.items():
                series.setdefault(metric, [None] * len(run_ids))[i] = value
        if not series:
            continue
        table_rows = []
        for metric, values in sorted(series.items()):
            cells = [{"text": "—" if v is None else f"{v:.4g}", "changed": i > 0 and v != values[i - 1]}
                     for i, v in enumerate(values)]
            table_rows.append({"name": metric, "cells": cells})
        plot = _history_plot(out, name, run_ids, series) if len(run_ids) > 1 else None
        tables.append({"stage": name, "runs": run_ids, "rows": table_rows, "plot": plot})
    (out / "history.html").write_text(env.get_template("history.html").render(
        title="run history", root="", runs=rows, stage_names=engine.dag.order, metric_tables=tables, **common))


def _history_plot(out: Path, stage: str, run_ids: list[int], series: dict[str, list[float | None]]) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted(series)[:6]
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 2.4), squeeze=False)
    for ax, metric in zip(axes[0], names):
        xs = [r for r, v in zip(run_ids, series[metric]) if v is not None]
        ys = [v for v in series[metric] if v is not None]
        ax.plot(xs, ys, "o-")
        ax.set_title(metric, fontsize=9)
        ax.set_xlabel("run", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    target = out / "stages" / f"history-{stage}.png"
    fig.savefig(target, dpi=90)
    plt.close(fig)
    return f"stages/{target.name}"
