"""The records that travel between the layers: plain data, no behaviour beyond reading itself.

They sit at the bottom of the package (they import nothing of it), so a reader (``io``), a backend
(``camera``) and the pipeline can all speak of the same thing.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# "static": the images do not change, so the camera did not move (one pose for all, no geometry)
FRAME_STATUS = ("registered", "registered_late", "interpolated", "held", "static", "unposed")


@dataclass
class Cameras:
    """A clip's cameras as every camera backend returns them.

    ``K`` (T,3,3) intrinsics in pixels (pixel centres at +0.5); ``T_w2c`` (T,3,4) OpenCV world-to-camera
    poses, NaN for a frame without one; ``frame_status[t]`` one of :data:`FRAME_STATUS`; ``points`` /
    ``colors`` the backend's sparse structure (the fit's initialisation); ``evidence`` the numbers that
    say how far to trust it (``camera_confidence``), ``provenance`` how it was made.
    """

    K: np.ndarray
    T_w2c: np.ndarray
    frame_status: list
    points: np.ndarray  # (N,3) float32
    colors: np.ndarray  # (N,3) uint8
    backend: str
    provenance: dict = field(default_factory=dict)
    evidence: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        """Frames of the clip."""
        return len(self.frame_status)

    @property
    def posed(self) -> np.ndarray:
        """Per frame: has a pose (registered, interpolated, held or static)."""
        return np.array([s != "unposed" for s in self.frame_status])

    @property
    def registered(self) -> np.ndarray:
        """Per frame: registered by the backend itself (not filled in)."""
        return np.array([s in ("registered", "registered_late") for s in self.frame_status])

    @property
    def ok(self) -> bool:
        """Every frame has a pose (a usable camera path)."""
        return bool(self.posed.all())

    def summary(self) -> dict:
        """The JSON form recorded in ``profile.json`` (no arrays)."""
        return {"backend": self.backend, "n_frames": self.n_frames,
                "frac_registered": float(self.registered.mean()) if self.n_frames else 0.0,
                "frac_posed": float(self.posed.mean()) if self.n_frames else 0.0,
                "n_points": int(len(self.points)), "frame_status": list(self.frame_status),
                "evidence": self.evidence, "provenance": self.provenance}


