"""The CPU rasterizers: forward + backward of one view of synthetic scenes with the pure-PyTorch
reference (kernel ``torch``) and its compiled compositing (``cpu``, what ``auto`` is on the CPU),
and the smoke preset's whole profile of one procedural clip (the unit of the test suite and the
demo).
``--baseline FILE`` times another version of ``raster_torch.py`` beside the current one, in the same
process and on the same scenes, e.g. the version before a change:

    git show 52ce903^:geot2v/splat/raster_torch.py > /tmp/raster_before.py
    python benchmarks/bench_raster_cpu.py --baseline /tmp/raster_before.py \\
        --json benchmarks/raster_cpu.json
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

# (N, max scale, side); the last two overlap deeply and saturate
SCENES = [
    (5_500, 0.02, 64),
    (5_500, 0.05, 64),
    (20_000, 0.02, 64),
    (20_000, 0.02, 256),
    (3_000, 0.3, 64),
    (4_000, 0.6, 64),
]


def _scene(n: int, scale: float, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * 0.5 + torch.tensor([0.0, 0.0, 3.0])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * scale + 0.01
    opac = torch.rand(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    return [t.requires_grad_() for t in (means, quats, scales, opac, colors)]


def _time_view(rasterize, params, side: int, reps: int) -> float:
    """Median ms of one forward + backward."""
    V = torch.eye(4)[:3]
    K = torch.tensor([[0.94 * side, 0, side / 2], [0, 0.94 * side, side / 2], [0, 0, 1]])
    times = []
    for i in range(reps + 2):
        t = time.perf_counter()
        out = rasterize(*params, V, K, side, side)
        (out["rgb"].sum() + out["alpha"].sum()).backward()
        if i >= 2:  # two warm-up calls
            times.append(1000 * (time.perf_counter() - t))
    return sorted(times)[len(times) // 2]


def _load(ap: argparse.ArgumentParser, path: str):
    """``rasterize`` of another raster_torch.py; a bad path is a one-line usage error."""
    if not Path(path).is_file():
        ap.error(f"--baseline {path}: no such file")
    spec = importlib.util.spec_from_file_location("raster_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    if not callable(getattr(mod, "rasterize", None)):
        ap.error(f"--baseline {path}: defines no rasterize()")
    return mod.rasterize


def _smoke_profile() -> dict:
    from controlbench.scenes import PathSpec, RenderSpec, render_clip
    from geot2v.io.video import write_mp4
    from geot2v.profile import Profiler

    with tempfile.TemporaryDirectory() as d:
        frames, gt = render_clip(
            "indoor_room", 0, PathSpec("orbit", "fast", 49, seed=0), RenderSpec(64, 2)
        )
        clip, gt_path = Path(d) / "clip.mp4", Path(d) / "gt.npz"
        write_mp4(clip, frames, 8.0)
        gt.save(gt_path)
        t = time.perf_counter()
        prof = Profiler("smoke", out=Path(d) / "p").run(str(clip), gt_path=str(gt_path)).to_dict()
        wall = time.perf_counter() - t
    tm, m = prof["timings"], prof["metrics"]
    return {
        "wall_s": wall,
        "fit_s": tm.get("fit_s"),
        "static_s": tm.get("static_s"),
        "cemr": m.get("cemr"),
        "e_med": m.get("e_med"),
    }


def main(argv=None):
    from geot2v.io.atomic import write_json
    from geot2v.splat.raster_torch import rasterize

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", help="another raster_torch.py to time beside the current one")
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--no-profile", action="store_true", help="skip the smoke profile of one clip")
    ap.add_argument("--json", required=True)
    a = ap.parse_args(argv)
    impls = [(k, functools.partial(rasterize, kernel=k)) for k in ("torch", "cpu")]
    impls += [("baseline", _load(ap, a.baseline))] if a.baseline else []
    rows = []
    print("| Gaussians | max scale | image | " + " | ".join(f"{n} ms" for n, _ in impls) + " |")
    print("|---:|---:|---|" + "---:|" * len(impls))
    for n, scale, side in SCENES:
        params = _scene(n, scale)
        row = {"gaussians": n, "max_scale": scale, "side": side}
        for name, fn in impls:
            row[f"{name}_ms"] = _time_view(fn, params, side, a.reps)
        rows.append(row)
        print(
            f"| {n} | {scale} | {side}^2 | "
            + " | ".join(f"{row[f'{k}_ms']:.1f}" for k, _ in impls)
            + " |"
        )
    result = {
        "threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "machine": platform.processor(),
        "torch": torch.__version__,
        "views": rows,
    }
    if not a.no_profile:
        result["smoke_profile"] = _smoke_profile()
        sp = result["smoke_profile"]
        print(
            f"smoke profile of one 49-frame 64^2 orbit: {sp['wall_s']:.1f} "
            f"s (fit {sp['fit_s']:.1f} s, "
            f"static {sp['static_s']:.1f} s), CEMR {sp['cemr']:.4f}"
        )
    write_json(a.json, result)


if __name__ == "__main__":
    main()
