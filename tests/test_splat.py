"""The Gaussian stack: rasterizer vs brute force, gradients, deformation field, trainer, proxies."""

import contextlib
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


@pytest.mark.parametrize("seed", [4, 5])
def test_faint_and_elongated_gaussians_match_brute_force(seed):
    """Fragments are generated only inside the box outside which alpha < 1/255 (tighter than the
    3-sigma square for faint or elongated Gaussians): nothing that the dense reference draws is cut."""
    means, quats, scales, opac, colors, V, K, W, H = tiny_scene(n=16, seed=seed)
    g = torch.Generator().manual_seed(seed)
    scales = scales * torch.tensor([4.0, 0.3, 1.0], dtype=scales.dtype)  # elongated, at random orientations
    opac = torch.logspace(-2.5, 0, 16, dtype=opac.dtype)[torch.randperm(16, generator=g)]  # 0.003 .. 1
    s = (means, quats, scales, opac, colors, V, K, W, H)
    out = rasterize(*s)
    ref_img, ref_acc = brute_force(*s)
    assert ref_acc.sum() > 0
    assert torch.allclose(out["rgb"], ref_img, atol=1e-9)
    assert torch.allclose(out["alpha"], ref_acc, atol=1e-9)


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
    assert len(f.weights) == 8 + 1  # 8 hidden layers + the three heads as one (256 x 10) layer
    assert f.weights[5].shape == (1, 256 + 84, 256) and f.weights[4].shape == (1, 256, 256)  # skip at layer 4
    assert f.weights[-1].shape == (1, 256, 10)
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
    from geot2v.splat.train import TrainConfig, Trainer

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


@pytest.mark.parametrize("before", [False, True])
def test_a_fit_runs_deterministic_and_restores_torchs_setting(small_orbit, before):
    from geot2v.camera.oracle import OracleCameras
    from geot2v.splat.train import FitJob, TrainConfig, Trainer

    frames, gt = small_orbit
    cams = OracleCameras(max_points=200).estimate(frames[:5], None, gt.select(range(5)))
    seen = []
    cfg = dataclasses.replace(TrainConfig(), iterations=2, warmup=5, sh_degree=0, deform=False, deterministic=True)
    was, was_warn = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(before)
    try:
        Trainer(cfg).fit_pack([FitJob(frames[:5], cams.K, cams.T_w2c, cams.points, cams.colors)],
                              progress=lambda *a: seen.append(torch.are_deterministic_algorithms_enabled()))
        assert seen == [True] and torch.are_deterministic_algorithms_enabled() == before
    finally:
        torch.use_deterministic_algorithms(was, warn_only=was_warn)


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
    fit.offsets_at = lambda taus: tuple(torch.stack([c] * len(taus)) for c in const)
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

    fit.offsets_at = lambda taus: tuple(torch.stack(c) for c in zip(*(offs(t) for t in taus)))
    assert torch.allclose(collapse(fit, "median")["means"], fit.params["means"])
    assert torch.allclose(collapse(fit, "mean")["means"], fit.params["means"] + 1 / 9)


def test_offsets_at_all_times_are_the_offsets_of_each_time(small_orbit):
    """GaussianFit.offsets_at (several times' rows through the field per call, here in calls of just over
    three times' rows and of one time's) equals the per-time offsets stacked, and collapse and flexible
    built on them equal the per-time path."""
    from geot2v.splat.static import collapse, flexible

    frames, gt = small_orbit
    fit, _ = _fit(frames[:9], gt.select(range(9)))
    assert fit.deform_active
    taus = [fit.tau(t) for t in range(9)]
    n = len(fit.params["means"])
    at = fit.offsets_at(taus, rows=3 * n + 1)
    each = [torch.stack(c) for c in zip(*(fit.offsets(t) for t in taus))]
    assert [a.shape for a in at] == [(9, n, 3), (9, n, 4), (9, n, 3)]
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(at, each))
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(fit.offsets_at(taus, rows=n), each))  # per time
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
    fit, _ = _fit(frames[:9], gt.select(range(9)))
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
                one = render(g["means"], g["quats"], g["scales"], op, sh, fit.config.sh_degree, V1, K1, W, H)["rgb"]
            assert np.array_equal(chunked[t], one.clamp(0, 1).numpy()), t
        assert chunked.shape == (9, H, W, 3) and chunked.dtype == np.float32


def test_ply_is_standard(tmp_path, small_orbit):
    from geot2v.io.ply import read_ply_header, write_ply
    from geot2v.splat.static import collapse

    frames, gt = small_orbit
    fit, _ = _fit(frames[:5], gt.select(range(5)))
    write_ply(tmp_path / "g.ply", fit.params, collapse(fit, "median"))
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


def test_packed_field_is_independent_fields():
    """A field of B clips is B MLPs: clip b's output depends only on its own weights and input, and
    its initialisation only on its own seed (not on the pack it is in)."""
    from geot2v.splat.deform import DeformField

    pack = DeformField(4, 32, batch=3, seeds=[5, 0, 5])
    alone = DeformField(4, 32, batch=1, seeds=[0])
    x, t = torch.randn(3, 11, 3), torch.rand(3, 1, 1)
    out = pack(x, t)
    ref = alone(x[1], t[1].expand(11, 1))
    for o, r in zip(out, ref):
        assert torch.allclose(o[1], r, atol=1e-6)
    assert torch.equal(pack(x, t)[0][0], pack(x[[0, 0, 0]], t[[0, 0, 0]])[0][2])  # seeds 5 and 5: same MLP
    sel = pack.select(1)
    assert all(torch.equal(a, b) for a, b in zip(sel(x[1], t[1].expand(11, 1)), alone(x[1], t[1].expand(11, 1))))
    # the output layer is the three heads: d_mu 3, d_q 4, d_s 3
    assert [o.shape[-1] for o in out] == [3, 4, 3]


def test_a_field_with_zero_output_scale_starts_as_the_identity_and_still_learns():
    from geot2v.splat.deform import DeformField

    f = DeformField(4, 32, out_scale=0.0)
    x, t = torch.randn(20, 3), torch.rand(20, 1)
    out = f(x, t)
    assert all(torch.equal(o, torch.zeros_like(o)) for o in out)
    sum(o.square().sum() + o.sum() for o in out).backward()
    assert f.weights[-1].grad.abs().sum() > 0 and f.biases[-1].grad.abs().sum() > 0
    ref = DeformField(4, 32)  # the default law: nonzero offsets from the start
    assert float(torch.cat(ref(x, t), -1).detach().abs().mean()) > 1e-3


def test_the_folded_batched_mlp_equals_each_clips_own_mlp():
    """The two layouts of a packed field are one function: the batched one (CUDA's: biases folded into
    matmuls over zero-padded widths, a constant-one column carried through every layer) and the per-clip
    one (the CPU's, and CUDA's for ragged packs: addmm over each clip's real rows) give the same offsets
    and weight gradients in float64, the per-clip one zero offsets on padding rows; inside the folded
    layout the constant column is exactly 1 and the padding exactly 0 after every layer."""
    from geot2v.splat.deform import DeformField

    torch.manual_seed(0)
    f = DeformField(4, 32, batch=3, seeds=[1, 2, 3]).double()
    counts = [40, 7, 23]
    x, t = torch.randn(3, 40, 3, dtype=torch.float64), torch.rand(3, 1, 1, dtype=torch.float64)
    w = torch.randn(3, 40, 10, dtype=torch.float64)
    valid = (torch.arange(40)[None] < torch.tensor(counts)[:, None])[..., None]

    def run(batched):
        f.zero_grad()
        out = f._mlp_folded(f.encode(x, t, folded=True)) if batched else torch.cat(f(x, t, counts=counts), -1)
        (out * w * valid).sum().backward()
        return out, [p.grad.clone() for p in f.parameters()]

    batched, g_batched = run(True)
    ragged, g_ragged = run(False)
    assert f.last_path == "per-clip"  # the CPU's layout
    assert torch.allclose(ragged * valid, batched * valid, atol=1e-12)
    assert torch.equal(ragged * ~valid, torch.zeros_like(ragged))
    assert all(torch.allclose(a, b, atol=1e-10) for a, b in zip(g_ragged, g_batched))
    mats = f._folded(torch.float64)
    assert f.encoded_dim == 88 and [m.shape[2] for m in mats] == [40] * 4 + [16]  # 84 + 1 -> 88, 32 + 1 -> 40
    h = xa = f.encode(x, t, folded=True)
    for i, m in enumerate(mats[:-1]):
        h = torch.relu(torch.bmm(h, m))
        assert torch.equal(h[..., 32], torch.ones_like(h[..., 32])) and not h[..., 33:].any()
        if i == f.skip:
            h = torch.cat([xa, h], -1)
    # a pack that lost a clip (the trainer swaps in its survivors' parameters): still one function
    keep = [0, 2]
    with torch.no_grad():
        for ps in (f.weights, f.biases):
            for i in range(len(ps)):
                ps[i] = torch.nn.Parameter(ps[i][keep].clone())
    f.batch = len(keep)
    folded = f._mlp_folded(f.encode(x[keep], t[keep], folded=True))
    assert torch.allclose(folded, torch.cat(f(x[keep], t[keep]), -1), atol=1e-12)
    assert torch.allclose(folded, batched[keep], atol=1e-12)


def test_the_per_clip_mlp_is_chosen_where_it_is_the_cheaper(monkeypatch):
    """The per-clip layout is taken where it is the cheaper: always on the CPU; on CUDA when the padding's
    arithmetic outweighs its extra launches, by padding rows per clip against the measured break-even of
    the matmul precision (bf16 tolerates the most padding, fp32 the least)."""
    from geot2v.splat.deform import DeformField

    f = DeformField(2, 8, batch=2)
    near = [30_000] + [25_000] * 15  # a pack of 16 copies that drifted apart: 4,688 padding rows per clip
    far = [90_000] + [20_000] * 4  # clips of unequal size: 56,000 per clip
    assert not f.per_clip([25_000] * 16, 25_000, "cuda")  # no padding: batched
    assert f.per_clip([10], 20, "cuda")  # one clip: addmm, the bias in cuBLAS's epilogue
    assert all(f.per_clip(c, max(c), "cpu") for c in (near, [40, 40, 38], [10]))  # the CPU: always
    was = torch.backends.cuda.matmul.allow_tf32
    try:
        torch.backends.cuda.matmul.allow_tf32 = False
        assert f.per_clip(near, 30_000, "cuda")  # fp32: 3,000 rows per clip
        torch.backends.cuda.matmul.allow_tf32 = True
        assert not f.per_clip(near, 30_000, "cuda") and f.per_clip(far, 90_000, "cuda")  # TF32: 15,000
        monkeypatch.setattr(torch, "is_autocast_enabled", lambda *a: True)
        monkeypatch.setattr(torch, "get_autocast_dtype", lambda *a: torch.bfloat16)
        assert not f.per_clip(near, 30_000, "cuda") and f.per_clip(far, 90_000, "cuda")  # bf16: 48,000
        assert not f.per_clip([60_000] + [20_000] * 4, 60_000, "cuda")  # 32,000 per clip: batched in bf16 only
        torch.backends.cuda.matmul.allow_tf32 = False
        monkeypatch.setattr(torch, "is_autocast_enabled", lambda *a: False)
        assert f.per_clip([60_000] + [20_000] * 4, 60_000, "cuda")
    finally:
        torch.backends.cuda.matmul.allow_tf32 = was


def _jobs(small_orbit, small_lateral):
    from geot2v.camera.oracle import OracleCameras
    from geot2v.splat.train import FitJob

    out = []
    for (frames, gt), n in ((small_orbit, 800), (small_lateral, 500)):
        frames, gt = frames[:9], gt.select(range(min(9, len(frames))))
        cams = OracleCameras(max_points=n).estimate(frames, None, gt)
        out.append(FitJob(frames, cams.K, cams.T_w2c, cams.points, cams.colors))
    return out


def _behind_first_camera(T_w2c, n: int = 300) -> np.ndarray:
    """``n`` points in a blob 5 units behind the first camera (along its optical axis): a scene no
    camera of a forward-moving clip ever sees."""
    from geot2v.geometry import camera_centers

    behind = camera_centers(T_w2c[:1, :3])[0] - 5.0 * T_w2c[0, :3, :3][2]
    return (behind + np.random.default_rng(0).normal(0, 0.2, (n, 3))).astype(np.float32)


@pytest.fixture(scope="module")
def eager_pack(small_orbit, small_lateral):
    """The two fixture clips' jobs and their eager fp32 pack fit at ``_pack_cfg()`` (deterministic: fitted
    once for the tests that compare against it, which only read it)."""
    from geot2v.splat.train import Trainer

    jobs = _jobs(small_orbit, small_lateral)
    return jobs, Trainer(_pack_cfg()).fit_pack(jobs)


def _pack_cfg(**kw):
    from geot2v.splat.train import TrainConfig

    base = dict(iterations=60, warmup=30, densify_from=10, densify_every=20, densify_until=50, sh_degree=1,
                sh_increase_every=30, deform_width=32, deform_depth=4)
    return dataclasses.replace(TrainConfig(), **(base | kw))


def test_the_benchmarked_mlp_layouts_are_the_trainers_field():
    """``bench_gpu_components.py`` times the packed MLP in its earlier batched layout (baddbmm), clip by
    clip and with bias + ReLU fused into the matmul (its own autograd function); a timing means something
    only if the function is the field's: the same outputs and weight gradients as the batched path, in
    float64."""
    import importlib.util
    from pathlib import Path

    from geot2v.splat.deform import DeformField

    path = Path(__file__).parents[1] / "benchmarks" / "bench_gpu_components.py"
    spec = importlib.util.spec_from_file_location("bench_gpu_components", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    torch.manual_seed(0)
    f = DeformField(4, 32, batch=2, seeds=[1, 2]).double()
    xyz, tau = torch.randn(2, 30, 3, dtype=torch.float64), torch.rand(2, 1, 1, dtype=torch.float64)
    w = torch.randn(2, 30, 10, dtype=torch.float64)

    def run(layout):
        f.zero_grad()
        if layout == "bmm":  # the trainer's batched path (on CUDA f(...) takes it for a pack without padding)
            out = f._mlp_folded(f.encode(xyz, tau, folded=True))
        else:
            out = bench._mlp_variant(f, f.encode(xyz, tau), layout)
        (out * w).sum().backward()
        return out, [p.grad.clone() for p in f.parameters()]

    ref, g_ref = run("bmm")
    for layout in ("badd", "clip", "fused"):
        out, g = run(layout)
        assert torch.allclose(out, ref, atol=1e-12), layout
        assert all(torch.allclose(a, b, atol=1e-10) for a, b in zip(g, g_ref)), layout


def test_a_clip_fits_the_same_alone_and_in_a_pack(eager_pack):
    """Packing changes no clip's fit. Without densification (fixed shapes; warm-up and deformation
    steps): the largest clip, which needs no padding, bit-identical; the padded one to float
    rounding (CPU kernels vectorise differently at other lengths). With densification, whose
    thresholds may amplify that rounding a little: the same loss and size within 1-2%."""
    from geot2v.splat.train import Trainer

    jobs, packed_full = eager_pack
    tr = Trainer(_pack_cfg(iterations=34, warmup=30, densify_from=100))
    alone = [tr.fit_pack([j])[0] for j in jobs]
    packed = tr.fit_pack(jobs)
    assert len(jobs[0].points) > len(jobs[1].points)
    for a, p, exact in zip(alone, packed, (True, False)):
        # Adam (eps 1e-15) turns rounding-sized gradient differences into step-sized ones: 1e-4 after 34 steps
        same = torch.equal if exact else (lambda u, v: torch.allclose(u, v, rtol=1e-3, atol=5e-4))
        assert all(same(a.params[k], p.params[k]) for k in a.params)
        assert all(same(u, v) for u, v in zip(a.field.state_dict().values(), p.field.state_dict().values()))
        assert p.timings["clips_in_pack"] == 2
    tr = Trainer(_pack_cfg())
    alone = [tr.fit_pack([j])[0] for j in jobs]
    for a, p in zip(alone, packed_full):
        assert abs(len(a.params["means"]) / len(p.params["means"]) - 1) < 0.02
        assert abs(a.history[-1]["loss"] / p.history[-1]["loss"] - 1) < 0.01, (a.history[-1], p.history[-1])


def test_a_bf16_mlp_runs_in_bf16_throughout(monkeypatch):
    """Under bf16 autocast the field's MLP is the all-bf16 computation: the per-clip path (the CPU's) bit
    for bit, its skip concatenation [encoding, hidden] staying bf16 (autocast's cat would promote it to
    fp32: a 332-wide fp32 copy of every row, and of its gradient, for nothing); the folded batched path
    (CUDA's) in bf16 too, to bf16 rounding of the same function."""
    import torch

    from geot2v.splat.deform import DeformField

    f = DeformField(batch=2, seeds=[0, 1])
    xyz, tau = torch.randn(2, 300, 3, generator=torch.Generator().manual_seed(0)), torch.full((2, 1, 1), 0.3)
    cats, cat = [], torch.cat
    monkeypatch.setattr(torch, "cat", lambda ts, *a, **k: cats.append(cat(ts, *a, **k)) or cats[-1])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = torch.cat(f(xyz, tau), -1)
        folded = f._mlp_folded(f.encode(xyz, tau, folded=True).bfloat16())
    skip = [c for c in cats if c.shape[-1] in (f.in_dim + f.width, f.encoded_dim + 264)]
    assert len(skip) == 3 and all(c.dtype == torch.bfloat16 for c in skip) and folded.dtype == torch.bfloat16  # 2 clips + 1
    x = f.encode(xyz, tau).bfloat16()
    for b in range(2):
        h = x[b]
        for i in range(f.depth):
            h = torch.relu(torch.addmm(f.biases[i][b].bfloat16(), h, f.weights[i][b].bfloat16()))
            if i == f.skip:
                h = cat([x[b], h], -1)
        assert torch.equal(out[b], torch.addmm(f.biases[-1][b].bfloat16(), h, f.weights[-1][b].bfloat16()))
    assert torch.allclose(folded.float(), out.float(), rtol=0.05, atol=0.02)
    assert not torch.equal(folded.float(), f._mlp_folded(f.encode(xyz, tau, folded=True)))  # really bf16


def test_a_bf16_mlp_fit_stays_near_the_fp32_fit(eager_pack):
    """``bf16`` runs the deformation MLP under bf16 autocast (here on the CPU): the fit really
    changes (not bit-identical to fp32), its parameters and field stay fp32, and its loss and
    size stay within 2% of the fp32 fit's."""
    from geot2v.splat.train import Trainer

    jobs, fp32 = eager_pack
    bf16 = Trainer(_pack_cfg(bf16=True)).fit_pack(jobs)
    for a, b in zip(fp32, bf16):
        assert not all(torch.equal(u, v) for u, v in zip(a.field.state_dict().values(), b.field.state_dict().values()))
        assert all(v.dtype == torch.float32 for v in list(b.params.values()) + list(b.field.state_dict().values()))
        assert abs(len(a.params["means"]) / len(b.params["means"]) - 1) < 0.02
        assert abs(a.history[-1]["loss"] / b.history[-1]["loss"] - 1) < 0.02, (a.history[-1], b.history[-1])


def test_a_failing_clip_leaves_the_rest_of_its_pack(small_orbit):
    """A clip whose fit collapses is reported as failed and leaves the pack; the other clip carries
    on to exactly the fit it gets alone (it is the larger one, so it was never padded)."""
    from geot2v.camera.oracle import OracleCameras
    from geot2v.errors import StageFailed
    from geot2v.splat.train import FitJob, Trainer

    frames, gt = small_orbit
    cams = OracleCameras(max_points=800).estimate(frames, None, gt)
    good = FitJob(frames, cams.K, cams.T_w2c, cams.points, cams.colors)
    # 20 points tens of units apart: their initial scales exceed 0.1 x the scene extent, so the first
    # prune after the opacity reset removes every one of them
    far = np.random.default_rng(0).uniform(-40, 40, (20, 3)).astype(np.float32)
    bad = FitJob(frames[:9], cams.K[:9], cams.T_w2c[:9], far, np.full((20, 3), 128, np.uint8))
    tr = Trainer(_pack_cfg(iterations=25, warmup=30, densify_from=10, densify_every=10, densify_until=25,
                           opacity_reset_every=15))
    res = tr.fit_pack([bad, good])
    assert isinstance(res[0], StageFailed) and "collapsed" in str(res[0].reason) and "of 20 at iteration 20" in str(res[0].reason)
    alone = tr.fit_pack([good])[0]
    assert all(torch.equal(alone.params[k], res[1].params[k]) for k in alone.params)
    assert res[1].history == alone.history


def test_a_fit_that_draws_nothing_fails_with_a_reason(small_lateral):
    """Gaussians that no training camera sees get no gradient and can never come back: after 100
    such iterations the fit stops with a recorded reason (it used to run on, skipping every step,
    and return an empty scene as if it were a fit)."""
    from geot2v.camera.oracle import OracleCameras
    from geot2v.errors import StageFailed
    from geot2v.splat.train import Trainer

    frames, gt = small_lateral
    cams = OracleCameras(max_points=300).estimate(frames, None, gt)
    pts = _behind_first_camera(cams.T_w2c)
    cfg = _pack_cfg(iterations=120, warmup=1000, densify_from=1000)
    with pytest.raises(StageFailed, match="no Gaussian was visible"):
        Trainer(cfg).fit(frames, cams.K, cams.T_w2c, pts, cams.colors[:300])


def test_a_clip_dropped_between_densifications_leaves_the_others_statistics(small_orbit, small_lateral):
    """A clip that fails at a visibility check (iteration 100) between two densifications (60, 120)
    leaves the pack; the other clip's gradient statistics since 60 are kept, so its fit stays the
    fit it gets alone."""
    from geot2v.camera.oracle import OracleCameras
    from geot2v.errors import StageFailed
    from geot2v.splat.train import FitJob, Trainer

    frames, gt = small_orbit
    cams = OracleCameras(max_points=800).estimate(frames, None, gt)
    good = FitJob(frames, cams.K, cams.T_w2c, cams.points, cams.colors)
    lf, lgt = small_lateral
    lc = OracleCameras(max_points=300).estimate(lf, None, lgt)
    bad = FitJob(lf, lc.K, lc.T_w2c, _behind_first_camera(lc.T_w2c), lc.colors[:300])
    tr = Trainer(_pack_cfg(iterations=130, warmup=1000, densify_from=10, densify_every=60, densify_until=130))
    res = tr.fit_pack([bad, good])
    assert isinstance(res[0], StageFailed) and "up to 100" in str(res[0].reason)
    alone = tr.fit_pack([good])[0]
    # the same densification (resetting the survivor's statistics at the drop gave 1,534 Gaussians
    # instead of 1,652), and the same values to rounding (the second row of a pack is not vector-
    # aligned like a clip alone: ~1e-5 here)
    assert len(alone.params["means"]) == len(res[1].params["means"])
    assert all(torch.allclose(alone.params[k], res[1].params[k], rtol=1e-3, atol=1e-4) for k in alone.params)


def test_profile_pack_gives_each_clip_thread_its_share_of_the_cores():
    """While the clips' own stages run on threads, each thread's torch and OpenCV kernels use its share
    of the cores (not every core each); afterwards the process has all of them back."""
    import cv2
    import torch

    from geot2v.profile import profile_pack

    was, cv_was = torch.get_num_threads(), cv2.getNumThreads()
    try:
        torch.set_num_threads(4)
        cv2.setNumThreads(4)

        def clip(k):
            return {"torch": torch.get_num_threads(), "cv2": cv2.getNumThreads()}
            yield  # a generator, as Profiler.steps

        assert profile_pack([(None, clip(k)) for k in range(2)]) == [{"torch": 2, "cv2": 2}] * 2
        assert (torch.get_num_threads(), cv2.getNumThreads()) == (4, 4)
        assert profile_pack([(None, clip(0))]) == [{"torch": 4, "cv2": 4}]  # one clip: no threads, every core
    finally:
        torch.set_num_threads(was)
        cv2.setNumThreads(cv_was)


def test_profile_pack_runs_the_clips_own_stages_on_threads_in_order():
    """profile_pack's per-clip stages (here: generators that finish before any fit) run on several
    threads; results keep the order of the items, and a clip that raises is that clip's result only."""
    import threading

    from geot2v.profile import profile_pack

    seen, barrier = [], threading.Barrier(3, timeout=10)

    def clip(k):
        barrier.wait()  # all three are in flight at once, or this times out (BrokenBarrierError)
        seen.append(threading.current_thread().name)
        if k == 1:
            raise ValueError("clip 1 is broken")
        return {"clip": k}
        yield  # a generator, as Profiler.steps

    res = profile_pack([(None, clip(k)) for k in range(3)], threads=3)
    assert res[0] == {"clip": 0} and res[2] == {"clip": 2}
    assert isinstance(res[1], ValueError) and "broken" in str(res[1])
    assert len(set(seen)) == 3


class _NoHostSync:
    """A dispatch mode that fails on the operations a CUDA graph capture refuses or that read the device
    from the host: a scalar read (``.item()``, ``int()``, ``bool()``), ``nonzero`` and the shapes it
    decides (boolean indexing, ``masked_select``, ``unique``), and a tensor made from host values
    (``torch.tensor``, a host-to-device copy on CUDA)."""

    REFUSED = {"aten._local_scalar_dense.default", "aten.nonzero.default", "aten.lift_fresh.default",
               "aten.masked_select.default", "aten._unique2.default", "aten.unique_dim.default"}

    _paused = [False]

    def __new__(cls, checking: bool = True):
        from torch.utils._python_dispatch import TorchDispatchMode

        class Mode(TorchDispatchMode):
            def __torch_dispatch__(self, func, types, args=(), kwargs=None):
                name = str(func)
                bool_index = name.startswith(("aten.index.", "aten.index_put")) and any(
                    isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in (args[1] or []) if i is not None)
                if checking and not cls._paused[0] and (name in cls.REFUSED or bool_index):
                    raise AssertionError(f"{name} inside a captured piece: a CUDA graph cannot hold it")
                return func(*args, **(kwargs or {}))

        return Mode()

    @classmethod
    @contextlib.contextmanager
    def paused(cls):
        """No check inside (a piece that runs on the CPU only, as the reference rasterizer)."""
        was, cls._paused[0] = cls._paused[0], True
        try:
            yield
        finally:
            cls._paused[0] = was


def _eager_graph_capture(captures: list, check_sync: bool = True):
    """A CPU stand-in for ``torch.cuda.make_graphed_callables`` with its semantics: the sample arguments
    are the capture's static inputs (each call copies its arguments into them unless it passes the very
    tensors), the outputs come back detached from one autograd node, and its backward returns the
    gradients of every sample argument that requires grad (the parameters among them). With
    ``check_sync`` the captured callable runs under :class:`_NoHostSync`, as a capture would refuse."""

    def make(fn, sample, num_warmup_iters=3, allow_unused_input=False):
        captures.append(sample)

        class Graphed(torch.autograd.Function):
            @staticmethod
            def forward(ctx, *inputs):
                for s, x in zip(sample, inputs):
                    if s.data_ptr() != x.data_ptr():
                        s.copy_(x)
                with torch.enable_grad(), _NoHostSync(check_sync):
                    ctx.outs = fn(*sample)
                return tuple(o.detach() for o in ctx.outs)

            @staticmethod
            def backward(ctx, *grads):
                pairs = [(o, g) for o, g in zip(ctx.outs, grads) if o.requires_grad and g is not None]
                wrt = [s for s in sample if s.requires_grad]
                got = iter(torch.autograd.grad([o for o, _ in pairs], wrt, [g for _, g in pairs],
                                               allow_unused=allow_unused_input))
                return tuple(next(got) if s.requires_grad else None for s in sample)

        return lambda *args: Graphed.apply(*args)

    return make


def test_the_graphed_step_gives_the_eager_fit(monkeypatch, eager_pack):
    """``cuda_graphs``: each iteration's forward (deformed Gaussians, render, loss) is one captured piece, and
    the densification reads the screen gradient from the render's probe instead of the projected centres'
    retained gradient (a CPU stand-in of the capture): a pack of two fits as the eager pack bit for bit;
    the step is captured again exactly where its shapes or its path change (densification, opacity reset,
    SH band, deformation start); and, but for the reference rasterizer (which sizes its fragments on the
    host; the GPU's step holds gsplat's kernels and the tile lists, checked on their own), nothing in the
    step is what a CUDA capture refuses."""
    from geot2v.splat import train

    jobs, eager = eager_pack
    cfg = _pack_cfg()
    captures: list = []
    monkeypatch.setattr(torch.cuda, "make_graphed_callables", _eager_graph_capture(captures))
    on_cuda = train._step_graph
    monkeypatch.setattr(train, "_step_graph", lambda c, _dev: on_cuda(c, "cuda"))
    render = train.render_pack

    def reference_render(*a, **k):
        with _NoHostSync.paused():
            return render(*a, **k)

    monkeypatch.setattr(train, "render_pack", reference_render)
    cfg = dataclasses.replace(cfg, cuda_graphs=True)
    assert train._step_graph(dataclasses.replace(cfg, cuda_graphs=False), "cpu") is None
    graphed = train.Trainer(cfg).fit_pack(jobs)
    for a, g in zip(eager, graphed):
        assert all(torch.equal(a.params[k], g.params[k]) for k in a.params)
        assert all(torch.equal(u, v) for u, v in zip(a.field.state_dict().values(), g.field.state_dict().values()))
    c = cfg  # the iterations whose step differs from the one before: new parameters after a densification
    # or an opacity reset, a new SH band, the deformation's start
    renewed = [it + 1 for it in range(1, c.iterations) if (c.densify_from < it < c.densify_until and
                                                           it % c.densify_every == 0) or it % c.opacity_reset_every == 0]
    bands = [it for it in range(2, c.iterations + 1) if min(c.sh_degree, (it - 1) // c.sh_increase_every) !=
             min(c.sh_degree, (it - 2) // c.sh_increase_every)]
    changes = set(renewed) | set(bands) | {c.warmup}
    assert len(changes) >= 4  # the schedule exercises each kind
    assert graphed[0].timings["cuda_graph_captures_step"] == len(captures) == 1 + len(changes)
    assert 0 < graphed[0].timings["cuda_graph_capture_s"] < graphed[0].timings["fit_s"]
    assert graphed[0].timings["isect_regrowths"] == 0  # the reference rasterizer reports no tile pairs


def test_a_render_short_of_tile_capacity_is_drawn_again(monkeypatch, eager_pack):
    """``fixed_isect``: a render whose tile pairs exceed the capacity is drawn again with a larger one before
    its loss is used, so the fit is the one that never ran short (the eager fit, bit for bit), eager and as
    the graphed step (CPU stand-in); each shortfall grows the capacity once and is counted."""
    from geot2v.splat import train

    jobs, eager = eager_pack
    cfg = _pack_cfg()
    render = train.render_pack
    calls, short = [], {7, 8, 40}  # the renders that report more pairs than their capacity

    def short_render(*a, isect_capacity=None, **k):
        out = render(*a, isect_capacity=isect_capacity, **k)
        calls.append(isect_capacity)
        pairs = isect_capacity + 1 if len(calls) in short else isect_capacity // 2
        return out | {"isect_needed": torch.tensor(pairs)}

    monkeypatch.setattr(train, "render_pack", short_render)
    monkeypatch.setattr(torch.cuda, "make_graphed_callables", _eager_graph_capture([], check_sync=False))
    on_cuda = train._step_graph
    monkeypatch.setattr(train, "_step_graph", lambda c, _dev: on_cuda(c, "cuda"))
    for extra in ({"fixed_isect": True}, {"cuda_graphs": True}):
        calls.clear()
        fits = train.Trainer(dataclasses.replace(cfg, **extra)).fit_pack(jobs)
        for a, f in zip(eager, fits):
            assert all(torch.equal(a.params[k], f.params[k]) for k in a.params), extra
        assert fits[0].timings["isect_regrowths"] == len(short)
        assert len(calls) == cfg.iterations + len(short)
        assert all(calls[k] > calls[k - 1] for k in (7, 8, 40))  # each redraw with a larger capacity


def _tile_lists_brute_force(means2d, radii, depths, tile_size, tile_width, tile_height):
    """The definition: per image, per tile (row-major), the flattened indices of the Gaussians whose tile box
    (gsplat's: floor/ceil of (centre -/+ radius) / tile size, clamped) covers it, nearest first, ties by index."""
    I, N = depths.shape
    lists = []
    for i in range(I):
        per_tile = [[] for _ in range(tile_width * tile_height)]
        for n in sorted(range(N), key=lambda n: (float(depths[i, n]), n)):
            if (radii[i, n] <= 0).any():
                continue
            (cx, cy), (rx, ry) = (means2d[i, n] / tile_size).tolist(), (radii[i, n].float() / tile_size).tolist()
            xs = range(max(0, math.floor(cx - rx)), min(tile_width, math.ceil(cx + rx)))
            for ty in range(max(0, math.floor(cy - ry)), min(tile_height, math.ceil(cy + ry))):
                for tx in xs:
                    per_tile[ty * tile_width + tx].append(i * N + n)
        lists.append(per_tile)
    return lists


def _projected(I=3, N=150, W=100, H=70, seed=0):
    """Projected Gaussians as gsplat's projection gives them: centres partly off screen, integer per-axis radii
    (some 0: culled), positive depths with ties."""
    g = torch.Generator().manual_seed(seed)
    m = torch.rand(I, N, 2, generator=g) * torch.tensor([W + 60.0, H + 60.0]) - 30
    r = (torch.rand(I, N, 2, generator=g) * 40).int()
    r[torch.rand(I, N, generator=g) < 0.2] = 0
    d = torch.rand(I, N, generator=g) * 5 + 0.1
    d[:, : N // 5] = 1.5
    return m, r, d, -(-W // 16), -(-H // 16)


@pytest.mark.parametrize("seed", [0, 1])
def test_fixed_capacity_tile_lists_are_the_definition(seed):
    from geot2v.splat.isect import isect_tiles_fixed

    m, r, d, tw, th = _projected(seed=seed)
    ref = _tile_lists_brute_force(m, r, d, 16, tw, th)
    need = sum(len(t) for img in ref for t in img)
    for cap in (need, need + 1, 2 * need):  # no padding, one slot of it, half the buffer
        lists = isect_tiles_fixed(m, r, d, 16, tw, th, cap)
        assert int(lists.needed) == need
        assert lists.runs() == ref
        assert lists.offsets.dtype == lists.flatten_ids.dtype == torch.int32


def test_fixed_capacity_tile_lists_report_an_overflow_and_keep_the_first_pairs():
    from geot2v.splat.isect import isect_tiles_fixed

    m, r, d, tw, th = _projected()
    ref = _tile_lists_brute_force(m, r, d, 16, tw, th)
    need = sum(len(t) for img in ref for t in img)
    lists = isect_tiles_fixed(m, r, d, 16, tw, th, need // 2)
    assert int(lists.needed) == need > len(lists.flatten_ids)
    N = m.shape[1]
    last = int(lists.flatten_ids.max())  # the pairs kept are those of the Gaussians up to some flat index
    for img, ref_img in zip(lists.runs(), ref):
        for run, ref_run in zip(img, ref_img):
            assert run == [k for k in ref_run if k < last] or run == [k for k in ref_run if k <= last]
    assert 0 < last < m.shape[0] * N - 1
    empty = isect_tiles_fixed(m[:, :0], r[:, :0], d[:, :0], 16, tw, th, 8)
    assert int(empty.needed) == 0 and all(t == [] for img in empty.runs() for t in img)


def test_the_tile_capacity_grows_past_a_shortfall_and_shrinks_when_idle():
    """isect.Capacity: per-Gaussian start; a count over it grows it to headroom x the count (rounded up to the
    quantum) and asks for a redraw; settle() shrinks only where headroom x the window's peak is under half."""
    from geot2v.splat.isect import Capacity

    cap = Capacity(1000, per_gaussian=10, headroom=1.5, quantum=100)
    assert cap.value == 10_000
    assert cap.fits(torch.tensor(9000)) and cap.fits(torch.tensor(10_000)) and cap.regrowths == 0
    assert not cap.fits(torch.tensor(10_001)) and cap.value == 15_100 and cap.regrowths == 1
    cap.settle()
    assert cap.value == 15_100  # 1.5 x 10,001 is not under half
    assert cap.fits(torch.tensor(5000))
    cap.settle()
    assert cap.value == 7500 and cap.peak_seen == 10_001  # 1.5 x 5000 < 15,100 / 2
    cap.settle()
    assert cap.value == 7500  # nothing counted since: nothing to go by


def test_the_tile_lists_need_no_host_sync():
    """isect_tiles_fixed (and its boxes) under the check a CUDA graph capture makes; the check itself fails
    on what gsplat's own intersection does (reading the pair count back to size its buffers)."""
    from geot2v.splat.isect import isect_tiles_fixed

    m, r, d, tw, th = _projected()
    with _NoHostSync():
        lists = isect_tiles_fixed(m, r, d, 16, tw, th, 4096)
    assert int(lists.needed) > 0
    with pytest.raises(AssertionError, match="_local_scalar_dense"), _NoHostSync():
        torch.empty(int(lists.needed))
    with pytest.raises(AssertionError, match="index"), _NoHostSync():
        m[r[..., 0] > 0]
