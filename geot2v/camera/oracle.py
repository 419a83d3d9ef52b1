"""The oracle camera backend: ground-truth cameras and depth-derived points of ControlBench
clips."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geot2v.camera import backproject_depth, subsample_points
from geot2v.errors import StageFailed
from geot2v.records import Cameras


@dataclass(frozen=True)
class OracleCameras:
    """Ground-truth cameras (ControlBench scenes and posed real sources); points from GT depth or
    sparse points."""

    max_points: int = 120_000  # A6
    seed: int = 0
    name: str = "oracle"

    def config(self) -> dict:
        """The backend's settings as a dict (cache key, provenance)."""
        return {"max_points": self.max_points, "seed": self.seed}

    def estimate(self, frames, workdir=None, gt=None) -> Cameras:
        """The ground truth's cameras and points for ``frames`` (``gt`` is required)."""
        if gt is None or not gt.has_cameras:
            why = (
                gt.notes.get("cameras") if gt is not None else None
            ) or "no ground-truth cameras for this clip"
            raise StageFailed(
                "cameras",
                f"oracle: {why}; estimate them with --camera colmap (or --set camera=colmap)",
            )
        K, T = np.asarray(gt.K, np.float64), np.asarray(gt.T_w2c, np.float64)
        if len(K) != len(frames):
            raise StageFailed("cameras", f"oracle: {len(K)} cameras for {len(frames)} frames")
        status = [
            "registered" if np.isfinite(K[i]).all() and np.isfinite(T[i]).all() else "unposed"
            for i in range(len(K))
        ]
        if gt.points is not None and len(gt.points):
            pts = np.asarray(gt.points, np.float32)
            cols = np.asarray(
                gt.point_colors if gt.point_colors is not None else np.full((len(pts), 3), 128),
                np.uint8,
            )
        elif gt.depth is not None:
            pts, cols = backproject_depth(frames, K, T, gt.depth)
        else:
            pts, cols = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
        pts, cols = subsample_points(pts, cols, self.max_points, self.seed)
        return Cameras(
            K=K,
            T_w2c=T,
            frame_status=status,
            points=pts,
            colors=cols,
            backend="oracle",
            provenance={"backend": "oracle", "gt_notes": dict(gt.notes)},
            evidence={"camera_confidence": 1.0, "rule": "ground truth"},
        )
