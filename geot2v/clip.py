"""The Clip type and the fair format of the paper (Sec. 4.7, Table A6).

Fair format: 49 frames at 8 fps, resized so the shorter side is 256 px, then centre-cropped to
256x256. The paper does not spell out the temporal policy for clips of other lengths; ours is a
config field, ``FairFormat.temporal``:

``auto`` (default)
    If the source spans at least 49 frames at 8 fps (duration >= 48/8 = 6 s plus one frame), take
    49 frames at 8 fps from the start, each the source frame nearest in time. Otherwise take 49
    indices uniformly over the whole clip (``round(linspace(0, n-1, 49))``), which repeats frames
    of short clips rather than inventing new ones.
``head``
    Always 8 fps from the start; a clip too short for that is an InputError.
``uniform``
    Always 49 indices uniformly over the whole clip, whatever its fps.

``native``
    Every source frame at the source's own frame rate (``n_frames`` and ``fps`` are not used): the
    native-format protocol (Table A16).

The spatial policy, ``FairFormat.spatial``:

``crop`` (default)
    Shorter side to ``size``, centre crop ``size`` x ``size`` (A6).
``aspect``
    Shorter side to ``size``, the whole frame kept (the native aspect ratio at a working size).
``native``
    The source's own pixels (``size`` is not used).

The indices used and the policies applied are recorded in ``Clip.meta['fair_format']``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

import cv2
import numpy as np

from geot2v.check import check_frames
from geot2v.config import RESULT, Later
from geot2v.errors import InputError, SpecError

TEMPORAL_POLICIES = ("auto", "head", "uniform", "native")
SPATIAL_POLICIES = ("crop", "aspect", "native")


@dataclass(frozen=True)
class FairFormat:
    """Fair-format settings. Defaults are Table A6."""

    n_frames: int = 49  # A6: 49 frames
    fps: float = 8.0  # A6: 8 fps
    size: int = 256  # A6: shorter side 256, centre crop 256x256
    temporal: str = "auto"  # see module docstring
    spatial: str = "crop"  # see module docstring

    HASHED: ClassVar[dict] = {
        **dict.fromkeys(("n_frames", "fps", "size", "temporal"), RESULT),  # geot2v.config
        "spatial": Later("crop"),
    }

    def __post_init__(self):
        if self.temporal not in TEMPORAL_POLICIES:
            raise SpecError(
                "temporal", f"must be one of {TEMPORAL_POLICIES}, got {self.temporal!r}"
            )
        if self.spatial not in SPATIAL_POLICIES:
            raise SpecError("spatial", f"must be one of {SPATIAL_POLICIES}, got {self.spatial!r}")
        if self.n_frames < 2:
            raise SpecError("n_frames", f"must be >= 2, got {self.n_frames}")
        if self.size < 8:
            raise SpecError("size", f"must be >= 8, got {self.size}")
        if not self.fps > 0:
            raise SpecError("fps", f"must be > 0, got {self.fps}")


@dataclass(frozen=True)
class Clip:
    """A video as the pipeline sees it.

    frames: (T, H, W, 3) uint8 RGB. fps: frames per second. source: path it came from (or a
    ControlBench id). sha256: of the source bytes (of the frame bytes for in-memory clips).
    meta: free-form provenance (reader, original size, fair-format indices, ...).
    """

    frames: np.ndarray
    fps: float
    source: str
    sha256: str
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        check_frames(self.frames, f"Clip({self.source}).frames")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise InputError(self.source, f"fps must be a positive number, got {self.fps}")

    @property
    def n_frames(self) -> int:
        """Frames of the clip."""
        return int(self.frames.shape[0])

    @property
    def hw(self) -> tuple[int, int]:
        """(height, width) of its frames."""
        return int(self.frames.shape[1]), int(self.frames.shape[2])

    @property
    def short_side(self) -> int:
        """The shorter side of its frames (the fair format's ``size``; flow units scale with it)."""
        return min(self.hw)

    def replace(self, **kw) -> Clip:
        """This clip with fields changed."""
        return dataclasses.replace(self, **kw)


def temporal_indices(
    n_src: int, src_fps: float, cfg: FairFormat, source: str = "clip"
) -> tuple[np.ndarray, str]:
    """Source frame indices of the fair-format frames, and the policy that produced them.

    >>> idx, how = temporal_indices(240, 24.0, FairFormat())  # 10 s: the first 6 s at 8 fps
    >>> how, idx[:4].tolist(), len(idx)
    ('head', [0, 3, 6, 9], 49)
    >>> temporal_indices(120, 24.0, FairFormat())[1]  # 5 s, shorter than 49 frames at 8 fps: spread
    'uniform'
    >>> idx, how = temporal_indices(16, 8.0, FairFormat())
    >>> how, int(idx[0]), int(idx[-1]), len(idx)
    ('uniform', 0, 15, 49)
    >>> temporal_indices(16, 8.0, FairFormat(temporal="native"))[0].tolist() == list(range(16))
    True
    """
    if n_src < 2:
        raise InputError(source, f"{n_src} frame(s): a clip needs at least 2 frames")
    if cfg.temporal == "native":
        return np.arange(n_src, dtype=np.int64), "native"
    n = cfg.n_frames
    times = np.arange(n) / cfg.fps
    head_idx = np.round(times * src_fps).astype(np.int64)
    fits_head = head_idx[-1] <= n_src - 1
    if cfg.temporal == "head" or (cfg.temporal == "auto" and fits_head):
        if not fits_head:
            need = (n - 1) / cfg.fps
            raise InputError(
                source,
                f"temporal policy 'head' needs {need:.3f} s at {cfg.fps} fps; clip has "
                f"{n_src} frames at {src_fps:.3f} fps ({(n_src - 1) / src_fps:.3f} s)",
            )
        return head_idx, "head"
    return np.round(np.linspace(0, n_src - 1, n)).astype(np.int64), "uniform"


def resize_short_side(frame: np.ndarray, size: int) -> np.ndarray:
    """Resize so the shorter side equals ``size``, the whole frame kept (the ``aspect`` policy's
    map)."""
    return SpatialMap.of(frame.shape[:2], FairFormat(size=size, spatial="aspect")).frame(frame)


def _short_side_to(h: int, w: int, size: int) -> tuple[int, int]:
    s = size / min(h, w)
    return max(size, int(round(h * s))), max(size, int(round(w * s)))


@dataclass(frozen=True)
class SpatialMap:
    """Where the fair format's pixels come from: the ``src`` (h, w) frames resized to ``resized``,
    then the window of ``out`` (h, w) at ``offset`` (y0, x0) kept. One home for the frames,
    intrinsics and depth.

    >>> SpatialMap.of((480, 720), FairFormat(size=256))
    SpatialMap(src=(480, 720), resized=(256, 384), offset=(0, 64), out=(256, 256))
    >>> SpatialMap.of((480, 720), FairFormat(size=256, spatial="aspect")).out
    (256, 384)
    >>> SpatialMap.of((480, 720), FairFormat(spatial="native")).out
    (480, 720)
    """

    src: tuple[int, int]
    resized: tuple[int, int]
    offset: tuple[int, int]
    out: tuple[int, int]

    @classmethod
    def of(cls, src_hw, cfg: FairFormat) -> SpatialMap:
        """The map of the ``cfg`` spatial policy for frames of ``src_hw``."""
        h, w = (int(x) for x in src_hw)
        if cfg.spatial == "native":
            return cls((h, w), (h, w), (0, 0), (h, w))
        nh, nw = _short_side_to(h, w, cfg.size)
        if cfg.spatial == "aspect":
            return cls((h, w), (nh, nw), (0, 0), (nh, nw))
        return cls(
            (h, w), (nh, nw), ((nh - cfg.size) // 2, (nw - cfg.size) // 2), (cfg.size, cfg.size)
        )

    @property
    def identity(self) -> bool:
        """Whether the source pixels are kept as they are."""
        return self.src == self.resized == self.out

    def frame(self, img: np.ndarray, interpolation: int | None = None) -> np.ndarray:
        """``img`` (of the source's size) mapped; ``interpolation`` defaults to area when shrinking,
        bicubic when enlarging."""
        h, w = img.shape[:2]
        if (h, w) != self.src:
            raise ValueError(f"a {w}x{h} image for a map of {self.src[1]}x{self.src[0]} frames")
        if (h, w) != self.resized:
            if interpolation is None:
                interpolation = cv2.INTER_AREA if self.resized[0] < h else cv2.INTER_CUBIC
            img = cv2.resize(img, self.resized[::-1], interpolation=interpolation)
        (y0, x0), (oh, ow) = self.offset, self.out
        return np.ascontiguousarray(img[y0 : y0 + oh, x0 : x0 + ow])

    def intrinsics(self, K: np.ndarray) -> np.ndarray:
        """Intrinsics ``K`` (..., 3, 3) of the source frames mapped to the output pixels."""
        (h, w), (nh, nw) = self.src, self.resized
        K = np.array(K, np.float64, copy=True)
        K[..., 0, :] *= nw / w
        K[..., 1, :] *= nh / h
        K[..., 0, 2] -= self.offset[1]
        K[..., 1, 2] -= self.offset[0]
        return K


def fair_intrinsics(K: np.ndarray, src_hw: tuple[int, int], size: int) -> np.ndarray:
    """Intrinsics after 'shorter side to ``size``, centre crop ``size`` x ``size``' (exactly the
    pixel mapping of :func:`spatial_fair`, including its rounding)."""
    return SpatialMap.of(src_hw, FairFormat(size=size)).intrinsics(K)


def spatial_fair(frame: np.ndarray, size: int) -> np.ndarray:
    """Shorter side to ``size``, then centre crop ``size`` x ``size``."""
    return SpatialMap.of(frame.shape[:2], FairFormat(size=size)).frame(frame)


def to_fair_format(clip: Clip, cfg: FairFormat = FairFormat()) -> Clip:
    """Normalise ``clip`` to the fair format (Table A6, or the policies of ``cfg``); records the
    source indices and the policies in meta."""
    idx, how = temporal_indices(clip.n_frames, clip.fps, cfg, clip.source)
    sm = SpatialMap.of(clip.hw, cfg)
    frames = np.stack([clip.frames[i] if sm.identity else sm.frame(clip.frames[i]) for i in idx])
    fps = clip.fps if how == "native" else cfg.fps
    meta = dict(clip.meta)
    meta["fair_format"] = {
        "n_frames": len(idx),
        "fps": fps,
        "size": min(sm.out),
        "temporal_policy": cfg.temporal,
        "temporal_applied": how,
        "spatial": cfg.spatial,
        "source_indices": idx.tolist(),
        "n_unique_source_frames": int(len(np.unique(idx))),
        # the size before a reader's resize-on-decode: ground-truth intrinsics map from it
        "source_hw": list(clip.meta.get("original_hw") or clip.hw),
        "source_fps": clip.fps,
        "source_n_frames": clip.n_frames,
    }
    return Clip(frames=frames, fps=fps, source=clip.source, sha256=clip.sha256, meta=meta)
