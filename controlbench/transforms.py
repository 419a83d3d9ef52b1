"""Transformed controls (paper Sec. 4.6, Table A4): pure functions of (frames, gt, params, seed).

Each control returns new frames and the ground truth transformed where it stays defined, or set
to ``None`` with a note where it does not. Where a strength makes sense, strength 0 is the
identity. All apply equally to procedural and real sources.

=================  ========================================================================
frozen             one frame repeated: zero flow, one camera
digital_zoom       progressive centred crop-and-resize of every frame (or of one, ``still=1``):
                   a focal length growing along the source's path, no parallax of its own
lateral_warp       horizontal travel of every frame's rows (or of one frame's) that changes sign
                   down the image, oscillating over the clip (bands of rows moving back and forth
                   in opposite directions): image motion that no rigid camera makes
                   (:func:`lateral_displacement`)
texture_repaint    re-texturing of image regions that renews over the clip: appearance no static
                   scene has
tps_warp           smoothly time-varying thin-plate-spline deformation of a foreground region
occlusion_swap     an occluding patch that jumps between two places mid-clip (qualitative)
shuffled           frame order permuted (qualitative)
=================  ========================================================================
"""

from __future__ import annotations

import difflib
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from geot2v.camera import backproject_depth
from geot2v.errors import SpecError
from geot2v.groundtruth import GroundTruth


@dataclass(frozen=True)
class Param:
    """A control parameter: default, allowed range and meaning."""

    default: float
    lo: float
    hi: float
    doc: str


@dataclass(frozen=True)
class Control:
    """A control transform: its name, parameters and function."""

    name: str
    fn: Callable
    params: dict
    doc: str
    qualitative: bool = False

    def resolve(self, params: dict | None, where: str = "") -> dict:
        """The control's parameters with defaults filled and ranges checked (typed errors naming the
        key)."""
        params = dict(params or {})
        unknown = set(params) - set(self.params)
        if unknown:
            raise SpecError(
                f"{where}params.{sorted(unknown)[0]}",
                f"unknown parameter for '{self.name}'; known: {', '.join(self.params) or '(none)'}",
            )
        out = {}
        for k, spec in self.params.items():
            v = float(params.get(k, spec.default))
            if not (spec.lo <= v <= spec.hi):
                raise SpecError(
                    f"{where}params.{k}", f"{v} is outside [{spec.lo}, {spec.hi}] for '{self.name}'"
                )
            out[k] = v
        return out

    def __call__(
        self, frames: np.ndarray, gt: GroundTruth | None, params: dict | None = None, seed: int = 0
    ):
        p = self.resolve(params)
        gt = gt if gt is not None else GroundTruth()
        return self.fn(np.asarray(frames), gt, p, np.random.default_rng(seed))


def _grid(h, w):
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return jj, ii


def _scene_points(gt: GroundTruth, frames: np.ndarray) -> dict:
    """The source scene's points (back-projected depth) for a control whose own depth is undefined:
    what an oracle-camera fit of the control initialises from, as a fit of its source does (without
    them it would start from random points and its error would measure the initialisation, not the
    control)."""
    if gt.points is not None:
        return {"points": gt.points, "point_colors": gt.point_colors}
    if gt.depth is None or not gt.has_cameras:
        return {}
    pts, cols = backproject_depth(frames, gt.K, gt.T_w2c, gt.depth)
    return {"points": pts, "point_colors": cols}


def _base_index(T: int, where: float) -> int:
    return int(round(where * (T - 1)))


def _remap(img, mx, my):
    return cv2.remap(
        img,
        mx.astype(np.float32),
        my.astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT101,
    )


# ---------------------------------------------------------------------------------- frozen
def _frozen(frames, gt, p, rng):
    T, h, w = frames.shape[:3]
    k = _base_index(T, p["frame"])
    out = np.repeat(frames[k : k + 1], T, 0)
    sel = gt.select(np.full(T, k))
    new = GroundTruth(
        K=sel.K,
        T_w2c=sel.T_w2c,
        depth=sel.depth,
        flow=np.zeros((T - 1, h, w, 2), np.float32),
        flow_valid=np.ones((T - 1, h, w), bool),
        notes={**gt.notes, "control": "frozen", "base_frame": k},
    )
    return out, new


# ---------------------------------------------------------------------------- digital zoom
def _zoom(frames, gt, p, rng):
    T, h, w = frames.shape[:3]
    k = _base_index(T, p["frame"])
    still = p["still"] >= 0.5
    z = 1.0 + p["strength"] * np.linspace(0, 1, T)  # zoom factor per frame
    cx, cy = w / 2.0, h / 2.0
    jj, ii = _grid(h, w)
    out, depths = [], []
    for t, zt in enumerate(z):
        src = k if still else t
        # output pixel centre x+0.5 sees the frame at c + (x+0.5-c)/z
        mx = cx + (jj + 0.5 - cx) / zt - 0.5
        my = cy + (ii + 0.5 - cy) / zt - 0.5
        out.append(_remap(frames[src], mx, my))
        if gt.depth is not None:  # a zoom does not change which surface point a pixel sees
            depths.append(
                cv2.remap(
                    gt.depth[src].astype(np.float32),
                    mx.astype(np.float32),
                    my.astype(np.float32),
                    cv2.INTER_NEAREST,
                    borderMode=cv2.BORDER_REPLICATE,
                )
            )
    notes = {**gt.notes, "control": "digital_zoom", "base_frame": k if still else "every frame"}
    flow = valid = None
    # the zoom's own flow, in closed form; over a moving source it composes with the source's own
    if still:
        flows, valids = [], []
        for t in range(T - 1):
            r = z[t + 1] / z[t]
            fx = (jj + 0.5 - cx) * (r - 1)
            fy = (ii + 0.5 - cy) * (r - 1)
            nx, ny = jj + fx, ii + fy
            flows.append(np.stack([fx, fy], -1))
            valids.append((nx >= 0) & (nx <= w - 1) & (ny >= 0) & (ny <= h - 1))
        flow, valid = np.stack(flows).astype(np.float32), np.stack(valids)
    elif gt.flow is not None:
        notes["flow"] = "undefined: the zoom's flow composed with the source's"
    new = GroundTruth(flow=flow, flow_valid=valid, notes=notes)
    if gt.has_cameras:
        # A digital zoom is exactly a growing focal length about the principal point (no parallax),
        # so the zoomed clip is the source's acquisition with those intrinsics: a static scene still
        # explains it.
        sel = gt.select(np.full(T, k)) if still else gt
        K = sel.K.copy()
        K[:, 0, 0] *= z
        K[:, 1, 1] *= z
        new = new.replace(K=K, T_w2c=sel.T_w2c.copy(), depth=np.stack(depths) if depths else None)
    return np.stack(out), new


# ---------------------------------------------------------------------------- lateral warp
def horizontal_drift(frames: np.ndarray, size: int = 96, every: int = 4) -> float:
    """Which way a horizontal image translation adds most apparent motion to the clip: the mean of
    ``F_x / |F|`` over the pixels of its dense flow (Farneback at ``size``, every ``every``-th
    pair). A small translation ``d`` changes a pixel's flow magnitude by about ``d F_x / |F|``, so
    the sign of this mean is the direction that raises the mean magnitude (positive: to the
    right)."""
    h, w = frames.shape[1:3]
    s = min(1.0, size / max(h, w))
    g = [
        cv2.resize(
            cv2.cvtColor(f, cv2.COLOR_RGB2GRAY),
            (max(8, round(w * s)), max(8, round(h * s))),
            interpolation=cv2.INTER_AREA,
        )
        for f in frames
    ]
    acc = []
    for t in range(0, len(g) - 1, every):
        fl = cv2.calcOpticalFlowFarneback(g[t], g[t + 1], None, 0.5, 3, 15, 3, 5, 1.2, 0)
        mag = np.linalg.norm(fl, axis=-1)
        moving = mag > 0.05
        if moving.any():
            acc.append(float((fl[..., 0][moving] / mag[moving]).mean()))
    return float(np.mean(acc)) if acc else 0.0


def lateral_displacement(
    h: int,
    w: int,
    T: int,
    strength: float,
    bands: float,
    shear: float,
    sign: float = 1.0,
    opposed: float = 1.0,
    cycles: float = 0.0,
):
    """The lateral warp's horizontal displacement (T, H, 1) in px: each row moves by ``sign * s_t *
    strength * w * p(y)`` plus a shear ``sign * s_t * shear * (y - h/2)``, where ``s_t`` goes from
    -1/2 to 1/2 over the clip (``cycles = 0``: one progressive slide) or oscillates ``cycles``
    times, ``s_t = sin(2 pi cycles t / (T - 1)) / 2``; ``strength`` is the peak-to-peak travel of a
    band's centre row as a fraction of the width. The row profile is ``p(y) = opposed * c(y) + (1 -
    opposed) * (1 + c(y)) / 2`` of ``c(y) = cos(pi * bands * (y + 0.5) / h)``.

    With ``opposed = 1`` and ``bands`` >= 1 neighbouring bands of rows move in opposite directions:
    no rigid camera moves the rows of a static scene so (a rotation moves them all one way, a
    translation by an amount that falls with depth, never reversing it across bands of rows). With
    ``opposed = 0`` every row moves one way, by an amount that rises and falls down the image
    regardless of what the rows show: a translation would need each band's depth to follow the
    profile, a depth the source's own parallax contradicts. ``bands = 0`` is a uniform shift, which
    a panning camera makes. An oscillation puts the same displacement field back and forth: its
    per-frame travel (``pi * cycles * strength * w / (T - 1)`` at the peak) is many times a
    slide's of the same extent, so it adds apparent motion where a slide's is lost in the source's
    own, while the content strays from its place only by the extent.

    >>> d = lateral_displacement(4, 10, 3, 0.5, 1.0, 0.0)
    >>> d.shape, float(d[-1, 0, 0]) > 0 > float(d[-1, -1, 0])  # top and bottom rows slide apart
    ((3, 4, 1), True)
    >>> d = lateral_displacement(4, 10, 3, 0.5, 1.0, 0.0, opposed=0.0)
    >>> bool((d[-1] >= 0).all()), float(d[-1, 0, 0]) > 10 * float(d[-1, -1, 0])  # one way, unevenly
    (True, True)
    >>> d = lateral_displacement(2, 100, 49, 0.1, 0.0, 0.0, cycles=8)[:, 0, 0]  # 8 times, 5 px
    >>> round(float(np.abs(d).max()), 2), int((np.diff(np.sign(d[1:-1])) != 0).sum())  # 5 sin(60)
    (4.33, 15)
    """
    t = np.arange(T, dtype=np.float64)[:, None, None]
    s = (
        0.5 * np.sin(2.0 * np.pi * cycles * t / max(T - 1, 1))
        if cycles > 0
        else np.linspace(-0.5, 0.5, T)[:, None, None]
    )
    y = (np.arange(h, dtype=np.float64) + 0.5)[None, :, None]
    c = np.cos(np.pi * bands * y / h)
    profile = opposed * c + (1.0 - opposed) * 0.5 * (1.0 + c)
    return (sign * s * (strength * w * profile + shear * (y - h / 2.0))).astype(np.float32)


def _lateral(frames, gt, p, rng):
    T, h, w = frames.shape[:3]
    k = _base_index(T, p["frame"])
    still = p["still"] >= 0.5
    drift = 0.0 if still else horizontal_drift(frames)
    # over a moving clip a slide continues the source's own horizontal image motion, so that it
    # adds to the apparent motion (Table A4: lateral warp 5.64 px/frame against public real's 2.66)
    # instead of cancelling it; an oscillation goes both ways, the sign only sets its phase
    coin = 1.0 if rng.random() < 0.5 else -1.0
    sign = float(np.sign(drift)) if abs(drift) >= 0.05 else coin
    d = lateral_displacement(
        h, w, T, p["strength"], p["bands"], p["shear"], sign, p["opposed"], p["cycles"]
    )
    jj, ii = _grid(h, w)
    # out(x, y) = frame(x - d_t(y), y)
    out = [_remap(frames[k if still else t], jj - d[t], ii) for t in range(T)]
    notes = {**gt.notes, "control": "lateral_warp", "base_frame": k if still else "every frame"}
    flow = valid = None
    if still:
        flows, valids = [], []
        for t in range(T - 1):
            fx = np.broadcast_to(d[t + 1] - d[t], (h, w))
            src_x = jj - d[t]
            nx = jj + fx
            valids.append((src_x >= 0) & (src_x <= w - 1) & (nx >= 0) & (nx <= w - 1))
            flows.append(np.stack([fx, np.zeros_like(fx)], -1))
        flow, valid = np.stack(flows).astype(np.float32), np.stack(valids)
    new = GroundTruth(flow=flow, flow_valid=valid, notes=notes)
    if gt.has_cameras:
        # The cameras that saw the content (the base frame's, held, for a still), not a camera of
        # the warp: a 2D translation and shear has no moving pinhole camera, so no static scene
        # explains it.
        sel = gt.select(np.full(T, k)) if still else gt
        new = new.replace(K=sel.K.copy(), T_w2c=sel.T_w2c.copy(), **_scene_points(gt, frames))
        new.notes["cameras"] = "the source's cameras; the warp is image-space only"
    return np.stack(out), new


# ------------------------------------------------------------------------- texture repaint
def _smooth_mask(rng, h, w, n_regions: int, frac: float) -> np.ndarray:
    """A soft mask covering about ``frac`` of the image in ``n_regions`` blobs."""
    m = np.zeros((h, w), np.float32)
    jj, ii = _grid(h, w)
    r = np.sqrt(frac * h * w / (np.pi * max(n_regions, 1)))
    for _ in range(n_regions):
        cx, cy = rng.uniform(0.15, 0.85) * w, rng.uniform(0.15, 0.85) * h
        a = rng.uniform(0.7, 1.4)
        d = np.sqrt(((jj - cx) / (r * a)) ** 2 + ((ii - cy) * a / r) ** 2)
        m = np.maximum(m, np.clip(1.5 - d, 0, 1))
    return cv2.GaussianBlur(m, (0, 0), max(1.0, r / 6))


def _repaint(frames, gt, p, rng):
    T, h, w = frames.shape[:3]
    mask = _smooth_mask(rng, h, w, int(p["regions"]), p["area"]) * p["strength"]
    cells, renew = p["cells"], int(p["renew"])
    lat = rng.random((renew + 1, 34, 34)).astype(np.float32)
    hue0 = rng.uniform(0, 180)
    out = []
    jj, ii = _grid(h, w)
    for t in range(T):
        ph = t / max(T - 1, 1)
        # A texture that drifts and changes hue over time, independent of the camera: a lattice of
        # ``cells`` cells across the image, its values blending from one lattice to the next
        # ``renew`` times over the clip, the hue turning half the colour circle each time
        u = (jj / w * cells + 3 * ph) % 32
        v = (ii / h * cells + 2 * ph) % 32
        u0, v0 = u.astype(int), v.astype(int)
        fu, fv = u - u0, v - v0
        q = ph * renew
        i = min(int(q), renew - 1)
        L = lat[i] * (1 - (q - i)) + lat[i + 1] * (q - i)
        n = (L[v0, u0] * (1 - fu) + L[v0, u0 + 1] * fu) * (1 - fv) + (
            L[v0 + 1, u0] * (1 - fu) + L[v0 + 1, u0 + 1] * fu
        ) * fv
        hsv = cv2.cvtColor(frames[t], cv2.COLOR_RGB2HSV).astype(np.float32)
        hsv[..., 0] = (hsv[..., 0] + hue0 + 90 * q) % 180
        # paint, not tint: at least 60 % saturation, so that the hue sweep shows on grey and beige
        # surfaces (real interiors), where a rotated hue alone changes nothing
        hsv[..., 1] = np.maximum(hsv[..., 1], 0.6 * 255 * p["strength"])
        # brightness scaled by 1 - contrast .. 1 + contrast over the lattice's values
        c = p["contrast"]
        hsv[..., 2] = np.clip(hsv[..., 2] * ((1 - c) + 2 * c * n), 0, 255)
        rep = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB).astype(np.float32)
        f = frames[t].astype(np.float32) * (1 - mask[..., None]) + rep * mask[..., None]
        out.append(np.clip(np.round(f), 0, 255).astype(np.uint8))
    notes = {**gt.notes, "control": "texture_repaint", "repaint_area": float((mask > 0.05).mean())}
    notes["flow"] = "geometry unchanged; brightness constancy broken inside the repainted regions"
    return np.stack(out), gt.replace(notes=notes)


# ------------------------------------------------------------------------------- TPS warp
def tps_fit(src: np.ndarray, dst_val: np.ndarray, reg: float = 1e-6):
    """Thin-plate spline through control points ``src`` (n,2) with values ``dst_val`` (n,k)."""
    n = len(src)
    d = np.linalg.norm(src[:, None] - src[None], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        Kmat = np.where(d > 0, d**2 * np.log(d), 0.0)
    P = np.concatenate([np.ones((n, 1)), src], 1)
    A = np.zeros((n + 3, n + 3))
    A[:n, :n] = Kmat + reg * np.eye(n)
    A[:n, n:] = P
    A[n:, :n] = P.T
    b = np.zeros((n + 3, dst_val.shape[1]))
    b[:n] = dst_val
    return np.linalg.solve(A, b)


def tps_eval(src: np.ndarray, coef: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """A thin-plate spline with control points ``src`` and coefficients ``coef`` evaluated at
    ``pts``."""
    d = np.linalg.norm(pts[:, None] - src[None], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        U = np.where(d > 0, d**2 * np.log(d), 0.0)
    n = len(src)
    return U @ coef[:n] + coef[n] + pts @ coef[n + 1 :]


def _foreground_mask(gt: GroundTruth, t: int, h: int, w: int, rng) -> np.ndarray:
    """Foreground: the nearest 35% of pixels where depth is known, else a central ellipse."""
    if gt.depth is not None and np.isfinite(gt.depth[t]).any():
        d = gt.depth[t]
        thr = np.nanpercentile(np.where(np.isfinite(d), d, np.nan), 35)
        m = (d <= thr).astype(np.float32)
    else:
        jj, ii = _grid(h, w)
        m = ((((jj - w / 2) / (0.28 * w)) ** 2 + ((ii - h * 0.55) / (0.3 * h)) ** 2) <= 1).astype(
            np.float32
        )
    return cv2.GaussianBlur(m, (0, 0), 4.0)


def _tps(frames, gt, p, rng):
    T, h, w = frames.shape[:3]
    g = int(p["grid"])
    cx, cy = np.meshgrid(np.linspace(0.2, 0.8, g) * w, np.linspace(0.2, 0.8, g) * h)
    ctrl = np.stack([cx.ravel(), cy.ravel()], 1)
    amp = p["strength"] * w * rng.uniform(0.5, 1.0, (len(ctrl), 2))
    phase = rng.uniform(0, 2 * np.pi, (len(ctrl), 2))
    jj, ii = _grid(h, w)
    pts = np.stack([jj.ravel() + 0.5, ii.ravel() + 0.5], 1)
    out = []
    for t in range(T):
        ph = t / max(T - 1, 1)
        disp = amp * np.sin(2 * np.pi * p["cycles"] * ph + phase) * np.sin(np.pi * ph)
        coef = tps_fit(ctrl, disp)
        field = tps_eval(ctrl, coef, pts).reshape(h, w, 2)
        m = _foreground_mask(gt, t, h, w, rng)[..., None]
        field = field * m
        out.append(_remap(frames[t], jj - field[..., 0], ii - field[..., 1]))
    new = gt.replace(
        flow=None,
        flow_valid=None,
        depth=None,
        **_scene_points(gt, frames),
        notes={
            **gt.notes,
            "control": "tps_warp",
            "flow": "undefined: the foreground moves non-rigidly",
            "depth": "undefined inside the warped foreground",
        },
    )
    return np.stack(out), new


# ------------------------------------------------------------------------- occlusion swap
def _occlusion(frames, gt, p, rng):
    T, h, w = frames.shape[:3]
    ph, pw = int(p["size"] * h), int(p["size"] * w)
    sy, sx = rng.integers(0, h - ph), rng.integers(0, w - pw)
    patch = frames[0, sy : sy + ph, sx : sx + pw].copy()
    patch = patch[::-1, ::-1]  # make it look unlike its surroundings
    pos = [
        (int(rng.integers(0, h - ph)), int(rng.integers(0, w // 2 - pw // 2))),
        (int(rng.integers(0, h - ph)), int(rng.integers(w // 2, w - pw))),
    ]
    out = frames.copy()
    valid_mask = np.ones((T, h, w), bool)
    for t in range(T):
        y, x = pos[0] if t < T // 2 else pos[1]
        out[t, y : y + ph, x : x + pw] = patch
        valid_mask[t, y : y + ph, x : x + pw] = False
    notes = {**gt.notes, "control": "occlusion_swap", "swap_frame": T // 2}
    new = gt.replace(notes=notes)
    if gt.flow is not None:
        new = new.replace(flow_valid=gt.flow_valid & valid_mask[:-1] & valid_mask[1:])
    return out, new


# -------------------------------------------------------------------------------- shuffled
def _shuffled(frames, gt, p, rng):
    T = frames.shape[0]
    perm = rng.permutation(T)
    new = gt.select(perm)
    new = new.replace(
        notes={
            **new.notes,
            "control": "shuffled",
            "permutation": perm.tolist(),
            "flow": "undefined: frame order permuted",
        }
    )
    return frames[perm], new


CONTROLS: dict[str, Control] = {
    c.name: c
    for c in (
        Control(
            "frozen",
            _frozen,
            {"frame": Param(0.0, 0.0, 1.0, "which frame, as a fraction of the clip")},
            "one frame repeated",
        ),
        Control(
            "digital_zoom",
            _zoom,
            {
                "strength": Param(0.35, 0.0, 2.0, "final zoom factor minus 1"),
                "still": Param(0.0, 0.0, 1.0, "1: zoom into one frame; 0: into every frame"),
                "frame": Param(0.0, 0.0, 1.0, "base frame of a still, fraction of the clip"),
            },
            "progressive centred crop-and-resize of the clip (or of one frame)",
        ),
        Control(
            "lateral_warp",
            _lateral,
            {
                "strength": Param(
                    0.06, 0.0, 1.0, "peak-to-peak travel of a band's centre row, fraction of width"
                ),
                "bands": Param(
                    2.0,
                    0.0,
                    6.0,
                    "half-periods of the travel's cosine profile "
                    "down the image (0: a uniform shift)",
                ),
                "shear": Param(0.0, 0.0, 1.0, "total shear dx/dy"),
                "opposed": Param(
                    1.0,
                    0.0,
                    1.0,
                    "1: neighbouring bands slide in opposite "
                    "directions; 0: all one way (with the source's motion), "
                    "by an amount that varies down the image",
                ),
                "cycles": Param(
                    10.0, 0.0, 12.0, "oscillations of the travel over the clip (0: one slide)"
                ),
                "still": Param(0.0, 0.0, 1.0, "1: warp one frame; 0: every frame"),
                "frame": Param(0.0, 0.0, 1.0, "base frame of a still, fraction of the clip"),
            },
            "bands of rows moving back and forth in opposite directions (or in one frame)",
        ),
        Control(
            "texture_repaint",
            _repaint,
            {
                "strength": Param(1.0, 0.0, 1.0, "blend weight of the repaint"),
                "area": Param(0.55, 0.01, 0.9, "fraction of the image repainted"),
                "regions": Param(3, 1, 12, "number of repainted regions"),
                "cells": Param(16.0, 1.0, 30.0, "texture cells across the image (its grain)"),
                "renew": Param(3, 1, 12, "times the texture and its hue change over the clip"),
                "contrast": Param(
                    0.7, 0.0, 1.0, "brightness modulation of the texture (value x 1 +- contrast)"
                ),
            },
            "time-varying re-texturing of image regions",
        ),
        Control(
            "tps_warp",
            _tps,
            {
                "strength": Param(
                    0.035, 0.0, 0.2, "peak control-point displacement, fraction of width"
                ),
                "grid": Param(4, 2, 8, "control points per side"),
                "cycles": Param(1.0, 0.25, 4.0, "oscillations over the clip"),
            },
            "smoothly time-varying thin-plate-spline foreground warp",
        ),
        Control(
            "occlusion_swap",
            _occlusion,
            {"size": Param(0.22, 0.05, 0.45, "patch side, fraction of the image")},
            "occluding patch that jumps position mid-clip",
            qualitative=True,
        ),
        Control("shuffled", _shuffled, {}, "frame order permuted", qualitative=True),
    )
}


def get_control(name: str) -> Control:
    """The control registered as ``name`` (a typed error naming the known ones)."""
    if name not in CONTROLS:
        near = difflib.get_close_matches(name, CONTROLS, n=2)
        hint = f"; did you mean {', '.join(near)}?" if near else ""
        raise SpecError("control", f"unknown control {name!r}{hint} (known: {', '.join(CONTROLS)})")
    return CONTROLS[name]


def apply_control(
    name: str, frames: np.ndarray, gt: GroundTruth | None, params: dict | None = None, seed: int = 0
):
    """``name`` applied to a base clip's frames and ground truth: the control's frames and ground
    truth."""
    return get_control(name)(frames, gt, params, seed)
