"""Diagnostic (CPU): does the deformation field blow up when the opacity reset coincides with the
end of the warm-up (as in A6: both at 3,000)? The schedule is compressed (64^2 frames; warm-up,
and the reset unless ``--no-reset``, end at ``--warmup``) on the anchor clip; every 25 deformation
steps it prints the mean/max magnitudes of the offsets against the canonical scales.

    python benchmarks/bench_gpu_fit.py --clip .bench_data/synth_orbit49 --json /tmp/x.json \\
        --write-gt .bench_data/synth_orbit49_gt.npz
    python benchmarks/diagnostics/deform_after_reset.py --iterations 700 --warmup 300 [--no-reset] [--zero-heads]

Measured (benchmarks/RESULTS.md, GPU section): with the reset |d_s| grows from 0.02 to ~3 within 25
steps (zero-initialised heads and Adam eps 1e-8 too); with --no-reset it stays at ~0.02.
"""

from __future__ import annotations

import argparse
import dataclasses

import torch

import geot2v.splat.train as train
from geot2v.clip import FairFormat
from geot2v.groundtruth import GroundTruth
from geot2v.io.video import load_fair


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--clip", default=".bench_data/synth_orbit49/images")
    ap.add_argument("--gt", default=".bench_data/synth_orbit49_gt.npz")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--iterations", type=int, default=700)
    ap.add_argument("--warmup", type=int, default=300)
    ap.add_argument("--no-reset", action="store_true", help="no opacity reset at the end of the warm-up")
    ap.add_argument("--zero-heads", action="store_true", help="zero-initialise the three output heads")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a TrainConfig field (a Python literal), e.g. --set adam_eps=1e-8")
    a = ap.parse_args(argv)
    torch.set_num_threads(2)
    clip = load_fair(a.clip, FairFormat(size=a.size))
    gt = GroundTruth.load(a.gt).to_fair(clip.meta["fair_format"])

    if a.zero_heads:
        make = train.DeformField.__init__

        def zero_heads(self, *args, **kw):
            make(self, *args, **kw)
            with torch.no_grad():  # the output layer holds the three heads
                self.weights[-1].zero_()
                self.biases[-1].zero_()

        train.DeformField.__init__ = zero_heads

    apply_offsets, steps = train.deformed, [0]

    def watched(params, d_xyz, d_rot, d_scale):  # same result, plus a line every 25 steps
        steps[0] += 1
        if steps[0] % 25 == 0:
            s0 = torch.exp(params["scales"])
            print(f"deformation step {steps[0]}: |d_xyz| {d_xyz.abs().mean():.4g} (max {d_xyz.abs().max():.3g})  "
                  f"|d_s| {d_scale.abs().mean():.4g} (max {d_scale.abs().max():.3g})  canonical s {s0.mean():.4g}  "
                  f"|d_q| {d_rot.abs().mean():.3g}", flush=True)
        return apply_offsets(params, d_xyz, d_rot, d_scale)

    train.deformed = watched
    cfg = dataclasses.replace(train.TrainConfig(), iterations=a.iterations, warmup=a.warmup, densify_from=100,
                              densify_every=100, densify_until=a.iterations, sh_increase_every=max(1, a.warmup // 3),
                              opacity_reset_every=10**9 if a.no_reset else a.warmup)
    import ast

    cfg = dataclasses.replace(cfg, **{k: ast.literal_eval(v) for k, v in (kv.split("=", 1) for kv in a.set)})
    train.Trainer(cfg).fit(clip.frames, gt.K, gt.T_w2c, gt.points, gt.point_colors,
                           progress=lambda it, n, h: print(it, h, flush=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
