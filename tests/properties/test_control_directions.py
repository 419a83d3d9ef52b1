"""Metric directions on randomly drawn procedural scenes, camera paths and control strengths.

Default tier (cheap): the ground-truth rigid flow stands in for the flow of a perfect static
render, so CEMR and the photometric static residual are evaluated without fitting Gaussians;
each control is compared with its own source clip. Slow tier (``-m slow``): the same draws
through full smoke-preset profiles.
"""

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from controlbench.scenes import PathSpec, RenderSpec, render_clip
from controlbench.transforms import apply_control
from geot2v.flow import get_flow_backend
from geot2v.metrics.flow import cemr, mean_flow_magnitude
from geot2v.metrics.image import dssim_per_frame, psnr_per_frame
from geot2v.trajectory import active_gate, trajectory_descriptors
from tests.properties.strategies import path_families, scene_kinds, seeds

FB = get_flow_backend("farneback")
PAIRS = (0, 4)
CHEAP = settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _clip(kind, fam, seed):
    # slow paths, supersampled 64^2: a few px per step, where Farneback and rigid-flow validity hold
    frames, gt = render_clip(
        kind, seed % 1000, PathSpec(fam, "slow", 9, seed=seed), RenderSpec(64, 2)
    )
    assume(all(gt.flow_valid[i].mean() > 0.2 for i in PAIRS))
    return frames, gt


def _rigid_cemr(frames, gt_src):
    """CEMR of ``frames`` against the source's rigid flow (a perfect static render's flow)."""
    v = np.stack([gt_src.flow_valid[i][..., None] for i in PAIRS])
    f_obs = np.stack([FB(frames[i], frames[i + 1]) for i in PAIRS]) * v
    f_rig = np.stack([gt_src.flow[i] for i in PAIRS]) * v
    return cemr(f_obs, f_rig)[0]


def _static_residual(frames, gt_src, sigma: float = 1.5):
    """Photometric residual of frame t+1 warped back by the source's rigid flow (static error),
    measured after a Gaussian low-pass (``sigma`` px). At 64^2 the bilinear warp of a busy texture
    aliases; on appearance_stress that error (~13 grey levels) was as large as a half-strength
    repaint's change and hypothesis found a draw where darkening the texture lowered it (seed 988:
    12.84 vs 12.93 unfiltered, ratio 1.08 after the low-pass; 16 other draws 1.05-3.1)."""
    h, w = frames.shape[1:3]
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    errs = []
    for i in PAIRS:
        f = gt_src.flow[i]
        nxt, cur = (
            cv2.GaussianBlur(x.astype(np.float32), (0, 0), sigma)
            for x in (frames[i + 1], frames[i])
        )
        warped = cv2.remap(nxt, jj + f[..., 0], ii + f[..., 1], cv2.INTER_LINEAR)
        errs.append(np.abs(warped - cur)[gt_src.flow_valid[i]].mean())
    return float(np.mean(errs))


@CHEAP
@given(scene_kinds, path_families, seeds)
def test_frozen_collapses_flow_and_gate(kind, fam, seed):
    frames, gt = render_clip(
        kind, seed % 1000, PathSpec(fam, "slow", 9, seed=seed), RenderSpec(64, 2)
    )
    out, g = apply_control("frozen", frames, gt, seed=seed)
    flow = mean_flow_magnitude(np.stack([FB(out[i], out[i + 1]) for i in range(8)]))
    assert flow < 0.26
    assert not active_gate(flow, trajectory_descriptors(g.T_w2c, g.K, 64)).active
    # nothing moves and the (constant) cameras predict nothing: CEMR carries no positive evidence
    # (Farneback returns ~1e-3 px of spurious flow on identical frames, so it is ~0, not -1)
    assert cemr(np.stack([FB(out[i], out[i + 1]) for i in PAIRS]), g.flow[list(PAIRS)])[0] < 0.05


@CHEAP
@given(scene_kinds, st.sampled_from(["orbit", "dolly", "lateral"]), seeds, st.floats(0.4, 1.0))
@example("appearance_stress", "orbit", 988, 0.5)  # the draw that broke the unfiltered residual
def test_repaint_raises_static_residual(kind, fam, seed, strength):
    frames, gt = _clip(kind, fam, seed)
    out, _ = apply_control(
        "texture_repaint", frames, gt, {"strength": strength, "area": 0.4}, seed=seed
    )
    assert _static_residual(out, gt) > _static_residual(frames, gt)


@CHEAP
@given(scene_kinds, st.sampled_from(["orbit", "dolly", "lateral"]), seeds, st.floats(0.05, 0.12))
def test_tps_warp_breaks_rigid_explanation(kind, fam, seed, strength):
    frames, gt = _clip(kind, fam, seed)
    out, _ = apply_control("tps_warp", frames, gt, {"strength": strength, "cycles": 2.0}, seed=seed)
    assert _static_residual(out, gt) > _static_residual(frames, gt)


@CHEAP
@given(scene_kinds, st.sampled_from(["orbit", "dolly", "lateral"]), seeds)
def test_source_motion_is_camera_explained(kind, fam, seed):
    frames, gt = _clip(kind, fam, seed)
    src = _rigid_cemr(frames, gt)
    # the property needs motion that the flow backend sees as camera-explained in the source:
    # repeated structure can defeat Farneback at 64^2 (hypothesis drew repeated_structure / orbit /
    # seed 1, whose source CEMR is -0.47 and its shuffle's -0.43), and then there is no explanation
    # to break
    assume(src > 0.5)
    shuffled, sgt = apply_control("shuffled", frames, gt, seed=seed)
    # the measured pairs must be permuted: a draw that keeps every one of them as two consecutive
    # source frames in order (hypothesis drew object_centric / lateral / seed 17094485, permutation
    # [0, 1, 4, 2, 6, 7, ...]: pairs (0, 1) and (6, 7) of a constant-speed path) shows the source's
    # own motion at each
    perm = sgt.notes["permutation"]
    assume(any(perm[i + 1] != perm[i] + 1 for i in PAIRS))
    # permuted frames are not explained by the source's cameras (the pairwise direction)
    assert _rigid_cemr(shuffled, gt) < src


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000))
def test_identity_renders_give_zero_error_and_gap(seed):
    rng = np.random.default_rng(seed)
    v = rng.integers(0, 256, (3, 24, 24, 3), dtype=np.uint8)
    e = dssim_per_frame(v, v)
    assert np.allclose(e, 0, atol=1e-6)
    assert np.isinf(psnr_per_frame(v, v)).all()
    f = rng.normal(0, 2, (3, 24, 24, 2))
    assert cemr(f, f)[0] == 1.0
    e_fit, e_med = e.mean(), dssim_per_frame(v, v).mean()
    assert e_med - e_fit == 0.0  # renders equal to the video: no static-vs-flexible gap


@pytest.mark.slow
@settings(max_examples=3, deadline=None)
@given(scene_kinds, st.sampled_from(["orbit", "lateral"]), seeds)
def test_full_profile_directions(tmp_path_factory, kind, fam, seed):
    """Full smoke profiles: repaint raises E_med, TPS raises the gap, against the source."""
    from geot2v.io.video import write_png_folder
    from geot2v.profile import Profiler

    frames, gt = render_clip(
        kind, seed % 1000, PathSpec(fam, "fast", 49, seed=seed), RenderSpec(64, 2)
    )
    root = tmp_path_factory.mktemp("prof")
    gt.save(root / "gt.npz")
    res = {}
    for name, (fr, g) in {
        "src": (frames, gt),
        "repaint": apply_control("texture_repaint", frames, gt, seed=seed),
        "tps": apply_control("tps_warp", frames, gt, {"strength": 0.08}, seed=seed),
    }.items():
        write_png_folder(root / name, fr)
        g.save(root / f"{name}.npz")
        res[name] = (
            Profiler("smoke", out=root / f"p_{name}")
            .run(root / name, gt_path=root / f"{name}.npz")
            .metrics
        )
    assert res["repaint"]["e_med"] > res["src"]["e_med"]
    assert res["tps"]["sf_gap"] > res["src"]["sf_gap"]
