"""The studio's recording layout (docs/recording-format.md), its validation and its ingest.

    session.yaml                      actor, fps, units, cameras, resolution, board
    calib/<camera>/<n>.png            synchronised board captures
    takes/<take>/<camera>.mp4         or takes/<take>/<camera>/<frame>.png
    annotations/<take>.eaf|.TextGrid|.csv
    rig/                              neutral mesh with UVs, targets, landmarks.json
    ground_truth/                     synthetic recordings only

Ingest decodes every video once into the frame store, `frames/<take>/<camera>/<frame:06d>.png`
(lossless, one file per frame, so later stages read any frame at random and fan out per frame).
"""

from __future__ import annotations

import re
import struct
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from calibration.boards import parse_board
from calibration.errors import CalibrationError
from pipeline.errors import UserError
from pipeline.yamlfile import load_yaml
from stages.image_io import write_image

from .session import Session

TAKE_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
# A camera id names folders and files, and is a key of calibrate's cameras.yaml (OpenCV's FileStorage takes keys
# that start with a letter or '_' and go on in letters, digits, '_', '-' or spaces) and a word of COLMAP's
# images.txt (no spaces): `03` passed ingest and broke calibrate after its full solve.
CAMERA_ID = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*$")
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1]


class StudioSession(BaseModel):
    """The studio's session.yaml."""

    model_config = ConfigDict(extra="forbid")
    actor: str
    fps: float = Field(gt=0, allow_inf_nan=False)  # .nan and .inf are YAML floats
    units: str = "m"
    cameras: list[str]
    resolution: tuple[int, int]  # width, height of every camera
    board: str
    takes: list[str] | None = None  # default: the folders of takes/

    @field_validator("board")
    @classmethod
    def _board(cls, value: str) -> str:
        parse_board(value)
        return value


def _at(path: Path, loc: tuple) -> str:
    """`path:line` of the value at loc in a YAML file that parses (`path` alone where it is not found)."""
    line = load_yaml(path).line(loc)
    return f"{path}:{line}" if line else str(path)


def read_session(root: Path) -> StudioSession:
    """session.yaml, validated; each problem is one UserError naming the file and the line of the value."""
    path = root / "session.yaml"
    if not path.exists():
        raise UserError(f"{path}: missing: a recording starts with session.yaml (actor, fps, cameras, resolution, board)")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise UserError(f"{path}: invalid YAML: {exc}") from None
    if isinstance(data, dict) and not data.get("board"):
        raise UserError(f"{path}: no board spec: add e.g. `board: charuco:5x7:40mm:30mm:DICT_6X6_250` "
                        "naming the calibration board that calib/ shows")
    try:
        session = StudioSession.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = tuple(err["loc"])
        got = f" (got {err['input']!r})" if not isinstance(err.get("input"), (dict, list)) else ""
        raise UserError(f"{_at(path, loc)}: {'.'.join(map(str, loc)) or 'document'}: {err['msg']}{got}") from None
    except CalibrationError as exc:  # the board spec, from the validator
        raise UserError(f"{_at(path, ('board',))}: {exc}") from None
    for i, cam in enumerate(session.cameras):
        if not CAMERA_ID.match(cam):
            raise UserError(f"{_at(path, ('cameras', i))}: camera id {cam!r} must start with a letter or '_' and go on "
                            "in letters, digits, '_' or '-' (it names files and is a key of calibrate's cameras.yaml)")
    if len(set(session.cameras)) != len(session.cameras):
        i, dup = next((i, c) for i, c in enumerate(session.cameras) if c in session.cameras[:i])
        raise UserError(f"{_at(path, ('cameras', i))}: camera {dup!r} is listed twice")
    if session.units not in ("m", "mm", "cm"):
        raise UserError(f"{_at(path, ('units',))}: units {session.units!r} must be m, cm or mm")
    return session


@dataclass
class TakeSource:
    name: str
    videos: dict[str, Path]  # camera -> mp4 or folder of PNGs


def _take_sources(root: Path, session: StudioSession) -> list[TakeSource]:
    takes_dir = root / "takes"
    if not takes_dir.is_dir():
        raise UserError(f"{takes_dir}: missing: a recording needs takes/<take>/<camera>.mp4")
    folders = sorted(p.name for p in takes_dir.iterdir() if p.is_dir() and not p.name.startswith("."))
    names = session.takes if session.takes is not None else folders
    seen: dict[str, str] = {}
    for i, name in enumerate(names):
        if name.lower() in seen:
            where = _at(root / "session.yaml", ("takes", i)) if session.takes is not None else root / "session.yaml"
            raise UserError(f"{where}: duplicate take id {name!r} (also {seen[name.lower()]!r}); "
                            "take ids must be unique, ignoring case")
        seen[name.lower()] = name
        if not TAKE_ID.match(name):
            raise UserError(f"{takes_dir / name}: take id {name!r} must be letters, digits, '_', '.', '-'")
        if not (takes_dir / name).is_dir():
            raise UserError(f"{takes_dir / name}: take {name!r} is listed in session.yaml but has no folder")
    out = []
    for name in names:
        folder = takes_dir / name
        entries = {p.stem if p.suffix else p.name: p for p in folder.iterdir() if not p.name.startswith(".")}
        for cam in session.cameras:
            if cam not in entries:
                raise UserError(f"{folder}: camera {cam!r} is missing (expected {folder / (cam + '.mp4')} "
                                f"or {folder / cam}/ with PNG frames)")
        extra = sorted(set(entries) - set(session.cameras))
        if extra:
            raise UserError(f"{folder / entries[extra[0]].name}: camera {extra[0]!r} is not in session.yaml's cameras")
        out.append(TakeSource(name, {cam: entries[cam] for cam in session.cameras}))
    return out


def _video_info(path: Path) -> tuple[int, float, tuple[int, int]]:
    import av

    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            rate = float(stream.average_rate or stream.guessed_rate or 0)
            frames = stream.frames
            if not frames:
                frames = sum(1 for _ in container.decode(stream))
            return frames, rate, (stream.codec_context.width, stream.codec_context.height)
    except (av.error.FFmpegError, IndexError, OSError) as exc:
        raise UserError(f"{path}: unreadable video ({exc})") from None


def _frames_of(path: Path) -> list[Path]:
    """A PNG take's frames in the order of the numbers in their names (2.png before 10.png, padded or not)."""
    def natural(p: Path) -> list:
        return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", p.name)]

    return sorted((p for p in path.iterdir() if p.suffix.lower() == ".png"), key=natural)


def _frame_number(path: Path) -> int | None:
    """The frame number in a PNG frame's name: its last run of digits (`000012.png`, `12.png`, `cam_a_0012.png`)."""
    digits = re.findall(r"\d+", path.stem)
    return int(digits[-1]) if digits else None


def _ranges(numbers: list[int], most: int = 8) -> str:
    """Sorted numbers as `3, 7-9, 12` (the first `most` runs, then how many numbers in all)."""
    runs: list[list[int]] = []
    for k in numbers:
        if runs and k == runs[-1][1] + 1:
            runs[-1][1] = k
        else:
            runs.append([k, k])
    text = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:most])
    return text + (f", ... ({len(numbers)} in all)" if len(runs) > most else "")


def _check_frame_numbers(take: str, cam: str, folder: Path, frames: list[Path]) -> None:
    """The frames of a PNG take are numbered without gaps or repeats: the frame store numbers them 0, 1, ...
    in order, so a missing number would shift every later frame against the other cameras."""
    numbers = [_frame_number(p) for p in frames]
    if None in numbers:
        raise UserError(f"{frames[numbers.index(None)]}: take {take!r}, camera {cam!r}: the frame's name has no "
                        "frame number (PNG frames are named <frame>.png, e.g. 000000.png)")
    first: dict[int, Path] = {}
    for p, k in zip(frames, numbers):
        if k in first:
            raise UserError(f"{p}: take {take!r}, camera {cam!r}: frame number {k} again (also {first[k].name})")
        first[k] = p
    lo, hi = min(numbers), max(numbers)
    missing = sorted(set(range(lo, hi + 1)) - set(numbers))
    if missing:
        raise UserError(f"{folder}: take {take!r}, camera {cam!r}: frame{'s' if len(missing) > 1 else ''} "
                        f"{_ranges(missing)} missing between {lo} and {hi}: every later frame would shift "
                        "against the other cameras")
    if numbers != sorted(numbers):
        i = next(i for i in range(1, len(numbers)) if numbers[i] < numbers[i - 1])
        raise UserError(f"{frames[i]}: take {take!r}, camera {cam!r}: frame names sort as {frames[i - 1].name} before "
                        f"{frames[i].name}, against their frame numbers: name the frames alike")


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_size(path: Path) -> tuple[int, int]:
    """Width and height from a PNG's IHDR chunk (the first 24 bytes), without decoding the image."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as exc:
        raise UserError(f"{path}: unreadable image ({exc.strerror})") from None
    if len(head) < 24 or head[:8] != PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise UserError(f"{path}: not a PNG image (no PNG header)")
    width, height = struct.unpack(">II", head[16:24])
    return width, height


def _check_png_take(take: str, cam: str, folder: Path, frames: list[Path], resolution: tuple[int, int]) -> None:
    """Every frame of a PNG take has session.yaml's resolution (read from the PNG headers)."""
    res = tuple(resolution)
    sizes = [_png_size(p) for p in frames]
    bad = [i for i, size in enumerate(sizes) if size != res]
    if not bad:
        return
    if len(bad) == len(frames) and len(set(sizes)) == 1:  # the camera's frames all alike: the folder is wrong
        raise UserError(f"{folder}: resolution {sizes[0][0]}x{sizes[0][1]}, but session.yaml says {res[0]}x{res[1]}")
    i = bad[0]
    raise UserError(f"{frames[i]}: resolution {sizes[i][0]}x{sizes[i][1]}, but session.yaml says {res[0]}x{res[1]} "
                    f"(take {take!r}, camera {cam!r}: {len(bad)} of {len(frames)} frames differ)")


@dataclass
class ValidatedRecording:
    root: Path
    session: StudioSession
    takes: list[TakeSource]
    frame_counts: dict[str, int]


def validate_recording(root: Path) -> ValidatedRecording:
    """Every check before any work: each problem is one UserError naming the file."""
    if not root.is_dir():
        raise UserError(f"{root}: the recording folder does not exist")
    session = read_session(root)
    takes = _take_sources(root, session)
    counts: dict[str, int] = {}
    for take in takes:
        per_cam = {}
        for cam, path in take.videos.items():
            if path.is_dir():
                frames = _frames_of(path)
                if not frames:
                    raise UserError(f"{path}: no PNG frames")
                _check_frame_numbers(take.name, cam, path, frames)
                _check_png_take(take.name, cam, path, frames, session.resolution)
                n = len(frames)
            else:
                n, rate, size = _video_info(path)
                if abs(rate - session.fps) > 0.01 * session.fps:
                    raise UserError(f"{path}: {rate:g} fps, but session.yaml says {session.fps:g}")
                if tuple(size) != tuple(session.resolution):
                    raise UserError(f"{path}: resolution {size[0]}x{size[1]}, but session.yaml says "
                                    f"{session.resolution[0]}x{session.resolution[1]}")
            per_cam[cam] = n
        if len(set(per_cam.values())) > 1:
            lo = min(per_cam, key=per_cam.get)
            hi = max(per_cam, key=per_cam.get)
            raise UserError(f"{take.videos[lo]}: {per_cam[lo]} frames, but {take.videos[hi]} has {per_cam[hi]}: "
                            f"the cameras of take {take.name!r} must have equal frame counts")
        counts[take.name] = next(iter(per_cam.values()))
    calib = root / "calib"
    if not calib.is_dir():
        raise UserError(f"{calib}: missing: board captures calib/<camera>/<n>.png are needed to calibrate")
    for folder in sorted(p for p in calib.iterdir() if p.is_dir()):
        if folder.name not in session.cameras:
            raise UserError(f"{folder}: camera {folder.name!r} is not in session.yaml's cameras")
    return ValidatedRecording(root, session, takes, counts)


def _decode_video(path: Path, out_dir: Path, expected: int) -> int:
    """Decode every frame into out_dir/<n:06d>.png. Damaged media data is an error naming the frames: the
    decoder conceals what it cannot decode and goes on (a frame it flags corrupt), or refuses a packet, and
    the frames after a damaged one, up to the next keyframe, are predicted from it. Bit errors the H.264
    syntax cannot tell from data (it has no checksums) decode without a sign and cannot be found."""
    import av

    out_dir.mkdir(parents=True, exist_ok=True)
    n = 0
    damaged: list[int] = []  # frame numbers the decoder flagged corrupt or whose packet it refused
    refused: list[int] = []  # indices of refused packets among those with data
    first_error = ""
    order: list[tuple[int, bool]] = []  # (frame number, keyframe) of each packet with data, in decode order
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            rate = stream.average_rate or stream.guessed_rate
            start = stream.start_time or 0

            def number(pts: int | None, fallback: int) -> int:  # the frame's number in the file, from its time
                if pts is None or not rate or stream.time_base is None:
                    return fallback
                return round((pts - start) * stream.time_base * rate)

            for packet in container.demux(stream):
                if packet.size:
                    order.append((number(packet.pts, len(order)), packet.is_keyframe))
                try:
                    frames = packet.decode()
                except av.error.FFmpegError as exc:
                    if packet.size:
                        refused.append(len(order) - 1)
                        damaged.append(order[-1][0])
                    first_error = first_error or str(exc)
                    continue
                for frame in frames:
                    if frame.is_corrupt:
                        damaged.append(number(frame.pts, n))
                    if not damaged:  # once damaged, only decode on, to name every damaged frame
                        write_image(str(out_dir / f"{n:06d}.png"), _to_bgr(frame), PNG_PARAMS)
                    n += 1
    except av.error.FFmpegError as exc:  # the container itself breaks off
        raise UserError(f"{path}: the video breaks off after {n} frames ({exc})") from None
    if refused and refused == list(range(refused[0], len(order))):  # every packet from the first refused one on
        raise UserError(f"{path}: the video breaks off after {n} frames ({first_error})")
    if first_error and not damaged:  # only the decoder's flush failed
        raise UserError(f"{path}: the video breaks off after {n} frames ({first_error})")
    if damaged:
        raise UserError(f"{path}: corrupt video: {_damage(sorted(set(damaged)), order)}; "
                        "copy the file from the camera again or re-export it")
    if n != expected:
        raise UserError(f"{path}: decoded {n} frames, but its header says {expected}: truncated or corrupt video")
    return n


def _damage(damaged: list[int], order: list[tuple[int, bool]]) -> str:
    """`the decoder found errors in frame 4 (frames 1-7, decoded after it up to the next keyframe, may be
    damaged by it)`: a frame predicts from frames decoded before it, which with B-frames can be later ones."""
    decoded = [k for k, _ in order]
    spoilt = set(damaged)
    for k in damaged:
        if k in decoded:
            i = decoded.index(k)
            j = next((j for j in range(i + 1, len(order)) if order[j][1]), len(order))
            spoilt.update(decoded[i:j])
    one = len(damaged) == 1
    text = f"the decoder found errors in frame{'' if one else 's'} {_ranges(damaged)}"
    if len(spoilt) > len(damaged):
        text += (f" (frames {_ranges(sorted(spoilt))}, decoded after {'it' if one else 'them'} up to the next keyframe, "
                 f"may be damaged by {'it' if one else 'them'})")
    return text


def _to_bgr(frame) -> np.ndarray:
    """Colour conversion by OpenCV (BT.601) rather than swscale, whose SIMD paths depend on buffer
    alignment and so would make decoded frames, and every digest after them, vary between runs."""
    if frame.format.name == "yuv420p":
        return cv2.cvtColor(frame.to_ndarray(format="yuv420p"), cv2.COLOR_YUV2BGR_I420)
    return frame.to_ndarray(format="bgr24")


def _copy_frames(path: Path, out_dir: Path) -> int:
    out_dir.mkdir(parents=True, exist_ok=True)
    frames = _frames_of(path)
    for i, src in enumerate(frames):
        img = cv2.imread(str(src), cv2.IMREAD_COLOR)
        if img is None:
            raise UserError(f"{src}: unreadable image")
        write_image(str(out_dir / f"{i:06d}.png"), img, PNG_PARAMS)
    return len(frames)


def ingest(recording: ValidatedRecording, out: Path, workers: int = 2,
           progress: Callable[[int], None] | None = None) -> dict:
    """Decode every take and camera into out/frames, copy board captures to out/calib, write out/session.json;
    returns its content (`Session.to_json()`)."""
    jobs = [(take.name, cam, path) for take in recording.takes for cam, path in take.videos.items()]

    def one(job: tuple[str, str, Path]) -> int:
        take, cam, path = job
        target = out / "frames" / take / cam
        n = _copy_frames(path, target) if path.is_dir() else _decode_video(path, target, recording.frame_counts[take])
        if progress:
            progress(1)
        return n

    with ThreadPoolExecutor(max_workers=workers) as pool:
        list(pool.map(one, jobs))
    captures: dict[str, tuple[str, ...]] = {}  # camera -> board capture file names
    for cam in recording.session.cameras:
        folder = recording.root / "calib" / cam
        names = sorted(p.name for p in folder.glob("*.png")) if folder.is_dir() else []
        for name in names:
            img = cv2.imread(str(folder / name), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise UserError(f"{folder / name}: unreadable board capture")
            (out / "calib" / cam).mkdir(parents=True, exist_ok=True)
            write_image(str(out / "calib" / cam / name), img, PNG_PARAMS)
        captures[cam] = tuple(names)
    s = recording.session
    scale = {"m": 1.0, "cm": 0.01, "mm": 0.001}[s.units]
    session = Session(actor=s.actor, fps=s.fps, units="m", source_units_scale=scale, cameras=tuple(s.cameras),
                      resolution=s.resolution, board=s.board,
                      takes={t.name: recording.frame_counts[t.name] for t in recording.takes}, board_captures=captures)
    session.save(out)
    return session.to_json()


def fps_fraction(fps: float) -> Fraction:
    return Fraction(fps).limit_denominator(1001)


_X264_FLAGS = {"sse2": "SSE2", "pni": "SSE3", "ssse3": "SSSE3", "sse4_1": "SSE4.1", "sse4_2": "SSE4.2",
               "avx": "AVX", "fma": "FMA3", "bmi1": "BMI1", "bmi2": "BMI2", "avx2": "AVX2", "abm": "LZCNT"}


def _x264_asm() -> str:
    """x264's asm set without AVX-512, whose routines read uninitialised memory here (found by encoding
    the same frames twice in one process: the bitstreams differed; with AVX2 and below they did not)."""
    try:
        flags = next(ln for ln in open("/proc/cpuinfo") if ln.startswith("flags")).split(":", 1)[1].split()
    except (OSError, StopIteration):
        return ""
    if not any(f.startswith("avx512") for f in flags):
        return ""
    return ":asm=" + ",".join(name for flag, name in _X264_FLAGS.items() if flag in flags)


def _yuv_frame(rgb: np.ndarray):
    """A yuv420p frame converted by OpenCV (see _to_bgr), its line padding zeroed: x264 reads past the
    width, and uninitialised padding made the bitstream differ from run to run."""
    import av

    h, w = rgb.shape[:2]
    i420 = cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_I420)
    planes = (i420[:h], i420[h:h + h // 4].reshape(h // 2, w // 2), i420[h + h // 4:].reshape(h // 2, w // 2))
    frame = av.VideoFrame(w, h, "yuv420p")
    for plane, data in zip(frame.planes, planes):
        padded = np.zeros((data.shape[0], plane.line_size), np.uint8)
        padded[:, :data.shape[1]] = data
        plane.update(padded.tobytes())
    return frame


def write_video(path: Path, frames: list[np.ndarray], fps: float, crf: int = 16) -> None:
    """H.264 mp4 written bit-exactly (no timestamps or encoder strings), so equal frames give equal files."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w", options={"fflags": "+bitexact"}) as container:
        stream = container.add_stream("libx264", rate=fps_fraction(fps))
        stream.width, stream.height = frames[0].shape[1], frames[0].shape[0]
        stream.pix_fmt = "yuv420p"
        # One encoder thread, and no AVX-512: each made the bitstream vary from run to run.
        stream.codec_context.thread_count = 1
        stream.options = {"crf": str(crf), "preset": "fast", "flags": "+bitexact",
                          "x264-params": "threads=1:lookahead-threads=1:sliced-threads=0" + _x264_asm()}
        stream.codec_context.time_base = Fraction(1) / fps_fraction(fps)
        for index, rgb in enumerate(frames):
            frame = _yuv_frame(rgb)
            frame.pts = index  # without timestamps x264's rate control reads undefined frame durations
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
