"""Does the scene's scale change the fit? A real clip fitted in COLMAP's own frame and in VGGT's
convention (world = first camera, median point distance 1; ``geometry.to_reference_frame``).

DeformableGS's settings (A6) fix the position learning rate's spatial scale at 5 and do not
normalise the scene, so they assume the O(1) scale of VGGT's output. A COLMAP model's scale is
arbitrary (a generated clip measured ~10^4 units). This fits one clip both ways on the CPU with a
compressed schedule at a reduced size and prints the all-frame PSNR of the flexible fit and the
deformation energy in units of the median point distance (comparable between the two).

    python benchmarks/diagnostics/scene_scale.py CLIP CAMERAS_NPZ [--size 64] [--iterations 600]

CAMERAS_NPZ: a camera stage cache of ``geot2v profile --until cameras`` (version 1: COLMAP's frame).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np


def main(argv=None):
    import cv2
    import torch

    from geot2v.clip import FairFormat
    from geot2v.geometry import to_reference_frame
    from geot2v.io.video import load_fair
    from geot2v.metrics.image import psnr_per_frame
    from geot2v.splat.deform import deformation_energy
    from geot2v.splat.static import flexible, render_views
    from geot2v.splat.train import TrainConfig, Trainer

    ap = argparse.ArgumentParser()
    ap.add_argument("clip")
    ap.add_argument("cameras")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--iterations", type=int, default=600)
    a = ap.parse_args(argv)
    torch.manual_seed(0)
    frames = load_fair(a.clip, FairFormat()).frames
    z = np.load(a.cameras)
    K, T, pts, cols = z["K"].astype(np.float64), z["T"].astype(np.float64), z["points"], z["colors"]
    r = a.size / frames.shape[2]
    small = np.stack([cv2.resize(f, (a.size, a.size), interpolation=cv2.INTER_AREA) for f in frames])
    Ks = K.copy()
    Ks[:, :2] *= r
    it = a.iterations
    cfg = dataclasses.replace(TrainConfig(), iterations=it, warmup=it // 2, densify_from=it // 6,
                              densify_every=it // 6, densify_until=it, opacity_reset_every=10**6, sh_degree=1,
                              sh_increase_every=it // 3)
    T2, pts2, s = to_reference_frame(T, pts, 0)
    med_raw = 1.0 / s
    rows = []
    for name, TT, P, unit in (("colmap frame", T, pts, med_raw), ("first camera, median distance 1", T2, pts2, 1.0)):
        t0 = time.perf_counter()
        fit = Trainer(cfg).fit(small, Ks, TT, P.astype(np.float32), cols)
        ren = render_views(fit, lambda t: flexible(fit, t), Ks, TT, small.shape[1:3])
        psnr = float(np.mean(psnr_per_frame(small.astype(np.float32) / 255, ren)))
        e = deformation_energy(fit.field, fit.params["means"]) / unit
        rows.append((name, psnr, e, len(fit.params["means"]), time.perf_counter() - t0))
    print(f"clip {a.clip}: median point distance to the first camera {med_raw:.4g} (COLMAP units); "
          f"{a.size}^2, {it} iterations, CPU")
    print("| frame | PSNR dB (flexible, all frames) | E_deform / median distance | Gaussians | s |")
    print("|---|---:|---:|---:|---:|")
    for name, p, e, n, t in rows:
        print(f"| {name} | {p:.2f} | {e:.4f} | {n:,} | {t:.0f} |")


if __name__ == "__main__":
    main()
