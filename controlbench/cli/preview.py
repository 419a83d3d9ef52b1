"""``controlbench preview SUITE``: one contact-sheet PNG per family of a built suite."""

from __future__ import annotations


def add(sub) -> None:
    """``controlbench preview``."""
    p = sub.add_parser("preview", help="write a contact-sheet PNG per family")
    p.add_argument("suite")
    p.add_argument("--out", default=None)
    p.set_defaults(fn=run)


def run(a) -> int:
    """Write the contact sheets; print their paths."""
    from controlbench.preview import preview_suite  # startup

    for p in preview_suite(a.suite, a.out):
        print(p)
    return 0
