"""Compile ``RUN/clips/*/profile.json`` into ``RUN/panel.parquet``: one row per clip with every
profile field, the manifest columns, status and provenance. Everything else renders from it."""

from __future__ import annotations

import json
import math
from pathlib import Path

from geot2v.config import stage_versions_label
from geot2v.errors import InputError
from geot2v.io.atomic import atomic_path, read_json, safe_join
from geot2v.metrics.discipline import FLAG as DISCIPLINE_FLAG

SCALARS = ("flow", "turn", "e_fit", "e_med", "cemr", "sf_gap", "e_deform", "psnr_med", "psnr_fit", "ssim_med",
           "ssim_fit", "path_per_step", "jitter", "hfov_range", "camera_confidence", "e_mean", "e_image_median",
           "e_image_mean", "e_image_sharp", "flow_med_residual")


def _f(x):
    """A number of a profile as a float; anything else, and a non-finite value, NaN (never aggregated)."""
    try:
        x = float(x)
    except (TypeError, ValueError):
        return float("nan")
    return x if math.isfinite(x) else float("nan")


def scale_label(preset_config: dict) -> str:
    """The scale a profile ran at, from its recorded preset: fair-format frames, size and fps (or the
    native format's), and the fit's iterations (``""`` when the profile recorded no preset).

    >>> scale_label({"fmt": {"n_frames": 49, "size": 256, "fps": 8.0}, "train": {"iterations": 10000}})
    '49 frames, 256 px, 8 fps, 10000 iterations'
    >>> scale_label({"fmt": {"temporal": "native", "spatial": "aspect", "size": 64}, "train": {"iterations": 240}})
    'native frames and fps, 64 px shorter side, 240 iterations'
    """
    fmt, train = preset_config.get("fmt") or {}, preset_config.get("train") or {}
    if not fmt:
        return ""
    fps = f"{float(fmt['fps']):g}" if isinstance(fmt.get("fps"), (int, float)) else "?"
    n, size, spatial = fmt.get("n_frames", "?"), fmt.get("size", "?"), fmt.get("spatial", "crop")
    if fmt.get("temporal") != "native" and spatial == "crop":  # the fair format
        return f"{n} frames, {size} px, {fps} fps, {train.get('iterations', '?')} iterations"
    frames = "native frames and fps" if fmt.get("temporal") == "native" else f"{n} frames, {fps} fps"
    pixels = {"native": "native size", "aspect": f"{size} px shorter side"}.get(spatial, f"{size} px")
    return f"{frames}, {pixels}, {train.get('iterations', '?')} iterations"


def profile_row(prof: dict, manifest_row: dict) -> dict:
    """One panel-table row: the manifest row's columns and a profile's metrics, gate, status and provenance."""
    m = prof.get("metrics", {}) or {}
    st = prof.get("status", {}) or {}
    gate = prof.get("gate") or {}
    cams = prof.get("cameras") or {}
    pv = prof.get("provenance", {}) or {}
    pf = prof.get("prompt_family") or {}
    row = {k: str(v) for k, v in manifest_row.items() if k not in ("path", "gt_path")}
    row["path"] = str(manifest_row.get("path", ""))
    for k in SCALARS:
        row[k] = _f(m.get(k))
    for k, v in m.items():
        if k.startswith(("e_fit_", "e_med_", "e_mean_", "cemr_")):  # every distance; CEMR by further flow backends
            row[k] = _f(v)
    for k, v in (prof.get("video_evidence") or {}).items():  # context descriptors, ev_<name>
        row[f"ev_{k}"] = _f(v)
    row["distance"] = str(m.get("distance", ""))
    row["ok"] = bool(st.get("ok"))
    row["failed_stage"] = str(st.get("failed_stage") or "")
    # not finished yet rather than failed: never run, stopped after a stage (--until), or a worker that
    # died or timed out (a resumed run redoes all three)
    row["pending"] = not row["ok"] and bool(st.get("stopped_after") or st.get("retry")
                                             or st.get("failed_stage") == "not_run")
    row["reason"] = str(st.get("reason") or "")
    row["flags"] = ",".join(st.get("flags", []))
    from geot2v.stages import INPUT_FLAGS

    for flag in INPUT_FLAGS + (DISCIPLINE_FLAG,):  # what the fair format did, the discipline warning: columns
        row[flag] = flag in st.get("flags", [])
    # a clip the gate never saw (not run yet, stopped before the trajectory stage, failed earlier) is
    # neither active nor under-acquired: the tables count it as not gated
    row["gated"] = bool(prof.get("gate"))
    row["active"] = bool(gate.get("active", False))
    row["gate_reasons"] = "; ".join(gate.get("reasons", []))
    row["frac_registered"] = _f(cams.get("frac_registered"))
    row["frac_posed"] = _f(cams.get("frac_posed"))
    row["reprojection_error"] = _f((cams.get("evidence") or {}).get("reprojection_error"))
    row["n_points"] = _f(cams.get("n_points"))
    row["camera_ok"] = bool(row["frac_posed"] > 0 and row["n_points"] > 0)  # the backend made a model (NaN: no)
    row["prompt_family"] = str(pf.get("family", ""))
    row["family_compliant"] = "" if pf.get("compliant") is None else str(bool(pf.get("compliant")))
    row["trans"] = _f(pf.get("translation"))
    row["rot"] = _f(pf.get("rotation"))
    row["preset"] = str(pv.get("preset", ""))
    row["config_hash"] = str(pv.get("config_hash", ""))
    # the gate's flow threshold of the preset that ran (tables and expectations read it from here)
    row["flow_threshold"] = _f(((pv.get("preset_config") or {}).get("gate") or {}).get("flow_threshold"))
    row["scale"] = scale_label(pv.get("preset_config") or {})
    row["camera_backend"] = str((pv.get("backends") or {}).get("camera", ""))
    row["flow_backend"] = str((pv.get("backends") or {}).get("flow", ""))
    row["rasterizer"] = str((pv.get("backends") or {}).get("rasterizer", ""))
    row["weights"] = json.dumps(pv.get("weights", {}), sort_keys=True)
    row["git"] = str(pv.get("git", ""))
    # which code made the numbers: a validation vouches only for panels of the same stage versions
    row["stage_versions"] = stage_versions_label(pv.get("stage_versions") or {})
    row["time_total_s"] = _f((prof.get("timings") or {}).get("total_s"))
    return row


def collect(run) -> tuple[Path, int]:
    """Compile ``RUN/clips/*/profile.json`` into ``RUN/panel.parquet`` (and each protocol's
    ``RUN/protocols/<name>/`` likewise); returns the panel table's path and row count."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    run = Path(run)
    rows_path = run / "manifest_rows.json"
    if not rows_path.exists():
        raise InputError(run, "not a panel run directory (no manifest_rows.json)")
    manifest_rows = read_json(rows_path)
    out = []
    for r in sorted(manifest_rows, key=lambda r: r["clip_id"]):
        p = safe_join(run / "clips", r["clip_id"]) / "profile.json"
        prof = {"status": {"ok": False, "failed_stage": "not_run", "reason": "no profile yet (run interrupted?)"}}
        if p.exists():
            try:
                prof = read_json(p, finite=True)
            except InputError as e:  # one unreadable record is that clip's row, never a stopped collection
                prof = {"status": {"ok": False, "failed_stage": "collect", "reason": str(e)}}
        out.append(profile_row(prof, r))
    # one column per key any row has (pyarrow would take the first row's keys only): a clip not run yet
    # has no e_fit_<distance> or cemr_<backend>, and reads NaN there
    keys = list(dict.fromkeys(k for row in out for k in row))
    table = pa.Table.from_pylist([{k: row.get(k, float("nan")) for k in keys} for row in out])
    dst = run / "panel.parquet"
    with atomic_path(dst, suffix=".parquet") as tmp:
        pq.write_table(table, tmp)
    for proto in sorted((run / "protocols").glob("*/manifest_rows.json")):  # each protocol check's own table
        collect(proto.parent)
    return dst, len(out)
