"""Controls: identities at strength 0, closed-form behaviour, ground truth transformed or
undefined."""

import cv2
import numpy as np
import pytest

from controlbench.transforms import CONTROLS, apply_control, tps_eval, tps_fit
from geot2v.errors import SpecError
from tests.conftest import backward_warp


def homography_residual(a, b):
    """Median reprojection error of a RANSAC homography between two frames (px)."""
    sift = cv2.SIFT_create()
    ka, da = sift.detectAndCompute(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), None)
    kb, db = sift.detectAndCompute(cv2.cvtColor(b, cv2.COLOR_RGB2GRAY), None)
    m = cv2.BFMatcher(crossCheck=True).match(da, db)
    pa = np.float32([ka[x.queryIdx].pt for x in m])
    pb = np.float32([kb[x.trainIdx].pt for x in m])
    H, inl = cv2.findHomography(pa, pb, cv2.RANSAC, 3.0)
    proj = cv2.perspectiveTransform(pa[None], H)[0]
    return float(np.median(np.linalg.norm(proj - pb, axis=1))), float(inl.mean())


@pytest.mark.parametrize("name", ["digital_zoom", "lateral_warp", "texture_repaint", "tps_warp"])
def test_strength_zero_is_identity(small_orbit, name):
    frames, gt = small_orbit
    params = {"strength": 0.0}
    if name == "lateral_warp":
        params["shear"] = 0.0
    out, _ = apply_control(name, frames, gt, params, seed=3)
    assert np.array_equal(out, frames)
    if name in ("digital_zoom", "lateral_warp"):  # a still holds one base frame
        out, _ = apply_control(name, frames, gt, {**params, "still": 1.0}, seed=3)
        assert np.array_equal(out, np.repeat(frames[:1], len(frames), 0))


def test_frozen_has_zero_difference_and_zero_flow(small_orbit):
    frames, gt = small_orbit
    out, g = apply_control("frozen", frames, gt, {"frame": 0.5})
    assert np.all(np.diff(out.astype(int), axis=0) == 0)
    assert np.array_equal(out[0], frames[24])
    assert np.all(g.flow == 0) and g.flow_valid.all()
    assert np.allclose(g.T_w2c, gt.T_w2c[24])


def test_shuffled_is_a_permutation(small_orbit):
    frames, gt = small_orbit
    out, g = apply_control("shuffled", frames, gt, seed=11)
    perm = np.array(g.notes["permutation"])
    assert sorted(perm) == list(range(len(frames)))
    assert not np.array_equal(perm, np.arange(len(frames)))
    assert np.array_equal(out, frames[perm]) and g.flow is None
    assert np.allclose(g.T_w2c, gt.T_w2c[perm])


def test_zoom_has_no_parallax_and_the_lateral_warp_no_homography():
    """A zoom into one frame is a homography between its frames (a focal change, no parallax); so
    was a uniform lateral shift (bands = 0), which a panning camera makes; rows sliding in opposite
    directions are not."""
    from controlbench.scenes import PathSpec, RenderSpec, render_clip

    frames, gt = render_clip(
        "indoor_room", 2, PathSpec("orbit", "slow", 9, seed=2), RenderSpec(128, 2)
    )
    zoom, _ = apply_control("digital_zoom", frames, gt, {"strength": 0.4, "still": 1.0}, seed=0)
    slide = {"strength": 0.3, "still": 1.0, "cycles": 0.0}
    uniform, _ = apply_control("lateral_warp", frames, gt, {**slide, "bands": 0.0}, seed=0)
    bands, _ = apply_control("lateral_warp", frames, gt, slide, seed=0)
    for out in (zoom, uniform):
        for t in (0, 4, 7):
            res, inl = homography_residual(out[t], out[t + 1])
            assert res < 0.5 and inl > 0.8, (t, res, inl)
    # the source orbit itself has parallax: a single homography explains it worse
    res_src, _ = homography_residual(frames[0], frames[8])
    assert homography_residual(zoom[0], zoom[8])[0] < res_src
    assert (
        homography_residual(bands[0], bands[8])[0]
        > 2 * homography_residual(uniform[0], uniform[8])[0]
    )


def test_zoom_gt_is_a_focal_change(small_orbit):
    frames, gt = small_orbit
    out, g = apply_control("digital_zoom", frames, gt, {"strength": 0.5, "still": 1.0})
    assert np.allclose(g.K[-1, 0, 0] / g.K[0, 0, 0], 1.5)
    assert np.allclose(g.T_w2c, gt.T_w2c[0])
    # the analytic GT flow explains the zoomed frames
    t = 20
    assert np.abs(backward_warp(out[t + 1], g.flow[t]) - out[t])[g.flow_valid[t]].mean() < 4


def test_lateral_gt_flow(small_orbit):
    frames, gt = small_orbit
    out, g = apply_control(
        "lateral_warp", frames, gt, {"strength": 0.3, "shear": 0.2, "still": 1.0}, seed=1
    )
    assert np.allclose(g.T_w2c, gt.T_w2c[0]) and "image-space" in g.notes["cameras"]
    t = 10
    assert np.abs(backward_warp(out[t + 1], g.flow[t]) - out[t])[g.flow_valid[t]].mean() < 4


def test_zoom_of_a_moving_clip_is_its_acquisition_with_growing_focal(small_orbit):
    """Zooming every frame keeps the source's poses and scales the focal length: frame t of the
    control is frame t of the source seen through K_t = diag(z_t, z_t, 1) K about the principal
    point."""
    frames, gt = small_orbit
    out, g = apply_control("digital_zoom", frames, gt, {"strength": 0.5})
    z = g.K[:, 0, 0] / gt.K[:, 0, 0]
    assert np.allclose(z, 1 + 0.5 * np.linspace(0, 1, len(frames))) and np.allclose(
        g.T_w2c, gt.T_w2c
    )
    assert g.flow is None and np.array_equal(out[0], frames[0])
    t, c = 30, np.array(frames.shape[1:3][::-1]) / 2.0
    # the source pixel at x lands at c + z (x - c) in the control: sample the centre region
    ys, xs = np.mgrid[20:44, 20:44]
    src = frames[t][ys, xs].astype(float)
    dst = out[t][
        np.round(c[1] + z[t] * (ys + 0.5 - c[1]) - 0.5).astype(int),
        np.round(c[0] + z[t] * (xs + 0.5 - c[0]) - 0.5).astype(int),
    ].astype(float)
    assert np.abs(src - dst).mean() < 12


def test_lateral_warp_of_a_moving_clip_keeps_the_source_cameras(small_orbit):
    frames, gt = small_orbit
    slide = {"strength": 0.3, "shear": 0.2, "cycles": 0.0}
    out, g = apply_control("lateral_warp", frames, gt, slide, seed=1)
    assert np.allclose(g.T_w2c, gt.T_w2c) and np.allclose(g.K, gt.K) and g.flow is None
    mid = len(frames) // 2  # the slide is centred on the clip's middle
    assert (
        not np.array_equal(out[-1], frames[-1])
        and np.abs(out[mid].astype(int) - frames[mid]).mean() < 8
    )


def test_repaint_changes_appearance_over_time_only_in_regions(small_orbit):
    frames, gt = small_orbit
    out, g = apply_control("texture_repaint", frames, gt, {"area": 0.2}, seed=2)
    diff = np.abs(out.astype(int) - frames).mean(-1)
    changed = (diff > 10).mean()
    assert 0.03 < changed < 0.5
    assert g.has_cameras  # geometry untouched


def test_repaint_grain_and_renewal_follow_their_parameters():
    """``cells`` sets the texture's grain: with twice the cells the repaint of a flat grey clip has
    more fine detail (mean gradient magnitude, linear in the cells for the bilinear lattice);
    ``renew`` how often it changes: renewed three times, a frame differs more from the next."""
    flat = np.full((9, 96, 96, 3), 128, np.uint8)

    def repaint(**p):
        out, _ = apply_control("texture_repaint", flat, None, {"area": 0.9, "regions": 1, **p}, 0)
        return out.astype(np.float32)

    def detail(cells):
        v = [f[..., 2] for f in repaint(cells=cells)]
        return float(np.mean([np.hypot(cv2.Sobel(g, -1, 1, 0), cv2.Sobel(g, -1, 0, 1)) for g in v]))

    assert detail(16.0) > 1.5 * detail(8.0) > 1.5 * 1.5 * detail(4.0) > 0
    step = {k: float(np.abs(np.diff(repaint(renew=k), axis=0)).mean()) for k in (1, 3)}
    assert step[3] > 2 * step[1] > 0, step


def test_repaint_contrast_bounds_the_painted_brightness():
    """``contrast`` c scales the painted value by 1 - c .. 1 + c over the lattice: on a flat grey
    clip (value 128) the fully painted centre stays inside 128 (1 +- c), spans most of it, and a
    larger c spreads it wider; c = 0 leaves the brightness flat."""
    flat = np.full((5, 96, 96, 3), 128, np.uint8)

    def values(c):
        out, _ = apply_control(
            "texture_repaint", flat, None, {"area": 0.9, "regions": 1, "contrast": c}, 0
        )
        hsv = np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2HSV) for f in out])
        return hsv[:, 40:56, 40:56, 2].astype(float)  # the blob's centre: mask weight 1

    painted = {c: values(c) for c in (0.0, 0.4, 0.7)}
    for c, v in painted.items():
        assert v.min() >= 128 * (1 - c) - 2 and v.max() <= 128 * (1 + c) + 2, (c, v.min(), v.max())
    spread = {c: np.ptp(v) for c, v in painted.items()}
    assert spread[0.0] <= 2
    assert spread[0.7] > 1.4 * spread[0.4] > 0.5 * 2 * 0.4 * 128, spread


def test_tps_fits_control_points_exactly():
    rng = np.random.default_rng(0)
    src = rng.uniform(0, 100, (9, 2))
    val = rng.normal(0, 3, (9, 2))
    coef = tps_fit(src, val, reg=0)
    assert np.allclose(tps_eval(src, coef, src), val, atol=1e-8)
    # affine data is reproduced everywhere (the TPS bending part vanishes)
    aff = src @ np.array([[0.1, 0.2], [-0.3, 0.05]]) + 1.5
    c2 = tps_fit(src, aff, reg=0)
    q = rng.uniform(0, 100, (20, 2))
    assert np.allclose(
        tps_eval(src, c2, q), q @ np.array([[0.1, 0.2], [-0.3, 0.05]]) + 1.5, atol=1e-6
    )


def test_tps_warp_moves_foreground_not_background(small_orbit):
    frames, gt = small_orbit
    out, g = apply_control("tps_warp", frames, gt, {"strength": 0.08}, seed=4)
    assert g.flow is None and "flow" in g.notes
    d = gt.depth[24]
    fg = d <= np.percentile(d[np.isfinite(d)], 20)
    bg = d >= np.percentile(d[np.isfinite(d)], 80)
    diff = np.abs(out[24].astype(int) - frames[24]).mean(-1)
    assert diff[fg].mean() > 3 * diff[bg].mean() + 0.5


def test_occlusion_swap_invalidates_patch_flow(small_orbit):
    frames, gt = small_orbit
    out, g = apply_control("occlusion_swap", frames, gt, seed=5)
    assert g.flow_valid.sum() < gt.flow_valid.sum()
    assert (
        np.abs(out[24].astype(int) - out[23]).sum()
        > np.abs(frames[24].astype(int) - frames[23]).sum()
    )


def test_params_are_validated():
    with pytest.raises(SpecError, match="outside"):
        CONTROLS["tps_warp"].resolve({"strength": 5})
    with pytest.raises(SpecError, match="unknown parameter"):
        CONTROLS["frozen"].resolve({"strenght": 1})


def test_controls_are_pure(small_orbit):
    frames, gt = small_orbit
    for name in CONTROLS:
        a, _ = apply_control(name, frames, gt, seed=9)
        b, _ = apply_control(name, frames, gt, seed=9)
        assert np.array_equal(a, b), name


def _warped_flow(gt, d, t):
    """The flow of a lateral-warped moving clip from frame t to t+1, its depth and valid mask, in
    the warped frame's pixels: the pixel q = (x, y) shows source pixel p = (x - d_t(y), y), which
    moves by the source flow F(p) and is shown at p + F(p) + (d_{t+1}(y + F_y), 0)."""
    import cv2

    h, w = gt.depth.shape[1:]
    jj, ii = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    px = jj - d[t][:, None]
    F = np.stack(
        [
            cv2.remap(gt.flow[t][..., c].astype(np.float32), px, ii, cv2.INTER_LINEAR)
            for c in range(2)
        ],
        -1,
    )
    Z = cv2.remap(gt.depth[t].astype(np.float32), px, ii, cv2.INTER_NEAREST)
    V = (
        cv2.remap(gt.flow_valid[t].astype(np.uint8), px, ii, cv2.INTER_NEAREST).astype(bool)
        & (px >= 0)
        & (px <= w - 1)
    )
    F[..., 0] += (
        np.interp((ii + F[..., 1]).ravel(), np.arange(h), d[t + 1]).reshape(h, w) - d[t][:, None]
    )
    return F, Z, V


@pytest.mark.parametrize(
    "scene, path",
    [("object_centric", "orbit"), ("indoor_room", "lateral"), ("outdoor_street", "dolly")],
)
def test_no_rigid_camera_explains_the_lateral_warp(scene, path):
    """With the procedural ground truth (depth, flow, cameras), the best rigid camera motion
    explains a static scene's flow exactly and a uniform shift nearly so (a pan makes it, and a pan
    to and fro a shift back and forth), but not rows sliding, or moving back and forth, in opposite
    directions: the lateral warp's residual is several times the uniform shift's."""
    from controlbench.scenes import PathSpec, RenderSpec, render_clip
    from controlbench.transforms import lateral_displacement
    from geot2v.geometry import rigid_flow_residual

    frames, gt = render_clip(scene, 0, PathSpec(path, "slow", 49, seed=0), RenderSpec(64, 2))
    h, w = frames.shape[1:3]
    ts = range(0, 48, 6)
    source = np.median(
        [rigid_flow_residual(gt.flow[t], gt.depth[t], gt.K[t], gt.flow_valid[t]) for t in ts]
    )
    res = {}
    # 0: the former uniform shift; 2: bands sliding apart; "one way": bands sliding one way,
    # unevenly; "shake": a uniform shift back and forth (a camera panning to and fro); "osc": bands
    # moving apart and back (the default warp)
    for key, strength, bands, opposed, cycles in (
        (0.0, 0.5, 0.0, 1.0, 0.0),
        (2.0, 0.5, 2.0, 1.0, 0.0),
        ("one way", 0.5, 2.0, 0.0, 0.0),
        ("shake", 0.06, 0.0, 1.0, 10.0),
        ("osc", 0.06, 2.0, 1.0, 10.0),
    ):
        d = lateral_displacement(h, w, 49, strength, bands, 0.0, opposed=opposed, cycles=cycles)
        fzv = [_warped_flow(gt, d[..., 0], t) for t in ts]
        res[key] = np.median(
            [rigid_flow_residual(F, Z, gt.K[t], V) for (F, Z, V), t in zip(fzv, ts)]
        )
    assert source < 0.02 and res[0.0] < 0.15 and res["shake"] < 0.25
    assert res[2.0] > 0.25 and res[2.0] > 3 * res[0.0], (source, res)
    assert res["one way"] > 2 * res[0.0], (source, res)
    assert res["osc"] > 0.25 and res["osc"] > 3 * res["shake"], (source, res)
