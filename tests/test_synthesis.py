"""Synthesis: German text to visemes, the exports, `facestudio animate` on the tiny preset, and the 3-D viewer in a
real browser."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, facestudio

from stages.labels import load_label_table

# Checked by hand: gruut-lang-de's pronunciation (IPA), read as DISC, through datasets/visemes.yaml. Zeit, Schnee,
# Wetter and Nebel go through the corrections of stages/synthesis/text.py (the lexicon has them wrong).
VISEMES = {
    "Regen": "R E - - T", "Sonne": "S O T -", "Wolken": "F O L - T", "Wind": "F I T T", "morgen": "P O R - - T",
    "Temperatur": "T E P P - R A T U R", "Italien": "I T A L I - T", "Schnee": "$ T E", "Gewitter": "- - F I T R",
    "Nebel": "T E P - L", "Grad": "- R A T", "Sturm": "$ T U R P", "Wetter": "F E T R", "Luft": "L U F T",
    "Süden": "S U T - T", "Osten": "O T T - T", "Mama": "P A P A", "Fisch": "F I $", "Auto": "A U T O",
    "Hund": "- U T T", "Käse": "- E S -", "Milch": "P I L -", "Brot": "P R O T", "Zeit": "T T A I T",
    "Löwe": "L O F -", "Bücher": "P U - R", "Pferd": "P F E R T", "Haus": "- A U T", "Eis": "A I T",
    "zwölf": "T T F O L F",
}


@pytest.fixture(scope="module")
def table():
    return load_label_table(REPO / "datasets" / "visemes.yaml")


def test_german_words_become_the_hand_checked_visemes(table):
    from stages.synthesis.text import words

    got = {w.text: " ".join(w.visemes) for w in words(" ".join(VISEMES), table)}
    assert got == VISEMES


def test_numbers_and_abbreviations_are_spelled_out_and_pauses_become_rest(table):
    from pipeline.errors import UserError
    from stages.synthesis.text import labels_of, words

    spoken = [w.text for w in words("Bei 23 °C, z.B. Regen.", table)]
    assert spoken == ["Bei", "dreiundzwanzig", "Grad", "Celsius", "zum", "Beispiel", "Regen"]
    labels = labels_of(words("Regen und Wind", table), "<idle>")
    assert labels == ["<idle>", "R", "E", "-", "-", "T", "<idle>", "U", "T", "T", "<idle>", "F", "I", "T", "T", "<idle>"]
    with pytest.raises(UserError, match="empty"):
        words("  ", table)
    with pytest.raises(UserError, match="yields no phonemes"):
        words("... !", table)


def test_glb_round_trips_with_15_morph_targets_and_an_animation(tmp_path):
    pygltflib = pytest.importorskip("pygltflib")
    from stages.synthesis.exports import quaternion_xyzw, write_glb

    rng = np.random.default_rng(0)
    x0 = rng.normal(size=(30, 3)).astype(np.float32) * 0.05
    basis = rng.normal(size=(15, 30, 3)).astype(np.float32) * 0.01
    faces = np.array([[0, 1, 2], [2, 3, 4], [5, 6, 7]])
    uvs = rng.uniform(size=(30, 2))
    weights = rng.normal(size=(12, 15))
    poses = np.zeros((12, 6))
    poses[:, 0] = np.linspace(0, 0.01, 12)
    poses[:, 4] = np.linspace(0, 0.2, 12)
    path = tmp_path / "face.glb"
    write_glb(path, x0, basis, faces, uvs, b"\x89PNG fake", weights, poses, poses[0], 25.0)
    gltf = pygltflib.GLTF2().load(str(path))
    prim = gltf.meshes[0].primitives[0]
    assert len(prim.targets) == 15 and len(gltf.animations) == 1
    assert {c.target.path for c in gltf.animations[0].channels} == {"weights", "translation", "rotation"}
    blob = gltf.binary_blob()

    def read(index: int, width: int) -> np.ndarray:
        acc = gltf.accessors[index]
        view = gltf.bufferViews[acc.bufferView]
        dtype = np.uint32 if acc.componentType == 5125 else np.float32
        return np.frombuffer(blob, dtype, acc.count * width, view.byteOffset).reshape(acc.count, width)

    np.testing.assert_allclose(read(prim.attributes.POSITION, 3), x0)
    np.testing.assert_allclose(read(prim.targets[7]["POSITION"], 3), basis[7])
    np.testing.assert_array_equal(read(prim.indices, 1).reshape(-1, 3), faces)
    samplers = gltf.animations[0].samplers
    times = read(samplers[0].input, 1).ravel()
    np.testing.assert_allclose(times, np.arange(12) / 25.0, atol=1e-6)
    np.testing.assert_allclose(read(samplers[0].output, 1).reshape(12, 15), weights, atol=1e-6)
    np.testing.assert_allclose(read(samplers[2].output, 4), quaternion_xyzw(poses[:, 3:6]), atol=1e-6)
    np.testing.assert_allclose(read(samplers[1].output, 3)[-1], [0.01, 0, 0], atol=1e-6)


def _frames_of(video: Path) -> np.ndarray:
    import av

    with av.open(str(video)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def _quad_scene():
    """A 50 cm square 1 m in front of a 64 x 48 camera, its texture a chequerboard, as the synthesis renders it."""
    from calibration.camera import Camera
    from stages.synthesis.synthesize import Synthesizer

    x0 = np.array([[-0.25, -0.25, 1.0], [0.25, -0.25, 1.0], [0.25, 0.25, 1.0], [-0.25, 0.25, 1.0]])
    faces = np.array([[0, 2, 1], [0, 3, 2]])  # counter-clockwise as OpenGL sees it through the y-down camera
    uvs = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    base = np.kron((np.indices((8, 8)).sum(0) % 2)[..., None] * np.ones(3), np.ones((4, 4, 1)))  # (32, 32, 3)
    K = np.array([[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]])
    camera = Camera("front", 64, 48, K, np.array([-0.3, 0.1, 0.0, 0.0]))

    def decode(latents):
        return np.full((len(latents), 8, 8, 3), 0.5, np.float32), np.zeros((len(latents), 1))

    synthesizer = Synthesizer(decode, x0, np.zeros((1, 4, 3)), faces, uvs, base, (0.25, 0.25, 0.5, 0.5))
    return synthesizer, camera


def test_the_renderer_keys_its_distortion_maps_by_the_intrinsics_not_the_camera_name():
    import dataclasses

    from stages.synthesis.synthesize import orbit

    synthesizer, camera = _quad_scene()
    pose = np.zeros(6)
    turned = [orbit(camera, pose, np.array([0, 0, 1.0]), np.array([0, 1.0, 0]), a) for a in np.radians([-10, 0, 10])]
    synthesizer.frames(np.zeros((3, 1)), turned, np.zeros((3, 6)))
    assert len({c.id for c in turned}) == 3 and len(synthesizer.renderer.views) == 1  # one lens, one map
    # the same name with another lens: its own map, so the same picture as a renderer that never saw the first
    other_lens = dataclasses.replace(camera, dist=np.array([0.3, 0.0, 0.0, 0.0]))
    after = synthesizer.frames(np.zeros((1, 1)), [other_lens], np.zeros((1, 6))).images[0]
    fresh, _ = _quad_scene()
    alone = fresh.frames(np.zeros((1, 1)), [other_lens], np.zeros((1, 6))).images[0]
    first = synthesizer.frames(np.zeros((1, 1)), [camera], np.zeros((1, 6))).images[0]
    assert len(synthesizer.renderer.views) == 2
    np.testing.assert_array_equal(after, alone)
    assert np.abs(after.astype(int) - first.astype(int)).max() > 50  # the lenses bend the chequerboard apart


def test_frames_are_posed_and_rendered_on_one_blas_thread(monkeypatch):
    """OpenBLAS's threads spin after each product and take the cores from the software rasteriser."""
    from threadpoolctl import threadpool_info

    import stages.synthesis.synthesize as synthesize

    def blas_threads():
        return {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}

    seen = []
    posed_mesh = synthesize.posed_mesh

    def recording(*args, **kwargs):
        seen.append(blas_threads())
        return posed_mesh(*args, **kwargs)

    monkeypatch.setattr(synthesize, "posed_mesh", recording)
    synthesizer, camera = _quad_scene()
    before = blas_threads()
    frames = synthesizer.frames(np.zeros((2, 1)), [camera, camera], np.zeros((2, 6)))
    assert seen == [{1}, {1}] and blas_threads() == before
    assert frames.images.shape == (2, 48, 64, 3) and frames.timing.frames == 2
    assert frames.images[..., 0].max() - frames.images[..., 0].min() > 200  # the chequerboard is in the picture


@pytest.mark.slow
def test_animate_on_the_tiny_preset(tiny_copy, tmp_path):
    store = str(tiny_copy.store)
    clip, export = tmp_path / "mama.mp4", tmp_path / "export"
    # "Mama" is not among the synthetic actor's words: gruut's lexicon gives its visemes
    proc = facestudio("animate", "--dataset", "datasets/tiny.yaml", "--store", store, "--text", "Mama", "--out", str(clip),
                      "--export", str(export), "--explain")
    assert "P A P A" in proc.stdout and "labels with the network's durations" in proc.stdout
    params = json.loads((export / "parameters.json").read_text())["frames"]
    frames = _frames_of(clip)
    assert len(frames) == len(params) > 4
    labels = [r["label"] for r in params]
    assert labels[0] == "<idle>" and "P" in labels and "A" in labels
    p_frame, a_frame = labels.index("P"), labels.index("A")
    assert np.abs(frames[p_frame].astype(int) - frames[a_frame].astype(int)).mean() > 0.2  # the mouth moved
    manifest = json.loads((export / "manifest.json").read_text())
    assert set(manifest["models"]) == {"animation", "vae", "facemodel", "texture", "calibrate", "track"}
    assert len(list((export / "textures").glob("*.png"))) == len(params)
    assert (export / "parameters.csv").read_text().count("\n") == len(params) + 1
    slow = tmp_path / "slow.mp4"
    facestudio("animate", "--dataset", "datasets/tiny.yaml", "--store", store, "--labels", "<idle>,P,A,P,A,<idle>",
               "--speed", "0.5", "--out", str(slow))
    normal = tmp_path / "normal.mp4"
    facestudio("animate", "--dataset", "datasets/tiny.yaml", "--store", store, "--labels", "<idle>,P,A,P,A,<idle>",
               "--out", str(normal))
    assert len(_frames_of(slow)) / len(_frames_of(normal)) == pytest.approx(2.0, rel=0.2)
    pygltflib = pytest.importorskip("pygltflib")
    gltf = pygltflib.GLTF2().load(str(export / "face.glb"))
    assert len(gltf.meshes[0].primitives[0].targets) == 15 and len(gltf.animations) == 1


@pytest.mark.parametrize("args, message", [
    (["--text", " "], "--text is empty"),
    (["--text", "..."], "yields no phonemes"),
    (["--labels", "A,Q"], "unknown label 'Q'; the animation network knows: P T - L F I E A O U R S $"),
    (["--labels", "A", "--speed", "0"], "--speed 0.0: must be > 0"),
    (["--labels", "A", "--out", "/no/such/folder/clip.mp4"], "the folder /no/such/folder does not exist"),
    (["--labels", "A", "--style", "1"], "give two numbers"),
    (["--labels-file", "LABELS"], "a labels file is a list of label names"),
])
def test_animate_refuses_bad_input_with_one_message(tiny, tmp_path, args, message):
    labels = tmp_path / "labels.json"
    labels.write_text(json.dumps({"labels": ["A"]}))
    out = tmp_path / "never.mp4"
    args = [str(labels) if a == "LABELS" else a for a in args]
    if "--out" not in args:
        args += ["--out", str(out)]
    proc = facestudio("animate", "--dataset", "datasets/tiny.yaml", "--store", str(tiny.store), *args, check=False)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert message in " ".join((proc.stdout + proc.stderr).split())
    assert not out.exists() and not list(tmp_path.glob(".animate-*"))


def test_animate_names_the_run_to_do_when_stages_are_not_current(tmp_path):
    proc = facestudio("animate", "--dataset", "datasets/tiny.yaml", "--store", str(tmp_path / "empty"), "--labels", "A",
                      check=False)
    said = " ".join((proc.stdout + proc.stderr).split())
    assert proc.returncode == 2 and "facestudio run --dataset" in said and "--until animation" in said


@pytest.mark.browser
def test_viewer_draws_the_mesh_and_follows_the_slider(tiny, tmp_path):
    if not (shutil.which("chromium") and shutil.which("chromedriver")):
        if os.environ.get("CI"):
            pytest.fail("chromium + chromium-driver are missing: `make setup` installs them as root")
        pytest.skip("chromium and chromedriver are not installed")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    site = tmp_path / "site"
    facestudio("report", "--dataset", "datasets/tiny.yaml", "--store", str(tiny.store), "--out", str(site))
    page = site / "stages" / "preview" / "viewer" / "index.html"
    assert page.is_file() and "viewer/index.html" in (site / "stages" / "preview.html").read_text()
    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium")
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--no-first-run", f"--user-data-dir={tmp_path / 'profile'}",
                 "--window-size=900,700", "--autoplay-policy=no-user-gesture-required"):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=options, service=Service(shutil.which("chromedriver")))
    try:
        driver.get(page.as_uri())
        driver.set_script_timeout(60)
        wait_drawn = "const done = arguments[0]; const t0 = performance.now(); (function poll() { " \
                     "if (window.viewerState && window.viewerState.drawn > 3 || performance.now() - t0 > 50000) done(); " \
                     "else setTimeout(poll, 100); })();"
        driver.execute_async_script(wait_drawn)
        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == [], errors

        def pixels() -> np.ndarray:
            import base64

            import cv2

            uri = driver.execute_script("return document.querySelector('canvas').toDataURL('image/png')")
            return cv2.imdecode(np.frombuffer(base64.b64decode(uri.split(",")[1]), np.uint8), cv2.IMREAD_COLOR).astype(int)

        driver.find_element("id", "play").click()  # pause
        first = pixels()
        background = first[2, 2]
        assert (np.abs(first - background).sum(axis=2) > 30).mean() > 0.02  # the face covers part of the canvas
        last = driver.execute_script("return window.viewerState.frame")
        target = 0 if last > 10 else 20
        driver.execute_script("const s = document.getElementById('frame'); s.value = arguments[0]; "
                              "s.dispatchEvent(new Event('input'));", target)
        driver.execute_async_script("const done = arguments[0]; const n = window.viewerState.drawn; (function poll() { "
                                    "if (window.viewerState.drawn > n + 2) done(); else setTimeout(poll, 50); })();")
        assert driver.execute_script("return window.viewerState.frame") == target
        assert np.abs(pixels() - first).mean() > 0.05  # another frame: other weights and texture
        # the preview's clips play in this browser (H.264 in mp4)
        driver.get((site / "stages" / "preview.html").as_uri())
        playable = driver.execute_async_script(
            "const done = arguments[0]; const v = document.querySelector('video'); v.muted = true; "
            "v.play().then(() => setTimeout(() => done(v.currentTime > 0 && v.videoWidth > 0), 800), e => done(String(e)));")
        assert playable is True, playable
    finally:
        driver.quit()
