"""The synthetic studio: renders a recording, in the studio's own layout, with exact ground truth.

It writes what a studio delivers (session.yaml, calib/, takes/*.mp4, annotations/, rig/: the face rig)
plus ground_truth/ (cameras, per-frame head pose and face rig weights, 2-D and 3-D landmarks, board poses,
label tracks). The capture stage then ingests that folder exactly as it ingests a real recording.
Poses follow docs/conventions.md: a frame's head pose is a pose6 of the face frame in the world
(`T_from_pose6(pose)` is T_world_face), board poses are 4x4 T_world_board.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator

from calibration.boards import BoardSpec, parse_board
from calibration.camera import Camera
from calibration.errors import CalibrationError
from calibration.poses import R_from_axis_angle, T_from_pose6, T_from_R_t, transform_points
from pipeline.errors import UserError
from stages.annotation_files import Interval, write_eaf, write_textgrid
from stages.image_io import write_image
from stages.labels import LabelTable

from .face_rig import CONTROLS, FaceRig, load_face_rig, procedural_head, write_face_rig
from .performance import ARKIT_CONTROLS, ScriptSpec, Take, build_script, frame_labels
from .render import Material, Renderer, one_blas_thread, sensor
from .studio import CameraRigSpec, look_at, make_camera_rig

BACKGROUND = (0.36, 0.38, 0.41)


class SuppliedFaceRig(BaseModel):
    """How to drive a face rig the dataset brings (source `actor_rig`) instead of the procedural head."""

    model_config = ConfigDict(extra="forbid")
    neutral: str = "neutral.obj"
    targets: str = "targets/*.obj"
    exclude: list[str] = []
    landmarks: list[int] = []  # empty: the face rig folder's landmarks.json
    scale: float = 1.0  # to metres
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # metres, added after scaling
    controls: dict[str, dict[str, float]] = Field(default_factory=lambda: dict(ARKIT_CONTROLS))
    skin: tuple[float, float, float] = (0.80, 0.60, 0.50)


class SyntheticSpec(BaseModel):
    """The recipe of a synthetic recording (the `synthetic` param of the capture stage)."""

    model_config = ConfigDict(extra="forbid")
    actor: str = "synthetic-actor"
    face_rig: SuppliedFaceRig | None = None
    studio: CameraRigSpec
    script: ScriptSpec = Field(default_factory=ScriptSpec)
    # A fine board that overfills the narrow lenses (more corners per image) with markers at 0.6 of the
    # square, which leave the corner refinement room (docs/stages/calibrate.md measures both).
    board: str = "charuco:9x12:25mm:15mm:DICT_4X4_250"
    board_captures: int = 8
    board_tilt_deg: float = 35.0
    noise_sigma: float = 0.006
    blur_sigma: float = 0.5
    supersample: int = 2
    texture_size: int = 1024
    # the technician's landmark clicks the synthetic studio stands in for: ground truth on this share of
    # each take's frames, in every camera (the actor predictor trains on them; the rest is scored)
    landmark_clicks_fraction: float = Field(0.04, ge=0.0, le=0.05)

    @field_validator("board")
    @classmethod
    def _board(cls, value: str) -> str:
        try:
            parse_board(value)
        except CalibrationError as exc:  # pydantic reports a ValueError as this param's error
            raise ValueError(str(exc)) from None
        return value


def board_poses(n: int, tilt_deg: float, rng: np.random.Generator, board: BoardSpec, spread: float = 0.10) -> list[np.ndarray]:
    """Board poses T_world_board (4x4) around where the actor sits, facing the cameras with varied tilt, spread
    so that the corners reach every part of the images (principal point and distortion need that)."""
    T_world_board = []
    w, h = board.size
    for _ in range(n):
        centre = np.array([rng.uniform(-spread, spread), rng.uniform(-spread, spread), rng.uniform(-0.05, 0.15)])
        facing = np.array([np.sin(np.radians(rng.uniform(-30, 30))), np.sin(np.radians(rng.uniform(-15, 15))), 1.0])
        R_view, _ = look_at(centre + facing, centre)  # camera-like frame looking back at the board
        tilt = np.radians(rng.uniform(-tilt_deg, tilt_deg, 2))
        roll = np.radians(rng.uniform(-25, 25))
        R_tilt = R_from_axis_angle(np.array([tilt[0], tilt[1], roll]))
        R = R_view.T @ R_tilt  # board x, y, z = the viewing frame's axes: z into the board
        T_world_board.append(T_from_R_t(R, centre - R @ np.array([w / 2, h / 2, 0.0])))
    return T_world_board


def board_mesh(renderer: Renderer, board: BoardSpec, margin: float = 0.015):
    """The printed board (with a white margin) as a textured quad; returns the mesh and its outline in
    board coordinates, for `place_board`.

    The texture is padded white to power-of-two sides and sampled trilinearly without anisotropic
    filtering: the mip levels of a non-power-of-two texture, and Mesa's anisotropic sampling, each moved
    the detected corners by some 15 um per view (docs/stages/calibrate.md)."""
    img = board.image(px_per_m=6000, margin=margin)
    h_img, w_img = img.shape
    canvas = np.full((1 << (h_img - 1).bit_length(), 1 << (w_img - 1).bit_length()), 255, np.uint8)
    canvas[:h_img, :w_img] = img
    rgb = np.repeat(canvas[..., None], 3, axis=2)
    u1, v0 = w_img / canvas.shape[1], 1 - h_img / canvas.shape[0]  # v runs up the image (the texture is flipped)
    w, h = board.size
    corners = np.array([[-margin, -margin, 0], [w + margin, -margin, 0], [w + margin, h + margin, 0], [-margin, h + margin, 0]])
    uvs = np.array([[0, 1], [u1, 1], [u1, v0], [0, v0]], float)
    faces = np.array([[0, 2, 1], [0, 3, 2]], np.int32)  # facing -z of the board: towards the viewer
    mesh = renderer.mesh(faces, uvs, rgb, Material(ambient=0.55, specular=0.02, shininess=8), 4, anisotropy=1.0)
    return mesh, corners


def place_board(mesh, outline: np.ndarray, T_world_board: np.ndarray) -> None:
    """Move the board quad to this pose; its normal faces the viewer (-z of the board)."""
    normal = -T_world_board[:3, 2]
    mesh.vbo.write(np.hstack([transform_points(T_world_board, outline), np.tile(normal, (4, 1))]).astype("f4").tobytes())


BOARD_RUN = 25  # board captures a render job takes (each job builds the board's mesh once)


def board_captures(spec: SyntheticSpec, cameras: list[Camera], renderer: Renderer, T_world_board: list[np.ndarray],
                   seed: int, captures: Sequence[int] | None = None) -> Iterator[tuple[int, Camera, np.ndarray]]:
    """(capture index, camera, RGB image) of the board at each pose, seen by every camera through its sensor;
    `captures`: only these capture indices (the same images as in the whole series)."""
    board = parse_board(spec.board)
    sheet, outline = board_mesh(renderer, board)
    for n in range(len(T_world_board)) if captures is None else captures:
        place_board(sheet, outline, T_world_board[n])
        for ci, cam in enumerate(cameras):
            ideal = renderer.render(cam, [sheet], BACKGROUND)
            yield n, cam, sensor(ideal, cam, np.random.default_rng([seed, ci, 10_000 + n]), spec.noise_sigma, spec.blur_sigma)


def head_world(face_rig: FaceRig, weights: np.ndarray, pose6: np.ndarray) -> np.ndarray:
    """The face rig's vertices at these control weights, in the world: pose6 is the face frame's pose."""
    return transform_points(T_from_pose6(pose6), face_rig.deformed(weights))


def supplied_face_rig(folder: Path, spec: SuppliedFaceRig) -> FaceRig:
    """A studio's face rig driven by the performance's controls: each control becomes a fixed blend of the
    face rig's own targets (spec.controls), so the script plays on any face rig."""
    loaded = load_face_rig(folder, spec.neutral, spec.targets, spec.landmarks or None, spec.scale, tuple(spec.exclude))
    missing = sorted({t for mix in spec.controls.values() for t in mix} - set(loaded.targets))
    if missing:
        raise UserError(f"{folder}: the face rig has no targets {', '.join(missing)} named in capture param "
                        "synthetic.face_rig.controls")
    offset = np.asarray(spec.offset, float)
    targets = {c: sum((w * loaded.targets[t] for t, w in spec.controls.get(c, {}).items()), np.zeros_like(loaded.vertices))
               for c in CONTROLS}
    albedo = np.zeros((4, 4, 3), np.uint8) + (np.asarray(spec.skin) * 255).astype(np.uint8)
    uvs = loaded.uvs if loaded.uvs is not None else np.full((len(loaded.vertices), 2), 0.5)
    return FaceRig(loaded.vertices + offset, loaded.faces, uvs, targets, loaded.landmarks, albedo, None, loaded.name,
                   weld=loaded.weld)


def render_recording(spec: SyntheticSpec, table: LabelTable, out: Path, seed: int,
                     progress: Callable[[str, int, int], None] | None = None, rig_folder: Path | None = None) -> dict[str, Any]:
    """Render the whole synthetic recording into `out` in the studio layout; returns a summary.

    With `rig_folder` (the face rig of the dataset's `actor_rig` source, and spec.face_rig) the actor is
    that face rig; it is not copied into the recording, since the dataset already holds it."""
    rng = np.random.default_rng(seed)
    if spec.face_rig is not None:
        if rig_folder is None:
            raise UserError("capture param synthetic.face_rig is set, but the dataset gives no `actor_rig` source folder")
        face_rig = supplied_face_rig(rig_folder, spec.face_rig)
    else:
        face_rig = procedural_head(texture_size=spec.texture_size, seed=seed)
    cameras = make_camera_rig(spec.studio, rng)
    board = parse_board(spec.board)
    takes = build_script(spec.script, table, rng, np.random.default_rng([seed, 1]))
    renderer = Renderer(supersample=spec.supersample)
    head = renderer.mesh(face_rig.faces, face_rig.uvs, face_rig.albedo, Material(), len(face_rig.vertices),
                         weld=face_rig.weld)
    albedo = face_rig.albedo.copy()
    gt = out / "ground_truth"
    gt.mkdir(parents=True)
    (gt / "cameras.json").write_text(json.dumps({"cameras": [c.to_json() for c in cameras]}, indent=1))
    if spec.face_rig is None:
        write_face_rig(face_rig, out / "rig")

    total = sum(t.frames for t in takes) * len(cameras) + spec.board_captures * len(cameras)
    done = 0

    def tick(what: str, n: int = 1) -> None:
        nonlocal done
        done += n
        if progress:
            progress(what, done, total)

    # the cameras' videos in one process per core, each with its own GL context (the renders of one process are
    # the renders of many: a frame's image depends on its mesh, its eyes and the camera only)
    workers = max(1, min(len(os.sched_getaffinity(0)), len(cameras)))
    shares = [list(range(k, len(cameras), workers)) for k in range(workers)]
    pool = None
    if workers > 1:
        pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_start_renderer,
                                   initargs=(face_rig, spec.supersample))
    try:
        with one_blas_thread():  # this process poses heads beside the render processes
            for take in takes:
                jobs = [(take, cameras, share, seed, spec, out) for share in shares]
                rendering = [pool.submit(_render_videos, None, *job) for job in jobs] if pool is not None else []
                # the take's truth while its videos render (7 ms a frame to pose the head for its landmarks)
                lm3d = np.stack([head_world(face_rig, take.weights[f], take.pose[f])[face_rig.landmarks]
                                 for f in range(take.frames)])
                _write_take_truth(gt, out, take, cameras, lm3d, table, spec.script.fps)
                if pool is None:
                    tick("render", _render_videos((face_rig, renderer, head, albedo), *jobs[0]))
                for job in as_completed(rendering):
                    tick("render", job.result())
        T_world_board = board_poses(spec.board_captures, spec.board_tilt_deg, rng, board)
        # the board captures too, in runs of consecutive captures (an image depends on its pose and camera only)
        runs = [list(range(n, min(n + BOARD_RUN, len(T_world_board)))) for n in range(0, len(T_world_board), BOARD_RUN)]
        if pool is None:
            for run in runs:
                tick("board", _render_boards(renderer, spec, cameras, T_world_board, seed, run, out))
        else:
            jobs = [pool.submit(_render_boards, None, spec, cameras, T_world_board, seed, run, out) for run in runs]
            for job in as_completed(jobs):
                tick("board", job.result())
    finally:
        if pool is not None:
            pool.shutdown()
    (gt / "board_poses.json").write_text(json.dumps({"board": board.text, "poses": [T.tolist() for T in T_world_board]}))
    session = {"actor": spec.actor, "fps": spec.script.fps, "units": "m", "cameras": [c.id for c in cameras],
               "resolution": [spec.studio.width, spec.studio.height], "board": board.text,
               "takes": [t.name for t in takes]}
    (out / "session.yaml").write_text(yaml.safe_dump(session, sort_keys=False))
    return {"cameras": len(cameras), "takes": len(takes), "frames": sum(t.frames for t in takes),
            "camera_frames": sum(t.frames for t in takes) * len(cameras), "board_captures": len(T_world_board)}


_RENDER_STATE: tuple | None = None  # a render process's (face rig, renderer, head mesh, albedo)


def _start_renderer(face_rig: FaceRig, supersample: int) -> None:
    global _RENDER_STATE
    one_blas_thread()  # a render process: for good
    renderer = Renderer(supersample=supersample)
    head = renderer.mesh(face_rig.faces, face_rig.uvs, face_rig.albedo, Material(), len(face_rig.vertices),
                         weld=face_rig.weld)
    _RENDER_STATE = (face_rig, renderer, head, face_rig.albedo.copy())


def _render_videos(state: tuple | None, take: Take, cameras: list[Camera], share: list[int], seed: int,
                   spec: SyntheticSpec, out: Path) -> int:
    """The videos of cameras `share` (indices into cameras) for one take; returns the camera-frames rendered.
    state: (face rig, renderer, head mesh, albedo), or None for this render process's own."""
    from .recording import write_video

    face_rig, renderer, head, albedo = state or _RENDER_STATE
    frames: dict[int, list[np.ndarray]] = {ci: [] for ci in share}
    for f in range(take.frames):
        head.update(head_world(face_rig, take.weights[f], take.pose[f]))
        if face_rig.eyes is not None:
            face_rig.eyes.paint(albedo, take.eyes[f, 0], tuple(take.eyes[f, 1:]))  # the whole eye region, anew
            head.set_texture(albedo)
        for ci in share:
            ideal = renderer.render(cameras[ci], [head], BACKGROUND)
            noise_rng = np.random.default_rng([seed, ci, f, len(take.name)])
            frames[ci].append(sensor(ideal, cameras[ci], noise_rng, spec.noise_sigma, spec.blur_sigma))
    for ci in share:
        write_video(out / "takes" / take.name / f"{cameras[ci].id}.mp4", frames[ci], spec.script.fps)
    return take.frames * len(share)


def _render_boards(renderer: Renderer | None, spec: SyntheticSpec, cameras: list[Camera], T_world_board: list[np.ndarray],
                   seed: int, captures: list[int], out: Path) -> int:
    """calib/<camera>/<n>.png of the board captures n in `captures`, in every camera; returns the images written.
    renderer: None for this render process's own."""
    from .recording import PNG_PARAMS

    for n, cam, img in board_captures(spec, cameras, renderer or _RENDER_STATE[1], T_world_board, seed, captures):
        target = out / "calib" / cam.id / f"{n:03d}.png"
        target.parent.mkdir(parents=True, exist_ok=True)
        write_image(str(target), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), PNG_PARAMS)
    return len(captures) * len(cameras)


def _write_take_truth(gt: Path, out: Path, take: Take, cameras: list[Camera], lm3d: np.ndarray, table: LabelTable,
                      fps: float) -> None:
    """A take's ground truth (weights, pose, landmarks, labels, eyes) and its annotation files."""
    lm2d = np.stack([cam.project(lm3d.reshape(-1, 3)).reshape(take.frames, 68, 2) for cam in cameras], axis=1)
    labels, sequences = frame_labels(take, table)
    np.savez(gt / f"{take.name}.npz", weights=take.weights, pose=take.pose, landmarks3d=lm3d,
             landmarks2d=lm2d, labels=labels, eyes=take.eyes)
    (gt / f"{take.name}.labels.json").write_text(json.dumps({
        "controls": list(CONTROLS), "cameras": [c.id for c in cameras], "labels": table.labels,
        "frame_labels": labels.tolist(), "frame_sequences": sequences, "sequences": take.sequences,
        "segments": [s.__dict__ for s in take.segments]}, indent=1))
    _write_annotations(out / "annotations", take, fps)


def _write_annotations(folder: Path, take: Take, fps: float) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    tiers: dict[str, list[Interval]] = {"phonemes": [], "words": [], "expressions": []}
    for seg in take.segments:
        tiers[seg.tier].append(Interval(seg.start / fps, seg.end / fps, seg.label))
    tiers = {name: ivs for name, ivs in tiers.items() if ivs}
    write_eaf(folder / f"{take.name}.eaf", tiers, media=f"../takes/{take.name}")
    write_textgrid(folder / f"{take.name}.TextGrid", tiers, take.frames / fps)


def write_landmark_clicks(recording: Path, frames: Path, fraction: float) -> int:
    """landmarks/<take>/<camera>/<frame>.png + .pts in the recording: the ground truth of `fraction` of each
    take's frames (evenly spread, every camera), on the frames as decoded, as a technician would click
    them. Returns the number of faces written."""
    import shutil

    from stages.ground_truth import GroundTruth
    from stages.landmark_files import write_pts

    from .session import Session

    session = Session.load(frames.parent)
    gt = GroundTruth(recording / "ground_truth")
    written = 0
    for take, count in session.takes.items():
        picks = np.linspace(0, count - 1, int(fraction * count) + 2)[1:-1].round().astype(int) if fraction else []
        truth = gt.take(take)["landmarks2d"]
        for f in picks:
            for c, camera in enumerate(session.cameras):
                target = recording / "landmarks" / take / camera / f"{f:06d}.png"
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(frames / take / camera / f"{f:06d}.png", target)
                write_pts(target.with_suffix(".pts"), truth[f, c])
                written += 1
    return written
