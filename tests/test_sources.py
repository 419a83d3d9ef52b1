"""Real static sources from ../shared/data load with their poses (skipped where absent)."""

import numpy as np
import pytest

from controlbench.sources import RealSource, read_llff_poses, sample_subtrajectories, shared_sources, subtrajectory_clip
from geot2v.clip import fair_intrinsics
from geot2v.geometry import camera_centers, rotation_angle_deg, umeyama_sim3


def test_fair_intrinsics_closed_form():
    K = np.array([[500.0, 0, 400], [0, 500, 300], [0, 0, 1]])
    Kf = fair_intrinsics(K, (600, 800), 256)  # scale 256/600, width 341 -> crop 42 px
    s = 256 / 600
    assert np.isclose(Kf[0, 0], 500 * 341 / 800) and np.isclose(Kf[1, 1], 500 * s)
    assert np.isclose(Kf[0, 2], 400 * 341 / 800 - (341 - 256) // 2) and np.isclose(Kf[1, 2], 128)


def test_subtrajectories_are_ordered_runs():
    runs = sample_subtrajectories(77, 20, seed=0, strides=(1, 2), length=49)
    assert len(runs) == 20
    for r in runs:
        d = np.diff(r)
        assert len(set(d.tolist())) == 1 and abs(d[0]) in (1, 2)
        assert r.min() >= 0 and r.max() < 77
    assert [r.tolist() for r in runs] == [r.tolist() for r in sample_subtrajectories(77, 20, 0, (1, 2), 49)]


@pytest.mark.realdata
def test_shared_sources_load_with_poses(shared_data):
    srcs = {s.name: s for s in shared_sources(shared_data / "real_static")}
    assert "cup" in srcs and any(n.startswith("re10k_") for n in srcs)
    clip, gt = srcs["cup"].load()
    assert clip.n_frames == 77 and gt.has_cameras and gt.notes["posed_frames"] == 77
    # the LLFF poses of the same images agree with the COLMAP model up to a similarity
    K2, T2 = read_llff_poses(shared_data / "real_static/cup/poses_bounds.npy", clip.hw)
    from pathlib import Path

    from geot2v.io.video import list_frames

    files = list_frames(Path(srcs["cup"].path))
    names = sorted(f.name for f in files)
    order = [names.index(f.name) for f in files]
    T2 = T2[order][np.array(clip.meta["view_order"])]  # the cup views are reordered along their path
    c1, c2 = camera_centers(gt.T_w2c), camera_centers(T2)
    s, R, t = umeyama_sim3(c2, c1)
    assert np.abs(s * c2 @ R.T + t - c1).max() < 1e-6 * np.abs(c1).max()
    rel = lambda Rs: np.einsum("nij,nkj->nik", Rs[1:], Rs[:-1])
    assert rotation_angle_deg(rel(gt.T_w2c[:, :, :3]), rel(T2[:, :, :3])).max() < 1e-4
    # pose ordering makes a path: the mean step between consecutive views shrinks
    from geot2v.geometry import camera_centers as cc

    raw = cc(read_llff_poses(shared_data / "real_static/cup/poses_bounds.npy", clip.hw)[1][order])
    step = lambda c: np.linalg.norm(np.diff(c, axis=0), axis=1).mean()
    assert step(c1) < 0.8 * step(raw)

    re = next(s for n, s in srcs.items() if n.startswith("re10k_"))
    c, g = re.load()
    assert c.n_frames == 25 and g.K.shape == (25, 3, 3) and np.isclose(g.K[0, 0, 2], c.hw[1] / 2)
    frames, gf = subtrajectory_clip(c, g, np.arange(25))
    # a short run stays short (each frame once); the profile's fair format spreads it over 49 frames
    assert frames.shape == (25, 256, 256, 3) and gf.K.shape == (25, 3, 3)
    from geot2v.clip import FairFormat, to_fair_format
    from geot2v.io.video import clip_from_frames
    from geot2v.metrics.flow import cemr_pairs

    fair = to_fair_format(clip_from_frames(frames, 8.0, "run"), FairFormat())
    src = fair.meta["fair_format"]["source_indices"]
    assert fair.n_frames == 49 and sorted(set(src)) == list(range(25))
    assert all(src[i] != src[i + 1] for i in cemr_pairs(49, source_indices=src))
    # 576x320 resizes to 461x256 (odd width), so the crop centre is half a pixel off 128
    assert np.isclose(gf.K[0, 0, 2], 128.5) and np.isclose(gf.K[0, 1, 2], 128)


def test_missing_pose_file_is_typed(tmp_path):
    from geot2v.errors import InputError
    from geot2v.io.video import write_png_folder

    write_png_folder(tmp_path / "f", np.zeros((3, 8, 8, 3), np.uint8))
    with pytest.raises(InputError, match="pose"):
        RealSource("x", str(tmp_path / "f"), str(tmp_path / "nope.txt")).load()
