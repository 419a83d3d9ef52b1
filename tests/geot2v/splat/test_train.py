"""The DeformableGS trainer: seeding, schedules, failures, packs, graphed steps."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from tests.helpers import NoHostSync, fit_clip


def _initial_loss(frames, gt):
    fit, _ = fit_clip(frames, gt, iterations=1, warmup=0)
    return fit.history[-1]["loss"]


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
    """The two fixture clips' jobs and their eager fp32 pack fit at ``_pack_cfg()`` (deterministic:
    fitted once for the tests that compare against it, which only read it)."""
    from geot2v.splat.train import Trainer

    jobs = _jobs(small_orbit, small_lateral)
    return jobs, Trainer(_pack_cfg()).fit_pack(jobs)


def _pack_cfg(**kw):
    from geot2v.splat.train import TrainConfig

    base = dict(
        iterations=60,
        warmup=30,
        densify_from=10,
        densify_every=20,
        densify_until=50,
        sh_degree=1,
        sh_increase_every=30,
        deform_width=32,
        deform_depth=4,
    )
    return dataclasses.replace(TrainConfig(), **(base | kw))


def _eager_graph_capture(captures: list, check_sync: bool = True):
    """A CPU stand-in for ``torch.cuda.make_graphed_callables`` with its semantics: the sample
    arguments are the capture's static inputs (each call copies its arguments into them unless it
    passes the very tensors), the outputs come back detached from one autograd node, and its
    backward returns the gradients of every sample argument that requires grad (the parameters among
    them). With ``check_sync`` the captured callable runs under :class:`NoHostSync`, as a capture
    would refuse."""

    def make(fn, sample, num_warmup_iters=3, allow_unused_input=False):
        captures.append(sample)

        class Graphed(torch.autograd.Function):
            @staticmethod
            def forward(ctx, *inputs):
                for s, x in zip(sample, inputs):
                    if s.data_ptr() != x.data_ptr():
                        s.copy_(x)
                with torch.enable_grad(), NoHostSync(check_sync):
                    ctx.outs = fn(*sample)
                return tuple(o.detach() for o in ctx.outs)

            @staticmethod
            def backward(ctx, *grads):
                pairs = [
                    (o, g) for o, g in zip(ctx.outs, grads) if o.requires_grad and g is not None
                ]
                wrt = [s for s in sample if s.requires_grad]
                got = iter(
                    torch.autograd.grad(
                        [o for o, _ in pairs],
                        wrt,
                        [g for _, g in pairs],
                        allow_unused=allow_unused_input,
                    )
                )
                return tuple(next(got) if s.requires_grad else None for s in sample)

        return lambda *args: Graphed.apply(*args)

    return make


def test_expon_lr():
    from geot2v.splat.train import expon_lr

    assert math.isclose(expon_lr(0, 1e-3, 1e-5, 100), 1e-3)
    assert math.isclose(expon_lr(50, 1e-3, 1e-5, 100), 1e-4, rel_tol=1e-9)
    assert math.isclose(expon_lr(500, 1e-3, 1e-5, 100), 1e-5)
    assert expon_lr(0, 1e-3, 1e-5, 100, delay_mult=0.01, delay_steps=10) == pytest.approx(1e-5)


def test_trainer_reduces_loss_and_is_seeded(small_orbit):
    frames, gt = small_orbit
    fit, _ = fit_clip(frames[:9], gt.select(range(9)))
    fit2, _ = fit_clip(frames[:9], gt.select(range(9)))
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
    cfg = dataclasses.replace(
        TrainConfig(), iterations=2, warmup=5, sh_degree=0, deform=False, deterministic=True
    )
    was, was_warn = (
        torch.are_deterministic_algorithms_enabled(),
        torch.is_deterministic_algorithms_warn_only_enabled(),
    )
    torch.use_deterministic_algorithms(before)
    try:
        Trainer(cfg).fit_pack(
            [FitJob(frames[:5], cams.K, cams.T_w2c, cams.points, cams.colors)],
            progress=lambda *a: seen.append(torch.are_deterministic_algorithms_enabled()),
        )
        assert seen == [True] and torch.are_deterministic_algorithms_enabled() == before
    finally:
        torch.use_deterministic_algorithms(was, warn_only=was_warn)


def test_static_fit_has_no_deformation(small_orbit):
    from geot2v.splat.static import collapse

    frames, gt = small_orbit
    fit, _ = fit_clip(frames[:9], gt.select(range(9)), deform=False)
    assert not fit.deform_active and fit.field is None
    med = collapse(fit)
    assert torch.allclose(med["means"], fit.params["means"])


def test_opacity_reset_caps_opacity(small_orbit):
    """A6 / 3DGS: every 3,000 iterations opacities are capped at 0.01 (here every 20, the last
    step)."""
    frames, gt = small_orbit
    fit, _ = fit_clip(
        frames[:9],
        gt.select(range(9)),
        iterations=20,
        warmup=20,
        densify_until=0,
        opacity_reset_every=20,
    )
    op = torch.sigmoid(fit.params["opacities"])
    assert op.max() <= 0.01 + 1e-6 and op.min() > 0


def test_a_collapsed_fit_fails_with_a_reason(small_orbit):
    """Pruning that removes (nearly) every Gaussian stops the fit with a recorded reason, never a
    crash inside the rasterizer (seen on the GPU: 19k -> 3 Gaussians, then SIGFPE)."""
    from geot2v.errors import StageFailed

    frames, gt = small_orbit
    with pytest.raises(StageFailed, match="collapsed"):
        # every opacity is below 1: all pruned at iteration 20
        fit_clip(
            frames[:9],
            gt.select(range(9)),
            iterations=40,
            warmup=40,
            densify_from=10,
            densify_every=20,
            densify_until=40,
            min_opacity=1.0,
        )


def test_deformation_start_at_the_opacity_reset_keeps_the_scene(small_orbit):
    """A6 starts the deformation field and resets the opacities at the same iteration (3,000). The
    field's scale offsets then spike for ~20 steps (benchmarks/RESULTS.md); the reference trainer
    survives that because its screen-size prune never fires (3DGS zeroes the radius statistic before
    reading it). With that prune active, the same schedule loses most of the scene; as in the
    reference (our default), it keeps it."""
    frames, gt = small_orbit
    sched = dict(
        iterations=80,
        warmup=40,
        opacity_reset_every=40,
        densify_from=10,
        densify_every=10,
        densify_until=80,
    )
    kept, n0 = [], None
    for screen in (None, 20.0):
        fit, cams = fit_clip(frames[:9], gt.select(range(9)), max_screen_size=screen, **sched)
        n0 = len(cams.points)
        kept.append(len(fit.params["means"]) / n0)
    assert kept[0] > 0.5, kept
    assert kept[1] < 0.5 * kept[0], kept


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
        # Adam (eps 1e-15) turns rounding-sized gradient differences into step-sized ones: 1e-4
        # after 34 steps
        same = torch.equal if exact else (lambda u, v: torch.allclose(u, v, rtol=1e-3, atol=5e-4))
        assert all(same(a.params[k], p.params[k]) for k in a.params)
        assert all(
            same(u, v) for u, v in zip(a.field.state_dict().values(), p.field.state_dict().values())
        )
        assert p.timings["clips_in_pack"] == 2
    tr = Trainer(_pack_cfg())
    alone = [tr.fit_pack([j])[0] for j in jobs]
    for a, p in zip(alone, packed_full):
        assert abs(len(a.params["means"]) / len(p.params["means"]) - 1) < 0.02
        assert abs(a.history[-1]["loss"] / p.history[-1]["loss"] - 1) < 0.01, (
            a.history[-1],
            p.history[-1],
        )


def test_a_bf16_mlp_fit_stays_near_the_fp32_fit(eager_pack):
    """``bf16`` runs the deformation MLP under bf16 autocast (here on the CPU): the fit really
    changes (not bit-identical to fp32), its parameters and field stay fp32, and its loss and
    size stay within 2% of the fp32 fit's."""
    from geot2v.splat.train import Trainer

    jobs, fp32 = eager_pack
    bf16 = Trainer(_pack_cfg(bf16=True)).fit_pack(jobs)
    for a, b in zip(fp32, bf16):
        assert not all(
            torch.equal(u, v)
            for u, v in zip(a.field.state_dict().values(), b.field.state_dict().values())
        )
        assert all(
            v.dtype == torch.float32
            for v in list(b.params.values()) + list(b.field.state_dict().values())
        )
        assert abs(len(a.params["means"]) / len(b.params["means"]) - 1) < 0.02
        assert abs(a.history[-1]["loss"] / b.history[-1]["loss"] - 1) < 0.02, (
            a.history[-1],
            b.history[-1],
        )


def test_a_failing_clip_leaves_the_rest_of_its_pack(small_orbit):
    """A clip whose fit collapses is reported as failed and leaves the pack; the other clip carries
    on to exactly the fit it gets alone (it is the larger one, so it was never padded)."""
    from geot2v.camera.oracle import OracleCameras
    from geot2v.errors import StageFailed
    from geot2v.splat.train import FitJob, Trainer

    frames, gt = small_orbit
    cams = OracleCameras(max_points=800).estimate(frames, None, gt)
    good = FitJob(frames, cams.K, cams.T_w2c, cams.points, cams.colors)
    # 20 points tens of units apart: their initial scales exceed 0.1 x the scene extent, so the
    # first prune after the opacity reset removes every one of them
    far = np.random.default_rng(0).uniform(-40, 40, (20, 3)).astype(np.float32)
    bad = FitJob(frames[:9], cams.K[:9], cams.T_w2c[:9], far, np.full((20, 3), 128, np.uint8))
    tr = Trainer(
        _pack_cfg(
            iterations=25,
            warmup=30,
            densify_from=10,
            densify_every=10,
            densify_until=25,
            opacity_reset_every=15,
        )
    )
    res = tr.fit_pack([bad, good])
    assert (
        isinstance(res[0], StageFailed)
        and "collapsed" in str(res[0].reason)
        and "of 20 at iteration 20" in str(res[0].reason)
    )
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


def test_a_clip_dropped_between_densifications_leaves_the_others_statistics(
    small_orbit, small_lateral
):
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
    tr = Trainer(
        _pack_cfg(iterations=130, warmup=1000, densify_from=10, densify_every=60, densify_until=130)
    )
    res = tr.fit_pack([bad, good])
    assert isinstance(res[0], StageFailed) and "up to 100" in str(res[0].reason)
    alone = tr.fit_pack([good])[0]
    # the same densification (resetting the survivor's statistics at the drop gave 1,534 Gaussians
    # instead of 1,652), and the same values to rounding (the second row of a pack is not vector-
    # aligned like a clip alone: ~1e-5 here)
    assert len(alone.params["means"]) == len(res[1].params["means"])
    assert all(
        torch.allclose(alone.params[k], res[1].params[k], rtol=1e-3, atol=1e-4)
        for k in alone.params
    )


def test_the_graphed_step_gives_the_eager_fit(monkeypatch, eager_pack):
    """``cuda_graphs``: each iteration's forward (deformed Gaussians, render, loss) is one captured
    piece, and the densification reads the screen gradient from the render's probe instead of the
    projected centres' retained gradient (a CPU stand-in of the capture): a pack of two fits as the
    eager pack bit for bit; the step is captured again exactly where its shapes or its path change
    (densification, opacity reset, SH band, deformation start); and, but for the reference
    rasterizer (which sizes its fragments on the host; the GPU's step holds gsplat's kernels and the
    tile lists, checked on their own), nothing in the step is what a CUDA capture refuses."""
    from geot2v.splat import train

    jobs, eager = eager_pack
    cfg = _pack_cfg()
    captures: list = []
    monkeypatch.setattr(torch.cuda, "make_graphed_callables", _eager_graph_capture(captures))
    on_cuda = train._step_graph
    monkeypatch.setattr(train, "_step_graph", lambda c, _dev: on_cuda(c, "cuda"))
    render = train.render_pack

    def reference_render(*a, **k):
        with NoHostSync.paused():
            return render(*a, **k)

    monkeypatch.setattr(train, "render_pack", reference_render)
    cfg = dataclasses.replace(cfg, cuda_graphs=True)
    assert train._step_graph(dataclasses.replace(cfg, cuda_graphs=False), "cpu") is None
    graphed = train.Trainer(cfg).fit_pack(jobs)
    for a, g in zip(eager, graphed):
        assert all(torch.equal(a.params[k], g.params[k]) for k in a.params)
        assert all(
            torch.equal(u, v)
            for u, v in zip(a.field.state_dict().values(), g.field.state_dict().values())
        )
    c = cfg
    # the iterations whose step differs from the one before: new parameters after a densification or
    # an opacity reset, a new SH band, the deformation's start
    renewed = [
        it + 1
        for it in range(1, c.iterations)
        if (c.densify_from < it < c.densify_until and it % c.densify_every == 0)
        or it % c.opacity_reset_every == 0
    ]
    bands = [
        it
        for it in range(2, c.iterations + 1)
        if min(c.sh_degree, (it - 1) // c.sh_increase_every)
        != min(c.sh_degree, (it - 2) // c.sh_increase_every)
    ]
    changes = set(renewed) | set(bands) | {c.warmup}
    assert len(changes) >= 4  # the schedule exercises each kind
    assert graphed[0].timings["cuda_graph_captures_step"] == len(captures) == 1 + len(changes)
    assert 0 < graphed[0].timings["cuda_graph_capture_s"] < graphed[0].timings["fit_s"]
    # the reference rasterizer reports no tile pairs
    assert graphed[0].timings["isect_regrowths"] == 0


def test_a_render_short_of_tile_capacity_is_drawn_again(monkeypatch, eager_pack):
    """``fixed_isect``: a render whose tile pairs exceed the capacity is drawn again with a larger
    one before its loss is used, so the fit is the one that never ran short (the eager fit, bit for
    bit), eager and as the graphed step (CPU stand-in); each shortfall grows the capacity once and
    is counted."""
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
    monkeypatch.setattr(
        torch.cuda, "make_graphed_callables", _eager_graph_capture([], check_sync=False)
    )
    on_cuda = train._step_graph
    monkeypatch.setattr(train, "_step_graph", lambda c, _dev: on_cuda(c, "cuda"))
    for extra in ({"fixed_isect": True}, {"cuda_graphs": True}):
        calls.clear()
        fits = train.Trainer(dataclasses.replace(cfg, **extra)).fit_pack(jobs)
        for a, f in zip(eager, fits):
            assert all(torch.equal(a.params[k], f.params[k]) for k in a.params), extra
        assert fits[0].timings["isect_regrowths"] == len(short)
        assert len(calls) == cfg.iterations + len(short)
        # each redraw with a larger capacity
        assert all(calls[k] > calls[k - 1] for k in (7, 8, 40))


def test_the_fit_is_the_same_under_torchs_adam(monkeypatch, eager_pack):
    """The CPU fit's own Adam (``splat.adam``) changes no result: the eager pack, fitted again with
    ``torch.optim.Adam``, is bit-identical (parameters, deformation field)."""
    from geot2v.splat import train

    jobs, ours = eager_pack
    monkeypatch.setattr(
        train, "adam", lambda params, lr, eps, device: torch.optim.Adam(params, lr=lr, eps=eps)
    )
    theirs = train.Trainer(_pack_cfg()).fit_pack(jobs)
    for a, t in zip(ours, theirs):
        assert all(torch.equal(a.params[k], t.params[k]) for k in a.params)
        assert all(
            torch.equal(u, v)
            for u, v in zip(a.field.state_dict().values(), t.field.state_dict().values())
        )
