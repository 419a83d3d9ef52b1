"""``geot2v``: profile clips, estimate cameras, describe trajectories, run panels, write reports.

One module per command (``geot2v.cli.<command>``: ``add`` builds its parser, ``run`` carries it
out); what they share is :mod:`geot2v.cli.common`. Heavy modules are imported only by the command
that needs them, so ``--help`` stays instant.
"""

from __future__ import annotations

import argparse
import sys

from geot2v.cli import cameras, panel, profile, report, schema, trajectory, weights
from geot2v.cli.common import dispatch

#: the commands, in the order ``--help`` lists them


COMMANDS = (profile, cameras, trajectory, weights, schema, panel, report)


def main(argv=None) -> int:
    """``geot2v``'s entry point: parse ``argv`` and run the command (exit status: 0 ok, 1 nothing
    usable, 2 a bad input named on one line)."""
    ap = argparse.ArgumentParser(
        prog="geot2v", description=__doc__.splitlines()[0].replace("``", "")
    )
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="cmd", required=True)
    for command in COMMANDS:
        command.add(sub)
    return dispatch(ap, argv)


if __name__ == "__main__":
    sys.exit(main())
