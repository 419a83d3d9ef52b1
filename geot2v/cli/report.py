"""``geot2v report RUN --out DIR``: the paper's tables and figures of a collected panel."""

from __future__ import annotations


def add(sub) -> None:
    """``geot2v report``: tables and figures of a collected panel."""
    rp = sub.add_parser("report", help="tables and figures from a collected panel")
    rp.add_argument("run")
    rp.add_argument("--out", required=True)
    rp.add_argument(
        "--validation", default=None, help="validation.json that must vouch for the preset"
    )
    rp.add_argument(
        "--unvalidated",
        action="store_true",
        help="write the report without a passing validation; every page, table and CSV says so",
    )
    rp.add_argument(
        "--geco",
        default=None,
        metavar="CSV",
        help="GeCo scores (clip_id, category, motion, depth, fused) for Table A12's GeCo block "
        "and A15",
    )
    rp.set_defaults(fn=run)


def run(a) -> int:
    """Build the report of a collected panel."""
    from geot2v.report.build import build_report  # startup

    p = build_report(a.run, a.out, validation=a.validation, unvalidated=a.unvalidated, geco=a.geco)
    print(f"wrote {p}")
    return 0
