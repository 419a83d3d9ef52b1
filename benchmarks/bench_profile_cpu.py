"""CPU benchmark: where a ``smoke:camera=colmap`` profile's time goes, on one core.

Profiles a fixed set of shared clips (generated clips round-robin over the models of
``../shared/data/generated`` alternating with real sources of at least 49 frames, ``--clips`` in
all; :func:`clip_set`) one after another, each in a fresh work folder, with every numerical library
on one thread, and reports the per-stage medians and, inside the two costly stages, the medians of
their phases: COLMAP's feature extraction, matching, mapping, bundle adjustment and late
registration; the fit's forward (deformation, rasterizer, loss), backward, densification and
optimizer steps. Prints a Markdown table and writes JSON (``--json``).

``--baseline TREE`` (a checkout of other code, e.g. ``git worktree add /tmp/base <commit>``)
profiles every clip with that code too, right before the current code on the same clip, so that both
meet the same load on the machine (put it at a path as long as this tree's: the same COLMAP code's
time moved by more than a second with the tree's path, ``benchmarks/RESULTS.md``); the table then
shows both medians and the JSON adds, per metric, Spearman's correlation of the two codes' values
over the clips and the median absolute change.
``--seed-floor`` refits every clip with another fit seed (``train.seed=1``, the cameras and flow
reused from the timing run) and reports the same agreement between the two seeds: how far the
metrics move when nothing but the fit's random start changes, the floor against which a code
change's agreement is read.
``--camera-floor`` profiles every clip afresh with another COLMAP seed (``camera_config.seed=1``):
the same agreement when only the camera stage's random draws change, the floor for a change that
moves the cameras.
``--set FIELD=VALUE`` (repeatable) profiles the current code with a candidate setting, its floors
too; with ``--baseline .`` the same code without it is the baseline.
``--repeats R`` profiles each clip R times with each code, alternating, and keeps each timing's
median and every run's whole profile (for a machine whose speed wanders: the same code's camera
stage has taken 0.78-1.17x as long from one run of a clip to the next).

    OMP_NUM_THREADS=1 python benchmarks/bench_profile_cpu.py --json benchmarks/profile_cpu.json
    OMP_NUM_THREADS=1 python benchmarks/bench_profile_cpu.py --baseline /tmp/base --json out.json
    OMP_NUM_THREADS=1 python benchmarks/bench_profile_cpu.py --baseline . --camera-floor \\
        --set camera_config.overlap=10 --json window10.json
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

from geot2v.io.atomic import write_json
from geot2v.io.profiles import read_profile
from geot2v.panel.run import THREAD_VARS
from geot2v.report.agreement import metric_agreement

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("GEOT2V_SHARED", ROOT.parent / "shared"))
STAGES = (
    "ingest_s",
    "flow_s",
    "evidence_s",
    "cameras_s",
    "trajectory_s",
    "fit_s",
    "static_s",
    "metrics_s",
    "total_s",
)
COLMAP = ("extraction_s", "matching_s", "mapping_s", "bundle_adjustment_s", "register_late_s")
#: a child's environment additions: every numerical library on one thread
ONE_THREAD = {v: "1" for v in THREAD_VARS}
FIT = ("phase_forward_s", "phase_backward_s", "phase_densify_s", "phase_optimizer_s")


def clip_set(n: int) -> list[Path]:
    """The benchmark's clips, fixed: generated clips taken round-robin over the models (sorted) and
    real sources' frame folders of at least 49 frames (sorted), alternating, ``n`` in all."""
    gen_root = SHARED / "data" / "generated"
    by_model = (
        [
            sorted(p for p in d.iterdir() if p.suffix in (".mp4", ".gif", ".webm"))
            for d in sorted(gen_root.iterdir())
            if d.is_dir()
        ]
        if gen_root.is_dir()
        else []
    )
    gen = [
        clips[i]
        for i in range(max(map(len, by_model), default=0))
        for clips in by_model
        if i < len(clips)
    ]
    real = sorted(
        p
        for p in (SHARED / "data" / "real_static").glob("*/images")
        if len(list(p.iterdir())) >= 49
    )
    mixed = [c for pair in zip(gen, real) for c in pair] + gen[len(real) :] + real[len(gen) :]
    return mixed[:n]


METRICS = ("flow", "turn", "e_fit", "e_med", "cemr", "sf_gap", "e_deform", "psnr_med")


def profile_one(
    clip: Path, work: Path, preset: str, tree: Path = ROOT, settings: tuple = (), fresh=True
) -> dict:
    """One clip profiled in a child process on one thread by the code of ``tree`` (with
    ``FIELD=VALUE`` ``settings``); its profile's timings, phases and metrics. ``fresh``: in an empty
    folder (no stage cache may answer for a timing), else reusing what ``work`` holds."""
    env = dict(os.environ, PYTHONPATH=str(tree), **ONE_THREAD)
    if fresh and work.exists():
        shutil.rmtree(work)
    t0 = time.perf_counter()
    rc = subprocess.run(
        [
            sys.executable,
            "-m",
            "geot2v.cli",
            "profile",
            str(clip),
            "--preset",
            preset,
            "--out",
            str(work),
            *(x for kv in settings for x in ("--set", kv)),
        ],
        env=env,
        cwd=tree,
        capture_output=True,
        text=True,
    ).returncode
    wall = time.perf_counter() - t0
    prof = read_profile(work / "profile.json")
    cams = prof.cameras.provenance.get("timings") or {} if prof.cameras is not None else {}
    fit = prof.fit.timings if prof.fit is not None else {}
    values = {k: (prof.metrics or {}).get(k) for k in METRICS}
    return {
        "clip": str(clip.relative_to(SHARED)),
        "ok": prof.status.ok,
        "rc": rc,
        "wall_s": wall,
        "stages": {k: prof.timings.get(k) for k in STAGES},
        "colmap": {k: cams.get(k) for k in COLMAP},
        "fit": {k: fit.get(k) for k in FIT},
        "metrics": {k: v for k, v in values.items() if isinstance(v, (int, float))},
    }


def combine(runs: list[dict]) -> dict:
    """One clip's repeated profiles by one code as one row: each timing the median of the runs'
    (the run-to-run spread kept as ``repeats``: every run's whole profile), the metrics the first
    run's, with whether every run gave the same (a profile is deterministic on one machine and
    thread count)."""
    first = runs[0]
    if len(runs) == 1:
        return first
    return {
        **first,
        "ok": all(r["ok"] for r in runs),
        "rc": next((r["rc"] for r in runs if r["rc"]), 0),
        "wall_s": statistics.median(r["wall_s"] for r in runs),
        **{
            part: {k: _median(runs, part, k) for k in first[part]}
            for part in ("stages", "colmap", "fit")
        },
        "repeats": {
            "n": len(runs),
            "total_s": [r["stages"].get("total_s") for r in runs],
            "same_metrics": all(r["metrics"] == first["metrics"] for r in runs),
        },
    }


def _median(rows: list[dict], part: str, key: str):
    v = [r[part][key] for r in rows if r[part].get(key) is not None]
    return statistics.median(v) if v else None


def _fmt(v, digits: int = 2) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def table(rows: list[dict], base: list[dict] | None = None) -> str:
    """Per-stage and per-phase medians as Markdown (with ``base``: the baseline's beside them)."""
    head = "| part | baseline median s | median s | n |" if base else "| part | median s | n |"
    lines = [head, "|---|---:|---:|---:|" if base else "|---|---:|---:|"]
    for part, keys in (("stages", STAGES), ("colmap", COLMAP), ("fit", FIT)):
        for k in keys:
            n = sum(r[part].get(k) is not None for r in rows)
            cells = ([_fmt(_median(base, part, k))] if base else []) + [
                _fmt(_median(rows, part, k)),
                str(n),
            ]
            lines.append(
                f"| {part}: {k.removesuffix('_s').removeprefix('phase_')} | "
                + " | ".join(cells)
                + " |"
            )
    return "\n".join(lines)


def agreement(rows: list[dict], base: list[dict]) -> dict:
    """Per metric, over the clips both codes profiled: n, Spearman's rho of the two codes' values
    with its bootstrap interval over the clips, and the median and largest absolute change
    (:func:`geot2v.report.agreement.metric_agreement`)."""
    out = {}
    for k in METRICS:
        pairs = [
            (b["metrics"][k], r["metrics"][k])
            for r, b in zip(rows, base)
            if k in r["metrics"] and k in b["metrics"]
        ]
        old, new = (list(v) for v in zip(*pairs)) if pairs else ([], [])
        a = asdict(metric_agreement(k, old, new))
        out[k] = {f: v for f, v in a.items() if f != "metric"}
    return out


def agreement_table(agree: dict) -> str:
    """The agreement of the two codes' metrics as Markdown."""
    lines = [
        "| metric | n | Spearman | 95% interval | median abs change |",
        "|---|---:|---:|---|---:|",
    ]
    for k, a in agree.items():
        ci = f"[{_fmt(a.get('ci_lo'), 3)}, {_fmt(a.get('ci_hi'), 3)}]"
        lines.append(
            f"| {k} | {a['n']} | {_fmt(a['spearman'], 3)} | {ci} | "
            f"{_fmt(a['median_abs_change'], 4)} |"
        )
    return "\n".join(lines)


def arguments(doc: str, work: str) -> argparse.ArgumentParser:
    """The options of the CPU profile benchmarks: the clips, the preset, a work folder, the JSON
    written, the baseline tree."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--clips", type=int, default=12)
    ap.add_argument("--preset", default="smoke:camera=colmap")
    ap.add_argument("--work", default=work)
    ap.add_argument("--json", required=True)
    ap.add_argument(
        "--baseline", type=Path, default=None, help="a checkout of the code to compare against"
    )
    return ap


SEED_FLOOR = ("train.seed=1",)
#: COLMAP's random sampling alone: how far the metrics move when only the camera stage's RANSAC and
#: mapper draws change (on generated clips COLMAP's path moves with them)
CAMERA_FLOOR = ("camera_config.seed=1",)


def seed_floor(
    clips: list[Path],
    rows: list[dict],
    work: Path,
    preset: str,
    settings: tuple = SEED_FLOOR,
    reuse: bool = True,
) -> dict:
    """The clips profiled again with ``settings`` and the agreement of their metrics with
    ``rows``': ``reuse``, in copies of their timing folders (the stages the settings leave alone,
    cameras and flow for the fit's seed, reused); else afresh."""
    again = []
    tag = "seed" if reuse else "floor"
    for i, c in enumerate(clips):
        dst = work / f"{i:02d}-{tag}"
        if dst.exists():
            shutil.rmtree(dst)
        if reuse:
            shutil.copytree(work / f"{i:02d}", dst)
        again.append(profile_one(c, dst, preset, settings=settings, fresh=not reuse))
    return {"settings": list(settings), "clips": again, "agreement": agreement(again, rows)}


def main(argv=None) -> int:
    ap = arguments(__doc__, "/tmp/bench_profile_cpu")
    ap.add_argument(
        "--seed-floor",
        action="store_true",
        help="refit every clip with another seed: the metrics' agreement when only the seed moves",
    )
    ap.add_argument(
        "--camera-floor",
        action="store_true",
        help="profile every clip afresh with another COLMAP seed: the agreement when only the "
        "camera stage's random draws move",
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        dest="settings",
        metavar="FIELD=VALUE",
        help="a setting of the new code's profiles (and its floors) only: a candidate setting "
        "against --baseline without it (which may be this checkout)",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="profile each clip this many times with each code, the two codes alternating, and "
        "keep each timing's median (on a machine whose speed wanders from one minute to the next)",
    )
    a = ap.parse_args(argv)
    if a.repeats < 1:
        ap.error("--repeats must be at least 1")
    cand = tuple(a.settings)
    clips = clip_set(a.clips)
    if len(clips) < a.clips:
        print(f"only {len(clips)} clips found under {SHARED / 'data'}", file=sys.stderr)
    rows, base = [], []
    for i, c in enumerate(clips):
        runs_base, runs = [], []
        for _ in range(a.repeats):
            if a.baseline:
                runs_base.append(
                    profile_one(c, Path(a.work) / f"{i:02d}-base", a.preset, a.baseline)
                )
            runs.append(profile_one(c, Path(a.work) / f"{i:02d}", a.preset, settings=cand))
        if a.baseline:
            base.append(combine(runs_base))
        rows.append(combine(runs))
        r = rows[-1]
        was = f" (baseline {base[-1]['stages']['total_s'] or 0:.1f} s)" if a.baseline else ""
        print(
            f"[{i + 1}/{len(clips)}] {r['clip']}: {'ok' if r['ok'] else 'not ok'} "
            f"{r['stages']['total_s'] or 0:.1f} s"
            f"{was}",
            file=sys.stderr,
            flush=True,
        )
    out = {
        **run_header(a.preset),
        "settings": list(cand),
        "repeats": a.repeats,
        "clips": rows,
        "median": _medians(rows),
    }
    if a.baseline:
        out["baseline"] = {
            "git": _git(a.baseline),
            "clips": base,
            "median": _medians(base),
            "agreement": agreement(rows, base),
        }
    if a.seed_floor:
        out["seed_floor"] = seed_floor(clips, rows, Path(a.work), a.preset, cand + SEED_FLOOR)
    if a.camera_floor:
        out["camera_floor"] = seed_floor(
            clips, rows, Path(a.work), a.preset, cand + CAMERA_FLOOR, reuse=False
        )
    write_json(a.json, out)
    print(table(rows, base or None))
    if a.baseline:
        print()
        print(agreement_table(out["baseline"]["agreement"]))
    if a.seed_floor:
        print(f"\nthe fit's seed alone ({', '.join(SEED_FLOOR)}):\n")
        print(agreement_table(out["seed_floor"]["agreement"]))
    if a.camera_floor:
        print(f"\nCOLMAP's seed alone ({', '.join(CAMERA_FLOOR)}):\n")
        print(agreement_table(out["camera_floor"]["agreement"]))
    return 0 if all(r["ok"] for r in rows + base) else 1


def run_header(preset: str) -> dict:
    """What a CPU profile benchmark's JSON opens with: the preset, machine, cores, code, date."""
    return {
        "preset": preset,
        "machine": platform.processor() or platform.machine(),
        "cores_used": 1,
        "git": _git(ROOT),
        "date": time.strftime("%Y-%m-%d"),
    }


def _git(tree: Path) -> str:
    return subprocess.run(
        ["git", "-C", str(tree), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True
    ).stdout.strip()


def _medians(rows: list[dict]) -> dict:
    return {
        part: {k: _median(rows, part, k) for k in keys}
        for part, keys in (("stages", STAGES), ("colmap", COLMAP), ("fit", FIT))
    }


if __name__ == "__main__":
    raise SystemExit(main())
