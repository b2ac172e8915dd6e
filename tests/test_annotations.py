"""The annotations stage: readers of real-world files, validation, ground-truth round trip, cheap reruns."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from conftest import REPO, facestudio

DATA = REPO / "tests" / "data" / "annotations"


def _tiers(path: Path) -> dict:
    from stages.annotation_files import read_annotations

    af = read_annotations(path)
    return {t.name: (t.kind, [(round(s.start, 4), round(s.end, 4), s.label) for s in t.segments]) for t in af.tiers}


LONG = {"phones": ("interval", [(0.0, 0.4, "a"), (0.4, 0.6, 'say "hi"\nand go')]), "events": ("point", [(0.5, 0.5, "blink")])}


@pytest.mark.parametrize("name, expected", [
    ("long_crlf.TextGrid", LONG),  # CRLF, doubled quotes, a label over two lines, a point tier
    ("bom.TextGrid", LONG),
    ("utf16.TextGrid", LONG),
    ("short.TextGrid", {"phones": ("interval", [(0.0, 0.5, "m"), (0.5, 1.0, "a")])}),
    ("old_schema.eaf", {  # ELAN 2.7: an unaligned time slot, subdivision and association child tiers, a CV
        "Phonemes": ("interval", [(0.0, 0.2, "m"), (0.2, 0.4, "a")]),
        "Expressions": ("interval", [(0.4, 0.6, "smile")]),
        "parts": ("interval", [(0.2, 0.3, "x"), (0.3, 0.4, "y")]),
        "gloss": ("interval", [(0.0, 0.2, "lips closed")])}),
    ("audacity.txt", {"audacity": ("interval", [(0.0, 0.2, "m"), (0.2, 0.4, "a")])}),  # with frequency lines
    ("labels.csv", {"labels": ("interval", [(0.0, 0.2, "b"), (0.2, 0.4, "E")])}),
])
def test_readers(name, expected):
    assert _tiers(DATA / name) == expected


def test_label_mapping_accepts_disc_sampa_ipa():
    from stages.labels import load_label_table

    table = load_label_table(REPO / "datasets" / "visemes.yaml")
    assert table.map_label("m") == "P" and table.map_label("z") == "S" and table.map_label("S") == "$"
    assert table.map_label("a:", "sampa") == "A" and table.map_label("ʃ", "ipa") == "$" and table.map_label("ʊ", "ipa") == "U"
    assert table.map_label("<Smile>") == "<smile>" and table.map_label("smile") == "<smile>"
    assert table.map_label("hello") is None
    assert len(table.labels) == 19 and table.label_id("<idle>") == 18


def _write(fmt: str, folder: Path, segments: list[tuple[float, float, str]], duration: float = 2.0) -> Path:
    """A hand-made file of one tier 'phonemes' in the given format, written without any validation."""
    if fmt == "eaf":
        from stages.annotation_files import Interval, write_eaf

        path = folder / "take.eaf"
        write_eaf(path, {"phonemes": [Interval(*s) for s in segments]})
    elif fmt == "textgrid":
        path = folder / "take.TextGrid"
        items = "".join(f'        intervals [{i}]:\n            xmin = {a}\n            xmax = {b}\n            text = "{t}"\n'
                        for i, (a, b, t) in enumerate(segments, 1))
        path.write_text('File type = "ooTextFile"\nObject class = "TextGrid"\n\nxmin = 0\n'
                        f"xmax = {duration}\ntiers? <exists>\nsize = 1\nitem []:\n    item [1]:\n"
                        '        class = "IntervalTier"\n        name = "phonemes"\n'
                        f"        xmin = 0\n        xmax = {duration}\n"
                        f"        intervals: size = {len(segments)}\n{items}")
    elif fmt == "csv":
        path = folder / "phonemes.csv"
        path.write_text("start,end,label\n" + "".join(f"{a},{b},{t}\n" for a, b, t in segments))
    else:
        path = folder / "phonemes.txt"
        path.write_text("".join(f"{a}\t{b}\t{t}\n" for a, b, t in segments))
    return path


ERRORS = {
    "unknown label": ([(0.0, 0.2, "m"), (0.2, 0.4, "Q2")], "unknown label 'Q2' (closest known label: 'Q')"),
    "overlap": ([(0.0, 0.24, "m"), (0.2, 0.4, "a")], "overlaps the segment 'm' (0.000-0.240 s)"),
    "negative duration": ([(0.0, 0.2, "m"), (0.6, 0.4, "a")], "negative duration"),
    "empty label": ([(0.0, 0.2, "m"), (0.2, 0.4, " ")], "empty label"),
    "outside the take": ([(0.0, 0.2, "m"), (1.8, 2.4, "a")], "lies outside the take (0 .. 2.000 s)"),
    "fps mismatch": ([(i / 30, (i + 1) / 30, "m a t".split()[i % 3]) for i in range(1, 20, 2)],
                     "off the 25 fps frame grid (they fit 30 fps)"),
}
SKIP = {("textgrid", "empty label"): "an empty TextGrid interval is a gap, not an error",
        ("textgrid", "negative duration"): "checked below: praatio refuses such a file as unreadable",
        ("textgrid", "overlap"): "checked below: praatio, like Praat, refuses overlapping intervals",
        ("eaf", "negative duration"): "ELAN cannot store a segment that ends before it starts"}
# A CSV file, an Audacity track and an .eaf file without media state no duration: only the stage knows the take's
# length (its frames / fps), so "outside the take" is tested there for them (test_the_stage_checks_segments_...).
NO_DURATION = ("eaf", "csv", "audacity")
CASES = [(fmt, error) for error in ERRORS for fmt in ("eaf", "textgrid", "csv", "audacity")
         if not (error == "outside the take" and fmt in NO_DURATION)]


@pytest.mark.parametrize("fmt, error", CASES, ids=[f"{e}-{f}" for f, e in CASES])
def test_each_validation_error_in_each_format(tmp_path, fmt, error):
    if (fmt, error) in SKIP:
        pytest.skip(SKIP[(fmt, error)])
    segments, expected = ERRORS[error]
    path = _write(fmt, tmp_path, segments)
    proc = facestudio("import-annotations", "--tier", "phonemes", "--fps", "25", "--json", str(path), check=False)
    assert proc.returncode == 1, proc.stderr
    report = json.loads(proc.stdout)
    errors = report["files"][0]["errors"]
    assert any(expected in e and str(path) in e for e in errors), errors
    assert any("tier 'phonemes'" in e for e in errors)


def test_unreadable_files_are_reported_not_crashed(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    negative = _write("textgrid", tmp_path / "a", [(0.0, 0.2, "m"), (0.6, 0.4, "a")])
    overlap = _write("textgrid", tmp_path / "b", [(0.0, 0.24, "m"), (0.2, 0.4, "a")])
    proc = facestudio("import-annotations", "--json", str(negative), str(overlap), str(tmp_path / "missing.eaf"), check=False)
    assert proc.returncode == 1
    report = json.loads(proc.stdout)
    assert report["files"][0]["errors"][0].startswith(f"{negative}: cannot read as textgrid")
    assert "overlap" in report["files"][1]["errors"][0]
    assert report["files"][2]["errors"] == [f"{tmp_path / 'missing.eaf'}: no such file"]


def _take_file(fmt: str, folder: Path, take: str, segments: list[tuple[float, float, str]], duration: float = 2.0) -> Path:
    """A file for one take (the file's stem names the take) with a tier 'phonemes' (an Audacity track's one tier is
    named after its file, so after the take)."""
    folder.mkdir(parents=True, exist_ok=True)
    if fmt == "csv":  # with a tier column, as a recording's CSV needs: without one the tier is named after the file
        path = folder / f"{take}.csv"
        path.write_text("start,end,label,tier\n" + "".join(f"{a},{b},{t},phonemes\n" for a, b, t in segments))
        return path
    written = _write(fmt, folder, segments, duration)
    return written.rename(folder / f"{take}{written.suffix}")


def _run_annotations_stage(tmp_path: Path, files: list[Path], takes: dict[str, int], fps: float = 25.0,
                           **params: object) -> dict:
    """The annotations stage's own run(ctx), on a capture folder holding session.json and these files, without the
    engine or the capture stage; returns sequences.json, or raises the stage's UserError."""
    import logging

    from pipeline.context import InputArtifact, Progress, StageContext
    from pipeline.sources import SourceSet
    from stages.annotations import run
    from stages.annotations.params import AnnotationsParams
    from stages.capture.session import Session

    capture, out = tmp_path / "capture", tmp_path / "out"
    (capture / "annotations").mkdir(parents=True)
    out.mkdir()
    Session("actor", fps, "m", 1.0, ("cam0",), (64, 48), "chessboard:9x6:25mm", takes, {}).save(capture)
    for path in files:
        shutil.copy(path, capture / "annotations" / path.name)
    ctx = StageContext(stage="annotations", params=AnnotationsParams(**params).model_dump(mode="json"),
                       inputs={"capture": InputArtifact("capture", "k", "d", capture)},
                       sources={"label_table": SourceSet("label_table", REPO / "datasets", {})},
                       out_dir=out, log=logging.getLogger("test.annotations"), progress=Progress())
    run(ctx)
    return json.loads((out / "sequences.json").read_text())


@pytest.mark.parametrize("fmt", [*NO_DURATION, "textgrid"])
def test_the_stage_checks_segments_against_the_take(tmp_path, fmt):
    """A file that states no duration (or, for a TextGrid, a longer one than the take) is checked against the take's
    own length, frames / fps: 50 frames at 25 fps end at 2 s, so a segment to 2.4 s is outside; 100 frames hold it."""
    from pipeline.errors import UserError
    from stages.labels import load_label_table

    segments, expected = ERRORS["outside the take"]  # (0.0, 0.2, m), (1.8, 2.4, a)
    path = _take_file(fmt, tmp_path / "files", "speech01", segments, duration=3.0)  # a TextGrid declaring 3 s
    tier = "phonemes"  # an Audacity track's one tier, named after its file (the take), is read as the viseme tier
    with pytest.raises(UserError) as refused:
        _run_annotations_stage(tmp_path / "short", [path], {"speech01": 50})
    said = str(refused.value)
    assert said.startswith("1 annotation problems:"), said
    assert f"annotations/{path.name}: tier {tier!r} at 1.800 s: segment 1.800-2.400 s {expected}" in said, said
    sequences = _run_annotations_stage(tmp_path / "long", [path], {"speech01": 100})  # 4 s: inside
    table = load_label_table(REPO / "datasets" / "visemes.yaml")
    m, a = (table.label_id(table.map_label(x)) for x in ("m", "a"))
    assert [q["segments"] for q in sequences["takes"]["speech01"]["sequences"]] == [[[0, 5, m]], [[45, 60, a]]]


def test_a_run_lists_every_annotation_problem(tmp_path):
    """Three problems in two takes (two in one file, one in another): the run stops with all three, not the first."""
    from pipeline.errors import UserError

    files = [_take_file("csv", tmp_path, "take01", [(0.0, 0.24, "m"), (0.2, 0.4, "Q2")]),  # an overlap, an unknown label
             _take_file("eaf", tmp_path, "take02", [(0.0, 0.2, "m"), (1.8, 2.4, "a")]),  # past the end of its 2 s take
             _take_file("textgrid", tmp_path, "take03", [(0.0, 0.2, "m"), (0.2, 0.4, "a")])]  # nothing wrong
    with pytest.raises(UserError) as refused:
        _run_annotations_stage(tmp_path / "run", files, {"take01": 50, "take02": 50, "take03": 50})
    said = str(refused.value)
    assert said.startswith("3 annotation problems:"), said
    assert "take01.csv: tier 'phonemes' at 0.200 s: overlaps the segment 'm' (0.000-0.240 s)" in said, said
    assert "take01.csv: tier 'phonemes' at 0.200 s: unknown label 'Q2' (closest known label: 'Q')" in said, said
    assert "take02.eaf: tier 'phonemes' at 1.800 s: segment 1.800-2.400 s lies outside the take (0 .. 2.000 s)" in said
    assert "take03" not in said


def test_a_run_lists_an_unknown_take_with_the_other_problems(tmp_path):
    """The first run of test_annotation_problems_in_a_run_name_the_file, in small: a file for no take and an unknown
    label in a real take are two problems, and the run should list both at once."""
    from pipeline.errors import UserError

    files = [_take_file("csv", tmp_path, "speech01", [(0.0, 0.2, "m"), (0.2, 0.4, "Qx")]),
             _take_file("csv", tmp_path, "nosuchtake", [(0.0, 0.2, "m"), (0.2, 0.4, "a")])]
    with pytest.raises(UserError) as refused:
        _run_annotations_stage(tmp_path / "run", files, {"speech01": 50})
    said = str(refused.value)
    assert said.startswith("2 annotation problems:"), said
    assert "nosuchtake.csv: no take 'nosuchtake'" in said, said
    assert "speech01.csv: tier 'phonemes' at 0.200 s: unknown label 'Qx'" in said, said


def test_times_round_to_the_nearest_frame_boundary():
    """frame = floor(t * fps + 0.5), tried off the grid: just below and above each half-frame boundary, on it (where
    t * fps is exactly k + 0.5 in floating point, rounding half up, not to even) and on the frame times themselves."""
    from stages.annotations.importer import frame_of

    tried = 0
    for fps in (24.0, 25.0, 29.97, 30.0, 60.0):
        for k in range(0, 40):
            half = (k + 0.5) / fps
            assert frame_of(half - 1e-6, fps) == k, (fps, k)
            assert frame_of(half + 1e-6, fps) == k + 1, (fps, k)
            assert frame_of(k / fps, fps) == k, (fps, k)
            if half * fps == k + 0.5:  # exactly on the boundary: half up (Python's round() would give the even k)
                assert frame_of(half, fps) == k + 1, (fps, k)
                tried += k % 2 == 0
    assert tried >= 10  # enough exact half-frame times with an even k, where half-up and half-to-even differ


def test_segments_cover_the_frames_their_rounded_times_name():
    """build_sequences, the stage's own mapping, at 25 fps on times off the grid: [t0, t1) covers frame(t0) ..
    frame(t1) - 1, where frame() rounds to the nearest boundary (half up), neither truncating nor rounding to even."""
    from stages.annotation_files import AnnotationFile, Segment, Tier
    from stages.annotations.importer import TierSettings, build_sequences
    from stages.labels import load_label_table

    table = load_label_table(REPO / "datasets" / "visemes.yaml")
    assert 0.1 * 25 == 2.5  # 0.1 s is exactly on a half-frame boundary at 25 fps in floating point
    tier = Tier("phonemes", "interval", [
        Segment(0.0599, 0.1, "m"),     # 1.4975 -> 1 (up, not truncated), 2.5 -> 3 (half up, not to even): frames 1, 2
        Segment(0.1, 0.1801, "a"),     # 2.5 -> 3, 4.5025 -> 5: frames 3, 4
        Segment(0.2599, 0.3401, "E"),  # 6.4975 -> 6, 8.5025 -> 9: frames 6, 7, 8
    ])
    sequences, labels = build_sequences("t", AnnotationFile(Path("t.csv"), "csv", [tier]), table, TierSettings(), 25.0, 12)
    m, a, e = (table.label_id(table.map_label(x)) for x in ("m", "a", "E"))
    assert labels.tolist() == [-1, m, m, a, a, -1, e, e, e, -1, -1, -1]
    assert [(q.start, q.end, q.segments) for q in sequences] == [(1, 5, [(1, 3, m), (3, 5, a)]), (6, 9, [(6, 9, e)])]


def test_foreign_files_read_with_unmapped_labels(tmp_path):
    proc = facestudio("import-annotations", "--json", str(DATA / "old_schema.eaf"), str(DATA / "long_crlf.TextGrid"))
    files = json.loads(proc.stdout)["files"]
    gloss = next(t for t in files[0]["tiers"] if t["name"] == "gloss")
    assert gloss["segments"][0]["mapped"] is None  # a gloss is not a label: listed, not an error
    phonemes = next(t for t in files[0]["tiers"] if t["name"] == "Phonemes")
    assert [s["mapped"] for s in phonemes["segments"]] == ["P", "A"]
    missing = facestudio("import-annotations", "--tier", "visemes", "--json", str(DATA / "short.TextGrid"), check=False)
    assert "no tier 'visemes' (tiers: phones)" in json.loads(missing.stdout)["files"][0]["errors"][0]


def test_synthetic_annotations_round_trip_to_ground_truth(tiny, tmp_path):
    from stages.annotation_files import read_annotations
    from stages.annotations.importer import TierSettings, build_sequences
    from stages.ground_truth import ground_truth
    from stages.labels import load_label_table

    art = tiny.artifact("annotations")
    imported = json.loads((art / "sequences.json").read_text())["takes"]
    capture = tiny.artifact("capture")
    gt = ground_truth(capture)
    table = load_label_table(REPO / "datasets" / "visemes.yaml")
    session = json.loads((capture / "session.json").read_text())
    for take, frames in session["takes"].items():
        truth = gt.labels(take)
        assert imported[take]["labels"] == truth["frame_labels"]
        assert [q["start"] for q in imported[take]["sequences"]] == [q["start"] for q in truth["sequences"]]
        for ext in ("eaf", "TextGrid"):
            _, labels = build_sequences(take, read_annotations(capture / "annotations" / f"{take}.{ext}"), table,
                                        TierSettings(), session["fps"], frames)
            assert labels.tolist() == truth["frame_labels"], ext


ALL_CACHED = {s: "cached" for s in ("capture", "facemodel", "annotations", "calibrate", "landmark_predictor", "landmarks",
                                     "track", "texture", "roi", "vae", "animation", "preview")}


def _status(spec: Path, store: Path) -> dict:
    out = json.loads(facestudio("status", "--dataset", str(spec), "--store", str(store), "--json").stdout)
    return {k: v["state"] for k, v in out["stages"].items()}


def test_annotation_fix_reruns_only_what_depends_on_it(tiny, tmp_path):
    """An exported recording run once, every stage; an annotation fix reruns annotations, animation and preview
    (and nothing when the fix changes no label); a landmark fix reruns landmark_predictor, landmarks and track."""
    from stages.landmark_files import read_pts, write_pts

    rec = tmp_path / "recording"
    facestudio("export-recording", "--dataset", "datasets/tiny.yaml", "--store", str(tiny.store), "--out", str(rec))
    spec, store = rec / "dataset.yaml", tmp_path / "store"

    def run(until: str | None = None) -> dict:
        return json.loads(facestudio("run", "--dataset", str(spec), "--store", str(store), *(["--until", until] if until else []),
                                     "--json").stdout)

    def ran(summary: dict) -> set[str]:
        return {k for k, v in summary["stages"].items() if v["state"] == "ran"}

    first = run()
    assert first["ok"] and _status(spec, store) == ALL_CACHED
    eaf = rec / "annotations" / "speech01.eaf"
    text = eaf.read_text()
    first_label = text.split("<ANNOTATION_VALUE>")[1].split("<")[0]
    fixed = "a" if first_label != "a" else "E"
    eaf.write_text(text.replace(f"<ANNOTATION_VALUE>{first_label}<", f"<ANNOTATION_VALUE>{fixed}<", 1))
    stale = {"annotations": "stale", "animation": "stale", "preview": "stale"}
    assert _status(spec, store) == {**ALL_CACHED, **stale}
    second = run("annotations")
    assert ran(second) == {"annotations"}
    art = store / "annotations" / second["stages"]["annotations"]["key"]
    manifest = json.loads((art / "manifest.json").read_text())
    assert manifest["metrics"]["changes_since_previous"] == 1
    rows = json.loads((art / "report" / "report.json").read_text())["blocks"]
    change = next(b for b in rows if b.get("title", "").startswith("changes since"))["rows"][0]
    assert change["take"] == "speech01" and change["change"] == "relabelled"
    assert ran(run()) == {"animation", "preview"}
    assert _status(spec, store) == ALL_CACHED
    eaf.write_text(eaf.read_text().replace("<TIME_ORDER>", "<!-- checked by QA -->\n    <TIME_ORDER>", 1))
    third = run("annotations")
    assert third["stages"]["annotations"]["state"] == "ran"
    assert third["stages"]["annotations"]["digest"] == second["stages"]["annotations"]["digest"]
    assert _status(spec, store) == ALL_CACHED  # the same sequences: animation's inputs did not change
    # the landmark correction loop on the same store: a technician moves a point in one annotated frame
    pts = sorted((rec / "landmarks").rglob("*.pts"))[0]
    points = read_pts(pts)
    points[30] += (1.5, -0.5)
    write_pts(pts, points)
    downstream = ("landmark_predictor", "landmarks", "track", "texture", "roi", "vae", "animation", "preview")
    assert _status(spec, store) == {**ALL_CACHED, **{s: "stale" for s in downstream}}
    fourth = run("track")
    assert ran(fourth) == {"landmark_predictor", "landmarks", "track"}
    assert fourth["stages"]["landmarks"]["chunks_reused"] == 0  # a new predictor: every chunk again
    lines = pts.read_text().splitlines()
    pts.write_text("\n".join(lines[:-2] + lines[-1:]) + "\n")  # 67 points
    proc = facestudio("run", "--dataset", str(spec), "--store", str(store), "--until", "track", check=False)
    assert proc.returncode == 2 and f"{pts.name}" in proc.stderr and "68 are needed" in proc.stderr


def test_annotation_problems_in_a_run_name_the_file(tiny, tmp_path):
    rec = tmp_path / "recording"
    facestudio("export-recording", "--dataset", "datasets/tiny.yaml", "--store", str(tiny.store), "--out", str(rec))
    (rec / "annotations" / "speech01.eaf").unlink()
    tg = rec / "annotations" / "speech01.TextGrid"
    lines = tg.read_text().split("\n")
    label_line = next(i for i, ln in enumerate(lines) if ln.strip().startswith("text = ") and ln.strip() != 'text = ""')
    lines[label_line] = lines[label_line].split("=")[0] + '= "Qx"'
    tg.write_text("\n".join(lines))
    shutil.copy(tg, rec / "annotations" / "nosuchtake.csv")
    proc = facestudio("run", "--dataset", str(rec / "dataset.yaml"), "--store", str(tmp_path / "s"), check=False)
    assert proc.returncode == 2
    assert "2 annotation problems" in proc.stderr  # both at once, the file for no take among them
    assert "nosuchtake.csv: no take 'nosuchtake'" in proc.stderr
    assert "speech01.TextGrid: tier 'phonemes' at" in proc.stderr and "unknown label 'Qx'" in proc.stderr
