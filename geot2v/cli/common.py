"""What every command line shares: number arguments, the preset arguments, the one RunSpec of a
command, and :func:`dispatch` (logging, typed errors as one line and exit status 2)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from geot2v.errors import GeoT2VError, InputError


def positive(kind=int, zero: bool = False):
    """An argparse type: a number of ``kind`` above 0 (at least 0 with ``zero``), else a one-line
    usage error.

    >>> positive()("3"), positive(float)("0.5")
    (3, 0.5)
    """

    def conv(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected {'an integer' if kind is int else 'a number'}, got {text!r}"
            )
        if not (v >= 0 if zero else v > 0) or v != v:
            raise argparse.ArgumentTypeError(f"must be {'>= 0' if zero else '> 0'}, got {text!r}")
        return v

    conv.__name__ = kind.__name__
    return conv


def preset_arguments(p, default: str) -> None:
    """``--preset NAME`` and repeatable ``--set FIELD=VALUE`` (one preset name results:
    presets.preset_spec)."""
    p.add_argument("--preset", default=default, help="paper | offline | smoke")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        dest="settings",
        help="change one preset setting, recorded in the preset's name and config hash "
        "(repeatable): e.g. --set train.tf32=true (TF32 deformation MLP), "
        "--set train.densify_grad_threshold=2e-4",
    )


STAGES_FROM_HELP = (
    "start every clip's stage cache from another run of the same clips (RUN/clips; hard links): "
    "the stages this run's settings leave alone are reused, e.g. the cameras and flow when only "
    "--set train.seed changes"
)


def stages_from(run) -> Path | None:
    """The ``clips`` folder of the run named by ``--stages-from`` (None without one); an
    :class:`~geot2v.errors.InputError` naming it when it has none."""
    if run is None:
        return None
    clips = Path(run) / "clips"
    if not clips.is_dir():
        raise InputError(run, "--stages-from: not a run folder (no clips/ in it)")
    return clips


def preset_name(a, *extra) -> str:
    """The canonical preset name of ``--preset`` with ``--set`` settings and ``extra`` ones."""
    from geot2v.presets import preset_spec  # startup

    return preset_spec(a.preset, list(a.settings) + [x for x in extra if x])


def run_spec(a, *extra):
    """The one :class:`~geot2v.runspec.RunSpec` of a command: ``--preset`` with ``--set`` and
    ``extra`` settings, ``--camera X`` as the setting ``camera=X``, and the weights folder, device
    and ``--until`` where the command has them."""
    from geot2v.runspec import RunSpec  # startup

    camera = getattr(a, "camera", None)
    return RunSpec.build(
        preset_name(a, *extra, camera and f"camera={camera}"),
        weights_dir=getattr(a, "weights_dir", None),
        device=getattr(a, "device", None),
        until=getattr(a, "until", None),
    )


def dispatch(ap: argparse.ArgumentParser, argv) -> int:
    """Parse ``argv`` and run the chosen sub-command (``fn`` of its parser): logging as ``-v`` says,
    and a :class:`GeoT2VError` (or the file system's refusal, an ``OSError`` naming its path) as one
    ``PROG: error: ...`` line on stderr and exit status 2. Both command lines end here."""
    a = ap.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if a.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return a.fn(a)
    except GeoT2VError as e:
        print(f"{ap.prog}: error: {e}", file=sys.stderr)
        return getattr(e, "exit_code", 2)
    # the file system refused (an output folder that is a file, no space, no permission)
    except OSError as e:
        where = e.filename or "?"
        print(f"{ap.prog}: error: {where}: {e.strerror or type(e).__name__}", file=sys.stderr)
        return 2
