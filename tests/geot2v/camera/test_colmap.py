"""The offline COLMAP backend: fill rule, confidence, a procedural orbit."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest


def test_colmap_fill_rule():
    from geot2v.camera.colmap import fill_missing
    from geot2v.geometry import camera_centers

    T = np.zeros((5, 3, 4))
    T[:, :, :3] = np.eye(3)
    T[:, 0, 3] = -np.arange(5.0)
    status = ["registered", "unposed", "registered", "registered", "unposed"]
    T2 = T.copy()
    T2[[1, 4]] = np.nan
    Tf, st_ = fill_missing(T2, status)
    assert st_ == ["registered", "interpolated", "registered", "registered", "held"]
    assert np.allclose(camera_centers(Tf)[1], [1, 0, 0]) and np.allclose(
        camera_centers(Tf)[4], [3, 0, 0]
    )


def _poses_along(C: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
    R = np.repeat(np.eye(3)[None], len(C), 0) if R is None else R
    return np.concatenate([R, -np.einsum("nij,nj->ni", R, C)[..., None]], 2)


def test_path_outliers_find_misplaced_frames_and_spare_a_jittery_orbit():
    """A hand-held orbit (steps jittered by up to half their length) keeps every frame; one frame
    thrown 30 steps off and two neighbours thrown together are unposed; the rejected frames are then
    filled between their neighbours, so the path's turn returns to the orbit's."""
    from geot2v.camera.colmap import fill_missing, path_outliers
    from geot2v.trajectory import trajectory_descriptors

    rng = np.random.default_rng(0)
    a = np.linspace(0, np.pi / 2, 49)
    C = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)
    step = np.linalg.norm(C[1] - C[0])
    C += rng.uniform(-0.25, 0.25, C.shape) * step
    status = ["registered"] * 49
    assert path_outliers(_poses_along(C), status, steps=10.0) == []
    bad = C.copy()
    bad[20] += [0, 0, 30 * step]
    bad[33:35] += [30 * step, 0, 0]
    T = _poses_along(bad)
    out = path_outliers(T, status, steps=10.0)
    assert out == [20, 33, 34]
    assert path_outliers(T, status, steps=0.0) == []  # the check off
    T[out] = np.nan
    Tf, st = fill_missing(T, ["unposed" if i in out else s for i, s in enumerate(status)])
    assert [st[i] for i in out] == ["interpolated"] * 3
    clean, thrown = (
        trajectory_descriptors(_poses_along(C)).turn_deg,
        trajectory_descriptors(_poses_along(bad)).turn_deg,
    )
    assert abs(trajectory_descriptors(Tf).turn_deg - clean) < 0.25 * abs(thrown - clean)


def test_confidence_rule():
    from geot2v.camera.colmap import confidence

    good, _ = confidence(1.0, 0.5, 1.0, 2000, 8.0)
    assert good == 1.0
    assert confidence(0.5, 0.5, 1.0, 2000, 8.0)[0] == 0.5
    assert confidence(1.0, 3.5, 1.0, 2000, 8.0)[0] == 0.0
    assert confidence(1.0, 0.5, 3.0, 2000, 8.0)[0] == 0.25


def test_pycolmap_import_order_does_not_break_png_writing(tmp_path):
    """pycolmap and OpenCV bundle zlib/libpng: geot2v._pycolmap loads cv2 first (a subprocess,
    because the failure mode is an abort)."""

    code = (
        "from geot2v._pycolmap import pycolmap\nimport cv2, numpy as np\n"
        f"cv2.imwrite({str(tmp_path / 'x.png')!r}, np.zeros((32, 32, 3), np.uint8)); print('ok')"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-500:]


def test_colmap_backend_on_a_procedural_orbit(tmp_path):
    """The offline backend end to end on a short rendered orbit with exact cameras: every frame
    posed, relative rotations within 2 degrees of the truth, and the model in VGGT's convention
    (first camera at the origin, median point distance 1)."""
    pytest.importorskip("pycolmap")
    from controlbench.scenes import PathSpec, RenderSpec, render_clip
    from geot2v.camera.colmap import ColmapCameras
    from geot2v.geometry import rotation_angle_deg

    frames, gt = render_clip(
        "object_centric", 0, PathSpec("orbit", "fast", 16, seed=0), RenderSpec(128, 1)
    )
    cams = ColmapCameras().estimate(frames, tmp_path / "work")
    assert cams.posed.all(), cams.frame_status
    assert np.allclose(cams.T_w2c[0][:3, :4], np.eye(4)[:3], atol=1e-6)
    assert np.isclose(np.median(np.linalg.norm(cams.points, axis=1)), 1.0, rtol=1e-4)
    assert cams.provenance["world_frame"]["frame"] == 0
    R, Rg = cams.T_w2c[:, :3, :3], gt.T_w2c[:, :3, :3]
    rel = rotation_angle_deg(R[1:] @ np.swapaxes(R[:-1], 1, 2), Rg[1:] @ np.swapaxes(Rg[:-1], 1, 2))
    assert rel.max() < 2.0, rel


def test_colmap_logs_stay_in_the_clip_folder(tmp_path):
    """COLMAP's glog files go to the camera stage's work folder, not /tmp (dozens after a panel
    before)."""
    import glob
    import tempfile

    from geot2v.camera.colmap import ColmapCameras

    before = set(glob.glob(str(Path(tempfile.gettempdir()) / "*.log.*")))
    rng = np.random.default_rng(1)
    cams = ColmapCameras().estimate(
        (rng.random((6, 48, 48, 3)) * 255).astype(np.uint8), tmp_path / "work"
    )
    assert not cams.ok and (tmp_path / "work" / "log").is_dir()
    assert set(glob.glob(str(Path(tempfile.gettempdir()) / "*.log.*"))) == before


@pytest.mark.realdata
def test_points_a_bundle_adjustment_sent_to_infinity_are_filtered(shared_data, tmp_path):
    """A generated clip whose final bundle adjustment sends points to 10^5-10^13 units (their rays
    meeting at 0 degrees): COLMAP's point filter after it leaves only points near the scene (median
    distance 1), so no Gaussian starts where the deformation MLP reads a raw position of that size
    (the clip's deformation energy read 956 before); without the filter the same reconstruction
    keeps them."""
    pytest.importorskip("pycolmap")
    import dataclasses

    from geot2v.camera.colmap import ColmapCameras
    from geot2v.io.video import load_fair
    from geot2v.presets import get_preset

    pr = get_preset("smoke:camera=colmap")
    frames = load_fair(
        shared_data / "generated" / "cogvideox-2b" / "2.mp4",
        dataclasses.replace(pr.fmt, size=pr.camera_size),
    ).frames
    kept = ColmapCameras(max_points=pr.max_init_points).estimate(frames, tmp_path / "a")
    raw = ColmapCameras(
        max_points=pr.max_init_points, filter_max_reproj_error=1e9, filter_min_tri_angle=0.0
    ).estimate(frames, tmp_path / "b")
    assert kept.posed.all() and raw.posed.all()
    # what the bundle adjustment did (median: 1)
    assert np.linalg.norm(raw.points, axis=1).max() > 1e4
    assert np.linalg.norm(kept.points, axis=1).max() < 100.0
    assert kept.evidence["bundle_adjustment"]["points_filtered"] > 0
    assert len(kept.points) < len(raw.points)


def test_late_registration_recovers_the_mappers_pose(tmp_path):
    """A frame registered late (absolute pose from its verified matches to the model's points) lands
    where the mapper put it: on a rendered orbit, each of three frames re-registered against the
    others' points is within 0.5 degrees and 2 % of the path's length of its mapped pose."""
    pytest.importorskip("pycolmap")
    from controlbench.scenes import PathSpec, RenderSpec, render_clip
    from geot2v.camera.colmap import ColmapCameras
    from geot2v.geometry import camera_centers, focal_from_fov, rotation_angle_deg

    frames, _ = render_clip(
        "object_centric", 0, PathSpec("orbit", "fast", 16, seed=0), RenderSpec(128, 1)
    )
    cc = ColmapCameras()
    recs, db, names = cc._reconstruct(
        frames, tmp_path / "work", focal_from_fov(cc.cfg.fov_prior_deg, 128)
    )
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    mapped = {im.name: im.cam_from_world().matrix() for im in rec.images.values() if im.has_pose}
    assert len(mapped) == len(frames)
    C = camera_centers(np.array([mapped[n] for n in names]))
    path = np.linalg.norm(np.diff(C, axis=0), axis=1).sum()
    late = dict(cc._register_late(rec, db, names, [2, 8, 14]))
    assert sorted(late) == [2, 8, 14]
    for i, M in late.items():
        ref = mapped[names[i]]
        assert rotation_angle_deg(M[None, :3, :3], ref[None, :3, :3])[0] < 0.5
        assert np.linalg.norm(camera_centers(M[None])[0] - C[i]) < 0.02 * path
