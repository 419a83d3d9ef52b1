"""``controlbench validate SUITE --out DIR``: profile a built suite and judge every metric
expectation."""

from __future__ import annotations

from pathlib import Path

from geot2v.cli.common import STAGES_FROM_HELP, positive, preset_arguments, run_spec, stages_from


def add(sub) -> None:
    """``controlbench validate``."""
    v = sub.add_parser("validate", help="profile a built suite and check every metric expectation")
    v.add_argument("suite")
    preset_arguments(v, "smoke")
    v.add_argument("--out", required=True)
    v.add_argument("--workers", type=positive(), default=1)
    v.add_argument("--weights-dir", default=None)
    v.add_argument(
        "--limit", type=positive(), default=None, help="profile at most N clips per family"
    )
    v.add_argument(
        "--first",
        type=positive(),
        default=None,
        help="profile only the first N clips of the validation's manifest this time (resumable; "
        "judging waits until every clip is done)",
    )
    v.add_argument(
        "--pack",
        type=positive(),
        default=1,
        help="clips whose fits train together (as `geot2v panel run`)",
    )
    v.add_argument(
        "--until",
        default=None,
        help="profile every clip up to this stage and stop without judging (e.g. cameras on a CPU "
        "machine; the same command without it resumes from the stage cache and judges)",
    )
    v.add_argument("--stages-from", default=None, metavar="RUN", help=STAGES_FROM_HELP)
    v.set_defaults(fn=run)


def run(a) -> int:
    """Profile the suite's clips as a panel and judge them (exit 0 passed, 1 a required expectation
    failed, 3 underpowered: nothing failed, but some were judged on fewer clips than their least
    n)."""
    from controlbench.expectations import run_validation  # startup
    from geot2v.report.validation import read_validation, summary_lines  # startup

    rc = run_validation(
        a.suite,
        run_spec(a),
        out=a.out,
        workers=a.workers,
        limit=a.limit,
        pack=a.pack,
        first=a.first,
        stages_from=stages_from(a.stages_from),
    )
    vj = Path(a.out) / "validation.json"
    if vj.exists() and not (a.until or a.first):
        print("\n".join(summary_lines(read_validation(vj))))
        print(f"wrote {vj} and {vj.with_name('validation.md')}")
    return rc
