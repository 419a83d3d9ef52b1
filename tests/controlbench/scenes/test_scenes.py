"""Ground truth of the procedural scenes is right: checked against closed forms and warping."""

import numpy as np
import pytest

from controlbench.scenes import (
    PATH_FAMILIES,
    SCENE_KINDS,
    PathSpec,
    RenderSpec,
    build_scene,
    camera_path,
    render_clip,
)
from geot2v.errors import SpecError
from geot2v.geometry import camera_centers
from tests.conftest import backward_warp


@pytest.mark.parametrize("kind", SCENE_KINDS)
def test_gt_flow_explains_next_frame(kind):
    frames, gt = render_clip(kind, 3, PathSpec("lateral", "fast", 9, seed=3), RenderSpec(96, 2))
    for t in range(4):
        v = gt.flow_valid[t]
        assert v.mean() > 0.3
        err = np.abs(backward_warp(frames[t + 1], gt.flow[t]) - frames[t])[v].mean()
        err_bad = np.abs(backward_warp(frames[t + 1], gt.flow[t] + 2.5) - frames[t])[v].mean()
        # absolute bound loosened for appearance_stress: its high-frequency texture makes
        # bilinear resampling itself cost several grey levels; the ratio below is the real test
        assert err < (12.0 if kind == "appearance_stress" else 6.0), (kind, t, err)
        assert err_bad > 2 * err, (kind, t, err, err_bad)


def test_depth_reprojects_between_frames(small_lateral):
    frames, gt = small_lateral
    K, T, D = gt.K[0], gt.T_w2c, gt.depth
    h, w = D.shape[1:]
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    z = D[0]
    ok = np.isfinite(z)
    Xc = np.stack([(jj - K[0, 2]) / K[0, 0] * z, (ii - K[1, 2]) / K[1, 1] * z, z], -1)[ok]
    Xw = (Xc - T[0, :3, 3]) @ T[0, :3, :3]  # R^T (x - t)
    X1 = Xw @ T[1, :3, :3].T + T[1, :3, 3]
    u = X1[:, 0] / X1[:, 2] * K[0, 0] + K[0, 2]
    v = X1[:, 1] / X1[:, 2] * K[1, 1] + K[1, 2]
    flow_from_depth = np.stack([u - jj[ok], v - ii[ok]], -1)
    valid = gt.flow_valid[0][ok]
    assert np.abs(flow_from_depth[valid] - gt.flow[0][ok][valid]).max() < 1e-3


def test_orbit_centres_lie_on_circle():
    sc = build_scene("object_centric", 0)
    T = camera_path(PathSpec("orbit", "fast", 49, seed=0), sc.eye, sc.target, sc.orbit_center)
    c = camera_centers(T)
    oc = np.asarray(sc.orbit_center)
    r = np.linalg.norm((c - oc)[:, [0, 2]], axis=1)
    assert np.ptp(r) < 1e-9 and np.ptp(c[:, 1]) < 1e-9
    ang = np.degrees(np.unwrap(np.arctan2(c[:, 0] - oc[0], c[:, 2] - oc[2])))
    assert 85 < abs(ang[-1] - ang[0]) < 115  # fast orbit: 100 deg +-10%


@pytest.mark.parametrize("fam", PATH_FAMILIES)
def test_paths_are_proper_rotations_and_seeded(fam):
    sc = build_scene("indoor_room", 0)
    T1 = camera_path(PathSpec(fam, "slow", 12, seed=5), sc.eye, sc.target, sc.orbit_center)
    T2 = camera_path(PathSpec(fam, "slow", 12, seed=5), sc.eye, sc.target, sc.orbit_center)
    R = T1[:, :, :3]
    assert np.allclose(np.einsum("nij,nkj->nik", R, R), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1)
    assert np.array_equal(T1, T2)


def test_fast_moves_more_than_slow():
    sc = build_scene("outdoor_street", 0)
    for fam in ("dolly", "lateral"):
        d = {}
        for sp in ("slow", "fast"):
            c = camera_centers(
                camera_path(PathSpec(fam, sp, 10, seed=0), sc.eye, sc.target, sc.orbit_center)
            )
            d[sp] = np.linalg.norm(c[-1] - c[0])
        assert d["fast"] > 1.5 * d["slow"]


def test_render_is_deterministic():
    a, ga = render_clip(
        "appearance_stress", 7, PathSpec("tilt", "slow", 3, seed=7), RenderSpec(32, 1)
    )
    b, gb = render_clip(
        "appearance_stress", 7, PathSpec("tilt", "slow", 3, seed=7), RenderSpec(32, 1)
    )
    assert np.array_equal(a, b) and np.array_equal(ga.flow, gb.flow)


def test_unknown_scene_and_path_are_spec_errors():
    with pytest.raises(SpecError, match="scene"):
        build_scene("castle", 0)
    with pytest.raises(SpecError, match="path.family"):
        PathSpec("spiral")
