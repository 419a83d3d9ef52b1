"""Aggregate tables of the paper, as pure functions of the panel table (a pandas DataFrame).

Table 1 (active-only medians), A3 (full set), A2 (prompt categories, slow/fast), A4 (ControlBench
families), A8 (prompt-family compliance), A12 (metric relationships, GeCo quartiles), A15
(non-exclusive failure breakdown); plus bootstrap confidence intervals of model medians and rank
stability across seeds, which the paper does not report.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.stats import spearmanr

from geot2v.metrics.discipline import FLAG as DISCIPLINE_FLAG
from geot2v.metrics.evidence import GROUPS

PROFILE_COLS = ["e_med", "cemr", "sf_gap", "e_deform"]
#: the panel-relative video-evidence group scores (:func:`evidence_scores`), context columns of the
#: tables
EVIDENCE_COLS = [f"evidence_{g}" for g in GROUPS]


def is_controlbench(df: pd.DataFrame) -> pd.Series:
    """The ControlBench clips of a panel table (model ``controlbench:<family>``)."""
    return df["model"].astype(str).str.startswith("controlbench:")


def sanity_clips(df: pd.DataFrame) -> pd.DataFrame:
    """The clips the diagnostic strata, the sanity tables and the protocol checks read: the panel's
    model clips, or its ControlBench controls when it has no model clip."""
    cb = is_controlbench(df)
    return df[~cb] if (~cb).any() else df[cb]


def _median(s: pd.Series) -> float:
    s = pd.to_numeric(s, errors="coerce").dropna()
    return float(s.median()) if len(s) else float("nan")


def gated(df: pd.DataFrame) -> pd.Series:
    """Clips with a gate decision (tables of older runs without the column: all of them)."""
    return df["gated"].astype(bool) if "gated" in df else pd.Series(True, index=df.index)


def active(df: pd.DataFrame) -> pd.Series:
    """Clips the gate decided are active."""
    return df["active"].astype(bool) & gated(df)


def active_pct(df: pd.DataFrame) -> float:
    """Percent active among the clips the gate decided on (NaN when it decided on none)."""
    n = int(gated(df).sum())
    return 100.0 * float(active(df).sum()) / n if n else float("nan")


def bootstrap_ci(
    values, n_boot: int = 2000, seed: int = 0, alpha: float = 0.05, groups=None
) -> tuple[float, float]:
    """Percentile CI of the median; resamples whole groups (e.g. prompts) when ``groups`` is given.
    NaN when there is nothing to resample: fewer than two values, or fewer than two groups (seeds
    of one prompt only give a zero-width interval that says nothing about prompt variation)."""
    v = np.asarray(pd.to_numeric(pd.Series(values), errors="coerce"), float)
    ok = np.isfinite(v)
    if ok.sum() < 2:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    if groups is None:
        v = v[ok]
        meds = np.median(v[rng.integers(0, len(v), (n_boot, len(v)))], axis=1)
    else:
        g = np.asarray(groups)[ok]
        v = v[ok]
        uniq = np.unique(g)
        if len(uniq) < 2:
            return float("nan"), float("nan")
        idx = {u: np.flatnonzero(g == u) for u in uniq}
        meds = []
        for _ in range(n_boot):
            pick = rng.choice(uniq, len(uniq))
            meds.append(np.median(np.concatenate([v[idx[u]] for u in pick])))
        meds = np.asarray(meds)
    return float(np.quantile(meds, alpha / 2)), float(np.quantile(meds, 1 - alpha / 2))


def evidence_scores(df: pd.DataFrame) -> pd.DataFrame:
    """Per clip, the video-evidence group scores inside this panel
    (:data:`geot2v.metrics.evidence.GROUPS`): the mean of the group's descriptors' percentile ranks
    among the panel's clips, in (0, 1] (a reversed descriptor, stability's flicker and interpolation
    error, ranks the lowest value highest); NaN for a clip with none of the group's descriptors.

    >>> d = pd.DataFrame({"ev_flicker": [0.3, 0.1], "ev_interp_error": [0.2, 0.1],
    ...                   "ev_flow": [1.0, 2.0]})
    >>> s = evidence_scores(d)
    >>> s["evidence_stability"].tolist(), s["evidence_motion"].tolist()
    ([0.5, 1.0], [0.5, 1.0])
    """
    out = pd.DataFrame(index=df.index)
    for group, names in GROUPS.items():
        ranks = [
            pd.to_numeric(df[f"ev_{n.lstrip('-')}"], errors="coerce").rank(
                pct=True, ascending=not n.startswith("-")
            )
            for n in names
            if f"ev_{n.lstrip('-')}" in df
        ]
        out[f"evidence_{group}"] = pd.concat(ranks, axis=1).mean(axis=1) if ranks else np.nan
    return out


def table_a7(df: pd.DataFrame) -> pd.DataFrame:
    """Generation coverage per seed (Table A7): clips, models and prompts of each seed and all
    together; the share whose cameras posed every frame (``frac_posed`` 1), whose backend registered
    every frame itself (copied poses not counted), and whose profile completed.

    >>> d = pd.DataFrame({"seed": ["0", "0", "1"], "model": ["a", "b", "a"],
    ...                   "prompt_id": ["p", "p", "p"], "frac_posed": [1.0, 0.5, 1.0],
    ...                   "frac_registered": [1.0, 0.5, 0.9], "ok": [True, False, True]})
    >>> t = table_a7(d).round(1)
    >>> cols = ["scope", "clips", "pose_ok_pct", "registered_all_pct", "metrics_ok_pct"]
    >>> for row in t[cols].values.tolist():
    ...     print(row)
    ['seed 0', 2, 50.0, 50.0, 50.0]
    ['seed 1', 1, 100.0, 0.0, 100.0]
    ['all seeds', 3, 66.7, 33.3, 66.7]
    """
    seeds = df["seed"].astype(str) if "seed" in df else pd.Series("", index=df.index)

    def row(scope, g):
        pct = lambda m: 100.0 * float(m.mean()) if len(g) else float("nan")
        num = lambda c: (
            pd.to_numeric(g[c], errors="coerce") if c in g else pd.Series(np.nan, index=g.index)
        )
        return {
            "scope": scope,
            "clips": len(g),
            "seeds": int(seeds[g.index].nunique()),
            "models": int(g["model"].nunique()),
            "prompts": int(g["prompt_id"].nunique()) if "prompt_id" in g else 0,
            "pose_ok_pct": pct(num("frac_posed") >= 1),
            "registered_all_pct": pct(num("frac_registered") >= 1),
            "metrics_ok_pct": pct(g["ok"].astype(bool)),
        }

    rows = [row(f"seed {s}" if s else "no seed", g) for s, g in df.groupby(seeds, sort=True)]
    return pd.DataFrame(rows + ([row("all seeds", df)] if len(rows) > 1 else []))


def easy_hard_cases(df: pd.DataFrame) -> tuple:
    """The easy-versus-hard acquisition pair of a panel's completed clips (index labels, None where
    none qualifies): easy, the lowest MedianGS error at or under the median motion evidence; hard,
    the highest MedianGS error among the active clips over the median of both motion and richness
    evidence.

    >>> d = pd.DataFrame({"ok": [True] * 4, "active": [False, True, True, True],
    ...                   "e_med": [0.01, 0.05, 0.3, 0.2], "ev_flow": [0.1, 0.2, 5, 6],
    ...                   "ev_entropy": [1, 2, 7, 8]})
    >>> easy_hard_cases(d)
    (0, 2)
    """
    d = df[df["ok"].astype(bool)]
    if d.empty:
        return None, None
    sc = evidence_scores(d)
    e = pd.to_numeric(d["e_med"], errors="coerce")
    mot, rich = sc["evidence_motion"], sc["evidence_richness"]
    easy = e[(mot <= mot.median()) & e.notna()]
    hard = e[active(d) & (mot > mot.median()) & (rich > rich.median()) & e.notna()]
    return (easy.idxmin() if len(easy) else None), (hard.idxmax() if len(hard) else None)


def trajectory_cases(df: pd.DataFrame, most: int = 8) -> list[tuple[str, object]]:
    """The composite A1 figure's rows (title, index label), at most ``most``: a static acquisition
    (a ControlBench source, public real before procedural) beside its frozen counterpart (the frozen
    control of that source), then per prompt family an active example (its lower-median turn) and an
    inactive one (the first gated out by id), over the completed clips.

    >>> d = pd.DataFrame({
    ...     "clip_id": ["cb/real_a", "cb/ctrl_frozen_a", "m/1", "m/2", "m/3"], "ok": True,
    ...     "model": ["controlbench:public_real", "controlbench:frozen", "m", "m", "m"],
    ...     "family": ["public_real", "frozen", "", "", ""],
    ...     "base_clip_id": ["", "cb/real_a", "", "", ""],
    ...     "prompt_family": ["", "", "orbit", "orbit", "orbit"],
    ...     "active": [True, False, True, False, True],
    ...     "gated": True, "turn": [90.0, 0.0, 30.0, 5.0, 60.0]})
    >>> for title, _ in trajectory_cases(d):
    ...     print(title)
    static acquisition (public_real): cb/real_a
    its frozen control: cb/ctrl_frozen_a
    orbit, active: m/1
    orbit, inactive: m/2
    """
    d = df[df["ok"].astype(bool)]
    rows: list[tuple[str, object]] = []
    fam = d["family"].astype(str) if "family" in d else pd.Series("", index=d.index)
    base = d["base_clip_id"].astype(str) if "base_clip_id" in d else pd.Series("", index=d.index)
    for kind in ("public_real", "procedural_static"):
        src = d[fam == kind].sort_values("clip_id")
        frozen = d[fam.str.startswith("frozen")]
        pair = [(i, frozen.index[base[frozen.index] == c]) for i, c in src["clip_id"].items()]
        pair = [(i, f) for i, f in pair if len(f)]
        if pair:
            i, f = pair[0]
            rows += [
                (f"static acquisition ({kind}): {d.loc[i, 'clip_id']}", i),
                (f"its frozen control: {d.loc[f[0], 'clip_id']}", f[0]),
            ]
            break
    models = d[~is_controlbench(d)]
    pf = (
        models["prompt_family"].astype(str)
        if "prompt_family" in models
        else pd.Series("", index=models.index)
    )
    for family in sorted(set(pf) - {""}):
        g = models[pf == family]
        act = (
            g[active(g)]
            .assign(_t=pd.to_numeric(g["turn"], errors="coerce"))
            .sort_values(["_t", "clip_id"])
        )
        if len(act):
            i = act.index[(len(act) - 1) // 2]
            rows.append((f"{family}, active: {g.loc[i, 'clip_id']}", i))
        ina = g[gated(g) & ~active(g)].sort_values("clip_id")
        if len(ina):
            rows.append((f"{family}, inactive: {ina['clip_id'].iloc[0]}", ina.index[0]))
    return rows[:most]


def table1(df: pd.DataFrame, by: str = "model", ci: bool = True) -> pd.DataFrame:
    """Per model: under-acquired %, active n, medians over active clips (+ bootstrap CIs over
    prompts)."""
    rows = []
    for key, g in df.groupby(by, sort=True):
        act = g[active(g)]
        r = {
            by: key,
            "n": len(g),
            "gated_n": int(gated(g).sum()),
            "under_acq_pct": 100.0 - active_pct(g),
            "active_n": len(act),
        }
        for c in PROFILE_COLS:
            r[c] = _median(act[c])
            if ci:
                grp = (
                    act["prompt_id"]
                    if "prompt_id" in act and act["prompt_id"].astype(str).str.len().gt(0).all()
                    else None
                )
                lo, hi = bootstrap_ci(act[c], groups=grp)
                r[f"{c}_ci_lo"], r[f"{c}_ci_hi"] = lo, hi
        rows.append(r)
    return pd.DataFrame(rows)


def table_a3(df: pd.DataFrame, by: str = "model") -> pd.DataFrame:
    """Full set (no active filter): n, medians of flow, turn and the profile metrics, with the
    camera evidence beside the trajectory descriptors (posed fraction, confidence, untrusted %) and
    the video-evidence group scores where the panel has them (:func:`evidence_scores`, context)."""
    rows = []
    for key, g in df.groupby(by, sort=True):
        untrusted = g["flags"].astype(str).str.contains("camera_untrusted|failed_camera_diagnostic")
        rows.append(
            {
                by: key,
                "n": len(g),
                "flow": _median(g["flow"]),
                "turn": _median(g["turn"]),
                **{c: _median(g[c]) for c in PROFILE_COLS},
                "frac_registered": _median(g["frac_registered"])
                if "frac_registered" in g
                else float("nan"),
                "frac_posed": _median(g["frac_posed"]),
                "camera_confidence": _median(g["camera_confidence"]),
                "camera_untrusted_pct": 100 * float(untrusted.mean()) if len(g) else float("nan"),
                **{c: _median(g[c]) for c in EVIDENCE_COLS if c in g},
            }
        )
    return pd.DataFrame(rows)


def table_a2(df: pd.DataFrame) -> pd.DataFrame:
    """Prompt categories and slow/fast groups: clips and medians."""
    rows = []
    for col, label in (("category", "{}"), ("speed", "{} prompts")):
        if col not in df:
            continue
        for key, g in df[df[col].astype(str) != ""].groupby(col, sort=True):
            rows.append(
                {
                    "group": label.format(key),
                    "clips": len(g),
                    "flow": _median(g["flow"]),
                    "turn": _median(g["turn"]),
                    "e_med": _median(g["e_med"]),
                    "cemr": _median(g["cemr"]),
                    "sf_gap": _median(g["sf_gap"]),
                }
            )
    return pd.DataFrame(rows)


# Table A4 of the paper (1000 public-real / 500 real-derived controls; VGGT, RAFT-Large, LPIPS):
# family -> (n, flow px/frame, MedianGS LPIPS, CEMR, static-flex LPIPS gap)
PAPER_A4 = {
    "public_real": (1000, 2.66, 0.093, 0.15, 0.013),
    "digital_zoom": (100, 3.38, 0.098, 0.47, 0.015),
    "frozen": (100, 0.00, 0.029, -1.00, -0.000),
    "lateral_warp": (100, 5.64, 0.164, 0.31, 0.019),
    "texture_repaint": (100, 2.63, 0.199, 0.10, 0.028),
    "tps_warp": (100, 2.68, 0.100, 0.23, 0.024),
}


def table_a4(df: pd.DataFrame) -> pd.DataFrame:
    """ControlBench families: n and medians of flow, E_med, CEMR, Delta_stat, the active share, and
    the paper's medians of the same family beside them (``paper_*``; its distance is LPIPS, so
    ``paper_e_med`` and ``paper_sf_gap`` compare in direction and order, not in value, with a DSSIM
    run)."""
    rows = []
    for key, g in df.groupby("family", sort=True):
        p = PAPER_A4.get(key, (np.nan,) * 5)
        rows.append(
            {
                "family": key,
                "n": len(g),
                "flow": _median(g["flow"]),
                "e_med": _median(g["e_med"]),
                "cemr": _median(g["cemr"]),
                "sf_gap": _median(g["sf_gap"]),
                "active_pct": active_pct(g),
                "paper_n": p[0],
                "paper_flow": p[1],
                "paper_e_med": p[2],
                "paper_cemr": p[3],
                "paper_sf_gap": p[4],
            }
        )
    return pd.DataFrame(rows)


def table_a8(df: pd.DataFrame) -> pd.DataFrame:
    """Prompt-family compliance from the estimated trajectories."""
    d = df[df["prompt_family"].astype(str) != ""]
    rows = []
    for key, g in d.groupby("prompt_family", sort=True):
        comp = g["family_compliant"].astype(str)
        valid = comp.isin(["True", "False"])
        low_err = pd.to_numeric(g["e_med"], errors="coerce") <= pd.to_numeric(
            df["e_med"], errors="coerce"
        ).quantile(0.25)
        c = comp == "True"
        rows.append(
            {
                "family": key,
                "prompts": g["prompt_id"].nunique() if "prompt_id" in g else np.nan,
                "clips": len(g),
                "active_pct": active_pct(g),
                "traj_comp_pct": 100 * float(c[valid].mean()) if valid.any() else np.nan,
                "low_err_among_comp_pct": 100 * float(low_err[c].mean()) if c.any() else np.nan,
                "low_err_among_noncomp_pct": 100 * float(low_err[valid & ~c].mean())
                if (valid & ~c).any()
                else np.nan,
                "med_trans": _median(g["trans"]),
                "med_rot": _median(g["rot"]),
                "low_motion_pct": _low_motion_pct(g),
            }
        )
    return pd.DataFrame(rows)


def _low_motion_pct(g: pd.DataFrame) -> float:
    """Percent of clips whose flow is under the gate's threshold of the preset that profiled them
    (the ``flow_threshold`` column; NaN for a table without it)."""
    if "flow_threshold" not in g:
        return float("nan")
    flow, thr = (
        pd.to_numeric(g["flow"], errors="coerce"),
        pd.to_numeric(g["flow_threshold"], errors="coerce"),
    )
    return 100 * float((flow < thr).mean())


def _spearman(a, b) -> tuple[float, int]:
    a, b = (
        pd.to_numeric(pd.Series(a), errors="coerce").values,
        pd.to_numeric(pd.Series(b), errors="coerce").values,
    )
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3 or np.ptp(a[ok]) == 0 or np.ptp(b[ok]) == 0:
        return float("nan"), int(ok.sum())
    return float(spearmanr(a[ok], b[ok])[0]), int(ok.sum())


def stress_rank(df: pd.DataFrame, cemr: bool = True) -> pd.Series:
    """Equal-weight rank average of E_med, -CEMR and Delta_stat (higher = more stress); without CEMR
    (``cemr=False``) of E_med and Delta_stat only (the paper's native-format proxy, Table A16)."""
    r = [pd.to_numeric(df[c], errors="coerce").rank(pct=True) for c in ("e_med", "sf_gap")]
    if cemr:
        r.append((-pd.to_numeric(df["cemr"], errors="coerce")).rank(pct=True))
    return sum(r) / len(r)


def table_a12(df: pd.DataFrame, by: str = "model") -> pd.DataFrame:
    """Model-level Spearman between metric medians; GeCo sample-level rows when scores exist."""
    med = table_a3(df, by)
    rows = []
    for a, b in (
        ("flow", "e_med"),
        ("flow", "cemr"),
        ("e_med", "cemr"),
        ("e_med", "sf_gap"),
        ("cemr", "sf_gap"),
    ):
        rho, n = _spearman(med[a], med[b])
        rows.append(
            {"comparison": f"{a} vs {b}", "statistic": "model Spearman rho", "value": rho, "n": n}
        )
    geco = pd.to_numeric(df.get("geco_fused", pd.Series(dtype=float)), errors="coerce")
    if geco.notna().sum() >= 4:
        d = df[geco.notna()].copy()
        d["geco"] = geco[geco.notna()]
        d["stress"] = stress_rank(d)
        for c in ("e_med", "cemr", "sf_gap", "stress"):
            rho, n = _spearman(d["geco"], d[c])
            rows.append(
                {
                    "comparison": f"GeCo fused vs {c}",
                    "statistic": "sample Spearman rho",
                    "value": rho,
                    "n": n,
                }
            )
        q = len(d) // 4
        low_geco = d["geco"].rank(method="first") <= q
        high_geco = d["geco"].rank(method="first", ascending=False) <= q
        worst = {
            c: (
                pd.to_numeric(d[c], errors="coerce").rank(method="first", ascending=(c == "cemr"))
                <= q
            )
            for c in ("e_med", "cemr", "sf_gap")
        }
        best = {
            c: (
                pd.to_numeric(d[c], errors="coerce").rank(method="first", ascending=(c != "cemr"))
                <= q
            )
            for c in ("e_med", "cemr", "sf_gap")
        }
        any_worst = worst["e_med"] | worst["cemr"] | worst["sf_gap"]
        worst_stress = d["stress"].rank(method="first", ascending=False) <= q
        all_good = best["e_med"] & best["cemr"] & best["sf_gap"]
        rows += [
            {
                "comparison": "low GeCo with any worst-quartile diagnostic",
                "statistic": "count",
                "value": f"{int((low_geco & any_worst).sum())}/{int(low_geco.sum())}",
                "n": len(d),
            },
            {
                "comparison": "low GeCo with worst-quartile combined stress",
                "statistic": "count",
                "value": f"{int((low_geco & worst_stress).sum())}/{int(low_geco.sum())}",
                "n": len(d),
            },
            {
                "comparison": "high GeCo with all-three-good diagnostics",
                "statistic": "count",
                "value": f"{int((high_geco & all_good).sum())}/{int(high_geco.sum())}",
                "n": len(d),
            },
        ]
    return pd.DataFrame(rows)


#: the deformation-discipline warning (Sec. 3.2): a clip whose deformation energy and
#: static-vs-flexible gap both reach this quantile of the panel's active clips needs, as an outlier,
#: time-varying geometry
DISCIPLINE_QUANTILE = 0.9


def discipline_thresholds(df: pd.DataFrame, q: float = DISCIPLINE_QUANTILE) -> dict:
    """The panel's thresholds of the deformation-discipline warning: the ``q`` quantiles of E_deform
    and Delta_stat over its active clips (NaN where it has none)."""
    act = df[active(df)] if len(df) else df
    return {
        "quantile": q,
        **{
            c: float(pd.to_numeric(act[c], errors="coerce").quantile(q))
            if len(act)
            else float("nan")
            for c in ("e_deform", "sf_gap")
        },
    }


def discipline_flags(df: pd.DataFrame, q: float = DISCIPLINE_QUANTILE) -> pd.Series:
    """Active clips with both a high deformation energy and a large static-vs-flexible gap (each at
    least the panel's ``q`` quantile): "high deformation together with a large static reconstruction
    gap is an outlier-level warning that the clip may require nonphysical time-varying geometry"
    (Sec. 3.2).

    >>> d = pd.DataFrame({"active": True, "gated": True, "e_deform": [0.1] * 9 + [0.9],
    ...                   "sf_gap": [0.01] * 9 + [0.2]})
    >>> discipline_flags(d).tolist()[-2:]
    [False, True]
    """
    t = discipline_thresholds(df, q)
    num = {c: pd.to_numeric(df[c], errors="coerce") for c in ("e_deform", "sf_gap")}
    return (
        active(df)
        & (num["e_deform"] >= t["e_deform"])
        & (num["sf_gap"] >= t["sf_gap"])
        & (num["sf_gap"] > 0)
    )


def discipline_flagged(df: pd.DataFrame) -> pd.Series:
    """The clips whose own profile raised the deformation-discipline flag (the panel column collect
    writes; none in a panel collected before it)."""
    return (
        df[DISCIPLINE_FLAG].astype(bool)
        if DISCIPLINE_FLAG in df
        else pd.Series(False, index=df.index)
    )


def median_clip(g: pd.DataFrame, metric: str = "e_med") -> pd.Series:
    """The row of ``g`` at the (upper) median of ``metric``: a group's representative clip in the
    figures."""
    return (
        g.assign(_m=pd.to_numeric(g[metric], errors="coerce")).sort_values("_m").iloc[len(g) // 2]
    )


def table_a15(df: pd.DataFrame, by: str = "model") -> pd.DataFrame:
    """Non-exclusive failure breakdown: per model, clips that fail the gate or sit in the panel's
    worst quartile of E_med, the MedianGS flow residual (A15's "Med. flow", when the panel has it),
    CEMR, Delta_stat, deformation energy (and GeCo when present), and the clips with the
    deformation-discipline warning: the panel-relative one (:func:`discipline_flags`) and the
    profiles' own flag against their preset's fixed thresholds (``discipline_fixed``,
    :mod:`geot2v.metrics.discipline`)."""
    cols = ("e_med", "flow_med_residual", "cemr", "sf_gap", "e_deform")
    q = {
        c: pd.to_numeric(df[c], errors="coerce").quantile(0.25 if c == "cemr" else 0.75)
        for c in cols
        if c in df
    }
    geco = pd.to_numeric(df.get("geco_fused", pd.Series(np.nan, index=df.index)), errors="coerce")
    gq = geco.quantile(0.75) if geco.notna().any() else np.nan
    flags = discipline_flags(df)
    rows = []
    for key, g in df.groupby(by, sort=True):
        num = lambda c: pd.to_numeric(g[c], errors="coerce")
        cols = {
            "active_fail": int((gated(g) & ~active(g)).sum()),
            "med_err": int((num("e_med") >= q["e_med"]).sum()),
            **(
                {"med_flow": int((num("flow_med_residual") >= q["flow_med_residual"]).sum())}
                if "flow_med_residual" in q
                else {}
            ),
            "cemr": int((num("cemr") <= q["cemr"]).sum()),
            "sf_gap": int((num("sf_gap") >= q["sf_gap"]).sum()),
            "deform": int((num("e_deform") >= q["e_deform"]).sum()),
            "discipline": int(flags[g.index].sum()),
            "discipline_fixed": int(discipline_flagged(g).sum()),
        }
        if np.isfinite(gq):
            cols["geco"] = int((geco[g.index] >= gq).sum())
        top = sorted((k for k in cols if k != "active_fail"), key=lambda k: -cols[k])[:2]
        rows.append({by: key, **cols, "dominant": ", ".join(top)})
    return pd.DataFrame(rows)


def rank_stability(df: pd.DataFrame, metric: str = "e_med", by: str = "model") -> pd.DataFrame:
    """Spearman correlation of per-seed model rankings (active-clip medians) for each seed pair that
    shares at least three models (fewer give no ranking to compare; such pairs are left out)."""
    if "seed" not in df or df["seed"].nunique() < 2:
        return pd.DataFrame(columns=["seed_a", "seed_b", "rho", "n_models"])
    act = df[active(df)]
    per = act.groupby(["seed", by])[metric].median().unstack(0)
    seeds = list(per.columns)
    rows = []
    for i in range(len(seeds)):
        for j in range(i + 1, len(seeds)):
            rho, n = _spearman(per[seeds[i]], per[seeds[j]])
            if n >= 3:
                rows.append({"seed_a": seeds[i], "seed_b": seeds[j], "rho": rho, "n_models": n})
    return pd.DataFrame(rows, columns=["seed_a", "seed_b", "rho", "n_models"])
