"""Trajectory descriptors and the active-evidence gate (prompt families and A8:
:mod:`geot2v.families`).

Pure functions (arrays in, numbers out). Settings are Table A5 and "Trajectory descriptor
details" of the paper:

* centre the camera centres by their mean; scale ``s = max(P95 radius, max per-axis range, eps)``;
* Savitzky-Golay smoothing per coordinate, the largest odd window <= 11 and >= 3 that the length
  allows, polynomial order ``min(3, window - 1)``, ``mode='interp'``;
* resample the smoothed curve at 10 equally spaced arc-length points; the cumulative tangent turn
  ``Theta_s`` is the sum of the 8 angles between the 9 consecutive chords, in degrees. For an arc
  whose tangent turns by phi, this is ``8/9 * phi`` (a full circle gives 320 deg): the 10-point
  discretisation is part of the definition, and the 360 deg gate threshold is applied to it;
* smoothed path length per step ``l_s / (T-1)``, jitter ``rho_j = l_raw / (l_s + eps)``,
  horizontal-FOV range from ``K_t``.

Invariance: ``Theta_s`` and ``rho_j`` are invariant to any similarity transform of the cameras.
``l_s / (T-1)`` is invariant to translation and uniform scale, but A5's scale uses the per-axis
range, which depends on the orientation of the world axes, so under a rotation it can change by
up to a factor sqrt(3) (kept as the paper defines it; see tests/properties).

Missing, degenerate or non-finite trajectories are a *failed camera-diagnostic case*: the
descriptor record says so (``ok=False`` and ``reason``) and carries NaN, never a number.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from scipy.signal import savgol_filter

from geot2v.config import RESULT
from geot2v.geometry import camera_centers, hfov_deg
from geot2v.records import GateResult, Trajectory

EPS = 1e-8
N_ARC = 10  # A5: 10 arc-length samples
SG_MAX_WINDOW = 11  # A5: largest odd window up to 11 frames
SG_MIN_WINDOW = 3  # A5: at least 3 frames
FLOW_THRESHOLD = 0.2604628  # A5: px/frame at 256^2 (metrics.flow.FLOW_REFERENCE_SIZE)
TURN_THRESHOLD = 360.0  # A5: degrees


def sg_window(n: int) -> int:
    """Largest odd window <= 11 and >= 3 that ``n`` samples allow; 0 when none does.

    >>> [sg_window(n) for n in (2, 3, 4, 10, 11, 49)]
    [0, 3, 3, 9, 11, 11]
    """
    w = min(SG_MAX_WINDOW, n if n % 2 else n - 1)
    return w if w >= SG_MIN_WINDOW else 0


def sg_order(window: int) -> int:
    """The Savitzky-Golay polynomial order for a window (A5: at most 3)."""
    return min(3, window - 1)


def normalize_centers(c: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre by the mean and divide by ``s = max(P95 radius, max axis range, eps)``."""
    m = c - c.mean(0)
    s = max(
        float(np.percentile(np.linalg.norm(m, axis=1), 95)), float(np.ptp(c, axis=0).max()), EPS
    )
    return m / s, s


def smooth(c: np.ndarray) -> np.ndarray:
    """Camera centres smoothed with A5's Savitzky-Golay filter."""
    w = sg_window(len(c))
    return savgol_filter(c, w, sg_order(w), axis=0, mode="interp")


def path_length(c: np.ndarray) -> float:
    """Length of a polyline of points (N,3)."""
    return float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum())


def arc_resample(c: np.ndarray, n: int = N_ARC) -> np.ndarray:
    """``n`` points equally spaced in arc length along the polyline ``c`` (endpoints included)."""
    seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.linspace(0, s[-1], n)
    return np.stack([np.interp(q, s, c[:, k]) for k in range(c.shape[1])], 1)


def cumulative_turn_deg(points: np.ndarray) -> float:
    """Sum of angles (degrees) between consecutive chords of a polyline; NaN if a chord is empty.

    >>> round(cumulative_turn_deg(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]])), 6)
    0.0
    >>> round(cumulative_turn_deg(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0.0]])), 6)
    90.0
    """
    d = np.diff(points, axis=0)
    n = np.linalg.norm(d, axis=1)
    if np.any(n < EPS * max(1.0, n.max(initial=0))):
        return float("nan")
    u = d / n[:, None]
    # atan2(|u x v|, u . v), not arccos(u . v): arccos is ill-conditioned near 1 and turns every
    # straight joint into ~1e-8 rad of rounding noise (found by the similarity-invariance property)
    cross = np.linalg.norm(np.cross(u[:-1], u[1:]), axis=1)
    dot = np.einsum("ij,ij->i", u[1:], u[:-1])
    return float(np.degrees(np.arctan2(cross, dot)).sum())


def failed(reason: str, **kw) -> Trajectory:
    """A trajectory without descriptors, saying why."""
    return Trajectory(ok=False, reason=reason, **kw)


def trajectory_descriptors(
    T_w2c: np.ndarray, K: np.ndarray | None = None, width: int = 256
) -> Trajectory:
    """A5 descriptors of a camera path given as (T,3,4) world-to-camera matrices."""
    T_w2c = np.asarray(T_w2c, np.float64)
    if T_w2c.ndim != 3 or T_w2c.shape[1:] not in ((3, 4), (4, 4)):
        return failed(f"poses have shape {T_w2c.shape}, expected (T, 3, 4)")
    if not np.isfinite(T_w2c).all():
        return failed(
            f"{int((~np.isfinite(T_w2c)).any((1, 2)).sum())} pose(s) missing or non-finite"
        )
    n = len(T_w2c)
    w = sg_window(n)
    if w == 0:
        return failed(f"{n} camera(s): at least {SG_MIN_WINDOW} are needed")
    hf = hfov_deg(np.asarray(K), width) if K is not None else np.full(n, np.nan)
    c = camera_centers(T_w2c[:, :3])
    cn, s = normalize_centers(c)
    if s <= EPS:
        return failed(
            "degenerate trajectory: all camera centres coincide", hfov_deg=hf.tolist(), scale=s
        )
    cs = smooth(cn)
    ls, lr = path_length(cs), path_length(cn)
    if ls <= EPS:
        return failed(
            "degenerate trajectory: zero smoothed path length", hfov_deg=hf.tolist(), scale=s
        )
    arc = arc_resample(cs)
    turn = cumulative_turn_deg(arc)
    if not np.isfinite(turn):
        return failed(
            "degenerate trajectory: repeated arc-length samples", hfov_deg=hf.tolist(), scale=s
        )
    return Trajectory(
        ok=True,
        turn_deg=turn,
        path_per_step=ls / (n - 1),
        jitter=lr / (ls + EPS),
        hfov_range_deg=float(np.ptp(hf)) if np.isfinite(hf).all() else float("nan"),
        scale=s,
        sg_window=w,
        sg_order=sg_order(w),
        centers_norm=cn.tolist(),
        centers_smooth=cs.tolist(),
        arc_points=arc.tolist(),
        hfov_deg=hf.tolist(),
    )


# --------------------------------------------------------------------------- active gate
@dataclass(frozen=True)
class GateConfig:
    """The active-evidence gate's thresholds (Table A5)."""

    flow_threshold: float = FLOW_THRESHOLD  # A5
    turn_threshold: float = TURN_THRESHOLD  # A5

    HASHED: ClassVar[dict] = {"flow_threshold": RESULT, "turn_threshold": RESULT}  # geot2v.config


def active_gate(mean_flow: float, traj: Trajectory, cfg: GateConfig = GateConfig()) -> GateResult:
    """A5: active <=> F_orig >= 0.2604628 px/frame AND Theta_s <= 360 deg.

    A failed trajectory fails the gate as a failed camera-diagnostic case; a NaN flow fails the
    flow condition. Every failed condition is named in ``reasons``.
    """
    reasons = []
    flow_ok = bool(np.isfinite(mean_flow) and mean_flow >= cfg.flow_threshold)
    if not flow_ok:
        reasons.append(f"apparent flow {mean_flow:.4g} < {cfg.flow_threshold} px/frame")
    camera_ok = traj.ok
    turn_ok = bool(traj.ok and traj.turn_deg <= cfg.turn_threshold)
    if not camera_ok:
        reasons.append(f"failed camera diagnostic: {traj.reason}")
    elif not turn_ok:
        reasons.append(f"cumulative turn {traj.turn_deg:.1f} > {cfg.turn_threshold} deg")
    return GateResult(flow_ok and turn_ok, flow_ok, turn_ok, camera_ok, tuple(reasons))
