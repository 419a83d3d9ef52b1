"""One render call shape for both rasterizers.

``render(means, quats, scales, opacities, sh, sh_degree, viewmat, K, W, H, backend)`` rasterizes
with the pure-PyTorch reference (``torch``: view-dependent colours from :mod:`geot2v.splat.sh`)
or gsplat's CUDA kernels (``gsplat``: the SH are evaluated inside gsplat's fused kernel, same
basis, same ``max(rgb + 0.5, 0)``; measured 7.7 -> 2.6 ms per forward + backward at 20k Gaussians
on an H100, and held to the reference by ``tests/test_gpu.py``).
``quats`` need not be normalised; ``scales`` are linear (already activated).
"""

from __future__ import annotations

import torch

from geot2v.errors import BackendUnavailable
from geot2v.splat.sh import eval_sh

BACKENDS = ("torch", "gsplat")


def view_colors(means, sh, sh_degree: int, viewmat) -> torch.Tensor:
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    campos = -R.T @ t
    dirs = means - campos
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    k = (sh_degree + 1) ** 2
    return torch.clamp(eval_sh(sh_degree, sh[:, :k], dirs) + 0.5, min=0.0)


def render(means, quats, scales, opacities, sh, sh_degree, viewmat, K, width, height, backend="torch"):
    if backend == "torch":
        from geot2v.splat.raster_torch import rasterize

        colors = view_colors(means, sh, sh_degree, viewmat)
        return rasterize(means, quats, scales, opacities, colors, viewmat, K, width, height)
    if backend == "gsplat":
        # all coefficients, contiguous: gsplat reads the first (sh_degree + 1)^2 of them
        return _render_gsplat(means, quats, scales, opacities, sh.contiguous(), viewmat, K, width, height,
                              sh_degree=sh_degree)
    raise BackendUnavailable(f"unknown rasterizer {backend!r} (known: {', '.join(BACKENDS)})")


def gsplat_available() -> bool:
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return torch.cuda.is_available()


def _render_gsplat(means, quats, scales, opacities, colors, viewmat, K, width, height, sh_degree=None):
    """``colors``: (N, 3) RGB, or (N, K >= (sh_degree + 1)^2, 3) SH coefficients with ``sh_degree``."""
    try:
        from gsplat import rasterization
    except ImportError as e:
        raise BackendUnavailable(f"the gsplat rasterizer needs the 'gpu' extra (pip install '.[gpu]'): {e}") from None
    if not means.is_cuda:
        raise BackendUnavailable("the gsplat rasterizer needs CUDA tensors")
    vm = torch.eye(4, device=means.device, dtype=means.dtype)
    vm[:3, :4] = viewmat[:3, :4]
    img, alpha, info = rasterization(
        means, quats, scales, opacities, colors, vm[None], K[None], width, height,
        near_plane=0.01, eps2d=0.3, render_mode="RGB+ED", packed=False, absgrad=False, sh_degree=sh_degree,
    )
    means2d = info["means2d"]
    if means2d.requires_grad:
        means2d.retain_grad()
    radii = info["radii"][0]
    if radii.ndim == 2:  # gsplat >= 1.5 returns per-axis radii
        radii = radii.max(-1).values
    return {"rgb": img[0, ..., :3], "alpha": alpha[0, ..., 0], "depth": img[0, ..., 3],
            "means2d": means2d[0] if means2d.ndim == 3 else means2d, "radii": radii.float(),
            "visible": radii > 0, "_means2d_full": means2d}
