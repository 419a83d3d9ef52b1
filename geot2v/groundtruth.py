"""Per-frame ground truth that travels with a clip (ControlBench scenes, real sources with poses).

Every field may be ``None`` where it is unknown or undefined for that clip (e.g. a texture
repaint keeps the cameras but its rigid flow no longer describes the pixels). ``notes`` says why.

Conventions: ``K`` (T,3,3) pixels; ``T_w2c`` (T,3,4) OpenCV world-to-camera; ``depth`` (T,H,W)
camera z (inf where the ray hits nothing); ``flow`` (T-1,H,W,2) rigid flow from frame t to t+1 in
pixels (dx, dy); ``flow_valid`` (T-1,H,W) True where the point is visible in both frames; ``points``
(N,3) and ``point_colors`` (N,3) optional world points (a reference model's sparse points).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from geot2v.clip import FairFormat, SpatialMap
from geot2v.errors import InputError
from geot2v.io.atomic import canonical_json, write_npz
from geot2v.io.colmap_model import read_colmap_model

_FIELDS = ("K", "T_w2c", "depth", "flow", "flow_valid", "points", "point_colors")


@dataclass(frozen=True)
class GroundTruth:
    """A clip's ground truth: cameras (K, T_w2c), depth maps, sparse points and notes, saved as one
    npz."""

    K: np.ndarray | None = None
    T_w2c: np.ndarray | None = None
    depth: np.ndarray | None = None
    flow: np.ndarray | None = None
    flow_valid: np.ndarray | None = None
    points: np.ndarray | None = None  # (N,3) world points, e.g. a COLMAP model's sparse points
    point_colors: np.ndarray | None = None  # (N,3) uint8
    notes: dict = field(default_factory=dict)

    @property
    def has_cameras(self) -> bool:
        """Whether it carries cameras (K and T_w2c)."""
        return self.K is not None and self.T_w2c is not None

    def replace(self, **kw) -> GroundTruth:
        """This ground truth with fields changed."""
        return replace(self, **kw)

    def select(self, idx) -> GroundTruth:
        """Ground truth of frames ``idx`` (in order). Flow survives only for consecutive runs."""
        idx = np.asarray(idx)
        kw = {}
        for name in ("K", "T_w2c", "depth"):
            v = getattr(self, name)
            kw[name] = None if v is None else v[idx]
        if self.flow is not None and np.all(np.diff(idx) == 1):
            kw["flow"], kw["flow_valid"] = self.flow[idx[:-1]], self.flow_valid[idx[:-1]]
        else:
            kw["flow"] = kw["flow_valid"] = None
        kw["points"], kw["point_colors"] = self.points, self.point_colors
        notes = dict(self.notes)
        if self.flow is not None and kw["flow"] is None:
            notes["flow"] = "undefined after non-consecutive frame selection"
        return GroundTruth(notes=notes, **kw)

    def to_fair(self, fair_meta: dict) -> GroundTruth:
        """Ground truth of the fair-format clip: the same source frames (``source_indices``), the
        intrinsics mapped through the format's resize and crop, depth resampled (nearest)."""
        g = self.select(fair_meta["source_indices"])
        src_hw = tuple(fair_meta["source_hw"])
        spatial = fair_meta.get("spatial", "crop")
        sm = SpatialMap.of(src_hw, FairFormat(size=int(fair_meta["size"]), spatial=spatial))
        if sm.identity:
            return g
        K = None if g.K is None else sm.intrinsics(g.K)
        depth = (
            None if g.depth is None else np.stack([sm.frame(d, cv2.INTER_NEAREST) for d in g.depth])
        )
        return g.replace(
            K=K,
            depth=depth,
            flow=None,
            flow_valid=None,
            notes={**g.notes, "flow": "not resampled to the fair format"},
        )

    def save(self, path) -> None:
        """Write it as one npz (atomically)."""
        arrays = {k: getattr(self, k) for k in _FIELDS if getattr(self, k) is not None}
        if "depth" in arrays:
            arrays["depth"] = arrays["depth"].astype(np.float32)
        if "flow" in arrays:
            arrays["flow"] = arrays["flow"].astype(np.float32)
        write_npz(path, notes=np.array(canonical_json(self.notes)), **arrays)

    @classmethod
    def from_colmap_model(cls, model_dir, names: list[str]) -> GroundTruth:
        """K, T_w2c and sparse points from a COLMAP model, frames in ``names`` order."""
        cams = read_colmap_model(model_dir, len(names), names)
        return cls(
            K=cams.K,
            T_w2c=cams.T_w2c,
            points=cams.points,
            point_colors=cams.colors,
            notes={"source": "colmap model", "model": str(model_dir)},
        )

    @classmethod
    def load(cls, path) -> GroundTruth:
        """Read a saved ground truth (typed errors naming the file)."""
        try:
            with np.load(path, allow_pickle=False) as z:
                kw = {k: z[k] for k in _FIELDS if k in z.files}
                notes = json.loads(str(z["notes"])) if "notes" in z.files else {}
        except FileNotFoundError:
            raise InputError(path, "ground-truth file not found") from None
        except (ValueError, OSError) as e:
            raise InputError(path, f"not a readable ground-truth npz ({e})") from None
        return cls(notes=notes, **kw)
