"""SSIM, the banded blur and its adjoint, and the per-frame errors."""

import numpy as np
import pytest
import torch


def test_separable_ssim_equals_the_2d_window_definition():
    """SSIM filters with the 11x11 Gaussian window (sigma 1.5, zero "same" padding); the separable
    implementation must equal the direct 2-D convolution to float64 precision."""
    import torch.nn.functional as F

    from geot2v.metrics.image import gaussian_window, ssim_map

    g = gaussian_window(dtype=torch.float64)
    w = (g[:, None] * g[None, :]).expand(3, 1, 11, 11)
    a = torch.rand(2, 3, 23, 19, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    b = (
        a
        + 0.1
        * torch.randn(a.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    ).clamp(0, 1)

    def blur(x):
        return F.conv2d(x, w, padding=5, groups=3)

    mu_a, mu_b = blur(a), blur(b)
    va, vb, cov = blur(a * a) - mu_a**2, blur(b * b) - mu_b**2, blur(a * b) - mu_a * mu_b
    c1, c2 = 0.01**2, 0.03**2
    direct = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (va + vb + c2))
    assert torch.allclose(ssim_map(a, b, g), direct, atol=1e-12)
    assert torch.allclose(ssim_map(a, a), torch.ones_like(a), atol=1e-6)


def test_the_loss_ssim_and_its_closed_form_gradient_equal_autograds():
    """The training loss's SSIM (closed-form backward) equals the mean of the
    autograd-differentiated map and its gradient in float64, for the Gaussian window and for
    asymmetric taps (whose adjoint is the reversed blur), passes gradcheck, and refuses a target
    that requires a gradient."""

    from geot2v.metrics.image import gaussian_window, mean_ssim, ssim_map

    gen = torch.Generator().manual_seed(0)
    a = torch.rand(3, 3, 21, 17, dtype=torch.float64, generator=gen)
    b = (a + 0.2 * torch.randn(a.shape, dtype=torch.float64, generator=gen)).clamp(0, 1)
    # a different upstream gradient per image
    weights = torch.tensor([0.7, -1.3, 2.0], dtype=torch.float64)
    for taps in (
        gaussian_window(dtype=torch.float64),
        torch.rand(7, dtype=torch.float64, generator=gen),
    ):
        x, y = a.clone().requires_grad_(), a.clone().requires_grad_()
        ref = ssim_map(x, b, taps).mean((1, 2, 3))
        got = mean_ssim(y, b, taps)
        assert torch.allclose(got, ref, rtol=0, atol=1e-14)
        (ref * weights).sum().backward()
        (got * weights).sum().backward()
        assert torch.allclose(y.grad, x.grad, rtol=1e-10, atol=1e-15), (y.grad - x.grad).abs().max()
        small = a[:2, :, :6, :5].clone().requires_grad_()
        assert torch.autograd.gradcheck(
            lambda t, taps=taps: mean_ssim(t, b[:2, :, :6, :5], taps), (small,)
        )
    with pytest.raises(ValueError, match="target"):
        mean_ssim(a, b.clone().requires_grad_())


def test_the_banded_blur_is_the_grouped_convolution_and_its_adjoint():
    """SSIM's CUDA blur (two banded matmuls) equals the CPU's grouped convolutions for any taps
    (here asymmetric, so a transposed band would show), any frame shape and a channels-last input,
    its gradient is the convolution's adjoint, and it leaves the global TF32 setting as it found
    it."""

    from geot2v.metrics.image import band_blur, band_matrix, conv_blur

    gen = torch.Generator().manual_seed(0)
    taps = torch.rand(7, dtype=torch.float64, generator=gen)
    m = band_matrix(taps, 9)
    assert (
        m[4, 1] == taps[0]
        and m[4, 7] == taps[6]
        and m[0, 3] == taps[6]
        and m[0, 4] == 0
        and m[8, 4] == 0
    )
    x = torch.rand(2, 3, 13, 17, dtype=torch.float64, generator=gen)
    assert torch.allclose(band_blur(x, taps), conv_blur(x, taps), atol=1e-12)
    nhwc = torch.rand(2, 13, 17, 3, dtype=torch.float64, generator=gen).permute(0, 3, 1, 2)
    assert torch.allclose(band_blur(nhwc, taps), conv_blur(nhwc, taps), atol=1e-12)
    was = torch.backends.cuda.matmul.allow_tf32
    try:
        torch.backends.cuda.matmul.allow_tf32 = True
        xg = x[:1, :2, :6, :5].clone().requires_grad_()
        assert torch.autograd.gradcheck(lambda t: band_blur(t, taps), (xg,))
        g = torch.rand(x.shape, dtype=torch.float64, generator=gen)
        a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
        (band_blur(a, taps) * g).sum().backward()
        (conv_blur(b, taps) * g).sum().backward()
        assert torch.allclose(a.grad, b.grad, atol=1e-12)
        assert torch.backends.cuda.matmul.allow_tf32 is True
    finally:
        torch.backends.cuda.matmul.allow_tf32 = was


def test_per_frame_errors_compute_ssim_once_and_equal_each_distance(monkeypatch):
    """The metrics stage's errors are each distance's own per-frame values, bit for bit (an extra
    distance such as LPIPS included, the order kept), with SSIM computed once for both SSIM and
    DSSIM."""
    from geot2v.metrics import image

    rng = np.random.default_rng(0)
    v, r = (
        rng.integers(0, 256, (3, 20, 24, 3), dtype=np.uint8),
        rng.integers(0, 256, (3, 20, 24, 3), dtype=np.uint8),
    )
    extra = lambda a, b: np.arange(len(a), dtype=np.float32)  # noqa: E731  (stands for LPIPS)
    dists = dict(image.DISTANCES) | {"lpips": extra}
    expected = {k: np.asarray(f(v, r), np.float64) for k, f in dists.items()}
    calls = []
    ssim_map = image.ssim_map
    monkeypatch.setattr(image, "ssim_map", lambda *a, **k: calls.append(1) or ssim_map(*a, **k))
    got = image.per_frame_errors(v, r, dists)
    assert list(got) == list(dists) and len(calls) == 1
    assert all(np.array_equal(got[k], expected[k]) and got[k].dtype == np.float64 for k in dists)
    calls.clear()
    only = image.per_frame_errors(v, r, {"dssim": image.dssim_per_frame})  # DSSIM alone still works
    assert np.array_equal(only["dssim"], expected["dssim"]) and len(calls) == 1
