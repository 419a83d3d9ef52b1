"""Per-stage wall time, fit speed, peak memory and headline metrics of finished profiles.

    python benchmarks/profile_summary.py RUN/clips/M/x_0/profile.json [...] \\
        [--json OUT.json] [--note TEXT]

Reads only what ``geot2v profile`` wrote (``profile.json``), so a profile returned from the GPU
machine summarises the same way as one made here. Prints one Markdown row per profile and, with
``--json``, writes the rows (plus ``--note``, e.g. how the camera stage was run) as a list.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from geot2v.errors import GeoT2VError, InputError
from geot2v.io.atomic import write_json
from geot2v.io.profiles import read_profile
from geot2v.records import ClipProfile

HEADLINE = (
    "flow",
    "turn",
    "e_fit",
    "e_med",
    "cemr",
    "sf_gap",
    "e_deform",
    "psnr_fit",
    "psnr_med",
    "camera_confidence",
)


def summarise(path: Path) -> dict:
    prof = read_profile(path)  # a typed error naming the file when it is not a profile
    try:
        return _summarise(prof)
    except (KeyError, TypeError) as e:
        raise InputError(path, f"a profile without a fit's record (missing {e})") from None


def _summarise(prof: ClipProfile) -> dict:
    fit = prof.fit
    if fit is None:
        raise KeyError("fit")
    t = fit.timings or {}
    pv = prof.provenance
    cfg = pv.preset_config["train"]
    warm_its = min(cfg["warmup"], cfg["iterations"]) if cfg["deform"] else cfg["iterations"]
    deform_its = cfg["iterations"] - warm_its
    per_it = {
        "warmup": 1e3 * t["warmup_s"] / warm_its if t.get("warmup_s") and warm_its else math.nan,
        "deform": 1e3 * t["deform_s"] / deform_its
        if t.get("deform_s") and deform_its
        else math.nan,
    }
    hist = fit.history or []
    return {
        "clip": prof.input.source,
        "clip_id": prof.clip_id,
        "card": pv.device_name,
        "rasterizer": pv.backends.get("rasterizer"),
        "git": pv.git,
        "preset": pv.preset,
        "iterations": cfg["iterations"],
        "size": prof.input.fair_format["size"],
        "tf32": cfg.get("tf32"),
        "stage_s": prof.timings,
        "fit_timings": t,
        "fit_ms_per_it": per_it,
        "peak_gpu_gib": t.get("peak_gpu_gib", math.nan),
        "clips_in_pack": t.get("clips_in_pack", 1),
        "n_init_points": fit.n_init_points,
        "final_gaussians": fit.n_gaussians,
        "gaussians_every_1000": [h["n_gaussians"] for h in hist if h["iteration"] % 1000 == 0],
        "metrics": {k: prof.metrics.get(k) for k in HEADLINE},
        "status_ok": prof.status.ok,
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("profiles", nargs="+", type=Path)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--note", default=None, help="recorded with every row (how the run was made)")
    args = ap.parse_args(argv)
    try:
        rows = [summarise(p) for p in args.profiles]  # every file read before anything is written
    except GeoT2VError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    print(
        "| clip | card | pack | whole s | fit s | warm-up "
        "ms/it | deform ms/it | peak GiB | Gaussians | "
        "PSNR fit/med | CEMR | Δ_stat | E_deform |"
    )
    print("|" + "---|" * 13)
    for r in rows:
        m = r["metrics"]
        print(
            f"| {r['clip_id']} | {r['card']} | {r['clips_in_pack']} "
            f"| {r['stage_s'].get('total_s', math.nan):.1f} | "
            f"{r['stage_s'].get('fit_s', math.nan):.1f} | {r['fit_ms_per_it']['warmup']:.1f} | "
            f"{r['fit_ms_per_it']['deform']:.1f} | {r['peak_gpu_gib']:.2f} "
            f"| {r['final_gaussians']} | "
            f"{m['psnr_fit']:.2f}/{m['psnr_med']:.2f} | {m['cemr']:.3f} "
            f"| {m['sf_gap']:.4f} | {m['e_deform']:.4g} |"
        )
    if args.json:
        for r in rows:
            r["note"] = args.note
        write_json(args.json, rows if len(rows) > 1 else rows[0])


if __name__ == "__main__":
    main()
