"""How far two panels of the same clips agree.

Per metric, over the clips that both panels profiled ok: Spearman's rank correlation with a
percentile bootstrap interval (clips resampled in pairs), and the median and largest absolute
change; the gate decisions that changed; the clips ok in one panel only; and, where both runs are
validations, every expectation's verdict side by side. Two runs of one code that differ only in a
seed give the floor against which a code change's agreement is read: a change that ranks the clips
as well as another seed does moves the metric no further than the metric's own noise.

    geot2v panel agree RUN_A RUN_B [--json OUT.json]
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.stats import rankdata

from geot2v.errors import InputError
from geot2v.io.atomic import read_parquet_table
from geot2v.report.validation import ValidationRecord, read_validation
from geot2v.schema import METRIC_FIELDS

#: the least number of clips a rank correlation is computed on
MIN_N = 3


@dataclass(frozen=True)
class MetricAgreement:
    """One metric's agreement between two sets of values of the same clips (NaN with ``reason``
    where it cannot be computed)."""

    metric: str
    n: int
    spearman: float = math.nan
    ci_lo: float = math.nan  # two-sided 95% percentile bootstrap interval of the correlation
    ci_hi: float = math.nan
    median_abs_change: float = math.nan
    max_abs_change: float = math.nan
    reason: str = ""


def spearman_ci(
    a, b, n_boot: int = 2000, seed: int = 0, alpha: float = 0.05
) -> tuple[float, float, float]:
    """Spearman's rho of paired values and its percentile bootstrap interval (pairs resampled with
    replacement; ties ranked by their average, as :func:`scipy.stats.spearmanr` does). A resample in
    which one side is constant has no correlation and is left out. NaN where ``a`` or ``b`` is
    constant.

    >>> rho, lo, hi = spearman_ci([1, 2, 3, 4, 5], [2, 4, 6, 8, 10])
    >>> rho, lo, hi
    (1.0, 1.0, 1.0)
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired 1-d values expected, got shapes {a.shape} and {b.shape}")
    rho = _rank_corr(a[None], b[None])[0]
    if not np.isfinite(rho):
        return math.nan, math.nan, math.nan
    idx = np.random.default_rng(seed).integers(0, len(a), (n_boot, len(a)))
    r = _rank_corr(a[idx], b[idx])
    r = r[np.isfinite(r)]
    if not len(r):
        return float(rho), math.nan, math.nan
    lo, hi = np.quantile(r, [alpha / 2, 1 - alpha / 2])
    return float(rho), float(lo), float(hi)


def _rank_corr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Pearson correlation of the rows' average ranks (NaN for a constant row)."""
    ra = rankdata(a, axis=1)
    rb = rankdata(b, axis=1)
    ra -= ra.mean(axis=1, keepdims=True)
    rb -= rb.mean(axis=1, keepdims=True)
    den = np.sqrt((ra * ra).sum(axis=1) * (rb * rb).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        r = (ra * rb).sum(axis=1) / den
    r[den == 0] = np.nan
    return np.clip(r, -1.0, 1.0)


def metric_agreement(metric: str, old, new, n_boot: int = 2000, seed: int = 0) -> MetricAgreement:
    """The agreement of one metric's paired values (pairs with a non-finite side are left out)."""
    old = pd.to_numeric(pd.Series(list(old)), errors="coerce").to_numpy(float)
    new = pd.to_numeric(pd.Series(list(new)), errors="coerce").to_numpy(float)
    ok = np.isfinite(old) & np.isfinite(new)
    old, new, n = old[ok], new[ok], int(ok.sum())
    if n == 0:
        return MetricAgreement(metric, 0, reason="no clip with a finite value in both")
    change = np.abs(new - old)
    out = MetricAgreement(
        metric, n, median_abs_change=float(np.median(change)), max_abs_change=float(change.max())
    )
    if n < MIN_N:
        return replace(out, reason=f"{n} clips with a value in both, a correlation needs {MIN_N}")
    rho, lo, hi = spearman_ci(old, new, n_boot, seed)
    if not math.isfinite(rho):
        return replace(out, reason="constant in one of the two: no rank correlation")
    return replace(out, spearman=rho, ci_lo=lo, ci_hi=hi)


def panel_table(run: str | Path) -> pd.DataFrame:
    """A run's collected panel table (``RUN/panel.parquet``, or a parquet file named directly)."""
    p = Path(run)
    table = p / "panel.parquet" if p.is_dir() else p
    if not table.exists():
        raise InputError(table, "no panel table: collect the run first (geot2v panel collect RUN)")
    df = read_parquet_table(table)
    missing = {"clip_id", "ok"} - set(df.columns)
    if missing:
        raise InputError(table, f"not a panel table: no column {', '.join(sorted(missing))}")
    if df["clip_id"].duplicated().any():
        dup = df.loc[df["clip_id"].duplicated(), "clip_id"].iloc[0]
        raise InputError(table, f"clip {dup!r} appears twice")
    return df.set_index("clip_id")


def compare_panels(
    a: pd.DataFrame,
    b: pd.DataFrame,
    metrics: tuple[str, ...] = METRIC_FIELDS,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict:
    """Two panel tables (indexed by clip id) compared: the clips ok in both, in one only, every
    metric's :class:`MetricAgreement` over the clips ok in both, and the gate decisions that
    changed among the clips the gate decided on in both."""
    shared = a.index.intersection(b.index)
    ok_a, ok_b = (t["ok"].reindex(shared).fillna(False).astype(bool) for t in (a, b))
    both = shared[(ok_a & ok_b).to_numpy()]
    rows = [
        metric_agreement(
            m,
            a.loc[both, m] if m in a.columns else [math.nan] * len(both),
            b.loc[both, m] if m in b.columns else [math.nan] * len(both),
            n_boot,
            seed,
        )
        for m in metrics
    ]
    gate_changed = []
    if {"gated", "active"} <= set(a.columns) & set(b.columns):
        ga, gb = a.loc[both], b.loc[both]
        decided = ga["gated"].astype(bool) & gb["gated"].astype(bool)
        moved = decided & (ga["active"].astype(bool) != gb["active"].astype(bool))
        gate_changed = sorted(moved.index[moved.to_numpy()])
    return {
        "n_a": len(a),
        "n_b": len(b),
        "n_shared": len(shared),
        "n_both_ok": len(both),
        "only_in_a": sorted(a.index.difference(b.index)),
        "only_in_b": sorted(b.index.difference(a.index)),
        "ok_only_in_a": sorted(shared[(ok_a & ~ok_b).to_numpy()]),
        "ok_only_in_b": sorted(shared[(ok_b & ~ok_a).to_numpy()]),
        "metrics": [asdict(r) for r in rows],
        "gate_changed": gate_changed,
    }


def compare_verdicts(va: ValidationRecord, vb: ValidationRecord) -> list[dict]:
    """Every expectation of either validation, its status, pass rate and median effect in each
    (None where one of them lacks it), and whether its status moved."""
    ea = {e.id: e for e in va.expectations}
    eb = {e.id: e for e in vb.expectations}
    out = []
    for i in list(ea) + [i for i in eb if i not in ea]:
        x, y = ea.get(i), eb.get(i)
        side = {}
        for tag, e in (("a", x), ("b", y)):
            side |= {
                f"status_{tag}": e.status if e else None,
                f"n_{tag}": e.n if e else None,
                f"pass_rate_{tag}": e.pass_rate if e else None,
                f"effect_{tag}": e.effect_median if e else None,
            }
        out.append(
            {
                "id": i,
                "required": bool((x or y).required),
                **side,
                "moved": side["status_a"] != side["status_b"],
            }
        )
    return out


def compare_runs(
    run_a: str | Path,
    run_b: str | Path,
    metrics: tuple[str, ...] = METRIC_FIELDS,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict:
    """Two runs compared (:func:`compare_panels`), with the code and config that made each, and,
    where both folders hold a ``validation.json``, their verdicts (:func:`compare_verdicts`)."""
    a, b = panel_table(run_a), panel_table(run_b)
    if not len(a.index.intersection(b.index)):
        raise InputError(run_b, f"no clip in common with {run_a}: not panels of the same clips")
    out = {
        "a": {"run": str(run_a), **_made_by(a)},
        "b": {"run": str(run_b), **_made_by(b)},
        **compare_panels(a, b, metrics, n_boot, seed),
        "n_boot": n_boot,
        "verdicts": None,
    }
    va, vb = (Path(r) / "validation.json" for r in (run_a, run_b))
    if va.is_file() and vb.is_file():
        out["verdicts"] = compare_verdicts(read_validation(va), read_validation(vb))
    return out


def _made_by(df: pd.DataFrame) -> dict:
    """The commits, presets and config hashes of a panel's ok clips."""
    ok = df[df["ok"].fillna(False).astype(bool)]
    return {
        k: sorted({str(v) for v in ok[k].dropna()}) if k in ok.columns else []
        for k in ("git", "preset", "config_hash")
    }


def _finite(v) -> bool:
    return v is not None and math.isfinite(v)


def _num(v, spec: str) -> str:
    return format(v, spec) if _finite(v) else "-"


def agreement_markdown(result: dict) -> str:
    """A :func:`compare_runs` result as Markdown: who made each run, the metric table, the clips and
    gate decisions that differ, the verdicts that moved."""
    lines = []
    for tag in ("a", "b"):
        r = result[tag]
        lines.append(
            f"- {tag}: {r['run']} (git {', '.join(g[:12] for g in r['git']) or '-'}; "
            f"preset {', '.join(r['preset']) or '-'}; config {', '.join(r['config_hash']) or '-'})"
        )
    lines += [
        f"- clips: {result['n_both_ok']} ok in both of {result['n_shared']} shared; "
        f"ok only in a: {len(result['ok_only_in_a'])}, only in b: {len(result['ok_only_in_b'])}",
        "",
        "| metric | n | Spearman | 95% interval | median abs change | largest |",
        "|---|---:|---:|---|---:|---:|",
    ]
    for m in result["metrics"]:
        ci = (
            f"[{_num(m['ci_lo'], '.3f')}, {_num(m['ci_hi'], '.3f')}]"
            if _finite(m["ci_lo"])
            else (m["reason"] or "-")
        )
        lines.append(
            f"| {m['metric']} | {m['n']} | {_num(m['spearman'], '.3f')} | {ci} | "
            f"{_num(m['median_abs_change'], '.4g')} | {_num(m['max_abs_change'], '.4g')} |"
        )
    lines += ["", f"gate decisions changed: {len(result['gate_changed'])}"]
    lines += [f"  {c}" for c in result["gate_changed"]]
    if result["verdicts"] is not None:
        v = result["verdicts"]
        req = [e for e in v if e["required"]]
        moved = [e for e in v if e["moved"]]
        lines += [
            "",
            f"verdicts: {sum(not e['moved'] for e in req)} of {len(req)} required unchanged; "
            f"{len(moved)} moved",
            "",
            "| expectation | required | a | b |",
            "|---|---|---|---|",
        ]
        for e in v:
            if e["required"] or e["moved"]:
                lines.append(
                    f"| {e['id']} | {'yes' if e['required'] else 'no'} | {_verdict(e, 'a')} | "
                    f"{_verdict(e, 'b')} |"
                )
    return "\n".join(lines)


def _verdict(e: dict, tag: str) -> str:
    s = e[f"status_{tag}"]
    if s is None:
        return "absent"
    rate, eff = e[f"pass_rate_{tag}"], e[f"effect_{tag}"]
    return (
        f"{s} (n {e[f'n_{tag}']}"
        + (f", rate {rate:.2f}" if _finite(rate) else "")
        + (f", effect {eff:+.3g}" if _finite(eff) else "")
        + ")"
    )
