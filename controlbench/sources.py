"""Real static sources: frame folders and videos of real static scenes, optionally with poses.

Poses are read from a COLMAP model (``sparse/0``), an LLFF ``poses_bounds.npy`` or a
RealEstate10K camera file, converted to this project's conventions (OpenCV world-to-camera,
pixel intrinsics with centres at +0.5) and carried through the fair-format resize and crop, so
they land in the same ground-truth fields as the procedural scenes.

A source is sampled into 49-frame sub-trajectories: an ordered run of source frames (random
start, stride and direction, seeded) normalised with the fair-format temporal policy.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geot2v.clip import Clip, FairFormat, fair_intrinsics, spatial_fair, temporal_indices
from geot2v.errors import InputError
from geot2v.groundtruth import GroundTruth
from geot2v.io.video import list_frames, read_clip


# ----------------------------------------------------------------------------- pose readers
def read_colmap_poses(model_dir: str | Path, names: list[str]):
    """(K (N,3,3), T (N,3,4), hw) for image ``names`` from a COLMAP model; NaN where absent."""
    from geot2v.io.colmap_model import read_colmap_model

    cams = read_colmap_model(model_dir, len(names), names)
    return cams.K, cams.T_w2c, cams.provenance.get("hw")


def read_llff_poses(path: str | Path, image_hw: tuple[int, int]):
    """LLFF ``poses_bounds.npy``: (N, 17) with 3x5 [R | t | (h, w, f)] camera-to-world matrices
    whose axes are (down, right, back). Returns K (N,3,3), T (N,3,4) for images of ``image_hw``."""
    path = Path(path)
    try:
        pb = np.load(path)
    except Exception as e:
        raise InputError(path, f"cannot read LLFF poses ({e})") from None
    if pb.ndim != 2 or pb.shape[1] != 17:
        raise InputError(path, f"expected an (N, 17) array, got {pb.shape}")
    m = pb[:, :15].reshape(-1, 3, 5)
    h0, w0, f0 = m[0, :, 4]
    c2w = np.concatenate([m[:, :, 1:2], m[:, :, 0:1], -m[:, :, 2:3], m[:, :, 3:4]], 2)  # -> right, down, fwd
    R = np.transpose(c2w[:, :, :3], (0, 2, 1))
    t = -np.einsum("nij,nj->ni", R, c2w[:, :, 3])
    h, w = image_hw
    f = f0 * w / w0
    K = np.repeat(np.array([[f, 0, w / 2.0], [0, f * h / h0 * h0 / h, h / 2.0], [0, 0, 1]])[None], len(pb), 0)
    K[:, 1, 1] = f0 * h / h0
    return K, np.concatenate([R, t[..., None]], 2)


def read_re10k_poses(path: str | Path, image_hw: tuple[int, int]):
    """RealEstate10K camera file: first line a URL, then per frame ``timestamp fx fy cx cy 0 0``
    followed by the 3x4 world-to-camera matrix row by row; intrinsics normalised by image size."""
    path = Path(path)
    rows = []
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise InputError(path, f"cannot read ({e})") from None
    for ln, line in enumerate(lines[1:], start=2):
        vals = line.split()
        if not vals:
            continue
        if len(vals) != 19:
            raise InputError(path, f"line {ln}: expected 19 values, got {len(vals)}")
        rows.append([float(v) for v in vals])
    if not rows:
        raise InputError(path, "no camera lines")
    a = np.array(rows)
    h, w = image_hw
    K = np.zeros((len(a), 3, 3))
    K[:, 0, 0], K[:, 1, 1] = a[:, 1] * w, a[:, 2] * h
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = a[:, 3] * w, a[:, 4] * h, 1
    return K, a[:, 7:].reshape(-1, 3, 4)


# ------------------------------------------------------------------------------- sources
def trajectory_order(T_w2c: np.ndarray) -> np.ndarray:
    """Order the views of an unordered multi-view set along a path: a greedy nearest-neighbour
    chain over camera centres (normalised by the median neighbour spacing) plus viewing-direction
    change (radians), started at the view farthest from the centroid."""
    from geot2v.geometry import camera_centers, rotation_angle_deg

    C = camera_centers(T_w2c[:, :3])
    R = T_w2c[:, :3, :3]
    D = np.linalg.norm(C[:, None] - C[None], axis=-1)
    spacing = np.median(np.sort(D, 1)[:, 1]) or 1.0
    A = np.radians(rotation_angle_deg(R[:, None], R[None]))
    cost = D / spacing + A / max(np.median(np.sort(A, 1)[:, 1]), 1e-6)
    start = int(np.argmax(np.linalg.norm(C - C.mean(0), axis=1)))
    order, left = [start], set(range(len(C))) - {start}
    while left:
        nxt = min(left, key=lambda j: cost[order[-1], j])
        order.append(nxt)
        left.remove(nxt)
    return np.array(order)


@dataclass(frozen=True)
class RealSource:
    """A real static acquisition: a frame folder or video, with optional poses.

    ``order="file"`` keeps the file (or video) order; ``order="poses"`` reorders the views of an
    unordered multi-view set along a path with :func:`trajectory_order` (needs poses).
    """

    name: str
    path: str
    poses: str | None = None  # path to sparse model dir, poses_bounds.npy or RE10K .txt
    fps: float | None = None
    order: str = "file"

    def load(self) -> tuple[Clip, GroundTruth]:
        """Native-resolution clip and its ground truth (cameras where poses are known)."""
        p = Path(self.path)
        clip = read_clip(p, fps=self.fps)
        gt = GroundTruth(notes={"source": "real", "name": self.name})
        if self.poses:
            K, T = self._poses(p, clip)
            n = min(len(K), clip.n_frames)
            if len(K) != clip.n_frames:
                gt.notes["poses"] = f"{len(K)} poses for {clip.n_frames} frames; first {n} used"
                clip = clip.replace(frames=clip.frames[:n])
                K, T = K[:n], T[:n]
            ok = np.isfinite(K).all((1, 2)) & np.isfinite(T).all((1, 2))
            gt = gt.replace(K=K, T_w2c=T, notes={**gt.notes, "pose_source": str(self.poses),
                                                 "posed_frames": int(ok.sum())})
            if self.order == "poses" and ok.all():
                o = trajectory_order(T)
                clip = clip.replace(frames=clip.frames[o], meta={**clip.meta, "view_order": o.tolist()})
                gt = gt.replace(K=K[o], T_w2c=T[o], notes={**gt.notes, "order": "poses (nearest-neighbour chain)"})
        return clip, gt

    def _poses(self, p: Path, clip: Clip):
        q = Path(self.poses)
        if not q.exists():
            raise InputError(q, "pose file or model not found")
        if q.is_dir():
            names = [f.name for f in list_frames(p)] if p.is_dir() else []
            K, T, hw = read_colmap_poses(q, names)
            if hw is not None and tuple(hw) != clip.hw:
                sx, sy = clip.hw[1] / hw[1], clip.hw[0] / hw[0]
                K[:, 0] *= sx
                K[:, 1] *= sy
            return K, T
        if q.suffix == ".npy":
            if p.is_dir():  # LLFF orders poses by sorted file name
                names = sorted(f.name for f in list_frames(p))
                order = [names.index(f.name) for f in list_frames(p)]
                K, T = read_llff_poses(q, clip.hw)
                return K[order], T[order]
            return read_llff_poses(q, clip.hw)
        if q.suffix == ".txt":
            return read_re10k_poses(q, clip.hw)
        raise InputError(q, "unknown pose format (expected a COLMAP model dir, .npy or .txt)")


def sample_subtrajectories(n_src: int, count: int, seed: int, strides=(1, 2), length: int = 49,
                           reverse: bool = True) -> list[np.ndarray]:
    """``count`` ordered runs of source frame indices (start, stride, direction from ``seed``).

    Runs are ``length`` frames where the source allows, otherwise as long as the source is at
    the chosen stride (the fair-format 'uniform' policy then spreads them over 49 frames).
    """
    rng = np.random.default_rng(seed)
    runs = []
    for _ in range(count):
        ok = [s for s in strides if n_src >= 2 * s] or [1]
        s = int(rng.choice(ok))
        span = min(length, (n_src - 1) // s + 1)
        start = int(rng.integers(0, n_src - (span - 1) * s))
        idx = start + s * np.arange(span)
        if reverse and rng.random() < 0.5:
            idx = idx[::-1]
        runs.append(idx)
    return runs


def subtrajectory_clip(clip: Clip, gt: GroundTruth, idx: np.ndarray, cfg: FairFormat = FairFormat()):
    """Fair-size frames and ground truth for source frames ``idx`` (in order), each frame once.

    A run shorter than the fair format stays short: the profile's fair format spreads it over 49
    frames and records which frames repeat, so that no metric mistakes a repeated frame for a
    frozen moment (baking the repeats into the clip would hide them).
    """
    src_idx = np.asarray(idx)
    frames = np.stack([spatial_fair(clip.frames[i], cfg.size) for i in src_idx])
    g = GroundTruth(notes={**gt.notes, "source_indices": src_idx.tolist()})
    if gt.has_cameras:
        g = g.replace(K=fair_intrinsics(gt.K[src_idx], clip.hw, cfg.size), T_w2c=gt.T_w2c[src_idx])
    return frames, g


def shared_sources(root: str | Path) -> list[RealSource]:
    """The real static scenes of ``../shared/data/real_static`` that exist under ``root``."""
    root = Path(root)
    out = []
    cand = [  # (name, frames, poses, order): the cup views are an unordered multi-view set
        ("cup", root / "cup/images", root / "cup/sparse/0", "poses"),
        ("llff_fern", root / "llff_fern/images", None, "file"),
        ("mipnerf360_kitchen", root / "mipnerf360_kitchen/images", None, "file"),
        ("tnt_family", root / "tnt_family/images", None, "file"),
    ]
    for name, p, poses, order in cand:
        if p.exists():
            has = poses is not None and poses.exists()
            out.append(RealSource(name, str(p), str(poses) if has else None, order=order if has else "file"))
    re10k = root / "realestate10k"
    if re10k.exists():
        for v in sorted(re10k.glob("*.mp4")):
            txt = v.with_suffix(".txt")
            out.append(RealSource(f"re10k_{v.stem}", str(v), str(txt) if txt.exists() else None))
    return out
