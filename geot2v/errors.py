"""The project's typed errors. Every error raised for bad user input names the file or field."""

from __future__ import annotations

import signal


class GeoT2VError(Exception):
    """Base class of all errors this project raises on purpose."""


class InputError(GeoT2VError):
    """A file or directory given by the user cannot be used.

    >>> str(InputError("clip.mp4", "zero frames"))
    'clip.mp4: zero frames'
    """

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class SpecError(GeoT2VError):
    """A configuration or suite-spec field is unknown or out of range."""

    def __init__(self, field: str, problem: str, source: str | None = None):
        self.field = field
        self.problem = problem
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}field '{field}': {problem}")


class ShapeError(GeoT2VError, ValueError):
    """An array handed to a pure function has the wrong shape, dtype or range."""


class BackendUnavailable(GeoT2VError):
    """A backend's package or weights are missing. Never caught to fall back silently."""


class WeightsMissing(BackendUnavailable):
    """A pretrained checkpoint was not found or did not verify."""

    def __init__(self, name: str, filename: str, searched: list[str], expected: str, source: str):
        self.name = name
        self.filename = filename
        self.searched = searched
        msg = (
            f"weights for {name} not found: expected file '{filename}' ({expected}); "
            f"searched: {', '.join(searched) or '(nothing)'}; obtain it from {source} "
            f"and place it in $GEOT2V_WEIGHTS or pass --weights-dir"
        )
        super().__init__(msg)

    @classmethod
    def several(cls, errors: list[WeightsMissing]) -> WeightsMissing:
        """One error naming every missing or unverified file of ``errors``."""
        e = cls.__new__(cls)
        e.name = "; ".join(x.name for x in errors)
        e.filename = ", ".join(x.filename for x in errors)
        e.searched = [s for x in errors for s in x.searched]
        Exception.__init__(
            e,
            f"{len(errors)} weight files missing or not verified: "
            + " | ".join(f"({i}) {x}" for i, x in enumerate(errors, 1)),
        )
        return e


class NotValidated(GeoT2VError):
    """A model-panel report was asked for and no passing, powered validation of the panel's preset,
    config and code vouches for it: ``problem`` says why and what validates the preset.

    >>> e = NotValidated("run/panel.parquet", "no committed validation of preset offline")
    >>> str(e)  # doctest: +ELLIPSIS
    'run/panel.parquet: no committed validation of preset offline (or --unvalidated for a ...)'
    """

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(
            f"{self.path}: {problem} (or --unvalidated for a report that says on every page it is "
            "not validated)"
        )


class Stopped(GeoT2VError):
    """A run was asked to stop (SIGTERM, SIGINT): its workers were stopped and their clips recorded
    for a retry; the command exits with ``128 + signum``, as a process ended by that signal does.

    >>> e = Stopped(15)
    >>> e.exit_code
    143
    >>> str(e)  # doctest: +ELLIPSIS
    'stopped by signal 15 (SIGTERM); the clips in flight are recorded for a retry: run again ...'
    """

    def __init__(self, signum: int):
        self.signum = signum
        self.exit_code = 128 + signum
        super().__init__(
            f"stopped by signal {signum} ({signal.Signals(signum).name}); the clips in flight are "
            "recorded for a retry: run again to resume"
        )


class StageFailed(GeoT2VError):
    """A pipeline stage could not produce a result; carries the reason recorded in the profile and,
    where the stage found something worth showing (the cameras of a clip with unposed frames), its
    record."""

    def __init__(self, stage: str, reason: str, record=None):
        self.stage = stage
        self.reason = reason
        self.record = record
        super().__init__(f"stage '{stage}' failed: {reason}")
