"""CPU benchmark: what a panel spends per clip on one core, in its profiles and around them.

Runs the clips of ``bench_profile_cpu.clip_set`` as ``geot2v panel run --workers 1`` panels with
every numerical library on one thread, and reports per clip the panel's wall time, the profiles' own
time (``timings.total_s``, summed) and the difference: what starting and tearing down each clip's
worker costs (imports, process start, the panel's bookkeeping). ``--baseline TREE`` (a checkout of
other code) runs the same clips with that code too; to meet the same load, the clips are split in
halves run in the order new, old, old, new (``--baseline-first``: old, new, new, old, a second run
against the machine's drift). The JSON keeps every clip's stage timings and metrics; the metrics of
both codes are compared as ``bench_profile_cpu.py`` compares them (Spearman, median and largest
absolute change).

    python benchmarks/bench_panel_cpu.py --baseline /tmp/base --json benchmarks/panel_cpu.json
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from bench_profile_cpu import (
    METRICS,
    ONE_THREAD,
    ROOT,
    SHARED,
    STAGES,
    _git,
    _median,
    agreement,
    agreement_table,
    arguments,
    clip_set,
    run_header,
)

from geot2v.io.profiles import read_profile


def run_panel(clips: list[Path], ids: list[str], work: Path, preset: str, tree: Path) -> dict:
    """One panel of ``clips`` by the code of ``tree`` in a fresh folder: its wall time and each
    clip's stage timings and metrics."""
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    man = work / "manifest.csv"
    with open(man, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["clip_id", "path", "model"])
        w.writerows([cid, str(c), c.parent.name] for cid, c in zip(ids, clips))
    env = dict(os.environ, PYTHONPATH=str(tree), **ONE_THREAD)
    cmd = [sys.executable, "-m", "geot2v.cli", "panel", "run", str(man), "--preset", preset]
    cmd += ["--out", str(work / "run"), "--workers", "1"]
    t0 = time.perf_counter()
    rc = subprocess.run(cmd, env=env, cwd=tree, capture_output=True, text=True).returncode
    wall = time.perf_counter() - t0
    rows = {}
    for cid, c in zip(ids, clips):
        prof = read_profile(work / "run" / "clips" / cid / "profile.json")
        rows[cid] = {
            "clip": str(c.relative_to(SHARED)),
            "ok": prof.status.ok,
            "stages": {k: prof.timings.get(k) for k in STAGES},
            "metrics": {k: v for k, v in (prof.metrics or {}).items() if k in METRICS and _num(v)},
        }
    return {"rc": rc, "wall_s": wall, "clips": rows}


def _num(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def summary(runs: list[dict], n: int) -> dict:
    """Per clip: the panels' wall, the profiles' own time and the rest; stage medians."""
    clips = [r for run in runs for r in run["clips"].values()]
    wall = sum(run["wall_s"] for run in runs)
    own = sum(r["stages"]["total_s"] or 0.0 for r in clips)
    return {
        "clips": n,
        "wall_per_clip_s": wall / n,
        "profile_per_clip_s": own / n,
        "around_profile_per_clip_s": (wall - own) / n,
        "stage_medians": {k: _median(clips, "stages", k) for k in STAGES},
    }


def _aligned(new: list[dict], old: list[dict]) -> tuple[list[dict], list[dict]]:
    """The two codes' clips, in one order (by clip id), for :func:`bench_profile_cpu.agreement`."""
    a = {cid: r for run in new for cid, r in run["clips"].items()}
    b = {cid: r for run in old for cid, r in run["clips"].items()}
    ids = sorted(a.keys() & b.keys())
    return [a[c] for c in ids], [b[c] for c in ids]


def table(s: dict, base: dict | None) -> str:
    heads = ["part", "this code"] + (["baseline"] if base else [])
    lines = ["| " + " | ".join(heads) + " |", "|---" + "|---:" * (len(heads) - 1) + "|"]
    rows = [
        ("panel wall per clip", "wall_per_clip_s"),
        ("- the profile itself", "profile_per_clip_s"),
        ("- around it (worker start, imports, bookkeeping)", "around_profile_per_clip_s"),
    ]
    for label, k in rows:
        vals = [s[k]] + ([base[k]] if base else [])
        lines.append(f"| {label} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    for k in STAGES:
        vals = [s["stage_medians"][k]] + ([base["stage_medians"][k]] if base else [])
        lines.append(f"| median {k} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = arguments(__doc__, "/tmp/bench_panel_cpu")
    ap.add_argument(
        "--baseline-first",
        action="store_true",
        help="the order old, new, new, old (a second run against drift with the machine's load)",
    )
    a = ap.parse_args(argv)
    clips = clip_set(a.clips)
    ids = [f"c{i:02d}" for i in range(len(clips))]
    h = (len(clips) + 1) // 2
    halves = [(clips[:h], ids[:h]), (clips[h:], ids[h:])]
    work = Path(a.work)
    new, old = [], []
    for k, (cs, cid) in enumerate(halves):
        order = [("new", ROOT), ("old", a.baseline)]
        if (k == 1) != a.baseline_first:
            order.reverse()
        for tag, tree in order:
            if tree is None or not cs:
                continue
            r = run_panel(cs, cid, work / f"{tag}-{k}", a.preset, tree)
            (new if tag == "new" else old).append(r)
            print(f"{tag} half {k + 1}: {len(cs)} clips, {r['wall_s']:.1f} s", file=sys.stderr)
    out = {
        **run_header(a.preset),
        "summary": summary(new, len(clips)),
        "runs": new,
    }
    if a.baseline:
        out["baseline"] = {
            "git": _git(a.baseline),
            "summary": summary(old, len(clips)),
            "runs": old,
            "agreement": agreement(*_aligned(new, old)),
        }
    Path(a.json).write_text(json.dumps(out, indent=2) + "\n")
    print(table(out["summary"], out["baseline"]["summary"] if a.baseline else None))
    if a.baseline:
        print()
        print(agreement_table(out["baseline"]["agreement"]))
    ok = all(r["ok"] for run in new + old for r in run["clips"].values())
    return 0 if ok and all(run["rc"] == 0 for run in new + old) else 1


if __name__ == "__main__":
    raise SystemExit(main())
