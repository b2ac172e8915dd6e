"""The QA site: every link resolves, a real browser sees no errors, sign-off round-trips."""

from __future__ import annotations

import os
import shutil
from html.parser import HTMLParser
from pathlib import Path

import pytest
from conftest import REPO


class _Refs(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.refs: list[tuple[str, str]] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        for name, value in attrs:
            if name in ("href", "src") and value is not None:
                self.refs.append((tag, value))


def _refs(page: Path) -> list[tuple[str, str]]:
    parser = _Refs()
    parser.feed(page.read_text())
    return parser.refs


def _site(toy, name: str = "site") -> Path:
    out = toy.root / name
    toy.fs("report", "--dataset", str(toy.spec), "--store", str(toy.store), "--out", str(out))
    return out


def test_every_link_and_image_resolves_and_nothing_is_external(toy):
    toy.run()
    toy.write_spec({"name": "toy", "dag": "dag.yaml", "sources": {"data": "data"}, "params": {"square": {"power": 3}}})
    toy.run()
    site = _site(toy)
    pages = sorted(site.rglob("*.html"))
    assert {p.relative_to(site).as_posix() for p in pages} >= {"index.html", "history.html", "stages/summary.html",
                                                               "stages/square.html", "stages/ingest.html"}
    images = 0
    for page in pages:
        for tag, ref in _refs(page):
            assert not ref.startswith(("http:", "https:", "//")), f"{page}: external resource {ref}"
            target = (page.parent / ref.split("#")[0]).resolve()
            assert target.is_file(), f"{page}: {tag} {ref} does not resolve"
            images += tag == "img"
    assert images >= 3  # the toy summary's plot and the history plots
    index = (site / "index.html").read_text()
    assert index.count('<g class="node s-') == 5 and "s-ran" in index
    history = (site / "history.html").read_text()
    assert 'class="num changed">2.252e+05' in history  # sum of cubes differs from the sum of squares


def test_failed_stage_and_its_log_show_on_the_page(toy):
    import copy

    from conftest import TOY_DAG

    dag = copy.deepcopy(TOY_DAG)
    dag["stages"]["side"]["run"] = "toystages.failing:run"
    toy.write_dag(dag)
    toy.run(check=False)
    site = _site(toy)
    page = (site / "stages" / "side.html").read_text()
    assert "s-failed" in page and "RuntimeError: toy failure" in page
    assert 'g class="node s-failed"' in (site / "index.html").read_text()


def test_approve_and_reject_round_trip_through_the_catalog(toy):
    toy.run()
    args = ["--dataset", str(toy.spec), "--store", str(toy.store)]
    toy.fs("qa", "approve", "summary", *args, "--note", "sum checked by hand")
    page = (_site(toy) / "stages" / "summary.html").read_text()
    assert "approved</b>" in page and "sum checked by hand" in page
    toy.fs("qa", "reject", "summary", *args, "--note", "rounding looks wrong")
    site = _site(toy, "site2")
    page = (site / "stages" / "summary.html").read_text()
    assert "rejected</b>" in page and "rounding looks wrong" in page
    assert 'class="reject">rejected' in (site / "index.html").read_text()
    import sqlite3

    rows = sqlite3.connect(toy.store / "catalog.sqlite").execute(
        "SELECT decision, note FROM approvals WHERE stage='summary' ORDER BY id").fetchall()
    assert rows == [("approve", "sum checked by hand"), ("reject", "rounding looks wrong")]


def test_required_approval_holds_dependents(toy):
    toy.write_spec({"name": "toy", "dag": "dag.yaml", "sources": {"data": "data"}, "require_approval": ["summary"]})
    held = toy.run(check=False)
    assert held["stages"]["final"]["state"] == "awaiting_approval"
    assert "facestudio qa approve summary" in held["stages"]["final"]["message"]
    toy.fs("qa", "reject", "summary", "--dataset", str(toy.spec), "--store", str(toy.store), "--note", "no")
    assert toy.run(check=False)["stages"]["final"]["state"] == "awaiting_approval"
    toy.fs("qa", "approve", "summary", "--dataset", str(toy.spec), "--store", str(toy.store), "--note", "ok")
    approved = toy.run()
    assert approved["stages"]["final"]["state"] == "ran"
    assert toy.run()["stages"]["final"]["state"] == "cached"  # the approval holds for that version, run after run
    # a new version of summary (another divisor: another key, other output) needs a review of its own
    toy.write_spec({"name": "toy", "dag": "dag.yaml", "sources": {"data": "data"}, "require_approval": ["summary"],
                    "params": {"summary": {"divisor": 100}}})
    changed = toy.run(check=False)
    new_key = changed["stages"]["summary"]["key"]
    assert changed["stages"]["summary"]["state"] == "ran" and new_key != approved["stages"]["summary"]["key"]
    assert changed["stages"]["final"]["state"] == "awaiting_approval"
    assert f"summary {new_key} needs a QA approval" in changed["stages"]["final"]["message"]
    assert not changed["ok"]
    toy.fs("qa", "approve", "summary", "--dataset", str(toy.spec), "--store", str(toy.store), "--note", "new divisor ok")
    again = toy.run()
    assert again["stages"]["final"]["state"] == "ran"
    assert (toy.store / "final" / again["stages"]["final"]["key"] / "final.txt").read_text() == "final 5500\n"


def _chromium_available() -> bool:
    return bool(shutil.which("chromium") and shutil.which("chromedriver"))


@pytest.mark.browser
def test_site_in_a_real_browser(toy):
    if not _chromium_available():
        if os.environ.get("CI"):
            pytest.fail("chromium + chromium-driver are missing: `make setup` installs them as root")
        pytest.skip("chromium and chromedriver are not installed")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    toy.run()
    site = _site(toy)
    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium")
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--no-first-run", f"--user-data-dir={toy.root / 'chrome-profile'}", "--window-size=1280,1000"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=options, service=Service(shutil.which("chromedriver")))
    shots = REPO / "test-output"
    shots.mkdir(exist_ok=True)
    try:
        for page in ("index.html", "stages/summary.html", "history.html"):
            driver.get((site / page).as_uri())
            broken = driver.execute_script(
                "return Array.from(document.images).filter(i => !i.complete || i.naturalWidth === 0).map(i => i.src)")
            assert broken == [], f"{page}: broken images {broken}"
            errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
            assert errors == [], f"{page}: console errors {errors}"
            shot = shots / f"report-{page.replace('/', '-')}.png"
            driver.save_screenshot(str(shot))
            print(f"screenshot: {shot}")
            assert shot.stat().st_size > 10_000
        driver.get((site / "index.html").as_uri())
        driver.find_element("link text", "summary").click()
        assert driver.current_url.endswith("stages/summary.html")
        assert driver.find_element("css selector", "figure img").get_property("naturalWidth") > 100
    finally:
        driver.quit()


def test_site_for_the_tiny_end_to_end_run(tiny, tmp_path):
    from conftest import facestudio

    out = tmp_path / "site"
    facestudio("report", "--dataset", "datasets/tiny.yaml", "--store", str(tiny.store), "--out", str(out))
    pages = sorted(out.rglob("*.html"))
    assert {p.name for p in pages} >= {"index.html", "history.html", "capture.html", "facemodel.html", "calibrate.html",
                                       "annotations.html"}
    images = 0
    for page in pages:
        for tag, ref in _refs(page):
            assert not ref.startswith(("http:", "https:", "//")), f"{page}: external resource {ref}"
            assert (page.parent / ref.split("#")[0]).resolve().is_file(), f"{page}: {tag} {ref} does not resolve"
            images += tag == "img"
    assert images >= 12  # contact sheet, mouth strip, boards, facemodel plots, calibration figures, timelines
    assert "contact_sheet.jpg" in (out / "stages" / "capture.html").read_text()
