"""Writing images so that a failed write is never silent (issue 12).

`cv2.imwrite` returns False instead of raising: on a full disk it went on for hundreds of frames and the
stage died later on a NoneType. `write_image` encodes in memory (`cv2.imencode`, the same bytes `cv2.imwrite`
writes) and writes the file with Python's own I/O, so every failure raises an `OSError` naming the path, and
a full disk raises with errno ENOSPC (or EDQUOT) for the engine to report as one message.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np


class ImageWriteError(OSError):
    """An image could not be encoded or written; `filename` is its path."""


def write_image(path: str | os.PathLike[str], image: np.ndarray, params: Sequence[int] = ()) -> None:
    """Write `image` to `path` (the format from the extension, OpenCV's `params`); raise, naming the path, if it
    cannot be encoded or written. No partial file is left behind."""
    path = Path(path)
    try:
        ok, buf = cv2.imencode(path.suffix, image, list(params))
    except cv2.error as exc:
        raise ImageWriteError(errno.EINVAL, f"OpenCV cannot write images as {path.suffix or 'a file without an extension'!r}",
                              str(path)) from exc
    if not ok:
        raise ImageWriteError(errno.EINVAL, f"cannot encode the image as {path.suffix}", str(path))
    try:
        with open(path, "wb") as f:
            f.write(buf.tobytes())
    except OSError as exc:
        try:
            path.unlink()
        except OSError:
            pass
        raise ImageWriteError(exc.errno, exc.strerror or str(exc), str(path)) from exc
