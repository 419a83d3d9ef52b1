"""The compiled CPU compositing (:mod:`geot2v.splat.raster_cpu`) against the PyTorch reference on
fit-like scenes, how it is built, and how it says that it cannot be."""

import os

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from geot2v.errors import BackendUnavailable
from geot2v.runspec import RunSpec
from geot2v.splat import raster_cpu
from geot2v.splat.raster_torch import EPS2D, NEAR, project_gaussians, rasterize
from geot2v.splat.render import render, view_colors


def _scene(n: int, seed: int, size: int, opacity: float, spread: float):
    """``n`` Gaussians in front of a camera that sees ``size`` x ``size`` pixels: sizes from a
    pixel to a third of the image, some opaque, some faint, overlapping in depth."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * torch.tensor([spread, spread, 0.3])
    means[:, 2] += 2.0
    quats = torch.randn(n, 4, generator=g)
    scales = torch.exp(torch.randn(n, 3, generator=g) * 0.7 - 3.0)
    opac = torch.rand(n, generator=g) ** (1 / opacity)
    colors = torch.rand(n, 3, generator=g)
    V = torch.eye(4)[:3]
    K = torch.tensor([[size * 0.9, 0, size / 2], [0, size * 0.9, size / 2], [0, 0, 1]])
    return means, quats, scales, opac, colors, V, K, size, size


def _render_and_grads(scene, kernel):
    means, quats, scales, opac, colors, V, K, W, H = scene
    ps = [t.clone().requires_grad_(True) for t in (means, quats, scales, opac, colors)]
    out = rasterize(*ps, V, K, W, H, kernel=kernel)
    g = torch.Generator().manual_seed(1)
    weights = [torch.rand(out[k].shape, generator=g) for k in ("rgb", "alpha", "depth")]
    loss = sum((out[k] * w).sum() for k, w in zip(("rgb", "alpha", "depth"), weights))
    loss.backward()
    return out, [p.grad for p in ps]


@settings(max_examples=12, deadline=None)
@given(
    n=st.integers(1, 600),
    seed=st.integers(0, 2**16),
    size=st.sampled_from([8, 24, 64]),
    opacity=st.sampled_from([0.3, 1.0, 4.0]),  # mostly faint .. mostly opaque
    spread=st.sampled_from([0.2, 0.6]),
)
def test_the_cpu_kernel_renders_and_differentiates_as_the_reference(n, seed, size, opacity, spread):
    """Float32 scenes like a fit's (thousands of fragments a pixel where they pile up, saturated
    fronts, faint footprints): colour, alpha, depth and every parameter's gradient agree with the
    reference to float rounding (the same expressions in the same order; only the transmittance is
    kept as a product rather than the exponential of a sum of logarithms)."""
    scene = _scene(n, seed, size, opacity, spread)
    ref, ref_g = _render_and_grads(scene, "torch")
    out, out_g = _render_and_grads(scene, "cpu")
    for k in ("rgb", "alpha", "depth"):
        scale = float(ref[k].detach().abs().max()) + 1e-6
        assert torch.allclose(out[k], ref[k], rtol=1e-5, atol=1e-5 * scale), k
    for name, a, b in zip(("means", "quats", "scales", "opacities", "colours"), out_g, ref_g):
        scale = float(b.abs().max()) + 1e-8
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5 * scale), name
    assert torch.equal(out["radii"], ref["radii"]) and torch.equal(out["visible"], ref["visible"])


def test_render_runs_the_cpu_kernel_and_auto_resolves_to_it_on_the_cpu():
    """The ``cpu`` backend of :func:`render` is the reference's projection with the compiled
    compositing; a preset's ``auto`` rasterizer is it on the CPU and never on CUDA."""
    means, quats, scales, opac, colors, V, K, W, H = _scene(200, 3, 24, 1.0, 0.4)
    sh = torch.zeros(len(means), 4, 3)
    sh[:, 0] = (colors - 0.5) / 0.28209479177387814
    a = render(means, quats, scales, opac, sh, 0, V, K, W, H, backend="torch")
    b = render(means, quats, scales, opac, sh, 0, V, K, W, H, backend="cpu")
    assert a["alpha"].sum() > 1 and torch.allclose(a["rgb"], b["rgb"], atol=1e-5)
    spec = RunSpec.build("smoke")
    assert spec.rasterizer("cpu") == "cpu"
    assert spec.rasterizer("cuda") in ("gsplat", "torch")


def test_the_library_is_built_once_into_its_folder(tmp_path, monkeypatch):
    """Built into ``GEOT2V_NATIVE_DIR`` under a name from its source and compiler, once: a second
    load finds it and compiles nothing; no temporary file stays."""
    monkeypatch.setenv("GEOT2V_NATIVE_DIR", str(tmp_path))
    raster_cpu.library.cache_clear()
    try:
        raster_cpu.library()
        (so,) = list(tmp_path.iterdir())
        assert so.name.startswith("raster_cpu-") and so.suffix == ".so"
        stamp = so.stat().st_mtime_ns
        raster_cpu.library.cache_clear()
        raster_cpu.library()
        assert list(tmp_path.iterdir()) == [so] and so.stat().st_mtime_ns == stamp
    finally:
        raster_cpu.library.cache_clear()


def test_without_a_compiler_the_cpu_rasterizer_says_so(tmp_path, monkeypatch):
    """No compiler: a BackendUnavailable that names what is missing and the reference to choose
    instead (no silent fall-back); a compiler that fails: one that names the source and its
    error."""
    monkeypatch.setenv("GEOT2V_NATIVE_DIR", str(tmp_path))
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    raster_cpu.library.cache_clear()
    try:
        with pytest.raises(BackendUnavailable, match="no C compiler.*rasterizer=torch"):
            raster_cpu.library()
        bad = tmp_path / "bad-cc"
        bad.write_text("#!/bin/sh\necho 'cc: internal error' >&2\nexit 1\n")
        os.chmod(bad, 0o755)
        monkeypatch.setenv("CC", str(bad))
        with pytest.raises(BackendUnavailable, match="raster_cpu.c.*internal error"):
            raster_cpu.library()
        assert not [p for p in tmp_path.iterdir() if p.suffix == ".so"]
    finally:
        raster_cpu.library.cache_clear()


def test_the_cpu_kernel_refuses_what_it_cannot_draw():
    """Half precision and CUDA tensors are named, not drawn wrong."""
    means, quats, scales, opac, colors, V, K, W, H = _scene(20, 0, 8, 1.0, 0.3)
    with pytest.raises(TypeError, match="float32 or float64"):
        rasterize(*(t.half() for t in (means, quats, scales, opac, colors)), V.half(), K.half(),
                  W, H, kernel="cpu")  # fmt: skip
    with pytest.raises(ValueError, match="unknown kernel"):
        rasterize(means, quats, scales, opac, colors, V, K, W, H, kernel="fast")


@settings(max_examples=10, deadline=None)
@given(n=st.integers(1, 300), seed=st.integers(0, 2**16), size=st.sampled_from([16, 64]))
def test_the_compiled_projection_is_the_references_in_float64(n, seed, size):
    """The projection's outputs, the boxes' order and every gradient of an arbitrary weighting of
    uv, conic and depth equal autograd through the reference's ``project_gaussians`` in float64 to
    1e-9 (the closed-form backward, term by term), off-screen, behind-the-camera and
    clamped-Jacobian Gaussians included."""
    means, quats, scales, opac, _, V, K, W, H = _scene(n, seed, size, 1.0, 1.5)
    means[: n // 4, 2] -= 2.5  # some behind the camera or at its plane
    ps = [t.double().requires_grad_(True) for t in (means, quats, scales)]
    Vd, Kd = V.double(), K.double()
    g = torch.Generator().manual_seed(seed + 1)
    w_uv, w_conic, w_z = (torch.randn(n, k, generator=g).double().squeeze(-1) for k in (2, 3, 1))
    uv, conic, radii, z, vis = project_gaussians(*ps, Vd, Kd, W, H)
    ref = torch.autograd.grad(((uv * w_uv).sum() + (conic * w_conic).sum() + (z * w_z).sum()), ps)
    qs = [t.detach().clone().requires_grad_(True) for t in ps]
    c_uv, c_conic, c_z, c_radii, c_vis, order, boxes, total = raster_cpu.project(
        *qs, opac.double(), Vd, Kd, W, H, NEAR, EPS2D
    )
    got = torch.autograd.grad(
        (c_uv * w_uv).sum() + (c_conic * w_conic).sum() + (c_z * w_z).sum(), qs
    )
    for a, b in ((c_uv, uv), (c_conic, conic), (c_z, z), (c_radii, radii)):
        assert torch.allclose(a, b.detach(), rtol=1e-9, atol=1e-12)
    assert torch.equal(c_vis, vis)
    for name, a, b in zip(("means", "quats", "scales"), got, ref):
        assert torch.allclose(a, b, rtol=1e-8, atol=1e-10 * (float(b.abs().max()) + 1)), name
    zs = c_z.detach()[order]
    assert bool((zs[1:] >= zs[:-1]).all()) and set(order.tolist()) <= set(
        torch.nonzero(vis).flatten().tolist()
    )
    assert total == int(((boxes[:, 1] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 2])).sum())


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_the_compiled_view_colours_are_the_references(degree):
    """Colours and gradients (means, SH coefficients) of the compiled view colours against
    autograd through ``render.view_colors`` in float64, at every SH degree, clamped colours
    included; coefficients beyond the degree get no gradient."""
    g = torch.Generator().manual_seed(degree)
    n = 400
    means = (torch.randn(n, 3, generator=g) + torch.tensor([0.0, 0.0, 2.0])).double()
    sh = (torch.randn(n, 16, 3, generator=g) * 0.6).double()
    V = torch.eye(4, dtype=torch.float64)[:3]
    V[:, 3] = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
    w = torch.randn(n, 3, generator=g).double()
    a = [means.clone().requires_grad_(True), sh.clone().requires_grad_(True)]
    ref = view_colors(*a[:1], a[1], degree, V)
    ref_g = [  # degree 0: no direction, no gradient on the means
        torch.zeros_like(x) if d is None else d
        for x, d in zip(a, torch.autograd.grad((ref * w).sum(), a, allow_unused=True))
    ]
    b = [means.clone().requires_grad_(True), sh.clone().requires_grad_(True)]
    out = raster_cpu.view_colors(b[0], b[1], degree, V)
    out_g = torch.autograd.grad((out * w).sum(), b)
    assert bool((ref == 0).any())  # some colours clamped at 0
    assert torch.allclose(out, ref, rtol=1e-12, atol=1e-12)
    for x, y in zip(out_g, ref_g):
        assert torch.allclose(x, y, rtol=1e-10, atol=1e-12)
    assert not out_g[1][:, (degree + 1) ** 2 :].any()
    with pytest.raises(ValueError, match="coefficients"):
        raster_cpu.view_colors(means, sh[:, :4], 2, V)


def test_the_compositings_exponential_is_within_an_ulp_or_two():
    """The compiled compositing's own vectorisable ``expf`` against the correctly rounded
    exponential over the range it serves ([-87, 0], 2^20 points, the ends and 0 included): within
    2 ulp everywhere, and 1 at exactly 0."""
    import numpy as np

    x = np.concatenate([np.linspace(-87.0, 0.0, 2**20), [-87.0, -1e-30, 0.0]]).astype(np.float32)
    out = np.empty_like(x)
    raster_cpu.library().exp_f32(len(x), x.ctypes.data, out.ctypes.data)
    ref = np.exp(x.astype(np.float64)).astype(np.float32)
    ulp = np.abs(out.view(np.int32).astype(np.int64) - ref.view(np.int32).astype(np.int64))
    assert ulp.max() <= 2 and out[-1] == 1.0


@settings(max_examples=12, deadline=None)
@given(
    h=st.integers(1, 19),
    w=st.integers(1, 23),
    batch=st.integers(1, 3),
    lam=st.sampled_from([0.0, 0.2, 1.0]),
    seed=st.integers(0, 2**16),
)
def test_the_compiled_loss_is_the_fits_loss_with_its_gradient(h, w, batch, lam, seed):
    """The compiled photometric loss against the PyTorch one (L1 and SSIM through autograd's
    closed form) in float64: the (B,) losses, their L1 terms and the gradient on the renders to
    1e-12, on images smaller and larger than the 11-tap window, with ties between render and target
    (where |.|'s gradient is 0) and a weight per image; the target gets none."""
    from geot2v.metrics.image import gaussian_window
    from geot2v.splat.train import photometric_loss

    g = torch.Generator().manual_seed(seed)
    pred = torch.rand(batch, h, w, 3, generator=g, dtype=torch.float64)
    gt = torch.rand(batch, h, w, 3, generator=g, dtype=torch.float64)
    gt[:, ::2, ::3] = pred[:, ::2, ::3]  # ties
    weight = torch.rand(batch, generator=g, dtype=torch.float64)
    taps = gaussian_window(dtype=torch.float64)
    outs = []
    for compiled in (False, True):
        p = pred.clone().requires_grad_(True)
        loss, l1 = photometric_loss(p, gt, taps, lam, compiled=compiled)
        (loss * weight).sum().backward()
        outs.append((loss.detach(), l1, p.grad))
    for ref, got in zip(*outs):
        assert torch.allclose(ref, got, rtol=1e-12, atol=1e-14)
    assert not outs[1][1].requires_grad
    with pytest.raises(ValueError, match="target"):
        photometric_loss(pred, gt.requires_grad_(True), taps, lam, compiled=True)


def test_the_compiled_loss_in_float32_is_the_fits_to_rounding():
    """The fits' own case: one 64 x 64 render in float32, loss and gradient within float rounding
    of the PyTorch loss's."""
    from geot2v.metrics.image import gaussian_window
    from geot2v.splat.train import photometric_loss

    g = torch.Generator().manual_seed(3)
    pred, gt = torch.rand(2, 1, 64, 64, 3, generator=g)
    outs = []
    for compiled in (False, True):
        p = pred.clone().requires_grad_(True)
        loss, l1 = photometric_loss(p, gt, gaussian_window(), 0.2, compiled=compiled)
        loss.sum().backward()
        outs.append((loss.detach(), l1, p.grad))
    for ref, got in zip(*outs):
        assert torch.allclose(ref, got, rtol=1e-5, atol=1e-9)


def test_the_vectorised_copies_compute_the_baselines_bits(monkeypatch):
    """Where the library carries AVX2 copies of its vectorising loops (x86-64), they give the same
    bits as the build without them: a fit-like scene's colour, alpha, depth and every gradient, and
    the loss with its gradient, compared exactly (elsewhere both builds are one)."""
    from geot2v.metrics.image import gaussian_window

    def run():
        out, grads = _render_and_grads(_scene(400, 7, 64, 1.0, 0.6), "cpu")
        pred = out["rgb"].detach()[None].clone().requires_grad_(True)
        target = torch.rand(pred.shape, generator=torch.Generator().manual_seed(2))
        loss, _ = raster_cpu.photometric_loss(pred, target, gaussian_window(), 0.2)
        loss.sum().backward()
        return [*(out[k].detach() for k in ("rgb", "alpha", "depth")), *grads, loss, pred.grad]

    dispatched = run()
    baseline = raster_cpu.library(("GEOT2V_NO_CLONES",))
    monkeypatch.setattr(raster_cpu, "library", lambda defines=(): baseline)
    for a, b in zip(dispatched, run(), strict=True):
        assert torch.equal(a, b)
