"""Real static sources from ../shared/data load with their poses (skipped where absent)."""

import numpy as np
import pytest

from controlbench.sources import (
    RealSource,
    discover_sources,
    distinct_windows,
    read_llff_poses,
    read_nerf_poses,
    subtrajectory_clip,
)
from geot2v.clip import fair_intrinsics
from geot2v.geometry import camera_centers, rotation_angle_deg, umeyama_sim3


def test_fair_intrinsics_closed_form():
    K = np.array([[500.0, 0, 400], [0, 500, 300], [0, 0, 1]])
    Kf = fair_intrinsics(K, (600, 800), 256)  # scale 256/600, width 341 -> crop 42 px
    s = 256 / 600
    assert np.isclose(Kf[0, 0], 500 * 341 / 800) and np.isclose(Kf[1, 1], 500 * s)
    assert np.isclose(Kf[0, 2], 400 * 341 / 800 - (341 - 256) // 2) and np.isclose(Kf[1, 2], 128)


def test_windows_are_runs_of_distinct_frames_sharing_at_most_half():
    ws = distinct_windows(300, strides=(1, 2, 3, 4), length=49, seed=0)
    sets = [set(w.indices.tolist()) for w in ws]
    for w, f in zip(ws, sets):
        d = np.diff(w.indices)
        # no frame twice, one stride
        assert len(f) == 49 and len(set(d.tolist())) == 1 and abs(d[0]) == w.stride
        assert w.indices.min() >= 0 and w.indices.max() < 300
    assert max(len(a & b) for i, a in enumerate(sets) for b in sets[i + 1 :]) <= 24
    assert 1 in {w.stride for w in ws} <= {1, 2, 3, 4} and len({w.stride for w in ws}) > 1
    assert {w.reverse for w in ws} == {True, False}
    assert ws == distinct_windows(300, strides=(1, 2, 3, 4), length=49, seed=0)  # seeded
    # greedy along (stride, start): at stride 1 every 25th start is taken, and no later stride fits
    # between
    assert [
        w.start for w in sorted(ws, key=lambda w: (w.stride, w.start)) if w.stride == 1
    ] == list(range(0, 252, 25))
    assert (
        distinct_windows(48, strides=(1,), length=49) == []
        and len(distinct_windows(49, (1,), 49)) == 1
    )


def test_a_source_is_classified_from_its_frames():
    """A smooth pan is a continuous acquisition; the same views shuffled, or with a cut, are not."""
    from controlbench.sources import classify
    from geot2v.clip import Clip
    from geot2v.groundtruth import GroundTruth

    rng = np.random.default_rng(0)
    wide = (rng.random((64, 400, 3)) * 255).astype(np.uint8)
    import cv2

    wide = cv2.normalize(cv2.GaussianBlur(wide, (0, 0), 8), None, 0, 255, cv2.NORM_MINMAX)
    frames = np.stack([wide[:, i * 2 : i * 2 + 64] for i in range(120)])
    k = classify("pan", Clip(frames, 8.0, "pan", "0"), GroundTruth())
    assert k.kind == "continuous" and k.continuity < 0.3 and not k.posed
    shuffled = classify("set", Clip(frames[rng.permutation(120)], 8.0, "set", "0"), GroundTruth())
    assert shuffled.kind == "view_set" and "far apart" in shuffled.reason
    cut = np.concatenate([frames[:60], 255 - frames[60:]])
    k = classify("cut", Clip(cut, 8.0, "cut", "0"), GroundTruth())
    assert k.kind == "view_set" and "a cut" in k.reason
    forced = classify("pan", Clip(frames, 8.0, "pan", "0"), GroundTruth(), override="view_set")
    assert forced.kind == "view_set" and "by the spec" in forced.reason


def test_discovery_finds_every_layout(tmp_path):
    """Frame folders (bare or under images/), videos, and their poses: COLMAP, LLFF, NeRF,
    RealEstate10K."""
    import json

    from geot2v.io.video import write_mp4, write_png_folder

    frames = (np.random.default_rng(0).random((10, 16, 16, 3)) * 255).astype(np.uint8)
    write_png_folder(tmp_path / "a" / "images", frames)
    # a downsampled copy, not a source
    write_png_folder(tmp_path / "a" / "images_4", frames[:, ::4, ::4])
    write_png_folder(tmp_path / "b", frames)
    write_png_folder(tmp_path / "c" / "images", frames)
    (tmp_path / "c" / "transforms.json").write_text(
        json.dumps(
            {
                "camera_angle_x": 1.0,
                "frames": [
                    {"file_path": f"images/{i:03d}", "transform_matrix": np.eye(4).tolist()}
                    for i in range(10)
                ],
            }
        )
    )
    write_png_folder(tmp_path / "few", frames[:3])  # too few frames
    write_mp4(tmp_path / "vids" / "x.mp4", frames, 8.0)
    (tmp_path / "vids" / "x.txt").write_text("url\n")
    srcs = {s.name: s for s in discover_sources(tmp_path)}
    assert set(srcs) == {"a", "b", "c", "vids_x"}
    assert srcs["a"].path.endswith("a/images") and srcs["a"].poses is None
    assert srcs["c"].poses.endswith("transforms.json") and srcs["vids_x"].poses.endswith("x.txt")
    clip, gt = srcs["c"].load()
    # OpenGL -> OpenCV
    assert gt.has_cameras and np.allclose(gt.T_w2c[:, :, :3], np.diag([1, -1, -1]))


def test_nerf_transforms_closed_form(tmp_path):
    import json

    c2w = np.eye(4)
    c2w[:3, 3] = [1.0, 2.0, 3.0]
    (tmp_path / "t.json").write_text(
        json.dumps(
            {
                "fl_x": 100.0,
                "fl_y": 110.0,
                "cx": 40.0,
                "cy": 30.0,
                "w": 80,
                "h": 60,
                "frames": [{"file_path": "./im/0001.png", "transform_matrix": c2w.tolist()}],
            }
        )
    )
    K, T = read_nerf_poses(tmp_path / "t.json", ["0001.png", "0002.png"], (120, 160))
    assert np.allclose(K[0], [[200, 0, 80], [0, 220, 60], [0, 0, 1]]) and np.isnan(K[1]).all()
    R, t = T[0, :, :3], T[0, :, 3]
    assert np.allclose(-R.T @ t, [1, 2, 3])  # the camera centre
    assert np.allclose(R, np.diag([1, -1, -1]))


@pytest.mark.realdata
def test_shared_sources_load_with_poses(shared_data):
    srcs = {s.name: s for s in discover_sources(shared_data / "real_static")}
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
    # the cup views are reordered along their path
    T2 = T2[order][np.array(clip.meta["view_order"])]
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
    assert (
        "pose_breaks" not in g.notes
        and c.n_frames == 25
        and g.K.shape == (25, 3, 3)
        and np.isclose(g.K[0, 0, 2], c.hw[1] / 2)
    )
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


@pytest.mark.realdata
def test_every_shared_source_is_found_and_a_video_with_pose_jumps_keeps_its_order(shared_data):
    """Every folder of ../shared/data/real_static is a source; beer (a video whose reference poses
    jump by ~170 degrees at three points) stays in file order and marks the jumps, so no
    sub-trajectory across one gets reference cameras; cup (an unordered set) is put in path
    order."""
    root = shared_data / "real_static"
    srcs = {s.name: s for s in discover_sources(root)}
    dirs = {d.name for d in root.iterdir() if d.is_dir() and d.name != "realestate10k"}
    assert dirs <= set(srcs) and sum(n.startswith("re10k_") for n in srcs) == len(
        list((root / "realestate10k").glob("*.mp4"))
    )
    clip, gt = srcs["beer"].load()
    assert "view_order" not in clip.meta and gt.notes["pose_breaks"] == [13, 34, 52]
    _, g = subtrajectory_clip(clip, gt, np.arange(10, 20))
    assert not g.has_cameras and "pose breaks" in g.notes["cameras"]
    _, g = subtrajectory_clip(clip, gt, np.arange(0, 13))
    assert g.has_cameras
    cup, _ = srcs["cup"].load()
    assert "view_order" in cup.meta


def test_missing_pose_file_is_typed(tmp_path):
    from geot2v.errors import InputError
    from geot2v.io.video import write_png_folder

    write_png_folder(tmp_path / "f", np.zeros((3, 8, 8, 3), np.uint8))
    with pytest.raises(InputError, match="pose"):
        RealSource("x", str(tmp_path / "f"), str(tmp_path / "nope.txt")).load()
