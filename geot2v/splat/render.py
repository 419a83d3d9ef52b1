"""One render call shape for both rasterizers, for one scene or a pack of scenes.

``render(means, quats, scales, opacities, sh, sh_degree, viewmat, K, W, H, backend)`` rasterizes one
scene with the pure-PyTorch reference (``torch``: view-dependent colours from
:mod:`geot2v.splat.sh`), the same rasterizer with its compositing in compiled loops (``cpu``,
:mod:`geot2v.splat.raster_cpu`: CPU tensors, the same images and gradients to float rounding) or
gsplat's CUDA kernels (``gsplat``: the SH are evaluated inside gsplat's
fused kernel, same basis, same ``max(rgb + 0.5, 0)``; measured 7.7 -> 2.6 ms per forward + backward
at 20k Gaussians on an H100, and held to the reference by ``tests/geot2v/splat/test_gpu.py``).
``quats`` need not be normalised; ``scales`` are linear (already activated).

``render_pack`` draws B scenes, one camera each, from padded (B, N, ...) tensors: with gsplat in
one launch over gsplat's batch dimension (padding rows carry opacity 0, which gsplat culls in
its projection, so they cost nothing and receive no gradient); with torch or cpu, scene by scene.
"""

from __future__ import annotations

import functools

import torch

from geot2v.errors import BackendUnavailable
from geot2v.splat import raster_cpu
from geot2v.splat.isect import isect_tiles_fixed
from geot2v.splat.raster_torch import rasterize
from geot2v.splat.sh import eval_sh

BACKENDS = ("torch", "cpu", "gsplat")


def view_colors(means, sh, sh_degree: int, viewmat) -> torch.Tensor:
    """RGB of each Gaussian seen from ``viewmat``'s camera (SH evaluated, +0.5, clamped at 0)."""
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    campos = -R.T @ t
    dirs = means - campos
    dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    k = (sh_degree + 1) ** 2
    return torch.clamp(eval_sh(sh_degree, sh[:, :k], dirs) + 0.5, min=0.0)


def render(
    means,
    quats,
    scales,
    opacities,
    sh,
    sh_degree,
    viewmat,
    K,
    width,
    height,
    backend="torch",
    screen_probe=None,
):
    """One scene, one camera: ``rgb`` (H, W, 3), ``alpha``, ``depth``, ``means2d``, ``radii``,
    ``visible``. ``screen_probe`` (torch and cpu only): see :func:`render_pack`."""
    if backend in ("torch", "cpu"):
        colors = (view_colors if backend == "torch" else raster_cpu.view_colors)(
            means, sh, sh_degree, viewmat
        )
        return rasterize(
            means,
            quats,
            scales,
            opacities,
            colors,
            viewmat,
            K,
            width,
            height,
            screen_probe=screen_probe,
            kernel=backend,
        )
    if screen_probe is not None:
        raise ValueError("a screen probe goes through render_pack on gsplat")
    if backend == "gsplat":
        return _render_gsplat(
            means, quats, scales, opacities, sh, viewmat, K, width, height, sh_degree
        )
    raise BackendUnavailable(f"unknown rasterizer {backend!r} (known: {', '.join(BACKENDS)})")


def render_pack(
    means,
    quats,
    scales,
    opacities,
    sh,
    sh_degree,
    viewmats,
    Ks,
    counts,
    width,
    height,
    backend="torch",
    isect_capacity: int | None = None,
    screen_probe: torch.Tensor | None = None,
) -> dict:
    """B scenes in padded tensors (B, N, ...), scene b's first ``counts[b]`` rows real, one camera
    each (``viewmats`` (B, 3|4, 4), ``Ks`` (B, 3, 3)). Returns ``rgb`` (B, H, W, 3), ``radii`` (B,
    N) (0 on padding) and ``screen_grad()``: after backward, d loss / d (projected centre in
    pixels), (B, N, 2). With gsplat, ``isect_capacity`` builds the tile lists into buffers of that
    many (Gaussian, tile) pairs without a host synchronisation (:mod:`geot2v.splat.isect`); then
    ``isect_needed`` (0-d, on the device) is how many the images had (> the capacity: some were
    dropped). ``screen_probe``, zeros (B, N, 2) that require grad, is added to the projected
    centres: its gradient is theirs, also where the render runs inside a CUDA graph, which keeps no
    intermediate's gradient (gsplat: with ``isect_capacity`` only)."""
    if backend == "gsplat":
        if screen_probe is not None and isect_capacity is None:
            raise ValueError(
                "gsplat takes a screen probe with the fixed-capacity tile lists (isect_capacity)"
            )
        out = _rasterize_gsplat(
            means,
            quats,
            scales,
            opacities,
            sh,
            viewmats,
            Ks,
            width,
            height,
            sh_degree,
            depth=False,
            isect_capacity=isect_capacity,
            screen_probe=screen_probe,
        )
        return {
            "rgb": out["rgb"],
            "radii": out["radii"],
            "screen_grad": out["screen_grad"],
            "isect_needed": out["isect_needed"],
        }
    return _render_pack_reference(
        (means, quats, scales, opacities, sh),
        sh_degree,
        viewmats,
        Ks,
        counts,
        width,
        height,
        backend,
        screen_probe,
    )


def _render_pack_reference(
    scenes, sh_degree, viewmats, Ks, counts, width, height, backend, screen_probe
) -> dict:
    """:func:`render_pack` with the torch or cpu rasterizer, scene by scene (``scenes``: the padded
    means, quats, scales, opacities and SH)."""
    means = scenes[0]
    B, N = means.shape[:2]
    rgbs, radii, m2ds = [], torch.zeros(B, N, device=means.device), []
    for b, n in enumerate(counts):
        o = render(
            *(x[b, :n] for x in scenes),
            sh_degree,
            viewmats[b],
            Ks[b],
            width,
            height,
            backend,  # torch or cpu; render names an unknown backend
            screen_probe=None if screen_probe is None else screen_probe[b, :n],
        )
        rgbs.append(o["rgb"])
        radii[b, :n] = o["radii"].float()
        if screen_probe is None and o["means2d"].requires_grad:
            o["means2d"].retain_grad()
        m2ds.append(o["means2d"])

    def screen_grad():
        if screen_probe is not None:
            return probe_grad(screen_probe)
        g = torch.zeros(B, N, 2, device=means.device)
        for b, (n, m) in enumerate(zip(counts, m2ds)):
            if m.grad is not None:
                g[b, :n] = m.grad
        return g

    return {
        "rgb": torch.stack(rgbs),
        "radii": radii,
        "screen_grad": screen_grad,
        "isect_needed": None,
    }


def probe_grad(screen_probe: torch.Tensor) -> torch.Tensor:
    """A screen probe's gradient after backward (see :func:`render_pack`): zeros where nothing
    reached it."""
    return screen_probe.grad if screen_probe.grad is not None else torch.zeros_like(screen_probe)


def gsplat_available() -> bool:
    """Whether gsplat imports (its CUDA rasterizer can be used)."""
    try:
        import gsplat  # noqa: F401 - optional
    except ImportError:
        return False
    return torch.cuda.is_available()


def _rasterize_gsplat(
    means,
    quats,
    scales,
    opacities,
    colors,
    viewmats,
    Ks,
    width,
    height,
    sh_degree=None,
    depth: bool = True,
    isect_capacity: int | None = None,
    screen_probe=None,
) -> dict:
    """gsplat over a leading scene dimension B, one camera per scene: ``colors`` (B, N, 3) RGB or
    (B, N, K, 3) SH coefficients with K >= (sh_degree + 1)^2 (gsplat reads the first ones),
    ``viewmats`` (B, 3|4, 4), ``Ks`` (B, 3, 3). ``depth=False`` rasterises the three colour channels
    only (the trainer's and the renders' case: no fourth channel to blend and back-propagate, and a
    contiguous image); the colours are the same either way. ``isect_capacity``, ``screen_probe``:
    see :func:`render_pack`."""
    try:
        from gsplat import rasterization  # optional
    except ImportError as e:
        raise BackendUnavailable(
            f"the gsplat rasterizer needs the 'gpu' extra (pip install '.[gpu]'): {e}"
        ) from None
    if not means.is_cuda:
        raise BackendUnavailable("the gsplat rasterizer needs CUDA tensors")
    B = means.shape[0]
    vm = torch.eye(4, device=means.device, dtype=means.dtype).repeat(B, 1, 1)
    vm[:, :3, :4] = viewmats[:, :3, :4]
    needed = None
    if isect_capacity is None:
        img, alpha, info = rasterization(
            *(means, quats, scales, opacities),
            colors.contiguous(),
            vm[:, None],
            Ks[:, None],
            width,
            height,
            near_plane=0.01,
            eps2d=0.3,
            render_mode="RGB+ED" if depth else "RGB",
            packed=False,
            absgrad=False,
            sh_degree=sh_degree,
        )
    else:
        img, alpha, info = _rasterization_fixed(
            *(means, quats, scales, opacities, colors),
            *(vm[:, None], Ks[:, None], width, height),
            *(sh_degree, depth, isect_capacity, screen_probe),
        )
        needed = info["isect_needed"]
    full = info["means2d"]  # (B, C=1, N, 2)
    means2d = full[:, 0]
    radii = info["radii"][:, 0]
    if radii.ndim == 3:  # gsplat >= 1.5 returns per-axis radii
        radii = radii.max(-1).values
    return {
        "rgb": img[:, 0, ..., :3],
        "alpha": alpha[:, 0, ..., 0],
        "depth": img[:, 0, ..., 3] if depth else None,
        "means2d": means2d.detach(),
        "radii": radii.float(),
        "isect_needed": needed,
        "screen_grad": _screen_grad(full, screen_probe),
    }


def _screen_grad(full: torch.Tensor, screen_probe):
    """After backward, d loss / d (projected centre) of gsplat's ``means2d`` (B, C=1, N, 2), or the
    screen probe's gradient where there is one (see :func:`render_pack`)."""
    if screen_probe is not None:
        return functools.partial(probe_grad, screen_probe)
    if full.requires_grad:
        full.retain_grad()
    return lambda: full.grad[:, 0] if full.grad is not None else torch.zeros_like(full[:, 0])


def _rasterization_fixed(
    means,
    quats,
    scales,
    opacities,
    colors,
    viewmats,
    Ks,
    width,
    height,
    sh_degree,
    depth,
    capacity,
    screen_probe=None,
    tile_size: int = 16,
):
    """gsplat's ``rasterization`` for our case (unpacked, pinhole, no compensation) from its own
    kernels, with the tile lists of :func:`geot2v.splat.isect.isect_tiles_fixed` and the camera
    centres in closed form instead of a matrix inverse: nothing in it waits for the device, so it
    can run ahead of the GPU and be captured as a CUDA graph. Returns gsplat's (image, alpha, info)
    for one camera per scene."""
    from gsplat.cuda._wrapper import (  # optional
        fully_fused_projection,
        rasterize_to_pixels,
        spherical_harmonics,
    )

    B, C, N = means.shape[0], viewmats.shape[1], means.shape[1]
    radii, means2d, depths, conics, _ = fully_fused_projection(
        *(means, None, quats, scales, viewmats, Ks, width, height),
        eps2d=0.3,
        packed=False,
        near_plane=0.01,
        opacities=opacities,
    )
    R, t = viewmats[..., :3, :3], viewmats[..., :3, 3:]
    campos = -(R.transpose(-1, -2) @ t)[..., 0]  # (B, C, 3): a rigid world-to-camera map's centre
    if sh_degree is None:
        rgb = colors[:, None].expand(B, C, N, colors.shape[-1])
    else:
        dirs = means[:, None] - campos[:, :, None]
        shs = colors[:, None].expand(B, C, *colors.shape[1:])
        rgb = torch.clamp_min(
            spherical_harmonics(sh_degree, dirs, shs, masks=(radii > 0).all(-1)) + 0.5, 0.0
        )
    if depth:
        rgb = torch.cat([rgb, depths[..., None]], -1)
    tw, th = -(-width // tile_size), -(-height // tile_size)
    flat = (means2d.reshape(B * C, N, 2), radii.reshape(B * C, N, 2), depths.reshape(B * C, N))
    lists = isect_tiles_fixed(*flat, tile_size, tw, th, capacity)
    centres = means2d if screen_probe is None else means2d + screen_probe[:, None]
    img, alpha = rasterize_to_pixels(
        centres,
        conics,
        rgb,
        opacities[:, None].expand(B, C, N),
        width,
        height,
        tile_size,
        lists.offsets.reshape(B, C, th, tw),
        lists.flatten_ids,
        packed=False,
    )
    if depth:  # the expected depth, as gsplat's "RGB+ED"
        img = torch.cat([img[..., :-1], img[..., -1:] / alpha.clamp(min=1e-10)], -1)
    return img, alpha, {"means2d": means2d, "radii": radii, "isect_needed": lists.needed}


def _render_gsplat(
    means, quats, scales, opacities, colors, viewmat, K, width, height, sh_degree=None
) -> dict:
    """One scene through gsplat: ``colors`` (N, 3) RGB, or (N, K, 3) SH coefficients with
    ``sh_degree``."""
    out = _rasterize_gsplat(
        means[None],
        quats[None],
        scales[None],
        opacities[None],
        colors[None],
        viewmat[None],
        K[None],
        width,
        height,
        sh_degree,
    )
    radii = out["radii"][0]
    return {
        "rgb": out["rgb"][0],
        "alpha": out["alpha"][0],
        "depth": out["depth"][0],
        "means2d": out["means2d"][0],
        "radii": radii,
        "visible": radii > 0,
    }
