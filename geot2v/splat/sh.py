"""Real spherical harmonics up to degree 3 (the basis used by 3D Gaussian Splatting).

``eval_sh(deg, coeffs (N, K, 3), dirs (N, 3))`` with K = (deg + 1)^2 returns (N, 3); the render
colour is ``clamp(eval + 0.5, min=0)``. The constants are the standard real-SH normalisations.
"""

from __future__ import annotations

import math

import torch

C0 = 0.5 * math.sqrt(1 / math.pi)
C1 = math.sqrt(3 / (4 * math.pi))
C2 = (
    0.5 * math.sqrt(15 / math.pi),
    -0.5 * math.sqrt(15 / math.pi),
    0.25 * math.sqrt(5 / math.pi),
    -0.5 * math.sqrt(15 / math.pi),
    0.25 * math.sqrt(15 / math.pi),
)
C3 = (
    -0.25 * math.sqrt(35 / (2 * math.pi)),
    0.5 * math.sqrt(105 / math.pi),
    -0.25 * math.sqrt(21 / (2 * math.pi)),
    0.25 * math.sqrt(7 / math.pi),
    -0.25 * math.sqrt(21 / (2 * math.pi)),
    0.25 * math.sqrt(105 / math.pi),
    -0.25 * math.sqrt(35 / (2 * math.pi)),
)


def rgb_to_sh0(rgb: torch.Tensor) -> torch.Tensor:
    """The degree-0 SH coefficient of an RGB colour."""
    return (rgb - 0.5) / C0


def eval_sh(deg: int, sh: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Colours of SH coefficients ``sh`` of degree ``deg`` in directions ``dirs`` (the 3DGS
    basis)."""
    out = C0 * sh[:, 0]
    if deg < 1:
        return out
    x, y, z = dirs[:, 0:1], dirs[:, 1:2], dirs[:, 2:3]
    out = out - C1 * y * sh[:, 1] + C1 * z * sh[:, 2] - C1 * x * sh[:, 3]
    if deg < 2:
        return out
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    out = (
        out
        + C2[0] * xy * sh[:, 4]
        + C2[1] * yz * sh[:, 5]
        + C2[2] * (2 * zz - xx - yy) * sh[:, 6]
        + C2[3] * xz * sh[:, 7]
        + C2[4] * (xx - yy) * sh[:, 8]
    )
    if deg < 3:
        return out
    return (
        out
        + C3[0] * y * (3 * xx - yy) * sh[:, 9]
        + C3[1] * xy * z * sh[:, 10]
        + C3[2] * y * (4 * zz - xx - yy) * sh[:, 11]
        + C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[:, 12]
        + C3[4] * x * (4 * zz - xx - yy) * sh[:, 13]
        + C3[5] * z * (xx - yy) * sh[:, 14]
        + C3[6] * x * (xx - 3 * yy) * sh[:, 15]
    )
