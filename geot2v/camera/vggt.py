"""The paper's camera backend: VGGT (Wang et al. 2025), A6 settings.

Needs the ``vggt`` package (installed by the user) and ``model.pt`` of facebook/VGGT-1B in the
weights directory or the Hugging Face cache; both are checked up front with a clear error.
All 49 fair-format frames are resized to 518x518 (A6), the pose encoding is converted to OpenCV
world-to-camera matrices and pixel intrinsics rescaled to the fair-format resolution, and the
depth branch gives at most 120k points with depth confidence >= 3 (A6).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F

from geot2v.camera import backproject_depth, subsample_points
from geot2v.errors import BackendUnavailable
from geot2v.records import Cameras
from geot2v.weights import VGGT_1B, find_weights

VGGT_RES = 518  # A6


@dataclass(frozen=True)
class VGGTConfig:
    """Settings of the VGGT backend (weights, confidence threshold, points)."""

    resolution: int = VGGT_RES  # A6: 518x518 inference
    conf_threshold: float = 3.0  # A6: depth confidence threshold 3
    max_points: int = 120_000  # A6
    seed: int = 0


def rescale_intrinsics(K: np.ndarray, from_size: int, to_size: int) -> np.ndarray:
    """Pixel intrinsics of a square ``from_size`` image expressed for a ``to_size`` image.

    >>> rescale_intrinsics(np.array([[518., 0, 259], [0, 518, 259], [0, 0, 1]]), 518, 256)[0]
    array([256.,   0., 128.])
    """
    K = np.array(K, np.float64, copy=True)
    K[..., :2, :] *= to_size / from_size
    return K


class VGGTCameras:
    """VGGT-1B feed-forward cameras and depth (the paper's backend); needs its package and
    weights."""

    name = "vggt"

    def __init__(self, weights_dir=None, device: str | None = None, model=None, **kw):
        self.cfg = VGGTConfig(**kw)
        try:
            import vggt  # noqa: F401 - optional
            from vggt.utils.pose_enc import pose_encoding_to_extri_intri  # noqa: F401 - optional
        except ImportError as e:
            raise BackendUnavailable(
                f"the vggt camera backend needs the 'vggt' "
                f"package (github.com/facebookresearch/vggt, "
                f"pip install it yourself): {e}"
            ) from None
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        if model is not None:  # an already built network (tests)
            self.model, self.weights_sha256 = model, "provided"
        else:
            from vggt.models.vggt import VGGT  # optional

            path, self.weights_sha256 = find_weights(VGGT_1B, weights_dir)
            self.model = VGGT()
            self.model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
        self.model.eval().to(self.device)

    def config(self) -> dict:
        """The backend's settings as a dict (cache key, provenance)."""
        return asdict(self.cfg) | {"weights_sha256": self.weights_sha256}

    def estimate(self, frames: np.ndarray, workdir=None, gt=None) -> Cameras:
        """VGGT's cameras and depth-backprojected points for ``frames``."""
        from vggt.utils.pose_enc import pose_encoding_to_extri_intri  # optional

        n, h, w = frames.shape[:3]
        r = self.cfg.resolution
        x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0
        x = (
            F.interpolate(x, size=(r, r), mode="bicubic", align_corners=False)
            .clamp(0, 1)
            .to(self.device)
        )
        dtype = torch.bfloat16 if self.device.startswith("cuda") else torch.float32
        with (
            torch.inference_mode(),
            torch.autocast(self.device.split(":")[0], dtype=dtype, enabled=dtype != torch.float32),
        ):
            pred = self.model(x[None])
        extri, intri = pose_encoding_to_extri_intri(pred["pose_enc"], (r, r))
        T = extri[0].float().cpu().numpy().astype(np.float64)
        K = rescale_intrinsics(intri[0].float().cpu().numpy(), r, w)
        depth = pred["depth"][0, ..., 0].float().cpu().numpy()
        conf = pred["depth_conf"][0].float().cpu().numpy()

        def up(x):  # a map at the fair-format size
            return np.asarray(
                F.interpolate(torch.from_numpy(x)[None, None], size=(h, w), mode="nearest")[0, 0]
            )

        depth = np.stack([up(d) for d in depth])
        conf = np.stack([up(c) for c in conf])
        pts, cols = backproject_depth(
            frames,
            K,
            T,
            depth,
            frame_stride=1,
            pixel_stride=2,
            conf=conf,
            conf_min=self.cfg.conf_threshold,
        )
        pts, cols = subsample_points(pts, cols, self.cfg.max_points, self.cfg.seed)
        ok = np.isfinite(T).all((1, 2)) & np.isfinite(K).all((1, 2))
        status = ["registered" if o else "unposed" for o in ok]
        return Cameras(
            K=K,
            T_w2c=T,
            frame_status=status,
            points=pts,
            colors=cols,
            backend="vggt",
            provenance={"backend": "vggt", "config": self.config()},
            evidence={
                "frac_registered": float(ok.mean()),
                "n_points": int(len(pts)),
                "camera_confidence": float(ok.mean()),
                "rule": "fraction of finite poses",
            },
        )
