"""``controlbench``: build, list, preview and validate the ControlBench stress-test suite."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from geot2v.cli import dispatch, positive, preset_arguments, run_spec
from geot2v.errors import InputError
from geot2v.io.atomic import read_json


def _build(a) -> int:
    from controlbench.suite import build_suite, load_spec

    spec = load_spec(a.spec)
    rows = build_suite(spec, a.out, real_root=a.real_root, workers=a.workers, progress=not a.quiet)
    from collections import Counter

    c = Counter(r["family"] for r in rows)
    print(f"built {len(rows)} clips into {a.out}: " + ", ".join(f"{k} {v}" for k, v in sorted(c.items())))
    print(real_line(read_json(Path(a.out) / "suite.json")["notes"].get("real", {})))
    return 0


def real_line(note: dict) -> str:
    """One line on a plan's public-real sub-trajectories: asked for, distinct available, planned."""
    if not note.get("requested"):
        return "public real: none asked for"
    if "distinct_available" not in note:
        return f"public real: {note.get('message', 'none')}"
    return (f"public real: {note['planned']} distinct sub-trajectories planned of {note['requested']} asked for; "
            f"{note['distinct_available']} distinct (source, start, stride) exist in {note['sources']} sources")


def _ls(a) -> int:
    from controlbench.scenes import PATH_FAMILIES, SCENE_KINDS, SPEEDS
    from controlbench.suite import PRESETS, load_spec, plan_jobs
    from controlbench.transforms import CONTROLS

    print("control families:")
    for c in CONTROLS.values():
        ps = ", ".join(f"{k}={v.default} [{v.lo},{v.hi}]" for k, v in c.params.items()) or "no parameters"
        print(f"  {c.name:16s} {'(qualitative) ' if c.qualitative else ''}{c.doc}; {ps}")
    print("scene kinds:  " + ", ".join(SCENE_KINDS))
    print("camera paths: " + ", ".join(PATH_FAMILIES) + "  speeds: " + ", ".join(SPEEDS))
    print("presets:")
    for p in PRESETS:
        s = load_spec(p)
        try:
            real = real_line(plan_jobs(s, real_root=a.real_root)[1].get("real", {}))
        except InputError as e:  # a spec that requires real sources where there are none
            real = f"public real: {e.problem}"
        print(f"  {p:14s} {s.description}\n  {'':14s} {real}")
    return 0


def _preview(a) -> int:
    from controlbench.preview import preview_suite

    for p in preview_suite(a.suite, a.out):
        print(p)
    return 0


def _validate(a) -> int:
    from controlbench.expectations import run_validation

    return run_validation(a.suite, run_spec(a), out=a.out, workers=a.workers, limit=a.limit, pack=a.pack,
                          first=a.first)


def _demo(a) -> int:
    """The main job on the embedded default: smoke suite -> validation (profiles every clip as a
    panel) -> report of that panel, vouched for by the validation it came with."""
    from pathlib import Path

    from controlbench.expectations import run_validation
    from controlbench.preview import preview_suite
    from controlbench.suite import build_suite, load_spec
    from geot2v.report.build import build_report

    out = Path(a.out)
    spec = load_spec(a.spec)
    rows = build_suite(spec, out / "suite", real_root=a.real_root, progress=not a.quiet)
    print(f"[1/3] built {len(rows)} clips into {out / 'suite'}")
    preview_suite(out / "suite")
    rc = run_validation(out / "suite", run_spec(a), out=out / "validate", workers=a.workers)
    print(f"[2/3] validation {'passed' if rc == 0 else 'FAILED'}: {out / 'validate' / 'validation.md'}")
    # a failed validation still gets its report, marked UNVALIDATED on every page (the exit status says it failed)
    rep = build_report(out / "validate", out / "report", validation=out / "validate" / "validation.json",
                       unvalidated=rc != 0)
    print(f"[3/3] report: {rep} and {rep.parent / 'index.html'}")
    return rc


def main(argv=None) -> int:
    """``controlbench``'s entry point: parse ``argv`` and run the command."""
    ap = argparse.ArgumentParser(prog="controlbench", description=__doc__)
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="build a suite from a preset name or a TOML spec")
    b.add_argument("spec", help="smoke | default | paper | path/to/spec.toml")
    b.add_argument("--out", required=True)
    b.add_argument("--real-root", default=None, help="override the spec's real.root")
    b.add_argument("--workers", type=positive(), default=1)
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(fn=_build)
    s = sub.add_parser("ls", help="list control families, scene kinds, paths, presets and their real sub-trajectories")
    s.add_argument("--real-root", default=None, help="override the specs' real.root")
    s.set_defaults(fn=_ls)
    p = sub.add_parser("preview", help="write a contact-sheet PNG per family")
    p.add_argument("suite")
    p.add_argument("--out", default=None)
    p.set_defaults(fn=_preview)
    v = sub.add_parser("validate", help="profile a built suite and check every metric expectation")
    v.add_argument("suite")
    preset_arguments(v, "smoke")
    v.add_argument("--out", required=True)
    v.add_argument("--workers", type=positive(), default=1)
    v.add_argument("--weights-dir", default=None)
    v.add_argument("--limit", type=positive(), default=None, help="profile at most N clips per family")
    v.add_argument("--first", type=positive(), default=None,
                   help="profile only the first N clips of the validation's manifest this time (resumable; "
                        "judging waits until every clip is done)")
    v.add_argument("--pack", type=positive(), default=1, help="clips whose fits train together (as `geot2v panel run`)")
    v.add_argument("--until", default=None,
                   help="profile every clip up to this stage and stop without judging (e.g. cameras on a CPU "
                        "machine; the same command without it resumes from the stage cache and judges)")
    v.set_defaults(fn=_validate)
    d = sub.add_parser("demo", help="the main job: build the smoke suite, validate it, write the report")
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--spec", default="smoke")
    preset_arguments(d, "smoke")
    d.add_argument("--workers", type=positive(), default=2)
    d.add_argument("--real-root", default=None)
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(fn=_demo)
    return dispatch(ap, argv)


if __name__ == "__main__":
    sys.exit(main())
