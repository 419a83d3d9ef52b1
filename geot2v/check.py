"""One boundary checker for arrays: raises ShapeError stating expected vs actual."""

from __future__ import annotations

import numpy as np

from geot2v.errors import ShapeError


def check_frames(frames: np.ndarray, name: str = "frames", min_frames: int = 1) -> np.ndarray:
    """Require a (T, H, W, 3) uint8 array with T >= min_frames.

    >>> check_frames(np.zeros((2, 4, 4, 3), np.uint8)).shape
    (2, 4, 4, 3)
    >>> check_frames(np.zeros((2, 4, 4), np.uint8))
    Traceback (most recent call last):
    ...
    geot2v.errors.ShapeError: frames: expected shape (T, H, W, 3) uint8, got (2, 4, 4) uint8
    """
    if not isinstance(frames, np.ndarray):
        raise ShapeError(f"{name}: expected a numpy array, got {type(frames).__name__}")
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ShapeError(
            f"{name}: expected shape (T, H, W, 3) uint8, got {tuple(frames.shape)} {frames.dtype}"
        )
    if frames.shape[0] < min_frames:
        raise ShapeError(f"{name}: expected at least {min_frames} frames, got {frames.shape[0]}")
    return frames


def check_shape(arr, shape: tuple, name: str):
    """Check ``arr.shape`` against ``shape`` where ``None`` entries match anything."""
    actual = tuple(arr.shape)
    ok = len(actual) == len(shape) and all(s is None or s == a for s, a in zip(shape, actual))
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ShapeError(f"{name}: expected shape {want}, got {actual}")
    return arr
