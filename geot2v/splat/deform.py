"""The DeformableGS deformation field (Yang et al. 2024), A6 settings.

An MLP of ``depth`` x ``width`` (A6: 8 x 256) with ReLU and the input concatenated again after
layer ``depth // 2`` (A6: skip at layer 4), fed with positional encodings of the canonical
position (10 frequencies, raw input included) and of normalised time tau = t / (T - 1)
(10 frequencies, raw input included). Three linear heads give (d_mu (3), d_q (4), d_s (3)).
The canonical positions are detached at the MLP input. Applied as
``mu = mu0 + d_mu``, ``q = normalize(q0) + d_q`` (renormalised by the renderer),
``s = exp(s0) + d_s``.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn


def positional_encoding(x: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """[x, sin(2^k x), cos(2^k x) for k < n_freqs] along the last axis."""
    freqs = 2.0 ** torch.arange(n_freqs, device=x.device, dtype=x.dtype)
    xf = x[..., None, :] * freqs[:, None]
    return torch.cat([x, torch.sin(xf).flatten(-2), torch.cos(xf).flatten(-2)], -1)


class DeformField(nn.Module):
    def __init__(self, depth: int = 8, width: int = 256, xyz_freqs: int = 10, t_freqs: int = 10):
        super().__init__()
        self.xyz_freqs, self.t_freqs = xyz_freqs, t_freqs
        self.in_dim = 3 * (1 + 2 * xyz_freqs) + 1 * (1 + 2 * t_freqs)
        self.skip = depth // 2
        layers = []
        for i in range(depth):
            fan_in = self.in_dim if i == 0 else width + (self.in_dim if i == self.skip + 1 else 0)
            layers.append(nn.Linear(fan_in, width))
        self.layers = nn.ModuleList(layers)
        self.head_xyz = nn.Linear(width, 3)
        self.head_rot = nn.Linear(width, 4)
        self.head_scale = nn.Linear(width, 3)

    def forward(self, xyz: torch.Tensor, tau: torch.Tensor):
        x = torch.cat([positional_encoding(xyz.detach(), self.xyz_freqs), positional_encoding(tau, self.t_freqs)], -1)
        h = x
        for i, layer in enumerate(self.layers):
            h = torch.relu(layer(h))
            if i == self.skip:
                h = torch.cat([x, h], -1)
        return self.head_xyz(h), self.head_rot(h), self.head_scale(h)

    def offsets(self, xyz: torch.Tensor, tau: float, chunk: int = 1 << 20):
        t = torch.full((len(xyz), 1), float(tau), device=xyz.device, dtype=xyz.dtype)
        if len(xyz) <= chunk:
            return self(xyz, t)
        parts = [self(xyz[i : i + chunk], t[i : i + chunk]) for i in range(0, len(xyz), chunk)]
        return tuple(torch.cat(p) for p in zip(*parts))


def deformed(params: dict, d_xyz, d_rot, d_scale):
    """Apply offsets to the canonical Gaussians (DeformableGS additive conventions)."""
    q0 = params["quats"] / params["quats"].norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return params["means"] + d_xyz, q0 + d_rot, torch.exp(params["scales"]) + d_scale


def deformation_energy(field: DeformField, means: torch.Tensor, n_times: int = 16, max_gaussians: int = 50_000,
                       chunk: int = 32_768, seed: int = 0) -> float:
    """E_deform = mean over tau in linspace(0,1,16) and <= 50k Gaussians of ||d_mu||_2 (Sec. 4.5, A6)."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    idx = torch.randperm(len(means), generator=g)[:max_gaussians].to(means.device)
    x = means[idx].detach()
    total, count = 0.0, 0
    with torch.no_grad():
        for tau in torch.linspace(0, 1, n_times).tolist():
            for i in range(0, len(x), chunk):
                d, _, _ = field.offsets(x[i : i + chunk], tau)
                total += float(d.norm(dim=-1).sum())
                count += len(d)
    return total / max(count, 1) if count else math.nan
