"""Flow backends, camera backends and the COLMAP model round trip."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geot2v.errors import SpecError, WeightsMissing
from geot2v.flow import get_flow_backend
from geot2v.metrics.flow import cemr, cemr_pair, cemr_pairs, endpoint_error, mean_flow_magnitude
from geot2v.records import Cameras


def textured(h=96, w=96, seed=0):
    import cv2

    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.5)
    img = (img - img.min()) / np.ptp(img)
    return np.repeat((img * 255).astype(np.uint8)[..., None], 3, -1)


@settings(max_examples=8, deadline=None)
@given(st.sampled_from(["farneback", "dis"]), st.integers(-3, 3), st.integers(-3, 3), st.integers(0, 100))
def test_integer_translation_is_recovered(name, dx, dy, seed):
    big = textured(160, 160, seed)
    a = big[32:128, 32:128]
    b = big[32 - dy : 128 - dy, 32 - dx : 128 - dx]  # content moves by (+dx, +dy)
    f = get_flow_backend(name)(a, b)
    inner = f[16:-16, 16:-16]
    assert np.abs(np.median(inner[..., 0]) - dx) < 0.3 and np.abs(np.median(inner[..., 1]) - dy) < 0.3


def test_farneback_epe_on_procedural_gt(small_lateral):
    frames, gt = small_lateral
    fb = get_flow_backend("farneback")
    epe = endpoint_error(fb(frames[0], frames[1]), gt.flow[0], gt.flow_valid[0])
    zero = endpoint_error(np.zeros_like(gt.flow[0]), gt.flow[0], gt.flow_valid[0])
    assert epe < 0.5 * zero


def test_unknown_backend_suggests():
    with pytest.raises(SpecError, match="did you mean farneback"):
        get_flow_backend("farnebak")


def test_raft_plumbing_with_random_weights_and_missing_file(tmp_path, monkeypatch):
    pytest.importorskip("torchvision")
    from geot2v.flow.raft import RAFTLarge

    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.delenv("GEOT2V_WEIGHTS", raising=False)
    with pytest.raises(WeightsMissing, match="raft_large_C_T_SKHT_V2-ff5fadd5.pth"):
        RAFTLarge(weights_dir=tmp_path)
    (tmp_path / "raft_large_C_T_SKHT_V2-ff5fadd5.pth").write_bytes(b"not the weights")
    with pytest.raises(WeightsMissing, match="does not verify"):
        RAFTLarge(weights_dir=tmp_path)
    r = RAFTLarge(random_init=True, device="cpu", num_flow_updates=2)
    f = r(textured(64, 64), textured(64, 64, 1))
    assert f.shape == (64, 64, 2) and f.dtype == np.float32 and np.isfinite(f).all()
    assert "random-init" in r.version


def test_cemr_closed_forms():
    rng = np.random.default_rng(0)
    f = rng.normal(0, 2, (3, 16, 16, 2))
    assert cemr(f, f)[0] == 1.0  # renders that move like the video
    assert abs(cemr(f, np.zeros_like(f))[0]) < 1e-5  # a static render explains nothing
    assert abs(cemr(f, -f)[0] + 1) < 1e-5  # opposite motion: 1 - 2|f| / (|f| + eps)
    assert cemr(np.zeros_like(f), f)[0] == -1.0  # frozen video, moving render
    assert cemr(np.zeros_like(f), np.zeros_like(f))[0] == -1.0  # no motion to explain
    # the norm is taken on the residual field: a rotated field of equal magnitude is not "explained"
    rot = np.stack([-f[..., 1], f[..., 0]], -1)
    assert cemr_pair(f[0], rot[0]) < 0
    assert cemr_pairs(49) == [0, 23, 47] and mean_flow_magnitude(np.zeros((1, 2, 2, 2))) == 0


def test_cemr_pairs_avoid_fair_format_repeats():
    from geot2v.clip import FairFormat, temporal_indices

    assert cemr_pairs(49, source_indices=list(range(49))) == [0, 23, 47]  # distinct frames: the paper's pairs
    for n_src in (13, 16, 25, 48):
        src, how = temporal_indices(n_src, 8.0, FairFormat())
        assert how == "uniform" and len(src) == 49
        pairs = cemr_pairs(49, source_indices=src)
        assert len(pairs) == 3 and all(src[i + 1] != src[i] for i in pairs)
        assert pairs[0] <= 2 and pairs[-1] >= 45  # still spread from the start to the end
    assert cemr_pairs(49, source_indices=[0] * 49) == [0, 23, 47]  # one source frame: the 0/0 rule applies
    with pytest.raises(ValueError):
        cemr_pairs(49, source_indices=[0, 1])


def test_colmap_text_roundtrip_is_exact(tmp_path, small_orbit):
    from geot2v.io.colmap_model import read_colmap_model, write_colmap_text

    frames, gt = small_orbit
    rng = np.random.default_rng(0)
    K = gt.K.copy()
    K[:, 0, 0] *= 1 + 0.1 * rng.random(len(K))  # per-frame, anisotropic intrinsics
    cams = Cameras(K=K, T_w2c=gt.T_w2c, frame_status=["registered"] * len(K),
                   points=rng.normal(0, 1, (50, 3)).astype(np.float32), colors=rng.integers(0, 255, (50, 3)).astype(np.uint8),
                   backend="oracle")
    write_colmap_text(cams, (64, 64), tmp_path / "m")
    assert {p.name for p in (tmp_path / "m").iterdir()} >= {"cameras.txt", "images.txt", "points3D.txt"}
    back = read_colmap_model(tmp_path / "m")
    assert np.allclose(back.K, K, atol=1e-9) and np.allclose(back.T_w2c, gt.T_w2c, atol=1e-9)
    assert np.allclose(np.sort(back.points, 0), np.sort(cams.points, 0), atol=1e-6)


def test_oracle_backend(small_orbit):
    from geot2v.camera.oracle import OracleCameras
    from geot2v.errors import StageFailed
    from geot2v.groundtruth import GroundTruth

    frames, gt = small_orbit
    c = OracleCameras(max_points=2000).estimate(frames, None, gt)
    assert c.ok and len(c.points) == 2000 and c.evidence["camera_confidence"] == 1.0
    # the depth-derived points lie on the surfaces the ground-truth depth sees
    from geot2v.geometry import project

    uv, z = project(c.K[0], c.T_w2c[0], c.points.astype(np.float64))
    px, py = np.floor(uv).astype(int).T
    inside = (z > 0) & (px >= 0) & (px < 64) & (py >= 0) & (py < 64)
    d = gt.depth[0][py[inside], px[inside]]
    on_surface = np.abs(d - z[inside]) < 0.05 * z[inside]
    assert inside.sum() > 200 and on_surface.mean() > 0.6  # the rest are occluded from frame 0
    with pytest.raises(StageFailed, match="no ground-truth cameras"):
        OracleCameras().estimate(frames, None, GroundTruth())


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
    assert np.allclose(camera_centers(Tf)[1], [1, 0, 0]) and np.allclose(camera_centers(Tf)[4], [3, 0, 0])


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
    import subprocess
    import sys

    code = ("from geot2v._pycolmap import pycolmap\nimport cv2, numpy as np\n"
            f"cv2.imwrite({str(tmp_path / 'x.png')!r}, np.zeros((32, 32, 3), np.uint8)); print('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-500:]


def test_separable_ssim_equals_the_2d_window_definition():
    """SSIM filters with the 11x11 Gaussian window (sigma 1.5, zero "same" padding); the separable
    implementation must equal the direct 2-D convolution to float64 precision."""
    import torch
    import torch.nn.functional as F

    from geot2v.metrics.image import gaussian_window, ssim_map

    g = gaussian_window(dtype=torch.float64)
    w = (g[:, None] * g[None, :]).expand(3, 1, 11, 11)
    a = torch.rand(2, 3, 23, 19, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    b = (a + 0.1 * torch.randn(a.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))).clamp(0, 1)

    def blur(x):
        return F.conv2d(x, w, padding=5, groups=3)

    mu_a, mu_b = blur(a), blur(b)
    va, vb, cov = blur(a * a) - mu_a**2, blur(b * b) - mu_b**2, blur(a * b) - mu_a * mu_b
    c1, c2 = 0.01**2, 0.03**2
    direct = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (va + vb + c2))
    assert torch.allclose(ssim_map(a, b, g), direct, atol=1e-12)
    assert torch.allclose(ssim_map(a, a), torch.ones_like(a), atol=1e-6)


def test_the_loss_ssim_and_its_closed_form_gradient_equal_autograds():
    """The training loss's SSIM (closed-form backward) equals the mean of the autograd-differentiated map
    and its gradient in float64, for the Gaussian window and for asymmetric taps (whose adjoint is the
    reversed blur), passes gradcheck, and refuses a target that requires a gradient."""
    import torch

    from geot2v.metrics.image import gaussian_window, mean_ssim, ssim_map

    gen = torch.Generator().manual_seed(0)
    a = torch.rand(3, 3, 21, 17, dtype=torch.float64, generator=gen)
    b = (a + 0.2 * torch.randn(a.shape, dtype=torch.float64, generator=gen)).clamp(0, 1)
    weights = torch.tensor([0.7, -1.3, 2.0], dtype=torch.float64)  # a different upstream gradient per image
    for taps in (gaussian_window(dtype=torch.float64), torch.rand(7, dtype=torch.float64, generator=gen)):
        x, y = a.clone().requires_grad_(), a.clone().requires_grad_()
        ref = ssim_map(x, b, taps).mean((1, 2, 3))
        got = mean_ssim(y, b, taps)
        assert torch.allclose(got, ref, rtol=0, atol=1e-14)
        (ref * weights).sum().backward()
        (got * weights).sum().backward()
        assert torch.allclose(y.grad, x.grad, rtol=1e-10, atol=1e-15), (y.grad - x.grad).abs().max()
        small = a[:2, :, :6, :5].clone().requires_grad_()
        assert torch.autograd.gradcheck(lambda t, taps=taps: mean_ssim(t, b[:2, :, :6, :5], taps), (small,))
    with pytest.raises(ValueError, match="target"):
        mean_ssim(a, b.clone().requires_grad_())


def test_the_banded_blur_is_the_grouped_convolution_and_its_adjoint():
    """SSIM's CUDA blur (two banded matmuls) equals the CPU's grouped convolutions for any taps (here
    asymmetric, so a transposed band would show), any frame shape and a channels-last input, its
    gradient is the convolution's adjoint, and it leaves the global TF32 setting as it found it."""
    import torch

    from geot2v.metrics.image import band_blur, band_matrix, conv_blur

    gen = torch.Generator().manual_seed(0)
    taps = torch.rand(7, dtype=torch.float64, generator=gen)
    m = band_matrix(taps, 9)
    assert m[4, 1] == taps[0] and m[4, 7] == taps[6] and m[0, 3] == taps[6] and m[0, 4] == 0 and m[8, 4] == 0
    x = torch.rand(2, 3, 13, 17, dtype=torch.float64, generator=gen)
    assert torch.allclose(band_blur(x, taps), conv_blur(x, taps), atol=1e-12)
    nhwc = torch.rand(2, 13, 17, 3, dtype=torch.float64, generator=gen).permute(0, 3, 1, 2)
    assert torch.allclose(band_blur(nhwc, taps), conv_blur(nhwc, taps), atol=1e-12)
    was = torch.backends.cuda.matmul.allow_tf32
    try:
        torch.backends.cuda.matmul.allow_tf32 = True
        xg = x[:1, :2, :6, :5].clone().requires_grad_()
        assert torch.autograd.gradcheck(lambda t: band_blur(t, taps), (xg,))
        g = torch.rand(x.shape, dtype=torch.float64, generator=gen)
        a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
        (band_blur(a, taps) * g).sum().backward()
        (conv_blur(b, taps) * g).sum().backward()
        assert torch.allclose(a.grad, b.grad, atol=1e-12)
        assert torch.backends.cuda.matmul.allow_tf32 is True
    finally:
        torch.backends.cuda.matmul.allow_tf32 = was


def test_per_frame_errors_compute_ssim_once_and_equal_each_distance(monkeypatch):
    """The metrics stage's errors are each distance's own per-frame values, bit for bit (an extra
    distance such as LPIPS included, the order kept), with SSIM computed once for both SSIM and DSSIM."""
    from geot2v.metrics import image

    rng = np.random.default_rng(0)
    v, r = rng.integers(0, 256, (3, 20, 24, 3), dtype=np.uint8), rng.integers(0, 256, (3, 20, 24, 3), dtype=np.uint8)
    extra = lambda a, b: np.arange(len(a), dtype=np.float32)  # noqa: E731  (stands for LPIPS)
    dists = dict(image.DISTANCES) | {"lpips": extra}
    expected = {k: np.asarray(f(v, r), np.float64) for k, f in dists.items()}
    calls = []
    ssim_map = image.ssim_map
    monkeypatch.setattr(image, "ssim_map", lambda *a, **k: calls.append(1) or ssim_map(*a, **k))
    got = image.per_frame_errors(v, r, dists)
    assert list(got) == list(dists) and len(calls) == 1
    assert all(np.array_equal(got[k], expected[k]) and got[k].dtype == np.float64 for k in dists)
    calls.clear()
    only = image.per_frame_errors(v, r, {"dssim": image.dssim_per_frame})  # DSSIM alone still works
    assert np.array_equal(only["dssim"], expected["dssim"]) and len(calls) == 1


def test_reference_frame_keeps_every_projection():
    """The VGGT-convention re-expression of a reconstruction (world = camera ref, median point
    distance 1) is a similarity: every pixel projection is unchanged, unposed rows stay NaN."""
    from geot2v.geometry import camera_centers, intrinsics, look_at, project, to_reference_frame

    rng = np.random.default_rng(3)
    pts = rng.normal(size=(200, 3)) * 400.0 + [0, 0, 5000.0]  # a far, arbitrary-scale SfM model
    T = np.stack([look_at(c, [0, 0, 5000.0]) for c in rng.normal(size=(6, 3)) * 300.0])
    T[4] = np.nan  # an unposed frame
    K = intrinsics(220.0, 256, 256)
    T2, P2, s = to_reference_frame(T, pts, ref=1)
    assert np.allclose(T2[1], np.eye(4)[:3]) and np.isnan(T2[4]).all()
    assert np.isclose(np.median(np.linalg.norm(P2, axis=1)), 1.0)
    assert np.isclose(s * np.linalg.norm(np.diff(camera_centers(T[:2]), axis=0)),
                      np.linalg.norm(np.diff(camera_centers(T2[:2]), axis=0)))
    for i in (0, 1, 2, 3, 5):
        uv, z = project(K, T[i], pts)
        uv2, z2 = project(K, T2[i], P2)
        assert np.allclose(uv, uv2, atol=1e-6) and np.allclose(z * s, z2)


def test_colmap_backend_on_a_procedural_orbit(tmp_path):
    """The offline backend end to end on a short rendered orbit with exact cameras: every frame
    posed, relative rotations within 2 degrees of the truth, and the model in VGGT's convention
    (first camera at the origin, median point distance 1)."""
    pytest.importorskip("pycolmap")
    from controlbench.scenes import PathSpec, RenderSpec, render_clip
    from geot2v.camera.colmap import ColmapCameras
    from geot2v.geometry import rotation_angle_deg

    frames, gt = render_clip("object_centric", 0, PathSpec("orbit", "fast", 16, seed=0), RenderSpec(128, 1))
    cams = ColmapCameras().estimate(frames, tmp_path / "work")
    assert cams.posed.all(), cams.frame_status
    assert np.allclose(cams.T_w2c[0][:3, :4], np.eye(4)[:3], atol=1e-6)
    assert np.isclose(np.median(np.linalg.norm(cams.points, axis=1)), 1.0, rtol=1e-4)
    assert cams.provenance["world_frame"]["frame"] == 0
    R, Rg = cams.T_w2c[:, :3, :3], gt.T_w2c[:, :3, :3]
    rel = rotation_angle_deg(R[1:] @ np.swapaxes(R[:-1], 1, 2), Rg[1:] @ np.swapaxes(Rg[:-1], 1, 2))
    assert rel.max() < 2.0, rel


def test_small_presets_estimate_cameras_at_the_camera_size_and_scale_the_intrinsics(tmp_path, monkeypatch):
    """A preset working at 64² with estimated cameras (smoke with --camera colmap) gives the backend
    the clip at camera_size (256²) and scales K to 64² (the same centre crop): f and c divide by 4."""
    import glob

    import geot2v.camera as cam
    from geot2v.io.video import write_png_folder
    from geot2v.profile import Profiler
    from geot2v.records import Cameras
    from geot2v.runspec import RunSpec

    seen = []

    class Fake:
        name = "fake"

        def estimate(self, frames, workdir, gt=None):
            n, h, w = frames.shape[:3]
            seen.append((h, w))
            K = np.tile(np.array([[1.2 * w, 0, w / 2], [0, 1.2 * w, h / 2], [0, 0, 1.0]]), (n, 1, 1))
            T = np.tile(np.eye(4)[:3], (n, 1, 1))
            return Cameras(K=K, T_w2c=T, frame_status=["registered"] * n, points=np.zeros((8, 3), np.float32),
                           colors=np.zeros((8, 3), np.uint8), backend="fake")

        def config(self):
            return {}

    monkeypatch.setattr(cam, "get_camera_backend", lambda name, **kw: Fake())
    rng = np.random.default_rng(0)
    src = tmp_path / "clip"
    write_png_folder(src, rng.integers(0, 255, (49, 300, 400, 3), dtype=np.uint8))
    Profiler(RunSpec.build("smoke", ["camera=colmap"], until="cameras"), out=tmp_path / "out").run(str(src))
    assert seen == [(256, 256)]
    z = np.load(glob.glob(str(tmp_path / "out" / "stages" / "cameras-*.npz"))[0])
    assert np.allclose(z["K"][0], [[1.2 * 64, 0, 32], [0, 1.2 * 64, 32], [0, 0, 1]])
