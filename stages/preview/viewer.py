"""The QA site's 3-D viewer: a page where QA orbits the tracked, textured mesh of a take and the preview
animations, with play/pause and a frame slider (three.js, copied in from Debian's libjs-three, so it opens offline).

Everything the page shows is in data.js (loaded by a <script> tag: a page opened from file:// may not fetch
files, and WebGL refuses images from file:// as cross-origin, so the textures travel as data: URIs). Per clip:
the fps, every frame's 15 PCA weights and its head pose relative to the clip's first (a quaternion and a
translation), and a texture per frame (JPEG, reduced). The page poses the mesh itself, x0 + B b on the CPU:
three.js's morph targets apply at most 8 at a time, and the face model has 15 components.
"""

from __future__ import annotations

import base64
import json
import shutil
from pathlib import Path

import numpy as np

THREE_DIRS = (Path("/usr/share/javascript/three"), Path("/usr/share/nodejs/three"))
SCRIPTS = {"three.min.js": "build/three.min.js", "OrbitControls.js": "examples/js/controls/OrbitControls.js"}
PAGE = Path(__file__).with_name("viewer.html")  # the page itself: three.js, the pose, the controls
TEXTURE_SIZE = 256  # texels of the viewer's textures (the stage's are larger)


def three_js_folder() -> Path:
    for folder in THREE_DIRS:
        if all((folder / rel).is_file() for rel in SCRIPTS.values()):
            return folder
    raise FileNotFoundError("three.js is not installed: `make setup` installs Debian's libjs-three "
                            f"(looked in {', '.join(map(str, THREE_DIRS))})")


def _b64(array: np.ndarray, dtype) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype=dtype).tobytes()).decode()


def _jpeg_uri(texture: np.ndarray) -> str:
    import cv2

    small = cv2.resize(np.clip(texture, 0, 1).astype(np.float32), (TEXTURE_SIZE, TEXTURE_SIZE), interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(".jpg", cv2.cvtColor((small * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, 80])
    return "data:image/jpeg;base64," + base64.b64encode(data.tobytes()).decode()


def clip_data(name: str, fps: float, weights: np.ndarray, poses: np.ndarray, textures: list[np.ndarray],
              labels: list[str]) -> dict:
    """One clip for the viewer: poses (T, 6) pose6 are made relative to the first frame's."""
    from stages.synthesis.exports import quaternion_xyzw, relative_poses

    translation, rotation = relative_poses(poses, poses[0])
    return {"name": name, "fps": fps, "frames": len(weights), "weights": _b64(weights, np.float32),
            "translation": _b64(translation, np.float32), "quaternion": _b64(quaternion_xyzw(rotation), np.float32),
            "textures": [_jpeg_uri(t) for t in textures], "labels": labels}


def write_viewer(folder: Path, x0: np.ndarray, basis: np.ndarray, faces: np.ndarray, uvs: np.ndarray,
                 centre: np.ndarray, up: np.ndarray, forward: np.ndarray, clips: list[dict]) -> None:
    three = three_js_folder()
    for name, rel in SCRIPTS.items():
        shutil.copyfile(three / rel, folder / name)
    data = {"mesh": {"vertices": len(x0), "components": len(basis), "x0": _b64(x0, np.float32),
                     "basis": _b64(basis, np.float32), "index": _b64(faces, np.uint32), "uv": _b64(uvs, np.float32)},
            "view": {"centre": centre.tolist(), "up": up.tolist(), "forward": forward.tolist()}, "clips": clips}
    (folder / "data.js").write_text("window.VIEWER = " + json.dumps(data) + ";\n")
    shutil.copyfile(PAGE, folder / "index.html")
