"""The artifacts synthesis needs, loaded once (`Studio`), and the one call from a label sequence to a rendered clip
that the preview stage and `facestudio animate` share: labels (+ style, speed) -> latents (the animation's
decoding) -> vae decode -> ROI pasted into the actor's texture -> posed mesh -> rendered frames.

The actor's texture is the per-texel median of frames spread over the recording; the head rests in the recording's
median tracked pose, seen by the calibrated camera that faces it most squarely (or swung around it: a turntable).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from stages.animation.decode import Decoded

TEXTURE_SAMPLES = 24  # frames the actor's texture is the median of


@dataclass
class Clip:
    labels: list[str]  # the label sequence asked for
    decoded: Decoded
    latents: np.ndarray  # (T, L) the vae's space
    frame_labels: list[str]  # (T,) the label each frame belongs to
    poses: np.ndarray  # (T, 6) pose6 T_world_face
    frames: object  # synthesize.Frames
    fps: float
    animation_seconds: float  # the network's decoding, before the frames' own timing

    @property
    def fps_synthesis(self) -> float:
        """Frames made per second of the whole synthesis: animation steps, vae decode, paste, mesh, render."""
        return self.decoded.frames / (self.animation_seconds + self.frames.timing.total)

    @property
    def first_frame_s(self) -> float:
        """Latency from the labels to the first rendered frame."""
        return self.animation_seconds + self.frames.timing.first_frame


class Studio:
    """`Studio(folders)` with the artifact folders of animation, vae, facemodel, texture, calibrate and track."""

    NEEDS = ("animation", "vae", "facemodel", "texture", "calibrate", "track")

    def __init__(self, folders: dict[str, Path]):
        missing = [s for s in self.NEEDS if s not in folders]
        if missing:
            raise ValueError(f"synthesis needs the artifacts of {', '.join(missing)}")
        self.folders = folders

    @cached_property
    def animation(self):
        from stages.animation.artifact import AnimationArtifact

        return AnimationArtifact.load(self.folders["animation"])

    @cached_property
    def vae(self):
        from stages.vae.artifact import VAEArtifact

        return VAEArtifact.load(self.folders["vae"])

    @cached_property
    def face(self):
        from stages.facemodel.model import FaceModel

        return FaceModel.load(self.folders["facemodel"] / "model.npz")

    @cached_property
    def textures(self):
        from stages.texture.artifact import TextureArtifact

        return TextureArtifact.load(self.folders["texture"])

    @cached_property
    def track(self):
        from stages.track.artifact import TrackArtifact

        return TrackArtifact.load(self.folders["track"])

    @cached_property
    def neutral_pose(self) -> np.ndarray:
        """The recording's median tracked head pose (pose6)."""
        takes = [self.track.take(t) for t in self.track.takes]
        poses = np.concatenate([tt.pose[tt.tracked] for tt in takes])
        return np.median(poses, axis=0)

    @cached_property
    def face_axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The face's centre, up and forward directions in the model frame, from its landmarks."""
        from stages.compositing import face_axes

        return face_axes(self.face.x0, self.face.landmarks)

    @cached_property
    def base_texture(self) -> np.ndarray:
        from .synthesize import actor_texture

        pairs = [(t, int(f)) for t in self.textures.takes for f in np.flatnonzero(self.textures.labels(t).textured)]
        picks = np.linspace(0, len(pairs) - 1, min(TEXTURE_SAMPLES, len(pairs))).astype(int)
        return actor_texture([self.textures.texture(*pairs[i]) for i in picks])

    @cached_property
    def camera(self):
        from calibration.exports import read_cameras_json

        from .synthesize import frontal_camera

        cameras = read_cameras_json(self.folders["calibrate"] / "cameras.json")
        _, up, forward = self.face_axes
        return frontal_camera(cameras, self.neutral_pose, up, forward)

    @cached_property
    def synthesizer(self):
        from .synthesize import Synthesizer

        return Synthesizer(self.vae.decode, self.face.x0, self.face.basis, self.face.faces, self.face.uvs,
                           self.base_texture, self.face.roi)

    def cameras_for(self, frames: int, turntable_deg: float) -> list:
        """The frontal camera for each frame, or swung +-turntable_deg/2 around the face (one sine period)."""
        from .synthesize import orbit

        if not turntable_deg:
            return [self.camera] * frames
        centre, up, _ = self.face_axes
        angles = np.radians(turntable_deg / 2) * np.sin(2 * np.pi * np.arange(frames) / max(frames, 1))
        return [orbit(self.camera, self.neutral_pose, centre, up, a) for a in angles]

    def clip(self, labels: list[str], style: tuple[float, float] | None = None, speed: float = 1.0,
             turntable_deg: float = 0.0) -> Clip:
        t0 = time.perf_counter()
        decoded = self.animation.animate(labels, style, speed)
        animation_seconds = time.perf_counter() - t0
        latents = self.animation.latents(decoded)
        poses = np.repeat(self.neutral_pose[None], decoded.frames, axis=0)
        frames = self.synthesizer.frames(latents, self.cameras_for(decoded.frames, turntable_deg), poses)
        names = self.animation.labels
        return Clip(list(labels), decoded, latents, [names[k] for k in decoded.label], poses, frames, self.animation.fps,
                    animation_seconds)
