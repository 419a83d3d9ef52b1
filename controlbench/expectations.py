"""Metric-direction expectations as data, and ``controlbench validate``.

Expectations live in ``specs/expectations.toml`` (versioned). ``run_validation`` profiles every
clip of a built suite through the same panel runner as model panels (resumable, parallel),
evaluates each expectation with paired effect sizes and seeded bootstrap confidence intervals,
and writes ``validation.json``, an A4-style table and one figure per metric. The exit status is
non-zero when a required expectation fails. ``validation.json`` records the preset and backends
it was obtained with: the panel report checks it before it claims validated metrics.
"""

from __future__ import annotations

import dataclasses
import operator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import tomllib

from geot2v.errors import SpecError

EXPECTATIONS_FILE = Path(__file__).parent / "specs" / "expectations.toml"
_OPS = {"<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge, "==": operator.eq}
_KEYS = {"id", "family", "metric", "kind", "op", "value", "direction", "rate", "required", "claim", "cameras",
         "camera_failure", "other"}
KINDS = ("absolute", "paired", "compare", "lowest", "describe")
PROCEDURAL_SUFFIX = "_procedural"  # controlbench.suite: a control family drawn from procedural scenes


@dataclass(frozen=True)
class Expectation:
    """One metric-direction claim of the paper about a family (specs/expectations.toml explains the kinds)."""
    id: str
    family: str
    metric: str
    kind: str  # absolute | paired | compare | lowest | describe (see specs/expectations.toml)
    claim: str
    op: str = ""
    value: float | str = float("nan")  # a number, or a panel column: "flow_threshold" (the recorded preset's)
    direction: str = ""
    rate: float = 1.0
    required: bool = False
    cameras: str = ""  # evaluated only when the preset's camera backend matches (e.g. oracle)
    # a clip whose camera stage failed has no value; it counts as a failure ("fail"), or, where no
    # recoverable camera path is itself the expected outcome (a frozen clip under COLMAP), as a pass
    camera_failure: str = "fail"
    other: str = ""  # compare: the family whose paired effect this family's must exceed (or undercut)

    def for_family(self, family: str) -> Expectation:
        """This expectation judged on ``family`` (a control family's procedural twin: ``frozen_procedural``)."""
        if family == self.family:
            return self
        suffix = family[len(self.family):]
        return dataclasses.replace(self, family=family, id=family + self.id[len(self.family):],
                                   other=self.other + suffix if self.other else "")


def _reference(g, value) -> np.ndarray:
    """An absolute expectation's reference value for each clip of ``g``: the number, or the clip's value
    of the panel column it names (a threshold of the preset that profiled the clip, never a copy)."""
    if isinstance(value, str):
        if value not in g:
            return np.full(len(g), np.nan)
        return pd.to_numeric(g[value], errors="coerce").values
    return np.full(len(g), float(value))


def load_expectations(path=EXPECTATIONS_FILE) -> list[Expectation]:
    """The expectations of a TOML file (``specs/expectations.toml``), checked (typed errors naming the key)."""
    data = tomllib.loads(Path(path).read_text())
    if data.get("version") != 1:
        raise SpecError("version", f"expectations version must be 1, got {data.get('version')!r}", str(path))
    out = []
    for i, e in enumerate(data.get("expect", [])):
        unknown = set(e) - _KEYS
        if unknown:
            raise SpecError(f"expect[{i}].{sorted(unknown)[0]}", "unknown key", str(path))
        ex = Expectation(**e)
        if ex.kind not in KINDS:
            raise SpecError(f"expect[{i}].kind", f"unknown kind {ex.kind!r} (kinds: {', '.join(KINDS)})", str(path))
        if ex.kind == "compare" and not ex.other:
            raise SpecError(f"expect[{i}].other", "a compare expectation names the other family", str(path))
        if ex.kind == "absolute" and ex.op not in _OPS:
            raise SpecError(f"expect[{i}].op", f"unknown op {ex.op!r}", str(path))
        if ex.kind in ("paired", "compare") and ex.direction not in ("higher", "lower"):
            raise SpecError(f"expect[{i}].direction", "must be higher or lower", str(path))
        if ex.camera_failure not in ("fail", "pass"):
            raise SpecError(f"expect[{i}].camera_failure", "must be fail or pass", str(path))
        out.append(ex)
    return out


def _boot_median_ci(x: np.ndarray, seed: int = 0, n: int = 2000) -> tuple[float, float]:
    x = x[np.isfinite(x)]
    if len(x) < 2:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    m = np.median(x[rng.integers(0, len(x), (n, len(x)))], axis=1)
    return float(np.quantile(m, 0.025)), float(np.quantile(m, 0.975))


def _column(df, metric: str):
    """A metric column; booleans (active) and status flags (low_evidence, ...) as 0/1."""
    if metric == "active":
        return df["active"].astype(float)
    if metric in ("low_evidence", "under_acquired", "failed_camera_diagnostic", "camera_untrusted"):
        return df["flags"].astype(str).str.split(",").map(lambda f: float(metric in f))
    return df[metric]


_CAMERA_FREE = {"flow", "low_evidence"}  # measured before the camera stage


def evaluate(expectations: list[Expectation], df, camera_backend: str, seed: int = 0) -> list[dict]:
    """Evaluate every expectation on a collected ControlBench panel table."""
    import pandas as pd

    res = []
    present = set(df["family"].astype(str))
    todo = []
    for ex in expectations:  # each control expectation is judged on the family and on its procedural twin
        fams = [f for f in (ex.family, ex.family + PROCEDURAL_SUFFIX) if f in present] or [ex.family]
        todo += [ex.for_family(f) for f in fams]
    for ex in todo:
        g = df[df["family"] == ex.family]
        r = {**asdict(ex), "n": int(len(g)), "n_evaluable": 0, "pass_rate": float("nan"), "effect_median": float("nan"),
             "ci_lo": float("nan"), "ci_hi": float("nan"), "status": "", "note": ""}
        needs_other = ex.cameras == "estimated" and camera_backend == "oracle"
        if needs_other or (ex.cameras and ex.cameras not in ("estimated", camera_backend)):
            r.update(status="skipped", note=f"needs {ex.cameras} cameras; this run used {camera_backend}")
            res.append(r)
            continue
        if camera_backend == "oracle" and "gt_cameras" in g and ex.metric not in _CAMERA_FREE:
            # out of scope, not failures: oracle cameras exist only where the source has reference poses
            in_scope = g["gt_cameras"].astype(bool)
            n_out = int((~in_scope).sum())
            g = g[in_scope]
            if n_out:
                r["note"] = f"{n_out} clip(s) without reference cameras are out of scope for oracle cameras"
            r["n"] = int(len(g))
        vals = pd.to_numeric(_column(g, ex.metric), errors="coerce").values
        if ex.kind in ("compare", "lowest"):
            _judge_across(r, ex, df, g, vals, seed)
        elif ex.kind == "paired":
            col = _column(df, ex.metric).set_axis(df["clip_id"])
            bvals = pd.to_numeric(g["base_clip_id"].map(lambda b: col.get(b, np.nan)), errors="coerce").values
            d = vals - bvals
            ok = np.isfinite(d)
            r["n_evaluable"] = int(ok.sum())
            if ok.any():
                sign = 1 if ex.direction == "higher" else -1
                r["pass_rate"] = float(np.mean(sign * d[ok] > 0))
                r["effect_median"] = float(np.median(d[ok]))
                sd = float(np.std(d[ok], ddof=1)) if ok.sum() > 1 else float("nan")
                r["effect_d"] = float(np.mean(d[ok]) / sd) if sd and np.isfinite(sd) and sd > 0 else float("nan")
                r["ci_lo"], r["ci_hi"] = _boot_median_ci(d[ok], seed)
                r["control_median"], r["source_median"] = float(np.median(vals[ok])), float(np.median(bvals[ok]))
        else:
            ok = np.isfinite(vals)
            cam_failed = (g["failed_stage"].astype(str) == "cameras").values if "failed_stage" in g else np.zeros(len(g), bool)
            passes_failed = ex.kind == "absolute" and ex.camera_failure == "pass" and ex.metric not in _CAMERA_FREE
            judged = ok | (cam_failed & passes_failed)
            r["n_evaluable"] = int(judged.sum())
            if passes_failed and (cam_failed & ~ok).any():
                r["note"] = (r["note"] + "; " if r["note"] else "") + \
                    f"{int((cam_failed & ~ok).sum())} clip(s) without recoverable cameras count as passing"
            if ok.any():
                r["effect_median"] = float(np.median(vals[ok]))
                r["ci_lo"], r["ci_hi"] = _boot_median_ci(vals[ok], seed)
            if judged.any() and ex.kind == "absolute":
                # a clip whose metric could not be computed counts as a failure, not a pass (unless its
                # camera stage failed where that is the expected outcome: camera_failure = "pass")
                ref = _reference(g, ex.value)
                r["pass_rate"] = float(np.mean([_OPS[ex.op](v, t) if np.isfinite(v) else bool(cf and passes_failed)
                                                for v, t, cf in zip(vals, ref, cam_failed)]))
        if ex.kind == "describe":
            r["status"] = "described"
        elif r["n"] == 0:
            r["status"] = "no_clips"
        elif r["n_evaluable"] == 0:
            r["status"] = "not_evaluable"
        else:
            r["status"] = "pass" if r["pass_rate"] >= ex.rate else "fail"
        res.append(r)
    return res


def _qualitative(family: str) -> bool:
    """Whether ``family`` is a qualitative-only control (occlusion swap, shuffled: not in Table A4)."""
    from controlbench.transforms import CONTROLS

    c = CONTROLS.get(family.removesuffix(PROCEDURAL_SUFFIX))
    return bool(c and c.qualitative)


def paired_effects(df, family: str, metric: str) -> np.ndarray:
    """Control minus source values of ``metric`` for the clips of ``family`` (finite ones only)."""
    import pandas as pd

    col = pd.to_numeric(_column(df, metric), errors="coerce").set_axis(df["clip_id"])
    g = df[df["family"] == family]
    d = col[g["clip_id"]].values - g["base_clip_id"].map(lambda b: col.get(b, np.nan)).astype(float).values
    return d[np.isfinite(d)]


def _judge_across(r: dict, ex: Expectation, df, g, vals: np.ndarray, seed: int, n_boot: int = 2000) -> None:
    """``compare``: the median paired effect of ``ex.family`` exceeds (``direction = "higher"``) that of
    ``ex.other``; ``lowest``: the family's median of the metric is the lowest of every aggregated family of
    its kind (real-derived, or procedural). The pass rate is the fraction of seeded bootstrap resamples
    (clips resampled within each family) in which the claim holds; the effect is the difference of medians
    with its 95% bootstrap interval."""
    import pandas as pd

    rng = np.random.default_rng(seed)
    if ex.kind == "compare":
        a, b = paired_effects(df, ex.family, ex.metric), paired_effects(df, ex.other, ex.metric)
        groups, sign = [a, b], (1.0 if ex.direction == "higher" else -1.0)
        r["n_evaluable"] = int(len(a))
        r["note"] = f"against {ex.other} (n={len(b)})"
    else:
        proc = ex.family.endswith(PROCEDURAL_SUFFIX) or ex.family == "procedural_static"
        others = sorted(f for f in set(df["family"].astype(str)) - {ex.family}
                        if not _qualitative(f) and (f.endswith(PROCEDURAL_SUFFIX) or f == "procedural_static") == proc)
        a = vals[np.isfinite(vals)]
        rest = [pd.to_numeric(_column(df[df["family"] == f], ex.metric), errors="coerce").values for f in others]
        rest = [x[np.isfinite(x)] for x in rest]
        rest = [x for x in rest if len(x)]
        groups, sign = [a, *rest], -1.0
        r["n_evaluable"] = int(len(a))
        r["note"] = "against " + ", ".join(others)
    if len(groups[0]) == 0 or len(groups) < 2 or any(len(x) == 0 for x in groups[1:]):
        return

    def stat(gs):  # > 0 where the claim holds
        m = [np.median(x) for x in gs]
        return sign * (m[0] - (m[1] if ex.kind == "compare" else min(m[1:])))

    boots = np.array([stat([x[rng.integers(0, len(x), len(x))] for x in groups]) for _ in range(n_boot)])
    r["pass_rate"] = float(np.mean(boots > 0))
    r["effect_median"] = float(sign * stat(groups))
    r["ci_lo"], r["ci_hi"] = (float(v) for v in np.sort(sign * np.quantile(boots, [0.025, 0.975])))


def _a4_markdown(t) -> str:
    lines = ["| Family | n | Flow ↑ | MedGS err ↓ | CEMR ↑ | SF gap ↓ | Active % | paper n | paper Flow | "
             "paper MedGS LPIPS | paper CEMR | paper SF gap |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    f = lambda v, d: "" if not np.isfinite(v) else f"{v:.{d}f}"  # noqa: E731
    for _, r in t.iterrows():
        lines.append(f"| {r['family']} | {r['n']} | {f(r['flow'], 2)} | {f(r['e_med'], 3)} | {f(r['cemr'], 2)} | "
                     f"{f(r['sf_gap'], 3)} | {f(r['active_pct'], 0)} | {f(r['paper_n'], 0)} | {f(r['paper_flow'], 2)} | "
                     f"{f(r['paper_e_med'], 3)} | {f(r['paper_cemr'], 2)} | {f(r['paper_sf_gap'], 3)} |")
    return "\n".join(lines)


def _figures(df, out: Path):
    from geot2v.figures import metric_by_group

    paths = []
    for m in ("flow", "e_med", "cemr", "sf_gap", "turn", "e_deform"):
        metric_by_group(df, m, "family", out / f"family_{m}.png")
        paths.append(out / f"family_{m}.png")
    return paths


def _per_family(rows: list[dict], limit: int | None) -> list[dict]:
    """At most ``limit`` clips of each family, and the sources their controls were made from."""
    if not limit:
        return rows
    kept, count = [], {}
    for r in rows:
        count[r["family"]] = count.get(r["family"], 0) + 1
        if count[r["family"]] <= limit:
            kept.append(r)
    ids = {r["clip_id"] for r in kept}
    return kept + [r for r in rows if r["clip_id"] not in ids and any(k["base_clip_id"] == r["clip_id"] for k in kept)]


def run_validation(suite_dir, spec="smoke", out="validate", workers: int = 1, limit: int | None = None,
                   expectations_file=EXPECTATIONS_FILE, pack: int = 1, first: int | None = None) -> int:
    """Profile the suite as a panel into ``out`` (resumable) as ``spec`` says (a
    :class:`~geot2v.runspec.RunSpec` or a preset name), judge every expectation and write the
    validation; returns 0 when all required ones hold. The spec's ``until`` and ``first`` (profile only
    the manifest's first N clips) both return 0 without judging (a later run resumes and judges)."""
    import pandas as pd

    from geot2v.panel.manifest import manifest_from_layout, write_manifest
    from geot2v.panel.run import run_panel
    from geot2v.runspec import RunSpec

    spec = RunSpec.build(spec)
    suite_dir, out = Path(suite_dir), Path(out)
    exps = load_expectations(expectations_file)
    rows = _per_family(manifest_from_layout(suite=suite_dir), limit)
    out.mkdir(parents=True, exist_ok=True)
    write_manifest(rows, out / "manifest.csv")
    summary = run_panel(out / "manifest.csv", spec, out=out, workers=workers, pack=pack, limit=first)
    if spec.until or (first and first < len(rows)):  # nothing to judge yet: clips left on purpose
        print(f"profiled {summary['clips']} of {len(rows)} clips"
              f"{f' up to the {spec.until} stage' if spec.until else ''} into {out}; run again without "
              "--until/--first to finish and judge them")
        return 0
    df = pd.read_parquet(out / "panel.parquet")
    results = judge(exps, df, suite_dir, spec.preset.camera)
    report = _validation_record(spec, suite_dir, out, df, summary, results, expectations_file)
    render_validation(out, report, df)
    return 0 if report["passed"] else 1


def judge(exps: list[Expectation], df, suite_dir: Path, camera: str) -> list[dict]:
    """Every expectation's result on the panel table ``df`` of the suite at ``suite_dir``, whose clips
    were profiled with the ``camera`` backend."""
    from controlbench.suite import read_manifest

    # which clips carry reference cameras: without them the oracle backend has nothing to return
    has_cams = {r["clip_id"]: {"K", "T_w2c"} <= set(str(r.get("gt_fields", "")).split(",")) for r in read_manifest(suite_dir)}
    df["gt_cameras"] = df["clip_id"].map(lambda c: has_cams.get(c.split("/", 1)[-1], has_cams.get(c, True)))
    return evaluate(exps, df, camera)


def _validation_record(spec, suite_dir: Path, out: Path, df, summary: dict, results: list, expectations_file) -> dict:
    """``validation.json``: what was judged with which preset, backends and config, and the outcome.
    A family the suite does not contain (e.g. no real data on this machine) cannot be judged: it is
    listed as not evaluated; a clip whose metric could not be computed still fails."""
    from geot2v.io.atomic import read_json
    from geot2v.report.aggregate import table_a4

    p = spec.preset
    failed_required = [r["id"] for r in results if r["required"] and r["status"] in ("fail", "not_evaluable")]
    return {
        "preset": p.name, "backends": {"camera": p.camera, "flow": p.flow, "distance": p.primary},
        "config_hash": read_json(out / "run.json")["config_hash"], "suite": str(suite_dir),
        "suite_spec": read_json(suite_dir / "suite.json") if (suite_dir / "suite.json").exists() else None,
        "expectations_file": str(expectations_file), "n_clips": int(len(df)), "panel": summary,
        "passed": not failed_required, "failed_required": failed_required,
        "not_evaluated": [r["id"] for r in results if r["status"] in ("no_clips", "skipped")],
        "expectations": results, "table_a4": table_a4(df).to_dict(orient="records"),
    }


def render_validation(out: Path, report: dict, df) -> None:
    """``validation.json``, ``validation.md`` (Table A4, the expectations, the figures), ``table_a4.*``,
    and one line per expectation on stdout."""
    import pandas as pd

    from geot2v.io.atomic import write_bytes, write_json

    write_json(out / "validation.json", report)
    t, b, results = pd.DataFrame(report["table_a4"]), report["backends"], report["expectations"]
    failed, not_evaluated = report["failed_required"], report["not_evaluated"]
    md = [f"# ControlBench validation ({report['preset']} preset: cameras {b['camera']}, flow {b['flow']}, "
          f"distance {b['distance']})", "",
          f"Suite: `{report['suite']}` ({len(df)} clips). Required expectations: "
          + ("all pass." if not failed else f"**failed: {', '.join(failed)}**")
          + (f" Not evaluated here: {', '.join(not_evaluated)}." if not_evaluated else ""), "",
          "## Table A4 (medians per family)", "", _a4_markdown(t), "", "## Expectations", "",
          "| id | claim | n | pass rate | required rate | median effect [95% CI] | status |",
          "|---|---|---:|---:|---:|---|---|"]
    for r in results:
        pr = "" if not np.isfinite(r["pass_rate"]) else f"{r['pass_rate']:.2f}"
        eff = "" if not np.isfinite(r["effect_median"]) else f"{r['effect_median']:.4g} [{r['ci_lo']:.3g}, {r['ci_hi']:.3g}]"
        md.append(f"| {r['id']} | {r['claim']} | {r['n_evaluable']}/{r['n']} | {pr} | "
                  f"{r['rate'] if r['kind'] != 'describe' else '-'} | {eff} | {r['status']}"
                  f"{' (' + r['note'] + ')' if r['note'] else ''} |")
    figs = _figures(df, out)
    md += ["", "## Figures", ""] + [f"![{f.stem}]({f.name})" for f in figs]
    write_bytes(out / "validation.md", ("\n".join(md) + "\n").encode())
    write_bytes(out / "table_a4.md", (_a4_markdown(t) + "\n").encode())
    t.to_csv(out / "table_a4.csv", index=False)
    for r in results:
        print(f"{r['status']:>13s}  {r['id']:32s} rate={r['pass_rate']:.2f} (need {r['rate']}) n={r['n_evaluable']}/{r['n']}"
              if r["kind"] != "describe" else f"{r['status']:>13s}  {r['id']:32s} median={r['effect_median']:.3g}")
    print(f"wrote {out / 'validation.json'} and {out / 'validation.md'}")
