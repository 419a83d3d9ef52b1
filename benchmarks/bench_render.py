"""Render time of a 49-frame 256^2 procedural clip (with ground truth) per scene type, one core.

OMP_NUM_THREADS=1 python benchmarks/bench_render.py --json benchmarks/render.json
"""

from __future__ import annotations

import argparse
import os
import platform
import time


def main(argv=None):
    from controlbench.scenes import SCENE_KINDS, PathSpec, RenderSpec, render_clip
    from geot2v.io.atomic import write_json

    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--ss", type=int, default=2)
    ap.add_argument("--json", required=True)
    a = ap.parse_args(argv)
    rows = []
    print(f"| scene | path | 49 frames {a.size}^2, ss={a.ss} (s) |\n|---|---|---:|")
    for kind in SCENE_KINDS:
        t = time.perf_counter()
        render_clip(kind, 0, PathSpec("orbit", "slow", 49, seed=0), RenderSpec(a.size, a.ss))
        dt = time.perf_counter() - t
        rows.append({"scene": kind, "path": "orbit", "seconds": dt})
        print(f"| {kind} | orbit | {dt:.1f} |")
    write_json(
        a.json,
        {
            "rows": rows,
            "size": a.size,
            "ss": a.ss,
            "omp_threads": os.environ.get("OMP_NUM_THREADS"),
            "machine": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
        },
    )


if __name__ == "__main__":
    raise SystemExit(main())
