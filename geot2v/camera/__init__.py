"""Camera backends behind one protocol, all returning the same :class:`~geot2v.records.Cameras`
record.

``estimate(frames, workdir, gt=None) -> Cameras`` on fair-format uint8 frames (T,H,W,3).
Conventions: ``K`` (T,3,3) pixels with pixel centres at +0.5; ``T_w2c`` (T,3,4) OpenCV
world-to-camera; frames without a pose hold NaN and a ``frame_status`` saying why.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from geot2v.records import Cameras
from geot2v.registry import build

BACKENDS = {
    "colmap": "geot2v.camera.colmap:ColmapCameras",
    "vggt": "geot2v.camera.vggt:VGGTCameras",
    "oracle": "geot2v.camera.oracle:OracleCameras",
}


class CameraBackend(Protocol):
    """The protocol of a camera backend: ``estimate`` frames into a :class:`~geot2v.records.Cameras`
    record."""

    name: str

    def estimate(self, frames: np.ndarray, workdir, gt=None) -> Cameras:
        """Cameras of fair-format uint8 frames (T,H,W,3), working in ``workdir``; ``gt`` for the
        oracle."""

    def config(self) -> dict:
        """The settings that enter the cameras' cache key and provenance."""


def get_camera_backend(name: str, weights_dir=None, **kw) -> CameraBackend:
    """The camera backend registered as ``name`` (colmap, vggt, oracle), built with ``kw`` (and
    ``weights_dir`` where it loads weights)."""
    return build("camera", BACKENDS, name, weights_dir, **kw)


def subsample_points(points, colors, max_points: int, seed: int = 0):
    """At most ``max_points`` points (A6: at most 120k), chosen with a fixed seed."""
    if len(points) <= max_points:
        return points, colors
    idx = np.sort(np.random.default_rng(seed).choice(len(points), max_points, replace=False))
    return points[idx], colors[idx]


def backproject_depth(
    frames, K, T_w2c, depth, frame_stride=4, pixel_stride=4, conf=None, conf_min=None
):
    """World points and colours from per-frame depth maps (used by oracle and VGGT)."""
    pts, cols = [], []
    for t in range(0, len(frames), frame_stride):
        d = depth[t][::pixel_stride, ::pixel_stride]
        h, w = depth[t].shape
        jj, ii = np.meshgrid(
            np.arange(0, w, pixel_stride) + 0.5, np.arange(0, h, pixel_stride) + 0.5
        )
        ok = np.isfinite(d) & (d > 0)
        if conf is not None:
            ok &= conf[t][::pixel_stride, ::pixel_stride] >= conf_min
        z = d[ok]
        x = (jj[ok] - K[t, 0, 2]) / K[t, 0, 0] * z
        y = (ii[ok] - K[t, 1, 2]) / K[t, 1, 1] * z
        Xc = np.stack([x, y, z], 1)
        R, tt = T_w2c[t, :3, :3], T_w2c[t, :3, 3]
        pts.append((Xc - tt) @ R)
        cols.append(frames[t][::pixel_stride, ::pixel_stride][ok])
    if not pts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    return np.concatenate(pts).astype(np.float32), np.concatenate(cols).astype(np.uint8)
