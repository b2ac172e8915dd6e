"""The annotations stage: readers of real-world files, validation, ground-truth round trip, cheap reruns."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml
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


def _annotations_ctx(tmp_path: Path, files: list[Path | tuple[str, Path]], takes: dict[str, int], fps: float = 25.0,
                     from_recording: bool = False, **params: object):
    """The annotations stage's context, on a capture folder holding session.json and these files, without the engine
    or the capture stage. A file goes to annotations/<its name>, or to annotations/<rel> for a (rel, path) pair; with
    from_recording the files lie in a recording's annotations/, selected as dag.yaml's source `recording` selects."""
    import logging

    from pipeline.context import InputArtifact, Progress, StageContext
    from pipeline.sources import SourceSet, select_sources
    from stages.annotations.params import AnnotationsParams
    from stages.capture.session import Session

    capture, out, recording = tmp_path / "capture", tmp_path / "out", tmp_path / "recording"
    (capture / "annotations").mkdir(parents=True)
    out.mkdir()
    Session("actor", fps, "m", 1.0, ("cam0",), (64, 48), "chessboard:9x6:25mm", takes, {}).save(capture)
    folder = (recording if from_recording else capture) / "annotations"
    for item in files:
        rel, path = item if isinstance(item, tuple) else (item.name, item)
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(path, folder / rel)
    sources = {"label_table": SourceSet("label_table", REPO / "datasets", {})}
    if from_recording:
        sources["recording"] = select_sources("recording", recording, ["annotations/**"], [], None)
    return StageContext(stage="annotations", params=AnnotationsParams(**params).model_dump(mode="json"),
                        inputs={"capture": InputArtifact("capture", "k", "d", capture)}, sources=sources,
                        out_dir=out, log=logging.getLogger("test.annotations"), progress=Progress())


def _run_annotations_stage(tmp_path: Path, files: list[Path | tuple[str, Path]], takes: dict[str, int],
                           fps: float = 25.0, **params: object) -> dict:
    """The annotations stage's own run(ctx) (see _annotations_ctx); returns sequences.json, or raises the stage's
    UserError."""
    from stages.annotations import run

    ctx = _annotations_ctx(tmp_path, files, takes, fps, **params)
    run(ctx)
    return json.loads((ctx.out_dir / "sequences.json").read_text())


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


def _lighten(spec: Path) -> None:
    """Lighter trainers, no cross-checks, landmarks-only tracking, a smaller texture, one short preview clip: a test of
    what reruns, not of what the stages reach (the first run takes a third of the time)."""
    doc = yaml.safe_load(spec.read_text())
    params = doc["params"]
    params["calibrate"] |= {"compare_mrcal": False, "cross_validate": False}
    params["landmark_predictor"]["trainer"] = {"cascade_depth": 4, "num_trees_per_cascade_level": 40, "oversampling_amount": 5}
    params["texture"] = {"size": 32, "eval_frames": 0, "sweeps": 1, "seam_levelling": False}
    params["vae"]["epochs"] = 3
    params["track"] = {"objective": "landmarks"}
    params["animation"] = {"epochs": 20, "ablation": False, "splits": 1}
    params["preview"] = {"texts": [], "expression": ["<smile>"], "styles": [[0.0, 0.0]], "turntable_deg": 0,
                         "viewer_frames": 10}
    spec.write_text(yaml.safe_dump(doc, sort_keys=False))


@pytest.mark.slow
def test_annotation_fix_reruns_only_what_depends_on_it(tiny, tmp_path):
    """An exported recording run once, every stage; an annotation fix reruns annotations, animation and preview
    (and nothing when the fix changes no label); a landmark fix reruns landmark_predictor, landmarks and track."""
    from stages.landmark_files import read_pts, write_pts

    rec = tmp_path / "recording"
    facestudio("export-recording", "--dataset", "datasets/tiny.yaml", "--store", str(tiny.store), "--out", str(rec))
    spec, store = rec / "dataset.yaml", tmp_path / "store"
    _lighten(spec)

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


# Hardening (issue 12): which files are read, bounds on large or hostile files, text encodings.

def _report_lines(ctx) -> list[str]:
    """The lines of the report's "files not read" block, without their bullets."""
    block = next((b for b in ctx.report.blocks if b.get("title", "").startswith("files not read")), None)
    return [] if block is None else [ln.removeprefix("- ") for ln in block["text"].split("\n")]


def _labels(sequences: dict, take: str) -> list[list[int]]:
    return [q["segments"] for q in sequences["takes"][take]["sequences"]]


@pytest.mark.parametrize("from_recording", [True, False], ids=["recording", "capture"])
def test_only_the_documented_layout_is_read(tmp_path, caplog, from_recording):
    """An older copy in annotations/archive/ (which sorts before annotations/speech01.eaf) and a file of no annotation
    format are listed as not read, in the log and the report; the take's labels come from annotations/speech01.eaf."""
    from stages.annotations import run
    from stages.labels import load_label_table

    current = _take_file("eaf", tmp_path / "current", "speech01", [(0.0, 0.2, "m"), (0.2, 0.4, "a")])
    archived = _take_file("eaf", tmp_path / "old", "speech01", [(0.0, 0.4, "E")])
    notes = tmp_path / "notes.md"
    notes.write_text("speech01: checked by QA\n")
    ctx = _annotations_ctx(tmp_path / "run", [current, ("archive/speech01.eaf", archived), ("speech01.md", notes)],
                           {"speech01": 50}, from_recording=from_recording)
    run(ctx)
    sequences = json.loads((ctx.out_dir / "sequences.json").read_text())
    table = load_label_table(REPO / "datasets" / "visemes.yaml")
    m, a = (table.label_id(table.map_label(x)) for x in ("m", "a"))
    assert _labels(sequences, "speech01") == [[[0, 5, m], [5, 10, a]]]
    assert sequences["takes"]["speech01"]["file"] == "speech01.eaf"
    archive_line = "not read: annotations/archive/speech01.eaf (only annotations/<take>.<ext> is read)"
    notes_line = ("not read: annotations/speech01.md (not an annotation format; only annotations/<take>.<ext> is read, "
                  "<ext> one of .csv, .eaf, .textgrid, .tsv, .txt)")
    assert _report_lines(ctx) == [archive_line, notes_line]
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert archive_line in warnings and notes_line in warnings, warnings


def test_a_take_with_files_in_several_formats_says_which_is_read(tmp_path, caplog):
    """speech01 in .eaf, .TextGrid and .csv, each with other labels: the prefer param picks one, the report lists the
    other two as not read and why; two files that prefer does not rank apart are an error, never a silent pick."""
    import logging

    from pipeline.errors import UserError
    from stages.annotations import run
    from stages.labels import load_label_table

    caplog.set_level(logging.INFO)
    files = [_take_file("eaf", tmp_path / "f", "speech01", [(0.0, 0.2, "m")]),
             _take_file("textgrid", tmp_path / "f", "speech01", [(0.0, 0.2, "a")]),
             _take_file("csv", tmp_path / "f", "speech01", [(0.0, 0.2, "E")])]
    table = load_label_table(REPO / "datasets" / "visemes.yaml")
    m, a = (table.label_id(table.map_label(x)) for x in ("m", "a"))
    why = "is read for take speech01: the annotations param prefer ranks"

    ctx = _annotations_ctx(tmp_path / "default", files, {"speech01": 50})
    run(ctx)
    assert _labels(json.loads((ctx.out_dir / "sequences.json").read_text()), "speech01") == [[[0, 5, m]]]
    assert _report_lines(ctx) == [f"not read: annotations/speech01.TextGrid (annotations/speech01.eaf {why} eaf before textgrid)",
                                  f"not read: annotations/speech01.csv (annotations/speech01.eaf {why} eaf before csv)"]
    assert any(r.getMessage() == "speech01: 1 sequences from annotations/speech01.eaf" for r in caplog.records)

    ctx = _annotations_ctx(tmp_path / "textgrid", files, {"speech01": 50}, prefer=["textgrid", "eaf", "csv"])
    run(ctx)
    sequences = json.loads((ctx.out_dir / "sequences.json").read_text())
    assert _labels(sequences, "speech01") == [[[0, 5, a]]] and sequences["takes"]["speech01"]["file"] == "speech01.TextGrid"
    assert _report_lines(ctx) == [f"not read: annotations/speech01.eaf (annotations/speech01.TextGrid {why} textgrid before eaf)",
                                  f"not read: annotations/speech01.csv (annotations/speech01.TextGrid {why} textgrid before csv)"]

    with pytest.raises(UserError) as refused:  # prefer lists neither .TextGrid nor .csv: they tie
        _run_annotations_stage(tmp_path / "tie", files[1:], {"speech01": 50}, prefer=["eaf"])
    assert ("take 'speech01' has 2 files that the annotations param prefer does not rank apart "
            "(annotations/speech01.TextGrid, annotations/speech01.csv)") in str(refused.value)


def _unaligned_eaf(path: Path, unaligned: int) -> list[float]:
    """An .eaf whose time order has `unaligned` slots without a value: one before the first aligned slot, one after
    the last, and runs of 0 to 3 between aligned slots 100 ms apart; one tier 'phonemes' of an annotation from each
    slot to the next. Returns every slot's expected time in seconds, as ELAN places them: evenly between the aligned
    neighbours, at the aligned slot's own time before the first and after the last."""
    slots, expected, g = ['<TIME_SLOT TIME_SLOT_ID="ts0"/>'], [0.0], 0
    left = unaligned - 2
    while True:
        slots.append(f'<TIME_SLOT TIME_SLOT_ID="ts{len(slots)}" TIME_VALUE="{100 * g}"/>')
        expected.append(100 * g / 1000)
        if left == 0:
            break
        run = min(g % 4, left)
        for k in range(1, run + 1):
            slots.append(f'<TIME_SLOT TIME_SLOT_ID="ts{len(slots)}"/>')
            expected.append((100 * g + 100 * k / (run + 1)) / 1000)
        left -= run
        g += 1
    slots.append(f'<TIME_SLOT TIME_SLOT_ID="ts{len(slots)}"/>')
    expected.append(expected[-1])
    annotations = "".join(f'<ANNOTATION><ALIGNABLE_ANNOTATION ANNOTATION_ID="a{i}" TIME_SLOT_REF1="ts{i}" '
                          f'TIME_SLOT_REF2="ts{i + 1}"><ANNOTATION_VALUE>m</ANNOTATION_VALUE></ALIGNABLE_ANNOTATION></ANNOTATION>'
                          for i in range(len(slots) - 1))
    tier = f'<TIER LINGUISTIC_TYPE_REF="lt" TIER_ID="phonemes">{annotations}</TIER>'
    path.write_text(_EAF.format(slots="".join(slots), tiers=tier))
    return expected


_EAF = ('<?xml version="1.0" encoding="UTF-8"?>\n<ANNOTATION_DOCUMENT AUTHOR="" DATE="2026-01-01T00:00:00+00:00" FORMAT="3.0" '
        'VERSION="3.0" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" '
        'xsi:noNamespaceSchemaLocation="http://www.mpi.nl/tools/elan/EAFv3.0.xsd"><HEADER MEDIA_FILE="" '
        'TIME_UNITS="milliseconds"/><TIME_ORDER>{slots}</TIME_ORDER>{tiers}'
        '<LINGUISTIC_TYPE GRAPHIC_REFERENCES="false" LINGUISTIC_TYPE_ID="lt" TIME_ALIGNABLE="true"/>'
        '<LINGUISTIC_TYPE CONSTRAINTS="Symbolic_Subdivision" GRAPHIC_REFERENCES="false" LINGUISTIC_TYPE_ID="sub" '
        'TIME_ALIGNABLE="false"/><CONSTRAINT DESCRIPTION="Symbolic subdivision of a parent annotation." '
        'STEREOTYPE="Symbolic_Subdivision"/></ANNOTATION_DOCUMENT>\n')


def test_twenty_thousand_unaligned_time_slots_read_at_elans_times(tmp_path):
    """The issue's file (it took 38 s): 20,000 unaligned slots among ~13,000 aligned ones, every slot at the time
    ELAN gives it (checked through each annotation's start and end)."""
    import numpy as np

    from stages.annotation_files import read_annotations

    path = tmp_path / "speech01.eaf"
    expected = _unaligned_eaf(path, 20_000)
    assert len(expected) > 33_000
    segments = read_annotations(path).tier("phonemes").segments
    assert len(segments) == len(expected) - 1
    np.testing.assert_allclose([s.start for s in segments], expected[:-1], rtol=0, atol=1e-12)
    np.testing.assert_allclose([s.end for s in segments], expected[1:], rtol=0, atol=1e-12)


def _lines_run(fn, *args):
    """fn(*args) and the number of Python lines it ran in stages/annotation_files.py (list comprehensions included):
    the reader's own work, counted instead of timed."""
    import sys

    from stages import annotation_files

    count, before = 0, sys.gettrace()

    def local(frame, event, arg):
        nonlocal count
        count += event == "line"
        return local

    def calls(frame, event, arg):
        return local if frame.f_code.co_filename == annotation_files.__file__ else None

    sys.settrace(calls)
    try:
        result = fn(*args)
    finally:
        sys.settrace(before)
    return result, count


def test_unaligned_time_slots_are_interpolated_in_one_pass():
    """400 slots, every other one unaligned: the interpolation runs a few lines per slot (it ran through all the
    aligned slots for each unaligned one, about 400 lines per slot here, so 38 s on the issue's file)."""
    from stages.annotation_files import _interpolated_slots

    slots = {f"ts{i}": (10 * i if i % 2 == 0 else None) for i in range(400)}
    times, lines = _lines_run(_interpolated_slots, slots)
    assert times == pytest.approx({f"ts{i}": (10 * i if i < 399 else 3980) / 1000 for i in range(400)}, abs=1e-12)
    assert lines < 5 * len(slots), lines


def test_symbolic_subdivisions_are_placed_in_one_pass(tmp_path):
    """300 symbolic subdivisions of one 3 s annotation, chained by PREVIOUS_ANNOTATION in the reverse of their
    document order: each gets its 10 ms share in chain order, in a few lines per annotation (the reader scanned
    every reference annotation, and ordered the chain again, for each of them)."""
    from stages.annotation_files import read_annotations

    n = 300
    refs = "".join(f'<ANNOTATION><REF_ANNOTATION ANNOTATION_ID="r{i}" ANNOTATION_REF="a1"'
                   + (f' PREVIOUS_ANNOTATION="r{i + 1}"' if i < n - 1 else "")
                   + f"><ANNOTATION_VALUE>p{i}</ANNOTATION_VALUE></REF_ANNOTATION></ANNOTATION>" for i in range(n))
    tiers = ('<TIER LINGUISTIC_TYPE_REF="lt" TIER_ID="words"><ANNOTATION><ALIGNABLE_ANNOTATION ANNOTATION_ID="a1" '
             'TIME_SLOT_REF1="ts1" TIME_SLOT_REF2="ts2"><ANNOTATION_VALUE>w</ANNOTATION_VALUE></ALIGNABLE_ANNOTATION>'
             f'</ANNOTATION></TIER><TIER LINGUISTIC_TYPE_REF="sub" PARENT_REF="words" TIER_ID="parts">{refs}</TIER>')
    path = tmp_path / "speech01.eaf"
    path.write_text(_EAF.format(slots='<TIME_SLOT TIME_SLOT_ID="ts1" TIME_VALUE="0"/>'
                                      '<TIME_SLOT TIME_SLOT_ID="ts2" TIME_VALUE="3000"/>', tiers=tiers))
    af, lines = _lines_run(read_annotations, path)
    parts = af.tier("parts").segments
    assert [s.label for s in parts] == [f"p{i}" for i in reversed(range(n))]  # r299 first: it has no previous one
    assert [(round(s.start, 9), round(s.end, 9)) for s in parts] == [(k / 100, (k + 1) / 100) for k in range(n)]
    assert lines < 40 * n, lines


def test_a_file_over_max_file_mb_is_refused_unread(tmp_path, monkeypatch):
    """The size is checked before the file is read (the parser here would fail the run another way): the run lists
    the file, its size and the param; the default, 20 MB, holds the largest real annotation files many times over."""
    from pipeline.errors import UserError
    from stages import annotation_files
    from stages.annotations.params import AnnotationsParams

    assert AnnotationsParams().max_file_mb == 20.0
    assert AnnotationsParams.model_fields["max_file_mb"].annotation is float
    path = _take_file("textgrid", tmp_path / "f", "speech01", [(0.0, 0.2, "m"), (0.2, 0.4, "a")])
    size = path.stat().st_size
    assert _run_annotations_stage(tmp_path / "fits", [path], {"speech01": 50}, max_file_mb=size / 1e6)["takes"]

    def unread(p: Path) -> None:
        raise AssertionError(f"{p} was read")

    monkeypatch.setattr(annotation_files, "read_textgrid", unread)
    with pytest.raises(UserError) as refused:
        _run_annotations_stage(tmp_path / "over", [path], {"speech01": 50}, max_file_mb=0.0001)
    said = str(refused.value)
    assert said.startswith("1 annotation problems:"), said
    assert (f"annotations/speech01.TextGrid: {size / 1e6:.3g} MB ({size} bytes), more than the 0.0001 MB an annotation "
            "file may have (the annotations param max_file_mb)") in said, said


def _encoded(fmt: str, folder: Path, label: str, encoding: str) -> Path:
    """A file of one segment 0-0.2 s labelled `label` (tier 'phonemes'), written in that encoding."""
    folder.mkdir(parents=True, exist_ok=True)
    path = _write(fmt, folder, [(0.0, 0.2, label)])
    path.write_bytes(path.read_text(encoding="utf-8").encode(encoding))
    return path


@pytest.mark.parametrize("fmt", ["textgrid", "csv", "audacity"])
@pytest.mark.parametrize("encoding, label", [("latin-1", "Östen"), ("cp1252", "Östen’s"), ("utf-8", "Östen"),
                                             ("utf-8-sig", "Östen"), ("utf-16", "Östen")])
def test_text_files_decode_their_encoding_exactly(tmp_path, fmt, encoding, label):
    """Latin-1 (as older Praat versions and other tools write it) and its Windows superset, UTF-8 with or without a
    BOM, UTF-16: each gives back the very label, never a replacement character."""
    from stages.annotation_files import read_annotations

    path = _encoded(fmt, tmp_path, label, encoding)
    af = read_annotations(path)
    assert [s.label for s in af.tiers[0].segments] == [label]
    assert af.encoding == {"latin-1": "cp1252", "utf-16": "utf-16-le"}.get(encoding, encoding)


@pytest.mark.parametrize("fmt", ["textgrid", "csv", "audacity"])
def test_text_files_with_invalid_bytes_are_refused_at_the_byte(tmp_path, fmt):
    """A UTF-8 file with a stray byte (neither UTF-8 nor, as it also holds UTF-8, Latin-1), a Latin-1 file with a
    byte Windows Latin-1 leaves undefined, a UTF-16 file cut in the middle of a character: each a UserError naming
    the file and the byte offset."""
    from pipeline.errors import UserError
    from stages.annotation_files import read_annotations

    utf8 = _encoded(fmt, tmp_path / "utf8", "Östen", "utf-8")
    raw = utf8.read_bytes()
    at = raw.index("Ö".encode()) + 2 + len("sten")
    utf8.write_bytes(raw[:at] + b"\xff" + raw[at:])
    latin = _encoded(fmt, tmp_path / "latin", "Östen", "latin-1")
    raw = latin.read_bytes()
    undefined = raw.index(b"\xd6")  # before the Ö: after it, Ö (0xd6) and 0x81 would be one UTF-8 character
    latin.write_bytes(raw[:undefined] + b"\x81" + raw[undefined:])
    utf16 = _encoded(fmt, tmp_path / "utf16", "Östen", "utf-16")
    utf16.write_bytes(utf16.read_bytes()[:-1])
    for path, offset, expected in [
            (utf8, at, "not valid utf-8 at byte {}"),
            (latin, undefined, "not valid utf-8 or cp1252 (Windows Latin-1) at byte {}"),
            (utf16, utf16.stat().st_size - 1, "not valid utf-16-le at byte {}")]:
        with pytest.raises(UserError) as refused:
            read_annotations(path)
        said = str(refused.value)
        assert said.startswith(f"{path}: {expected.format(offset)} "), said
        assert said.endswith("save the file as UTF-8"), said


def test_an_undecodable_file_is_listed_with_the_other_problems(tmp_path):
    """In a run: the undecodable file of one take and an unknown label in another, both listed."""
    from pipeline.errors import UserError

    broken = _encoded("textgrid", tmp_path / "a", "Östen", "utf-8")
    broken.write_bytes(broken.read_bytes().replace("Ö".encode(), "Ö".encode() + b"\xff"))
    files = [broken.rename(broken.with_name("take01.TextGrid")),
             _take_file("csv", tmp_path / "b", "take02", [(0.0, 0.2, "m"), (0.2, 0.4, "Qx")])]
    with pytest.raises(UserError) as refused:
        _run_annotations_stage(tmp_path / "run", files, {"take01": 50, "take02": 50})
    said = str(refused.value)
    assert said.startswith("2 annotation problems:"), said
    assert "take01.TextGrid: not valid utf-8 at byte" in said and "take02.csv: tier 'phonemes' at 0.200 s" in said, said
