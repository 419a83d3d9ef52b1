"""Gaussian scene parameters and their initialisation from a camera backend's points.

Stored (raw) parameters, as in 3DGS: means (N,3); quaternions (N,4) w-first; log-scales (N,3);
opacity logits (N,); SH coefficients ``sh0`` (N,1,3) and ``shN`` (N,15,3) for degree 3.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from geot2v.geometry import camera_centers
from geot2v.splat.sh import rgb_to_sh0

PARAM_NAMES = ("means", "quats", "scales", "opacities", "sh0", "shN")


def inverse_sigmoid(x):
    """logit(x), clamped away from 0 and 1."""
    return torch.log(x / (1 - x))


def knn_mean_dist2(points: torch.Tensor, k: int = 3, chunk: int = 4096) -> torch.Tensor:
    """Mean squared distance to the k nearest other points (exact, chunked)."""
    out = []
    for i in range(0, len(points), chunk):
        d = torch.cdist(points[i : i + chunk], points)
        d2 = torch.topk(d, min(k + 1, len(points)), largest=False).values[:, 1:] ** 2
        out.append(d2.mean(1))
    return torch.cat(out)


def init_gaussians(
    points: np.ndarray,
    colors: np.ndarray,
    sh_degree: int = 3,
    init_opacity: float = 0.1,
    device="cpu",
) -> dict[str, torch.nn.Parameter]:
    """3DGS initialisation: isotropic scales from the 3-NN distance, identity rotations,
    opacity 0.1, DC colour from the point colours, higher SH bands zero."""
    pts = torch.as_tensor(np.asarray(points), dtype=torch.float32, device=device)
    rgb = torch.as_tensor(np.asarray(colors), dtype=torch.float32, device=device) / 255.0
    n = len(pts)
    d2 = knn_mean_dist2(pts).clamp_min(1e-7)
    scales = torch.log(torch.sqrt(d2))[:, None].repeat(1, 3)
    quats = torch.zeros(n, 4, device=device)
    quats[:, 0] = 1
    k = (sh_degree + 1) ** 2
    return {
        "means": torch.nn.Parameter(pts.clone()),
        "quats": torch.nn.Parameter(quats),
        "scales": torch.nn.Parameter(scales),
        "opacities": torch.nn.Parameter(
            inverse_sigmoid(torch.full((n,), init_opacity, device=device))
        ),
        "sh0": torch.nn.Parameter(rgb_to_sh0(rgb)[:, None, :].contiguous()),
        "shN": torch.nn.Parameter(torch.zeros(n, k - 1, 3, device=device)),
    }


def random_points_in_frusta(
    K: np.ndarray, T_w2c: np.ndarray, n: int, near: float, far: float, size: int, seed: int = 0
):
    """Points uniformly in the camera frusta (used only to supplement a too-sparse init)."""
    rng = np.random.default_rng(seed)
    t = rng.integers(0, len(K), n)
    uv = rng.uniform(0, size, (n, 2))
    z = near * (far / near) ** rng.random(n)
    x = (uv[:, 0] - K[t, 0, 2]) / K[t, 0, 0] * z
    y = (uv[:, 1] - K[t, 1, 2]) / K[t, 1, 1] * z
    Xc = np.stack([x, y, z], 1)
    R, tt = T_w2c[t, :3, :3], T_w2c[t, :3, 3]
    Xw = np.einsum("nji,nj->ni", R, Xc - tt)
    return Xw.astype(np.float32), rng.integers(60, 200, (n, 3)).astype(np.uint8)


def scene_extent(T_w2c: np.ndarray, points: np.ndarray | None = None) -> float:
    """3DGS's camera extent: 1.1 x the largest distance of a camera centre from their mean.

    When the cameras (nearly) coincide (frozen, zoom), that is no scale at all; the extent then
    falls back to the median distance of the points from the cameras, or 1.0 without points.
    """
    c = camera_centers(T_w2c[:, :3])
    if not len(c):
        return 1.0
    e = 1.1 * float(np.linalg.norm(c - c.mean(0), axis=1).max())
    if points is not None and len(points):
        pd = float(np.median(np.linalg.norm(np.asarray(points) - c.mean(0), axis=1)))
        if e < 1e-3 * pd:
            return pd
    return e if e > 1e-9 else 1.0


def sigma(x):
    """The sigmoid (opacity activation)."""
    return torch.sigmoid(x)


LOG_EPS = math.log(1e-8)
