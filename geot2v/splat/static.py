"""Static proxies of a DeformableGS fit, and rendering a fit along its cameras.

MedianGS (Sec. 4.4): per Gaussian, the component-wise temporal median of (d_mu, d_q, d_s) over
all frames' times tau_t, applied to the canonical Gaussians with the DeformableGS conventions
(``q = normalize(q0) + median d_q``, renormalised by the renderer; ``s = exp(s0) + median d_s``).
Mean-collapse (A11) replaces the median by the mean through the same code path. A direct static
3DGS fit is the same trainer with ``deform=False`` (see :class:`TrainConfig`).
"""

from __future__ import annotations

import numpy as np
import torch

from geot2v.splat.deform import deformed
from geot2v.splat.render import render_pack
from geot2v.splat.train import GaussianFit

AGGREGATES = ("median", "mean")


def collapse(
    fit: GaussianFit, agg: str = "median", n_times: int | None = None, offsets=None
) -> dict:
    """Static Gaussians from the temporal median (or mean) of the deformation offsets at ``n_times``
    evenly spaced times (default: the fit's frames); ``offsets``: those offsets already evaluated
    (:meth:`GaussianFit.offsets_at`, shared by the flexible, median and mean renders of a
    profile)."""
    if agg not in AGGREGATES:
        raise ValueError(f"aggregate must be one of {AGGREGATES}, got {agg!r}")
    n = n_times or fit.n_frames
    with torch.no_grad():
        stacked = (
            offsets
            if offsets is not None
            else fit.offsets_at([t / max(n - 1, 1) for t in range(n)])
        )
        # each (n_times, N, k)
        red = [(s.median(0).values if agg == "median" else s.mean(0)) for s in stacked]
        means, quats, scales = deformed(fit.params, *red)
    return {"means": means, "quats": quats, "scales": scales}


def flexible(fit: GaussianFit, t: int, offsets=None) -> dict:
    """The deformed Gaussians of frame ``t``; ``offsets``: every frame's, from
    :meth:`GaussianFit.offsets_at`."""
    with torch.no_grad():
        d = fit.offsets(fit.tau(t)) if offsets is None else tuple(o[t] for o in offsets)
        means, quats, scales = deformed(fit.params, *d)
    return {"means": means, "quats": quats, "scales": scales}


def render_views(
    fit: GaussianFit,
    geometry,
    K: np.ndarray,
    T_w2c: np.ndarray,
    size: tuple[int, int],
    backend: str = "torch",
    chunk: int = 8,
) -> np.ndarray:
    """Render every camera; ``geometry`` is a dict (static) or a callable t -> dict (flexible).

    The views go through ``render_pack`` ``chunk`` at a time (gsplat: one launch and one copy to the
    host per chunk instead of per view; the reference still draws view by view). Returns float32 (T,
    H, W, 3) in [0, 1].
    """
    H, W = size
    dev = fit.params["means"].device
    n = len(fit.params["means"])
    sh = torch.cat([fit.params["sh0"], fit.params["shN"]], 1)
    op = torch.sigmoid(fit.params["opacities"])
    Ks = torch.as_tensor(K, dtype=torch.float32, device=dev)
    Vs = torch.as_tensor(T_w2c[:, :3, :4], dtype=torch.float32, device=dev)
    out = []
    with torch.no_grad():
        # the view-independent parameters, one copy per view of a chunk, laid out once (a shorter
        # last chunk slices them)
        c = min(chunk, len(K))
        op_b, sh_b = op.expand(c, n).contiguous(), sh.expand((c,) + sh.shape).contiguous()
        for s in range(0, len(K), chunk):
            views = range(s, min(s + chunk, len(K)))
            gs = [geometry(t) if callable(geometry) else geometry for t in views]
            B = len(gs)
            r = render_pack(
                *(torch.stack([g[k] for g in gs]) for k in ("means", "quats", "scales")),
                op_b[:B],
                sh_b[:B],
                fit.config.sh_degree,
                Vs[s : s + B],
                Ks[s : s + B],
                [n] * B,
                W,
                H,
                backend,
            )
            out.append(r["rgb"].clamp(0, 1).cpu().numpy())
    return np.concatenate(out).astype(np.float32)
