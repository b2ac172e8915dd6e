"""The capture report: a contact sheet, the mouth across every label, and board captures with corners."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from calibration.boards import detect, parse_board
from calibration.poses import transform_points
from pipeline.context import StageContext
from stages.ground_truth import GroundTruth, ground_truth
from stages.image_io import write_image

THUMB_W = 160


def _thumb(img: np.ndarray, width: int = THUMB_W) -> np.ndarray:
    h = int(round(img.shape[0] * width / img.shape[1]))
    return cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)


def _caption(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.rectangle(out, (0, 0), (out.shape[1], 14), (0, 0, 0), -1)
    cv2.putText(out, text, (3, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _grid(tiles: list[np.ndarray], cols: int) -> np.ndarray:
    h, w = tiles[0].shape[:2]
    blank = np.full_like(tiles[0], 40)
    rows = [tiles[i:i + cols] + [blank] * (cols - len(tiles[i:i + cols])) for i in range(0, len(tiles), cols)]
    return np.vstack([np.hstack(r) for r in rows])


def contact_sheet(out: Path, session: dict, frames_per_take: int = 2) -> tuple[np.ndarray, list[str]]:
    picks = [(take, int(i)) for take, n in session["takes"].items()
             for i in np.linspace(0, n - 1, frames_per_take + 2)[1:-1].round()]
    tiles = []
    for cam in session["cameras"]:
        for take, i in picks:
            img = cv2.imread(str(out / "frames" / take / cam / f"{i:06d}.png"))
            tiles.append(_caption(_thumb(img), f"{cam} {take}#{i}"))
    return _grid(tiles, len(picks)), [f"{t}#{i}" for t, i in picks]


def _frontal_camera(gt: GroundTruth) -> str:
    return max(gt.cameras.values(), key=lambda c: -c.R[2] @ np.array([0.0, 0.0, 1.0])).id


def mouth_strip(out: Path, session: dict, gt: GroundTruth) -> np.ndarray | None:
    """The mouth at one frame of each label (and at rest), cropped from the most frontal camera."""
    cam = _frontal_camera(gt)
    ci = session["cameras"].index(cam)
    found: dict[str, tuple[str, int]] = {}
    label_names: list[str] = []
    for take in session["takes"]:
        info = gt.labels(take)
        label_names = info["labels"]
        labels = np.asarray(info["frame_labels"])
        for seg in info["segments"]:
            if seg["tier"] not in ("phonemes", "expressions"):
                continue
            lid = labels[(seg["start"] + seg["end"]) // 2]
            name = label_names[lid]
            if name not in found:
                # the frame of the segment where the shape is strongest: its middle, or for expressions the hold
                found[name] = (take, (seg["start"] + seg["end"]) // 2)
        rest = np.nonzero(labels < 0)[0]
        if "<idle>" not in found and len(rest):
            found["<idle>"] = (take, int(rest[len(rest) // 2]))
    mouths = {take: gt.take(take)["landmarks2d"][:, ci, 48:68] for take in {t for t, _ in found.values()}}
    tiles = []
    for name in label_names:
        if name not in found:
            continue
        take, f = found[name]
        img = cv2.imread(str(out / "frames" / take / cam / f"{f:06d}.png"))
        pts = mouths[take][f]
        c = pts.mean(0)
        half = max(np.ptp(pts[:, 0]) * 0.95, 18)
        x0, y0 = int(c[0] - half), int(c[1] - half * 0.75)
        crop = img[max(y0, 0):max(y0, 0) + int(half * 1.5), max(x0, 0):max(x0, 0) + int(half * 2)]
        tiles.append(_caption(cv2.resize(crop, (120, 90), interpolation=cv2.INTER_CUBIC), f"{name} {take}#{f}"))
    return _grid(tiles, min(10, len(tiles))) if tiles else None


def board_sheet(out: Path, session: dict, gt: GroundTruth | None, max_cams: int = 6, max_caps: int = 4):
    board = parse_board(session["board"])
    rows, table, errors = [], [], []
    cams = session["cameras"]
    shown = set(cams[:: max(1, len(cams) // max_cams)][:max_cams])
    object_points = board.object_points()
    for cam in cams:
        names = session["board_captures"].get(cam, [])
        tiles, found = [], 0
        for k, name in enumerate(names):
            img = cv2.imread(str(out / "calib" / cam / name))
            det = detect(board, cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
            found += len(det) > 0
            if gt is not None and len(det):
                world = transform_points(gt.T_world_board[int(Path(name).stem)], object_points[det.ids])
                errors.append(gt.cameras[cam].project(world) - det.corners)
            if cam in shown and k < max_caps:
                vis = img.copy()
                for p in det.corners:
                    cv2.circle(vis, (int(round(p[0])), int(round(p[1]))), 2, (0, 255, 0), -1)
                tiles.append(_caption(_thumb(vis), f"{cam} #{name} {len(det)} corners"))
        if tiles:
            rows.append(tiles)
        table.append({"camera": cam, "captures": len(names), "with_corners": found})
    sheet = _grid([t for r in rows for t in r], max(len(r) for r in rows)) if rows else None
    rms = float(np.sqrt(np.mean(np.concatenate(errors) ** 2) * 2)) if errors else None
    return sheet, table, rms


def write_report(ctx: StageContext, session: dict) -> None:
    out = ctx.out_dir
    report = ctx.report
    report.dir.mkdir(parents=True, exist_ok=True)
    sheet, picks = contact_sheet(out, session)
    write_image(str(report.dir / "contact_sheet.jpg"), sheet, [cv2.IMWRITE_JPEG_QUALITY, 88])
    report.image("contact_sheet.jpg", report.dir / "contact_sheet.jpg",
                 f"Every camera (rows) at {', '.join(picks)} (columns).")
    gt = ground_truth(out)
    if gt is not None:
        strip = mouth_strip(out, session, gt)
        if strip is not None:
            write_image(str(report.dir / "mouth_labels.png"), strip)
            report.image("mouth_labels.png", report.dir / "mouth_labels.png",
                         "The mouth at one frame of each viseme and expression (ground-truth labels), frontal camera.")
    else:
        report.text("No ground truth: the per-label mouth strip needs annotated frames and landmarks (see the landmarks stage).")
    sheet, table, rms = board_sheet(out, session, gt)
    if sheet is not None:
        write_image(str(report.dir / "board_captures.jpg"), sheet, [cv2.IMWRITE_JPEG_QUALITY, 88])
        report.image("board_captures.jpg", report.dir / "board_captures.jpg", "Board captures with the detected corners.")
    report.table(table, title="board captures per camera")
    if rms is not None:
        ctx.metrics["board_gt_rms_px"] = rms
    report.table([{"take": t, "frames": n, "seconds": n / session["fps"]} for t, n in session["takes"].items()], title="takes")
