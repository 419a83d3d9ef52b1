"""MedianGS and mean collapse, offsets at every time, chunked view renders."""

import numpy as np
import torch

from tests.helpers import fit_clip


def test_median_and_mean_of_constant_offsets_coincide(small_orbit):
    from geot2v.splat.static import collapse

    frames, gt = small_orbit
    fit, _ = fit_clip(frames[:9], gt.select(range(9)))
    const = (
        torch.full_like(fit.params["means"], 0.01),
        torch.zeros(len(fit.params["means"]), 4),
        torch.zeros_like(fit.params["means"]),
    )
    fit.offsets_at = lambda taus: tuple(torch.stack([c] * len(taus)) for c in const)
    a, b = collapse(fit, "median"), collapse(fit, "mean")
    assert torch.allclose(a["means"], fit.params["means"] + 0.01) and torch.allclose(
        a["means"], b["means"]
    )
    # the MedianGS quaternion follows the additive convention: normalize(q0) + median(dq)
    q0 = fit.params["quats"] / fit.params["quats"].norm(dim=-1, keepdim=True)
    assert torch.allclose(a["quats"], q0)


def test_median_is_robust_where_mean_is_not(small_orbit):
    from geot2v.splat.static import collapse

    frames, gt = small_orbit
    fit, _ = fit_clip(frames[:9], gt.select(range(9)))
    n = len(fit.params["means"])

    def offs(tau):  # one frame of 9 carries a big jump
        d = torch.full((n, 3), 1.0 if abs(tau - 0.5) < 1e-9 else 0.0)
        return d, torch.zeros(n, 4), torch.zeros(n, 3)

    fit.offsets_at = lambda taus: tuple(torch.stack(c) for c in zip(*(offs(t) for t in taus)))
    assert torch.allclose(collapse(fit, "median")["means"], fit.params["means"])
    assert torch.allclose(collapse(fit, "mean")["means"], fit.params["means"] + 1 / 9)


def test_offsets_at_all_times_are_the_offsets_of_each_time(small_orbit):
    """GaussianFit.offsets_at (several times' rows through the field per call, here in calls of just
    over three times' rows and of one time's) equals the per-time offsets stacked, and collapse and
    flexible built on them equal the per-time path."""
    from geot2v.splat.static import collapse, flexible

    frames, gt = small_orbit
    fit, _ = fit_clip(frames[:9], gt.select(range(9)))
    assert fit.deform_active
    taus = [fit.tau(t) for t in range(9)]
    n = len(fit.params["means"])
    at = fit.offsets_at(taus, rows=3 * n + 1)
    each = [torch.stack(c) for c in zip(*(fit.offsets(t) for t in taus))]
    assert [a.shape for a in at] == [(9, n, 3), (9, n, 4), (9, n, 3)]
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(at, each))
    # per time
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(fit.offsets_at(taus, rows=n), each))
    for agg in ("median", "mean"):
        got, want = collapse(fit, agg), collapse(fit, agg, offsets=tuple(each))
        assert all(torch.allclose(got[k], want[k], atol=1e-6) for k in got)
    for t in (0, 4, 8):
        got, want = flexible(fit, t, at), flexible(fit, t)
        assert all(torch.allclose(got[k], want[k], atol=1e-6) for k in got)


def test_views_rendered_in_chunks_are_the_views_rendered_one_by_one(small_orbit):
    """render_views draws its cameras through render_pack a chunk at a time: the same images as one
    render call per camera, for a static geometry and a per-frame (flexible) one, with a last chunk
    shorter than the others."""
    from geot2v.splat.render import render
    from geot2v.splat.static import collapse, flexible, render_views

    frames, gt = small_orbit
    fit, _ = fit_clip(frames[:9], gt.select(range(9)))
    K, T = gt.K[:9], gt.T_w2c[:9]
    H, W = frames.shape[1:3]
    sh = torch.cat([fit.params["sh0"], fit.params["shN"]], 1)
    op = torch.sigmoid(fit.params["opacities"])
    for geometry in (collapse(fit, "median"), lambda t: flexible(fit, t)):
        chunked = render_views(fit, geometry, K, T, (H, W), chunk=4)
        for t in range(9):
            g = geometry(t) if callable(geometry) else geometry
            with torch.no_grad():
                V1, K1 = (torch.as_tensor(a, dtype=torch.float32) for a in (T[t, :3, :4], K[t]))
                one = render(
                    g["means"], g["quats"], g["scales"], op, sh, fit.config.sh_degree, V1, K1, W, H
                )["rgb"]
            assert np.array_equal(chunked[t], one.clamp(0, 1).numpy()), t
        assert chunked.shape == (9, H, W, 3) and chunked.dtype == np.float32
