"""Video-evidence descriptors: context variables of a clip, read from its fair-format frames and
flow.

The paper's four groups (appendix, "descriptor definitions"): *visual motion* combines frame
differences, optical flow and a dynamic-degree cue; *texture/detail* combines sharpness, edge
density, entropy and contrast; *richness* adds colour and imaging (exposure) cues to texture;
*stability* summarises flicker and temporal smoothness. They are context, not acquisition metrics:
no arrows, no gate, never in a verdict. Each descriptor is a mean over the clip's frames (or
adjacent pairs, or triples) of a per-frame formula on grey levels in [0, 1] (ITU-R BT.601 luma) or
RGB in [0, 1]:

=================  ==========================================================================
``frame_diff``     mean |I_{t+1} - I_t| over pixels and adjacent pairs ``flow``           F_orig,
the mean apparent flow in px/frame at 256^2 (the flow stage's) ``dynamic_degree`` share of adjacent
pairs whose mean flow exceeds ``DYNAMIC_PX`` px/frame at 256^2 ``sharpness``      variance of the
3x3 Laplacian of I ``edge_density``   share of Canny edge pixels (hysteresis thresholds ``CANNY`` on
8-bit grey) ``entropy``        Shannon entropy of the 256-bin grey histogram, in bits (0 .. 8)
``contrast``       RMS contrast: the standard deviation of I ``colorfulness``   Hasler and
Suesstrunk's M: sqrt(sd(rg)^2 + sd(yb)^2) + 0.3 sqrt(mean(rg)^2 + mean(yb)^2),
                   rg = R - G, yb = (R + G) / 2 - B
``exposure``       share of pixels whose every channel lies strictly inside (0, 1) at 8 bits
``flicker``        mean |m_t - (m_{t-1} + m_{t+1}) / 2| of the frames' mean grey m (a steady fade is
0) ``interp_error``   mean |I_t - (I_{t-1} + I_{t+1}) / 2| over pixels and triples (smooth motion is
low) =================  ==========================================================================

The group scores of a panel (:func:`geot2v.report.aggregate.evidence_scores`) average each group's
descriptors' percentile ranks inside that panel; stability ranks flicker and interp_error reversed.
"""

from __future__ import annotations

import cv2
import numpy as np

#: a pair "moves" above this mean flow, px/frame at 256^2 (the smoke/paper gate's threshold is
#: 0.26-2.66)
DYNAMIC_PX = 1.0
#: Canny's hysteresis thresholds on 8-bit grey
CANNY = (100, 200)
DESCRIPTORS = (
    "frame_diff",
    "flow",
    "dynamic_degree",
    "sharpness",
    "edge_density",
    "entropy",
    "contrast",
    "colorfulness",
    "exposure",
    "flicker",
    "interp_error",
)
#: the paper's groups; a name prefixed with "-" enters its group reversed (lower is more of the
#: group)
GROUPS = {
    "motion": ("frame_diff", "flow", "dynamic_degree"),
    "texture": ("sharpness", "edge_density", "entropy", "contrast"),
    "richness": ("sharpness", "edge_density", "entropy", "contrast", "colorfulness", "exposure"),
    "stability": ("-flicker", "-interp_error"),
}


def grey(frames: np.ndarray) -> np.ndarray:
    """(T, H, W, 3) uint8 RGB -> (T, H, W) float32 luma in [0, 1] (BT.601 weights).

    >>> float(grey(np.full((1, 2, 2, 3), 255, np.uint8)).max())
    1.0
    """
    return (frames.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)) / 255.0


def entropy_bits(g8: np.ndarray) -> float:
    """Shannon entropy of an 8-bit image's 256-bin histogram, in bits.

    >>> entropy_bits(np.zeros((4, 4), np.uint8)), entropy_bits(np.array([[0, 255]], np.uint8))
    (0.0, 1.0)
    """
    p = np.bincount(g8.ravel(), minlength=256) / g8.size
    p = p[p > 0]
    return float(-(p * np.log2(p)).sum()) + 0.0


def colorfulness(rgb: np.ndarray) -> float:
    """Hasler and Suesstrunk's colourfulness M of one (H, W, 3) uint8 frame, on RGB in [0, 1].

    >>> colorfulness(np.full((2, 2, 3), 128, np.uint8))
    0.0
    >>> round(colorfulness(np.array([[[255, 0, 0]]], np.uint8)), 4)  # pure red: rg = 1, yb = 0.5
    0.3354
    """
    f = rgb.astype(np.float64) / 255.0
    rg = f[..., 0] - f[..., 1]
    yb = 0.5 * (f[..., 0] + f[..., 1]) - f[..., 2]
    return float(np.hypot(rg.std(), yb.std()) + 0.3 * np.hypot(rg.mean(), yb.mean()))


def video_evidence(frames: np.ndarray, pair_flow: np.ndarray, f_orig: float) -> dict:
    """The descriptors of a clip: ``frames`` (T, H, W, 3) uint8, ``pair_flow`` each adjacent pair's
    mean flow in px/frame at 256^2, ``f_orig`` the clip's F_orig. NaN where a clip is too short (one
    frame has no pair, two no triple)."""
    frames = np.asarray(frames)
    g = grey(frames)
    g8 = np.clip(np.round(g * 255), 0, 255).astype(np.uint8)
    nan = float("nan")
    d = {
        "frame_diff": float(np.abs(np.diff(g, axis=0)).mean()) if len(g) > 1 else nan,
        "flow": float(f_orig),
        "dynamic_degree": float((np.asarray(pair_flow) > DYNAMIC_PX).mean())
        if len(pair_flow)
        else nan,
        "sharpness": float(np.mean([cv2.Laplacian(x, cv2.CV_32F, ksize=1).var() for x in g])),
        "edge_density": float(np.mean([(cv2.Canny(x, *CANNY) > 0).mean() for x in g8])),
        "entropy": float(np.mean([entropy_bits(x) for x in g8])),
        "contrast": float(g.reshape(len(g), -1).std(1).mean()),
        "colorfulness": float(np.mean([colorfulness(x) for x in frames])),
        "exposure": float(((frames > 0) & (frames < 255)).all(-1).mean()),
    }
    if len(g) > 2:
        m = g.reshape(len(g), -1).mean(1)
        d["flicker"] = float(np.abs(m[1:-1] - 0.5 * (m[:-2] + m[2:])).mean())
        d["interp_error"] = float(np.abs(g[1:-1] - 0.5 * (g[:-2] + g[2:])).mean())
    else:
        d["flicker"] = d["interp_error"] = nan
    return d
