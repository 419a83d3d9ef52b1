"""Declarative, versioned suite specs (TOML) and the suite builder.

A spec names the fair format, the procedural grid, the real sources and the control families
with their counts, strengths and seeds. ``build_suite`` turns it into a directory::

    OUT/suite.json            the resolved spec (what was built, with spec version)
    OUT/clips/<id>.mp4        every clip (H.264), optionally OUT/frames/<id>/000.png ...
    OUT/gt/<id>.npz           its ground truth (fields that are undefined are absent)
    OUT/meta/<id>.json        per-clip record: job key and content hashes (written last)
    OUT/manifest.parquet      one row per clip

Every clip is a deterministic function of (spec, source, seed). Rebuilding skips clips whose
record matches the job key and whose files still hash to the recorded values. The key holds
``BUILDER_VERSION``, bumped whenever the builder's output for the same spec changes.
"""

from __future__ import annotations

import difflib
import functools
import json
import logging
import multiprocessing
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import tomllib
from tqdm import tqdm

from controlbench import SPEC_VERSION
from controlbench.scenes import (
    PATH_FAMILIES,
    SCENE_KINDS,
    SPEEDS,
    PathSpec,
    RenderSpec,
    render_clip,
)
from controlbench.sources import (
    RealSource,
    SourceKind,
    Window,
    classify,
    discover_sources,
    distinct_windows,
    run_flow,
    split_of,
    subtrajectory_clip,
)
from controlbench.transforms import CONTROLS, get_control
from geot2v.clip import FairFormat
from geot2v.errors import InputError, SpecError
from geot2v.groundtruth import GroundTruth
from geot2v.io.atomic import (
    atomic_path,
    canonical_json,
    hash_obj,
    read_json,
    read_parquet_rows,
    safe_join,
    sha256_bytes,
    sha256_file,
    write_json,
)
from geot2v.io.video import CRF_RANGE, DEFAULT_CRF, write_mp4, write_png_folder
from geot2v.trajectory import GateConfig, trajectory_descriptors

log = logging.getLogger(__name__)
SPEC_DIR = Path(__file__).parent / "specs"
#: the named suite specs: every TOML file of ``specs/`` but the expectations
PRESETS = tuple(sorted(p.stem for p in SPEC_DIR.glob("*.toml") if p.stem != "expectations"))
PROCEDURAL_SUFFIX = (
    "_procedural"  # family of a control drawn from a procedural scene: "frozen_procedural"
)

# 2: real runs keep each frame once; 3: one job per distinct window; 4: controls keep scene points;
# 5: public-real runs are 49 distinct frames of continuous sources
BUILDER_VERSION = 6
_TOP_KEYS = {
    "version",
    "name",
    "description",
    "format",
    "render",
    "procedural",
    "real",
    "controls",
    "output",
}
_FORMAT_KEYS = {"n_frames", "fps", "size"}
_RENDER_KEYS = {"ss"}
_PROC_KEYS = {"scenes", "paths", "speeds", "seeds"}
_REAL_KEYS = {
    "root",
    "count",
    "strides",
    "seed",
    "required",
    "sources",
    "posed_only",
    "control_exclude",
    "split",
    "split_salt",
    "kinds",
    "single_sweep",
    "max_flow",
}
SPLITS = ("all", "calibration", "validation")
_CTRL_KEYS = {"family", "count", "params", "seed", "from"}
_OUT_KEYS = {"png", "crf"}


@dataclass(frozen=True)
class SuiteSpec:
    """A suite specification (specs/*.toml): scenes, paths, real sources and controls to build."""

    name: str
    version: int
    fmt: FairFormat
    render: RenderSpec
    procedural: dict
    real: dict
    controls: tuple
    png: bool = False
    crf: int = (
        DEFAULT_CRF  # the H.264 quality of every clip (x264's constant rate factor: lower is finer)
    )
    description: str = ""
    origin: str = ""

    def as_dict(self) -> dict:
        """The JSON form recorded in ``suite.json``."""
        return {
            "name": self.name,
            "version": self.version,
            "description": self.description,
            "format": {"n_frames": self.fmt.n_frames, "fps": self.fmt.fps, "size": self.fmt.size},
            "render": {"ss": self.render.ss},
            "procedural": self.procedural,
            "real": self.real,
            "controls": list(self.controls),
            "output": {"png": self.png, "crf": self.crf},
        }


def _check_keys(d: dict, allowed: set, where: str, origin: str):
    if not isinstance(d, dict):
        raise SpecError(where, f"must be a table, got {type(d).__name__}", origin)
    for k in d:
        if k not in allowed:
            near = difflib.get_close_matches(k, allowed, n=1)
            hint = f" (did you mean '{near[0]}'?)" if near else ""
            raise SpecError(
                f"{where}.{k}" if where else k,
                f"unknown key{hint}; allowed: {', '.join(sorted(allowed))}",
                origin,
            )


def with_crf(spec: SuiteSpec, crf: int, field_: str = "--crf") -> SuiteSpec:
    """``spec`` encoding at H.264 quality ``crf`` instead of its ``output.crf`` (checked like the
    spec's own)."""
    return replace(spec, crf=_int_in(crf, *CRF_RANGE, field_, None))


def _int_in(v, lo, hi, field_, origin):
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise SpecError(field_, f"must be an integer in [{lo}, {hi}], got {v!r}", origin)
    return v


def _float_in(v, lo, hi, field_, origin):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
        raise SpecError(field_, f"must be a number in [{lo}, {hi}], got {v!r}", origin)
    return float(v)


def _list_of(v, kind, field_, origin):
    if not isinstance(v, list) or not all(isinstance(x, kind) for x in v):
        raise SpecError(
            field_,
            f"must be a list of {'tables' if kind is dict else kind.__name__ + 's'}, got {v!r}",
            origin,
        )
    return v


def parse_spec(data: dict, origin: str = "<dict>") -> SuiteSpec:
    """Validate a spec dictionary. Unknown keys and out-of-range values are SpecErrors."""
    _check_keys(data, _TOP_KEYS, "", origin)
    version = data.get("version", SPEC_VERSION)
    if version != SPEC_VERSION:
        raise SpecError(
            "version", f"this build reads spec version {SPEC_VERSION}, got {version!r}", origin
        )
    f = data.get("format", {})
    _check_keys(f, _FORMAT_KEYS, "format", origin)
    fmt = FairFormat(
        n_frames=_int_in(f.get("n_frames", 49), 2, 1000, "format.n_frames", origin),
        fps=_float_in(f.get("fps", 8.0), 0.1, 240.0, "format.fps", origin),
        size=_int_in(f.get("size", 256), 16, 2048, "format.size", origin),
        temporal="uniform",
    )
    r = data.get("render", {})
    _check_keys(r, _RENDER_KEYS, "render", origin)
    render = RenderSpec(size=fmt.size, ss=_int_in(r.get("ss", 2), 1, 4, "render.ss", origin))
    proc = _parse_procedural(data.get("procedural", {}), origin)
    real = _parse_real(data.get("real", {}), origin)
    ctrls = _parse_controls(data.get("controls", []), origin)
    o = data.get("output", {})
    _check_keys(o, _OUT_KEYS, "output", origin)
    return SuiteSpec(
        name=str(data.get("name", "custom")),
        version=version,
        fmt=fmt,
        render=render,
        procedural=proc,
        real=real,
        controls=tuple(ctrls),
        png=bool(o.get("png", False)),
        crf=_int_in(o.get("crf", DEFAULT_CRF), *CRF_RANGE, "output.crf", origin),
        description=str(data.get("description", "")),
        origin=origin,
    )


def _parse_procedural(p: dict, origin: str) -> dict:
    """The spec's ``[procedural]`` table: scene kinds, path families, speeds and seeds, checked."""
    _check_keys(p, _PROC_KEYS, "procedural", origin)
    proc = {
        k: list(_list_of(p.get(k, d), str if k != "seeds" else int, f"procedural.{k}", origin))
        for k, d in (("scenes", []), ("paths", []), ("speeds", ["slow"]), ("seeds", [0]))
    }
    for key, known in (("scenes", SCENE_KINDS), ("paths", PATH_FAMILIES), ("speeds", SPEEDS)):
        for v in proc[key]:
            if v not in known:
                raise SpecError(
                    f"procedural.{key}", f"unknown value {v!r}; known: {', '.join(known)}", origin
                )
    for s in proc["seeds"]:
        _int_in(s, 0, 2**31 - 1, "procedural.seeds", origin)
    return proc


def _parse_real(re_: dict, origin: str) -> dict:
    """The spec's ``[real]`` table: where the sources are, how many runs at which strides, the
    split, the kinds decided by the spec, checked."""
    _check_keys(re_, _REAL_KEYS, "real", origin)
    real = {
        "root": str(re_.get("root", "")),
        "count": _int_in(re_.get("count", 0), 0, 100000, "real.count", origin),
        "strides": list(_list_of(re_.get("strides", [1, 2]), int, "real.strides", origin)),
        "seed": _int_in(re_.get("seed", 0), 0, 2**31 - 1, "real.seed", origin),
        "required": bool(re_.get("required", False)),
        "sources": list(_list_of(re_.get("sources", []), str, "real.sources", origin)),
        # only the sources with reference poses (a suite that measures cameras against them)
        "posed_only": bool(re_.get("posed_only", False)),
        # sources profiled as public real but never used as a control's base (a spec says why)
        "control_exclude": list(
            _list_of(re_.get("control_exclude", []), str, "real.control_exclude", origin)
        ),
        # which sources the suite draws from: the calibration split (choosing control strengths),
        # the validation split (judging them), or all (sources_split by a salted hash of the name)
        "split": str(re_.get("split", "all")),
        "split_salt": str(re_.get("split_salt", "controlbench-split-1")),
        # a source's kind where the spec decides it against the measured one: {name = "view_set"}
        "kinds": dict(re_.get("kinds", {})),
        # where a source has poses, only the runs whose true path is one sweep (its cumulative turn,
        # the gate's descriptor on the source's own cameras, within the gate's 360 deg) are public
        # real: a run that circles twice is no acquisition the gate should keep (see gt_turns)
        "single_sweep": bool(re_.get("single_sweep", True)),
        # a motion ceiling: only the runs whose apparent flow (``sources.run_flow``, px/frame at
        # 256^2) is at most this are public real; 0 keeps every run
        "max_flow": _float_in(re_.get("max_flow", 0.0), 0.0, 1000.0, "real.max_flow", origin),
    }
    if real["split"] not in SPLITS:
        raise SpecError(
            "real.split", f"must be one of {', '.join(SPLITS)}, got {real['split']!r}", origin
        )
    for k, v in real["kinds"].items():
        if v not in ("continuous", "view_set"):
            raise SpecError(f"real.kinds.{k}", f"must be continuous or view_set, got {v!r}", origin)
    for s in real["strides"]:
        _int_in(s, 1, 16, "real.strides", origin)
    return real


def _parse_controls(items, origin: str) -> list[dict]:
    """The spec's ``[[controls]]``: each family, count, parameters (checked by the family), seed and
    what it is drawn from."""
    ctrls = []
    for i, c in enumerate(_list_of(items, dict, "controls", origin)):
        where = f"controls[{i}]"
        _check_keys(c, _CTRL_KEYS, where, origin)
        if "family" not in c:
            raise SpecError(f"{where}.family", "missing", origin)
        try:
            ctrl = get_control(c["family"])
        except SpecError as e:
            raise SpecError(f"{where}.family", e.problem, origin) from None
        try:
            params = ctrl.resolve(c.get("params", {}), where=f"{where}.")
        except SpecError as e:
            raise SpecError(e.field, e.problem, origin) from None
        frm = c.get("from", "real")
        if frm not in ("all", "real", "procedural"):
            raise SpecError(
                f"{where}.from", f"must be all, real or procedural, got {frm!r}", origin
            )
        ctrls.append(
            {
                "family": ctrl.name,
                "count": _int_in(c.get("count", 1), 0, 100000, f"{where}.count", origin),
                "params": params,
                "seed": _int_in(c.get("seed", 0), 0, 2**31 - 1, f"{where}.seed", origin),
                "from": frm,
            }
        )
    return ctrls


def load_spec(name_or_path: str) -> SuiteSpec:
    """A preset name (smoke, default, paper) or a path to a TOML spec."""
    p = SPEC_DIR / f"{name_or_path}.toml" if name_or_path in PRESETS else Path(name_or_path)
    if not p.exists():
        raise InputError(p, f"suite spec not found (presets: {', '.join(PRESETS)})")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise InputError(p, f"not valid TOML ({e})") from None
    return parse_spec(data, origin=str(p))


# ------------------------------------------------------------------------------- jobs
@dataclass(frozen=True)
class Job:
    """One clip to build: its family, parameters and id."""

    clip_id: str
    family: str  # procedural_static | public_real | <control name>
    kind: str  # procedural | real | control
    params: dict = field(default_factory=dict)  # everything the clip depends on

    @property
    def key(self) -> str:
        """The content key of the clip (spec and builder versions, family, parameters): a changed
        builder rebuilds."""
        return hash_obj(
            {
                "v": SPEC_VERSION,
                "builder": BUILDER_VERSION,
                "family": self.family,
                "params": self.params,
            }
        )


def _slug(s: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_" else "-" for ch in s)


@functools.lru_cache(maxsize=256)
def source_kind(
    name: str, path: str, poses: str | None, order: str, override: str = ""
) -> SourceKind:
    """A source's kind and its measurements (read once per process)."""
    clip, gt = _load_source(path, poses, order)
    return classify(name, clip, gt, override)


def allocate(want: int, available: list[int]) -> list[int]:
    """``want`` items spread as evenly as possible over bins holding ``available`` each
    (water-filling).

    >>> allocate(10, [2, 50, 50]), allocate(100, [2, 3]), allocate(5, [4, 4, 4])
    ([2, 4, 4], [2, 3], [2, 2, 1])
    """
    got = [0] * len(available)
    left = want
    while left > 0:
        open_ = [i for i, a in enumerate(available) if got[i] < a]
        if not open_:
            break
        share = max(1, left // len(open_))
        for i in open_:
            take = min(share, available[i] - got[i], left)
            got[i] += take
            left -= take
            if left == 0:
                break
    return got


def quarter_cap(want: int, available: list[int]) -> int:
    """The most runs one source may give so that none holds more than a quarter of the runs planned
    (``want`` asked for, ``available`` in each source): the largest ``c`` with ``4 c`` at most
    ``min(want, sum(min(a, c)))``. With fewer than four sources no spread can meet the rule, and
    none is imposed.

    >>> quarter_cap(100, [19, 7, 7, 6, 3]), quarter_cap(100, [48, 23, 14, 9, 7, 6, 3])
    (7, 19)
    >>> quarter_cap(8, [50, 50, 50, 50]), quarter_cap(100, [30, 2, 1])
    (2, 100)
    """
    if len(available) < 4 or want < 4:
        return want
    ok = [
        c
        for c in range(1, max(available) + 1)
        if 4 * c <= min(want, sum(min(a, c) for a in available))
    ]
    return max(ok)


def real_sources(spec: SuiteSpec, real_root: str | None) -> tuple[Path, list[RealSource]]:
    """The real root and the sources a spec may draw from (``real.sources`` where it names them,
    those with poses under ``real.posed_only``)."""
    rr = spec.real
    root = Path(real_root or rr["root"] or ".")
    sources = discover_sources(root)
    if rr["sources"]:
        sources = [s for s in sources if s.name in rr["sources"]]
    if rr.get("posed_only"):
        sources = [s for s in sources if s.poses]
    return root, sources


@functools.lru_cache(maxsize=64)
def gt_turns(path: str, poses: str | None, order: str, windows: tuple) -> tuple | None:
    """The cumulative turn (deg; the gate's descriptor,
    :func:`geot2v.trajectory.trajectory_descriptors`) of each window's true camera path, ``windows``
    given as (start, stride, length) triples; None for a source without poses. A window the
    descriptor cannot read (missing poses) gets NaN."""
    _, gt = _load_source(path, poses, order)
    if not gt.has_cameras:
        return None
    out = []
    for start, stride, length in windows:
        T = gt.T_w2c[Window(start, stride, length).indices]
        out.append(trajectory_descriptors(T).turn_deg if np.isfinite(T).all() else float("nan"))
    return tuple(out)


@functools.lru_cache(maxsize=64)
def run_flows(path: str, poses: str | None, order: str, windows: tuple) -> tuple:
    """The apparent flow (``sources.run_flow``, px/frame at 256^2) of each window, given as (start,
    stride, length) triples."""
    clip, _ = _load_source(path, poses, order)
    return tuple(run_flow(clip.frames, Window(*w).indices) for w in windows)


def survey(spec: SuiteSpec, sources: list[RealSource], length: int) -> list[dict]:
    """Each source's kind, split and distinct sub-trajectories under ``spec`` (what ``ls`` and
    ``build`` show).

    With ``real.single_sweep`` a posed source keeps only the runs whose true path turns at most the
    gate's threshold (``multi_sweep`` counts the others): the public-real expectation asks whether
    the estimated cameras keep what the ground truth says is one camera sweep, and a run that
    circles the scene twice fails the gate by the paper's own rule, whatever the cameras. A source
    without poses keeps every run. With ``real.max_flow`` only the runs that move at most that fast
    (``too_fast`` counts the others; each kept run's flow in ``flows``): the paper's public real
    moves 2.66 px/frame, and its family relations were measured there."""
    rr = spec.real
    limit = GateConfig().turn_threshold
    out = []
    for si, src in enumerate(sources):
        k = source_kind(src.name, src.path, src.poses, src.order, rr["kinds"].get(src.name, ""))
        ws = (
            distinct_windows(k.n_frames, tuple(rr["strides"]), length, seed=rr["seed"] + si)
            if k.kind == "continuous"
            else []
        )
        turns = (
            gt_turns(
                src.path, src.poses, src.order, tuple((w.start, w.stride, w.length) for w in ws)
            )
            if ws and k.posed
            else None
        )
        n_multi = n_fast = 0
        if turns is not None and rr["single_sweep"]:
            keep = [w for w, t in zip(ws, turns) if not t > limit]
            n_multi, ws = len(ws) - len(keep), keep
        flows: tuple = ()
        if ws and rr["max_flow"] > 0:
            flows = run_flows(
                src.path, src.poses, src.order, tuple((w.start, w.stride, w.length) for w in ws)
            )
            keep = [(w, f) for w, f in zip(ws, flows) if f <= rr["max_flow"]]
            n_fast = len(ws) - len(keep)
            ws, flows = [w for w, _ in keep], tuple(f for _, f in keep)
        why = (
            ""
            if ws
            else (
                k.reason
                if k.kind != "continuous"
                else f"every run circles: its true turn over {limit:g} deg"
                if n_multi and not n_fast
                else f"every run moves faster than {rr['max_flow']:g} px/frame"
                if n_fast
                else f"too short: {k.n_frames} frames, fewer than {length} at stride "
                f"{min(rr['strides'])}"
            )
        )
        out.append(
            {
                "source": src,
                "kind": k,
                "split": split_of(src.name, rr["split_salt"]),
                "windows": ws,
                "flows": flows,
                "multi_sweep": n_multi,
                "too_fast": n_fast,
                "why_none": why,
            }
        )
    return out


def _source_note(row: dict) -> dict:
    """What a plan's note says of one surveyed source (``ls`` and ``build`` print it)."""
    flows = row["flows"]
    return {
        **row["kind"].to_dict(),
        "split": row["split"],
        "distinct": len(row["windows"]),
        "multi_sweep": row["multi_sweep"],
        "too_fast": row["too_fast"],
        "flow_range": [round(min(flows), 2), round(max(flows), 2)] if flows else [],
        "why_none": row["why_none"],
    }


def _real_jobs(spec: SuiteSpec, real_root: str | None, fmt: dict) -> tuple[list[Job], dict]:
    """Public-real jobs: ``real.count`` sub-trajectories of 49 distinct frames from the continuous
    sources of the spec's split, spread evenly and no source holding more than a quarter of them
    (fewer when fewer exist; the note says how many, and why each other source gives none)."""
    rr = spec.real
    note: dict[str, Any] = {"requested": rr["count"]}
    if rr["count"] <= 0:
        return [], note
    root, sources = real_sources(spec, real_root)
    if rr["sources"]:
        unknown = sorted(set(rr["sources"]) - {s.name for s in sources})
        if unknown and root.exists():
            note["unknown_sources"] = unknown
            log.warning("real sources not found under %s: %s", root, ", ".join(unknown))
    if not sources:
        msg = f"no real static sources under {root}"
        if rr["required"]:
            raise InputError(root, msg)
        log.warning("%s: building without public-real clips", msg)
        return [], {**note, "message": msg}
    rows = survey(spec, sources, fmt["n_frames"])
    used = [r for r in rows if r["windows"] and rr["split"] in ("all", r["split"])]
    cap = quarter_cap(rr["count"], [len(r["windows"]) for r in used])
    per = allocate(rr["count"], [min(len(r["windows"]), cap) for r in used])
    jobs = []
    for r, k in zip(used, per):
        src = r["source"]
        for w in r["windows"][:k]:
            cid = f"real__{_slug(src.name)}__s{w.stride}_{w.start:04d}{'r' if w.reverse else ''}"
            jobs.append(
                Job(
                    cid,
                    "public_real",
                    "real",
                    {
                        "source": src.name,
                        "path": src.path,
                        "poses": src.poses,
                        "order": src.order,
                        "start": w.start,
                        "stride": w.stride,
                        "length": w.length,
                        "reverse": w.reverse,
                        **fmt,
                    },
                )
            )
    distinct = sum(len(r["windows"]) for r in used)
    note.update(
        max_flow=rr["max_flow"],
        sources=len(used),
        distinct_available=distinct,
        planned=len(jobs),
        split=rr["split"],
        per_source={r["source"].name: k for r, k in zip(used, per)},
        kinds={r["source"].name: _source_note(r) for r in rows},
    )
    if len(jobs) < rr["count"]:
        note["message"] = (
            f"{rr['count']} public-real sub-trajectories asked for, {distinct} distinct ones (49 "
            f"frames, at most half shared, strides {rr['strides']}"
            + (f", moving at most {rr['max_flow']:g} px/frame" if rr["max_flow"] else "")
            + ") "
            f"exist in the {len(used)} continuous "
            f"sources of split {rr['split']} under {root}, "
            f"at most {cap} a source: {len(jobs)} planned"
        )
        log.warning(note["message"])
    return jobs, note


def plan_jobs(spec: SuiteSpec, real_root: str | None = None) -> tuple[list[Job], dict]:
    """All clip jobs of a spec, in a deterministic order, plus notes (e.g. missing real data)."""
    notes: dict[str, Any] = {}
    fmt = {"n_frames": spec.fmt.n_frames, "fps": spec.fmt.fps, "size": spec.fmt.size}
    base_jobs: list[Job] = []
    pr = spec.procedural
    for scene in pr["scenes"]:
        for path in pr["paths"]:
            for speed in pr["speeds"]:
                for seed in pr["seeds"]:
                    cid = f"proc__{scene}__{path}__{speed}__s{seed}"
                    base_jobs.append(
                        Job(
                            cid,
                            "procedural_static",
                            "procedural",
                            {
                                "scene": scene,
                                "path": path,
                                "speed": speed,
                                "seed": seed,
                                "ss": spec.render.ss,
                                **fmt,
                            },
                        )
                    )
    real_jobs, notes["real"] = _real_jobs(spec, real_root, fmt)
    bases = [j for j in real_jobs if j.params["source"] not in spec.real["control_exclude"]]
    pools = {"procedural": base_jobs, "real": bases, "all": bases + base_jobs}
    ctrl_jobs: list[Job] = []
    for c in spec.controls:
        pool = pools[c["from"]] or pools["all"]
        if not pool:
            notes.setdefault("controls", []).append(f"{c['family']}: no source clips")
            continue
        fam_salt = int(sha256_bytes(c["family"].encode())[:8], 16)
        rng = np.random.default_rng([c["seed"], fam_salt])
        order = rng.permutation(len(pool))
        for i in range(c["count"]):
            base = pool[order[i % len(pool)]]
            seed = int(c["seed"] * 100003 + i)
            cid = f"ctrl__{c['family']}__{base.clip_id}__s{seed}"
            # the paper's controls are real-derived; one drawn from a procedural scene is its own
            # family
            family = c["family"] if base.kind == "real" else f"{c['family']}{PROCEDURAL_SUFFIX}"
            ctrl_jobs.append(
                Job(
                    cid,
                    family,
                    "control",
                    {
                        "control": c["family"],
                        "params": c["params"],
                        "seed": seed,
                        "base": {
                            "clip_id": base.clip_id,
                            "family": base.family,
                            "kind": base.kind,
                            "params": base.params,
                        },
                    },
                )
            )
    return base_jobs + real_jobs + ctrl_jobs, notes


@functools.lru_cache(maxsize=4)
def _load_source(path: str, poses: str | None, order: str = "file"):
    return RealSource(Path(path).name, path, poses, order=order).load()


@functools.lru_cache(maxsize=8)
def _base_frames(kind: str, params_json: str):
    p = json.loads(params_json)
    if kind == "procedural":
        path = PathSpec(p["path"], p["speed"], p["n_frames"], seed=p["seed"])
        return render_clip(p["scene"], p["seed"], path, RenderSpec(p["size"], p["ss"]))
    clip, gt = _load_source(p["path"], p["poses"], p.get("order", "file"))
    w = Window(p["start"], p["stride"], p["length"], p["reverse"])
    fmt = FairFormat(p["n_frames"], p["fps"], p["size"], "uniform")
    frames, g = subtrajectory_clip(clip, gt, w.indices, fmt)
    return frames, g


def make_clip(job: Job) -> tuple[np.ndarray, GroundTruth]:
    """Frames and ground truth of one job (pure: same job, same bytes)."""
    if job.kind in ("procedural", "real"):
        return _base_frames(job.kind, canonical_json(job.params))
    b = job.params["base"]
    frames, gt = _base_frames(b["kind"], canonical_json(b["params"]))
    return get_control(job.params["control"])(frames, gt, job.params["params"], job.params["seed"])


def _record_ok(out: Path, job: Job, crf: int) -> bool:
    meta = out / "meta" / f"{job.clip_id}.json"
    if not meta.exists():
        return False
    try:
        rec = read_json(meta)
        return (
            rec.get("key") == job.key
            and rec.get("crf", DEFAULT_CRF) == crf
            and sha256_file(out / rec["video_path"]) == rec["sha256"]
            and sha256_file(out / rec["gt_path"]) == rec["gt_sha256"]
        )
    except (InputError, OSError, KeyError):
        return False


def build_one(job: Job, out: Path, fps: float, png: bool, crf: int) -> dict:
    """Build (or verify) one clip, encoded at quality ``crf``; returns its manifest row."""
    video_rel, gt_rel = f"clips/{job.clip_id}.mp4", f"gt/{job.clip_id}.npz"
    safe_join(out, video_rel)
    if not _record_ok(out, job, crf):
        frames, gt = make_clip(job)
        codec = write_mp4(out / video_rel, frames, fps, crf=crf)
        gt.save(out / gt_rel)
        if png:
            write_png_folder(out / "frames" / job.clip_id, frames)
        rec = {
            "clip_id": job.clip_id,
            "key": job.key,
            "family": job.family,
            "kind": job.kind,
            "params": job.params,
            "video_path": video_rel,
            "gt_path": gt_rel,
            "codec": codec,
            "crf": crf,
            "frames_sha256": sha256_bytes(frames.tobytes()),
            "sha256": sha256_file(out / video_rel),
            "gt_sha256": sha256_file(out / gt_rel),
            "n_frames": int(frames.shape[0]),
            "size": int(frames.shape[1]),
            "gt_fields": [k for k in ("K", "T_w2c", "depth", "flow") if getattr(gt, k) is not None],
            "gt_notes": gt.notes,
            "png_dir": f"frames/{job.clip_id}" if png else "",
        }
        write_json(out / "meta" / f"{job.clip_id}.json", rec)
    rec = read_json(out / "meta" / f"{job.clip_id}.json")
    p = job.params
    base = p.get("base", {})
    src = base.get("clip_id", p.get("source", ""))
    return {
        "clip_id": job.clip_id,
        "family": job.family,
        "kind": job.kind,
        "qualitative": bool(job.kind == "control" and CONTROLS[job.params["control"]].qualitative),
        "source": src,
        "base_clip_id": base.get("clip_id", ""),
        "scene": p.get("scene", base.get("params", {}).get("scene", "")),
        "camera_path": (
            p.get("path", "")
            if job.kind == "procedural"
            else base.get("params", {}).get("path", "")
            if base.get("kind") == "procedural"
            else ""
        ),
        "speed": p.get("speed", base.get("params", {}).get("speed", "")),
        "transform_params": canonical_json(p.get("params", {})) if job.kind == "control" else "{}",
        "seed": int(p.get("seed", 0)),
        "spec_version": SPEC_VERSION,
        "sha256": rec["sha256"],
        "frames_sha256": rec["frames_sha256"],
        "video_path": rec["video_path"],
        "gt_path": rec["gt_path"],
        "gt_fields": ",".join(rec["gt_fields"]),
        "png_dir": rec["png_dir"],
        "n_frames": rec["n_frames"],
        "size": rec["size"],
        "crf": int(rec.get("crf", DEFAULT_CRF)),
        "key": job.key,
    }


def write_manifest(rows: list[dict], path: Path) -> None:
    """Write the suite's manifest (parquet) atomically."""
    import pyarrow as pa  # heavy
    import pyarrow.parquet as pq  # heavy

    table = pa.Table.from_pylist(rows)
    with atomic_path(path, suffix=".parquet") as tmp:
        pq.write_table(table, tmp)


#: the most clips one build makes unless told otherwise (the paper's suite is 1,600; 10^6 seeds
#: would be a build of about 2 TB and 400 hours)
MAX_CLIPS = 20_000
# bytes per pixel-frame, measured on built suites (H.264 clips at 64-256 px: 0.2-0.4; ground truth
# with depth and flow, the procedural scenes and their controls: about 9; a real source's: almost
# nothing)
_VIDEO_BYTES, _DENSE_GT_BYTES, _SPARSE_GT_BYTES = 0.4, 9.5, 0.1


def estimate_bytes(jobs: list[Job], fmt: FairFormat) -> int:
    """About how many bytes a build of ``jobs`` writes (clips and ground truth), from measured
    rates."""
    px = fmt.n_frames * fmt.size * fmt.size
    dense = sum(
        1
        for j in jobs
        if j.kind == "procedural"
        or (j.kind == "control" and j.params["base"]["kind"] == "procedural")
    )
    return int(px * (len(jobs) * (_VIDEO_BYTES + _SPARSE_GT_BYTES) + dense * _DENSE_GT_BYTES))


def check_plan(jobs: list[Job], spec: SuiteSpec, out: Path, max_clips: int = MAX_CLIPS) -> int:
    """Refuse a plan over ``max_clips`` clips or larger than the free space at ``out`` (with half
    again as margin); returns its estimated size in bytes."""
    size = estimate_bytes(jobs, spec.fmt)
    if len(jobs) > max_clips:
        raise SpecError(
            "controls",
            f"the spec plans {len(jobs)} clips (about {size / 1e9:.1f} GB), over the cap of "
            f"{max_clips} (raise it with --max-clips if that is meant)",
            spec.origin,
        )
    probe = out
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if size * 1.5 > free:
        raise InputError(
            out,
            f"not enough free space: the build needs about {size / 1e9:.2f} GB "
            f"({len(jobs)} clips), {free / 1e9:.2f} GB are free",
        )
    return size


def build_suite(
    spec: SuiteSpec,
    out: str | os.PathLike,
    real_root: str | None = None,
    workers: int = 1,
    progress: bool = True,
    max_clips: int = MAX_CLIPS,
    announce=None,
) -> list[dict]:
    """Build every clip of ``spec`` under ``out``; returns the manifest rows. The plan is checked
    first (:func:`check_plan`: a cap on its clips, the free space) and handed to ``announce(n_clips,
    bytes)``; ``suite.json`` says ``complete: false`` until the last clip is built, and a build run
    again resumes (clips whose records match are kept)."""
    out = Path(out)
    jobs, notes = plan_jobs(spec, real_root)
    ids = [j.clip_id for j in jobs]
    if len(set(ids)) != len(ids):
        raise SpecError("controls", "the spec produces duplicate clip ids", spec.origin)
    size = check_plan(jobs, spec, out, max_clips)
    log.info(
        "building %d clips of %s (about %.2f GB) into %s", len(jobs), spec.name, size / 1e9, out
    )
    if announce is not None:
        announce(len(jobs), size)
    out.mkdir(parents=True, exist_ok=True)
    suite = {
        "spec": spec.as_dict(),
        "spec_version": SPEC_VERSION,
        "origin": spec.origin,
        "notes": notes,
        "n_clips": len(jobs),
        "estimated_bytes": size,
    }
    write_json(out / "suite.json", suite | {"complete": False})
    rows: list[dict] = []
    bar = tqdm(
        total=len(jobs), desc=f"controlbench build {spec.name}", disable=not progress, unit="clip"
    )
    if workers <= 1:
        for j in jobs:
            rows.append(build_one(j, out, spec.fmt.fps, spec.png, spec.crf))
            bar.update()
    else:
        # spawned, not forked: planning decoded the real sources here, and a fork inherits the
        # decoders' and OpenCV's thread-pool locks in whatever state they were (the workers then
        # wait on them forever)
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as ex:
            futs = [ex.submit(build_one, j, out, spec.fmt.fps, spec.png, spec.crf) for j in jobs]
            for f in futs:
                rows.append(f.result())
                bar.update()
    bar.close()
    write_manifest(rows, out / "manifest.parquet")
    write_json(out / "suite.json", suite | {"complete": True})
    return rows


def read_manifest(suite_dir: str | os.PathLike) -> list[dict]:
    """The rows of a built suite's manifest (typed errors naming the file; a build that stopped
    before its end is one, whatever manifest an earlier build left)."""
    p = Path(suite_dir) / "manifest.parquet"
    sj = Path(suite_dir) / "suite.json"
    if sj.exists() and read_json(sj).get("complete") is False:
        raise InputError(
            sj,
            "the build of this suite stopped before it finished: run the same controlbench build "
            "again to resume it",
        )
    if not p.exists():
        raise InputError(
            p, "no manifest.parquet: is this a built suite? (controlbench build SPEC --out DIR)"
        )
    return read_parquet_rows(p)
