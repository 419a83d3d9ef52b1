"""CPU benchmark: where a ``smoke:camera=colmap`` profile's time goes, on one core.

Profiles a fixed set of shared clips (generated clips round-robin over the models of
``../shared/data/generated`` alternating with real sources of at least 49 frames, ``--clips`` in all;
:func:`clip_set`) one after another, each
in a fresh work folder, with every numerical library on one thread, and reports the per-stage medians
and, inside the two costly stages, the medians of their phases: COLMAP's feature extraction, matching,
mapping, bundle adjustment and late registration; the fit's forward (deformation, rasterizer, loss),
backward, densification and optimizer steps. Prints a Markdown table and writes JSON (``--json``).

    OMP_NUM_THREADS=1 python benchmarks/bench_profile_cpu.py --clips 12 --json benchmarks/profile_cpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

from geot2v.io.profiles import read_profile

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("GEOT2V_SHARED", ROOT.parent / "shared"))
STAGES = ("ingest_s", "flow_s", "evidence_s", "cameras_s", "trajectory_s", "fit_s", "static_s", "metrics_s", "total_s")
COLMAP = ("extraction_s", "matching_s", "mapping_s", "bundle_adjustment_s", "register_late_s")
FIT = ("phase_forward_s", "phase_backward_s", "phase_densify_s", "phase_optimizer_s")


def clip_set(n: int) -> list[Path]:
    """The benchmark's clips, fixed: generated clips taken round-robin over the models (sorted) and real
    sources' frame folders of at least 49 frames (sorted), alternating, ``n`` in all."""
    gen_root = SHARED / "data" / "generated"
    by_model = [sorted(p for p in d.iterdir() if p.suffix in (".mp4", ".gif", ".webm"))
                for d in sorted(gen_root.iterdir()) if d.is_dir()] if gen_root.is_dir() else []
    gen = [clips[i] for i in range(max(map(len, by_model), default=0)) for clips in by_model if i < len(clips)]
    real = sorted(p for p in (SHARED / "data" / "real_static").glob("*/images") if len(list(p.iterdir())) >= 49)
    mixed = [c for pair in zip(gen, real) for c in pair] + gen[len(real):] + real[len(gen):]
    return mixed[:n]


def profile_one(clip: Path, work: Path, preset: str) -> dict:
    """One clip profiled in a child process on one thread; its profile's timings and phases."""
    env = dict(os.environ, **{v: "1" for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                "OPENCV_FOR_THREADS_NUM")})
    t0 = time.perf_counter()
    rc = subprocess.run([sys.executable, "-m", "geot2v.cli", "profile", str(clip), "--preset", preset,
                         "--out", str(work)], env=env, capture_output=True, text=True).returncode
    wall = time.perf_counter() - t0
    prof = read_profile(work / "profile.json")
    cams = ((prof.cameras or {}).get("provenance") or {}).get("timings") or {}
    fit = ((prof.fit or {}).get("timings") or {})
    return {"clip": str(clip.relative_to(SHARED)), "ok": prof.status.ok, "rc": rc, "wall_s": wall,
            "stages": {k: prof.timings.get(k) for k in STAGES},
            "colmap": {k: cams.get(k) for k in COLMAP}, "fit": {k: fit.get(k) for k in FIT}}


def _median(rows: list[dict], part: str, key: str):
    v = [r[part][key] for r in rows if r[part].get(key) is not None]
    return statistics.median(v) if v else None


def table(rows: list[dict]) -> str:
    """Per-stage and per-phase medians as Markdown."""
    def fmt(v):
        return "—" if v is None else f"{v:.2f}"
    lines = ["| part | median s | n |", "|---|---:|---:|"]
    for part, keys in (("stages", STAGES), ("colmap", COLMAP), ("fit", FIT)):
        for k in keys:
            n = sum(r[part].get(k) is not None for r in rows)
            lines.append(f"| {part}: {k.removesuffix('_s').removeprefix('phase_')} | {fmt(_median(rows, part, k))} | {n} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clips", type=int, default=12)
    ap.add_argument("--preset", default="smoke:camera=colmap")
    ap.add_argument("--work", default="/tmp/bench_profile_cpu")
    ap.add_argument("--json", required=True)
    a = ap.parse_args(argv)
    clips = clip_set(a.clips)
    if len(clips) < a.clips:
        print(f"only {len(clips)} clips found under {SHARED / 'data'}", file=sys.stderr)
    rows = []
    for i, c in enumerate(clips):
        w = Path(a.work) / f"{i:02d}"
        if w.exists():  # a fresh folder: no stage cache may answer for a timing
            import shutil

            shutil.rmtree(w)
        rows.append(profile_one(c, w, a.preset))
        r = rows[-1]
        print(f"[{i + 1}/{len(clips)}] {r['clip']}: {'ok' if r['ok'] else 'not ok'} {r['stages']['total_s'] or 0:.1f} s",
              file=sys.stderr, flush=True)
    git = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                         text=True).stdout.strip()
    out = {"preset": a.preset, "machine": platform.processor() or platform.machine(), "cores_used": 1,
           "git": git, "date": time.strftime("%Y-%m-%d"), "clips": rows,
           "median": {part: {k: _median(rows, part, k) for k in keys}
                      for part, keys in (("stages", STAGES), ("colmap", COLMAP), ("fit", FIT))}}
    Path(a.json).write_text(json.dumps(out, indent=2) + "\n")
    print(table(rows))
    return 0 if all(r["ok"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
