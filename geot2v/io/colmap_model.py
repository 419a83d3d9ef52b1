"""COLMAP text-model export and import of any :class:`Cameras` record, via pycolmap's own I/O."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geot2v.errors import InputError
from geot2v.io.atomic import atomic_dir
from geot2v.records import Cameras


def to_reconstruction(cams: Cameras, hw: tuple[int, int], names: list[str] | None = None):
    """A pycolmap.Reconstruction with one PINHOLE camera per frame (posed frames only)."""
    from geot2v._pycolmap import pycolmap  # heavy

    h, w = hw
    names = names or [f"{i:03d}.png" for i in range(cams.n_frames)]
    rec = pycolmap.Reconstruction()
    for i in range(cams.n_frames):
        if not cams.posed[i]:
            continue
        K = cams.K[i]
        cam = pycolmap.Camera(
            model="PINHOLE",
            width=w,
            height=h,
            params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
            camera_id=i + 1,
        )
        rec.add_camera_with_trivial_rig(cam)
        im = pycolmap.Image(name=names[i], camera_id=i + 1, image_id=i + 1)
        rec.add_image_with_trivial_frame(
            im, pycolmap.Rigid3d(np.asarray(cams.T_w2c[i], np.float64))
        )
    for p, c in zip(cams.points, cams.colors):
        rec.add_point3D(np.asarray(p, np.float64), pycolmap.Track(), np.asarray(c, np.uint8))
    return rec


def write_colmap_text(cams: Cameras, hw: tuple[int, int], out_dir, names=None) -> Path:
    """cameras.txt / images.txt / points3D.txt under ``out_dir`` (appears atomically)."""
    rec = to_reconstruction(cams, hw, names)
    with atomic_dir(out_dir) as tmp:
        rec.write_text(str(tmp))
    return Path(out_dir)


def read_colmap_model(model_dir, n_frames: int | None = None, names=None) -> Cameras:
    """A COLMAP model (text or binary) as a Cameras record, frames ordered by image name."""
    from geot2v._pycolmap import pycolmap  # heavy

    model_dir = Path(model_dir)
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as e:
        raise InputError(model_dir, f"cannot read COLMAP model ({e})") from None
    ims = {im.name: im for im in rec.images.values()}
    names = names or sorted(ims)
    hw = None
    n = n_frames or len(names)
    K = np.full((n, 3, 3), np.nan)
    T = np.full((n, 3, 4), np.nan)
    status = ["unposed"] * n
    for i, nm in enumerate(names[:n]):
        im = ims.get(nm)
        if im is None or not im.has_pose:
            continue
        cam = rec.cameras[im.camera_id]
        K[i] = cam.calibration_matrix()
        T[i] = im.cam_from_world().matrix()
        status[i] = "registered"
        hw = (cam.height, cam.width)
    pts = np.array([p.xyz for p in rec.points3D.values()], np.float32).reshape(-1, 3)
    cols = np.array([p.color for p in rec.points3D.values()], np.uint8).reshape(-1, 3)
    return Cameras(
        K=K,
        T_w2c=T,
        frame_status=status,
        points=pts,
        colors=cols,
        backend="colmap-model",
        provenance={"model_dir": str(model_dir), "hw": hw},
    )
