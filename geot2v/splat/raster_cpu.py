"""The CPU rasterizer as compiled loops: ``raster_cpu.c``, built on first use.

Three differentiable steps, each one loop with its backward in closed form, for the ``cpu``
rasterizer of :func:`geot2v.splat.raster_torch.rasterize` and :func:`geot2v.splat.render.render`:

- :func:`view_colors`: each Gaussian's colour from the camera (the SH basis of
  :mod:`geot2v.splat.sh`, +0.5, clamped at 0);
- :func:`project`: the reference's ``project_gaussians`` (EWA projection, conics, 3-sigma radii)
  and what ``rasterize`` derives from it without a gradient: the screen boxes and the visible
  Gaussians' front-to-back order;
- :func:`composite`: the table of screen means, conics, opacities, colours and depths composited
  into colour, alpha and depth, the gradient on that table that of the reference's ``_Composite``;

and the fit's loss on those images, :func:`photometric_loss` (L1 and SSIM, the expressions of
:func:`geot2v.splat.train.photometric_loss`).

They compute the reference's expressions (the tests hold the two to float rounding, and the
projection and colours to 1e-9 in float64) without its tensors of intermediates: the compositing
walks the visible Gaussians front to back over their boxes instead of materialising, sorting and
scanning every fragment, takes each box row's exponentials in one vectorised pass (its own
``expf``, within 2 ulp), and reads each pixel's sum behind a fragment off the image in the
backward (what that buys a profile: ``benchmarks/RESULTS.md``).

The C source is compiled with the system C compiler (``CC``, else ``cc``, ``gcc`` or ``clang``)
into ``$GEOT2V_NATIVE_DIR`` (default ``$XDG_CACHE_HOME/geot2v/native``, else
``~/.cache/geot2v/native``), once per source and compiler, and loaded with :mod:`ctypes`. Without a
compiler the ``cpu`` rasterizer is unavailable and says so (:class:`BackendUnavailable`); nothing
falls back to the reference on its own.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
from pathlib import Path

import torch

from geot2v.errors import BackendUnavailable
from geot2v.io.atomic import atomic_path
from geot2v.splat.sh import C0, C1, C2, C3

SOURCE = Path(__file__).with_name("raster_cpu.c")
BODY = SOURCE.with_name("raster_cpu_body.h")  # included by SOURCE
FLAGS = ("-O3", "-fPIC", "-shared", "-std=c99", "-ffp-contract=off", "-fno-trapping-math")
_I64, _PTR = ctypes.c_int64, ctypes.c_void_p
#: the SH basis' normalisations as the kernels read them: C0, C1, C2 (5), C3 (7)
SH_CONSTANTS = (C0, C1, *C2, *C3)


def native_dir() -> Path:
    """Where the compiled library is kept."""
    if os.environ.get("GEOT2V_NATIVE_DIR"):
        return Path(os.environ["GEOT2V_NATIVE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "geot2v" / "native"


def compiler() -> str:
    """The C compiler that builds the library: ``CC``, else the first of cc, gcc, clang on PATH."""
    cc = os.environ.get("CC") or next((c for c in ("cc", "gcc", "clang") if shutil.which(c)), None)
    if not cc:
        raise BackendUnavailable(
            f"the 'cpu' rasterizer compiles {SOURCE.name} on first use and found no C compiler "
            "(set CC, or put cc, gcc or clang on PATH); rasterizer=torch is the PyTorch "
            "reference (the same images to float rounding, several times slower)"
        )
    return cc


@functools.cache
def library(defines: tuple[str, ...] = ()) -> ctypes.CDLL:
    """The compiled kernels, built if this source and compiler have not been yet; ``defines``:
    macros of another build (``GEOT2V_NO_CLONES``: the baseline x86-64 code alone, for tests)."""
    cc = compiler()
    flags = (*FLAGS, *(f"-D{d}" for d in defines))
    src = SOURCE.read_bytes() + BODY.read_bytes()
    key = hashlib.sha256(src + " ".join((cc, *flags)).encode()).hexdigest()[:16]
    so = native_dir() / f"raster_cpu-{key}.so"
    if not so.exists():  # whole or not at all, also with concurrent builders
        with atomic_path(so, suffix=".so") as tmp:
            done = subprocess.run(
                [cc, *flags, str(SOURCE), "-o", str(tmp), "-lm"], capture_output=True, text=True
            )
            if done.returncode:
                raise BackendUnavailable(
                    f"the 'cpu' rasterizer: {cc} could not compile {SOURCE}: "
                    f"{done.stderr.strip()[-800:]}"
                )
    lib = ctypes.CDLL(str(so))
    lib.exp_f32.restype, lib.exp_f32.argtypes = None, [_I64, _PTR, _PTR]
    for suffix, real in (("f32", ctypes.c_float), ("f64", ctypes.c_double)):
        fwd, bwd = getattr(lib, f"forward_{suffix}"), getattr(lib, f"backward_{suffix}")
        fwd.restype = bwd.restype = _I64
        fwd.argtypes = [_I64, _I64, _PTR, _PTR, _PTR, _I64, _I64, real, real, real, _PTR, _I64]
        fwd.argtypes += [_PTR] * 4
        bwd.argtypes = [_I64, _I64, _PTR, _PTR, _I64, _I64, real] + [_PTR] * 7
        proj, pbwd = getattr(lib, f"project_{suffix}"), getattr(lib, f"project_backward_{suffix}")
        proj.restype, pbwd.restype = _I64, None
        proj.argtypes = [_I64] + [_PTR] * 6 + [_I64, _I64, real, real] + [_PTR] * 8
        pbwd.argtypes = [_I64] + [_PTR] * 5 + [_I64, _I64, real, real] + [_PTR] * 6
        col, cbwd = (
            getattr(lib, f"view_colors_{suffix}"),
            getattr(lib, f"view_colors_backward_{suffix}"),
        )
        col.restype = cbwd.restype = None
        col.argtypes = [_I64, _PTR, _PTR, _I64, _I64] + [_PTR] * 3
        cbwd.argtypes = [_I64, _PTR, _PTR, _I64, _I64] + [_PTR] * 5
        loss, lbwd = (
            getattr(lib, f"photometric_loss_{suffix}"),
            getattr(lib, f"photometric_loss_backward_{suffix}"),
        )
        loss.restype = lbwd.restype = None
        loss.argtypes = [_I64] * 3 + [_PTR] * 3 + [_I64, real] + [_PTR] * 4
        lbwd.argtypes = [_I64] * 3 + [_PTR] * 3 + [_I64, real] + [_PTR] * 4
    return lib


def _kernels(dtype: torch.dtype, stage: str = ""):
    """The forward and backward of the compositing (``stage`` ""), of the projection
    (``"project"``), of the view colours (``"view_colors"``) or of the fit's loss
    (``"photometric_loss"``), for ``dtype``."""
    suffix = {torch.float32: "f32", torch.float64: "f64"}.get(dtype)
    if suffix is None:
        raise TypeError(f"the 'cpu' rasterizer takes float32 or float64 tensors, not {dtype}")
    lib = library()
    if stage in ("project", "view_colors", "photometric_loss"):
        return getattr(lib, f"{stage}_{suffix}"), getattr(lib, f"{stage}_backward_{suffix}")
    return getattr(lib, f"forward_{suffix}"), getattr(lib, f"backward_{suffix}")


def _ptr(t: torch.Tensor):
    return ctypes.c_void_p(t.data_ptr())


class _Composite(torch.autograd.Function):
    """Front-to-back compositing of the visible Gaussians into (H * W, 5): colour, alpha, depth.

    ``table`` (10, N): u, v, conic a, b, c, opacity, r, g, b, depth, one column a Gaussian;
    ``order`` (V,): the visible Gaussians front to back (a stable depth order); ``boxes`` (V, 4):
    their screen boxes x0, x1, y0, y1 in that order; ``capacity``: a bound on the fragments (the
    boxes' area) for the buffers that the backward reads; ``limits``: alpha min, alpha max and the
    transmittance below which a pixel takes no more fragments."""

    @staticmethod
    def forward(ctx, table, order, boxes, width: int, height: int, capacity: int, limits: tuple):
        if table.device.type != "cpu":
            raise BackendUnavailable("the 'cpu' rasterizer needs CPU tensors")
        fwd, _ = _kernels(table.dtype)
        tab = table.detach().contiguous()
        n, v, hw = tab.shape[1], len(order), width * height
        img = torch.empty(hw, 5, dtype=tab.dtype)
        grad = ctx.needs_input_grad[0]
        cap = max(int(capacity), 1) if grad else 0
        pid = torch.empty(cap, dtype=torch.int32)
        alpha = torch.empty(cap, dtype=tab.dtype)
        trans = torch.empty(cap, dtype=tab.dtype)
        off = torch.empty(v + 1, dtype=torch.int64)
        order = order.to(torch.int64).contiguous()
        boxes = boxes.to(torch.int64).contiguous()
        m = fwd(n, v, _ptr(tab), _ptr(order), _ptr(boxes), width, height, *limits, _ptr(img), cap,
                _ptr(pid), _ptr(alpha), _ptr(trans), _ptr(off))  # fmt: skip
        if m < 0:
            raise MemoryError(
                "the 'cpu' rasterizer: "
                + ("out of memory" if m == -1 else f"more than {cap} fragments (the boxes' area)")
            )
        if grad:
            ctx.save_for_backward(tab, order, pid[:m], alpha[:m], trans[:m], off, img)
            ctx.shape = (width, height, limits[1])
        return img

    @staticmethod
    def backward(ctx, g_img):
        tab, order, pid, alpha, trans, off, img = ctx.saved_tensors
        width, height, alpha_max = ctx.shape
        _, bwd = _kernels(tab.dtype)
        g = g_img.to(tab.dtype).contiguous()
        grad = torch.zeros_like(tab)
        rc = bwd(tab.shape[1], len(order), _ptr(tab), _ptr(order), width, height, alpha_max,
                 _ptr(pid), _ptr(alpha), _ptr(trans), _ptr(off), _ptr(img), _ptr(g),
                 _ptr(grad))  # fmt: skip
        if rc < 0:
            raise MemoryError("the 'cpu' rasterizer's backward: out of memory")
        return grad, None, None, None, None, None, None


def composite(table, order, boxes, width: int, height: int, capacity: int, limits: tuple):
    """See :class:`_Composite`: (H * W, 5) colour, alpha and depth, differentiable in ``table``."""
    if width * height >= 2**31:
        raise ValueError(f"the 'cpu' rasterizer draws at most 2^31 pixels, not {width}x{height}")
    return _Composite.apply(table, order, boxes, width, height, capacity, limits)


class _Project(torch.autograd.Function):
    """The reference's ``project_gaussians`` for the visible Gaussians' screen table, and the screen
    boxes and depth order that ``rasterize`` derives from it without a gradient, in one loop.

    Differentiable outputs ``uv`` (N, 2), ``conic`` (N, 3), ``z`` (N,), in ``means``, ``quats``
    (not necessarily normalised) and ``scales`` (linear); ``radii`` (N,), ``visible`` (N,), and, for
    the visible Gaussians whose box holds a pixel, front to back (depth, ties by index), ``order``
    (V,) and ``boxes`` (V, 4: x0, x1, y0, y1) and the boxes' area. ``opacities`` only size the boxes
    (no gradient goes to them here). The camera is a constant: ``viewmat`` and ``K`` take no
    gradient."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmat, K, width, height, near, eps2d):
        fwd, _ = _kernels(means.dtype, "project")
        if means.device.type != "cpu":
            raise BackendUnavailable("the 'cpu' rasterizer needs CPU tensors")
        n, dt = len(means), means.dtype
        ins = [t.detach().to(dt).contiguous() for t in (means, quats, scales, opacities)]
        cam = (viewmat.detach()[:3, :4].to(dt).contiguous(), K.detach().to(dt).contiguous())
        uv, conic, z = (
            torch.empty(n, 2, dtype=dt),
            torch.empty(n, 3, dtype=dt),
            torch.empty(n, dtype=dt),
        )
        radii, vis = torch.empty(n, dtype=dt), torch.empty(n, dtype=torch.bool)
        order, boxes = torch.empty(n, dtype=torch.int64), torch.empty(n, 4, dtype=torch.int64)
        total = torch.zeros(1, dtype=torch.int64)
        v = fwd(n, *map(_ptr, ins + list(cam)), width, height, near, eps2d,
                *map(_ptr, (uv, conic, z, radii, vis, order, boxes, total)))  # fmt: skip
        if v < 0:
            raise MemoryError("the 'cpu' rasterizer's projection: out of memory")
        ctx.save_for_backward(*ins[:3], *cam)
        ctx.shape = (width, height, near, eps2d)
        ctx.mark_non_differentiable(radii, vis, order, boxes)
        return uv, conic, z, radii, vis, order[:v], boxes[:v], int(total)

    @staticmethod
    def backward(ctx, g_uv, g_conic, g_z, *_):
        means, quats, scales, view, K = ctx.saved_tensors
        width, height, near, eps2d = ctx.shape
        _, bwd = _kernels(means.dtype, "project")
        dt = means.dtype
        n = len(means)
        g_uv, g_conic, g_z = (
            torch.zeros(n, k, dtype=dt).squeeze(-1) if g is None else g.to(dt).contiguous()
            for g, k in ((g_uv, 2), (g_conic, 3), (g_z, 1))
        )
        d = [torch.empty_like(t) for t in (means, quats, scales)]
        bwd(n, *map(_ptr, (means, quats, scales, view, K)), width, height, near, eps2d,
            *map(_ptr, (g_uv, g_conic, g_z, *d)))  # fmt: skip
        return (*d, None, None, None, None, None, None, None)


def project(means, quats, scales, opacities, viewmat, K, width: int, height: int, near, eps2d):
    """See :class:`_Project`: ``uv, conic, z, radii, visible, order, boxes, total``."""
    if viewmat.requires_grad or K.requires_grad:
        raise ValueError("the 'cpu' rasterizer takes the camera as a constant (no gradient)")
    return _Project.apply(means, quats, scales, opacities, viewmat, K, width, height, near, eps2d)


@functools.cache
def _sh_constants(dtype: torch.dtype) -> torch.Tensor:
    """:data:`SH_CONSTANTS` as a tensor of ``dtype``, made once (read-only to the kernels)."""
    return torch.tensor(SH_CONSTANTS, dtype=dtype)


class _ViewColors(torch.autograd.Function):
    """:func:`geot2v.splat.render.view_colors` in one loop: each Gaussian's colour from the camera
    of ``viewmat`` (a constant), ``max(SH(d) + 0.5, 0)`` of its ``(N, K, 3)`` coefficients at degree
    ``sh_degree`` (K >= (degree + 1)^2), differentiable in ``means`` and ``sh``."""

    @staticmethod
    def forward(ctx, means, sh, sh_degree, viewmat):
        fwd, _ = _kernels(means.dtype, "view_colors")
        if means.device.type != "cpu":
            raise BackendUnavailable("the 'cpu' rasterizer needs CPU tensors")
        if not 0 <= sh_degree <= 3 or sh.shape[1] < (sh_degree + 1) ** 2:
            raise ValueError(
                f"view colours of degree {sh_degree} need (degree + 1)^2 <= 16 coefficients, "
                f"not {sh.shape[1]}"
            )
        dt = means.dtype
        m, s = means.detach().contiguous(), sh.detach().to(dt).contiguous()
        view = viewmat.detach()[:3, :4].to(dt).contiguous()
        cs = _sh_constants(dt)
        colors = torch.empty(len(m), 3, dtype=dt)
        fwd(len(m), _ptr(m), _ptr(s), s.shape[1], sh_degree, _ptr(cs), _ptr(view), _ptr(colors))
        ctx.save_for_backward(m, s, view, cs)
        ctx.degree = sh_degree
        return colors

    @staticmethod
    def backward(ctx, g_col):
        m, s, view, cs = ctx.saved_tensors
        _, bwd = _kernels(m.dtype, "view_colors")
        g = g_col.to(m.dtype).contiguous()
        d_m, d_s = torch.empty_like(m), torch.empty_like(s)
        bwd(len(m), _ptr(m), _ptr(s), s.shape[1], ctx.degree, _ptr(cs), _ptr(view), _ptr(g),
            _ptr(d_m), _ptr(d_s))  # fmt: skip
        return d_m, d_s, None, None


def view_colors(means, sh, sh_degree: int, viewmat) -> torch.Tensor:
    """See :class:`_ViewColors`: (N, 3) colours."""
    if viewmat.requires_grad:
        raise ValueError("the 'cpu' rasterizer takes the camera as a constant (no gradient)")
    return _ViewColors.apply(means, sh, sh_degree, viewmat)


class _PhotometricLoss(torch.autograd.Function):
    """:func:`geot2v.splat.train.photometric_loss` in two loops: the (B,) losses (1 - lam) L1 + lam
    (1 - SSIM) of (B, H, W, 3) renders against their targets (constants), and their L1 terms (not
    differentiated). SSIM's five local moments are blurred in one pass over the pixel-major images
    and its gradient is the closed form of :class:`geot2v.metrics.image._MeanSSIM`, one more blur of
    three maps; ``taps``: the 1-D window of :func:`geot2v.metrics.image.gaussian_window`."""

    @staticmethod
    def forward(ctx, pred, gt, taps, lam):
        if pred.device.type != "cpu":
            raise BackendUnavailable("the 'cpu' rasterizer needs CPU tensors")
        if pred.ndim != 4 or pred.shape[-1] != 3 or gt.shape != pred.shape:
            raise ValueError(
                f"the loss takes (B, H, W, 3) renders and targets, not {tuple(pred.shape)} and "
                f"{tuple(gt.shape)}"
            )
        fwd, _ = _kernels(pred.dtype, "photometric_loss")
        dt = pred.dtype
        a, b = pred.detach().contiguous(), gt.detach().to(dt).contiguous()
        t = taps.detach().to(dt).contiguous()
        n, h, w = a.shape[:3]
        loss, l1 = torch.empty(n, dtype=dt), torch.empty(n, dtype=dt)
        coef = torch.empty(n, 3, h * w * 3, dtype=dt)
        work = torch.empty(6 * h * w * 3, dtype=dt)
        fwd(n, h, w, _ptr(a), _ptr(b), _ptr(t), t.numel(), lam, _ptr(loss), _ptr(l1), _ptr(coef),
            _ptr(work))  # fmt: skip
        ctx.save_for_backward(a, b, t.flip(0).contiguous(), coef)
        ctx.lam = lam
        ctx.mark_non_differentiable(l1)
        return loss, l1

    @staticmethod
    def backward(ctx, g_loss, _g_l1):
        a, b, rtaps, coef = ctx.saved_tensors
        _, bwd = _kernels(a.dtype, "photometric_loss")
        n, h, w = a.shape[:3]
        g = g_loss.to(a.dtype).contiguous()
        grad = torch.empty_like(a)
        work = torch.empty(h * w * 3, dtype=a.dtype)
        # the backward blurs the coefficients in place: a second backward through the same graph
        # would read them blurred, which autograd's freed graph already refuses
        bwd(n, h, w, _ptr(a), _ptr(b), _ptr(rtaps), rtaps.numel(), ctx.lam, _ptr(g), _ptr(coef),
            _ptr(grad), _ptr(work))  # fmt: skip
        return grad, None, None, None


def photometric_loss(pred, gt, taps, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """See :class:`_PhotometricLoss`: the (B,) losses and their L1 terms."""
    if gt.requires_grad:
        raise ValueError("the loss differentiates the render only; the target must not need grad")
    return _PhotometricLoss.apply(pred, gt, taps, float(lam))
