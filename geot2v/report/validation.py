"""The read side of a ControlBench validation: its record, the verdict rule, and which panels it
vouches for.

``controlbench validate`` measures every expectation (n, pass rate, median effect, bootstrap bounds)
and asks :func:`verdict` for its status; a report reads the ``validation.json`` back with
:func:`read_validation`, which checks its form and recomputes every status and ``passed`` from the
numbers (a recorded verdict is never trusted), and :func:`vouches` decides whether it may stand
behind a panel: a passing, powered validation made by the same preset, backends, config hash and
stage versions. Committed validations form a registry (:func:`registry`) that a report searches when
it is given none.

Statuses: ``pass``, ``fail``, ``underpowered`` (fewer evaluable clips than the kind's least n),
``no_clips``, ``not_evaluable`` (clips, but no value), ``not_applicable`` (the expectation file says
this camera backend cannot judge it, and why), ``described`` (reported, never judged). A required
expectation blocks a validation unless it is ``pass`` or ``not_applicable``.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import pandas as pd

from geot2v.config import stage_versions_label
from geot2v.errors import InputError

VALIDATION_SCHEMA_VERSION = 2
STATUSES = (
    "pass",
    "fail",
    "underpowered",
    "no_clips",
    "not_evaluable",
    "not_applicable",
    "described",
)
# the statuses a required expectation may have in a passing validation
CLEARS = (
    "pass",
    "not_applicable",
)


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def verdict(
    kind: str,
    n: int,
    n_evaluable: int,
    min_n: int,
    pass_rate: float,
    rate: float,
    bound: float = float("nan"),
    direction: str = "",
    applicable: bool = True,
) -> str:
    """The status of one expectation from its numbers.

    ``bound`` is the one-sided 95% bootstrap bound of a paired expectation's median effect on the
    side that could refute it (the lower bound for ``direction = "higher"``, the upper for
    ``"lower"``): a paired claim passes only when its pass rate reaches ``rate`` *and* that bound
    lies on the claimed side of zero. ``compare`` and ``lowest`` carry their bootstrap share as
    ``pass_rate``; ``absolute`` its share of clips that satisfy the claim.

    >>> verdict("paired", 30, 30, 20, 0.9, 0.8, bound=0.01, direction="higher")
    'pass'
    >>> verdict("paired", 30, 30, 20, 0.9, 0.8, bound=-0.01, direction="higher")  # CI holds zero
    'fail'
    >>> verdict("paired", 5, 5, 20, 1.0, 0.8, bound=0.1, direction="higher")
    'underpowered'
    >>> verdict("absolute", 0, 0, 20, float("nan"), 1.0)
    'no_clips'
    """
    if kind == "describe":
        return "described"
    if not applicable:
        return "not_applicable"
    if n == 0:
        return "no_clips"
    if n_evaluable == 0 or not _finite(pass_rate):
        return "not_evaluable"
    if n_evaluable < min_n:
        return "underpowered"
    if pass_rate < rate:
        return "fail"
    if kind == "paired":
        if not _finite(bound):
            return "fail"
        return "pass" if (bound > 0 if direction == "higher" else bound < 0) else "fail"
    return "pass"


def holds(
    kind: str,
    pass_rate: float,
    rate: float,
    bound: float = float("nan"),
    direction: str = "",
    effect: float = float("nan"),
) -> bool:
    """Whether the measured direction agrees with the claim, whatever the n (what a small validation
    can show: the pipeline runs and the directions are sensible; it can never vouch). A paired claim
    on too few clips for a bootstrap bound is read from its median effect.

    >>> holds("paired", 1.0, 0.8, direction="higher", effect=0.02)
    True
    >>> holds("paired", 1.0, 0.8, -0.01, "higher")
    False
    """
    if kind == "paired" and not _finite(bound):
        bound = effect
    return verdict(kind, 1, 1, 1, pass_rate, rate, bound, direction) == "pass"


@dataclass(frozen=True)
class ExpectationResult:
    """One expectation judged on a validation's panel: its claim, the numbers, and the status."""

    id: str
    family: str
    metric: str
    kind: str
    claim: str
    required: bool
    rate: float
    min_n: int
    n: int = 0
    n_evaluable: int = 0
    pass_rate: float = float("nan")
    effect_median: float = float("nan")
    ci_lo: float = float("nan")  # two-sided 95% bootstrap interval of the effect
    ci_hi: float = float("nan")
    bound: float = float("nan")  # the one-sided 95% bound that could refute a paired claim
    direction: str = ""
    applicable: bool = True
    status: str = ""
    holds: bool = False  # the direction agrees with the claim (at any n)
    note: str = ""
    # kind-specific context (control and source medians, Cohen's d)
    extra: dict = field(default_factory=dict)

    def rejudged(self) -> ExpectationResult:
        """This result with its status and ``holds`` recomputed from its numbers."""
        return replace(
            self,
            status=verdict(
                self.kind,
                self.n,
                self.n_evaluable,
                self.min_n,
                self.pass_rate,
                self.rate,
                self.bound,
                self.direction,
                self.applicable,
            ),
            holds=self.kind != "describe"
            and holds(
                self.kind, self.pass_rate, self.rate, self.bound, self.direction, self.effect_median
            ),
        )

    def to_dict(self) -> dict:
        """The JSON form (one row of ``validation.json``'s ``expectations``)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class ValidationRecord:
    """What ``validation.json`` holds: the settings and code that made the panel, and every
    result."""

    preset: str
    backends: dict
    config_hash: str
    stage_versions: (
        dict  # stage -> version of the panel's profiles ({} when they disagree or are unknown)
    )
    code: dict  # package version and commit of the code that judged
    created: str
    n_clips: int
    expectations: tuple
    suite: str = ""
    suite_spec: dict | None = None
    split: dict | None = None
    expectations_file: str = ""
    panel: dict = field(default_factory=dict)
    table_a4: list = field(default_factory=list)
    schema_version: int = VALIDATION_SCHEMA_VERSION

    @property
    def blocking(self) -> list[ExpectationResult]:
        """The required expectations that keep this validation from passing."""
        return [r for r in self.expectations if r.required and r.status not in CLEARS]

    @property
    def passed(self) -> bool:
        """Every required expectation passed (or cannot be judged by this preset, by
        declaration)."""
        return not self.blocking

    @property
    def underpowered(self) -> list[str]:
        """The ids of required expectations judged on fewer clips than their least n."""
        return [r.id for r in self.blocking if r.status == "underpowered"]

    @property
    def failed(self) -> list[str]:
        """The ids of required expectations that failed or could not be judged at all."""
        return [r.id for r in self.blocking if r.status != "underpowered"]

    @property
    def not_evaluated(self) -> list[str]:
        """The ids of expectations this panel could not judge (no clips, not applicable)."""
        return [r.id for r in self.expectations if r.status in ("no_clips", "not_applicable")]

    def to_dict(self) -> dict:
        """The JSON form; ``passed`` and the blocking lists are written for readers, never read
        back."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["expectations"] = [r.to_dict() for r in self.expectations]
        return d | {
            "passed": self.passed,
            "failed_required": self.failed,
            "underpowered_required": self.underpowered,
            "not_evaluated": self.not_evaluated,
        }


_REQUIRED = {
    "preset": str,
    "backends": dict,
    "config_hash": str,
    "stage_versions": dict,
    "code": dict,
    "created": str,
    "n_clips": int,
    "expectations": list,
}
_ROW_REQUIRED = {
    "id": str,
    "family": str,
    "metric": str,
    "kind": str,
    "required": bool,
    "min_n": int,
    "n": int,
    "n_evaluable": int,
}


def _num(v):
    return float("nan") if v is None else v


def read_validation(path) -> ValidationRecord:
    """The validation at ``path``, its form checked (an :class:`InputError` naming the file and the
    first problem) and every status recomputed from its numbers."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, "validation file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(path, f"not a validation file ({type(e).__name__}: {e})") from None
    if not isinstance(doc, dict):
        raise InputError(
            path, f"not a validation file (a JSON {type(doc).__name__}, not an object)"
        )
    if doc.get("schema_version") != VALIDATION_SCHEMA_VERSION:
        raise InputError(
            path,
            f"validation schema version {doc.get('schema_version')!r}, this code reads "
            f"{VALIDATION_SCHEMA_VERSION} (made by older code: validate again)",
        )
    for k, t in _REQUIRED.items():
        if not isinstance(doc.get(k), t) or (t is int and isinstance(doc.get(k), bool)):
            raise InputError(path, f"validation field '{k}' missing or not a {t.__name__}")
    for k in ("camera", "flow"):
        if not isinstance(doc["backends"].get(k), str):
            raise InputError(path, f"validation field 'backends.{k}' missing or not a string")
    rows = []
    names = {f.name for f in fields(ExpectationResult)}
    for i, r in enumerate(doc["expectations"]):
        if not isinstance(r, dict):
            raise InputError(path, f"expectations[{i}] is not an object")
        for k, t in _ROW_REQUIRED.items():
            if not isinstance(r.get(k), t) or (t is int and isinstance(r.get(k), bool)):
                raise InputError(path, f"expectations[{i}].{k} missing or not a {t.__name__}")
        kw = {
            k: (
                _num(v)
                if k in ("pass_rate", "effect_median", "ci_lo", "ci_hi", "bound", "rate")
                else v
            )
            for k, v in r.items()
            if k in names
        }
        rows.append(ExpectationResult(**kw).rejudged())
    kw = {
        f.name: doc[f.name]
        for f in fields(ValidationRecord)
        if f.name in doc and f.name != "expectations"
    }
    return ValidationRecord(**kw, expectations=tuple(rows))


# ----------------------------------------------------------------------------------------- vouching
def panel_settings(df: pd.DataFrame) -> dict:
    """The settings a panel's finished clips were made with, each as the sorted list of values
    seen."""

    def seen(col):
        return sorted(set(df[col].astype(str)) - {"", "nan"}) if col in df else []

    return {
        "preset": seen("preset"),
        "camera": seen("camera_backend"),
        "flow": seen("flow_backend"),
        "config_hash": seen("config_hash"),
        "stage_versions": seen("stage_versions"),
    }


def mismatch(v: ValidationRecord, df: pd.DataFrame) -> str:
    """Why ``v`` was made with other settings or code than the panel ``df`` ('' when it was not)."""
    s = panel_settings(df)
    if (
        s["preset"] != [v.preset]
        or s["camera"] != [v.backends["camera"]]
        or s["flow"] != [v.backends["flow"]]
    ):
        return (
            f"it validates preset {v.preset} (cameras {v.backends['camera']}, "
            f"flow {v.backends['flow']}); this "
            f"panel used {'/'.join(s['preset']) or '?'} (cameras "
            f"{'/'.join(s['camera']) or '?'}, flow "
            f"{'/'.join(s['flow']) or '?'})"
        )
    if s["config_hash"] != [v.config_hash]:
        theirs = ", ".join(s["config_hash"]) or "?"
        return f"it ran with config {v.config_hash}, this panel with {theirs}"
    mine = stage_versions_label(v.stage_versions)
    if not v.stage_versions:
        return "it records no single set of stage versions (made by mixed or older code)"
    if s["stage_versions"] != [mine]:
        theirs = "; ".join(s["stage_versions"]) or "none recorded (profiles made by older code)"
        return f"it was made by other code (stage versions {mine}; this panel: {theirs})"
    return ""


def shortfall(v: ValidationRecord) -> str:
    """Why a validation with the right settings still cannot vouch ('' when it passed)."""
    if v.passed:
        return ""
    parts = []
    if v.failed:
        parts.append("it failed " + ", ".join(v.failed) + " (see its findings)")
    if v.underpowered:
        low = [
            f"{r.id} n={r.n_evaluable}<{r.min_n}" for r in v.blocking if r.status == "underpowered"
        ]
        parts.append("it is underpowered: " + ", ".join(low))
    return "; ".join(parts)


def vouches(v: ValidationRecord, df: pd.DataFrame) -> tuple[bool, str]:
    """Whether ``v`` vouches for the panel ``df``, and the reason when it does not."""
    why = mismatch(v, df) or shortfall(v)
    return not why, why


#: the project's root: a committed validation is named by its path inside the project
PROJECT = Path(__file__).resolve().parents[2]


def describe(path, v: ValidationRecord) -> str:
    """A validation's name in one line: path (inside the project relative to it, as every checkout
    has it), clips, date, commit."""
    commit = str(v.code.get("git", "?"))
    dirty = "-dirty" if commit.endswith("-dirty") else ""
    p = Path(path).resolve()
    name = p.relative_to(PROJECT) if p.is_relative_to(PROJECT) else path
    return f"{name} ({v.n_clips} clips, {v.created}, commit {commit[:12]}{dirty})"


# ---------------------------------------------------------------------------------------- rendering
def _fmt(v, spec: str = ".3g") -> str:
    return format(v, spec) if _finite(v) else ""


def verdict_line(v: ValidationRecord) -> str:
    """The validation's verdict in one Markdown sentence."""
    if v.passed:
        return "**Passed**: every required expectation passed on at least its least n of clips."
    parts = []
    if v.failed:
        parts.append("**failed**: " + ", ".join(v.failed))
    if v.underpowered:
        parts.append(
            "**underpowered** (too few clips to judge, so this validation can never vouch for a "
            "report): " + ", ".join(v.underpowered)
        )
    return "Not passed: " + "; ".join(parts) + "."


def expectations_markdown(v: ValidationRecord) -> str:
    """The verdict and one table row per expectation: n and its least, pass rate, effect with its
    95% interval, the one-sided bound, the status (``direction holds`` where an underpowered one
    agrees)."""
    md = [
        verdict_line(v)
        + (f" Not evaluated here: {', '.join(v.not_evaluated)}." if v.not_evaluated else ""),
        "",
        "A paired claim passes when its pass rate reaches "
        "the required rate and the one-sided 95% bootstrap "
        "bound of its median effect lies on the claimed "
        "side of zero; compare and lowest pass when the "
        "bootstrap share reaches it; every judged kind "
        "needs at least its least n of evaluable clips.",
        "",
        "| id | claim | n (least) | pass rate | required "
        "rate | median effect [95% CI] | one-sided bound | status |",
        "|---|---|---:|---:|---:|---|---:|---|",
    ]
    for r in v.expectations:
        eff = (
            f"{r.effect_median:.4g} [{_fmt(r.ci_lo)}, {_fmt(r.ci_hi)}]"
            if _finite(r.effect_median)
            else ""
        )
        status = r.status + (" (direction holds)" if r.holds and r.status == "underpowered" else "")
        judged = r.kind != "describe"
        md.append(
            f"| {r.id} | {r.claim} | {r.n_evaluable}/{r.n} ({r.min_n if judged else '-'}) | "
            f"{_fmt(r.pass_rate, '.2f')} | {r.rate if judged else '-'} | {eff} | {_fmt(r.bound)} | "
            f"{status}{' (' + r.note + ')' if r.note else ''} |"
        )
    return "\n".join(md)


def summary_lines(v: ValidationRecord) -> list[str]:
    """One line per expectation and the verdict, as ``controlbench validate`` prints them."""
    lines = []
    for r in v.expectations:
        if r.kind == "describe":
            lines.append(
                f"{r.status:>14s}  {r.id:34s} median={_fmt(r.effect_median)} n={r.n_evaluable}"
            )
            continue
        lines.append(
            f"{r.status:>14s}  {r.id:34s} rate={_fmt(r.pass_rate, '.2f') or '-'} (need {r.rate}) "
            f"n={r.n_evaluable}/{r.n} (least {r.min_n}) effect={_fmt(r.effect_median)} "
            f"[{_fmt(r.ci_lo)}, {_fmt(r.ci_hi)}]"
            f"{' (direction holds)' if r.holds and r.status != 'pass' else ''}"
        )
    return lines + [verdict_line(v).replace("**", "")]


# ----------------------------------------------------------------------------------------- registry
def registry_dirs() -> list[Path]:
    """Where committed validations are looked for: ``$GEOT2V_VALIDATIONS`` (folders,
    ``os.pathsep``-separated), then the project's ``reports/controlbench/`` beside the package."""
    env = [Path(p) for p in os.environ.get("GEOT2V_VALIDATIONS", "").split(os.pathsep) if p]
    return env + [PROJECT / "reports" / "controlbench"]


def registry(dirs: list[Path] | None = None) -> list[tuple[Path, ValidationRecord | None, str]]:
    """Every ``*/validation.json`` (or ``validation.json``) under the registry folders, read:
    (path, record, '') or (path, None, why it could not be read)."""
    out = []
    for d in dirs if dirs is not None else registry_dirs():
        for p in sorted({*d.glob("validation.json"), *d.glob("*/validation.json")}):
            try:
                out.append((p, read_validation(p), ""))
            except InputError as e:
                out.append((p, None, e.problem))
    return out


def find_vouching(
    df: pd.DataFrame, dirs: list[Path] | None = None
) -> tuple[Path | None, ValidationRecord | None, str]:
    """The committed validation that vouches for ``df`` (the most clips, then the newest), or
    (None, None, why none does: the closest candidate's reason)."""
    found = registry(dirs)
    good = [(p, v) for p, v, _ in found if v is not None and vouches(v, df)[0]]
    if good:
        p, v = max(good, key=lambda pv: (pv[1].n_clips, pv[1].created))
        return p, v, ""
    preset = "/".join(panel_settings(df)["preset"]) or "?"
    same = [(p, v) for p, v, _ in found if v is not None and v.preset == preset]
    if not same:
        where = ", ".join(str(d) for d in (dirs if dirs is not None else registry_dirs()))
        bad = sum(v is None for _, v, _ in found)
        unread = (
            f"; {bad} of them unreadable, e.g. "
            f"{found[[v is None for _, v, _ in found].index(True)][2]}"
            if bad
            else ""
        )
        return (
            None,
            None,
            f"no committed validation of preset {preset} (found {len(found)} in {where}{unread})",
        )
    p, v = max(same, key=lambda pv: (not mismatch(pv[1], df), pv[1].n_clips))
    return None, None, f"the committed {describe(p, v)} cannot vouch: {vouches(v, df)[1]}"


# ---------------------------------------------------------------------------------------- the plans
@dataclass(frozen=True)
class Plan:
    """How a preset is validated on the machines it is meant for: the suite spec, the command, its
    time."""

    spec: str
    command: str
    measured: str


#: (preset name, or its base name) -> the plan a refusal names
PLANS = {
    "smoke:camera=colmap": Plan(
        "estimated-cpu",
        "controlbench build estimated-cpu --out suite && "
        "controlbench validate suite --preset smoke "
        "--set camera=colmap --out validate --workers 2",
        "208 clips: about 61 min on 2 idle CPU cores (build 10 min, validate 51 min)",
    ),
    "smoke": Plan(
        "default-cpu",
        "controlbench build default-cpu --out suite && controlbench validate suite "
        "--preset smoke --out validate --workers 2",
        "not timed; its 6 clips a control family are below the least n of 20, so raise its counts",
    ),
    "offline": Plan(
        "default",
        "controlbench build default --out suite && controlbench validate suite "
        "--preset offline --out validate --workers 8",
        "GPU work: about 1-2 min per clip on one H100",
    ),
    "paper": Plan(
        "default",
        "controlbench build default --out suite && controlbench validate suite "
        "--preset paper --out validate --workers 8",
        "GPU work, with the paper's weights",
    ),
}


def plan_for(preset: str) -> Plan | None:
    """The plan for ``preset`` (a changed preset ``offline:train.tf32=True`` falls back to its
    base's)."""
    return PLANS.get(preset) or PLANS.get(preset.split(":", 1)[0])
