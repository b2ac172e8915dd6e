"""The one error calibration/ raises for what the user can fix: their images, board spec, camera files,
a capture protocol that leaves the rig unconnected, or a missing mrcal tool. The message names the file
(or camera) and what to do. Callers in stages/ turn it into the engine's UserError; calibration/ itself
does not depend on the engine."""

from __future__ import annotations


class CalibrationError(Exception):
    """A problem with the user's input to a calibration; the message names the file or camera."""
