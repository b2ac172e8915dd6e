"""Calibration boards: the SPEC strings, OpenCV board objects, board images and corner detection.

SPEC strings: `chessboard:9x6[:25mm]` (inner corners x, y; square size) or
`charuco:5x7:40mm:30mm:DICT_6X6_250[:legacy]` (squares x, squares y, square, marker, dictionary).
Smallest sizes: a chessboard of 3x3 inner corners (OpenCV's corner finder refuses fewer than 3 either way),
a ChArUco board of 2x2 squares (with fewer it holds no inner corner).
Board coordinates (docs/conventions.md): metres, origin at the board's top-left corner, x right, y down,
z into the board.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import CalibrationError

_LENGTH = re.compile(r"^(\d+(?:\.\d+)?)(mm|cm|m)$")
_SIZE = re.compile(r"^(\d+)x(\d+)$")
_UNITS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
EXAMPLES = "chessboard:9x6, chessboard:9x6:25mm, charuco:5x7:40mm:30mm:DICT_6X6_250"


@dataclass(frozen=True)
class BoardSpec:
    kind: str  # chessboard | charuco
    cols: int  # chessboard: inner corners across; charuco: squares across
    rows: int
    square: float  # metres
    marker: float = 0.0
    dictionary: str = ""
    legacy: bool = False

    @property
    def text(self) -> str:
        if self.kind == "chessboard":
            return f"chessboard:{self.cols}x{self.rows}:{self.square * 1000:g}mm"
        return (f"charuco:{self.cols}x{self.rows}:{self.square * 1000:g}mm:{self.marker * 1000:g}mm:{self.dictionary}"
                + (":legacy" if self.legacy else ""))

    @property
    def size(self) -> tuple[float, float]:
        """Physical width and height of the pattern (squares), metres."""
        n = (self.cols + 1, self.rows + 1) if self.kind == "chessboard" else (self.cols, self.rows)
        return n[0] * self.square, n[1] * self.square

    def charuco(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square, self.marker, dictionary)
        board.setLegacyPattern(self.legacy)
        return board

    def object_points(self) -> np.ndarray:
        """(N, 3) corner positions in board coordinates; charuco ids index this array."""
        if self.kind == "charuco":
            return self.charuco().getChessboardCorners().astype(np.float64)
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        return np.stack([(i.ravel() + 1) * self.square, (j.ravel() + 1) * self.square, np.zeros(i.size)], -1)

    def image(self, px_per_m: float, margin: float) -> np.ndarray:
        """The printable board with a white margin (metres), grey uint8."""
        w, h = self.size
        size = (int(round((w + 2 * margin) * px_per_m)), int(round((h + 2 * margin) * px_per_m)))
        m = int(round(margin * px_per_m))
        if self.kind == "charuco":
            return self.charuco().generateImage(size, marginSize=m)
        img = np.full((size[1], size[0]), 255, np.uint8)
        sq = self.square * px_per_m
        for r in range(self.rows + 1):
            for c in range(self.cols + 1):
                if (r + c) % 2 == 0:
                    img[int(round(m + r * sq)):int(round(m + (r + 1) * sq)),
                        int(round(m + c * sq)):int(round(m + (c + 1) * sq))] = 0
        return img


def parse_board(spec: str) -> BoardSpec:
    """Parse a board SPEC string; an unknown one is a CalibrationError listing examples."""
    parts = spec.strip().split(":")
    try:
        kind = parts[0].lower()
        if kind == "chessboard" and len(parts) in (2, 3):
            cols, rows = _size(parts[1])
            if cols < 3 or rows < 3:
                raise ValueError(f"a chessboard of {cols}x{rows} inner corners is too small: OpenCV finds a pattern of "
                                 "at least 3x3 inner corners (the size counts inner corners, not squares)")
            return BoardSpec("chessboard", cols, rows, _length(parts[2]) if len(parts) == 3 else 1.0)
        if kind == "charuco" and len(parts) in (5, 6):
            cols, rows = _size(parts[1])
            if cols < 2 or rows < 2:
                raise ValueError(f"a ChArUco board of {cols}x{rows} squares holds no inner corner: it needs at least "
                                 "2x2 squares (the size counts squares)")
            dictionary = parts[4].upper()
            if not hasattr(cv2.aruco, dictionary) or not dictionary.startswith("DICT_"):
                raise ValueError(f"unknown ArUco dictionary {parts[4]!r}")
            legacy = len(parts) == 6
            if legacy and parts[5].lower() != "legacy":
                raise ValueError(f"unknown option {parts[5]!r} (only 'legacy')")
            square, marker = _length(parts[2]), _length(parts[3])
            if marker >= square:
                raise ValueError("the marker must be smaller than the square")
            return BoardSpec("charuco", cols, rows, square, marker, dictionary, legacy)
        raise ValueError("unknown board kind or wrong number of fields")
    except ValueError as exc:
        raise CalibrationError(f"board spec {spec!r}: {exc}; examples: {EXAMPLES}") from None


def _size(text: str) -> tuple[int, int]:
    m = _SIZE.match(text)
    if not m:
        raise ValueError(f"size {text!r} must look like 9x6")
    return int(m.group(1)), int(m.group(2))


def _length(text: str) -> float:
    m = _LENGTH.match(text.lower())
    if not m:
        raise ValueError(f"length {text!r} must look like 40mm")
    return float(m.group(1)) * _UNITS[m.group(2)]


@dataclass
class Detection:
    """Corners found in one image: ids index BoardSpec.object_points(); pixels (N, 2)."""

    ids: np.ndarray
    corners: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)


def detect(board: BoardSpec, gray: np.ndarray) -> Detection:
    """Board corners with sub-pixel refinement; an empty Detection where none are found."""
    if board.kind == "charuco":
        detector = cv2.aruco.CharucoDetector(board.charuco())
        corners, ids, _, _ = detector.detectBoard(gray)
        if ids is None or len(ids) == 0:
            return Detection(np.zeros(0, np.int64), np.zeros((0, 2)))
        return Detection(ids.ravel().astype(np.int64), corners.reshape(-1, 2).astype(np.float64))
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows), flags=flags)
    if not found:
        return Detection(np.zeros(0, np.int64), np.zeros((0, 2)))
    corners = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3))
    return Detection(np.arange(board.cols * board.rows), corners.reshape(-1, 2).astype(np.float64))
