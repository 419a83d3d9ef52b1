"""``geot2v report RUN --out REPORT``: markdown, self-contained HTML, PNG figures and one CSV
per table, all rendered from ``RUN/panel.parquet`` (compile, then render).

The report's first lines state the preset, backends and weight hashes, and whether a passing
metric-semantics validation (``controlbench validate``) vouches for that preset and backend set.
Without one, the first line says the report is NOT VALIDATED.
"""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass
from html import escape as _html_escape
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from geot2v.errors import InputError, NotValidated
from geot2v.figures import (
    metric_by_group,
    pyplot,
    save_figure,
    scatter_by_group,
    trajectory_composite,
    trajectory_figure,
)
from geot2v.io.atomic import (
    atomic_path,
    read_json,
    read_npz,
    read_parquet_table,
    safe_join,
    write_bytes,
)
from geot2v.io.geco import merge_geco, read_geco_csv
from geot2v.io.images import grid, heat, label, stack, write_image
from geot2v.io.profiles import read_profile
from geot2v.metrics import METRICS
from geot2v.metrics.discipline import FLAG as DISCIPLINE_FLAG
from geot2v.records import Trajectory
from geot2v.report import aggregate as A
from geot2v.report import protocols as P
from geot2v.report import sanity
from geot2v.report import validation as V
from geot2v.report.strata import assign_strata, table_strata

_LABELS = {
    "under_acq_pct": ("Under-acq. (%)", "lower"),
    "active_n": ("Active n", "none"),
    "n": ("n", "none"),
    "gated_n": ("n with a gate decision", "none"),
    "clips": ("Clips", "none"),
    "traj_comp_pct": ("Traj. comp. (%)", "higher"),
    "active_pct": ("Active (%)", "higher"),
    "low_motion_pct": ("Low motion (%)", "lower"),
    "med_trans": ("Med. trans.", "none"),
    "med_rot": ("Med. rot.", "none"),
    "frac_posed": ("Posed frac. (registered or filled)", "higher"),
    "frac_registered": ("Registered frac.", "higher"),
    "camera_untrusted_pct": ("Cam. untrusted (%)", "lower"),
    "pose_ok_pct": ("Pose ok (%)", "higher"),
    "registered_all_pct": ("All frames registered (%)", "higher"),
    "metrics_ok_pct": ("Metrics ok (%)", "higher"),
    "seeds": ("Seeds", "none"),
    "models": ("Models", "none"),
    "prompts": ("Prompts", "none"),
    # context: panel-relative ranks, no direction
    "evidence_motion": ("Motion evidence (rank)", "none"),
    "evidence_texture": ("Texture (rank)", "none"),
    "evidence_richness": ("Richness (rank)", "none"),
    "evidence_stability": ("Stability (rank)", "none"),
}


#: the report's per-clip figures are drawn for at most this many models, its galleries for this many
#: prompts
MAX_CLIP_FIGURE_MODELS, MAX_GALLERY_PROMPTS = 12, 6

TITLES = {
    "table1_active_profile": "Table 1 — active-only profile by model",
    "tableA3_full_set": "Table A3 — full-set profile by model (no gate)",
    "tableA2_categories": "Table A2 — prompt categories and speeds",
    "tableA12_relationships": "Table A12 — metric relationships and GeCo quartiles",
    "tableA15_failures": "Table A15 — non-exclusive failure breakdown",
    "tableA8_prompt_families": "Table A8 — prompt-family trajectory compliance",
    "tableA7_generation_coverage": "Table A7 — generation seeds and camera coverage",
    "rank_stability_seeds": "Rank stability across seeds",
    "tableA4_controlbench": "Table A4 — ControlBench families",
    "completion": "Completion",
    "sanity_strata": "Diagnostic strata",
    "sanity_static_baselines": "Static baselines against MedianGS (A11, Fig. A4)",
    "sanity_tableA13_flow_backends": "Table A13 — CEMR by further flow backends",
}


#: the table a figure stands beside (by the figure file's stem); every other figure is under
#: "Figures"
FIGURE_HOME = {
    "fig_e_med_by_model": "table1_active_profile",
    "fig_cemr_by_model": "table1_active_profile",
    "fig_sf_gap_by_model": "table1_active_profile",
    "fig_e_deform_by_model": "table1_active_profile",
    "fig_flow_by_model": "tableA3_full_set",
    "fig_turn_by_model": "tableA3_full_set",
    "fig_geco_vs_reconstruction": "tableA12_relationships",
    "fig_gap_vs_deformation": "tableA15_failures",
    "fig_cemr_flow_backends": "sanity_tableA13_flow_backends",
    "fig_static_baselines": "sanity_static_baselines",
    "fig_easy_vs_hard": "tableA3_full_set",
    "fig_controlbench_families": "tableA4_controlbench",
    "fig_trajectories": "tableA8_prompt_families",
}


def figures_beside(tables, figs: list[Path]) -> tuple[dict[str, list[Path]], list[Path]]:
    """The figures placed beside the report's tables (``FIGURE_HOME``; a table the report does not
    have leaves its figures with the rest) and the rest, each in the given order.

    >>> beside, rest = figures_beside(["table1_active_profile"], [Path("fig_cemr_by_model.png"),
    ...                               Path("fig_flow_by_model.png"), Path("gallery_x.jpg")])
    >>> {k: [p.name for p in v] for k, v in beside.items()}
    {'table1_active_profile': ['fig_cemr_by_model.png']}
    >>> [p.name for p in rest]
    ['fig_flow_by_model.png', 'gallery_x.jpg']
    """
    beside: dict[str, list[Path]] = {}
    rest = []
    for p in figs:
        home = FIGURE_HOME.get(p.stem)
        if home in tables:
            beside.setdefault(home, []).append(p)
        else:
            rest.append(p)
    return beside, rest


def table_title(name: str) -> str:
    """A table's heading: its paper name and what it holds (the file keeps ``name``).

    >>> table_title("table1_active_profile"), table_title("protocol_heldout_pairs")
    ('Table 1 — active-only profile by model', 'Protocol heldout pairs')
    """
    return TITLES.get(name) or name.replace("_", " ").capitalize()


def _shown(t: pd.DataFrame) -> pd.DataFrame:
    """The columns a page shows: a CI bound column with no finite value (one clip a model) folded
    away."""
    empty = [
        c
        for c in t.columns
        if c.endswith(("_ci_lo", "_ci_hi"))
        and not np.isfinite(pd.to_numeric(t[c], errors="coerce")).any()
    ]
    return t.drop(columns=empty)


def _header(col: str) -> str:
    base = col.replace("_ci_lo", "").replace("_ci_hi", "")
    if base in METRICS:
        m = METRICS[base]
        suffix = " CI lo" if col.endswith("_ci_lo") else " CI hi" if col.endswith("_ci_hi") else ""
        return f"{m.label}{suffix} {m.arrow}".strip()
    if col in _LABELS:
        lab, d = _LABELS[col]
        return f"{lab} {'↑' if d == 'higher' else '↓' if d == 'lower' else ''}".strip()
    return col


def _fmt(v) -> str:
    if isinstance(v, (float, np.floating)):
        if not np.isfinite(v):
            return "–"
        return f"{v:.3f}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def to_markdown(t: pd.DataFrame) -> str:
    """A table as Markdown, headers with their metric's arrow."""
    if t.empty:
        return "_(no rows)_"
    t = _shown(t)
    cols = list(t.columns)
    out = [
        "| " + " | ".join(_header(c) for c in cols) + " |",
        "|" + "|".join("---" for _ in cols) + "|",
    ]
    for _, r in t.iterrows():
        out.append("| " + " | ".join(_fmt(r[c]) for c in cols) + " |")
    return "\n".join(out)


def to_html(t: pd.DataFrame) -> str:
    """A table as HTML, headers with their metric's arrow."""
    if t.empty:
        return "<p><em>(no rows)</em></p>"
    t = _shown(t)
    h = (
        "<table><thead><tr>"
        + "".join(f"<th>{_header(c)}</th>" for c in t.columns)
        + "</tr></thead><tbody>"
    )
    for _, r in t.iterrows():
        h += "<tr>" + "".join(f"<td>{_fmt(r[c])}</td>" for c in t.columns) + "</tr>"
    return h + "</tbody></table>"


def validation_status(df: pd.DataFrame, validation=None, registry_dirs=None) -> Vouching:
    """Which validation vouches for the panel: the one given (read and checked: a malformed file is
    an :class:`InputError`), else the committed one of the registry that does
    (:func:`V.find_vouching`). A validation vouches only when it passed, powered, with the panel's
    preset, backends, config hash and stage versions; otherwise the result says why in one line."""
    if validation:
        v = V.read_validation(validation)
        ok, why = V.vouches(v, df)
        if ok:
            return Vouching(
                True,
                f"Metric semantics validated by {V.describe(validation, v)}",
                Path(validation),
                v,
            )
        return Vouching(
            False,
            f"NOT VALIDATED: {V.describe(validation, v)} cannot vouch: {why}",
            Path(validation),
            v,
        )
    path, v, why = V.find_vouching(df, registry_dirs)
    if v is not None:
        return Vouching(True, f"Metric semantics validated by {V.describe(path, v)}", path, v)
    return Vouching(False, f"NOT VALIDATED: {why}")


@dataclass(frozen=True)
class Vouching:
    """Whether a validation vouches for a report's panel, the line that says so, and which one."""

    validated: bool
    line: str
    path: Path | None = None
    record: V.ValidationRecord | None = None


def _refusal(df: pd.DataFrame, vouching: Vouching) -> str:
    """The one line of a refused report: why nothing vouches, and what validates this preset."""
    presets = sorted(set(df["preset"].astype(str)) - {""})
    preset = presets[0] if len(presets) == 1 else "PRESET"
    plan = V.plan_for(preset)
    how = (
        f"validate preset {preset} with `{plan.command}` "
        f"(suite {plan.spec}: {plan.measured}), then pass "
        f"--validation validate/validation.json"
        if plan
        else f"validate preset {preset}: controlbench validate SUITE --preset {preset} "
        "--out validate"
    )
    return f"{vouching.line.removeprefix('NOT VALIDATED: ')}; {how}"


def _figure_geco(df, path) -> bool:
    geco = pd.to_numeric(df.get("geco_fused", pd.Series(dtype=float)), errors="coerce")
    if geco.notna().sum() < 4:
        return False
    plt = pyplot()

    d = df[geco.notna()].copy()
    d["geco"] = geco[geco.notna()]
    d["stress"] = A.stress_rank(d)
    fig, axs = plt.subplots(1, 2, figsize=(9, 3.5))
    low = d["geco"] <= d["geco"].quantile(0.25)
    worst = d["stress"] >= d["stress"].quantile(0.75)
    axs[0].scatter(d["geco"], d["e_med"], s=8, c=np.where(low & worst, "c", "0.5"))
    axs[0].set_xlabel("GeCo fused")
    axs[0].set_ylabel("MedianGS error")
    axs[1].scatter(d["geco"].rank(pct=True), d["stress"], s=8, c=np.where(low & worst, "c", "0.5"))
    axs[1].set_xlabel("GeCo rank")
    axs[1].set_ylabel("combined reconstruction stress")
    fig.tight_layout()
    save_figure(fig, path)
    return True


def _figure_discipline(df: pd.DataFrame, path: Path) -> bool:
    """The compact diagnostics figure: static-vs-flexible gap against deformation energy over the
    active clips, the deformation-discipline thresholds as lines and the clips past both marked
    (with their ids)."""
    act = df[A.active(df)]
    x, y = (pd.to_numeric(act[c], errors="coerce") for c in ("e_deform", "sf_gap"))
    ok = x.notna() & y.notna()
    if ok.sum() < 3:
        return False
    t, flag = A.discipline_thresholds(df), A.discipline_flags(df)[act.index]
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.scatter(x[ok & ~flag], y[ok & ~flag], s=10, c="0.5", label="active clips")
    ax.scatter(
        x[ok & flag],
        y[ok & flag],
        s=18,
        c="tab:red",
        label=f"both past the {t['quantile']:.0%} quantile",
    )
    for cid, xi, yi in zip(act["clip_id"][flag], x[flag], y[flag]):
        ax.annotate(str(cid)[-24:], (xi, yi), fontsize=6)
    ax.axvline(t["e_deform"], c="tab:red", lw=0.6, ls="--")
    ax.axhline(t["sf_gap"], c="tab:red", lw=0.6, ls="--")
    ax.set_xlabel("deformation energy")
    ax.set_ylabel("static-vs-flexible gap")
    ax.set_title(f"deformation discipline (n = {int(ok.sum())} active clips)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
    return True


def discipline_warnings(df: pd.DataFrame, most: int = 20) -> list[str]:
    """One line per clip with the deformation-discipline warning (at most ``most``, the rest
    counted)."""
    d = A.sanity_clips(df)
    flag = A.discipline_flags(d)
    if not flag.any():
        return _fixed_discipline_line(d)
    t = A.discipline_thresholds(d)
    lines = [
        f"{int(flag.sum())} active clip(s) need time-varying "
        f"geometry as outliers: deformation energy >= "
        f"{t['e_deform']:.4g} and static-vs-flexible gap "
        f">= {t['sf_gap']:.4g} (the {t['quantile']:.0%} quantiles "
        "of the panel's active clips; Sec. 3.2's deformation-discipline warning)"
    ]
    for _, r in d[flag].sort_values("sf_gap", ascending=False).head(most).iterrows():
        lines.append(f"`{r['clip_id']}`: E_deform {r['e_deform']:.4g}, gap {r['sf_gap']:.4g}")
    if flag.sum() > most:
        lines.append(
            f"... and {int(flag.sum()) - most} more (tableA15_failures.csv, column discipline)"
        )
    return lines + _fixed_discipline_line(d)


def _fixed_discipline_line(d: pd.DataFrame) -> list[str]:
    """The clips whose own profiles raised the deformation-discipline flag (their preset's fixed
    thresholds)."""
    own = d[A.discipline_flagged(d)]
    if own.empty:
        return []
    ids = ", ".join(f"`{c}`" for c in own["clip_id"].head(20))
    return [
        f"{len(own)} clip(s) raised the profile flag `{DISCIPLINE_FLAG}` "
        f"against their preset's fixed thresholds "
        f"(geot2v.metrics.discipline): {ids}" + (" ..." if len(own) > 20 else "")
    ]


def _preview_rows(run: Path, r, title: str) -> list | None:
    """Three image rows of one clip from its ``previews.npz``: sampled frames (the first labelled
    ``title`` and each with its frame index), the MedianGS same-camera renders and the |difference|;
    None without previews."""
    z = _previews(safe_join(run / "clips", r["clip_id"]))
    if z is None:
        return None
    frames, med, idx = z["frames"], z["median"], z["index"]
    diff = np.abs(frames.astype(int) - med.astype(int)).mean(-1)
    return [
        [label(frames[k], f"{title} {i}") for k, i in enumerate(idx)],
        [label(med[k], "MedianGS") for k in range(len(idx))],
        [label(heat(diff[k], 64), "|diff|") for k in range(len(idx))],
    ]


def _figure_easy_hard(run: Path, df: pd.DataFrame, path: Path) -> bool:
    """The easy-versus-hard acquisition case (:func:`aggregate.easy_hard_cases`): each case's
    frames, MedianGS renders and |difference|, labelled with its motion and richness evidence and
    its error."""
    cases = A.easy_hard_cases(df)
    if any(c is None for c in cases):
        return False
    sc = A.evidence_scores(df[df["ok"].astype(bool)])
    blocks = []
    for name, i in zip(("easy", "hard"), cases):
        r = df.loc[i]
        three = _preview_rows(run, r, name)
        if three is None:
            return False
        blocks.append(
            label(
                grid(three),
                f"{name}: {r['clip_id']} - motion rank {sc.loc[i, 'evidence_motion']:.2f}, "
                f"richness rank {sc.loc[i, 'evidence_richness']:.2f}, E_med {r['e_med']:.3f}",
            )
        )
    write_image(path, stack(blocks), jpeg_quality=80)  # many tiles: the page embeds it too
    return True


def _figure_controlbench_families(run: Path, df: pd.DataFrame, path: Path) -> bool:
    """ControlBench's qualitative figure: per family, its median-error completed clip's frames,
    MedianGS renders and |difference|, with the family's diagnostics (flow, E_med, CEMR, gap) in the
    panel text."""
    cb = df[A.is_controlbench(df) & df["ok"].astype(bool)]
    blocks = []
    for fam, g in cb.groupby("model", sort=True):
        r, name = A.median_clip(g), str(fam).removeprefix("controlbench:")
        three = _preview_rows(run, r, name[:16])
        if three is not None:
            blocks.append(
                label(
                    grid(three),
                    f"{name} (median of {len(g)}): {r['clip_id']} - flow {r['flow']:.2f}, "
                    f"E_med {r['e_med']:.3f}, CEMR {r['cemr']:.2f}, gap {r['sf_gap']:.4f}",
                )
            )
    if not blocks:
        return False
    write_image(path, stack(blocks), jpeg_quality=80)  # many tiles: the page embeds it too
    return True


def _gallery(
    run: Path, df: pd.DataFrame, out: Path, max_rows: int = MAX_GALLERY_PROMPTS, max_clips: int = 4
) -> tuple[list[Path], list[str]]:
    """Per prompt (at most ``max_rows`` prompts): frames / MedianGS renders / |difference| for up to
    ``max_clips`` clips, from the clips' ``previews.npz``, as JPEG. Returns the figures and the clip
    ids that had no previews (the report names them)."""
    paths, missing = [], []
    ok = df[df["ok"].astype(bool)]
    key = "prompt_id" if "prompt_id" in ok else "clip_id"
    for pid, g in list(ok.groupby(key))[:max_rows]:
        rows = []
        for _, r in g.sort_values("clip_id").head(max_clips).iterrows():
            three = _preview_rows(run, r, f"{r.get('model', '')}"[:14])
            if three is None:
                missing.append(str(r["clip_id"]))
            rows += three or []
        if rows:
            p = out / f"gallery_{str(pid).replace('/', '_')[:40]}.jpg"
            write_image(p, grid(rows))
            paths.append(p)
    return paths, missing


def _versions_line(done: pd.DataFrame) -> str:
    """Which code and settings the finished clips came from: a resumed panel can mix code versions,
    and a mix of config hashes means its numbers are not one preset's (said first, in capitals)."""

    def counts(col, short):
        if col not in done:
            return "?"
        c = done[col].astype(str).map(short).value_counts()
        return ", ".join(f"{k} ({v})" for k, v in sorted(c.items()))

    def commit(h):  # 12 hex digits, keeping the mark of uncommitted changes
        return h.removesuffix("-dirty")[:12] + ("-dirty" if h.endswith("-dirty") else "")

    hashes = set(done["config_hash"].astype(str)) if "config_hash" in done else set()
    mixed = "MIXED SETTINGS: " if len(hashes) > 1 else ""
    return f"{mixed}config {counts('config_hash', lambda h: h[:16])}; code {counts('git', commit)}"


def build_report(
    run, out, validation=None, unvalidated: bool = False, geco=None, registry_dirs=None
) -> Path:
    """``report.md``, ``index.html``, CSV tables and figures of the collected panel in ``run``:
    compile the tables, select the figures, render the pages.

    Model-panel tables are written only when a validation vouches for the panel (``validation``, a
    ``validation.json``, or else a committed one found in ``registry_dirs``: passed, powered, same
    preset, backends, config hash and stage versions); otherwise :class:`NotValidated` is raised
    naming why and what validates the preset, unless ``unvalidated``, in which case every page,
    table and CSV file says that the metrics are not validated. The vouching validation's table is
    the report's appendix (``validation.md``).

    ``geco``: a CSV of GeCo scores in GeCo's layout (:mod:`geot2v.io.geco`), joined by clip id; the
    report then takes its GeCo columns from that file only."""
    run, out = Path(run), Path(out)
    df = read_panel(run)
    geco_line = ""
    if geco is not None:
        df, n = merge_geco(df, read_geco_csv(geco))
        geco_line = f"GeCo scores from {geco} for {n} of {len(df)} clips"
    vouching = validation_status(df, validation, registry_dirs)
    validated, vline = vouching.validated, vouching.line
    if not validated and not unvalidated:
        raise NotValidated(run / "panel.parquet", _refusal(df, vouching))
    out.mkdir(parents=True, exist_ok=True)
    stamp = "" if validated else f"UNVALIDATED ({vline.removeprefix('NOT VALIDATED: ')})"
    protos = P.read_protocols(run)
    # further flow backends' CEMR, for the tables and the figures
    df = P.with_protocol_flows(df, protos)
    tables = compile_tables(df, protos)
    write_tables(tables, out, stamp)
    figs, no_previews = select_figures(run, df, out, protos)
    head = _page_header(run, df, vline) | {
        "geco": geco_line,
        "warnings": discipline_warnings(df),
        "subsets": subset_notes(df),
    }
    appendix = _write_appendix(out, vouching)
    _render_markdown(out, head, tables, figs, no_previews, stamp, appendix)
    _render_html(out, head, tables, figs, stamp, appendix)
    (out / "report.json").write_text(
        json.dumps(
            {
                "validated": validated,
                "validation_line": vline,
                "tables": list(tables),
                "sources": {n: t.attrs.get("source", "") for n, t in tables.items()},
            },
            indent=2,
        )
    )
    return out / "report.md"


def read_panel(run: Path) -> pd.DataFrame:
    """The collected panel table of ``run``, checked to be one (typed errors naming the file)."""
    pp = Path(run) / "panel.parquet"
    if not pp.exists():
        raise InputError(pp, "no panel.parquet (run 'geot2v panel collect RUN' first)")
    df = read_parquet_table(pp)
    if df.empty:
        raise InputError(pp, "the panel has no rows: nothing to report")
    need = {"clip_id", "model", "preset", "camera_backend", "flow_backend", "ok", "config_hash"}
    if need - set(df.columns):
        raise InputError(
            pp,
            f"not a collected panel table (no {', '.join(sorted(need - set(df.columns)))} column)",
        )
    num = df.select_dtypes("number")
    bad = [c for c in num.columns if np.isinf(num[c].to_numpy(dtype=float)).any()]
    if bad:  # collect writes an undefined value as NaN: an infinity is another program's table
        raise InputError(
            pp,
            f"infinite values in column(s) {', '.join(bad)}: "
            f"not a table 'geot2v panel collect' wrote",
        )
    return df


def source_line(df: pd.DataFrame) -> str:
    """Which preset and scale a table's rows came from (every table of the report states it).

    >>> scale = ["8 frames, 64 px, 8 fps, 240 iterations"]
    >>> source_line(pd.DataFrame({"preset": ["smoke"], "scale": scale}))
    'preset smoke at 8 frames, 64 px, 8 fps, 240 iterations (1 clips)'
    """

    def used(col):
        return "/".join(sorted(set(df[col].astype(str)) - {""})) if col in df else ""

    scale = used("scale")
    return (
        f"preset {used('preset') or '?'}"
        + (f" at {scale}" if scale else "")
        + f" ({len(df)} clips)"
    )


def compile_tables(df: pd.DataFrame, protocols: dict | None = None) -> dict[str, pd.DataFrame]:
    """The paper's tables of the panel (model clips), Table A4 (ControlBench clips), the
    backend-sanity tables by diagnostic stratum and the tables of the run's protocol checks (model
    clips, else the controls), and completion. Each table's ``attrs["source"]`` names the preset and
    scale its rows came from (a protocol table: the protocol's)."""
    is_cb = A.is_controlbench(df)
    models, cb = df[~is_cb], df[is_cb]
    models = models.join(A.evidence_scores(models))  # ranked among the model clips alone
    tables: dict[str, pd.DataFrame] = {}
    if len(models):
        tables["table1_active_profile"] = A.table1(models)
        tables["tableA3_full_set"] = A.table_a3(models)
        tables["tableA2_categories"] = A.table_a2(models)
        tables["tableA12_relationships"] = A.table_a12(models)
        tables["tableA15_failures"] = A.table_a15(models)
        tables["tableA7_generation_coverage"] = A.table_a7(models)
        if (models["prompt_family"].astype(str) != "").any():
            tables["tableA8_prompt_families"] = A.table_a8(models)
        rs = A.rank_stability(models)
        if len(rs):
            tables["rank_stability_seeds"] = rs
    if len(cb):
        tables["tableA4_controlbench"] = A.table_a4(cb)
    main = A.sanity_clips(df)
    tables |= _sanity_tables(main)
    for name, t in tables.items():
        t.attrs["source"] = source_line(cb if name == "tableA4_controlbench" else main)
    for pname, proto in (protocols or {}).items():
        # the protocol's rows of the clips the tables read
        sub = proto[proto["clip_id"].isin(main["clip_id"])]
        for tname, fn in P.TABLES.get(pname, ()):
            tables[tname] = fn(main, sub)
            tables[tname].attrs["source"] = source_line(sub)
    pending = df["pending"].astype(bool) if "pending" in df else pd.Series(False, index=df.index)
    status = (
        df.assign(pending=pending)
        .groupby("model")
        .agg(clips=("ok", "size"), completed=("ok", "sum"), pending=("pending", "sum"))
        .reset_index()
    )
    status["failed"] = status["clips"] - status["completed"] - status["pending"]
    status.attrs["source"] = source_line(df)
    tables["completion"] = status
    return tables


def _sanity_tables(df: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """The strata and the sanity tables the panel holds the columns for."""
    done = df[df["ok"].astype(bool)]
    if done.empty:
        return {}
    out = {"sanity_strata": table_strata(done)}
    if "e_mean" in done and pd.to_numeric(done["e_mean"], errors="coerce").notna().any():
        out["sanity_static_baselines"] = sanity.table_static_baselines(done)
    if sanity.cemr_backends(done):
        out["sanity_tableA13_flow_backends"] = sanity.table_flow_backends(done)
    return out


def write_tables(tables: dict[str, pd.DataFrame], out: Path, stamp: str = "") -> None:
    """Each table as ``out/<name>.csv``; a ``stamp`` (unvalidated) is its first line (read back with
    ``pandas.read_csv(..., comment="#")``)."""
    for name, t in tables.items():
        with atomic_path(out / f"{name}.csv", suffix=".csv") as tmp, open(tmp, "w") as f:
            if stamp:
                f.write(f"# {stamp}\n")
            t.to_csv(f, index=False)


def select_figures(
    run: Path, df: pd.DataFrame, out: Path, protocols: dict | None = None
) -> tuple[list[Path], list[str]]:
    """The report's figures: metrics by model, GeCo against reconstruction, the sanity scatter
    plots, the capacity-stress renders, the CEMR contact sheet and A1 trajectory panel of the
    median-error completed clip of each model, and the galleries; also the completed clips the
    galleries leave out (no ``previews.npz``)."""
    figs = []
    for metric in ("flow", "turn", "e_med", "cemr", "sf_gap", "e_deform"):
        p = out / f"fig_{metric}_by_model.png"
        metric_by_group(df, metric, "model", p)
        figs.append(p)
    if _figure_geco(df[~A.is_controlbench(df)], out / "fig_geco_vs_reconstruction.png"):
        figs.append(out / "fig_geco_vs_reconstruction.png")
    if _figure_discipline(A.sanity_clips(df), out / "fig_gap_vs_deformation.png"):
        figs.append(out / "fig_gap_vs_deformation.png")
    if _figure_easy_hard(run, A.sanity_clips(df), out / "fig_easy_vs_hard.jpg"):
        figs.append(out / "fig_easy_vs_hard.jpg")
    if _figure_controlbench_families(run, df, out / "fig_controlbench_families.jpg"):
        figs.append(out / "fig_controlbench_families.jpg")
    if _figure_trajectories(run, df, out / "fig_trajectories.png"):
        figs.append(out / "fig_trajectories.png")
    figs += _sanity_figures(df, out)
    if "capacity_stress" in (protocols or {}):
        figs += _capacity_stress_renders(run, df, protocols["capacity_stress"], out)
    sel = []
    for _, g in df[df["ok"].astype(bool)].groupby("model"):
        sel.append(A.median_clip(g))
    for r in sel[:MAX_CLIP_FIGURE_MODELS]:
        figs += _clip_figures(run, r, out)
    gal, no_previews = _gallery(run, df, out)
    return figs + gal, no_previews


def subset_notes(df: pd.DataFrame) -> list[str]:
    """What the figures leave out where a panel has more models or prompts than they draw."""
    done = df[df["ok"].astype(bool)]
    notes = []
    models = sorted(done["model"].astype(str).unique())
    if len(models) > MAX_CLIP_FIGURE_MODELS:
        notes.append(
            f"CEMR contact sheets and trajectory panels show "
            f"{MAX_CLIP_FIGURE_MODELS} of {len(models)} models "
            f"(the first by name: {models[0]} to {models[MAX_CLIP_FIGURE_MODELS - 1]}); "
            f"the others are left out"
        )
    key = "prompt_id" if "prompt_id" in done else "clip_id"
    prompts = sorted(done[key].astype(str).unique())
    if len(prompts) > MAX_GALLERY_PROMPTS:
        notes.append(
            f"galleries show {MAX_GALLERY_PROMPTS} of {len(prompts)} "
            f"prompts (the first by id); the others "
            "are left out"
        )
    return notes


def _sanity_figures(df: pd.DataFrame, out: Path) -> list[Path]:
    """CEMR of the panel's flow backend against each further backend's
    (``fig:gmflow-cemr-ablation``) and E_med against each static baseline
    (``fig:image-static-proxy-ablation``), coloured by stratum."""
    d = A.sanity_clips(df)
    d = d[d["ok"].astype(bool)]
    if d.empty:
        return []
    strata, figs = assign_strata(d), []
    flows = "/".join(sorted(set(d["flow_backend"].astype(str)) - {""}))
    backends = sanity.cemr_backends(d)
    if backends:
        p = out / "fig_cemr_flow_backends.png"
        scatter_by_group(
            p,
            [(d["cemr"], d[f"cemr_{b}"], f"CEMR ({flows})", f"CEMR ({b})") for b in backends],
            strata,
            diagonal=True,
        )
        figs.append(p)
    base = [
        (c, t)
        for c, t in sanity.STATIC_BASELINES.items()
        if c in d and pd.to_numeric(d[c], errors="coerce").notna().any()
    ]
    if base:
        p = out / "fig_static_baselines.png"
        scatter_by_group(
            p,
            [(d["e_med"], d[c], "E_med (MedianGS)", f"E ({t})") for c, t in base],
            strata,
            diagonal=True,
        )
        figs.append(p)
    return figs


def _capacity_stress_renders(
    run: Path, df: pd.DataFrame, proto: pd.DataFrame, out: Path, max_clips: int = 4
) -> list[Path]:
    """``fig:deformation-capacity-renders``: for the clips of the capacity-stress subset whose
    DeformableGS error the relaxed fit lowered most, the frames, the panel's and the relaxed fit's
    DeformableGS and MedianGS renders (labelled with their E) and the frames' difference to the
    relaxed DeformableGS render (from both runs' ``previews.npz``)."""
    d = A.sanity_clips(df)
    d = P.paired(d[d["ok"].astype(bool)], proto)
    d = d[d["ok_p"].astype(bool)]
    d = d.assign(
        _drop=pd.to_numeric(d["e_fit"], errors="coerce")
        - pd.to_numeric(d["e_fit_p"], errors="coerce")
    )
    rows, roots = [], (run / "clips", run / "protocols" / "capacity_stress" / "clips")
    for _, r in d.sort_values("_drop", ascending=False).head(max_clips).iterrows():
        base, relaxed = (_previews(safe_join(root, r["clip_id"])) for root in roots)
        if base is None or relaxed is None:
            continue
        diff = np.abs(base["frames"].astype(int) - relaxed["flexible"].astype(int)).mean(-1)
        for img, what in (
            (base["frames"], f"{r['clip_id']}"[-18:]),
            (base["flexible"], f"DeformGS {r['e_fit']:.3f}"),
            (relaxed["flexible"], f"relaxed DeformGS {r['e_fit_p']:.3f}"),
            (base["median"], f"MedianGS {r['e_med']:.3f}"),
            (relaxed["median"], f"relaxed MedianGS {r['e_med_p']:.3f}"),
            ([heat(x, 64) for x in diff], "|relaxed DeformGS|"),
        ):
            rows.append([label(img[k], what) for k in range(len(img))])
    if not rows:
        return []
    p = out / "fig_capacity_stress_renders.jpg"
    write_image(p, grid(rows))
    return [p]


def _previews(cdir: Path) -> dict | None:
    """A clip's ``previews.npz`` (sampled frames, DeformableGS and MedianGS renders, their indices),
    or None."""
    pv = cdir / "previews.npz"
    return read_npz(pv) if pv.exists() else None


def _preview_frames(cdir: Path):
    """A clip's sampled fair-format frames from its ``previews.npz`` (None without one)."""
    z = _previews(cdir)
    return None if z is None else z["frames"]


def _clip_figures(run: Path, r, out: Path) -> list[Path]:
    """One clip's contact sheet (re-encoded as JPEG: a 49-frame sheet is ~1 MB as PNG) and
    trajectory panel (its sampled frames from the clip's previews: the report never decodes a source
    video)."""
    figs = []
    cdir = safe_join(run / "clips", r["clip_id"])
    cs = cdir / "contact_sheet.png"
    tag = r["clip_id"].replace("/", "_")[:60]
    if cs.exists():
        dst = out / f"cemr_{tag}.jpg"
        write_image(
            dst,
            cv2.imdecode(np.frombuffer(cs.read_bytes(), np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1],
        )
        figs.append(dst)
    traj = _trajectory_of(cdir)
    if traj:
        dst = out / f"traj_{tag}.png"
        trajectory_figure(dst, traj, _preview_frames(cdir), title=r["clip_id"])
        figs.append(dst)
    return figs


def _trajectory_of(cdir: Path) -> Trajectory | None:
    """The trajectory section of a clip's profile (None where the profile has none or cannot be
    read: the panel table says why, the report then draws no trajectory panel for the clip)."""
    try:
        return read_profile(cdir / "profile.json").trajectory
    except InputError:
        return None


def _figure_trajectories(run: Path, df: pd.DataFrame, path: Path) -> bool:
    """The composite A1 figure (:func:`aggregate.trajectory_cases`): a real acquisition beside its
    frozen control, active and inactive examples per prompt family; each row its path, per-frame
    FOV, cumulative turn and sampled frames."""
    cases = []
    for title, i in A.trajectory_cases(df):
        cdir = safe_join(run / "clips", df.loc[i, "clip_id"])
        traj = _trajectory_of(cdir)
        if traj:
            cases.append((title, traj, _preview_frames(cdir)))
    if len(cases) < 2:
        return False
    trajectory_composite(path, cases, suptitle=f"A1: trajectories ({len(cases)} clips)")
    return True


def _page_header(run: Path, df: pd.DataFrame, vline: str) -> dict:
    """What every page states first: validation, preset, backends, weights, run and code."""
    # what the numbers came from
    done = df[df["ok"].astype(bool)] if df["ok"].astype(bool).any() else df

    def used(col):
        return ", ".join(sorted(set(done[col].astype(str)) - {""}))

    run_meta = read_json(run / "run.json") if (run / "run.json").exists() else {}
    weights = sorted(set(df["weights"].astype(str)) - {"", "{}"}) or [
        "none (no pretrained weights used)"
    ]
    return {
        "vline": vline,
        "presets": ", ".join(sorted(set(df["preset"].astype(str)) - {""})) or "?",
        "backends": f"cameras {used('camera_backend')}; flow {used('flow_backend')}; "
        f"rasterizer {used('rasterizer')}; distance {used('distance')}",
        "weights": "; ".join(weights),
        "code": _versions_line(done),
        "run": str(run),
        "git": run_meta.get("git", "?")[:12],
        "n": len(df),
        "completed": int(df["ok"].sum()),
    }


def _write_appendix(out: Path, vouching: Vouching) -> str:
    """The validation behind the report (the one that vouched, or the one given that could not) as
    the appendix page ``validation.md``; returns its Markdown body ('' when there is none)."""
    if vouching.record is None:
        (out / "validation.md").unlink(missing_ok=True)
        return ""
    body = "\n".join(
        [
            f"Validation: {V.describe(vouching.path, vouching.record)}.",
            "",
            V.expectations_markdown(vouching.record),
        ]
    )
    write_bytes(
        out / "validation.md",
        ("# Appendix: metric-semantics validation\n\n" + body + "\n").encode(),
    )
    return body


def _render_markdown(
    out: Path, h: dict, tables: dict, figs: list, no_previews: list, stamp: str, appendix: str = ""
) -> None:
    beside, figs = figures_beside(tables, figs)
    md = (
        [
            f"**{h['vline']}**",
            "",
            "# GeoT2V-Bench report" + (" — UNVALIDATED" if stamp else ""),
            "",
            f"- preset: {h['presets']}",
            f"- backends: {h['backends']}",
            f"- weights: {h['weights']}",
            f"- run: `{h['run']}` (git {h['git']}, {h['n']} clips, {h['completed']} completed)",
            f"- completed clips profiled by: {h['code']}",
        ]
        + ([f"- {h['geco']}"] if h.get("geco") else [])
        + [""]
    )
    if h.get("warnings"):
        md += ["## Warnings", ""] + [f"- {w}" for w in h["warnings"]] + [""]
    md += [
        "Reconstruction columns of Table 1 are medians "
        "over active clips; 95% bootstrap CIs resample prompts. "
        "↑/↓ mark the better direction; on the descriptors "
        "Flow and Turn they are the paper's (more motion, a "
        "straighter path), context rather than a score.",
        "",
    ]
    for name, t in tables.items():
        md += (
            [
                f"## {table_title(name)}" + (" (UNVALIDATED)" if stamp else ""),
                "",
                f"_{t.attrs.get('source', '')}; `{name}.csv`_",
                "",
                to_markdown(t),
                "",
            ]
            + [f"![{p.stem}]({p.name})" for p in beside.get(name, [])]
            + [""] * bool(beside.get(name))
        )
    md += (
        ["## Figures", ""]
        + [f"_{n}._" for n in h.get("subsets", [])]
        + [f"![{p.stem}]({p.name})" for p in figs]
    )
    if no_previews:
        md += [
            "",
            f"Galleries leave out {len(no_previews)} completed "
            f"clip(s) without `previews.npz` (profiled before "
            f"the previews existed): {', '.join(no_previews[:10])}"
            f"{' ...' if len(no_previews) > 10 else ''}",
        ]
    if appendix:
        md += [
            "",
            "## Appendix: metric-semantics validation ([validation.md](validation.md))",
            "",
            appendix,
        ]
    write_bytes(out / "report.md", ("\n".join(md) + "\n").encode())


def _render_html(
    out: Path, h: dict, tables: dict, figs: list, stamp: str, appendix: str = ""
) -> None:
    title = f"GeoT2V-Bench report{' (UNVALIDATED)' if stamp else ''}"
    html = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{title}</title><style>"
        "body{font-family:sans-serif;max-width:1200px;margin:auto}"
        "table{border-collapse:collapse;font-size:12px}"
        "td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}img{max-width:100%}"
        "</style></head><body>",
        f"<h1>GeoT2V-Bench report{' — UNVALIDATED' if stamp else ''}</h1><p><b>{h['vline']}</b></p>"
        f"<ul><li>preset: {h['presets']}</li><li>backends: {h['backends']}</li>"
        f"<li>weights: {h['weights']}</li><li>{h['n']} clips, {h['completed']} completed</li>"
        f"<li>completed clips profiled by: {h['code']}</li></ul>",
    ]
    if h.get("warnings"):
        html.append(
            "<h2>Warnings</h2><ul>"
            + "".join(f"<li>{_html_escape(w)}</li>" for w in h["warnings"])
            + "</ul>"
        )

    def img(p: Path) -> str:
        mime = "image/jpeg" if p.suffix == ".jpg" else "image/png"
        data = base64.b64encode(p.read_bytes()).decode()
        return f"<h3>{p.stem}</h3><img src='data:{mime};base64,{data}'>"

    beside, figs = figures_beside(tables, figs)
    for name, t in tables.items():
        html.append(
            f"<h2>{table_title(name)}{' (UNVALIDATED)' if stamp else ''}</h2>"
            f"<p><em>{t.attrs.get('source', '')}; {name}.csv</em></p>"
            f"{to_html(t)}" + "".join(img(p) for p in beside.get(name, []))
        )
    html.append(
        "<h2>Figures</h2>"
        + "".join(f"<p><em>{_html_escape(n)}.</em></p>" for n in h.get("subsets", []))
    )
    html += [img(p) for p in figs]
    if appendix:
        html.append(
            f"<h2>Appendix: metric-semantics validation</h2><pre>{_html_escape(appendix)}</pre>"
        )
    html.append("</body></html>")
    write_bytes(out / "index.html", "\n".join(html).encode())
