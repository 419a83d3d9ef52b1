"""GPU benchmark: our DeformableGS fit and whole profile on the anchor clip.

Runs the offline preset's Gaussian stages at full A6 settings (10k iterations, 256^2) on
``synth_orbit49`` with the anchor's own cameras and sparse points (its COLMAP model), so the fit
is comparable with the reference trainer's 125.6-138.8 s loop, 39.2 dB / 0.0051 (H200). Prints a
table and writes JSON (with the card's name) to ``--json``.

    python benchmarks/bench_gpu_fit.py --clip PATH/synth_orbit49 --rasterizer gsplat --json out.json
    python benchmarks/bench_gpu_fit.py ... --pack 8      # 8 copies of the clip profiled as one pack

``--pack K`` profiles K copies of the clip together (``geot2v.profile.profile_pack``: one batched
training loop for the K fits, every other stage per clip, one after another) and reports clips per
GPU-hour for the whole profile and for the fit alone. ``--in-flight N`` runs N such packs at once,
each in its own process (as ``panel run --workers N --pack K``), so one pack's stages before and
after its loop overlap another's loop; it reports clips per GPU-hour over the N packs' common wall
time.

``--write-gt`` converts the clip's COLMAP model once (needs pycolmap) for ``--gt`` on a machine
without it.

Every JSON row says the card, the commit, whether it ran (``ok``), and the settings that differ from
the offline preset. The benchmark clears the stage caches it left under its work folder before it
runs, so a second run over one folder is timed again; a fit that still came from a cache, or that
failed, gets no timings and no throughput. ``--rasterizer torch --iterations 30`` runs it on a CPU
(the default tests do).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

ANCHOR = {
    "card": "NVIDIA H200",
    "loop_s": [138.8, 125.6],
    "warmup_ms_it": [7.95, 6.00],
    "deform_ms_it": [16.42, 15.37],
    "final_gaussians": [82565, 82435],
    "peak_gib": 1.20,
    "psnr": [39.26, 39.22],
    "l1": [0.00505, 0.00506],
}


def main(argv=None):
    import torch

    from geot2v.groundtruth import GroundTruth
    from geot2v.io.atomic import append_json
    from geot2v.io.video import list_frames
    from geot2v.presets import get_preset, preset_spec
    from geot2v.profile import Profiler, profile_pack

    ap = argparse.ArgumentParser()
    ap.add_argument("--clip", required=True)
    ap.add_argument("--rasterizer", default="gsplat")
    ap.add_argument("--iterations", type=int, default=10_000)
    ap.add_argument("--tf32", action="store_true")
    ap.add_argument(
        "--pack", type=int, default=1, help="profile this many copies of the clip as one pack"
    )
    ap.add_argument("--work", default="/tmp/bench_fit")
    ap.add_argument("--json", required=True)
    ap.add_argument("--label", default="")
    ap.add_argument(
        "--gt",
        default=None,
        help="the clip's cameras and points as a GroundTruth npz (from --write-gt)",
    )
    ap.add_argument(
        "--write-gt", default=None, help="only convert the clip's COLMAP model to this npz and exit"
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a preset setting as geot2v profile --set (bare names are TrainConfig fields), e.g. "
        "--set densify_grad_threshold=2e-4",
    )
    ap.add_argument(
        "--in-flight",
        type=int,
        default=1,
        metavar="N",
        help="run N packs at once, each in its own process, and report their common throughput",
    )
    argv = list(sys.argv[1:] if argv is None else argv)
    a = ap.parse_args(argv)
    if a.pack < 1:
        ap.error(f"--pack must be at least 1 (got {a.pack})")
    if a.in_flight < 1:
        ap.error(f"--in-flight must be at least 1 (got {a.in_flight})")
    if a.in_flight > 1:
        return _in_flight(a, argv)
    import logging

    # fit progress every 1k its
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    clip = Path(a.clip)
    work = Path(a.work) / (a.label or a.rasterizer)
    if a.gt:  # converted beforehand (--write-gt), so the GPU machine needs no pycolmap
        from geot2v.groundtruth import GroundTruth

        GroundTruth.load(a.gt).save(work / "gt.npz")
    else:
        names = [p.name for p in list_frames(clip / "images")]
        GroundTruth.from_colmap_model(clip / "sparse" / "0", names).save(work / "gt.npz")
    if a.write_gt:
        import shutil

        shutil.copyfile(work / "gt.npz", a.write_gt)
        print(f"wrote {a.write_gt}")
        return 0
    base = get_preset("offline")
    settings = [kv if "." in kv.split("=", 1)[0] else f"train.{kv}" for kv in a.set]
    p = get_preset(
        preset_spec(
            "offline", settings + [f"train.iterations={a.iterations}", f"train.tf32={a.tf32}"]
        )
    )
    train = p.train
    preset = p.replace(camera="oracle", rasterizer=a.rasterizer, lpips="off")
    # a timing is of this run's stages, never of a cache an earlier run left
    cleared = _clear_stage_caches(work)
    cuda = torch.cuda.is_available()
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    items = []
    for k in range(a.pack):
        pr = Profiler(preset, out=work if a.pack == 1 else work / f"copy{k}")
        items.append(
            (pr, pr.steps(clip / "images", gt_path=work / "gt.npz", clip_id=f"synth_orbit49_{k}"))
        )
    profs = profile_pack(items)
    wall = time.perf_counter() - t0
    res = result_row(
        a,
        profs,
        wall,
        train,
        base,
        preset,
        cleared,
        card=torch.cuda.get_device_name(0) if cuda else "cpu",
        torch_version=torch.__version__,
        peak_gib=torch.cuda.max_memory_allocated() / 2**30 if cuda else float("nan"),
    )
    append_json(a.json, res)
    print(table(res))
    if res["ok"]:
        print(
            "around the loop:",
            {k: None if v is None else round(v, 2) for k, v in res["around_loop"].items()},
        )
    if res.get("cuda_graphs") or res.get("fixed_isect"):
        print(
            "graphs:",
            res["graph_captures"],
            "capture s:",
            res["graph_capture_s"],
            "tile lists:",
            res["isect"],
        )
    return 0 if res["ok"] else 1


def _clear_stage_caches(work: Path) -> int:
    """Remove the stage caches this benchmark left under ``work`` (its own ``stages/`` folders,
    nothing else); returns how many files went."""
    n = 0
    for d in [work / "stages", *sorted(work.glob("copy*/stages"))]:
        for f in d.glob("*") if d.is_dir() else ():
            f.unlink()
            n += 1
    return n


def _fit_came_from_cache(prof: dict) -> bool:
    """Whether a profile's fit was read back rather than trained: its stage took less than the
    training time the fit recorded (a cached fit carries the timings of the run that trained it)."""
    trained = ((prof.get("fit") or {}).get("timings") or {}).get("fit_s")
    return bool(trained) and prof["timings"].get("fit_s", 0.0) < 0.5 * trained


def differing_settings(train, base, preset) -> dict:
    """Every setting of this run that differs from the ``offline`` preset's (train fields and
    backends)."""
    out = {
        f"train.{f.name}": getattr(train, f.name)
        for f in dataclasses.fields(train)
        if getattr(train, f.name) != getattr(base.train, f.name)
    }
    for k in ("camera", "rasterizer", "lpips"):
        if getattr(preset, k) != getattr(base, k):
            out[k] = getattr(preset, k)
    return out


def result_row(
    a,
    profs: list,
    wall: float,
    train,
    base,
    preset,
    cleared: int,
    card: str,
    torch_version: str,
    peak_gib: float,
) -> dict:
    """One JSON row of a run: card, commit, ok, the settings that differ from the preset, and
    timings and throughput only where every clip's fit was trained by this run (a failed or cached
    fit has none)."""
    failed = [p for p in profs if isinstance(p, BaseException)]
    dicts = [p.to_dict() for p in profs if not isinstance(p, BaseException)]
    ok = not failed and all(p["status"]["ok"] for p in dicts)
    cached = any(_fit_came_from_cache(p) for p in dicts)
    prof = dicts[0] if dicts else {}
    row = {
        "label": a.label or a.rasterizer,
        "card": card,
        "torch": torch_version,
        "clips_in_pack": a.pack,
        "git": (prof.get("provenance") or {}).get("git", ""),
        "ok": ok,
        "cached": cached,
        "stage_caches_cleared": cleared,
        "preset": preset.name,
        "settings": differing_settings(train, base, preset),
        "rasterizer": a.rasterizer,
        "iterations": train.iterations,
        "tf32": a.tf32,
        "reason": "; ".join(
            [f"{type(e).__name__}: {e}" for e in failed]
            + [p["status"]["reason"] for p in dicts if p["status"]["reason"]]
        ),
        "anchor": ANCHOR,
    }
    if not ok or cached:  # what did not happen in this run is not reported as a timing
        why = "the fit failed" if not ok else "the fit came from a stage cache"
        return row | {
            "timed": False,
            "why_not_timed": why,
            "clips_per_gpu_hour": None,
            "whole_profile_s": None,
        }
    fit = prof.get("fit") or {}
    ft = fit.get("timings", {})
    tm, m = prof["timings"], prof["metrics"]
    warm_its, deform_its = (
        min(train.warmup, train.iterations),
        max(0, train.iterations - train.warmup),
    )
    # the first clip's stages up to its fit span the pack's start (every clip's ingest and flow, on
    # threads) up to the loop's end; what follows is every clip's after-fit stages (renders,
    # metrics, artifacts)
    to_loop_end = sum(tm.get(k, 0.0) for k in ("ingest_s", "flow_s", "cameras_s", "fit_s"))
    around = {
        "before_loop_s": to_loop_end - ft["fit_s"] if ft.get("fit_s") else None,
        "after_loop_s": wall - to_loop_end,
    }
    # each clip's, median over the pack (threads: these overlap)
    for k in (
        "static_s",
        "metrics_s",
    ):
        v = sorted(p["timings"][k] for p in dicts if k in p["timings"])
        around[f"median_clip_{k}"] = v[len(v) // 2] if v else None
    return row | {
        "timed": True,
        "warmup_ms_it": 1000 * ft.get("warmup_s", float("nan")) / max(warm_its, 1),
        "deform_ms_it": 1000 * ft.get("deform_s", float("nan")) / max(deform_its, 1)
        if deform_its
        else None,
        "cuda_graphs": train.cuda_graphs,
        "graph_captures": {
            k[len("cuda_graph_captures_") :]: v
            for k, v in ft.items()
            if k.startswith("cuda_graph_captures_")
        },
        "graph_capture_s": ft.get("cuda_graph_capture_s"),
        "fixed_isect": train.fixed_isect,
        "isect": {k: v for k, v in ft.items() if k.startswith("isect_")},
        "fit_s": ft.get("fit_s"),
        "stage_s": tm,
        "around_loop": around,
        "whole_profile_s": wall,
        "clips_per_gpu_hour": 3600 * a.pack / wall,
        "clips_per_gpu_hour_fit_only": 3600 * a.pack / ft["fit_s"] if ft.get("fit_s") else None,
        "peak_gib": peak_gib,
        "final_gaussians": fit.get("n_gaussians"),
        "psnr_fit_all_frames": m.get("e_fit_psnr"),
        "l1_fit_all_frames": m.get("e_fit_l1"),
        "psnr_med": m.get("e_med_psnr"),
        "cemr": m.get("cemr"),
        "sf_gap_dssim": m.get("sf_gap"),
        "per_copy": [
            {
                "psnr_fit": p["metrics"].get("e_fit_psnr"),
                "psnr_med": p["metrics"].get("e_med_psnr"),
                "cemr": p["metrics"].get("cemr"),
                "sf_gap": p["metrics"].get("sf_gap"),
                "gaussians": (p.get("fit") or {}).get("n_gaussians"),
                "ok": p["status"]["ok"],
            }
            for p in dicts
        ],
    }


def _n(v, spec=".2f") -> str:
    return "—" if v is None or (isinstance(v, float) and v != v) else format(v, spec)


def table(res: dict) -> str:
    """The run's row as a Markdown table (a failed or cached run says so instead of timings)."""
    head = (
        "| label | card | clips in pack | ok | warm-up "
        "ms/it | deform ms/it | fit s | whole s | clips/GPU-h | "
        "peak GiB | Gaussians | PSNR | L1 |"
    )
    if not res.get("timed"):
        return (
            head + f"\n| {res['label']} | {res['card']} | {res['clips_in_pack']} | {res['ok']} | "
            f"not timed: {res['why_not_timed']} {res['reason']} |||||||||"
        )
    return head + (
        f"\n| {res['label']} | {res['card']} | {res['clips_in_pack']} "
        f"| {res['ok']} | {_n(res['warmup_ms_it'])} | "
        f"{_n(res['deform_ms_it'])} | {_n(res['fit_s'], '.1f')} "
        f"| {_n(res['whole_profile_s'], '.1f')} | "
        f"{_n(res['clips_per_gpu_hour'], '.1f')} | {_n(res['peak_gib'])} "
        f"| {res['final_gaussians']} | "
        f"{_n(res['psnr_fit_all_frames'])} | {_n(res['l1_fit_all_frames'], '.4f')} |"
    )


def _in_flight(a, argv) -> int:
    """``a.in_flight`` processes of this script, each one pack under its own label and work folder,
    started together; one row for the whole (their rows inside it), appended to ``a.json``."""
    from geot2v.io.atomic import append_json

    label = a.label or a.rasterizer
    work = Path(a.work) / label
    work.mkdir(parents=True, exist_ok=True)
    procs = []

    def stop(signum, frame):  # a timeout's SIGTERM: take the packs down with this process
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)
    t0 = time.perf_counter()
    try:
        # argparse keeps an option's last value: these override the caller's
        for k in range(a.in_flight):
            child = argv + [
                "--in-flight",
                "1",
                "--label",
                f"{label}-p{k}",
                "--json",
                str(work / f"p{k}.json"),
            ]
            (work / f"p{k}.json").unlink(missing_ok=True)
            with open(work / f"p{k}.log", "w") as log:
                procs.append(
                    subprocess.Popen(
                        [sys.executable, __file__, *child], stdout=log, stderr=subprocess.STDOUT
                    )
                )
        codes = [p.wait() for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
    wall = time.perf_counter() - t0
    rows = []
    for k, code in enumerate(codes):
        f = work / f"p{k}.json"
        rows.append(
            json.loads(f.read_text())[-1] if f.exists() else {"label": f"{label}-p{k}", "ok": False}
        )
        rows[-1]["exit"] = code
        print(f"--- pack {k} (exit {code}): {work / f'p{k}.log'}")
        print("".join((work / f"p{k}.log").read_text().splitlines(keepends=True)[-3:]), end="")
    clips = a.in_flight * a.pack
    ok = all(r.get("ok") and r.get("timed") for r in rows)
    res = {
        "label": label,
        "card": next((r["card"] for r in rows if "card" in r), None),
        "in_flight": a.in_flight,
        "git": next((r["git"] for r in rows if r.get("git")), ""),
        "settings": next((r["settings"] for r in rows if "settings" in r), {}),
        "clips_in_pack": a.pack,
        "clips": clips,
        "ok": ok,
        "wall_s": wall,
        "clips_per_gpu_hour": 3600 * clips / wall if ok else None,
        "packs": rows,
    }
    append_json(a.json, res)
    print(
        "| label | card | packs in flight | clips | wall "
        "s | clips/GPU-h | each pack's whole s | PSNR |"
    )
    print(
        f"| {label} | {res['card']} | {a.in_flight} | {clips} "
        f"| {wall:.1f} | {_n(res['clips_per_gpu_hour'], '.1f')} | "
        + ", ".join(_n(r.get("whole_profile_s"), ".1f") for r in rows)
        + " | "
        + ", ".join(_n(r.get("psnr_fit_all_frames")) for r in rows)
        + " |"
    )
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
