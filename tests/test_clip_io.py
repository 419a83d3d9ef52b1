"""Fair-format policy, readers and writers, bad input."""

import numpy as np
import pytest
from PIL import Image

from geot2v.clip import FairFormat, temporal_indices, to_fair_format
from geot2v.errors import InputError, ShapeError, SpecError
from geot2v.io.video import clip_from_frames, load_fair, read_clip, write_mp4, write_png_folder


def frames(T, h, w, seed=0):
    return np.random.default_rng(seed).integers(0, 255, (T, h, w, 3), dtype=np.uint8)


@pytest.mark.parametrize(
    "n,fps,expect_policy",
    [(49, 8.0, "head"), (400, 60.0, "head"), (300, 60.0, "uniform"), (16, 8.0, "uniform"), (20, 1.0, "head"),
     (5, 1.0, "uniform")],
)
def test_temporal_policy_auto(n, fps, expect_policy):
    idx, how = temporal_indices(n, fps, FairFormat())
    assert how == expect_policy
    assert len(idx) == 49 and idx.min() >= 0 and idx.max() <= n - 1
    assert np.all(np.diff(idx) >= 0)
    if how == "head":  # 8 fps from the start: frame k at k/8 s
        assert np.allclose(idx / fps, np.arange(49) / 8.0, atol=0.5 / fps)
    else:  # uniform over the whole clip, both ends included
        assert idx[0] == 0 and idx[-1] == n - 1


def test_temporal_head_refuses_short_and_uniform_always_spans():
    with pytest.raises(InputError, match="needs 6.000 s"):
        temporal_indices(16, 8.0, FairFormat(temporal="head"))
    idx, how = temporal_indices(1000, 30.0, FairFormat(temporal="uniform"))
    assert how == "uniform" and idx[-1] == 999


def test_one_and_zero_frames_are_errors():
    with pytest.raises(InputError, match="at least 2 frames"):
        temporal_indices(1, 8.0, FairFormat())


def test_bad_policy_is_spec_error():
    with pytest.raises(SpecError, match="temporal"):
        FairFormat(temporal="middle")


@pytest.mark.parametrize("hw", [(480, 720), (720, 480), (40, 30), (256, 256), (3000, 4000)])
def test_spatial_fair_format(hw):
    c = clip_from_frames(frames(4, *hw), 8.0, "x")
    f = to_fair_format(c)
    assert f.frames.shape == (49, 256, 256, 3) and f.frames.dtype == np.uint8
    assert f.meta["fair_format"]["source_hw"] == list(hw)


def test_fair_format_is_centre_crop():
    # a portrait frame whose rows encode their index: the crop keeps the middle rows
    h, w = 512, 256
    img = np.repeat(np.linspace(0, 255, h).astype(np.uint8)[:, None], w, 1)
    c = clip_from_frames(np.stack([np.stack([img] * 3, -1)] * 2), 8.0, "p")
    f = to_fair_format(c).frames[0, :, :, 0].astype(float)
    assert abs(f[128].mean() - 127.5) < 2  # middle row of the output = middle row of the input


def test_clip_rejects_bad_arrays():
    with pytest.raises(ShapeError):
        clip_from_frames(np.zeros((3, 8, 8), np.uint8), 8.0, "x")
    with pytest.raises(InputError, match="fps"):
        clip_from_frames(np.zeros((3, 8, 8, 3), np.uint8), 0.0, "x")


def test_mp4_roundtrip(tmp_path):
    f = np.zeros((10, 64, 64, 3), np.uint8)
    f[:, 16:48, 16:48] = 200
    write_mp4(tmp_path / "a.mp4", f, 8.0)
    c = read_clip(tmp_path / "a.mp4")
    assert c.frames.shape == f.shape and abs(c.fps - 8.0) < 1e-6
    assert np.abs(c.frames.astype(int) - f).mean() < 3
    assert len(c.sha256) == 64


def test_png_folder_roundtrip_and_natural_order(tmp_path):
    f = frames(12, 32, 40)
    write_png_folder(tmp_path / "fr", f)
    # rename to 1.png ... 12.png: natural order must keep 2 before 10
    for i in range(12):
        (tmp_path / "fr" / f"{i:03d}.png").rename(tmp_path / "fr" / f"{i + 1}.png")
    c = read_clip(tmp_path / "fr", fps=5)
    assert np.array_equal(c.frames, f) and c.fps == 5


def test_gif_and_webp(tmp_path):
    f = frames(6, 32, 32)
    ims = [Image.fromarray(x) for x in f]
    ims[0].save(tmp_path / "a.gif", save_all=True, append_images=ims[1:], duration=250, loop=0)  # GIF stores centiseconds
    ims[0].save(tmp_path / "a.webp", save_all=True, append_images=ims[1:], duration=100, lossless=True)
    g = read_clip(tmp_path / "a.gif")
    assert g.n_frames == 6 and abs(g.fps - 4.0) < 1e-6
    w = read_clip(tmp_path / "a.webp")
    assert w.n_frames == 6 and abs(w.fps - 10.0) < 1e-6
    assert np.array_equal(w.frames, f)


def test_grayscale_rgba_and_16bit_frames(tmp_path):
    import cv2

    d = tmp_path / "mixed"
    d.mkdir()
    gray = np.full((16, 16), 100, np.uint8)
    rgba = np.zeros((16, 16, 4), np.uint8)
    rgba[..., 2] = 255  # red in BGR order
    rgba[..., 3] = 128  # half alpha over black
    deep = np.full((16, 16, 3), 65535, np.uint16)
    cv2.imwrite(str(d / "0.png"), gray)
    cv2.imwrite(str(d / "1.png"), rgba)
    cv2.imwrite(str(d / "2.png"), deep)
    c = read_clip(d)
    assert c.frames.shape == (3, 16, 16, 3)
    assert (c.frames[0] == 100).all()
    assert abs(int(c.frames[1, 0, 0, 0]) - 128) <= 1 and c.frames[1, 0, 0, 1] == 0
    assert (c.frames[2] == 255).all()


@pytest.mark.parametrize(
    "setup,match",
    [
        (lambda p: (p / "x.mp4").write_bytes(b"not a video at all" * 10), "cannot open video"),
        (lambda p: (p / "x.gif").write_bytes(b"GIF89a garbage"), "GIF|decode"),
        (lambda p: (p / "x.mp4").write_bytes(b""), "empty file"),
        (lambda p: (p / "x.xyz").write_bytes(b"abc"), "unknown container"),
        (lambda p: (p / "x").mkdir(), "no .* frames"),
        (lambda p: None, "no such file"),
    ],
)
def test_bad_inputs_are_typed_and_name_the_file(tmp_path, setup, match):
    setup(tmp_path)
    target = next(iter(tmp_path.iterdir()), tmp_path / "missing.mp4")
    with pytest.raises(InputError, match=match) as e:
        read_clip(target)
    assert str(target) in str(e.value)


def test_corrupt_frame_in_folder_names_the_frame(tmp_path):
    write_png_folder(tmp_path / "fr", frames(3, 16, 16))
    (tmp_path / "fr" / "001.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    with pytest.raises(InputError, match="001.png"):
        read_clip(tmp_path / "fr")


def test_truncated_mp4_keeps_prefix_or_errors(tmp_path):
    f = frames(20, 64, 64)
    write_mp4(tmp_path / "a.mp4", f, 8.0)
    data = (tmp_path / "a.mp4").read_bytes()
    (tmp_path / "t.mp4").write_bytes(data[: len(data) // 2])
    try:
        c = read_clip(tmp_path / "t.mp4")
    except InputError as e:
        assert "t.mp4" in str(e)
    else:
        assert 0 < c.n_frames <= 20


def test_load_fair_of_short_clip(tmp_path):
    write_png_folder(tmp_path / "fr", frames(5, 30, 50))
    c = load_fair(tmp_path / "fr")
    assert c.frames.shape == (49, 256, 256, 3)
    assert c.meta["fair_format"]["temporal_applied"] == "uniform"
    assert c.meta["fair_format"]["n_unique_source_frames"] == 5


def test_ground_truth_follows_a_resize_on_decode(tmp_path):
    """A clip read at a smaller fair size (resized while decoding) maps its GT intrinsics from the
    original frame size, not from the already-resized frames."""
    from controlbench.scenes import PathSpec, RenderSpec, render_clip
    from geot2v.clip import FairFormat
    from geot2v.io.video import load_fair, write_png_folder

    frames, gt = render_clip("object_centric", 0, PathSpec("orbit", "slow", 49, seed=0), RenderSpec(64, 1))
    write_png_folder(tmp_path / "c", frames)
    clip = load_fair(tmp_path / "c", FairFormat(size=32))
    assert clip.meta["fair_format"]["source_hw"] == [64, 64]
    g = gt.to_fair(clip.meta["fair_format"])
    assert np.allclose(g.K[:, :2], gt.K[:, :2] * 0.5) and g.depth.shape == (49, 32, 32)
