"""Compile ``RUN/clips/*/profile.json`` into ``RUN/panel.parquet``: one row per clip with every
profile field, the manifest columns, status and provenance. Everything else renders from it."""

from __future__ import annotations

import json
import math
from pathlib import Path

from geot2v.config import stage_versions_label
from geot2v.errors import InputError
from geot2v.io.atomic import atomic_path, read_json, safe_join
from geot2v.io.profiles import read_profile
from geot2v.metrics.discipline import FLAG as DISCIPLINE_FLAG
from geot2v.records import INPUT_FLAGS, ClipProfile, Provenance, Status

SCALARS = (
    "flow",
    "turn",
    "e_fit",
    "e_med",
    "cemr",
    "sf_gap",
    "e_deform",
    "psnr_med",
    "psnr_fit",
    "ssim_med",
    "ssim_fit",
    "path_per_step",
    "jitter",
    "hfov_range",
    "camera_confidence",
    "e_mean",
    "e_image_median",
    "e_image_mean",
    "e_image_sharp",
    "flow_med_residual",
)


def _f(x):
    """A number of a profile as a float; anything else, and a non-finite value, NaN (never
    aggregated)."""
    try:
        x = float(x)
    except (TypeError, ValueError):
        return float("nan")
    return x if math.isfinite(x) else float("nan")


def scale_label(preset_config: dict) -> str:
    """The scale a profile ran at, from its recorded preset: fair-format frames, size and fps (or
    the native format's), and the fit's iterations (``""`` when the profile recorded no preset).

    >>> scale_label({"fmt": {"n_frames": 49, "size": 256, "fps": 8.0},
    ...              "train": {"iterations": 10000}})
    '49 frames, 256 px, 8 fps, 10000 iterations'
    >>> scale_label({"fmt": {"temporal": "native", "spatial": "aspect", "size": 64},
    ...              "train": {"iterations": 240}})
    'native frames and fps, 64 px shorter side, 240 iterations'
    """
    if not preset_config.get("fmt"):
        return ""
    fmt = {**_FMT_UNSTATED, **preset_config["fmt"]}
    iterations = {"iterations": "?", **(preset_config.get("train") or {})}["iterations"]
    n, size, spatial, temporal = fmt["n_frames"], fmt["size"], fmt["spatial"], fmt["temporal"]
    fps = f"{float(fmt['fps']):g}" if isinstance(fmt["fps"], (int, float)) else "?"
    if temporal != "native" and spatial == "crop":  # the fair format
        return f"{n} frames, {size} px, {fps} fps, {iterations} iterations"
    frames = "native frames and fps" if temporal == "native" else f"{n} frames, {fps} fps"
    pixels = (
        "native size"
        if spatial == "native"
        else f"{size} px shorter side"
        if spatial == "aspect"
        else f"{size} px"
    )
    return f"{frames}, {pixels}, {iterations} iterations"


#: what a recorded fair format that leaves a field out is read as
_FMT_UNSTATED = {"n_frames": "?", "size": "?", "fps": None, "spatial": "crop", "temporal": "fixed"}


def _num(section: dict | None, key: str) -> float:
    """A number of a profile's section (``_f``: NaN where the section or the key is absent)."""
    return _f((section or {}).get(key))


def profile_row(
    prof: ClipProfile | None, manifest_row: dict, missing: Status | None = None
) -> dict:
    """One panel-table row: the manifest row's columns and a profile's metrics, gate, status and
    provenance; ``prof`` None (never run, or unreadable) with ``missing``, the status that says
    why."""
    st = prof.status if prof is not None else missing
    m = prof.metrics if prof is not None else {}
    gate = prof.gate if prof is not None else None
    cams = prof.cameras if prof is not None else None
    pf, ev = (
        (getattr(prof, k) if prof is not None else None) or {}
        for k in ("prompt_family", "video_evidence")
    )
    pv = prof.provenance if prof is not None else None
    row = {k: str(v) for k, v in manifest_row.items() if k not in ("path", "gt_path")}
    row["path"] = str(manifest_row["path"])
    for k in SCALARS:
        row[k] = _num(m, k)
    for k, v in m.items():
        # every distance; CEMR by further flow backends
        if k.startswith(("e_fit_", "e_med_", "e_mean_", "cemr_")):
            row[k] = _f(v)
    for k, v in ev.items():  # context descriptors, ev_<name>
        row[f"ev_{k}"] = _f(v)
    row["distance"] = str(m.get("distance", ""))
    row["ok"] = st.ok
    row["failed_stage"] = str(st.failed_stage or "")
    # not finished yet rather than failed: never run, stopped after a stage (--until), or a worker
    # that died or timed out (a resumed run redoes all three)
    row["pending"] = not st.ok and bool(
        st.stopped_after or st.retry or st.failed_stage == "not_run"
    )
    row["reason"] = str(st.reason or "")
    row["flags"] = ",".join(st.flags)
    # what the fair format did, the discipline warning: columns
    for flag in INPUT_FLAGS + (DISCIPLINE_FLAG,):
        row[flag] = flag in st.flags
    # a clip the gate never saw (not run yet, stopped before the trajectory stage, failed earlier)
    # is neither active nor under-acquired: the tables count it as not gated
    row["gated"] = gate is not None
    row["active"] = gate is not None and gate.active
    row["gate_reasons"] = "; ".join(gate.reasons) if gate is not None else ""
    row["frac_registered"], row["frac_posed"], row["n_points"] = (
        _f(getattr(cams, k)) if cams is not None else math.nan
        for k in ("frac_registered", "frac_posed", "n_points")
    )
    row["reprojection_error"] = _num(
        cams.evidence if cams is not None else None, "reprojection_error"
    )
    # the backend made a model (NaN: no)
    row["camera_ok"] = bool(row["frac_posed"] > 0 and row["n_points"] > 0)
    row["prompt_family"] = str(pf["family"]) if pf else ""
    row["family_compliant"] = (
        "" if not pf or pf["compliant"] is None else str(bool(pf["compliant"]))
    )
    row["trans"], row["rot"] = _num(pf, "translation"), _num(pf, "rotation")
    row |= _provenance_columns(pv)
    row["time_total_s"] = _num(prof.timings if prof is not None else None, "total_s")
    return row


def _provenance_columns(pv: Provenance | None) -> dict:
    """Which preset, settings, backends, weights and code made a row's numbers ("" / NaN without a
    profile)."""
    if pv is None:
        return {
            "preset": "",
            "config_hash": "",
            "flow_threshold": float("nan"),
            "scale": "",
            "camera_backend": "",
            "flow_backend": "",
            "rasterizer": "",
            "weights": "{}",
            "git": "",
            "stage_versions": "",
        }
    return {
        "preset": pv.preset,
        "config_hash": pv.config_hash,
        # the gate's flow threshold of the preset that ran (tables and expectations read it from
        # here)
        "flow_threshold": _num(pv.preset_config["gate"], "flow_threshold"),
        "scale": scale_label(pv.preset_config),
        "camera_backend": str(pv.backends.get("camera", "")),
        "flow_backend": str(pv.backends.get("flow", "")),
        "rasterizer": str(pv.backends.get("rasterizer", "")),
        "weights": json.dumps(pv.weights, sort_keys=True),
        "git": pv.git,
        # which code made the numbers: a validation vouches only for panels of the same stage
        # versions
        "stage_versions": stage_versions_label(pv.stage_versions or {}),
    }


def collect(run) -> tuple[Path, int]:
    """Compile ``RUN/clips/*/profile.json`` into ``RUN/panel.parquet`` (and each protocol's
    ``RUN/protocols/<name>/`` likewise); returns the panel table's path and row count."""
    import pyarrow as pa  # heavy
    import pyarrow.parquet as pq  # heavy

    run = Path(run)
    rows_path = run / "manifest_rows.json"
    if not rows_path.exists():
        raise InputError(run, "not a panel run directory (no manifest_rows.json)")
    manifest_rows = read_json(rows_path)
    out = []
    for r in sorted(manifest_rows, key=lambda r: r["clip_id"]):
        p = safe_join(run / "clips", r["clip_id"]) / "profile.json"
        prof, missing = (
            None,
            Status(failed_stage="not_run", reason="no profile yet (run interrupted?)"),
        )
        if p.exists():
            try:
                prof = read_profile(p)
            # one unreadable record is that clip's row, never a stopped collection
            except InputError as e:
                missing = Status(failed_stage="collect", reason=str(e))
        out.append(profile_row(prof, r, missing))
    # one column per key any row has (pyarrow would take the first row's keys only): a clip not run
    # yet has no e_fit_<distance> or cemr_<backend>, and reads NaN there
    keys = list(dict.fromkeys(k for row in out for k in row))
    table = pa.Table.from_pylist([{k: row.get(k, float("nan")) for k in keys} for row in out])
    dst = run / "panel.parquet"
    with atomic_path(dst, suffix=".parquet") as tmp:
        pq.write_table(table, tmp)
    # each protocol check's own table
    for proto in sorted((run / "protocols").glob("*/manifest_rows.json")):
        collect(proto.parent)
    return dst, len(out)
