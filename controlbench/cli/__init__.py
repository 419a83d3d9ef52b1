"""``controlbench``: build, list, preview and validate the ControlBench stress-test suite.

One module per command (``controlbench.cli.<command>``: ``add`` builds its parser, ``run`` carries
it out); the shared arguments and error handling are ``geot2v.cli.common``'s.
"""

from __future__ import annotations

import argparse
import sys

from controlbench.cli import build, demo, ls, preview, validate
from geot2v.cli.common import dispatch

#: the commands, in the order ``--help`` lists them
COMMANDS = (build, ls, preview, validate, demo)


def main(argv=None) -> int:
    """``controlbench``'s entry point: parse ``argv`` and run the command."""
    ap = argparse.ArgumentParser(
        prog="controlbench", description=__doc__.splitlines()[0].replace("``", "")
    )
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="cmd", required=True)
    for command in COMMANDS:
        command.add(sub)
    return dispatch(ap, argv)


if __name__ == "__main__":
    sys.exit(main())
