"""Diagnostic (CPU): does the deformation field blow up when the opacity reset coincides with the
end of the warm-up? The A6 schedule compressed (64^2, reset and warm-up end at W iterations) on the
anchor clip; prints deformation-offset magnitudes every 25 deformation steps.

    python benchmarks/bench_gpu_fit.py --clip .bench_data/synth_orbit49 --json /tmp/x.json \
        --write-gt .bench_data/synth_orbit49_gt.npz
    python benchmarks/diagnostics/deform_after_reset.py ITERATIONS W     # measured: 700 300

Findings are in benchmarks/RESULTS.md (GPU section).
"""
import dataclasses, sys, time
import numpy as np, torch
import geot2v.splat.train as tr
from geot2v.groundtruth import GroundTruth
from geot2v.io.video import load_fair
from geot2v.clip import FairFormat
torch.set_num_threads(2)
size, it, w = 64, int(sys.argv[1]), int(sys.argv[2])
clip = load_fair(".bench_data/synth_orbit49/images", FairFormat(size=size))
gt = GroundTruth.load(".bench_data/synth_orbit49_gt.npz").to_fair(clip.meta["fair_format"])
print("points range", np.ptp(gt.points, 0), "extent", tr.scene_extent(gt.T_w2c, gt.points))
orig = tr.deformed
k = [0]
def spy(params, dx, dr, ds):
    k[0] += 1
    s0 = torch.exp(params["scales"])
    if k[0] % 25 == 0:
        print(f"deform step {k[0]}: |dxyz| {dx.abs().mean():.4g} max {dx.abs().max():.3g}  |ds| {ds.abs().mean():.4g} max {ds.abs().max():.3g}  s0 {s0.mean():.4g}  |dq| {dr.abs().mean():.3g}", flush=True)
    return orig(params, dx, dr, ds)
tr.deformed = spy
cfg = dataclasses.replace(tr.TrainConfig(), iterations=it, warmup=w, opacity_reset_every=w, densify_from=100, densify_every=100,
                          densify_until=it, sh_increase_every=w // 3)
def prog(i, n, h): print(i, h, flush=True)
fit = tr.Trainer(cfg).fit(clip.frames, gt.K, gt.T_w2c, gt.points, gt.point_colors, progress=prog)
