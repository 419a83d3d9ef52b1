"""Readers of videos, GIFs, frame folders and their failures."""

import numpy as np
import pytest
from PIL import Image

from geot2v.clip import FairFormat
from geot2v.errors import InputError
from geot2v.io.video import load_fair, read_clip, write_mp4, write_png_folder
from tests.helpers import random_frames


def test_mp4_roundtrip(tmp_path):
    f = np.zeros((10, 64, 64, 3), np.uint8)
    f[:, 16:48, 16:48] = 200
    write_mp4(tmp_path / "a.mp4", f, 8.0)
    c = read_clip(tmp_path / "a.mp4")
    assert c.frames.shape == f.shape and abs(c.fps - 8.0) < 1e-6
    assert np.abs(c.frames.astype(int) - f).mean() < 3
    assert len(c.sha256) == 64


def test_png_folder_roundtrip_and_natural_order(tmp_path):
    f = random_frames(12, 32, 40)
    write_png_folder(tmp_path / "fr", f)
    # rename to 1.png ... 12.png: natural order must keep 2 before 10
    for i in range(12):
        (tmp_path / "fr" / f"{i:03d}.png").rename(tmp_path / "fr" / f"{i + 1}.png")
    c = read_clip(tmp_path / "fr", fps=5)
    assert np.array_equal(c.frames, f) and c.fps == 5


def test_gif_and_webp(tmp_path):
    f = random_frames(6, 32, 32)
    ims = [Image.fromarray(x) for x in f]
    # GIF stores centiseconds
    ims[0].save(tmp_path / "a.gif", save_all=True, append_images=ims[1:], duration=250, loop=0)
    ims[0].save(
        tmp_path / "a.webp", save_all=True, append_images=ims[1:], duration=100, lossless=True
    )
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
    write_png_folder(tmp_path / "fr", random_frames(3, 16, 16))
    (tmp_path / "fr" / "001.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    with pytest.raises(InputError, match="001.png"):
        read_clip(tmp_path / "fr")


def test_truncated_mp4_keeps_prefix_or_errors(tmp_path):
    f = random_frames(20, 64, 64)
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
    write_png_folder(tmp_path / "fr", random_frames(5, 30, 50))
    c = load_fair(tmp_path / "fr")
    assert c.frames.shape == (49, 256, 256, 3)
    assert c.meta["fair_format"]["temporal_applied"] == "uniform"
    assert c.meta["fair_format"]["n_unique_source_frames"] == 5


def test_a_long_folder_decodes_only_the_frames_the_fair_format_keeps(tmp_path):
    """A folder of 120 frames at the assumed 8 fps keeps the first 49 (the head policy): the fair
    clip is the one made from every frame decoded, its identity still covers every file, and a
    corrupt file among the frames it drops does not stop it; one among those it keeps names
    itself."""
    from geot2v.clip import to_fair_format

    frames = random_frames(120, 24, 40)
    write_png_folder(tmp_path / "fr", frames)
    cfg = FairFormat(size=16)
    every = to_fair_format(read_clip(tmp_path / "fr", resize_short=16), cfg)
    c = load_fair(tmp_path / "fr", cfg)
    assert c.meta["fair_format"]["temporal_applied"] == "head"
    assert c.meta["fair_format"]["source_n_frames"] == 120
    np.testing.assert_array_equal(c.frames, every.frames)
    assert c.sha256 == every.sha256 and c.meta == every.meta
    names = sorted(p.name for p in (tmp_path / "fr").iterdir())
    (tmp_path / "fr" / names[100]).write_bytes(b"\x89PNG\r\n\x1a\n broken")
    np.testing.assert_array_equal(load_fair(tmp_path / "fr", cfg).frames, every.frames)
    (tmp_path / "fr" / names[10]).write_bytes(b"\x89PNG\r\n\x1a\n broken")
    with pytest.raises(InputError, match=names[10]):
        load_fair(tmp_path / "fr", cfg)


def test_ground_truth_follows_a_resize_on_decode(tmp_path):
    """A clip read at a smaller fair size (resized while decoding) maps its GT intrinsics from the
    original frame size, not from the already-resized frames."""
    from controlbench.scenes import PathSpec, RenderSpec, render_clip
    from geot2v.io.video import load_fair, write_png_folder

    frames, gt = render_clip(
        "object_centric", 0, PathSpec("orbit", "slow", 49, seed=0), RenderSpec(64, 1)
    )
    write_png_folder(tmp_path / "c", frames)
    clip = load_fair(tmp_path / "c", FairFormat(size=32))
    assert clip.meta["fair_format"]["source_hw"] == [64, 64]
    g = gt.to_fair(clip.meta["fair_format"])
    assert np.allclose(g.K[:, :2], gt.K[:, :2] * 0.5) and g.depth.shape == (49, 32, 32)


def test_the_same_frames_encode_to_the_same_pixels(tmp_path):
    """A suite must be rebuilt bit for bit: x264's CPU-specific macroblock-tree code gave 2-7
    different decodings of 8 encodings of one smoke clip, so the encoder runs cpu-independent."""
    from controlbench.suite import load_spec, make_clip, plan_jobs

    jobs, _ = plan_jobs(load_spec("smoke"))
    frames, _ = make_clip(next(j for j in jobs if j.clip_id.startswith("proc__indoor_room")))
    decoded = set()
    for i in range(6):
        write_mp4(tmp_path / f"{i}.mp4", frames, 8.0)
        decoded.add(read_clip(tmp_path / f"{i}.mp4").frames.tobytes())
    assert len(decoded) == 1
