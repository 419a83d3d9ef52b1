"""Image distances between videos and renders: L1, PSNR, SSIM, DSSIM (A6: all 49 frames).

Inputs are (..., H, W, 3) arrays, uint8 in [0, 255] or float in [0, 1], numpy or torch; the
leading dimensions are frames. Per-frame values are returned by the ``*_per_frame`` functions
and the clip value is their mean over frames. SSIM follows Wang et al. (2004) with an 11x11
Gaussian window (sigma 1.5), C1 = 0.01^2, C2 = 0.03^2, computed per channel with zero
"same" padding, as in the 3DGS / DeformableGS training loss, so E_fit and the loss agree.
DSSIM = (1 - SSIM) / 2.
"""

from __future__ import annotations

import contextlib
import functools

import numpy as np
import torch
import torch.nn.functional as F


def _as_tensor(x) -> torch.Tensor:
    """A tensor as it is, anything else (numpy, lists) through numpy, on the CPU."""
    return x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))


def _to_nchw(x) -> torch.Tensor:
    t = _as_tensor(x)
    if t.dtype == torch.uint8:
        t = t.float() / 255.0
    t = t.float()
    if t.ndim == 3:
        t = t[None]
    return t.reshape(-1, *t.shape[-3:]).permute(0, 3, 1, 2)


def gaussian_window(
    size: int = 11, sigma: float = 1.5, device=None, dtype=torch.float32
) -> torch.Tensor:
    """The normalised 1-D Gaussian taps (size,); the 2-D window is their outer product."""
    g = torch.exp(
        -((torch.arange(size, dtype=dtype, device=device) - size // 2) ** 2) / (2 * sigma**2)
    )
    return g / g.sum()


def _blur(x: torch.Tensor, taps: torch.Tensor) -> torch.Tensor:
    """Per-channel "same" zero-padded filtering with the separable window (rows, then columns):
    identical to the 2-D convolution with ``outer(taps, taps)``. On the CPU two grouped convolutions
    (:func:`conv_blur`); on CUDA two matmuls with banded matrices (:func:`band_blur`), which are
    cheaper there than cuDNN's grouped convolutions (benchmarks/RESULTS.md)."""
    return band_blur(x, taps) if x.is_cuda else conv_blur(x, taps)


def conv_blur(x: torch.Tensor, taps: torch.Tensor) -> torch.Tensor:
    """:func:`_blur` as two grouped convolutions (22 taps instead of 121): the CPU path."""
    c, k = x.shape[1], taps.numel()
    x = F.conv2d(x, taps.reshape(1, 1, 1, k).expand(c, 1, 1, k), padding=(0, k // 2), groups=c)
    return F.conv2d(x, taps.reshape(1, 1, k, 1).expand(c, 1, k, 1), padding=(k // 2, 0), groups=c)


@functools.lru_cache(maxsize=16)
def _band_index(n: int, k: int, device: torch.device) -> torch.Tensor:
    """(n, n) indices into ``[taps, 0]``: entry (i, j) is tap j - i + k // 2, or k (the zero) off
    the band."""
    i = torch.arange(n, device=device)
    d = i[None, :] - i[:, None] + k // 2
    return torch.where((d >= 0) & (d < k), d, k)


def band_matrix(taps: torch.Tensor, n: int) -> torch.Tensor:
    """The (n, n) matrix M with ``M @ x`` the zero-padded "same" correlation of x's columns with
    ``taps``."""
    return F.pad(taps, (0, 1))[_band_index(n, taps.numel(), taps.device)]


@contextlib.contextmanager
def _ieee_fp32():
    """fp32 matmuls in full precision inside (a TF32 pack fit enables TF32 globally for its MLP;
    SSIM's variances are differences of blurred squares, which TF32's 10-bit mantissa would not
    resolve)."""
    was = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32 = was


class _BandBlur(torch.autograd.Function):
    """Y = M_h X M_w^T over NCHW images, and its adjoint dX = M_h^T dY M_w, both in IEEE fp32."""

    @staticmethod
    def forward(ctx, x, mh, mw):
        ctx.save_for_backward(mh, mw)
        with _ieee_fp32():
            return torch.matmul(mh, x.contiguous() @ mw.T)

    @staticmethod
    def backward(ctx, g):
        mh, mw = ctx.saved_tensors
        with _ieee_fp32():
            return torch.matmul(mh.T, g.contiguous() @ mw), None, None


def band_blur(x: torch.Tensor, taps: torch.Tensor) -> torch.Tensor:
    """:func:`_blur` as two banded matmuls (any device; the CUDA path of :func:`_blur`)."""
    H, W = x.shape[-2:]
    taps = taps.to(x.dtype)
    mh = band_matrix(taps, H)
    return _BandBlur.apply(x, mh, mh if W == H else band_matrix(taps, W))


_C1, _C2 = 0.01**2, 0.03**2


def _ssim_terms(a: torch.Tensor, b: torch.Tensor, taps: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The SSIM map of NCHW images and the terms its gradient reads: ``(s, mu_a, mu_b, n1, n2, d1,
    d2)`` with s = n1 n2 / (d1 d2), n1 = 2 mu_a mu_b + C1, n2 = 2 cov + C2, d1 = mu_a^2 + mu_b^2 +
    C1, d2 = var_a + var_b + C2. The five local moments are filtered in one batched pass."""
    c = a.shape[1]
    mu_a, mu_b, e_aa, e_bb, e_ab = _blur(torch.cat([a, b, a * a, b * b, a * b], 1), taps).split(
        c, 1
    )
    mu_ab, mu_aa, mu_bb = mu_a * mu_b, mu_a * mu_a, mu_b * mu_b
    n1 = 2 * mu_ab + _C1
    n2 = 2 * (e_ab - mu_ab) + _C2
    d1 = mu_aa + mu_bb + _C1
    d2 = (e_aa - mu_aa) + (e_bb - mu_bb) + _C2
    return n1 * n2 / (d1 * d2), mu_a, mu_b, n1, n2, d1, d2


def ssim_map(a: torch.Tensor, b: torch.Tensor, window: torch.Tensor | None = None) -> torch.Tensor:
    """SSIM map of NCHW float tensors in [0, 1] (differentiable by autograd); ``window``: the 1-D
    taps of :func:`gaussian_window`. The training loss uses :func:`mean_ssim`, the same values."""
    taps = window if window is not None else gaussian_window(device=a.device, dtype=a.dtype)
    return _ssim_terms(a, b, taps)[0]


class _MeanSSIM(torch.autograd.Function):
    """Per-image mean SSIM with its gradient in closed form (the prediction's only). With q = dL/ds
    per pixel times s, ds/dmu_a = 2 s (mu_b (1/n1 - 1/n2) + mu_a (1/d2 - 1/d1)), ds/dE[a^2] = -s /
    d2 and ds/dE[ab] = 2 s / n2; the adjoint of the zero-padded blur is the blur with the taps
    reversed (the same blur for :func:`gaussian_window`'s), so the gradient is one more batched blur
    G' of those three maps: da = G'(g_mu) + 2 a G'(g_aa) + b G'(g_ab). Forward and backward dispatch
    69 ATen operations (views included), against 79 for autograd through :func:`ssim_map` (103
    through the map as it was computed before 2026-12-16), and save ten tensors."""

    @staticmethod
    def forward(ctx, a, b, taps):
        s, mu_a, mu_b, n1, n2, d1, d2 = _ssim_terms(a, b, taps)
        ctx.save_for_backward(a, b, taps, s, mu_a, mu_b, n1, n2, d1, d2)
        return s.mean((1, 2, 3))

    @staticmethod
    def backward(ctx, g):
        a, b, taps, s, mu_a, mu_b, n1, n2, d1, d2 = ctx.saved_tensors
        q = s * (g / s[0].numel()).reshape(-1, 1, 1, 1)
        g_mu = 2 * q * (mu_b * (1 / n1 - 1 / n2) + mu_a * (1 / d2 - 1 / d1))
        blurred = _blur(torch.cat([g_mu, -q / d2, 2 * q / n2], 1), taps.flip(0))
        G_mu, G_aa, G_ab = blurred.split(a.shape[1], 1)
        return G_mu + 2 * a * G_aa + b * G_ab, None, None


def mean_ssim(a: torch.Tensor, b: torch.Tensor, window: torch.Tensor | None = None) -> torch.Tensor:
    """``ssim_map(a, b, window).mean((1, 2, 3))``, (N,), differentiable in the prediction ``a`` only
    (the training loss's SSIM; its backward is :class:`_MeanSSIM`'s closed form)."""
    if b.requires_grad:
        raise ValueError(
            "mean_ssim differentiates the prediction only; the target must not require grad"
        )
    taps = window if window is not None else gaussian_window(device=a.device, dtype=a.dtype)
    return _MeanSSIM.apply(a, b, taps)


def ssim_per_frame(video, render) -> np.ndarray:
    """SSIM of each frame (1 = identical).

    >>> x = np.random.default_rng(0).random((2, 16, 16, 3))
    >>> np.allclose(ssim_per_frame(x, x), 1)
    True
    """
    with torch.no_grad():
        return (
            ssim_map(_to_nchw(video), _to_nchw(render))
            .mean((1, 2, 3))
            .cpu()
            .numpy()
            .astype(np.float64)
        )


def _dssim(ssim: np.ndarray) -> np.ndarray:
    return (1.0 - ssim) / 2.0


def dssim_per_frame(video, render) -> np.ndarray:
    """DSSIM = (1 - SSIM) / 2 of each frame pair."""
    return _dssim(ssim_per_frame(video, render))


def l1_per_frame(video, render) -> np.ndarray:
    """Mean absolute error in [0, 1] of each frame pair."""
    a, b = _to_nchw(video), _to_nchw(render)
    return (a - b).abs().mean((1, 2, 3)).cpu().numpy().astype(np.float64)


def psnr_per_frame(video, render) -> np.ndarray:
    """PSNR in dB of each frame, signals in [0, 1]; inf for identical frames.

    >>> x = np.zeros((1, 4, 4, 3)); y = np.full((1, 4, 4, 3), 0.1)
    >>> round(float(psnr_per_frame(x, y)[0]), 6)
    20.0
    """
    a, b = _to_nchw(video), _to_nchw(render)
    mse = ((a - b) ** 2).mean((1, 2, 3)).double().cpu().numpy()
    with np.errstate(divide="ignore"):
        return 10.0 * np.log10(1.0 / mse)


DISTANCES = {
    "dssim": dssim_per_frame,
    "l1": l1_per_frame,
    "psnr": psnr_per_frame,
    "ssim": ssim_per_frame,
}


def per_frame_errors(
    video, render, distances: dict | None = None, device=None
) -> dict[str, np.ndarray]:
    """Each distance of ``distances`` (name -> per-frame function; default DISTANCES) per frame,
    float64. Where SSIM and DSSIM are both asked for, SSIM is computed once and DSSIM derived from
    it by the same function as :func:`dssim_per_frame` (bit-identical, half the SSIM work).
    ``device``: where they are computed (the inputs go there as they are, e.g. uint8; on CUDA the
    values agree with the CPU's to float32 rounding, ``tests/geot2v/splat/test_gpu.py``); None
    computes where the inputs are.

    >>> x = np.random.default_rng(0).random((2, 16, 16, 3)); y = x * 0.9
    >>> e = per_frame_errors(x, y)
    >>> bool(np.array_equal(e["dssim"], dssim_per_frame(x, y))) and list(e) == list(DISTANCES)
    True
    """
    distances = DISTANCES if distances is None else distances
    if device is not None:
        video, render = _as_tensor(video).to(device), _as_tensor(render).to(device)
    ssim_name = next((k for k, f in distances.items() if f is ssim_per_frame), None)
    out = {
        k: np.asarray(f(video, render), np.float64)
        for k, f in distances.items()
        if not (f is dssim_per_frame and ssim_name)
    }
    return {k: out[k] if k in out else _dssim(out[ssim_name]) for k in distances}


def static_flexible_gap(e_med: float, e_fit: float) -> float:
    """Delta_stat = E_med - E_fit (Sec. 4.5): how much the static MedianGS proxy loses against the
    flexible fit it was collapsed from, in the profile's distance d (lower: more static).

    >>> static_flexible_gap(0.25, 0.125)
    0.125
    """
    return e_med - e_fit


def _sharpness(frames: np.ndarray) -> np.ndarray:
    """Per-frame sharpness: the variance of the 4-neighbour Laplacian of the luminance (interior
    pixels)."""
    y = np.asarray(frames, np.float64)
    y = y @ np.array([0.299, 0.587, 0.114]) if y.shape[-1] == 3 else y[..., 0]
    lap = y[:, 1:-1, :-2] + y[:, 1:-1, 2:] + y[:, :-2, 1:-1] + y[:, 2:, 1:-1] - 4 * y[:, 1:-1, 1:-1]
    return lap.reshape(len(y), -1).var(1)


def image_static_proxies(frames) -> dict[str, np.ndarray]:
    """Image-space static proxies (the paper's negative controls for MedianGS, Fig.
    ``fig:image-static-proxy-ablation``): one image standing for every frame, with no camera model.
    The per-pixel temporal median and mean of the frames, and their mean weighted by each frame's
    sharpness (variance of the Laplacian, so blurred frames count less). Same dtype and range as
    ``frames``.

    >>> f = np.stack([np.full((4, 4, 3), v, np.uint8) for v in (10, 20, 90)])
    >>> {k: int(v[0, 0, 0]) for k, v in image_static_proxies(f).items()}
    {'image_median': 20, 'image_mean': 40, 'image_sharp': 40}
    """
    f = np.asarray(frames)
    w = _sharpness(f)
    w = w / w.sum() if w.sum() > 0 else np.full(len(f), 1.0 / len(f))
    out = {
        "image_median": np.median(f, 0),
        "image_mean": f.mean(0),
        "image_sharp": np.tensordot(w, f, 1),
    }
    if f.dtype == np.uint8:
        out = {k: np.clip(np.round(v), 0, 255).astype(np.uint8) for k, v in out.items()}
    return out
