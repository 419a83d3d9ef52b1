"""Flow metrics: apparent flow F_orig, end-point error, CEMR (paper Sec. 3.1, 4.5).

All functions take flow fields of shape (..., H, W, 2) in pixels.
"""

from __future__ import annotations

import numpy as np

from geot2v.check import check_shape
from geot2v.errors import ShapeError

CEMR_EPS = 1e-6  # Sec. 4.5
# mean flow (px/frame at 256^2) at or under which a field shows no motion (our extension of the
# paper's 0/eps rule): above the encoder's noise, under the active gate's 0.26. Chosen on the
# calibration split's frozen clips (benchmarks/codec_noise.py, codec_noise.json: H.264 crf 12 read
# back at 64^2, largest pair flow 0.087 px/frame, x264 alternating two reconstructions of a still
# frame): 1.5x that, half the gate's threshold. The earlier 0.05 lay under the noise of 3 of those
# 30 clips.
CEMR_STILL_PX = 0.13
FLOW_REFERENCE_SIZE = 256  # A5 states flows (and the gate's threshold) in px/frame at 256^2


def mean_flow_magnitude(flows: np.ndarray) -> float:
    """F_orig: mean adjacent-frame flow magnitude over all pairs and pixels (px/frame).

    >>> f = np.zeros((2, 4, 4, 2)); f[..., 0] = 3; f[..., 1] = 4
    >>> mean_flow_magnitude(f)
    5.0
    """
    flows = np.asarray(flows)
    check_shape(flows, (None,) * (flows.ndim - 1) + (2,), "flows")
    return float(np.linalg.norm(flows, axis=-1).mean())


def flow_in_reference_units(pair_mags, size: int) -> tuple[float, list[float], float]:
    """F_orig in A5's unit, px/frame at 256^2, from the mean flow magnitude of each adjacent pair
    measured at ``size``^2 (flow in pixels scales linearly with the frame size): (F_orig, the
    per-pair magnitudes in that unit, the scale applied).

    >>> flow_in_reference_units([0.5, 1.5], 64)
    (4.0, [2.0, 6.0], 4.0)
    """
    scale = FLOW_REFERENCE_SIZE / size
    mags = np.asarray(pair_mags, dtype=np.float64)
    return scale * float(np.mean(mags)), (scale * mags).tolist(), scale


def endpoint_error(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Mean end-point error ||pred - gt||_2 over valid pixels (NaN when none is valid).

    >>> endpoint_error(np.ones((2, 2, 2)), np.zeros((2, 2, 2)))  # doctest: +ELLIPSIS
    1.414...
    """
    e = np.linalg.norm(np.asarray(pred) - np.asarray(gt), axis=-1)
    if valid is not None:
        e = e[np.asarray(valid, bool)]
    return float(e.mean()) if e.size else float("nan")


def cemr_pairs(n_frames: int, n_pairs: int = 3, source_indices=None) -> list[int]:
    """Start indices of the uniformly sampled adjacent pairs: (0,1), (23,24), (47,48) for 49.

    ``source_indices`` (the fair format's source frame of each frame) matters only for clips
    shorter than the fair format, which it spreads over 49 frames by repeating source frames: a
    nominal pair that shows one source frame twice has no motion to explain, so it moves to the
    nearest pair of two different source frames (our extension; the paper's 49-frame clips never
    repeat). Content is never looked at: a frozen video's frames are distinct source frames, so it
    keeps its pairs and collapses as it should.

    >>> cemr_pairs(49)
    [0, 23, 47]
    >>> cemr_pairs(5, source_indices=[0, 0, 1, 1, 2])
    [1, 3]
    """
    nominal = np.floor(np.linspace(0, n_frames - 2, n_pairs)).astype(int).tolist()
    if source_indices is None:
        return sorted(set(nominal))
    src = np.asarray(source_indices)
    if len(src) != n_frames:
        raise ValueError(f"source_indices has {len(src)} entries for {n_frames} frames")
    moving = np.flatnonzero(src[1:] != src[:-1])
    # one source frame throughout: keep the nominal pairs (CEMR's 0/0 rule applies)
    if len(moving) == 0:
        return sorted(set(nominal))
    return sorted({int(moving[np.argmin(np.abs(moving - i))]) for i in nominal})


def cemr_pair(
    f_orig: np.ndarray, f_med: np.ndarray, eps: float = CEMR_EPS, still: float = 0.0
) -> float:
    """CEMR_i = 1 - mean_px ||F_orig - F_med||_2 / (mean_px ||F_orig||_2 + eps)  (Sec. 4.5).

    The norm is taken on the residual vector field before spatial averaging (an end-point-style
    residual, not a difference of magnitudes). When *both* fields carry no motion (mean magnitudes
    <= max(eps, still); ``still`` is the noise floor of the flow backend at this size, see
    ``CEMR_STILL_PX``), no motion exists to be explained: the ratio is noise over noise, so the pair
    is given the clipped low-evidence value -1 (the paper's frozen controls report CEMR = -1.00).

    >>> f = np.ones((4, 4, 2))
    >>> cemr_pair(f, f)
    1.0
    >>> round(cemr_pair(f, np.zeros_like(f)), 4)  # a static render that shows no motion
    0.0
    >>> cemr_pair(np.zeros_like(f), np.zeros_like(f))
    -1.0
    >>> cemr_pair(f * 0.003, f * 0.0, still=0.01)  # codec noise against a still render
    -1.0
    """
    f_orig, f_med = np.asarray(f_orig, np.float64), np.asarray(f_med, np.float64)
    if f_orig.shape != f_med.shape:
        raise ShapeError(f"cemr_pair: flow shapes differ {f_orig.shape} vs {f_med.shape}")
    num = float(np.linalg.norm(f_orig - f_med, axis=-1).mean())
    den = float(np.linalg.norm(f_orig, axis=-1).mean())
    floor = max(eps, still)
    if den <= floor and float(np.linalg.norm(f_med, axis=-1).mean()) <= floor:
        return -1.0
    return 1.0 - num / (den + eps)


def cemr(f_orig: np.ndarray, f_med: np.ndarray, still: float = 0.0) -> tuple[float, list[float]]:
    """Averaged CEMR over pairs, clipped to [-1, 1]; also returns the unclipped per-pair values."""
    vals = [cemr_pair(a, b, still=still) for a, b in zip(f_orig, f_med)]
    return float(np.clip(np.mean(vals), -1.0, 1.0)), vals


def flow_residual(f_orig: np.ndarray, f_med: np.ndarray, size: int) -> float:
    """The MedianGS flow residual (Table A15's "Med. flow"): the mean end-point error between the
    video's flow and the MedianGS renders' flow over the CEMR pairs, in A5's px/frame at 256^2
    (flows measured at ``size``). A static scene seen by the estimated cameras moves as its renders
    do: zero.

    >>> round(flow_residual(np.ones((3, 8, 8, 2)), np.zeros((3, 8, 8, 2)), 128), 4)
    2.8284
    """
    if len(f_orig) == 0:
        return float("nan")
    return (
        FLOW_REFERENCE_SIZE
        / size
        * float(np.mean([endpoint_error(a, b) for a, b in zip(f_orig, f_med)]))
    )
