"""The capture stage on the tiny synthetic preset: determinism, ground truth, export and ingest, bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from conftest import facestudio, ict_landmarks, shared_dataset, tiny_variant
from test_recording_format import truncate_keeping_index

from stages.capture.session import Session


def _frames(artifact: Path, take: str, cam: str) -> list[Path]:
    return sorted((artifact / "frames" / take / cam).glob("*.png"))


def test_tiny_preset_size_and_metrics(tiny):
    """docs/stages/capture.md: tiny is 6 cameras, 95 frames, 24 board captures; counted on disk as well."""
    art = tiny.artifact("capture")
    m = json.loads((art / "manifest.json").read_text())["metrics"]
    assert m["cameras"] == 6
    assert m["frames"] == 95
    assert m["camera_frames"] == 6 * 95
    assert m["board_captures"] == 24
    assert m["board_gt_rms_px"] < 0.3  # OpenCV's ChArUco corners against the projected ground truth
    session = Session.load(art)
    assert session.to_json() == json.loads((art / "session.json").read_text())
    # the frame store itself, walked from disk: every camera holds 95 frames over the take folders there
    takes_on_disk = sorted(p.name for p in (art / "frames").iterdir())
    assert takes_on_disk == sorted(session.takes)
    cams_on_disk = {c.name for t in takes_on_disk for c in (art / "frames" / t).iterdir()}
    assert cams_on_disk == set(session.cameras) and len(cams_on_disk) == 6
    for cam in cams_on_disk:
        assert sum(len(_frames(art, take, cam)) for take in takes_on_disk) == 95, cam
        assert len(list((art / "calib" / cam).glob("*.png"))) == 24, cam
    for take, n in session.takes.items():
        for cam in session.cameras:
            assert len(_frames(art, take, cam)) == n


def test_same_seed_same_digests(tmp_path):
    """Two runs of one seed in two stores: the same files. The tiny preset cut to one word, no expression take and 4
    board captures (determinism does not need all of its frames)."""
    def cut(doc: dict) -> None:
        synthetic = doc["params"]["capture"]["synthetic"]
        synthetic["script"] |= {"words_per_take": 1, "expression_takes": []}
        synthetic["board_captures"] = 4

    spec = tiny_variant(tmp_path / "mini.yaml", cut)
    runs = [json.loads(facestudio("run", "--dataset", str(spec), "--store", str(tmp_path / f"s{n}"), "--until", "facemodel",
                                  "--json").stdout) for n in (1, 2)]
    for stage in ("capture", "facemodel"):
        assert runs[0]["stages"][stage]["digest"] == runs[1]["stages"][stage]["digest"], stage
    frames = json.loads((tmp_path / "s1" / "capture" / runs[0]["stages"]["capture"]["key"] / "manifest.json").read_text())
    assert frames["metrics"]["board_captures"] == 4 and frames["metrics"]["frames"] > 0


def _sample(img: np.ndarray, p: np.ndarray) -> np.ndarray:
    x, y = int(round(p[0])), int(round(p[1]))
    return img[y - 1:y + 2, x - 1:x + 2].reshape(-1, 3).mean(0)


def test_ground_truth_landmarks_fall_on_the_rendered_features(tiny):
    from stages.ground_truth import ground_truth

    art = tiny.artifact("capture")
    gt = ground_truth(art)
    session = Session.load(art)
    checked = shut = 0
    for take, n in session.takes.items():
        truth = gt.take(take)
        lm, eyes = truth["landmarks2d"], truth["eyes"]
        closed = np.flatnonzero(eyes[:, 0] >= 0.99)
        for f in sorted({0, n // 2, n - 1, *closed[:1].tolist()}):
            for ci, cam in enumerate(session.cameras):
                img = cv2.imread(str(art / "frames" / take / cam / f"{f:06d}.png")).astype(float)[..., ::-1]
                pts = lm[f, ci]
                upper = _sample(img, (pts[51] + pts[62]) / 2)
                lower = _sample(img, (pts[57] + pts[66]) / 2)
                cheek = _sample(img, (pts[3] + pts[31]) / 2)
                for lip in (upper, lower):
                    assert lip[0] / lip[1] > 1.6, (take, f, cam, lip)  # red lips
                assert cheek[0] / cheek[1] < 1.5, (take, f, cam, cheek)  # skin
                # inside the eye's outline: a dark iris and a white sclera when open, the lid's even skin when shut
                mask = np.zeros(img.shape[:2], np.uint8)
                cv2.fillPoly(mask, [np.round(pts[36:42]).astype(np.int32)], 1)
                inside = cv2.erode(mask, np.ones((3, 3), np.uint8)) > 0
                brightness = cv2.blur(img.mean(-1), (3, 3))[inside]
                if eyes[f, 0] == 0:
                    assert brightness.min() < 0.5 * brightness.max(), (take, f, cam)
                elif eyes[f, 0] >= 0.99:
                    assert brightness.max() < 1.3 * cheek.mean() and brightness.min() > 0.5 * cheek.mean(), (take, f, cam)
                    shut += 1
                checked += 1
    assert shut >= len(session.cameras)  # the recording blinks
    assert checked >= 6 * 3 * len(session.takes)


def test_capture_report_shows_the_recording(tiny):
    art = tiny.artifact("capture")
    blocks = json.loads((art / "report" / "report.json").read_text())["blocks"]
    images = {b["file"] for b in blocks if b["kind"] == "image"}
    assert images == {"contact_sheet.jpg", "mouth_labels.png", "board_captures.jpg"}
    sheet = cv2.imread(str(art / "report" / "contact_sheet.jpg"))
    session = Session.load(art)
    frames_shown = 2 * len(session.takes)
    assert sheet.shape[:2] == (6 * 120, frames_shown * 160)  # a row of 160 x 120 thumbnails per camera
    from stages.ground_truth import ground_truth

    labels = set()
    for take in session.takes:
        info = ground_truth(art).labels(take)
        labels |= {info["labels"][i] for i in info["frame_labels"] if i >= 0}
    strip = cv2.imread(str(art / "report" / "mouth_labels.png"))
    tiles = len(labels) + 1  # every label that occurs, and the mouth at rest
    assert strip.shape[:2] == (90 * -(-tiles // 10), 120 * min(tiles, 10))


def test_export_recording_ingests_as_a_real_recording(tiny, tmp_path):
    out = tmp_path / "recording"
    facestudio("export-recording", "--dataset", "datasets/tiny.yaml", "--store", str(tiny.store), "--out", str(out))
    spec = yaml.safe_load((out / "dataset.yaml").read_text())
    assert spec["sources"] == {"recording": ".", "rig": "rig"} and spec["params"]["capture"]["mode"] == "recording"
    assert (out / "session.yaml").exists() and list((out / "takes").glob("*/*.mp4"))
    assert list((out / "annotations").glob("*.eaf")) and list((out / "annotations").glob("*.TextGrid"))
    # the artifact keeps each file once: recording/ only what no other folder of it holds; export puts the rest back
    synthetic = tiny.artifact("capture")
    assert sorted(p.name for p in (synthetic / "recording").iterdir()) == ["session.yaml", "takes"]
    exported = {str(p.relative_to(out)): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    exported.pop("dataset.yaml")
    held = {str(p.relative_to(synthetic / "recording")): p for p in (synthetic / "recording").rglob("*") if p.is_file()}
    held |= {str(p.relative_to(synthetic)): p for sub in ("calib", "rig", "annotations", "landmarks", "ground_truth")
             for p in (synthetic / sub).rglob("*") if p.is_file()}
    assert set(exported) == set(held) and all(exported[k] == held[k].read_bytes() for k in held)
    assert {"calib", "rig", "landmarks", "ground_truth"} <= {k.split("/")[0] for k in exported}
    summary = json.loads(facestudio("run", "--dataset", str(out / "dataset.yaml"), "--store", str(tmp_path / "s"),
                                    "--until", "capture", "--json").stdout)
    ingested = tmp_path / "s" / "capture" / summary["stages"]["capture"]["key"]
    files = lambda art: {k: v for k, v in json.loads((art / "manifest.json").read_text())["files"].items()  # noqa: E731
                         if k.startswith(("frames/", "calib/"))}
    assert files(ingested) == files(synthetic)
    assert Session.load(ingested) == Session.load(synthetic)


@pytest.fixture(scope="module")
def exported(tiny, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("exported") / "recording"
    facestudio("export-recording", "--dataset", "datasets/tiny.yaml", "--store", str(tiny.store), "--out", str(out))
    return out


def _edit_session(root: Path, **changes) -> None:
    data = yaml.safe_load((root / "session.yaml").read_text())
    for k, v in changes.items():
        if v is None:
            data.pop(k, None)
        else:
            data[k] = v
    (root / "session.yaml").write_text(yaml.safe_dump(data))


def _shorter_video(root: Path) -> None:
    from stages.capture.recording import write_video

    frames = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB) for p in sorted((root / "frames_src").glob("*.png"))]
    write_video(root / "takes" / "speech01" / "eye_p000_l.mp4", frames[:-3], 25)


BAD = {
    "missing camera": (lambda r: (r / "takes/speech01/eye_p000_l.mp4").unlink(), "camera 'eye_p000_l' is missing"),
    "extra camera": (lambda r: shutil.copy(r / "takes/speech01/eye_p000_l.mp4", r / "takes/speech01/spare.mp4"),
                     "spare.mp4: camera 'spare' is not in session.yaml"),
    "fps mismatch": (lambda r: _edit_session(r, fps=30), "25 fps, but session.yaml says 30"),
    "resolution mismatch": (lambda r: _edit_session(r, resolution=[640, 480]),
                            "resolution 320x240, but session.yaml says 640x480"),
    # the first 3,000 bytes: no index left (moov is at the end), so the file cannot be opened at all
    "unreadable video": (lambda r: (r / "takes/speech01/eye_p000_l.mp4").write_bytes(
        (r / "takes/speech01/eye_p000_l.mp4").read_bytes()[:3000]), "eye_p000_l.mp4: unreadable video"),
    # the index moved to the front, the media data cut after 10 packets: the header still says 58 frames
    "truncated video": (lambda r: truncate_keeping_index(r / "takes/speech01/eye_p000_l.mp4", keep_packets=10),
                        "eye_p000_l.mp4: decoded 10 frames, but its header says 58: truncated or corrupt video"),
    "duplicate take id": (lambda r: _edit_session(r, takes=["speech01", "expressions01", "Speech01"]),
                          "duplicate take id 'Speech01'"),
    "board spec missing": (lambda r: _edit_session(r, board=None), "no board spec"),
    "unknown board": (lambda r: _edit_session(r, board="charuco:5x7:40mm"), "board spec 'charuco:5x7:40mm'"),
    "unequal frame counts": (_shorter_video, "must have equal frame counts"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_recording_gives_one_clear_error(exported, tiny, tmp_path, case):
    root = tmp_path / "rec"
    shutil.copytree(exported, root)
    if case == "unequal frame counts":
        shutil.copytree(tiny.artifact("capture") / "frames" / "speech01" / "eye_p000_l", root / "frames_src")
    mutate, expected = BAD[case]
    mutate(root)
    if (root / "frames_src").exists():
        shutil.rmtree(root / "frames_src")
    proc = facestudio("run", "--dataset", str(root / "dataset.yaml"), "--store", str(tmp_path / "s"), "--until", "capture",
                      check=False)
    assert proc.returncode == 2, proc.stderr
    assert expected in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr
    assert not list((tmp_path / "s").glob("capture/*/manifest.json"))


def _angle_to_frontal(cam) -> float:
    return float(np.degrees(np.arccos(np.clip(-cam.R[2] @ np.array([0.0, 0.0, 1.0]), -1, 1))))


def test_dlib_sees_a_face(tiny):
    """dlib's HOG detector finds the actor in >= 80 % of near-frontal frames; its 68-point model is near the truth."""
    import dlib
    import face_recognition_models

    from stages.ground_truth import ground_truth

    art = tiny.artifact("capture")
    gt = ground_truth(art)
    session = Session.load(art)
    detector = dlib.get_frontal_face_detector()
    predictor = dlib.shape_predictor(face_recognition_models.pose_predictor_model_location())
    rates, nmes = {}, []
    for ci, cam_id in enumerate(session.cameras):
        if _angle_to_frontal(gt.cameras[cam_id]) > 30:
            continue
        found = total = 0
        for take, n in session.takes.items():
            lm = gt.take(take)["landmarks2d"][:, ci]
            for f in range(0, n, 2):
                rgb = cv2.cvtColor(cv2.imread(str(art / "frames" / take / cam_id / f"{f:06d}.png")), cv2.COLOR_BGR2RGB)
                faces = detector(rgb, 1)
                total += 1
                if not faces:
                    continue
                found += 1
                shape = predictor(rgb, max(faces, key=lambda r: r.area()))
                pred = np.array([[p.x, p.y] for p in shape.parts()], float)
                io = np.linalg.norm(lm[f, 36] - lm[f, 45])
                nmes.append(np.linalg.norm(pred - lm[f], axis=1).mean() / io)
        rates[cam_id] = found / total
    print("dlib HOG detection rate per camera:", rates, "mean NME_io:", float(np.mean(nmes)))
    assert len(rates) >= 4
    assert min(rates.values()) >= 0.8, rates
    assert float(np.mean(nmes)) <= 0.10


def test_synthetic_studio_renders_a_supplied_face_rig(tmp_path):
    """The same generator plays the performance on ICT-FaceKit (ARKit-style targets)."""
    ict = shared_dataset("ict-facekit") / "FaceXModel"

    def on_ict(doc: dict) -> None:
        doc["sources"] = {"actor_rig": str(ict), "rig": str(ict)}
        synthetic = doc["params"]["capture"]["synthetic"]
        synthetic["studio"]["rings"] = [{"elevation_deg": 0, "azimuths_deg": [0]}]
        synthetic["script"].update(words_per_take=1, expression_takes=[["openmouth"]])
        synthetic["board_captures"] = 2
        synthetic["face_rig"] = {"neutral": "generic_neutral_mesh.obj", "targets": "*.obj", "scale": 0.01,
                                 "landmarks": ict_landmarks(ict.parent), "offset": [0.0, 0.015, -0.02]}

    path = tiny_variant(tmp_path / "ict.yaml", on_ict)
    summary = json.loads(facestudio("run", "--dataset", str(path), "--store", str(tmp_path / "s"), "--until", "capture",
                                    "--json").stdout)
    art = tmp_path / "s" / "capture" / summary["stages"]["capture"]["key"]
    from stages.ground_truth import ground_truth

    gt = ground_truth(art)
    take = gt.take("expressions01")
    info = gt.labels("expressions01")
    seq = info["sequences"][0]
    peak = (seq["start"] + seq["end"]) // 2
    cam = "eye_p000_l"
    ci = info["cameras"].index(cam)
    rest = cv2.imread(str(art / "frames" / "expressions01" / cam / "000000.png")).astype(float)
    open_ = cv2.imread(str(art / "frames" / "expressions01" / cam / f"{peak:06d}.png")).astype(float)
    lm_rest, lm_open = take["landmarks2d"][0, ci], take["landmarks2d"][peak, ci]
    assert np.linalg.norm(lm_open[57] - lm_open[51]) > np.linalg.norm(lm_rest[57] - lm_rest[51]) + 5  # the jaw opened
    x0, y0 = lm_open[48:68].min(0).astype(int)
    x1, y1 = lm_open[48:68].max(0).astype(int)
    assert np.abs(open_[y0:y1, x0:x1] - rest[y0:y1, x0:x1]).mean() > 5  # and the mouth region shows it
    background = rest[2, 2]
    for p in lm_rest[[8, 30, 36, 45]]:
        assert np.abs(rest[int(p[1]), int(p[0])] - background).sum() > 30  # landmarks fall on the face
    assert not (art / "rig").exists()  # the studio's own face rig stays where the dataset keeps it
