"""Metric-direction expectations as data, and ``controlbench validate``.

Expectations live in ``specs/expectations.toml`` (versioned). ``run_validation`` profiles every
clip of a built suite through the same panel runner as model panels (resumable, parallel),
judges each expectation with the judge of its kind (:data:`JUDGES`: pure functions of the panel
table giving n, pass rate, paired effect and seeded bootstrap bounds), takes its status from the one
verdict rule (:func:`geot2v.report.validation.verdict`: below its least n an expectation is
``underpowered``, never ``pass``), and writes ``validation.json`` (a
:class:`~geot2v.report.validation.ValidationRecord`: preset, backends, config hash, stage versions,
code), ``validation.md``, an A4-style table and one figure per metric. A report reads it back
through :mod:`geot2v.report.validation`, which recomputes every verdict before it vouches.
"""

from __future__ import annotations

import dataclasses
import datetime
import logging
import operator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import tomllib

import geot2v
from controlbench.suite import read_manifest
from controlbench.transforms import CONTROLS
from geot2v.config import parse_stage_versions, stage_versions_label
from geot2v.errors import SpecError
from geot2v.figures import metric_by_group
from geot2v.io.atomic import read_json, write_bytes, write_json
from geot2v.panel.manifest import manifest_from_layout, write_manifest
from geot2v.report.aggregate import table_a4
from geot2v.report.validation import ExpectationResult, ValidationRecord, expectations_markdown
from geot2v.runspec import RunSpec

log = logging.getLogger(__name__)

EXPECTATIONS_FILE = Path(__file__).parent / "specs" / "expectations.toml"
_OPS = {"<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge, "==": operator.eq}
_KEYS = {
    "id",
    "family",
    "metric",
    "kind",
    "op",
    "value",
    "direction",
    "rate",
    "required",
    "claim",
    "cameras",
    "camera_failure",
    "other",
    "min_n",
    "not_applicable",
}
KINDS = ("absolute", "paired", "compare", "lowest", "highest", "describe")
PROCEDURAL_SUFFIX = (
    "_procedural"  # controlbench.suite: a control family drawn from procedural scenes
)


@dataclass(frozen=True)
class Expectation:
    """One metric-direction claim of the paper about a family (specs/expectations.toml explains the
    kinds)."""

    id: str
    family: str
    metric: str
    kind: str  # absolute | paired | compare | lowest | describe (see specs/expectations.toml)
    claim: str
    op: str = ""
    # a number, or a panel column: "flow_threshold" (the recorded preset's)
    value: float | str = float("nan")
    direction: str = ""
    rate: float = 1.0
    required: bool = False
    # the least number of evaluable clips it is judged on (0: the file's [power] default for its
    # kind); below it the status is "underpowered", never "pass"
    min_n: int = 0
    cameras: str = (
        ""  # judged only where the preset's camera backend matches (oracle, or estimated)
    )
    not_applicable: str = (
        ""  # why a preset of other cameras cannot judge it (required wherever `cameras` is set)
    )
    # a clip whose camera stage failed has no value; it counts as a failure ("fail"), or, where no
    # recoverable camera path is itself the expected outcome (a frozen clip under COLMAP), as a pass
    camera_failure: str = "fail"
    other: str = (
        ""  # compare: the family whose paired effect this family's must exceed (or undercut)
    )

    def for_family(self, family: str) -> Expectation:
        """This expectation judged on ``family`` (a control family's procedural twin:
        ``frozen_procedural``)."""
        if family == self.family:
            return self
        suffix = family[len(self.family) :]
        return dataclasses.replace(
            self,
            family=family,
            id=family + self.id[len(self.family) :],
            other=self.other + suffix if self.other else "",
        )

    def applies_to(self, camera_backend: str) -> bool:
        """Whether a run with ``camera_backend`` can judge this expectation."""
        if not self.cameras:
            return True
        return (
            camera_backend != "oracle"
            if self.cameras == "estimated"
            else camera_backend == self.cameras
        )


def _reference(g, value) -> np.ndarray:
    """An absolute expectation's reference value for each clip of ``g``: the number, or the clip's
    value of the panel column it names (a threshold of the preset that profiled the clip, never a
    copy)."""
    if isinstance(value, str):
        if value not in g:
            return np.full(len(g), np.nan)
        return pd.to_numeric(g[value], errors="coerce").values
    return np.full(len(g), float(value))


def load_expectations(path=EXPECTATIONS_FILE) -> list[Expectation]:
    """The expectations of a TOML file (``specs/expectations.toml``), checked (typed errors naming
    the key), each with its least n (its own ``min_n``, else the file's ``[power]`` default for its
    kind)."""
    data = tomllib.loads(Path(path).read_text())
    if data.get("version") != 1:
        raise SpecError(
            "version", f"expectations version must be 1, got {data.get('version')!r}", str(path)
        )
    power = data.get("power", {})
    for k in set(KINDS) - {"describe"}:
        if not isinstance(power.get(k), int) or power[k] < 1:
            raise SpecError(
                f"power.{k}",
                "the least n of every judged kind must be a positive integer",
                str(path),
            )
    out = []
    for i, e in enumerate(data.get("expect", [])):
        unknown = set(e) - _KEYS
        if unknown:
            raise SpecError(f"expect[{i}].{sorted(unknown)[0]}", "unknown key", str(path))
        ex = Expectation(**e)
        if ex.kind not in KINDS:
            raise SpecError(
                f"expect[{i}].kind",
                f"unknown kind {ex.kind!r} (kinds: {', '.join(KINDS)})",
                str(path),
            )
        if ex.kind == "compare" and not ex.other:
            raise SpecError(
                f"expect[{i}].other", "a compare expectation names the other family", str(path)
            )
        if ex.kind == "absolute" and ex.op not in _OPS:
            raise SpecError(f"expect[{i}].op", f"unknown op {ex.op!r}", str(path))
        if ex.kind in ("paired", "compare") and ex.direction not in ("higher", "lower"):
            raise SpecError(f"expect[{i}].direction", "must be higher or lower", str(path))
        if ex.camera_failure not in ("fail", "pass"):
            raise SpecError(f"expect[{i}].camera_failure", "must be fail or pass", str(path))
        if ex.cameras and not ex.not_applicable:
            raise SpecError(
                f"expect[{i}].not_applicable",
                "an expectation restricted to some cameras says why the others cannot judge it",
                str(path),
            )
        out.append(dataclasses.replace(ex, min_n=ex.min_n or power.get(ex.kind, 0)))
    return out


def _boot_medians(x: np.ndarray, seed: int, n: int = 2000) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.median(x[rng.integers(0, len(x), (n, len(x)))], axis=1)


def _column(df, metric: str):
    """A metric column; booleans (active) and status flags (low_evidence, ...) as 0/1."""
    if metric == "active":
        return df["active"].astype(float)
    if metric in ("low_evidence", "under_acquired", "failed_camera_diagnostic", "camera_untrusted"):
        return df["flags"].astype(str).str.split(",").map(lambda f: float(metric in f))
    return df[metric]


_CAMERA_FREE = {"flow", "low_evidence"}  # measured before the camera stage


def _values(g, metric: str) -> np.ndarray:
    return pd.to_numeric(_column(g, metric), errors="coerce").values


def paired_effects(df, family: str, metric: str) -> np.ndarray:
    """Control minus source values of ``metric`` for the clips of ``family`` (finite ones only)."""
    col = pd.to_numeric(_column(df, metric), errors="coerce").set_axis(df["clip_id"])
    g = df[df["family"] == family]
    d = (
        col[g["clip_id"]].values
        - g["base_clip_id"].map(lambda b: col.get(b, np.nan)).astype(float).values
    )
    return d[np.isfinite(d)]


# ------------------------------------------------------------------- one judge per expectation kind
# Each takes (expectation, the family's clips g, the whole panel df, seed) and returns the numbers
# of an ExpectationResult (n_evaluable, pass_rate, effect and its bounds, a note); none changes its
# inputs.
def _judge_absolute(ex: Expectation, g, df, seed: int) -> dict:
    """Each clip satisfies ``metric <op> value``; a clip with no value fails, unless its camera
    stage failed where that is the expected outcome (``camera_failure = "pass"``)."""
    vals = _values(g, ex.metric)
    ok = np.isfinite(vals)
    cam_failed = (
        (g["failed_stage"].astype(str) == "cameras").values
        if "failed_stage" in g
        else np.zeros(len(g), bool)
    )
    passes_failed = ex.camera_failure == "pass" and ex.metric not in _CAMERA_FREE
    judged = ok | (cam_failed & passes_failed)
    out = {"n_evaluable": int(judged.sum())}
    if passes_failed and (cam_failed & ~ok).any():
        out["note"] = (
            f"{int((cam_failed & ~ok).sum())} clip(s) without recoverable cameras count as passing"
        )
    if ok.sum() > 1:
        b = _boot_medians(vals[ok], seed)
        out.update(
            effect_median=float(np.median(vals[ok])),
            ci_lo=float(np.quantile(b, 0.025)),
            ci_hi=float(np.quantile(b, 0.975)),
        )
    elif ok.any():
        out["effect_median"] = float(np.median(vals[ok]))
    if judged.any():
        ref = _reference(g, ex.value)
        out["pass_rate"] = float(
            np.mean(
                [
                    _OPS[ex.op](v, t) if np.isfinite(v) else bool(cf and passes_failed)
                    for v, t, cf in zip(vals, ref, cam_failed)
                ]
            )
        )
    return out


def _judge_paired(ex: Expectation, g, df, seed: int) -> dict:
    """Each control moves the metric in ``direction`` against its own source clip; the median
    effect's one-sided 95% bootstrap bound must lie on that side of zero."""
    col = _column(df, ex.metric).set_axis(df["clip_id"])
    bvals = pd.to_numeric(
        g["base_clip_id"].map(lambda b: col.get(b, np.nan)), errors="coerce"
    ).values
    vals = _values(g, ex.metric)
    d = vals - bvals
    ok = np.isfinite(d)
    out = {"n_evaluable": int(ok.sum())}
    if not ok.any():
        return out
    sign = 1 if ex.direction == "higher" else -1
    out.update(
        pass_rate=float(np.mean(sign * d[ok] > 0)),
        effect_median=float(np.median(d[ok])),
        extra={
            "control_median": float(np.median(vals[ok])),
            "source_median": float(np.median(bvals[ok])),
        },
    )
    if ok.sum() > 1:
        b = _boot_medians(d[ok], seed)
        sd = float(np.std(d[ok], ddof=1))
        out["extra"]["effect_d"] = float(np.mean(d[ok]) / sd) if sd > 0 else float("nan")
        out.update(
            ci_lo=float(np.quantile(b, 0.025)),
            ci_hi=float(np.quantile(b, 0.975)),
            bound=float(np.quantile(b, 0.05 if sign > 0 else 0.95)),
        )
    return out


def _bootstrap_share(groups: list, stat, sign: float, seed: int, n_boot: int = 2000) -> dict:
    """A claim across families: the share of seeded bootstrap resamples (clips resampled within each
    group) in which ``stat > 0`` (the pass rate), and the effect ``sign * stat`` with its 95%
    interval."""
    rng = np.random.default_rng(seed)
    boots = np.array(
        [stat([x[rng.integers(0, len(x), len(x))] for x in groups]) for _ in range(n_boot)]
    )
    lo, hi = np.sort(sign * np.quantile(boots, [0.025, 0.975]))
    return {
        "pass_rate": float(np.mean(boots > 0)),
        "effect_median": sign * float(stat(groups)),
        "ci_lo": float(lo),
        "ci_hi": float(hi),
    }


def _judge_compare(ex: Expectation, g, df, seed: int) -> dict:
    """The family's median paired effect exceeds (``direction = "higher"``) or undercuts that of
    ``other``."""
    a, b = paired_effects(df, ex.family, ex.metric), paired_effects(df, ex.other, ex.metric)
    out = {"n_evaluable": int(len(a)), "note": f"against {ex.other} (n={len(b)})"}
    if not len(a) or not len(b):
        return out
    sign = 1.0 if ex.direction == "higher" else -1.0
    return out | _bootstrap_share(
        [a, b], lambda gs: sign * (np.median(gs[0]) - np.median(gs[1])), sign, seed
    )


def _judge_extreme(ex: Expectation, g, df, seed: int, sign: float) -> dict:
    """The family's median of the metric is the lowest (``sign = -1``) or highest (``+1``) of every
    aggregated family of its kind (real-derived, or procedural); the effect is the difference to the
    nearest other family's median."""
    proc = ex.family.endswith(PROCEDURAL_SUFFIX) or ex.family == "procedural_static"
    others = sorted(
        f
        for f in set(df["family"].astype(str)) - {ex.family}
        if not _qualitative(f)
        and (f.endswith(PROCEDURAL_SUFFIX) or f == "procedural_static") == proc
    )
    a = _values(g, ex.metric)
    a = a[np.isfinite(a)]
    rest = [_values(df[df["family"] == f], ex.metric) for f in others]
    rest = [x[np.isfinite(x)] for x in rest]
    rest = [x for x in rest if len(x)]
    out = {"n_evaluable": int(len(a)), "note": "against " + ", ".join(others)}
    if not len(a) or not rest:
        return out

    def stat(gs):  # > 0 where the claim holds
        m0, ms = np.median(gs[0]), [np.median(x) for x in gs[1:]]
        return m0 - max(ms) if sign > 0 else min(ms) - m0

    return out | _bootstrap_share([a, *rest], stat, sign, seed)


def _judge_lowest(ex: Expectation, g, df, seed: int) -> dict:
    """The family's median of the metric is the lowest of every aggregated family of its kind."""
    return _judge_extreme(ex, g, df, seed, -1.0)


def _judge_highest(ex: Expectation, g, df, seed: int) -> dict:
    """The family's median of the metric is the highest of every aggregated family of its kind."""
    return _judge_extreme(ex, g, df, seed, 1.0)


def _judge_describe(ex: Expectation, g, df, seed: int) -> dict:
    """Measured and reported, never judged."""
    vals = _values(g, ex.metric)
    vals = vals[np.isfinite(vals)]
    return {
        "n_evaluable": int(len(vals)),
        "effect_median": float(np.median(vals)) if len(vals) else float("nan"),
    }


JUDGES = {
    "absolute": _judge_absolute,
    "paired": _judge_paired,
    "compare": _judge_compare,
    "lowest": _judge_lowest,
    "highest": _judge_highest,
    "describe": _judge_describe,
}
assert set(JUDGES) == set(KINDS), "every expectation kind has one judge"


def _scope(ex: Expectation, g, camera_backend: str):
    """The clips of ``g`` that ``ex`` is judged on, and a note on those left out: with oracle
    cameras, clips without reference cameras are out of scope (nothing to return), not failures."""
    if camera_backend == "oracle" and "gt_cameras" in g and ex.metric not in _CAMERA_FREE:
        in_scope = g["gt_cameras"].astype(bool)
        n_out = int((~in_scope).sum())
        if n_out:
            return g[
                in_scope
            ], f"{n_out} clip(s) without reference cameras are out of scope for oracle cameras"
        return g[in_scope], ""
    return g, ""


def judge_one(ex: Expectation, df, camera_backend: str, seed: int = 0) -> ExpectationResult:
    """``ex`` judged on the panel table ``df`` of a run with ``camera_backend`` (pure)."""
    base = ExpectationResult(
        id=ex.id,
        family=ex.family,
        metric=ex.metric,
        kind=ex.kind,
        claim=ex.claim,
        required=ex.required,
        rate=ex.rate,
        min_n=ex.min_n,
        direction=ex.direction,
    )
    if not ex.applies_to(camera_backend):
        return dataclasses.replace(base, applicable=False, note=ex.not_applicable).rejudged()
    g, note = _scope(ex, df[df["family"] == ex.family], camera_backend)
    nums = JUDGES[ex.kind](ex, g, df, seed)
    note = "; ".join(x for x in (note, nums.pop("note", "")) if x)
    return dataclasses.replace(base, n=int(len(g)), note=note, **nums).rejudged()


def evaluate(
    expectations: list[Expectation], df, camera_backend: str, seed: int = 0
) -> list[ExpectationResult]:
    """Every expectation judged on a collected ControlBench panel table (each control expectation on
    the family and, where the suite has it, on its procedural twin)."""
    present = set(df["family"].astype(str))
    todo = []
    for ex in expectations:
        fams = [f for f in (ex.family, ex.family + PROCEDURAL_SUFFIX) if f in present] or [
            ex.family
        ]
        todo += [ex.for_family(f) for f in fams]
    return [judge_one(ex, df, camera_backend, seed) for ex in todo]


def _qualitative(family: str) -> bool:
    """Whether ``family`` is a qualitative-only control (occlusion swap, shuffled: not in Table
    A4)."""
    c = CONTROLS.get(family.removesuffix(PROCEDURAL_SUFFIX))
    return bool(c and c.qualitative)


def _a4_markdown(t) -> str:
    lines = [
        "| Family | n | Flow ↑ | MedGS err ↓ | CEMR ↑ | "
        "SF gap ↓ | Active % | paper n | paper Flow | "
        "paper MedGS LPIPS | paper CEMR | paper SF gap |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    f = lambda v, d: "" if not np.isfinite(v) else f"{v:.{d}f}"  # noqa: E731
    for _, r in t.iterrows():
        lines.append(
            f"| {r['family']} | {r['n']} | {f(r['flow'], 2)} "
            f"| {f(r['e_med'], 3)} | {f(r['cemr'], 2)} | "
            f"{f(r['sf_gap'], 3)} | {f(r['active_pct'], 0)} "
            f"| {f(r['paper_n'], 0)} | {f(r['paper_flow'], 2)} | "
            f"{f(r['paper_e_med'], 3)} | {f(r['paper_cemr'], 2)} | {f(r['paper_sf_gap'], 3)} |"
        )
    return "\n".join(lines)


def _figures(df, out: Path):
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
    return kept + [
        r
        for r in rows
        if r["clip_id"] not in ids and any(k["base_clip_id"] == r["clip_id"] for k in kept)
    ]


def run_validation(
    suite_dir,
    spec="smoke",
    out="validate",
    workers: int = 1,
    limit: int | None = None,
    expectations_file=EXPECTATIONS_FILE,
    pack: int = 1,
    first: int | None = None,
    stages_from=None,
) -> int:
    """Profile the suite as a panel into ``out`` (resumable) as ``spec`` says (a
    :class:`~geot2v.runspec.RunSpec` or a preset name), judge every expectation and write the
    validation. Returns :data:`PASSED` (0) when every required expectation passed, :data:`FAILED`
    (1) when one failed or could not be judged, :data:`UNDERPOWERED` (3) when none failed but some
    were judged on fewer clips than their least n (a validation that shows the directions, never one
    that vouches). The spec's ``until`` and ``first`` (profile only the manifest's first N clips)
    both return 0 without judging (a later run resumes and judges). ``stages_from``: another run's
    ``clips`` folder whose stage caches each clip starts from (as in
    :func:`geot2v.panel.run.run_panel`)."""
    from geot2v.panel.run import run_panel  # heavy

    spec = RunSpec.build(spec)
    suite_dir, out = Path(suite_dir), Path(out)
    exps = load_expectations(expectations_file)
    rows = _per_family(manifest_from_layout(suite=suite_dir), limit)
    out.mkdir(parents=True, exist_ok=True)
    write_manifest(rows, out / "manifest.csv")
    summary = run_panel(
        out / "manifest.csv",
        spec,
        out=out,
        workers=workers,
        pack=pack,
        limit=first,
        stages_from=stages_from,
    )
    if spec.until or (first and first < len(rows)):  # nothing to judge yet: clips left on purpose
        log.warning(
            "profiled %s of %s clips%s into %s; run again "
            "without --until/--first to finish and judge them",
            summary["clips"],
            len(rows),
            f" up to the {spec.until} stage" if spec.until else "",
            out,
        )
        return PASSED
    df = pd.read_parquet(out / "panel.parquet")
    results = judge(exps, df, suite_dir, spec.preset.camera)
    record = validation_record(spec, suite_dir, out, df, summary, results, expectations_file)
    render_validation(out, record, df)
    return exit_code(record)


PASSED, FAILED, UNDERPOWERED = 0, 1, 3


def exit_code(record: ValidationRecord) -> int:
    """``controlbench validate``'s exit status for ``record`` (:func:`run_validation`)."""
    return PASSED if record.passed else FAILED if record.failed else UNDERPOWERED


def judge(exps: list[Expectation], df, suite_dir: Path, camera: str) -> list[ExpectationResult]:
    """Every expectation's result on the panel table ``df`` of the suite at ``suite_dir``, whose
    clips were profiled with the ``camera`` backend (``df`` is not changed)."""
    # which clips carry reference cameras: without them the oracle backend has nothing to return
    has_cams = {
        r["clip_id"]: {"K", "T_w2c"} <= set(str(r.get("gt_fields", "")).split(","))
        for r in read_manifest(suite_dir)
    }
    gt = df["clip_id"].map(lambda c: has_cams.get(c.split("/", 1)[-1], has_cams.get(c, True)))
    return evaluate(exps, df.assign(gt_cameras=gt), camera)


def _panel_stage_versions(df) -> dict:
    """The one stage-version table of the panel's profiles ({} when they disagree or none is
    recorded)."""
    labels = (
        set(df["stage_versions"].astype(str)) - {"", "nan"} if "stage_versions" in df else set()
    )
    return parse_stage_versions(labels.pop()) if len(labels) == 1 else {}


def _split_of_suite(suite: dict) -> dict:
    """Which split a suite drew its real sources from, with its salt and each source's split and
    kind."""
    real = (suite.get("spec") or {}).get("real") or {}
    kinds = ((suite.get("notes") or {}).get("real") or {}).get("kinds") or {}
    return {
        "split": real.get("split", "all"),
        "salt": real.get("split_salt", ""),
        "sources": {
            k: {"split": v.get("split"), "kind": v.get("kind"), "distinct": v.get("distinct")}
            for k, v in sorted(kinds.items())
        },
    }


def validation_record(
    spec, suite_dir: Path, out: Path, df, summary: dict, results: list, expectations_file
) -> ValidationRecord:
    """What was judged, with which preset, backends, config and code, and the outcome. A family the
    suite does not contain cannot be judged: its required expectations have no clips and the
    validation does not pass; a clip whose metric could not be computed still fails."""
    from geot2v.profile import git_hash  # heavy

    p = spec.preset
    suite_json = suite_dir / "suite.json"
    return ValidationRecord(
        preset=p.name,
        backends={"camera": p.camera, "flow": p.flow, "distance": p.primary},
        config_hash=read_json(out / "run.json")["config_hash"],
        stage_versions=_panel_stage_versions(df),
        code={"package": geot2v.__version__, "git": git_hash()},
        created=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        n_clips=int(len(df)),
        expectations=tuple(results),
        suite=str(suite_dir),
        suite_spec=read_json(suite_json) if suite_json.exists() else None,
        split=_split_of_suite(read_json(suite_json)) if suite_json.exists() else None,
        expectations_file=str(expectations_file),
        panel=summary,
        table_a4=table_a4(df).to_dict(orient="records"),
    )


def render_validation(out: Path, record: ValidationRecord, df) -> None:
    """``validation.json``, ``validation.md`` (Table A4, the expectations with n, rate, effect, CI
    and power, the figures) and ``table_a4.*``."""
    write_json(out / "validation.json", record.to_dict())
    t, b = pd.DataFrame(record.table_a4), record.backends
    md = [
        f"# ControlBench validation ({record.preset} preset: "
        f"cameras {b['camera']}, flow {b['flow']}, "
        f"distance {b['distance']})",
        "",
        f"Suite: `{record.suite}` ({len(df)} clips); config {record.config_hash}; stage versions "
        f"{stage_versions_label(record.stage_versions) or '(mixed)'}; "
        f"code {record.code.get('git', '?')}; "
        f"{record.created}.",
        "",
        "## Table A4 (medians per family)",
        "",
        _a4_markdown(t),
        "",
        "## Expectations",
        "",
        expectations_markdown(record),
    ]
    figs = _figures(df, out)
    md += ["", "## Figures", ""] + [f"![{f.stem}]({f.name})" for f in figs]
    write_bytes(out / "validation.md", ("\n".join(md) + "\n").encode())
    write_bytes(out / "table_a4.md", (_a4_markdown(t) + "\n").encode())
    t.to_csv(out / "table_a4.csv", index=False)
