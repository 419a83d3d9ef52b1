"""Gaussians as a standard 3DGS PLY (binary little-endian; x y z, normals, f_dc_*, f_rest_*,
opacity, scale_* (log), rot_* (w x y z)). The MedianGS static proxy is what is written."""

from __future__ import annotations

import numpy as np
import torch

from geot2v.io.atomic import atomic_path


def write_ply(path, params: dict, geometry: dict) -> None:
    """Gaussians as a 3DGS PLY: colours (``sh0``, ``shN``) and ``opacities`` from a fit's
    ``params``, the geometry (``means``, ``quats``, ``scales``) from ``geometry``, e.g. its MedianGS
    collapse (``splat.static.collapse(fit, "median")``)."""
    g, p = geometry, params
    n = len(p["means"])
    q = g["quats"] / g["quats"].norm(dim=-1, keepdim=True).clamp_min(1e-12)
    cols = {
        "x": g["means"][:, 0],
        "y": g["means"][:, 1],
        "z": g["means"][:, 2],
        "nx": torch.zeros(n),
        "ny": torch.zeros(n),
        "nz": torch.zeros(n),
    }
    dc = p["sh0"][:, 0]
    for i in range(3):
        cols[f"f_dc_{i}"] = dc[:, i]
    rest = p["shN"].transpose(1, 2).reshape(n, -1)  # channel-major, as 3DGS stores it
    for i in range(rest.shape[1]):
        cols[f"f_rest_{i}"] = rest[:, i]
    cols["opacity"] = p["opacities"]
    ls = torch.log(g["scales"].clamp_min(1e-8))
    for i in range(3):
        cols[f"scale_{i}"] = ls[:, i]
    for i in range(4):
        cols[f"rot_{i}"] = q[:, i]
    arr = np.stack([c.detach().float().cpu().numpy() for c in cols.values()], 1).astype("<f4")
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n"
    header += "".join(f"property float {k}\n" for k in cols) + "end_header\n"
    with atomic_path(path, suffix=".ply") as tmp:
        with open(tmp, "wb") as f:
            f.write(header.encode())
            f.write(arr.tobytes())


def read_ply_header(path) -> tuple[int, list[str]]:
    """The vertex count and property names of a PLY file."""
    with open(path, "rb") as f:
        lines = []
        while True:
            ln = f.readline().decode().strip()
            lines.append(ln)
            if ln == "end_header":
                break
    n = int(next(ln for ln in lines if ln.startswith("element vertex")).split()[-1])
    return n, [ln.split()[-1] for ln in lines if ln.startswith("property")]
