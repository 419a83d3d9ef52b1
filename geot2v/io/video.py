"""Video and frame-folder readers and writers.

Readers return a :class:`geot2v.clip.Clip` of uint8 RGB frames. Inputs are normalised at the
boundary: grayscale is replicated to RGB, RGBA is composited over black (the renderer's
background), 16-bit images are scaled to 8 bits. Anything that cannot be decoded is an
:class:`InputError` naming the file.

Supported: mp4 / webm / mov / mkv / avi (PyAV; OpenCV's FFmpeg reader where PyAV is not installed,
recorded as ``meta["reader"]``), GIF and animated WebP (Pillow), folders of
PNG / JPEG frames (sorted by name; fps from the caller, default 8).
"""

from __future__ import annotations

import hashlib
import os
import re
import stat
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, ImageSequence, UnidentifiedImageError

from geot2v.clip import Clip, FairFormat, resize_short_side, temporal_indices, to_fair_format
from geot2v.errors import InputError
from geot2v.io.atomic import atomic_dir, atomic_path, sha256_bytes, sha256_file

VIDEO_EXT = {".mp4", ".webm", ".mov", ".mkv", ".avi", ".m4v"}
ANIM_EXT = {".gif", ".webp"}
FRAME_EXT = {".png", ".jpg", ".jpeg"}
MAX_SIDE = 16384  # frames larger than this are refused rather than exhausting memory
DEFAULT_FOLDER_FPS = 8.0


def to_rgb8(img: np.ndarray, source: str) -> np.ndarray:
    """Any HxW, HxWx1, HxWx3 or HxWx4 image of uint8/uint16/float in [0,1] -> HxWx3 uint8."""
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3 or img.shape[2] not in (1, 3, 4):
        raise InputError(source, f"unsupported image shape {img.shape}")
    if img.dtype == np.uint16:
        img = ((img.astype(np.uint32) + 128) // 257).astype(np.uint8)
    elif img.dtype in (np.float32, np.float64):
        img = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise InputError(source, f"unsupported pixel type {img.dtype}")
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    elif img.shape[2] == 4:
        a = img[:, :, 3:4].astype(np.float32) / 255.0
        img = np.round(img[:, :, :3].astype(np.float32) * a).astype(np.uint8)
    return np.ascontiguousarray(img)


def _check_size(h: int, w: int, source: str) -> None:
    if h < 1 or w < 1:
        raise InputError(source, f"empty frame {h}x{w}")
    if max(h, w) > MAX_SIDE:
        raise InputError(source, f"frame {w}x{h} exceeds the {MAX_SIDE} px limit")


def _finish(frames: list[np.ndarray], fps: float, source: str, sha: str, meta: dict) -> Clip:
    if not frames:
        raise InputError(source, "zero frames decoded")
    shapes = {f.shape for f in frames}
    if len(shapes) > 1:
        raise InputError(source, f"frames differ in size: {sorted(shapes)[:3]}")
    return Clip(frames=np.stack(frames), fps=float(fps), source=source, sha256=sha, meta=meta)


def _read_av(path: Path, resize_short: int | None) -> Clip:
    import av  # decoding needs it; frame folders do not

    src = str(path)
    try:
        container = av.open(src)
    except Exception as e:  # PyAV raises several error types for bad containers
        raise InputError(src, f"cannot open video ({type(e).__name__}: {e})") from None
    frames: list[np.ndarray] = []
    try:
        if not container.streams.video:
            raise InputError(src, "no video stream")
        stream = container.streams.video[0]
        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        fps = float(rate) if rate else 0.0
        try:
            for fr in container.decode(stream):
                img = fr.to_ndarray(format="rgb24")
                _check_size(img.shape[0], img.shape[1], src)
                orig_hw = img.shape[:2]
                if resize_short:
                    img = resize_short_side(img, resize_short)
                frames.append(img)
        except InputError:
            raise
        except Exception as e:
            if not frames:
                raise InputError(src, f"cannot decode video ({type(e).__name__}: {e})") from None
            # A truncated file: keep the decoded prefix but say so in the metadata.
            truncated = f"{type(e).__name__}: {e}"
        else:
            truncated = None
    finally:
        container.close()
    if fps <= 0:
        raise InputError(src, "video stream has no frame rate")
    meta = {"reader": "pyav", "codec": stream.codec_context.name, "truncated": truncated}
    if frames:
        meta["original_hw"] = list(orig_hw)
    return _finish(frames, fps, src, sha256_file(path), meta)


def _read_opencv(path: Path, resize_short: int | None) -> Clip:
    """The same containers through OpenCV's FFmpeg backend (no PyAV needed; e.g. GPU machines)."""
    src = str(path)
    cap = cv2.VideoCapture(src, cv2.CAP_FFMPEG)
    if not cap.isOpened():
        raise InputError(src, "cannot open video (OpenCV/FFmpeg)")
    frames: list[np.ndarray] = []
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            img = np.ascontiguousarray(bgr[:, :, ::-1])
            _check_size(img.shape[0], img.shape[1], src)
            orig_hw = img.shape[:2]
            if resize_short:
                img = resize_short_side(img, resize_short)
            frames.append(img)
    finally:
        cap.release()
    if not frames:
        raise InputError(src, "cannot decode video (OpenCV/FFmpeg decoded no frame)")
    if fps <= 0:
        raise InputError(src, "video stream has no frame rate")
    meta = {"reader": "opencv", "original_hw": list(orig_hw), "truncated": None}
    return _finish(frames, fps, src, sha256_file(path), meta)


def _original_hw(sizes: set) -> dict:
    """``original_hw``: the decoded size before any resize (the fair format maps intrinsics from
    it); ``mixed_sizes`` where the frames came in several (resized to one shorter side, then
    cropped)."""
    if len(sizes) == 1:
        return {"original_hw": list(next(iter(sizes)))}
    return {"mixed_sizes": sorted(list(s) for s in sizes)[:8], "original_hw": list(min(sizes))}


def _read_pillow(path: Path, resize_short: int | None) -> Clip:
    src = str(path)
    frames, durations = [], []
    orig_hw: set = set()
    try:
        with Image.open(path) as im:
            for fr in ImageSequence.Iterator(im):
                rgba = fr.convert("RGBA")  # decode first: WebP fills info only then
                durations.append(fr.info.get("duration", 0) or 0)
                img = to_rgb8(np.asarray(rgba), src)
                _check_size(img.shape[0], img.shape[1], src)
                orig_hw.add(img.shape[:2])
                if resize_short:
                    img = resize_short_side(img, resize_short)
                frames.append(img)
    except UnidentifiedImageError:
        raise InputError(src, "not a readable GIF/WebP image") from None
    except (OSError, SyntaxError, ValueError) as e:
        if not frames:
            raise InputError(src, f"cannot decode ({e})") from None
    d = [x for x in durations if x > 0]
    fps_assumed = not d
    fps = 1000.0 / float(np.mean(d)) if d else DEFAULT_FOLDER_FPS
    meta = {"reader": "pillow", "fps_assumed": fps_assumed, **_original_hw(orig_hw)}
    return _finish(frames, fps, src, sha256_file(path), meta)


def natural_key(name: str):
    """Sort key that orders ``2.jpg`` before ``10.jpg``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def list_frames(path: Path) -> list[Path]:
    """Frame files of a folder in natural order."""
    return sorted(
        (p for p in path.iterdir() if p.suffix.lower() in FRAME_EXT),
        key=lambda p: natural_key(p.name),
    )


def _read_folder(
    path: Path,
    fps: float | None,
    resize_short: int | None,
    keep: Callable[[int], np.ndarray] | None = None,
) -> Clip:
    """A folder's frames in natural order; with ``keep`` (the source indices wanted of a folder of
    n files), only those are decoded (the others are zero frames of the same size: a fair format
    that keeps a few of many files reads no more). Every file's bytes make the identity either
    way."""
    src = str(path)
    files = list_frames(path)
    if not files:
        raise InputError(src, f"no {'/'.join(sorted(FRAME_EXT))} frames in folder")
    decoded = {}
    orig_hw: set = set()
    blobs = [p.read_bytes() for p in files]
    wanted = range(len(files)) if keep is None else sorted({int(i) for i in keep(len(files))})
    for i in wanted:
        p, data = files[i], blobs[i]
        try:
            arr = (
                cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
            )
        except cv2.error:
            arr = None
        if arr is None:
            raise InputError(p, "cannot decode image (corrupt or truncated)")
        if arr.ndim == 3 and arr.shape[2] == 3:
            arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)  # a contiguous copy, as the flip's
        elif arr.ndim == 3 and arr.shape[2] == 4:
            arr = arr[:, :, [2, 1, 0, 3]]
        img = to_rgb8(arr, str(p))
        _check_size(img.shape[0], img.shape[1], str(p))
        orig_hw.add(img.shape[:2])
        if resize_short:
            img = resize_short_side(img, resize_short)
        decoded[i] = img
    meta = {
        "reader": "frames",
        "fps_assumed": fps is None,
        "files": [p.name for p in files],
        **_original_hw(orig_hw),
    }
    # a frame not decoded is a blank of the first's size (_finish still compares the decoded ones)
    blank = np.zeros_like(next(iter(decoded.values())))
    frames = [decoded.get(i, blank) for i in range(len(files))]
    return _finish(frames, fps or DEFAULT_FOLDER_FPS, src, _folder_sha256(blobs), meta)


def _folder_sha256(blobs) -> str:
    """A frame folder's identity: sha256 of its frame files' bytes, in natural order."""
    h = hashlib.sha256()
    for b in blobs:
        h.update(b)
    return h.hexdigest()


def input_sha256(path: str | os.PathLike) -> str | None:
    """The ``Clip.sha256`` that :func:`read_clip` gives this input, without decoding it (None if
    absent)."""
    p = Path(path)
    if p.is_dir():
        return _folder_sha256(f.read_bytes() for f in list_frames(p))
    return sha256_file(p) if p.is_file() else None


def read_clip(
    path: str | os.PathLike, fps: float | None = None, resize_short: int | None = None
) -> Clip:
    """Read a video file, animated image or frame folder into a Clip (native frame rate).

    ``fps`` is used for frame folders only (default 8). ``resize_short`` shrinks frames while
    decoding so that long high-resolution videos do not exhaust memory.
    """
    p = Path(path)
    if not p.exists():
        if p.is_symlink():
            raise InputError(p, "a symbolic link to nothing (broken, or a loop of links)")
        raise InputError(p, "no such file or directory")
    if p.is_dir():
        return _read_folder(p, fps, resize_short)
    if not os.access(p, os.R_OK):
        raise InputError(p, "not readable (permission denied)")
    ext = p.suffix.lower()
    mode = p.stat().st_mode
    # a FIFO would block the decode, /dev/zero never ends: neither is a clip
    if not stat.S_ISREG(mode):
        kind = (
            "a named pipe (FIFO)"
            if stat.S_ISFIFO(mode)
            else "a character device"
            if stat.S_ISCHR(mode)
            else "a block device"
            if stat.S_ISBLK(mode)
            else "a socket"
            if stat.S_ISSOCK(mode)
            else "not a file"
        )
        raise InputError(p, f"{kind}, not a video file or a folder of frames")
    if p.stat().st_size == 0:
        raise InputError(p, "empty file")
    if ext in VIDEO_EXT:
        try:
            import av  # noqa: F401 - optional
        except ImportError:
            return _read_opencv(p, resize_short)
        return _read_av(p, resize_short)
    if ext in ANIM_EXT:
        return _read_pillow(p, resize_short)
    if ext in FRAME_EXT:
        raise InputError(p, "a single image is not a clip (give the folder of frames)")
    raise InputError(
        p,
        f"unknown container '{ext or '(no extension)'}'; expected one of "
        f"{sorted(VIDEO_EXT | ANIM_EXT)} or a folder of frames",
    )


def load_fair(
    path: str | os.PathLike, cfg: FairFormat = FairFormat(), fps: float | None = None
) -> Clip:
    """Read any supported input and normalise it to the fair format (shrunk while decoding unless
    the format keeps the source's pixels)."""
    resize = None if cfg.spatial == "native" else cfg.size
    p = Path(path)
    if p.is_dir():
        # a folder's frames are files: only those the fair format keeps are decoded
        keep = lambda n: temporal_indices(n, fps or DEFAULT_FOLDER_FPS, cfg, str(p))[0]
        return to_fair_format(_read_folder(p, fps, resize, keep), cfg)
    return to_fair_format(read_clip(path, fps=fps, resize_short=resize), cfg)


def clip_from_frames(frames: np.ndarray, fps: float, source: str, meta: dict | None = None) -> Clip:
    """An in-memory Clip; its sha256 is that of the frame bytes."""
    frames = np.ascontiguousarray(frames)
    return Clip(
        frames=frames,
        fps=fps,
        source=source,
        sha256=sha256_bytes(frames.tobytes()),
        meta=meta or {},
    )


def _pick_codec():
    import av  # encoding needs it; frame folders do not

    for name in ("libx264", "h264", "libopenh264", "mpeg4"):
        try:
            av.codec.Codec(name, "w")
            return name
        except Exception:
            continue
    raise RuntimeError("no usable video encoder in this PyAV build")


#: x264 constant rate factor of every written clip unless a caller chooses another (lower is finer)
DEFAULT_CRF = 12
#: the constant rate factors x264 takes (0 lossless .. 51)
CRF_RANGE = (0, 51)


def write_mp4(
    path: str | os.PathLike, frames: np.ndarray, fps: float, crf: int = DEFAULT_CRF
) -> str:
    """Write frames as an mp4 (H.264 when available), the same pixels on every run. Returns the
    codec used. Atomic."""
    import av  # encoding needs it; frame folders do not

    frames = np.asarray(frames)
    codec = _pick_codec()
    h, w = frames.shape[1:3]
    with atomic_path(path, suffix=".mp4") as tmp:
        with av.open(str(tmp), mode="w", format="mp4") as out:
            st = out.add_stream(codec, rate=Fraction(fps).limit_denominator(1000))
            st.width, st.height = w + (w % 2), h + (h % 2)
            st.pix_fmt = "yuv420p"
            if codec == "libx264":
                # x264's CPU-specific macroblock-tree code made its output differ from run to run on
                # the same frames (up to 15 levels at crf 12); cpu-independent keeps mbtree,
                # reproducibly
                st.options = {
                    "crf": str(crf),
                    "preset": "medium",
                    "x264-params": "cpu-independent=1",
                }
            else:
                st.bit_rate = 8_000_000
            for f in frames:
                if f.shape[0] % 2 or f.shape[1] % 2:
                    f = np.pad(f, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
                for pkt in st.encode(
                    av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
                ):
                    out.mux(pkt)
            for pkt in st.encode():
                out.mux(pkt)
    return codec


def write_png_folder(path: str | os.PathLike, frames: np.ndarray) -> None:
    """Write frames as ``000.png``, ``001.png`` ... into a folder that appears atomically."""
    with atomic_dir(path) as tmp:
        for i, f in enumerate(frames):
            ok, buf = cv2.imencode(".png", np.ascontiguousarray(f[:, :, ::-1]))
            if not ok:
                raise RuntimeError("PNG encoding failed")
            (tmp / f"{i:03d}.png").write_bytes(buf.tobytes())
