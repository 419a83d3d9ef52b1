"""GPU tier (on a CUDA machine: pytest -m gpu): gsplat against the PyTorch reference.

Tolerance table (why): gsplat computes footprints per 16x16 tile with its own 3-sigma bound and
evaluates in float32, so pixels at footprint edges differ slightly from the reference.
"""

import pytest
import torch

TOL = {
    "rgb_mean_abs": 2e-3,  # mean |gsplat - reference| over pixels
    "rgb_max_abs": 6e-2,  # worst pixel (footprint-edge effects)
    "alpha_mean_abs": 2e-3,
    "grad_cosine": 0.98,  # cosine similarity of gradients w.r.t. means, colours, opacities, scales
    "grad_norm_rel": 0.1,
}

pytestmark = pytest.mark.gpu


def _scene(n=3000, seed=0, device="cuda"):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * 0.6
    means[:, 2] += 3.5
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.04 + 0.01
    opac = torch.rand(n, generator=g) * 0.8 + 0.1
    colors = torch.rand(n, 3, generator=g)
    V = torch.eye(4)[:3]
    K = torch.tensor([[120.0, 0, 64], [0, 120, 64], [0, 0, 1]])
    return [t.to(device) for t in (means, quats, scales, opac, colors, V, K)]


def _require_gsplat():
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    pytest.importorskip("gsplat")


def _backward(out, leaves):
    """Back-propagate a fixed pixel weighting of the image; the image and the leaves' gradients."""
    H, W = out["rgb"].shape[:2]
    w = torch.linspace(0, 1, H * W * 3, device="cuda").reshape(H, W, 3)
    (out["rgb"] * w).sum().backward()
    return out["rgb"].detach(), [t.grad.detach().flatten() for t in leaves]


def _assert_within_tol(ref, fast):
    """``(image, gradients)`` of gsplat against the reference, by the tolerance table."""
    d = (fast[0] - ref[0]).abs()
    assert d.mean() < TOL["rgb_mean_abs"] and d.max() < TOL["rgb_max_abs"], (
        d.mean().item(),
        d.max().item(),
    )
    for a, b in zip(ref[1], fast[1]):
        cos = torch.nn.functional.cosine_similarity(a, b, dim=0)
        assert cos > TOL["grad_cosine"], cos.item()
        assert abs(a.norm() / b.norm() - 1) < TOL["grad_norm_rel"]


def test_gsplat_matches_reference_forward_and_gradients():
    _require_gsplat()
    from geot2v.splat.raster_torch import rasterize
    from geot2v.splat.render import _render_gsplat

    res, alphas = {}, {}
    for name, fn in (("torch", rasterize), ("gsplat", _render_gsplat)):
        means, quats, scales, opac, colors, V, K = _scene()
        leaves = [means, scales, opac, colors]
        for t in leaves:
            t.requires_grad_(True)
        o = fn(means, quats, scales, opac, colors, V, K, 128, 128)
        alphas[name] = o["alpha"].detach()
        res[name] = _backward(o, leaves)
    _assert_within_tol(res["torch"], res["gsplat"])
    assert (alphas["gsplat"] - alphas["torch"]).abs().mean() < TOL["alpha_mean_abs"]


def test_gsplat_sh_path_matches_reference_colours():
    """The training call: ``render`` with SH coefficients (degree 3). gsplat evaluates them in its
    fused kernel, the reference in PyTorch; images and gradients (means, SH, opacities, scales)
    within the same tolerance table."""
    _require_gsplat()
    from geot2v.splat.render import render

    res = {}
    for name in ("torch", "gsplat"):
        means, quats, scales, opac, _, V, K = _scene()
        g = torch.Generator().manual_seed(1)
        sh = (0.3 * torch.randn(len(means), 16, 3, generator=g)).cuda()
        sh[:, 0] += 0.8
        leaves = [means, sh, opac, scales]
        for t in leaves:
            t.requires_grad_(True)
        res[name] = _backward(
            render(means, quats, scales, opac, sh, 3, V, K, 128, 128, backend=name), leaves
        )
    _assert_within_tol(res["torch"], res["gsplat"])


FIT_TOL = {
    # all-frame PSNR of the flexible fit, fast path vs the CPU reference (same seed)
    "psnr_db": 1.0,
    # final Gaussian count (densification follows the gradients, not bit-exact)
    "gaussians_rel": 0.35,
}


def _fit_psnr(fit, frames, cams, dev, rast) -> float:
    """All-frame PSNR of a fit's flexible renders."""
    import numpy as np

    from geot2v.metrics.image import psnr_per_frame
    from geot2v.splat.deform import deformed
    from geot2v.splat.render import render

    renders = []
    with torch.no_grad():
        for t in range(len(frames)):
            m, q, s = deformed(fit.params, *fit.offsets(fit.tau(t)))
            sh = torch.cat([fit.params["sh0"], fit.params["shN"]], 1)
            V = torch.as_tensor(cams.T_w2c[t, :3], dtype=torch.float32, device=dev)
            K = torch.as_tensor(cams.K[t], dtype=torch.float32, device=dev)
            o = render(
                m,
                q,
                s,
                torch.sigmoid(fit.params["opacities"]),
                sh,
                fit.config.sh_degree,
                V,
                K,
                frames.shape[2],
                frames.shape[1],
                backend=rast,
            )
            renders.append(o["rgb"].clamp(0, 1).cpu().numpy())
    return float(np.mean(psnr_per_frame(frames, np.stack(renders))))


def _small_schedule(**kw):
    import dataclasses

    from geot2v.splat.train import TrainConfig

    # no opacity reset: compressed to 200 iterations, a reset at the deformation start makes the
    # field's scale offsets run away (benchmarks/RESULTS.md, "Root cause"), and the fit then draws
    # nothing; on the GPU (2026-12-13) both paths ended at the same empty image, which compares
    # nothing
    return dataclasses.replace(
        TrainConfig(),
        iterations=200,
        warmup=100,
        densify_from=40,
        densify_every=40,
        densify_until=160,
        opacity_reset_every=10**6,
        sh_degree=1,
        sh_increase_every=60,
        **kw,
    )


def test_gpu_fit_matches_cpu_reference_fit(small_orbit):
    """The whole fast path (CUDA, gsplat with SH in its kernel, fused Adam) against the CPU
    reference (PyTorch rasterizer) on the same frames, cameras and seed, at a small schedule
    with deformation: metrics within FIT_TOL, so speed never silently changes the numbers."""
    _require_gsplat()
    from geot2v.camera.oracle import OracleCameras
    from geot2v.splat.train import Trainer

    frames, gt = small_orbit
    frames, gt = frames[:9], gt.select(range(9))
    cams = OracleCameras(max_points=800).estimate(frames, None, gt)
    res = {}
    for name, dev, rast in (("reference", "cpu", "torch"), ("fast", "cuda", "gsplat")):
        fit = Trainer(_small_schedule(rasterizer=rast), device=dev).fit(
            frames, cams.K, cams.T_w2c, cams.points, cams.colors
        )
        res[name] = (_fit_psnr(fit, frames, cams, dev, rast), len(fit.params["means"]))
    (p_ref, n_ref), (p_fast, n_fast) = res["reference"], res["fast"]
    assert abs(p_fast - p_ref) < FIT_TOL["psnr_db"], res
    assert abs(n_fast / n_ref - 1) < FIT_TOL["gaussians_rel"], res


def test_gsplat_pack_render_matches_single_renders():
    """render_pack: two scenes of different sizes, padded, in one gsplat launch, equal the two
    single renders (images, gradients of the real rows); padding rows get no gradient. The single
    renders rasterise colour + expected depth, the pack colour only: the colours may not differ."""
    _require_gsplat()
    from geot2v.splat.render import render, render_pack
    from geot2v.splat.train import _padded

    scenes = [_scene(3000, seed=0), _scene(2000, seed=1)]
    sh = [
        (0.3 * torch.randn(len(sc[0]), 4, 3, generator=torch.Generator().manual_seed(k))).cuda()
        for k, sc in enumerate(scenes)
    ]
    single = []
    for (means, quats, scales, opac, _, V, K), c in zip(scenes, sh):
        leaves = [t.clone().requires_grad_(True) for t in (means, c, opac)]
        single.append(
            _backward(
                render(leaves[0], quats, scales, leaves[2], leaves[1], 1, V, K, 128, 128, "gsplat"),
                leaves,
            )
        )
    names = ("means", "quats", "scales", "opacities")
    packed = {n: _padded(n, [sc[i] for sc in scenes]) for i, n in enumerate(names)}
    psh = _padded("sh0", sh)
    leaves = [
        packed["means"].requires_grad_(True),
        psh.requires_grad_(True),
        packed["opacities"].requires_grad_(True),
    ]
    opac = leaves[2].clamp_min(0)  # padding rows: opacity 0
    out = render_pack(
        leaves[0],
        packed["quats"],
        packed["scales"],
        opac,
        leaves[1],
        1,
        torch.stack([sc[5] for sc in scenes]),
        torch.stack([sc[6] for sc in scenes]),
        [3000, 2000],
        128,
        128,
        backend="gsplat",
    )
    H, W = 128, 128
    w = torch.linspace(0, 1, H * W * 3, device="cuda").reshape(H, W, 3)
    (out["rgb"] * w).sum().backward()
    for b, n in enumerate((3000, 2000)):
        img, grads = single[b]
        assert (out["rgb"][b].detach() - img).abs().max() < 1e-5
        for leaf, g in zip(leaves, grads):
            pg = leaf.grad[b, :n].flatten()
            assert torch.nn.functional.cosine_similarity(pg, g, dim=0) > 0.9999
        assert all(leaf.grad[b, n:].abs().max() == 0 for leaf in leaves if n < leaf.shape[1])
    assert (out["radii"][1, 2000:] == 0).all()


def _two_clip_jobs(small_orbit, small_lateral):
    """The first 9 frames of the two fixture clips with oracle cameras: their fit jobs and
    cameras."""
    from geot2v.camera.oracle import OracleCameras
    from geot2v.splat.train import FitJob

    jobs, cams = [], []
    for frames, gt in (small_orbit, small_lateral):
        frames, gt = frames[:9], gt.select(range(min(9, len(frames))))
        c = OracleCameras(max_points=800).estimate(frames, None, gt)
        jobs.append(FitJob(frames, c.K, c.T_w2c, c.points, c.colors))
        cams.append(c)
    return jobs, cams


def test_gpu_pack_fit_matches_alone(small_orbit, small_lateral):
    """Two clips fitted as one pack on the GPU, in fp32, with TF32 matmuls in the MLP and with the
    MLP under bf16 autocast, against each clip fitted alone in fp32: all-frame PSNR within FIT_TOL
    (packing and the MLP's precision may not move the numbers)."""
    _require_gsplat()
    import dataclasses

    from geot2v.splat.train import Trainer

    jobs, cams = _two_clip_jobs(small_orbit, small_lateral)
    cfg = _small_schedule(rasterizer="gsplat")
    alone = [
        _fit_psnr(Trainer(cfg, "cuda").fit_pack([j])[0], j.frames, c, "cuda", "gsplat")
        for j, c in zip(jobs, cams)
    ]
    for precision in ({}, {"tf32": True}, {"bf16": True}):
        packed = Trainer(dataclasses.replace(cfg, **precision), "cuda").fit_pack(jobs)
        for a, f, j, c in zip(alone, packed, jobs, cams):
            p = _fit_psnr(f, j.frames, c, "cuda", "gsplat")
            assert abs(p - a) < FIT_TOL["psnr_db"], (precision, p, a)


def test_cuda_ssim_and_image_errors_match_the_cpu():
    """SSIM's CUDA blur (banded matmuls, IEEE fp32 even while a TF32 pack fit has TF32 on) is as
    accurate as the CPU's fp32 grouped convolutions: the loss's SSIM and its gradient against a
    float64 reference (TF32 would be ~100x further off); and the metrics stage's per-frame errors
    computed on the GPU from the same uint8 frames equal the CPU's to float32 rounding."""
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    import numpy as np

    from geot2v.metrics.image import mean_ssim, per_frame_errors

    g = torch.Generator().manual_seed(0)
    a = torch.rand(4, 3, 256, 256, generator=g)
    b = (a + 0.05 * torch.randn(a.shape, generator=g)).clamp(0, 1)
    was = torch.backends.cuda.matmul.allow_tf32
    try:
        torch.backends.cuda.matmul.allow_tf32 = True
        res = {}
        runs = (
            ("ref", "cpu", torch.float64),
            ("cpu", "cpu", torch.float32),
            ("cuda", "cuda", torch.float32),
        )
        for name, dev, dt in runs:
            x = a.to(dev, dt).detach().clone().requires_grad_()
            s = mean_ssim(x, b.to(dev, dt))
            s.sum().backward()
            res[name] = (s.detach().cpu().double(), x.grad.cpu().double())
        assert torch.backends.cuda.matmul.allow_tf32 is True
    finally:
        torch.backends.cuda.matmul.allow_tf32 = was
    for k, what in enumerate(("ssim", "gradient")):
        err = {d: (res[d][k] - res["ref"][k]).abs().max().item() for d in ("cpu", "cuda")}
        scale = res["ref"][k].abs().max().item()
        assert err["cuda"] <= 10 * max(err["cpu"], 1e-7 * scale), (what, err, scale)
    rng = np.random.default_rng(0)
    v = rng.integers(0, 256, (7, 256, 256, 3), dtype=np.uint8)
    r = np.clip(v.astype(int) + rng.integers(-20, 21, v.shape), 0, 255).astype(np.uint8)
    cpu, gpu = per_frame_errors(v, r), per_frame_errors(v, r, device="cuda")
    assert all(np.allclose(gpu[k], cpu[k], rtol=1e-5, atol=1e-6) for k in cpu), {
        k: gpu[k] - cpu[k] for k in cpu
    }


def test_cuda_folded_field_matches_the_cpu():
    """The deformation field's CUDA layout (biases folded into padded batched matmuls) against the
    CPU's per-clip addmm path in float64 at A6 size: offsets and weight gradients to float32
    accuracy with TF32 off (ten times the CPU fp32 path's own error), and under bf16 autocast to
    bf16 rounding."""
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    from geot2v.splat.deform import DeformField

    g = torch.Generator().manual_seed(0)
    xyz, tau = torch.randn(3, 4000, 3, generator=g), torch.rand(3, 1, 1, generator=g)
    w = torch.randn(3, 4000, 10, generator=g)
    res = {}
    was = torch.backends.cuda.matmul.allow_tf32
    try:
        torch.backends.cuda.matmul.allow_tf32 = False
        for name, dev, dt, bf16 in (
            ("ref", "cpu", torch.float64, False),
            ("cpu", "cpu", torch.float32, False),
            ("cuda", "cuda", torch.float32, False),
            ("bf16", "cuda", torch.float32, True),
        ):
            f = DeformField(batch=3, seeds=[1, 2, 3]).to(dev, dt)
            with torch.autocast(dev, dtype=torch.bfloat16, enabled=bf16):
                out = torch.cat([o.to(dt) for o in f(xyz.to(dev, dt), tau.to(dev, dt))], -1)
            assert f.last_path == ("batched" if dev == "cuda" else "per-clip")
            (out * w.to(dev, dt)).sum().backward()
            res[name] = [out.detach().cpu().double()] + [
                p.grad.cpu().double() for p in f.parameters()
            ]
    finally:
        torch.backends.cuda.matmul.allow_tf32 = was
    for k in range(len(res["ref"])):
        scale = res["ref"][k].abs().max().item()
        err = {d: (res[d][k] - res["ref"][k]).abs().max().item() for d in ("cpu", "cuda", "bf16")}
        assert err["cuda"] <= 10 * max(err["cpu"], 1e-7 * scale), (k, err, scale)
        # bf16 through 8 layers and back: the first layer's weight gradient was 0.133 x its largest
        # entry off on an H200 (2026-12-17; the bound was 0.1 before any GPU run), the offsets
        # within 0.1
        assert err["bf16"] <= 0.25 * scale, (k, err, scale)


def _projected_pack(B=2, n=3000, size=128):
    """gsplat's projection of B random scenes (one camera each): means2d, radii, depths as (B * 1,
    n, ...)."""
    from gsplat.cuda._wrapper import fully_fused_projection

    scenes = [_scene(n, seed=b) for b in range(B)]
    means, quats, scales, opac = (torch.stack([s[i] for s in scenes]) for i in range(4))
    vm = torch.eye(4, device="cuda").repeat(B, 1, 1, 1)
    vm[:, 0, :3, :4] = torch.stack([s[5] for s in scenes])
    K = torch.stack([s[6] for s in scenes])[:, None]
    radii, m2d, depths, _, _ = fully_fused_projection(
        means,
        None,
        quats,
        scales,
        vm,
        K,
        size,
        size,
        eps2d=0.3,
        packed=False,
        near_plane=0.01,
        opacities=opac,
    )
    return m2d.reshape(B, n, 2), radii.reshape(B, n, 2), depths.reshape(B, n)


def test_fixed_capacity_tile_lists_are_gsplats():
    """geot2v.splat.isect against gsplat's own isect_tiles + isect_offset_encode on a projected pack
    of two scenes: every tile's Gaussians, in order, bit for bit, and the same pair count."""
    _require_gsplat()
    from gsplat.cuda._wrapper import isect_offset_encode, isect_tiles

    from geot2v.splat.isect import TileLists, isect_tiles_fixed

    m2d, radii, depths = _projected_pack()
    tiles_per_gauss, isect_ids, flatten_ids = isect_tiles(
        m2d, radii, depths, 16, 8, 8, packed=False
    )
    theirs = TileLists(isect_offset_encode(isect_ids, 2, 8, 8).reshape(2, 8, 8), flatten_ids, None)
    need = len(flatten_ids)
    for cap in (need, need + 1000):
        ours = isect_tiles_fixed(m2d, radii, depths, 16, 8, 8, cap)
        assert int(ours.needed) == need == int(tiles_per_gauss.sum())
        assert ours.runs() == theirs.runs()


def test_fixed_capacity_render_is_gsplats_and_graphs():
    """render_pack with ``isect_capacity`` (gsplat's kernels, our tile lists, no host sync) against
    gsplat's rasterization on a pack of two SH scenes: images and gradients (means, SH, opacities,
    scales, screen positions) equal up to float rounding (the camera centre is -R^T t here, gsplat
    inverts the matrix); the same call captured as a CUDA graph and replayed gives the eager call's
    image and gradients."""
    _require_gsplat()
    from geot2v.splat.graphs import GraphCache
    from geot2v.splat.render import render_pack

    scenes = [_scene(3000, seed=b) for b in range(2)]
    g = torch.Generator().manual_seed(5)
    base = {
        "means": torch.stack([s[0] for s in scenes]),
        "quats": torch.stack([s[1] for s in scenes]),
        "scales": torch.stack([s[2] for s in scenes]),
        "opac": torch.stack([s[3] for s in scenes]),
        "sh": (0.3 * torch.randn(2, 3000, 16, 3, generator=g)).cuda(),
    }
    V, K = torch.stack([s[5] for s in scenes]), torch.stack([s[6] for s in scenes])
    w = torch.linspace(0, 1, 2 * 128 * 128 * 3, device="cuda").reshape(2, 128, 128, 3)

    def run(capacity=None, graph=None, leaves=None):
        leaves = leaves or {k: v.clone().requires_grad_(k != "quats") for k, v in base.items()}
        for v in leaves.values():
            v.grad = None
        args = tuple(leaves.values())

        def draw(m, q, s, o, sh):
            out = render_pack(
                m, q, s, o, sh, 3, V, K, [3000, 3000], 128, 128, "gsplat", isect_capacity=capacity
            )
            return out["rgb"], out["radii"]

        if graph is None:
            rgb, radii = draw(*args)
        else:
            rgb, radii = graph.run(draw, args)
        (rgb * w).sum().backward()
        return rgb.detach(), radii, [leaves[k].grad for k in ("means", "sh", "opac", "scales")]

    ref = run()
    out = render_pack(*base.values(), 3, V, K, [3000, 3000], 128, 128, "gsplat", isect_capacity=1)
    cap = int(1.2 * int(out["isect_needed"]))
    fixed = run(cap)
    graph, leaves = (
        GraphCache(),
        {k: v.clone().requires_grad_(k != "quats") for k, v in base.items()},
    )
    graphed = [run(cap, graph, leaves) for _ in range(3)][-1]  # the capture, then replays
    assert graph.captures == 1
    for a, b, tol in ((ref, fixed, 1e-4), (fixed, graphed, 1e-6)):
        assert (a[0] - b[0]).abs().max() < tol
        assert torch.equal(a[1], b[1])
        for ga, gb in zip(a[2], b[2]):
            assert torch.nn.functional.cosine_similarity(ga.flatten(), gb.flatten(), dim=0) > 0.9999
            assert abs(ga.norm() / gb.norm() - 1) < 1e-3


@pytest.mark.parametrize("case", ["fixed-alone", "step-alone", "step-pack-bf16"])
def test_fixed_isect_and_graphed_step_fits_match_eager(small_orbit, small_lateral, case):
    """``fixed_isect`` (the fixed-capacity tile lists) eager, and ``cuda_graphs`` (the whole forward
    and backward one captured graph, on those lists), against the eager fit with gsplat's own tile
    lists: one clip alone in fp32, and the graphed step on a pack of two with the MLP under bf16.
    Gaussian counts and all-frame PSNR within FIT_TOL (gsplat's backward accumulates with atomics,
    so two eager fits differ too); the lists held the largest render; the step really was
    captured."""
    _require_gsplat()
    import dataclasses

    from geot2v.splat.train import Trainer

    jobs, cams = _two_clip_jobs(small_orbit, small_lateral)
    extra = {
        "fixed-alone": {"fixed_isect": True},
        "step-alone": {"cuda_graphs": True},
        "step-pack-bf16": {"cuda_graphs": True, "bf16": True},
    }[case]
    run_jobs = jobs if "pack" in case else jobs[:1]
    base = dataclasses.replace(_small_schedule(rasterizer="gsplat"), bf16=extra.get("bf16", False))
    eager = Trainer(base, "cuda").fit_pack(run_jobs)
    fast = Trainer(dataclasses.replace(base, **extra), "cuda").fit_pack(run_jobs)
    t = fast[0].timings
    assert 0 < t["isect_pairs_peak"] <= t["isect_capacity"], t
    assert t.get("cuda_graph_captures_step", 0) >= (1 if extra.get("cuda_graphs") else 0), t
    for e, f, j, c in zip(eager, fast, run_jobs, cams):
        assert (
            abs(len(f.params["means"]) / len(e.params["means"]) - 1) < FIT_TOL["gaussians_rel"]
        ), extra
        pe, pf = (_fit_psnr(x, j.frames, c, "cuda", "gsplat") for x in (e, f))
        assert abs(pf - pe) < FIT_TOL["psnr_db"], (extra, pf, pe)


def test_a_graphed_fit_survives_densification_and_the_deformation_start(small_orbit, small_lateral):
    """The graphed single-clip fit at A6's schedule up to iteration 3,200: through densification
    every 100 iterations (captured again after each), an opacity reset, and the deformation's start
    at 3,000. It finishes, and its loss curve follows the eager fit's (gsplat's atomics make two
    eager fits differ too)."""
    _require_gsplat()
    import dataclasses

    import numpy as np

    from geot2v.splat.train import TrainConfig, Trainer

    jobs, _ = _two_clip_jobs(small_orbit, small_lateral)
    cfg = dataclasses.replace(TrainConfig(), rasterizer="gsplat", iterations=3200)
    eager = Trainer(cfg, "cuda").fit_pack(jobs[:1])[0]
    graphed = Trainer(dataclasses.replace(cfg, cuda_graphs=True), "cuda").fit_pack(jobs[:1])[0]
    assert graphed.timings["cuda_graph_captures_step"] > 2  # captured again after densifications
    le = np.array([h["loss"] for h in eager.history])
    lg = np.array([h["loss"] for h in graphed.history])
    assert len(lg) == len(le) and graphed.history[-1]["iteration"] >= 3000
    assert np.median(np.abs(lg - le) / le) < 0.1 and abs(lg[-5:].mean() / le[-5:].mean() - 1) < 0.15
