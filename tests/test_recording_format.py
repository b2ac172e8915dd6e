"""docs/recording-format.md on recordings built by hand: PNG-folder takes, `units`, and each validation
error the page lists, through `facestudio run --until capture` (a few frames of 64 x 48, about a second a run)."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from conftest import REPO, facestudio

from stages.capture.session import Session

CAMERAS = ("cam_a", "cam_b")
WIDTH, HEIGHT = 64, 48
BOARD = "charuco:5x7:40mm:30mm:DICT_6X6_250"


def images(n: int, seed: int) -> list[np.ndarray]:
    """n distinct RGB frames of smooth noise (so H.264 packets have some size)."""
    rng = np.random.default_rng(seed)
    return [cv2.GaussianBlur(rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8), (5, 5), 0) for _ in range(n)]


def make_recording(root: Path, takes: dict[str, int] | None = None, png_takes: tuple[str, ...] = (),
                   frame_name: str = "{:06d}.png", **session) -> dict[tuple[str, str], list[np.ndarray]]:
    """A recording in the studio layout; returns the RGB frames written per (take, camera)."""
    from stages.capture.recording import write_video

    takes = takes or {"t1": 6}
    data = {"actor": "hand-made", "fps": 25, "units": "m", "cameras": list(CAMERAS), "resolution": [WIDTH, HEIGHT],
            "board": BOARD, "takes": list(takes), **session}
    root.mkdir(parents=True)
    (root / "session.yaml").write_text(yaml.safe_dump(data))
    written = {}
    for ti, (take, n) in enumerate(takes.items()):
        for ci, cam in enumerate(CAMERAS):
            frames = images(n, 10 * ti + ci)
            if take in png_takes:
                folder = root / "takes" / take / cam
                folder.mkdir(parents=True)
                for i, rgb in enumerate(frames):
                    cv2.imwrite(str(folder / frame_name.format(i)), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            else:
                write_video(root / "takes" / take / f"{cam}.mp4", frames, 25)
            written[take, cam] = frames
    for ci, cam in enumerate(CAMERAS):
        (root / "calib" / cam).mkdir(parents=True)
        for n, rgb in enumerate(images(2, 100 + ci)):
            cv2.imwrite(str(root / "calib" / cam / f"{n}.png"), rgb)
    return written


def run_capture(tmp_path: Path, root: Path, check: bool = True):
    spec = tmp_path / "spec.yaml"
    spec.write_text(yaml.safe_dump({"name": "hand-made", "dag": str(REPO / "dag.yaml"), "sources": {"recording": str(root)},
                                    "params": {"capture": {"mode": "recording"}}}))
    return facestudio("run", "--dataset", str(spec), "--store", str(tmp_path / "s"), "--until", "capture", "--json",
                      check=check, timeout=120)


def capture_artifact(tmp_path: Path, root: Path) -> Path:
    summary = json.loads(run_capture(tmp_path, root).stdout)
    return tmp_path / "s" / "capture" / summary["stages"]["capture"]["key"]


def assert_one_clear_error(tmp_path: Path, root: Path, expected: str | re.Pattern) -> str:
    """Exit code 2, one `error:` message containing `expected` (which names the file), no traceback, no artifact."""
    proc = run_capture(tmp_path, root, check=False)
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    if isinstance(expected, re.Pattern):
        assert expected.search(proc.stderr), proc.stderr
    else:
        assert expected in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stderr.count("error:") == 1, proc.stderr
    assert not list((tmp_path / "s").glob("capture/*/manifest.json"))
    return proc.stderr


def truncate_keeping_index(path: Path, keep_packets: int, zero: bool = False) -> int:
    """Rewrite an mp4 with its index (moov) in front (faststart), then cut the file, or zero it, from the start
    of packet `keep_packets` on: the header still counts every frame, the stream breaks off. Returns that count."""
    import av

    front = path.with_suffix(".faststart.mp4")
    with av.open(str(path)) as src, av.open(str(front), "w", options={"movflags": "+faststart"}) as dst:
        out = dst.add_stream_from_template(src.streams.video[0])
        for packet in src.demux(src.streams.video[0]):
            if packet.dts is None:  # the demuxer's empty flush packet
                continue
            packet.stream = out
            dst.mux(packet)
    data = front.read_bytes()
    front.unlink()
    assert data.find(b"moov") < data.find(b"mdat"), "the index must come before the media data"
    with av.open(str(path)) as container:
        header = container.streams.video[0].frames
    path.write_bytes(data)
    with av.open(str(path)) as container:
        starts = [p.pos for p in container.demux(container.streams.video[0]) if p.size]
    assert len(starts) == header > keep_packets
    cut = starts[keep_packets]
    path.write_bytes(data[:cut] + bytes(len(data) - cut) if zero else data[:cut])
    with av.open(str(path)) as container:  # the index survives: it still says every frame is there
        assert container.streams.video[0].frames == header
    return header


# --- what a well-formed recording becomes ---

def test_png_folder_take_is_ingested_frame_for_frame(tmp_path):
    """takes/<take>/<camera>/<frame>.png beside an mp4 take: PNG frames are copied losslessly and in order."""
    root = tmp_path / "rec"
    written = make_recording(root, takes={"video": 4, "stills": 5}, png_takes=("stills",))
    art = capture_artifact(tmp_path, root)
    session = Session.load(art)
    assert session.takes == {"video": 4, "stills": 5} and session.cameras == CAMERAS
    metrics = json.loads((art / "manifest.json").read_text())["metrics"]
    assert metrics["frames"] == 9 and metrics["camera_frames"] == 18
    for cam in CAMERAS:
        stored = sorted((art / "frames" / "stills" / cam).glob("*.png"))
        assert [p.name for p in stored] == [f"{i:06d}.png" for i in range(5)]
        for path, rgb in zip(stored, written["stills", cam]):
            np.testing.assert_array_equal(cv2.imread(str(path))[..., ::-1], rgb)  # lossless, same order
        # the mp4 take beside it: every frame decoded, each nearest to the frame encoded in its place
        decoded = [cv2.imread(str(p))[..., ::-1].astype(int) for p in sorted((art / "frames" / "video" / cam).glob("*.png"))]
        assert len(decoded) == 4
        err = np.array([[np.abs(d - rgb).mean() for rgb in written["video", cam]] for d in decoded])
        assert (err.argmin(1) == np.arange(4)).all(), err
    for cam in CAMERAS:  # board captures are copied under their own names
        assert session.board_captures[cam] == ("0.png", "1.png")
        assert (art / "calib" / cam / "1.png").exists()


def test_png_folder_take_with_unpadded_frame_numbers_keeps_their_order(tmp_path):
    """`<frame>.png` numbered 0, 1, ..., 11 without zero padding: frame 10 is still the eleventh frame."""
    root = tmp_path / "rec"
    written = make_recording(root, takes={"stills": 12}, png_takes=("stills",), frame_name="{}.png")
    art = capture_artifact(tmp_path, root)
    for cam in CAMERAS:
        stored = sorted((art / "frames" / "stills" / cam).glob("*.png"))
        assert len(stored) == 12
        for i, (path, rgb) in enumerate(zip(stored, written["stills", cam])):
            assert np.array_equal(cv2.imread(str(path))[..., ::-1], rgb), f"stored frame {i} is not source frame {i}"


@pytest.mark.parametrize("units, scale", [("m", 1.0), ("cm", 0.01), ("mm", 0.001)])
def test_units_become_source_units_scale(tmp_path, units, scale):
    """`units: m|cm|mm`: the artifact is in metres, session.json records metres per source unit."""
    root = tmp_path / "rec"
    make_recording(root, takes={"t1": 3}, units=units)
    data = json.loads((capture_artifact(tmp_path, root) / "session.json").read_text())
    assert data["units"] == "m"
    assert data["source_units_scale"] == scale


def test_units_default_to_metres(tmp_path):
    root = tmp_path / "rec"
    make_recording(root, takes={"t1": 3})
    text = (root / "session.yaml").read_text()
    (root / "session.yaml").write_text("\n".join(ln for ln in text.splitlines() if not ln.startswith("units:")) + "\n")
    assert Session.load(capture_artifact(tmp_path, root)).source_units_scale == 1.0


# --- each documented validation error: one message naming the file, exit code 2, no artifact ---

def _edit_session(root: Path, **changes) -> None:
    data = yaml.safe_load((root / "session.yaml").read_text())
    data.update(changes)
    (root / "session.yaml").write_text(yaml.safe_dump(data))


def _at(root: Path, needle: str, nth: int = 1) -> str:
    """`<root>/session.yaml:<line>`, the line of the nth line holding `needle`."""
    path = root / "session.yaml"
    lines = [i for i, line in enumerate(path.read_text().splitlines(), 1) if needle in line]
    return f"{path}:{lines[nth - 1]}"


def test_session_yaml_missing(tmp_path):
    root = tmp_path / "rec"
    make_recording(root)
    (root / "session.yaml").unlink()
    assert_one_clear_error(tmp_path, root, f"{root / 'session.yaml'}: missing: a recording starts with session.yaml")


def test_session_yaml_malformed(tmp_path):
    root = tmp_path / "rec"
    make_recording(root)
    (root / "session.yaml").write_text("actor: [unclosed\nfps: 25\n")
    assert_one_clear_error(tmp_path, root, f"{root / 'session.yaml'}: invalid YAML")


def test_session_yaml_field_of_the_wrong_type(tmp_path):
    root = tmp_path / "rec"
    make_recording(root)
    _edit_session(root, fps="fast")
    assert_one_clear_error(tmp_path, root, f"{_at(root, 'fps:')}: fps: Input should be a valid number")


def test_unknown_units(tmp_path):
    root = tmp_path / "rec"
    make_recording(root)
    _edit_session(root, units="inch")
    assert_one_clear_error(tmp_path, root, f"{_at(root, 'units:')}: units 'inch' must be m, cm or mm")


def test_camera_listed_twice(tmp_path):
    root = tmp_path / "rec"
    make_recording(root)
    _edit_session(root, cameras=[*CAMERAS, CAMERAS[0]])
    assert_one_clear_error(tmp_path, root, f"{_at(root, '- cam_a', nth=2)}: camera 'cam_a' is listed twice")


def test_take_folder_missing(tmp_path):
    root = tmp_path / "rec"
    make_recording(root)
    _edit_session(root, takes=["t1", "t2"])
    assert_one_clear_error(tmp_path, root,
                           f"{root / 'takes' / 't2'}: take 't2' is listed in session.yaml but has no folder")


def test_calib_folder_for_an_unknown_camera(tmp_path):
    root = tmp_path / "rec"
    make_recording(root)
    shutil.copytree(root / "calib" / "cam_a", root / "calib" / "cam_z")
    assert_one_clear_error(tmp_path, root, f"{root / 'calib' / 'cam_z'}: camera 'cam_z' is not in session.yaml's cameras")


def test_png_take_of_another_resolution(tmp_path):
    root = tmp_path / "rec"
    make_recording(root, png_takes=("t1",))
    _edit_session(root, resolution=[WIDTH * 2, HEIGHT])
    assert_one_clear_error(tmp_path, root, f"{root / 'takes' / 't1' / 'cam_a'}: resolution 64x48, but session.yaml "
                                           "says 128x48")


def test_png_take_with_unequal_frame_counts(tmp_path):
    root = tmp_path / "rec"
    make_recording(root, png_takes=("t1",))
    (root / "takes" / "t1" / "cam_b" / "000005.png").unlink()
    assert_one_clear_error(tmp_path, root, f"{root / 'takes' / 't1' / 'cam_b'}: 5 frames, but "
                                           f"{root / 'takes' / 't1' / 'cam_a'} has 6")


def test_truncated_video_decodes_fewer_frames_than_its_header_says(tmp_path):
    """The file ends after 3 of 8 packets, its index intact: the truncation branch, not an unreadable file."""
    root = tmp_path / "rec"
    make_recording(root, takes={"t1": 8})
    video = root / "takes" / "t1" / "cam_b.mp4"
    assert truncate_keeping_index(video, keep_packets=3) == 8
    assert_one_clear_error(tmp_path, root, f"{video}: decoded 3 frames, but its header says 8: truncated or corrupt video")


def test_video_whose_stream_breaks_off(tmp_path):
    """The file keeps its length and index, but its media data is zeros from the 4th packet on."""
    root = tmp_path / "rec"
    make_recording(root, takes={"t1": 8})
    video = root / "takes" / "t1" / "cam_b.mp4"
    assert truncate_keeping_index(video, keep_packets=3, zero=True) == 8
    stderr = assert_one_clear_error(tmp_path, root, re.compile(re.escape(f"{video}: the video breaks off after ")
                                                               + r"(\d) frames"))
    assert int(re.search(r"breaks off after (\d) frames", stderr).group(1)) < 8


# --- hostile and bad input (issue 12) ---

def flip_media_bytes(path: Path, frame: int | None = None, count: int = 64) -> int:
    """Invert `count` bytes in the middle of one packet's data, the container (its index, every packet's size and
    place) untouched: the packet of `frame`, or by default the one holding the middle of the mdat payload.
    Returns the number of the frame that packet holds."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        tb, rate, start = stream.time_base, stream.average_rate, stream.start_time or 0
        packets = [(p.pos, p.size, round((p.pts - start) * tb * rate)) for p in container.demux(stream) if p.size]
    middle = (packets[0][0] + packets[-1][0] + packets[-1][1]) // 2
    pos, size, number = next(p for p in packets if (p[2] == frame if frame is not None else p[0] <= middle < p[0] + p[1]))
    data = bytearray(path.read_bytes())
    at = pos + size // 2 - count // 2
    data[at:at + count] = bytes(b ^ 0xFF for b in data[at:at + count])
    path.write_bytes(bytes(data))
    return number


def moving(n: int, seed: int) -> list[np.ndarray]:
    """n frames of one noise picture sliding right a pixel a frame: later frames are predicted from earlier ones."""
    big = cv2.GaussianBlur(np.random.default_rng(seed).integers(0, 256, (HEIGHT, WIDTH + n, 3), dtype=np.uint8), (5, 5), 0)
    return [np.ascontiguousarray(big[:, n - i:n - i + WIDTH]) for i in range(n)]


@pytest.mark.parametrize("frame", [None, 4])  # the middle of the mdat payload (in the keyframe), a predicted frame
def test_corrupt_video_names_the_file_and_the_damaged_frames(tmp_path, frame):
    """Bytes inverted inside one packet's media data: the file opens and all 8 frames decode without an exception
    (ingest used to take them silently), but the decoder had to conceal errors in that frame, and the frames after
    it, up to the next keyframe, are predicted from it."""
    import av

    from stages.capture.recording import write_video

    root = tmp_path / "rec"
    make_recording(root, takes={"t1": 8})
    video = root / "takes" / "t1" / "cam_b.mp4"
    write_video(video, moving(8, 7), 25)
    with av.open(str(video)) as container:
        clean = [f.to_ndarray(format="yuv420p") for f in container.decode(video=0)]
    hit = flip_media_bytes(video, frame)
    assert hit == (frame if frame is not None else 0)
    with av.open(str(video)) as container:
        assert container.streams.video[0].frames == 8
        decoded = [f.to_ndarray(format="yuv420p") for f in container.decode(video=0)]
    assert len(decoded) == 8
    garbled = [i for i, (a, b) in enumerate(zip(decoded, clean)) if not np.array_equal(a, b)]
    # the keyframe, and every frame after it; frame 4, and the B-frames 1-3 decoded after it, and every later frame
    assert garbled == list(range(hit if frame is None else 1, 8))
    assert_one_clear_error(tmp_path, root, f"{video}: corrupt video: the decoder found errors in frame {hit} (frames "
                                           f"{garbled[0]}-7, decoded after it up to the next keyframe, may be damaged "
                                           "by it)")


def test_png_take_with_a_frame_of_another_size(tmp_path):
    """Every frame's size is checked (from its PNG header), not only the first one's."""
    root = tmp_path / "rec"
    make_recording(root, png_takes=("t1",))
    odd = root / "takes" / "t1" / "cam_b" / "000003.png"
    cv2.imwrite(str(odd), np.zeros((HEIGHT // 2, WIDTH // 2, 3), np.uint8))
    assert_one_clear_error(tmp_path, root, f"{odd}: resolution 32x24, but session.yaml says 64x48 "
                                           "(take 't1', camera 'cam_b': 1 of 6 frames differ)")


def test_png_frame_sizes_are_read_from_the_header_alone(tmp_path, monkeypatch):
    """Validation reads 24 bytes of each frame, not the image: a frame whose pixel data is cut off still passes
    validation (its decode at ingest fails, naming it)."""
    from stages.capture import recording

    root = tmp_path / "rec"
    make_recording(root, png_takes=("t1",))
    frame = root / "takes" / "t1" / "cam_a" / "000002.png"
    frame.write_bytes(frame.read_bytes()[:40])
    monkeypatch.setattr(recording.cv2, "imread", lambda *a, **k: pytest.fail("validation decoded an image"))
    validated = recording.validate_recording(root)
    assert validated.frame_counts == {"t1": 6}


@pytest.mark.parametrize("frame_name", ["{:06d}.png", "{}.png"])
def test_png_take_with_a_gap_in_its_frame_numbers(tmp_path, frame_name):
    """Frames 0, 1, 2, 4, 5, 6: as many as the other camera's, but frame 3 is missing; closing the gap up would shift
    every later frame against the other camera."""
    root = tmp_path / "rec"
    make_recording(root, png_takes=("t1",), frame_name=frame_name)
    folder = root / "takes" / "t1" / "cam_b"
    (folder / frame_name.format(3)).unlink()
    shutil.copy(folder / frame_name.format(5), folder / frame_name.format(6))
    assert_one_clear_error(tmp_path, root, f"{folder}: take 't1', camera 'cam_b': frame 3 missing between 0 and 6")


def test_png_take_with_a_frame_number_twice(tmp_path):
    root = tmp_path / "rec"
    make_recording(root, png_takes=("t1",), frame_name="{}.png")
    folder = root / "takes" / "t1" / "cam_a"
    (folder / "5.png").rename(folder / "004.png")  # 4.png and 004.png: both frame 4
    stderr = assert_one_clear_error(tmp_path, root, re.compile(r"take 't1', camera 'cam_a': frame number 4 again"))
    assert str(folder) in stderr


@pytest.mark.parametrize("value, message", [(".nan", "fps: Input should be a finite number (got nan)"),
                                            (".inf", "fps: Input should be a finite number (got inf)"),
                                            ("-.inf", "fps: Input should be a finite number (got -inf)"),
                                            ("0", "fps: Input should be greater than 0 (got 0)"),
                                            ("-25", "fps: Input should be greater than 0 (got -25)")])
def test_fps_must_be_a_finite_positive_number(tmp_path, value, message):
    root = tmp_path / "rec"
    make_recording(root)
    path = root / "session.yaml"
    path.write_text(re.sub(r"(?m)^fps: .*$", f"fps: {value}", path.read_text()))
    assert_one_clear_error(tmp_path, root, f"{_at(root, 'fps:')}: {message}")


@pytest.mark.parametrize("camera", ["03", "3cam", "cam.a", "cam a", "-cam"])
def test_camera_ids_are_validated_at_ingest(tmp_path, camera):
    """A camera id starts with a letter or '_' and goes on in letters, digits, '_', '-' (docs/recording-format.md):
    `03` used to pass ingest and break calibrate's cameras.yaml export after the full solve."""
    root = tmp_path / "rec"
    make_recording(root)
    (root / "takes" / "t1" / "cam_a.mp4").rename(root / "takes" / "t1" / f"{camera}.mp4")
    (root / "calib" / "cam_a").rename(root / "calib" / camera)
    _edit_session(root, cameras=[camera, "cam_b"])
    first_item = int(_at(root, "cameras:").rsplit(":", 1)[1]) + 1  # `- '03'`, the line below `cameras:`
    assert_one_clear_error(tmp_path, root, f"{root / 'session.yaml'}:{first_item}: camera id {camera!r} must start "
                                           "with a letter or '_'")


def test_camera_ids_that_are_valid(tmp_path):
    root = tmp_path / "rec"
    make_recording(root)
    for old, new in (("cam_a", "_cam-A1"), ("cam_b", "B")):
        (root / "takes" / "t1" / f"{old}.mp4").rename(root / "takes" / "t1" / f"{new}.mp4")
        (root / "calib" / old).rename(root / "calib" / new)
    _edit_session(root, cameras=["_cam-A1", "B"])
    assert Session.load(capture_artifact(tmp_path, root)).cameras == ("_cam-A1", "B")


@pytest.mark.parametrize("spec, message", [
    ("chessboard:0x0", "a chessboard of 0x0 inner corners is too small"),
    ("chessboard:1x5:25mm", "a chessboard of 1x5 inner corners is too small"),
    ("chessboard:9x2", "a chessboard of 9x2 inner corners is too small"),
    ("charuco:1x5:40mm:30mm:DICT_6X6_250", "a ChArUco board of 1x5 squares holds no inner corner"),
    ("charuco:5x1:40mm:30mm:DICT_6X6_250", "a ChArUco board of 5x1 squares holds no inner corner"),
    ("charuco:0x0:40mm:30mm:DICT_6X6_250", "a ChArUco board of 0x0 squares holds no inner corner"),
])
def test_parse_board_refuses_boards_without_a_usable_inner_corner(spec, message):
    from calibration.boards import parse_board
    from calibration.errors import CalibrationError

    with pytest.raises(CalibrationError) as err:
        parse_board(spec)
    assert str(err.value).startswith(f"board spec {spec!r}: {message}")


@pytest.mark.parametrize("spec, corners", [("chessboard:3x3", 9), ("charuco:2x2:40mm:30mm:DICT_6X6_250", 1)])
def test_the_smallest_boards_reach_opencv_without_a_crash(spec, corners):
    from calibration.boards import detect, parse_board

    board = parse_board(spec)
    assert len(board.object_points()) == corners
    gray = board.image(4000, 0.01)
    assert len(detect(board, gray)) in (0, corners)


def test_a_board_too_small_in_session_yaml(tmp_path):
    root = tmp_path / "rec"
    make_recording(root)
    _edit_session(root, board="chessboard:0x0")
    assert_one_clear_error(tmp_path, root, f"{_at(root, 'board:')}: board spec 'chessboard:0x0': a chessboard of 0x0 "
                                           "inner corners is too small")


def test_decode_workers_below_one_fail_when_the_spec_is_loaded(tmp_path):
    """capture's decode_workers: 0 (a thread pool of none) is refused at load, naming the spec's line."""
    from pipeline.errors import SpecError
    from pipeline.spec import load_dataset

    root = tmp_path / "rec"
    make_recording(root)
    spec = tmp_path / "spec.yaml"
    spec.write_text(yaml.safe_dump({"name": "hand-made", "dag": str(REPO / "dag.yaml"), "sources": {"recording": str(root)},
                                    "params": {"capture": {"mode": "recording", "decode_workers": 0}}}))
    line = next(i for i, text in enumerate(spec.read_text().splitlines(), 1) if "decode_workers" in text)
    with pytest.raises(SpecError) as err:
        load_dataset(spec)
    assert str(err.value).startswith(f"{spec}:{line}: ")
    assert "capture.decode_workers" in str(err.value) and "greater than or equal to 1" in str(err.value)
    proc = facestudio("run", "--dataset", str(spec), "--store", str(tmp_path / "s"), "--until", "capture",
                      check=False, timeout=120)
    assert proc.returncode == 2 and f"{spec}:{line}: " in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert not list((tmp_path / "s").glob("capture/*/manifest.json"))
