"""The CPU rasterizer's compositing as compiled loops: ``raster_cpu.c``, built on first use.

:func:`composite` takes what :func:`geot2v.splat.raster_torch.rasterize` has computed with autograd
(the per-Gaussian table of screen means, conics, opacities, colours and depths, and the screen
boxes) and returns the composited colour, alpha and depth; its backward returns the gradient on
that table in the closed form of the reference's ``_Composite``. It computes what the reference
computes, in the same order of operations (the tests hold the two to float rounding), but finds
each pixel's fragments by walking the visible Gaussians front to back over their boxes instead of
materialising, sorting and scanning every fragment as tensors: one 64^2 view of a fit's ~1000
visible Gaussians on a shared core, 24 -> 4.6 ms without gradient, 40 -> 9.5 ms with its backward.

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

SOURCE = Path(__file__).with_name("raster_cpu.c")
BODY = SOURCE.with_name("raster_cpu_body.h")  # included by SOURCE
FLAGS = ("-O3", "-fPIC", "-shared", "-std=c99", "-ffp-contract=off")
_I64, _PTR = ctypes.c_int64, ctypes.c_void_p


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
def library() -> ctypes.CDLL:
    """The compiled kernels, built if this source and compiler have not been yet."""
    cc = compiler()
    src = SOURCE.read_bytes() + BODY.read_bytes()
    key = hashlib.sha256(src + " ".join((cc, *FLAGS)).encode()).hexdigest()[:16]
    so = native_dir() / f"raster_cpu-{key}.so"
    if not so.exists():  # whole or not at all, also with concurrent builders
        with atomic_path(so, suffix=".so") as tmp:
            done = subprocess.run(
                [cc, *FLAGS, str(SOURCE), "-o", str(tmp), "-lm"], capture_output=True, text=True
            )
            if done.returncode:
                raise BackendUnavailable(
                    f"the 'cpu' rasterizer: {cc} could not compile {SOURCE}: "
                    f"{done.stderr.strip()[-800:]}"
                )
    lib = ctypes.CDLL(str(so))
    for suffix, real in (("f32", ctypes.c_float), ("f64", ctypes.c_double)):
        fwd, bwd = getattr(lib, f"forward_{suffix}"), getattr(lib, f"backward_{suffix}")
        fwd.restype = bwd.restype = _I64
        fwd.argtypes = [_I64, _I64, _PTR, _PTR, _PTR, _I64, _I64, real, real, real, _PTR, _I64]
        fwd.argtypes += [_PTR] * 4
        bwd.argtypes = [_I64, _I64, _PTR, _PTR, _I64, _I64, real] + [_PTR] * 6
    return lib


def _kernels(dtype: torch.dtype):
    suffix = {torch.float32: "f32", torch.float64: "f64"}.get(dtype)
    if suffix is None:
        raise TypeError(f"the 'cpu' rasterizer takes float32 or float64 tensors, not {dtype}")
    lib = library()
    return getattr(lib, f"forward_{suffix}"), getattr(lib, f"backward_{suffix}")


def _ptr(t: torch.Tensor):
    return ctypes.c_void_p(t.data_ptr())


class _Composite(torch.autograd.Function):
    """Front-to-back compositing of the visible Gaussians into (5, H * W): colour, alpha, depth.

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
        img = torch.zeros(5, hw, dtype=tab.dtype)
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
            ctx.save_for_backward(tab, order, pid[:m], alpha[:m], trans[:m], off)
            ctx.shape = (width, height, limits[1])
        return img

    @staticmethod
    def backward(ctx, g_img):
        tab, order, pid, alpha, trans, off = ctx.saved_tensors
        width, height, alpha_max = ctx.shape
        _, bwd = _kernels(tab.dtype)
        g = g_img.to(tab.dtype).contiguous()
        grad = torch.zeros_like(tab)
        rc = bwd(tab.shape[1], len(order), _ptr(tab), _ptr(order), width, height, alpha_max,
                 _ptr(pid), _ptr(alpha), _ptr(trans), _ptr(off), _ptr(g), _ptr(grad))  # fmt: skip
        if rc < 0:
            raise MemoryError("the 'cpu' rasterizer's backward: out of memory")
        return grad, None, None, None, None, None, None


def composite(table, order, boxes, width: int, height: int, capacity: int, limits: tuple):
    """See :class:`_Composite`: (5, H * W) colour, alpha and depth, differentiable in ``table``."""
    if width * height >= 2**31:
        raise ValueError(f"the 'cpu' rasterizer draws at most 2^31 pixels, not {width}x{height}")
    return _Composite.apply(table, order, boxes, width, height, capacity, limits)
