"""``controlbench demo``: the main job on the embedded default, suite -> validation -> report."""

from __future__ import annotations

from pathlib import Path

from geot2v.cli.common import positive, preset_arguments, run_spec


def add(sub) -> None:
    """``controlbench demo``."""
    d = sub.add_parser(
        "demo", help="the main job: build the smoke suite, validate it, write the report"
    )
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--spec", default="smoke")
    preset_arguments(d, "smoke")
    d.add_argument("--workers", type=positive(), default=2)
    d.add_argument("--real-root", default=None)
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(fn=run)


def run(a) -> int:
    """The main job on the embedded default: smoke suite -> validation (profiles every clip as a
    panel) -> report of that panel, vouched for by the validation it came with."""
    from controlbench.expectations import FAILED, UNDERPOWERED, run_validation  # startup
    from controlbench.preview import preview_suite  # startup
    from controlbench.suite import build_suite, load_spec  # startup
    from geot2v.report.build import build_report  # startup

    out = Path(a.out)
    spec = load_spec(a.spec)
    rows = build_suite(spec, out / "suite", real_root=a.real_root, progress=not a.quiet)
    print(f"[1/3] built {len(rows)} clips into {out / 'suite'}")
    preview_suite(out / "suite")
    rc = run_validation(out / "suite", run_spec(a), out=out / "validate", workers=a.workers)
    from geot2v.report.validation import read_validation  # startup

    v = read_validation(out / "validate" / "validation.json")
    # the demo's job is done when every claim it could judge held: a smoke suite is underpowered by
    # design, and a family it has no clip of (no real data under the real root) is said, not a
    # failed claim
    done = all(r.status in ("underpowered", "no_clips") for r in v.blocking)
    said = {
        0: "passed",
        FAILED: "FAILED",
        UNDERPOWERED: "ran, every direction judged but on too few clips to vouch "
        "(underpowered, as a smoke suite is)",
    }
    missing = [r.id for r in v.blocking if r.status == "no_clips"]
    print(
        f"[2/3] validation {said[UNDERPOWERED] if done and rc != 0 else said.get(rc, rc)}: "
        f"{out / 'validate' / 'validation.md'}"
    )
    if missing:
        print(
            f"      not judged, no clips in this suite: {', '.join(missing)} "
            f"(give --real-root to include real data)"
        )
    # a validation that cannot vouch still gets its report, marked UNVALIDATED on every page
    rep = build_report(
        out / "validate",
        out / "report",
        validation=out / "validate" / "validation.json",
        unvalidated=rc != 0,
    )
    print(f"[3/3] report: {rep} and {rep.parent / 'index.html'}")
    return 0 if done else rc
