"""The rasterizer against a dense brute force, its gradients and culling: the PyTorch reference
(kernel ``torch``) and its compiled compositing (``cpu``, :mod:`geot2v.splat.raster_cpu`) alike."""

import math

import pytest
import torch

from geot2v.splat import raster_torch
from geot2v.splat.raster_torch import (
    ALPHA_MAX,
    ALPHA_MIN,
    EPS2D,
    T_MIN,
    project_gaussians,
    quat_to_rotmat,
    rasterize,
)


def brute_force(means, quats, scales, opac, colors, V, K, W, H):
    """Dense reference: every Gaussian at every pixel centre, float64, sequential compositing."""
    uv, conic, radii, z, vis = project_gaussians(means, quats, scales, V, K, W, H)
    order = torch.argsort(z)
    img = torch.zeros(H, W, 3, dtype=means.dtype)
    acc = torch.zeros(H, W, dtype=means.dtype)
    for i in range(H):
        for j in range(W):
            T = 1.0
            for g in order.tolist():
                if not vis[g]:
                    continue
                dx, dy = j + 0.5 - uv[g, 0], i + 0.5 - uv[g, 1]
                if abs(dx) > radii[g] + 1 or abs(dy) > radii[g] + 1:
                    continue
                pw = -0.5 * (conic[g, 0] * dx * dx + conic[g, 2] * dy * dy) - conic[g, 1] * dx * dy
                a = min(ALPHA_MAX, float(opac[g] * torch.exp(pw)))
                if pw > 0 or a < ALPHA_MIN or T < T_MIN:
                    continue
                img[i, j] += a * T * colors[g]
                acc[i, j] += a * T
                T *= 1 - a
    return img, acc


def tiny_scene(n=12, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * 0.4
    means[:, 2] += 3
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = torch.rand(n, 3, generator=g, dtype=dtype) * 0.15 + 0.05
    opac = torch.rand(n, generator=g, dtype=dtype) * 0.8 + 0.1
    colors = torch.rand(n, 3, generator=g, dtype=dtype)
    V = torch.eye(4, dtype=dtype)[:3]
    K = torch.tensor([[30.0, 0, 12], [0, 30, 10], [0, 0, 1]], dtype=dtype)
    return means, quats, scales, opac, colors, V, K, 24, 20


KERNELS = pytest.mark.parametrize("kernel", ["torch", "cpu"])


@KERNELS
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rasterizer_matches_brute_force(seed, kernel):
    s = tiny_scene(seed=seed)
    out = rasterize(*s, kernel=kernel)
    ref_img, ref_acc = brute_force(*s)
    assert torch.allclose(out["rgb"], ref_img, atol=1e-9)
    assert torch.allclose(out["alpha"], ref_acc, atol=1e-9)
    assert out["alpha"].max() <= 1


@pytest.mark.parametrize("seed", [4, 5])
def test_faint_and_elongated_gaussians_match_brute_force(seed, monkeypatch):
    """Fragments are generated only inside the ellipse outside which alpha < 1/255, row by row
    (tighter than the 3-sigma square and than that ellipse's box for faint or elongated Gaussians):
    nothing that the dense reference draws is cut, and every pixel generated is one that counts, but
    for a rounding margin."""
    made = []
    span_cells = raster_torch._span_cells
    monkeypatch.setattr(
        raster_torch, "_span_cells", lambda *a: made.append(span_cells(*a)) or made[-1]
    )
    means, quats, scales, opac, colors, V, K, W, H = tiny_scene(n=16, seed=seed)
    g = torch.Generator().manual_seed(seed)
    # elongated, at random orientations
    scales = scales * torch.tensor([4.0, 0.3, 1.0], dtype=scales.dtype)
    # 0.003 .. 1
    opac = torch.logspace(-2.5, 0, 16, dtype=opac.dtype)[torch.randperm(16, generator=g)]
    s = (means, quats, scales, opac, colors, V, K, W, H)
    out = rasterize(*s)
    ref_img, ref_acc = brute_force(*s)
    assert ref_acc.sum() > 0
    _, _, power, o = made[0]
    counts = (o * torch.exp(power) >= ALPHA_MIN).sum()
    assert len(power) - counts <= 0.02 * len(power), (len(power), int(counts))
    assert torch.allclose(out["rgb"], ref_img, atol=1e-9)
    assert torch.allclose(out["alpha"], ref_acc, atol=1e-9)


def _opaque_stack(n=10, seed=7):
    """Large, nearly opaque Gaussians stacked in depth: most pixels saturate (transmittance under
    T_MIN)."""
    means, quats, scales, opac, colors, V, K, W, H = tiny_scene(n=n, seed=seed)
    means = means * 0.2 + torch.tensor([0.0, 0.0, 0.0], dtype=means.dtype)
    return means, quats, scales * 3, torch.full_like(opac, 0.97), colors, V, K, W, H


@pytest.mark.parametrize(
    "slice_fragments, kernel", [(None, "torch"), (1, "torch"), (4, "torch"), (None, "cpu")]
)
def test_saturated_pixels_match_brute_force_and_their_hidden_fragments_are_dropped(
    slice_fragments, kernel, monkeypatch
):
    """Behind a saturated pixel's front the fragments carry no weight: the image matches the dense
    reference and the gradients stay exact (gradcheck), with them (the shallow path) and, with
    ``slice_fragments``, without them: the front-to-back slicing runs (slices of that many fragments
    a pixel, so several slices here), skips Gaussians behind a saturated front whole and drops
    hidden fragments before the differentiable pass. The cpu kernel stops a pixel at its saturated
    front as it goes."""
    if slice_fragments is not None:
        monkeypatch.setattr(raster_torch, "PASS_FRAGMENTS", slice_fragments)
        monkeypatch.setattr(raster_torch, "SLICE_ABOVE", 0)
    s = _opaque_stack()
    out = rasterize(*s, kernel=kernel)
    ref_img, ref_acc = brute_force(*s)
    assert float((ref_acc > 1 - T_MIN).float().mean()) > 0.2  # the scene saturates
    assert torch.allclose(out["rgb"], ref_img, atol=1e-9) and torch.allclose(
        out["alpha"], ref_acc, atol=1e-9
    )
    means, quats, scales, opac, colors, V, K, W, H = _opaque_stack(n=6)
    m, c = means.clone().requires_grad_(True), colors.clone().requires_grad_(True)
    o = torch.full_like(opac, 0.9).requires_grad_(True)

    def f(m, c, o):
        r = rasterize(m, quats, scales, o, c, V, K, W, H, kernel=kernel)
        return r["rgb"].sum(-1), r["alpha"]

    assert torch.autograd.gradcheck(f, (m, c, o), eps=1e-6, atol=1e-5, rtol=1e-4)


@KERNELS
def test_rasterizer_gradcheck(kernel):
    """The compositing's closed-form gradient (colour, alpha and depth; through the projection to
    means, scales, rotations, opacities and colours) against finite differences."""
    means, quats, scales, opac, colors, V, K, W, H = tiny_scene(n=5, seed=3)
    ps = [t.clone().requires_grad_(True) for t in (means, quats, scales, opac, colors)]

    def f(m, q, s, o, c):
        r = rasterize(m, q, s, o, c, V, K, W, H, kernel=kernel)
        return r["rgb"], r["alpha"], r["depth"]

    assert torch.autograd.gradcheck(f, tuple(ps), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_projection_closed_form():
    # an isotropic Gaussian at depth z projects to a circle of std f * sigma / z (+ 0.3 px dilation)
    means = torch.tensor([[0.0, 0.0, 4.0]], dtype=torch.float64)
    quats = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64)
    scales = torch.full((1, 3), 0.2, dtype=torch.float64)
    V = torch.eye(4, dtype=torch.float64)[:3]
    K = torch.tensor([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]], dtype=torch.float64)
    uv, conic, radii, z, vis = project_gaussians(means, quats, scales, V, K, 100, 100)
    var = (100 * 0.2 / 4) ** 2 + EPS2D
    assert torch.allclose(uv, torch.tensor([[50.0, 50.0]], dtype=torch.float64))
    assert torch.allclose(conic, torch.tensor([[1 / var, 0, 1 / var]], dtype=torch.float64))
    assert radii[0] == math.ceil(3 * math.sqrt(var))
    R = quat_to_rotmat(torch.randn(8, 4))
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(8, 3, 3), atol=1e-5)


@KERNELS
def test_behind_camera_and_offscreen_are_culled(kernel):
    means = torch.tensor([[0.0, 0, -2], [500.0, 0, 2]])
    out = rasterize(
        means,
        torch.tensor([[1.0, 0, 0, 0]] * 2),
        torch.full((2, 3), 0.1),
        torch.ones(2),
        torch.ones(2, 3),
        torch.eye(4)[:3],
        torch.tensor([[50.0, 0, 16], [0, 50, 16], [0, 0, 1]]),
        32,
        32,
        kernel=kernel,
    )
    assert out["alpha"].sum() == 0 and (out["radii"] == 0).all()


def test_front_to_back_slices_give_the_same_image_and_gradients_as_one_pass(monkeypatch):
    """A deeply overlapping scene (a thousand fragments a pixel, most behind saturated fronts, like
    the fit of a blank white clip): the sliced fragment generation makes under a fifth of the
    fragments and returns the one-pass image bit for bit and its gradients to float rounding."""
    made = []
    span_cells = raster_torch._span_cells
    monkeypatch.setattr(
        raster_torch,
        "_span_cells",
        lambda *a: made.append(span_cells(*a)[0].numel()) or span_cells(*a),
    )
    g = torch.Generator().manual_seed(3)
    n = 4000
    means = torch.randn(n, 3, generator=g) * torch.tensor([1.5, 1.5, 0.5]) + torch.tensor(
        [0.0, 0.0, 3.0]
    )
    quats, scales = torch.randn(n, 4, generator=g), torch.rand(n, 3, generator=g) * 0.3 + 0.2
    opac, colors = torch.rand(n, generator=g), torch.rand(n, 3, generator=g)
    V, K = torch.eye(4)[:3], torch.tensor([[30.0, 0, 16], [0, 30, 16], [0, 0, 1]])
    res, counts = [], []
    for front in (False, True):
        made.clear()
        ps = [t.clone().requires_grad_() for t in (means, quats, scales, opac, colors)]
        out = rasterize(*ps, V, K, 32, 32, front_pass=front)
        (out["rgb"].sum() + out["alpha"].sum() + out["depth"].sum()).backward()
        res.append((out["rgb"].detach(), out["alpha"].detach(), [p.grad for p in ps]))
        counts.append(sum(made))
    assert counts[1] < counts[0] / 5, counts
    assert float((res[0][1] > 1 - T_MIN).float().mean()) > 0.95  # nearly every pixel saturates
    assert torch.equal(res[0][0], res[1][0]) and torch.equal(res[0][1], res[1][1])
    # the gradients sum the same nonzero terms over other fragment lists: equal to float rounding
    assert all(torch.allclose(a, b, rtol=1e-6, atol=1e-9) for a, b in zip(res[0][2], res[1][2]))


@KERNELS
def test_a_view_where_no_fragment_counts_renders_black_with_zero_gradients(kernel):
    """Gaussians on screen but too faint for any pixel to reach alpha 1/255: no fragment counts, the
    image is black and the backward pass gives zero gradients (it once indexed an empty fragment
    list)."""
    means, quats, scales, opac, colors, V, K, W, H = tiny_scene(n=6, seed=2)
    ps = [t.clone().requires_grad_(True) for t in (means, scales, colors)]
    faint = torch.full_like(opac, 1e-3)  # under 1/255 even at a footprint's centre
    out = rasterize(ps[0], quats, ps[1], faint, ps[2], V, K, W, H, kernel=kernel)
    assert out["visible"].any() and out["alpha"].abs().sum() == 0
    (out["rgb"].sum() + out["alpha"].sum()).backward()
    assert all(p.grad is not None and p.grad.abs().sum() == 0 for p in ps)
