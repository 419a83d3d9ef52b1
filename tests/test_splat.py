"""The Gaussian stack: rasterizer vs brute force, gradients, deformation field, trainer, proxies."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from geot2v.splat.raster_torch import ALPHA_MAX, ALPHA_MIN, EPS2D, T_MIN, project_gaussians, quat_to_rotmat, rasterize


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


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rasterizer_matches_brute_force(seed):
    s = tiny_scene(seed=seed)
    out = rasterize(*s)
    ref_img, ref_acc = brute_force(*s)
    assert torch.allclose(out["rgb"], ref_img, atol=1e-9)
    assert torch.allclose(out["alpha"], ref_acc, atol=1e-9)
    assert out["alpha"].max() <= 1


def test_rasterizer_gradcheck():
    means, quats, scales, opac, colors, V, K, W, H = tiny_scene(n=5, seed=3)
    m = means.clone().requires_grad_(True)
    c = colors.clone().requires_grad_(True)
    o = opac.clone().requires_grad_(True)
    s = scales.clone().requires_grad_(True)

    def f(m, c, o, s):
        r = rasterize(m, quats, s, o, c, V, K, W, H)
        return r["rgb"].sum(-1), r["alpha"]

    assert torch.autograd.gradcheck(f, (m, c, o, s), eps=1e-6, atol=1e-5, rtol=1e-4)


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


def test_behind_camera_and_offscreen_are_culled():
    means = torch.tensor([[0.0, 0, -2], [500.0, 0, 2]])
    out = rasterize(means, torch.tensor([[1.0, 0, 0, 0]] * 2), torch.full((2, 3), 0.1), torch.ones(2),
                    torch.ones(2, 3), torch.eye(4)[:3], torch.tensor([[50.0, 0, 16], [0, 50, 16], [0, 0, 1]]), 32, 32)
    assert out["alpha"].sum() == 0 and (out["radii"] == 0).all()


def test_deform_field_shapes_and_skip():
    from geot2v.splat.deform import DeformField, positional_encoding

    f = DeformField()
    assert f.in_dim == 63 + 21  # xyz: 3 + 3*2*10, t: 1 + 1*2*10 (A6: 10 frequencies, raw included)
    assert len(f.layers) == 8 and f.layers[5].in_features == 256 + 84 and f.layers[4].in_features == 256
    x = torch.randn(7, 3, requires_grad=True)
    d_xyz, d_rot, d_s = f(x, torch.rand(7, 1))
    assert d_xyz.shape == (7, 3) and d_rot.shape == (7, 4) and d_s.shape == (7, 3)
    d_xyz.sum().backward()
    assert x.grad is None  # canonical xyz is detached at the MLP input (A6)
    pe = positional_encoding(torch.tensor([[0.5]]), 2)
    assert torch.allclose(pe, torch.tensor([[0.5, math.sin(0.5), math.sin(1.0), math.cos(0.5), math.cos(1.0)]]))


def test_expon_lr():
    from geot2v.splat.train import expon_lr

    assert math.isclose(expon_lr(0, 1e-3, 1e-5, 100), 1e-3)
    assert math.isclose(expon_lr(50, 1e-3, 1e-5, 100), 1e-4, rel_tol=1e-9)
    assert math.isclose(expon_lr(500, 1e-3, 1e-5, 100), 1e-5)
    assert expon_lr(0, 1e-3, 1e-5, 100, delay_mult=0.01, delay_steps=10) == pytest.approx(1e-5)


def _fit(frames, gt, **kw):
    from geot2v.camera.oracle import OracleCameras
    from geot2v.splat.train import Trainer, TrainConfig

    cams = OracleCameras(max_points=800).estimate(frames, None, gt)
    base = dict(iterations=60, warmup=30, densify_from=10, densify_every=20, densify_until=50, sh_degree=1,
                sh_increase_every=30, deform_width=32, deform_depth=4)
    cfg = dataclasses.replace(TrainConfig(), **(base | kw))
    return Trainer(cfg).fit(frames, cams.K, cams.T_w2c, cams.points, cams.colors), cams


def test_trainer_reduces_loss_and_is_seeded(small_orbit):
    frames, gt = small_orbit
    fit, _ = _fit(frames[:9], gt.select(range(9)))
    fit2, _ = _fit(frames[:9], gt.select(range(9)))
    assert fit.history[-1]["loss"] < 0.6 * _initial_loss(frames[:9], gt.select(range(9)))
    assert torch.equal(fit.params["means"], fit2.params["means"])
    assert fit.deform_active and fit.timings["deform_s"] > 0


def _initial_loss(frames, gt):
    fit, _ = _fit(frames, gt, iterations=1, warmup=0)
    return fit.history[-1]["loss"]


def test_static_fit_has_no_deformation(small_orbit):
    from geot2v.splat.static import collapse

    frames, gt = small_orbit
    fit, _ = _fit(frames[:9], gt.select(range(9)), deform=False)
    assert not fit.deform_active and fit.field is None
    med = collapse(fit)
    assert torch.allclose(med["means"], fit.params["means"])


def test_median_and_mean_of_constant_offsets_coincide(small_orbit):
    from geot2v.splat.static import collapse

    frames, gt = small_orbit
    fit, _ = _fit(frames[:9], gt.select(range(9)))
    const = (torch.full_like(fit.params["means"], 0.01), torch.zeros(len(fit.params["means"]), 4),
             torch.zeros_like(fit.params["means"]))
    fit.offsets = lambda tau: const
    a, b = collapse(fit, "median"), collapse(fit, "mean")
    assert torch.allclose(a["means"], fit.params["means"] + 0.01) and torch.allclose(a["means"], b["means"])
    # the MedianGS quaternion follows the additive convention: normalize(q0) + median(dq)
    q0 = fit.params["quats"] / fit.params["quats"].norm(dim=-1, keepdim=True)
    assert torch.allclose(a["quats"], q0)


def test_median_is_robust_where_mean_is_not(small_orbit):
    from geot2v.splat.static import collapse

    frames, gt = small_orbit
    fit, _ = _fit(frames[:9], gt.select(range(9)))
    n = len(fit.params["means"])

    def offs(tau):  # one frame of 9 carries a big jump
        d = torch.full((n, 3), 1.0 if abs(tau - 0.5) < 1e-9 else 0.0)
        return d, torch.zeros(n, 4), torch.zeros(n, 3)

    fit.offsets = offs
    assert torch.allclose(collapse(fit, "median")["means"], fit.params["means"])
    assert torch.allclose(collapse(fit, "mean")["means"], fit.params["means"] + 1 / 9)


def test_ply_is_standard(tmp_path, small_orbit):
    from geot2v.io.ply import read_ply_header, write_ply

    frames, gt = small_orbit
    fit, _ = _fit(frames[:5], gt.select(range(5)))
    write_ply(tmp_path / "g.ply", fit)
    n, props = read_ply_header(tmp_path / "g.ply")
    assert n == len(fit.params["means"])
    n_rest = 3 * ((fit.config.sh_degree + 1) ** 2 - 1)
    assert props[:6] == ["x", "y", "z", "nx", "ny", "nz"] and props[-1] == "rot_3"
    assert sum(p.startswith("f_rest_") for p in props) == n_rest


def test_opacity_reset_caps_opacity(small_orbit):
    """A6 / 3DGS: every 3,000 iterations opacities are capped at 0.01 (here every 20, the last step)."""
    frames, gt = small_orbit
    fit, _ = _fit(frames[:9], gt.select(range(9)), iterations=20, warmup=20, densify_until=0, opacity_reset_every=20)
    op = torch.sigmoid(fit.params["opacities"])
    assert op.max() <= 0.01 + 1e-6 and op.min() > 0


def test_a_collapsed_fit_fails_with_a_reason(small_orbit):
    """Pruning that removes (nearly) every Gaussian stops the fit with a recorded reason, never a
    crash inside the rasterizer (seen on the GPU: 19k -> 3 Gaussians, then SIGFPE)."""
    from geot2v.errors import StageFailed

    frames, gt = small_orbit
    with pytest.raises(StageFailed, match="collapsed"):
        _fit(frames[:9], gt.select(range(9)), iterations=40, warmup=40, densify_from=10, densify_every=20,
             densify_until=40, min_opacity=1.0)  # every opacity is below 1: all pruned at iteration 20


def test_deformation_start_at_the_opacity_reset_keeps_the_scene(small_orbit):
    """A6 starts the deformation field and resets the opacities at the same iteration (3,000). The
    field's scale offsets then spike for ~20 steps (benchmarks/RESULTS.md); the reference trainer
    survives that because its screen-size prune never fires (3DGS zeroes the radius statistic before
    reading it). With that prune active, the same schedule loses most of the scene; as in the
    reference (our default), it keeps it."""
    frames, gt = small_orbit
    sched = dict(iterations=80, warmup=40, opacity_reset_every=40, densify_from=10, densify_every=10, densify_until=80)
    kept, n0 = [], None
    for screen in (None, 20.0):
        fit, cams = _fit(frames[:9], gt.select(range(9)), max_screen_size=screen, **sched)
        n0 = len(cams.points)
        kept.append(len(fit.params["means"]) / n0)
    assert kept[0] > 0.5, kept
    assert kept[1] < 0.5 * kept[0], kept
