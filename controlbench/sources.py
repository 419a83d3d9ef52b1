"""Real static sources: frame folders and videos of real static scenes, optionally with poses.

Any folder under a real root with frames (an image folder, ``images/``, or a video) is a source
(:func:`discover_sources`). Poses are read from a COLMAP model (``sparse/0``), an LLFF
``poses_bounds.npy``, a NeRF ``transforms.json`` or a RealEstate10K camera file beside a video,
converted to this project's conventions (OpenCV world-to-camera, pixel intrinsics with centres at
+0.5) and carried through the fair-format resize and crop, so they land in the same ground-truth
fields as the procedural scenes.

Each source is classified (:func:`classify`) as a continuous acquisition or a view set. A
continuous source is sampled into public-real sub-trajectories: runs of 49 distinct source frames
at a stride (:func:`distinct_windows`; the direction drawn per run, seeded), no two sharing more
than half of their frames; a source too short for one run gives none. Sources fall into a
calibration and a validation split by name (:func:`split_of`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from geot2v.clip import Clip, FairFormat, fair_intrinsics, spatial_fair
from geot2v.errors import InputError
from geot2v.flow import flow_pairs, get_flow_backend
from geot2v.geometry import camera_centers, rotation_angle_deg
from geot2v.groundtruth import GroundTruth
from geot2v.io.colmap_model import read_colmap_model
from geot2v.io.video import list_frames, read_clip
from geot2v.metrics.flow import flow_in_reference_units, mean_flow_magnitude


# ----------------------------------------------------------------------------- pose readers
def read_colmap_poses(model_dir: str | Path, names: list[str]):
    """(K (N,3,3), T (N,3,4), hw) for image ``names`` from a COLMAP model; NaN where absent."""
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
    # -> right, down, fwd
    c2w = np.concatenate([m[:, :, 1:2], m[:, :, 0:1], -m[:, :, 2:3], m[:, :, 3:4]], 2)
    R = np.transpose(c2w[:, :, :3], (0, 2, 1))
    t = -np.einsum("nij,nj->ni", R, c2w[:, :, 3])
    h, w = image_hw
    f = f0 * w / w0
    K = np.repeat(
        np.array([[f, 0, w / 2.0], [0, f * h / h0 * h0 / h, h / 2.0], [0, 0, 1]])[None], len(pb), 0
    )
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


def read_nerf_poses(path: str | Path, names: list[str], image_hw: tuple[int, int]):
    """NeRF ``transforms.json`` (Blender / instant-ngp / nerfstudio layout): per frame a
    ``file_path`` and a camera-to-world ``transform_matrix`` with OpenGL axes (x right, y up, z
    back); intrinsics from ``fl_x``/``fl_y``/``cx``/``cy`` (with ``w``/``h``) or ``camera_angle_x``,
    at top level or per frame. Returns K (N,3,3), T (N,3,4) for images ``names`` of ``image_hw``;
    NaN where a name has no frame."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        frames = data["frames"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise InputError(path, f"cannot read NeRF transforms ({e!r})") from None
    h, w = image_hw
    by_name = {}
    for i, f in enumerate(frames):
        try:
            m = np.asarray(f["transform_matrix"], float)
            stem = Path(str(f["file_path"])).name
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(path, f"frame {i}: {e!r}") from None
        if m.shape not in ((4, 4), (3, 4)):
            raise InputError(path, f"frame {i}: transform_matrix has shape {m.shape}")
        get = lambda k, f=f: f.get(k, data.get(k))  # noqa: E731  per-frame intrinsics override the top level
        w0, h0 = float(get("w") or w), float(get("h") or h)
        if get("fl_x") is not None:
            fx, fy = float(get("fl_x")), float(get("fl_y") or get("fl_x"))
        elif get("camera_angle_x") is not None:
            fx = fy = 0.5 * w0 / np.tan(0.5 * float(get("camera_angle_x")))
        else:
            raise InputError(path, f"frame {i}: no focal length (fl_x or camera_angle_x)")
        cx, cy = float(get("cx") or w0 / 2), float(get("cy") or h0 / 2)
        K = np.array([[fx * w / w0, 0, cx * w / w0], [0, fy * h / h0, cy * h / h0], [0, 0, 1]])
        c2w = m[:3].copy()
        c2w[:, 1:3] *= -1  # OpenGL (y up, z back) -> OpenCV (y down, z forward)
        R = c2w[:, :3].T
        by_name[stem] = by_name[Path(stem).stem] = (K, np.concatenate([R, -R @ c2w[:, 3:4]], 1))
    K = np.full((len(names), 3, 3), np.nan)
    T = np.full((len(names), 3, 4), np.nan)
    for i, n in enumerate(names):
        hit = by_name.get(n) or by_name.get(Path(n).stem)
        if hit is not None:
            K[i], T[i] = hit
    return K, T


# ------------------------------------------------------------------------------- sources
def trajectory_order(T_w2c: np.ndarray) -> np.ndarray:
    """Order the views of an unordered multi-view set along a path: a greedy nearest-neighbour
    chain over camera centres (normalised by the median neighbour spacing) plus viewing-direction
    change (radians), started at the view farthest from the centroid."""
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


def image_step(frames: np.ndarray, order=None) -> float:
    """Median mean absolute difference between consecutive frames (grey, 32x32), in ``order``."""
    g = np.stack(
        [
            cv2.resize(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY), (32, 32), interpolation=cv2.INTER_AREA)
            for f in frames
        ]
    ).astype(np.float32)
    g = g if order is None else g[np.asarray(order)]
    return float(np.median(np.abs(np.diff(g, axis=0)).mean((1, 2))))


def is_path_order(T_w2c: np.ndarray, frames: np.ndarray, chain: np.ndarray | None = None) -> bool:
    """Whether views in their given (file) order already follow a path. Not so when the file order
    has pose breaks (:func:`pose_breaks`) that the nearest-neighbour chain of poses removes *and*
    the images change less along the chain: an unordered multi-view set. A video whose reference
    poses jump stays in file order (its images are continuous there)."""
    chain = trajectory_order(T_w2c) if chain is None else chain
    breaks = pose_breaks(T_w2c)
    if not breaks or len(pose_breaks(T_w2c[chain])) >= len(breaks):
        return True
    return image_step(frames) <= image_step(frames, chain)


def pose_breaks(T_w2c: np.ndarray, max_turn_deg: float = 60.0) -> list[int]:
    """Indices ``i`` where the reference rotation jumps by more than ``max_turn_deg`` from view
    ``i`` to ``i + 1``: no hand-held or video path turns that far between neighbouring views, so the
    poses there are wrong (a sub-trajectory across one gets no reference cameras)."""
    R = T_w2c[:, :3, :3]
    return [int(i) for i in np.flatnonzero(rotation_angle_deg(R[1:], R[:-1]) > max_turn_deg)]


@dataclass(frozen=True)
class RealSource:
    """A real static acquisition: a frame folder or video, with optional poses.

    ``order="file"`` keeps the file (or video) order; ``order="poses"`` reorders the views of an
    unordered multi-view set along a path with :func:`trajectory_order` (needs poses); ``"auto"``
    does so only where the file order is not a path (:func:`is_path_order`).
    """

    name: str
    path: str
    poses: str | None = (
        None  # path to a COLMAP model dir, poses_bounds.npy, transforms.json or RE10K .txt
    )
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
            gt = gt.replace(
                K=K,
                T_w2c=T,
                notes={**gt.notes, "pose_source": str(self.poses), "posed_frames": int(ok.sum())},
            )
            if self.order in ("poses", "auto") and ok.all():
                o = trajectory_order(T)
                if self.order == "poses" or not is_path_order(T, clip.frames, o):
                    clip = clip.replace(
                        frames=clip.frames[o], meta={**clip.meta, "view_order": o.tolist()}
                    )
                    gt = gt.replace(
                        K=K[o],
                        T_w2c=T[o],
                        notes={**gt.notes, "order": "poses (nearest-neighbour chain)"},
                    )
            if ok.all():
                breaks = pose_breaks(gt.T_w2c)
                if breaks:
                    gt.notes["pose_breaks"] = breaks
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
        if q.suffix == ".json":
            names = [f.name for f in list_frames(p)] if p.is_dir() else []
            return read_nerf_poses(q, names, clip.hw)
        raise InputError(
            q, "unknown pose format (expected a COLMAP model dir, .npy, .json or .txt)"
        )


@dataclass(frozen=True)
class Window:
    """One sub-trajectory of a source: ``length`` frames from ``start`` every ``stride`` frames,
    played backwards when ``reverse``. Its identity is (start, stride): the direction is drawn."""

    start: int
    stride: int
    length: int
    reverse: bool = False

    @property
    def indices(self) -> np.ndarray:
        """The source frame indices of the run, in playing order."""
        idx = self.start + self.stride * np.arange(self.length)
        return idx[::-1] if self.reverse else idx


def distinct_windows(
    n_src: int,
    strides=(1, 2),
    length: int = 49,
    seed: int = 0,
    reverse: bool = True,
    max_shared: int | None = None,
) -> list[Window]:
    """Sub-trajectories of ``length`` distinct source frames (no padding), no two of which share
    more than ``max_shared`` source frames (default: half of ``length``, rounded down), in a seeded
    order, each with a seeded direction.

    Runs are taken greedily, stride by stride (smallest first) and start by start, so a source gives
    as many as the overlap rule allows along that order; a source shorter than ``length`` frames at
    the smallest stride gives none.

    >>> [(w.start, w.stride) for w in sorted(distinct_windows(100, strides=(1,), length=49),
    ...                                      key=lambda w: w.start)]  # 25 apart: 24 frames shared
    [(0, 1), (25, 1), (50, 1)]
    >>> distinct_windows(48, strides=(1, 2), length=49)
    []
    """
    max_shared = length // 2 if max_shared is None else max_shared
    taken: list[tuple[Window, frozenset]] = []
    for s in sorted(set(int(x) for x in strides)):
        for start in range(n_src - (length - 1) * s):
            frames = frozenset(range(start, start + s * length, s))
            if all(len(frames & f) <= max_shared for _, f in taken):
                taken.append((Window(start, s, length), frames))
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(taken))
    flips = rng.random(len(taken)) < 0.5
    return [
        Window(taken[i][0].start, taken[i][0].stride, length, reverse=bool(reverse and flips[i]))
        for i in order
    ]


MOTION_SIZE = 64  # the size at which a run's motion is measured: the CPU presets' profiling size


def run_flow(frames: np.ndarray, idx=None, size: int = MOTION_SIZE) -> float:
    """The apparent flow of source frames ``idx`` (default: all) played as a clip, in A5's unit
    (px/frame at 256^2): the profile's F_orig (Farneback, every adjacent pair) on the fair-format
    frames at ``size``^2, before any encode. What a suite's motion ceiling (``real.max_flow``)
    reads.

    >>> rng = np.random.default_rng(0)
    >>> tex = cv2.GaussianBlur(rng.random((64, 96)).astype(np.float32), (0, 0), 2)
    >>> rgb = np.repeat((255 * (tex - tex.min()) / np.ptp(tex)).astype(np.uint8)[..., None], 3, -1)
    >>> frames = np.stack([np.roll(rgb, t, axis=1)[:, 16:80] for t in range(8)])  # 1 px/frame at 64
    >>> round(run_flow(frames), 1), round(run_flow(frames, [0, 2, 4, 6]), 1)  # 4 and 8 at 256
    (4.0, 8.0)
    """
    idx = range(len(frames)) if idx is None else idx
    small = np.stack([spatial_fair(frames[i], size) for i in idx])
    flows = flow_pairs(get_flow_backend("farneback"), small)
    return flow_in_reference_units([mean_flow_magnitude(f) for f in flows], size)[0]


# ------------------------------------------------------------------------------------ source kinds
CONTINUITY_MAX = (
    0.6  # consecutive-frame step over the step between random frames: above it, views far apart
)
BREAK_MAX = 5.0  # a consecutive step this many times the median step is a cut in the capture


@dataclass(frozen=True)
class SourceKind:
    """What a real source is, and the measurements that say so (``controlbench ls`` shows them).

    ``continuous``: a continuous acquisition, consecutive frames close in image content (the median
    step between neighbours at most ``CONTINUITY_MAX`` of the step between random frames, none over
    ``BREAK_MAX`` times the median) and in file order (an unordered set that had to be reordered
    along its poses is not one); its 49-frame runs are public-real clips. ``view_set``: anything
    else (an unordered multi-view set, views far apart); it gives no public-real clip. ``override``
    names a spec's decision where it replaced the measured one.
    """

    name: str
    kind: str  # continuous | view_set
    n_frames: int
    continuity: float
    break_ratio: float
    reordered: bool
    posed: bool
    reason: str
    override: str = ""

    def to_dict(self) -> dict:
        """The JSON form (``suite.json``, ``controlbench ls``)."""
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _grey_thumbs(frames: np.ndarray) -> np.ndarray:
    return np.stack(
        [
            cv2.resize(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY), (32, 32), interpolation=cv2.INTER_AREA)
            for f in frames
        ]
    ).astype(np.float32)


def classify(name: str, clip: Clip, gt: GroundTruth, override: str = "") -> SourceKind:
    """The kind of source ``name`` (loaded as ``clip``, ``gt``) from its frames and poses
    (:class:`SourceKind`)."""
    g = _grey_thumbs(clip.frames)
    steps = np.abs(np.diff(g, axis=0)).mean((1, 2))
    rng = np.random.default_rng(0)
    i, j = rng.integers(0, len(g), 256), rng.integers(0, len(g), 256)
    far = float(np.median(np.abs(g[i] - g[j]).mean((1, 2)))) or 1.0
    med = float(np.median(steps)) or 1e-6
    continuity, break_ratio = med / far, float(steps.max() / med)
    reordered = "view_order" in clip.meta
    if reordered:
        kind, reason = "view_set", "its file order is not a path (reordered along its poses)"
    elif continuity > CONTINUITY_MAX:
        kind, reason = (
            "view_set",
            f"neighbouring views far apart (step ratio {continuity:.2f} > {CONTINUITY_MAX})",
        )
    elif break_ratio > BREAK_MAX:
        kind, reason = (
            "view_set",
            f"a cut in the capture (a step {break_ratio:.1f}x the median > {BREAK_MAX})",
        )
    else:
        kind, reason = (
            "continuous",
            f"step ratio {continuity:.2f}, largest step {break_ratio:.1f}x the median",
        )
    if override and override != kind:
        reason = f"{override} by the spec (measured: {kind}, {reason})"
        kind = override
    return SourceKind(
        name,
        kind,
        clip.n_frames,
        round(continuity, 4),
        round(break_ratio, 3),
        reordered,
        gt.has_cameras,
        reason,
        override,
    )


def split_of(name: str, salt: str = "controlbench-split-1", calibration_share: int = 4) -> str:
    """The split of source ``name``: ``calibration`` for about one source in ``calibration_share``
    (by a salted hash of its name: deterministic, and a new source falls in a split of its own),
    else ``validation``. Control strengths are chosen on the first, a committed validation judged on
    the second.

    >>> split_of("bird"), split_of("batmobile")
    ('calibration', 'validation')
    """
    h = int(hashlib.sha256(f"{salt}:{name}".encode()).hexdigest()[:8], 16)
    return "calibration" if h % calibration_share == 0 else "validation"


def subtrajectory_clip(
    clip: Clip, gt: GroundTruth, idx: np.ndarray, cfg: FairFormat = FairFormat()
):
    """Fair-size frames and ground truth for source frames ``idx`` (in order), each frame once.

    A run shorter than the fair format stays short: the profile's fair format spreads it over 49
    frames and records which frames repeat, so that no metric mistakes a repeated frame for a
    frozen moment (baking the repeats into the clip would hide them).
    """
    src_idx = np.asarray(idx)
    frames = np.stack([spatial_fair(clip.frames[i], cfg.size) for i in src_idx])
    g = GroundTruth(notes={**gt.notes, "source_indices": src_idx.tolist()})
    lo, hi = int(src_idx.min()), int(src_idx.max())
    crossed = [b for b in gt.notes.get("pose_breaks", []) if lo <= b < hi]
    if crossed:
        g.notes["cameras"] = (
            f"reference poses dropped: the run crosses pose breaks after source frames {crossed}"
        )
    elif gt.has_cameras:
        g = g.replace(K=fair_intrinsics(gt.K[src_idx], clip.hw, cfg.size), T_w2c=gt.T_w2c[src_idx])
    return frames, g


FRAME_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".gif")
MIN_FRAMES = 8  # a folder with fewer images is not a source


def _pose_file(scene: Path) -> Path | None:
    """The pose file of a scene folder: a COLMAP model first, then LLFF, then NeRF transforms."""
    for cand in (
        scene / "sparse" / "0",
        scene / "sparse",
        scene / "poses_bounds.npy",
        scene / "transforms.json",
    ):
        if cand.is_dir() and ((cand / "images.bin").exists() or (cand / "images.txt").exists()):
            return cand
        if cand.is_file():
            return cand
    return None


def _n_frames(folder: Path) -> int:
    try:
        return sum(1 for f in folder.iterdir() if f.suffix.lower() in FRAME_SUFFIXES)
    except OSError:
        return 0


def discover_sources(root: str | Path, max_depth: int = 3) -> list[RealSource]:
    """Every real static source under ``root``, sorted by name.

    A scene folder with an ``images/`` folder (or itself holding at least ``MIN_FRAMES`` images) is
    a frame-folder source, posed by the first of ``sparse/0`` (COLMAP), ``poses_bounds.npy`` (LLFF)
    or ``transforms.json`` (NeRF) it holds. A video is a source, posed by a RealEstate10K ``.txt``
    of the same stem beside it. Folders named ``images_*`` / ``sparse`` are parts of a scene, never
    scenes. Names are the path below ``root`` with ``/`` as ``_`` (videos under a folder:
    ``FOLDER_STEM``; the RealEstate10K folder gives ``re10k_ID``).
    """
    root = Path(root)
    out: list[RealSource] = []

    def name_of(p: Path) -> str:
        rel = p.relative_to(root).with_suffix("") if p.is_file() else p.relative_to(root)
        parts = list(rel.parts)
        if parts and parts[0] == "realestate10k":
            parts[0] = "re10k"
        return "_".join(parts) or root.name

    def walk(d: Path, depth: int):
        try:
            entries = sorted(d.iterdir())
        except OSError:
            return
        frames_dir = (
            d / "images" if (d / "images").is_dir() else d if _n_frames(d) >= MIN_FRAMES else None
        )
        if frames_dir is not None and _n_frames(frames_dir) >= MIN_FRAMES and d != root:
            poses = _pose_file(d)
            out.append(
                RealSource(
                    name_of(d),
                    str(frames_dir),
                    str(poses) if poses else None,
                    order="auto" if poses else "file",
                )
            )
        for e in entries:
            if e.is_file() and e.suffix.lower() in VIDEO_SUFFIXES:
                txt = e.with_suffix(".txt")
                out.append(RealSource(name_of(e), str(e), str(txt) if txt.exists() else None))
            elif (
                e.is_dir()
                and depth < max_depth
                and e.name != "images"
                and not e.name.startswith(("images_", "sparse"))
            ):
                walk(e, depth + 1)

    if root.is_dir():
        walk(root, 0)
    return sorted(out, key=lambda s: s.name)
