"""Camera and flow backends against ground truth (issues 3 and 9). Prints a table, writes JSON.

* procedural ControlBench scenes (every scene type x path family x speed): COLMAP registration,
  camera-centre error after Sim(3) alignment as % of path length, mean relative-rotation error,
  focal error, Farneback/DIS end-point error against the GT rigid flow, gate decisions on the
  moving clip and its frozen control;
* real static scenes with reference poses (cup COLMAP/LLFF, RealEstate10K): the same camera errors;
* real generated clips: fraction of frames posed and repeatability (two runs, same output?);
* settings variants of the camera stage on a built suite's posed clips (``--suite``): each clip's
  camera stage alone under every variant, its phases' seconds and its errors against the suite's
  ground truth, the variants of one clip side by side on the workers so that they meet one load.

    python benchmarks/bench_cameras.py --procedural --real ../shared/data/real_static \\
        --generated ../shared/data/generated --workers 2 --json benchmarks/cameras.json
    controlbench build posed-calibration-cpu --out posed_suite
    python benchmarks/bench_cameras.py --suite posed_suite --variant 'in_use={}' \\
        --variant 'window10={"overlap": 10}' --variant 'octave0_384={"read_size": 384, \\
        "first_octave": 0}' --json cameras_variants.json

A variant is ``NAME=JSON``: ``ColmapCameras`` settings (``geot2v.camera.colmap.ColmapConfig``
fields), and ``read_size``, the size the clip is read at for the camera stage (the suite's size
where absent; the estimate's intrinsics are scaled back to the ground truth's size).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np


def camera_errors(K_est, T_est, posed, K_gt, T_gt) -> dict:
    from geot2v.geometry import camera_centers, rotation_angle_deg, umeyama_sim3

    ok = np.asarray(posed) & np.isfinite(T_est).all((1, 2))
    if ok.sum() < 3:
        return {
            "centre_err_pct": float("nan"),
            "rel_rot_err_deg": float("nan"),
            "focal_err_pct": float("nan"),
        }
    ce, cg = camera_centers(T_est[ok]), camera_centers(T_gt[ok])
    s, R, t = umeyama_sim3(ce, cg)
    err = np.linalg.norm(s * ce @ R.T + t - cg, axis=1)
    L = np.linalg.norm(np.diff(camera_centers(T_gt), axis=0), axis=1).sum()
    Re, Rg = T_est[ok, :, :3], T_gt[ok, :, :3]
    rel = lambda Rs: np.einsum("nij,nkj->nik", Rs[1:], Rs[:-1])
    rot = rotation_angle_deg(rel(Re), rel(Rg))
    return {
        "centre_err_pct": float(100 * err.mean() / max(L, 1e-12)),
        "rel_rot_err_deg": float(rot.mean()),
        "focal_err_pct": float(100 * np.median(np.abs(K_est[ok, 0, 0] / K_gt[ok, 0, 0] - 1))),
    }


def run_procedural(job):
    from controlbench.scenes import PathSpec, RenderSpec, render_clip
    from controlbench.transforms import apply_control
    from geot2v.camera.colmap import ColmapCameras
    from geot2v.flow import get_flow_backend
    from geot2v.metrics.flow import endpoint_error, mean_flow_magnitude
    from geot2v.trajectory import active_gate, trajectory_descriptors

    scene, fam, speed, size = job
    frames, gt = render_clip(scene, 0, PathSpec(fam, speed, 49, seed=0), RenderSpec(size, 2))
    t0 = time.perf_counter()
    cams = ColmapCameras().estimate(frames, f"/tmp/bench_cam/{scene}_{fam}_{speed}")
    dt = time.perf_counter() - t0
    r = {
        "kind": "procedural",
        "scene": scene,
        "path": fam,
        "speed": speed,
        "time_s": dt,
        "frac_sfm": cams.evidence.get("frac_sfm", 0.0),
        "frac_registered": float(cams.registered.mean()),
        "frac_posed": float(cams.posed.mean()),
        "confidence": cams.evidence.get("camera_confidence", 0.0),
        "error": cams.provenance.get("error"),
    }
    r |= camera_errors(cams.K, cams.T_w2c, cams.registered, gt.K, gt.T_w2c)
    pairs = [0, 24, 47]
    for name in ("farneback", "dis"):
        fb = get_flow_backend(name)
        r[f"epe_{name}"] = float(
            np.mean(
                [
                    endpoint_error(fb(frames[i], frames[i + 1]), gt.flow[i], gt.flow_valid[i])
                    for i in pairs
                ]
            )
        )
    fl = get_flow_backend("farneback")
    f_move = mean_flow_magnitude(np.stack([fl(frames[i], frames[i + 1]) for i in range(48)]))
    frozen, _ = apply_control("frozen", frames, gt)
    f_frozen = mean_flow_magnitude(
        np.stack([fl(frozen[i], frozen[i + 1]) for i in range(0, 48, 8)])
    )
    traj = trajectory_descriptors(gt.T_w2c, gt.K, size)
    r["gt_flow"] = f_move
    r["gate_moving_active"] = active_gate(f_move, traj).active
    r["gate_frozen_active"] = active_gate(
        f_frozen, trajectory_descriptors(np.repeat(gt.T_w2c[:1], 49, 0))
    ).active
    r["turn_gt"] = traj.turn_deg
    return r


def run_real(src_dict):
    from controlbench.sources import RealSource, subtrajectory_clip
    from geot2v.camera.colmap import ColmapCameras

    src = RealSource(**src_dict)
    clip, gt = src.load()
    idx = np.arange(min(clip.n_frames, 49))
    frames, g = subtrajectory_clip(clip, gt, idx)
    # keep one copy of each source frame (uniform spreading repeats frames of short sources)
    uniq = np.unique(g.notes["source_indices"], return_index=True)[1]
    frames, K, T = frames[np.sort(uniq)], g.K[np.sort(uniq)], g.T_w2c[np.sort(uniq)]
    t0 = time.perf_counter()
    cams = ColmapCameras().estimate(frames, f"/tmp/bench_cam/real_{src.name}")
    r = {
        "kind": "real",
        "name": src.name,
        "n_frames": int(len(frames)),
        "time_s": time.perf_counter() - t0,
        "frac_registered": float(cams.registered.mean()),
        "frac_posed": float(cams.posed.mean()),
        "confidence": cams.evidence.get("camera_confidence", 0.0),
        "error": cams.provenance.get("error"),
    }
    return r | camera_errors(cams.K, cams.T_w2c, cams.registered, K, T)


def run_generated(path):
    from geot2v.camera.colmap import ColmapCameras
    from geot2v.io.video import load_fair

    frames = load_fair(path).frames
    outs = []
    t0 = time.perf_counter()
    for k in range(2):
        c = ColmapCameras().estimate(
            frames, f"/tmp/bench_cam/gen_{Path(path).parent.name}_{Path(path).stem}_{k}"
        )
        outs.append(c)
    a, b = outs
    same = bool(
        a.frame_status == b.frame_status
        and np.array_equal(np.nan_to_num(a.T_w2c), np.nan_to_num(b.T_w2c))
    )
    return {
        "kind": "generated",
        "name": f"{Path(path).parent.name}/{Path(path).name}",
        "time_s": (time.perf_counter() - t0) / 2,
        "frac_registered": float(a.registered.mean()),
        "frac_posed": float(a.posed.mean()),
        "confidence": a.evidence.get("camera_confidence", 0.0),
        "repeatable": same,
        "error": a.provenance.get("error"),
    }


def parse_variant(text: str) -> tuple[str, int | None, dict]:
    """``NAME=JSON`` as (name, read size or None, ColmapCameras settings); ValueError saying what is
    wrong."""
    from geot2v.camera.colmap import ColmapConfig

    name, sep, js = text.partition("=")
    if not sep or not name:
        raise ValueError(f"--variant {text!r}: expected NAME=JSON, e.g. 'in_use={{}}'")
    try:
        settings = json.loads(js)
    except json.JSONDecodeError as e:
        raise ValueError(f"--variant {name}: not JSON ({e})") from None
    if not isinstance(settings, dict):
        raise ValueError(f"--variant {name}: the settings must be a JSON object")
    size = settings.pop("read_size", None)
    try:  # an unknown field fails here, before any clip runs
        ColmapConfig(**settings)
    except TypeError as e:
        raise ValueError(f"--variant {name}: {e}") from None
    return name, size, settings


def suite_clips(suite: Path, families: tuple, only: tuple = ()) -> list[dict]:
    """The manifest rows of a built suite whose ground truth holds every frame's camera, in the
    ``families`` asked for (and whose id contains one of ``only``, where given)."""
    from controlbench.suite import read_manifest
    from geot2v.groundtruth import GroundTruth

    rows = []
    for r in read_manifest(suite):
        if r["family"] not in families or not r["gt_path"]:
            continue
        if only and not any(o in r["clip_id"] for o in only):
            continue
        gt = GroundTruth.load(suite / r["gt_path"])
        if gt.has_cameras and np.isfinite(gt.T_w2c).all():
            rows.append(r)
    return rows


def run_variant(job):
    """One suite clip's camera stage under one variant: seconds (whole and per phase), errors
    against the ground truth, points and registration."""
    from geot2v.camera.colmap import ColmapCameras
    from geot2v.clip import FairFormat
    from geot2v.groundtruth import GroundTruth
    from geot2v.io.atomic import safe_join
    from geot2v.io.video import load_fair

    suite, row, name, size, settings, work = job
    gt = GroundTruth.load(Path(suite) / row["gt_path"])
    size = size or row["size"]
    frames = load_fair(Path(suite) / row["video_path"], FairFormat(size=size)).frames
    out = safe_join(work, f"{name}/{row['clip_id']}")  # a manifest's id never leaves ``work``
    t0 = time.perf_counter()
    cams = ColmapCameras(**settings).estimate(frames, str(out))
    dt = time.perf_counter() - t0
    K = cams.K.copy()
    K[:, :2] *= row["size"] / size
    return {
        "kind": "variant",
        "variant": name,
        "family": row["family"],
        "clip": row["clip_id"],
        "read_size": size,
        "time_s": dt,
        "timings": dict(cams.provenance.get("timings") or {}),
        "n_points": int(len(cams.points)) if cams.points is not None else 0,
        "frac_registered": float(cams.registered.mean()),
        "confidence": cams.evidence.get("camera_confidence", 0.0),
        "error": cams.provenance.get("error"),
    } | camera_errors(K, cams.T_w2c, cams.registered, gt.K, gt.T_w2c)


#: the camera stage's phases a variant's table shows (``ColmapCameras``' recorded timings)
PHASES = ("extraction_s", "matching_s", "mapping_s", "bundle_adjustment_s")


def variant_table(rows: list[dict], names: list[str]) -> str:
    """Per variant and family: medians (worst clip) of the stage's time, its phases, the errors and
    the model's points."""

    def med(v, worst=False):
        v = [x for x in v if x is not None and np.isfinite(x)]
        if not v:
            return "-"
        m = f"{np.median(v):.2f}"
        return f"{m} ({max(v):.2f})" if worst else m

    head = (
        "| variant | family | n | camera stage s | " + " / ".join(p[:-2] for p in PHASES) + " s "
        "| rel. rotation ° | centre % of path | focal % | points |"
    )
    lines = [head, "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name in names:
        for fam in sorted({r["family"] for r in rows}):
            rs = [r for r in rows if r["variant"] == name and r["family"] == fam]
            if not rs:
                continue
            phases = " / ".join(med([r["timings"].get(p) for r in rs]) for p in PHASES)
            lines.append(
                f"| {name} | {fam} | {len(rs)} | {med([r['time_s'] for r in rs])} | {phases} "
                f"| {med([r['rel_rot_err_deg'] for r in rs], True)} "
                f"| {med([r['centre_err_pct'] for r in rs], True)} "
                f"| {med([r['focal_err_pct'] for r in rs])} | {med([r['n_points'] for r in rs])} |"
            )
    return "\n".join(lines)


def summarise(rows) -> dict:
    s = {}
    proc = [r for r in rows if r["kind"] == "procedural"]
    if proc:
        act = [r for r in proc if r["gate_moving_active"]]
        good = [r for r in act if r["frac_registered"] >= 0.95]
        s["procedural"] = {
            "clips": len(proc),
            "active": len(act),
            "clips_with_ge95pct_registered": f"{len(good)}/{len(act)}",
            "median_centre_err_pct": float(np.nanmedian([r["centre_err_pct"] for r in proc])),
            "clips_centre_err_le_1pct": f"{sum(r['centre_err_pct'] <= 1 for r in good)}/{len(act)}",
            "median_rel_rot_err_deg": float(np.nanmedian([r["rel_rot_err_deg"] for r in proc])),
            "median_epe_farneback": float(np.median([r["epe_farneback"] for r in proc])),
            "median_epe_dis": float(np.median([r["epe_dis"] for r in proc])),
            "moving_gated_active": f"{len(act)}/{len(proc)}",
            "frozen_gated_active": f"{sum(r['gate_frozen_active'] for r in proc)}/{len(proc)}",
            "median_time_s": float(np.median([r["time_s"] for r in proc])),
        }
    real = [r for r in rows if r["kind"] == "real"]
    if real:
        s["real"] = {
            "clips": len(real),
            "rel_rot_le_2deg": f"{sum(r['rel_rot_err_deg'] <= 2 for r in real)}/{len(real)}",
            "ge90pct_posed": f"{sum(r['frac_posed'] >= 0.9 for r in real)}/{len(real)}",
        }
    gen = [r for r in rows if r["kind"] == "generated"]
    if gen:
        s["generated"] = {
            "clips": len(gen),
            "ge95pct_posed": f"{sum(r['frac_posed'] >= 0.95 for r in gen)}/{len(gen)}",
            "ge95pct_registered": f"{sum(r['frac_registered'] >= 0.95 for r in gen)}/{len(gen)}",
            "repeatable": f"{sum(r['repeatable'] for r in gen)}/{len(gen)}",
            "median_time_s": float(np.median([r["time_s"] for r in gen])),
        }
    return s


def main(argv=None):
    from controlbench.scenes import PATH_FAMILIES, SCENE_KINDS
    from geot2v.io.atomic import write_json

    ap = argparse.ArgumentParser()
    ap.add_argument("--procedural", action="store_true")
    ap.add_argument("--speeds", default="slow,fast")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--real", default=None)
    ap.add_argument("--generated", default=None)
    ap.add_argument("--suite", type=Path, default=None, help="a built suite (variant mode)")
    ap.add_argument(
        "--variant",
        action="append",
        default=[],
        help="NAME=JSON: camera settings (and read_size) to run on every posed clip of --suite",
    )
    ap.add_argument("--family", action="append", default=None, help="--suite families")
    ap.add_argument("--only", action="append", default=[], help="--suite clip ids containing this")
    ap.add_argument("--work", default="/tmp/bench_cam")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", required=True)
    a = ap.parse_args(argv)
    if a.suite is not None:
        return run_suite(a)
    rows = []
    with ProcessPoolExecutor(a.workers) as ex:
        futs = []
        if a.procedural:
            for sc in SCENE_KINDS:
                for fam in PATH_FAMILIES:
                    for sp in a.speeds.split(","):
                        futs.append(ex.submit(run_procedural, (sc, fam, sp, a.size)))
        if a.real:
            from controlbench.sources import shared_sources

            for s in shared_sources(a.real):
                if s.poses:
                    futs.append(
                        ex.submit(
                            run_real,
                            {"name": s.name, "path": s.path, "poses": s.poses, "order": s.order},
                        )
                    )
        if a.generated:
            from geot2v.io.video import ANIM_EXT, VIDEO_EXT

            for p in sorted(Path(a.generated).glob("*/*")):
                if p.suffix.lower() in VIDEO_EXT | ANIM_EXT:
                    futs.append(ex.submit(run_generated, str(p)))
        # the JSON is rewritten after every clip: a killed run keeps what finished
        for f in as_completed(futs):
            try:
                rows.append(f.result())
            except Exception as e:
                rows.append({"kind": "error", "error": f"{type(e).__name__}: {e}"})
            summary = summarise([r for r in rows if r["kind"] != "error"])
            write_json(
                a.json,
                {
                    "rows": rows,
                    "summary": summary,
                    "cpu_count": os.cpu_count(),
                    "num_threads_per_colmap": 1,
                    "complete": len(rows) == len(futs),
                },
            )
    print(json.dumps(summary, indent=1))
    for r in rows:
        if r["kind"] == "procedural":
            print(
                f"{r['scene']:18s} {r['path']:7s} {r['speed']:4s} reg {r['frac_registered']:.2f} "
                f"centre {r['centre_err_pct']:.3f}% rot {r['rel_rot_err_deg']:.3f} "
                f"focal {r['focal_err_pct']:.2f}% "
                f"EPE fb {r['epe_farneback']:.3f} dis {r['epe_dis']:.3f} "
                f"conf {r['confidence']:.2f} {r['time_s']:.0f}s"
            )
        elif r["kind"] in ("real", "generated"):
            print(
                f"{r['kind']:10s} {r['name']:40s} reg {r['frac_registered']:.2f} "
                f"posed {r['frac_posed']:.2f} "
                + (
                    f"rot {r.get('rel_rot_err_deg', float('nan')):.2f} "
                    if r["kind"] == "real"
                    else f"repeat {r.get('repeatable')} "
                )
                + f"conf {r['confidence']:.2f} {r['time_s']:.0f}s {r.get('error') or ''}"
            )


def run_suite(a) -> int:
    """The variant mode: every variant on every posed clip of ``a.suite``, the variants of one clip
    submitted together; the JSON rewritten after every run."""
    from geot2v.io.atomic import write_json

    try:
        variants = [parse_variant(v) for v in a.variant or ["in_use={}"]]
    except ValueError as e:
        raise SystemExit(str(e)) from None
    names = [v[0] for v in variants]
    if len(set(names)) != len(names):
        raise SystemExit(f"--variant names repeat: {names}")
    clips = suite_clips(a.suite, tuple(a.family or ("public_real", "procedural_static")), a.only)
    if not clips:
        raise SystemExit(f"{a.suite}: no clip of these families has ground-truth cameras")
    jobs = [(str(a.suite), r, *v, a.work) for r in clips for v in variants]
    rows = []
    with ProcessPoolExecutor(a.workers) as ex:
        futs = {ex.submit(run_variant, j): j for j in jobs}
        for f in as_completed(futs):
            try:
                rows.append(f.result())
            except Exception as e:
                _, r, name, *_ = futs[f]
                rows.append(
                    {
                        "kind": "error",
                        "variant": name,
                        "clip": r["clip_id"],
                        "error": f"{type(e).__name__}: {e}",
                    }
                )
            write_json(
                a.json,
                {
                    "suite": str(a.suite),
                    "variants": {n: {"read_size": s, "settings": c} for n, s, c in variants},
                    "rows": rows,
                    "cpu_count": os.cpu_count(),
                    "workers": a.workers,
                    "complete": len(rows) == len(jobs),
                },
            )
    ok = [r for r in rows if r["kind"] == "variant"]
    print(variant_table(ok, names))
    for r in rows:
        if r["kind"] == "error":
            print(f"{r['variant']} {r['clip']}: {r['error']}")
    return 0 if len(ok) == len(rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
