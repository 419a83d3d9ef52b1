"""``controlbench build SPEC --out DIR``: a suite (clips, ground truth, manifest) from a preset or
TOML spec."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from geot2v.cli.common import positive
from geot2v.io.atomic import read_json


def add(sub) -> None:
    """``controlbench build``."""
    b = sub.add_parser("build", help="build a suite from a preset name or a TOML spec")
    b.add_argument("spec", help="smoke | default | paper | path/to/spec.toml")
    b.add_argument("--out", required=True)
    b.add_argument("--real-root", default=None, help="override the spec's real.root")
    b.add_argument("--workers", type=positive(), default=1)
    b.add_argument("--quiet", action="store_true")
    b.add_argument(
        "--crf",
        type=int,
        default=None,
        metavar="N",
        help="encode at H.264 quality N (x264 crf, 0-51) instead of the spec's output.crf "
        "(default 12): a second encode of the same clips, to see which verdicts move with the "
        "codec",
    )
    b.add_argument(
        "--max-clips",
        type=positive(),
        default=None,
        help="refuse a plan of more clips than this (default 20000)",
    )
    b.set_defaults(fn=run)


def run(a) -> int:
    """Build a suite; print its families and the line on its public-real sub-trajectories."""
    from controlbench.suite import MAX_CLIPS, build_suite, load_spec, with_crf  # startup

    spec = load_spec(a.spec)
    if a.crf is not None:
        spec = with_crf(spec, a.crf)

    def announce(n: int, size: int) -> None:  # the checked plan, before anything is built
        print(
            f"planned {n} clips of {spec.name}, about {size / 1e6:.0f} MB, into {a.out}", flush=True
        )

    rows = build_suite(
        spec,
        a.out,
        real_root=a.real_root,
        workers=a.workers,
        progress=not a.quiet,
        max_clips=a.max_clips or MAX_CLIPS,
        announce=announce,
    )
    c = Counter(r["family"] for r in rows)
    print(
        f"built {len(rows)} clips into {a.out}: "
        + ", ".join(f"{k} {v}" for k, v in sorted(c.items()))
    )
    print(real_line(read_json(Path(a.out) / "suite.json")["notes"].get("real", {})))
    return 0


def real_line(note: dict) -> str:
    """One line on a plan's public-real sub-trajectories: asked for, distinct available, planned."""
    if not note.get("requested"):
        return "public real: none asked for"
    if "distinct_available" not in note:
        return f"public real: {note.get('message', 'none')}"
    ceiling = f" moving at most {note['max_flow']:g} px/frame" if note.get("max_flow") else ""
    return (
        f"public real: {note['planned']} distinct sub-trajectories "
        f"planned of {note['requested']} asked for; "
        f"{note['distinct_available']} distinct ones (49 "
        f"frames, at most half shared){ceiling} exist in {note['sources']} "
        f"continuous sources (split {note.get('split', 'all')})"
    )


def source_lines(note: dict, slow: dict | None = None) -> list[str]:
    """One line per real source of a plan: kind, frames, split, distinct sub-trajectories, the
    measurements behind the kind, and why a source gives none; with ``slow`` (the note of a plan
    under a motion ceiling, ``real.max_flow``) also how many of the runs stay under it and how fast
    those move."""
    out = []
    for name, k in sorted(note.get("kinds", {}).items()):
        why = f"; none: {k['why_none']}" if k["why_none"] else ""
        multi = f" +{k['multi_sweep']} circling" if k.get("multi_sweep") else ""
        multi += f" +{k['too_fast']} too fast" if k.get("too_fast") else ""
        m = (slow or {}).get("kinds", {}).get(name, {})
        lo_hi = m.get("flow_range") or []
        motion = (
            f"; {m['distinct']} at most {slow['max_flow']:g} px/frame"
            + (f" ({lo_hi[0]:.1f}-{lo_hi[1]:.1f})" if lo_hi else "")
            if m and k["distinct"]
            else ""
        )
        out.append(
            f"  {name:28s} {k['kind']:10s} {k['n_frames']:4d} frames  {k['split']:11s} "
            f"{k['distinct']:3d} distinct{multi}  "
            f"(step ratio {k['continuity']:.2f}, largest step {k['break_ratio']:.1f}x"
            f"{', posed' if k['posed'] else ''}{', reordered' if k['reordered'] else ''}"
            f"{', kind set by the spec' if k['override'] else ''}){motion}{why}"
        )
    return out
