"""The records that travel between the layers: plain data, no behaviour beyond reading itself.

They sit at the bottom of the package (they import nothing of it), so a reader (``io``), a backend
(``camera``) and the pipeline can all speak of the same thing.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields, replace
from typing import ClassVar

import numpy as np

#: the status flags that say what the fair format had to do to a clip's input
#: (``stages.input_flags``)
INPUT_FLAGS = (
    "truncated_input",
    "short_input",
    "long_input",
    "upscaled_input",
    "cropped_input",
    "mixed_size_input",
)
# "static": the images do not change, so the camera did not move (one pose for all, no geometry)
FRAME_STATUS = ("registered", "registered_late", "interpolated", "held", "static", "unposed")


@dataclass
class Cameras:
    """A clip's cameras as every camera backend returns them.

    ``K`` (T,3,3) intrinsics in pixels (pixel centres at +0.5); ``T_w2c`` (T,3,4) OpenCV
    world-to-camera poses, NaN for a frame without one; ``frame_status[t]`` one of
    :data:`FRAME_STATUS`; ``points`` / ``colors`` the backend's sparse structure (the fit's
    initialisation); ``evidence`` the numbers that say how far to trust it (``camera_confidence``),
    ``provenance`` how it was made.
    """

    K: np.ndarray
    T_w2c: np.ndarray
    frame_status: list
    points: np.ndarray  # (N,3) float32
    colors: np.ndarray  # (N,3) uint8
    backend: str
    provenance: dict = field(default_factory=dict)
    evidence: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        """Frames of the clip."""
        return len(self.frame_status)

    @property
    def posed(self) -> np.ndarray:
        """Per frame: has a pose (registered, interpolated, held or static)."""
        return np.array([s != "unposed" for s in self.frame_status])

    @property
    def registered(self) -> np.ndarray:
        """Per frame: registered by the backend itself (not filled in)."""
        return np.array([s in ("registered", "registered_late") for s in self.frame_status])

    @property
    def ok(self) -> bool:
        """Every frame has a pose (a usable camera path)."""
        return bool(self.posed.all())

    def summary(self) -> CameraSummary:
        """What ``profile.json`` records of these cameras (no arrays)."""
        return CameraSummary(
            backend=self.backend,
            n_frames=self.n_frames,
            frac_registered=float(self.registered.mean()) if self.n_frames else 0.0,
            frac_posed=float(self.posed.mean()) if self.n_frames else 0.0,
            n_points=int(len(self.points)),
            frame_status=list(self.frame_status),
            evidence=self.evidence,
            provenance=self.provenance,
        )


# -------------------------------------------------------------------------------------- the profile
PROFILE_SCHEMA_VERSION = 1


class ProfileFormatError(ValueError):
    """A profile document without this schema's keys, or with keys it does not know (the message
    names them)."""


def _check_keys(d, known: set, required: set, where: str) -> None:
    """``d`` is an object holding every ``required`` key and no key outside ``known``."""
    if not isinstance(d, dict):
        raise ProfileFormatError(
            f"{where or 'the document'} is a {type(d).__name__}, not an object"
        )
    missing, unknown = sorted(required - set(d)), sorted(set(d) - known)
    if missing or unknown:
        raise ProfileFormatError(
            "; ".join(
                ([f"missing {', '.join(where + k for k in missing)}"] if missing else [])
                + ([f"unknown {', '.join(where + k for k in unknown)}"] if unknown else [])
            )
        )


def _names(cls) -> set:
    return {f.name for f in fields(cls)}


def _required(cls) -> set:
    """The fields of dataclass ``cls`` without a default."""
    return {f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING}


def _nan(x):
    """None (how NaN is written) read back as NaN; anything else as it is."""
    return math.nan if x is None else x


def _json_value(x):
    """Tuples as lists, recursively (the JSON form of a record's fields)."""
    if isinstance(x, (list, tuple)):
        return [_json_value(v) for v in x]
    if isinstance(x, dict):
        return {k: _json_value(v) for k, v in x.items()}
    return x


@dataclass(frozen=True)
class Status:
    """The status s of P(V, p): whether the profile is complete, which stages ran, what stopped it,
    and the flags and notes a reader of its numbers must see. ``retry``: a later run should do the
    clip again (unfinished, stopped, or its worker died); ``stopped_after``: the ``until`` stage;
    ``running``: the stage an unfinished record was written before (its run is under way, or was cut
    there)."""

    ok: bool = False
    completed: tuple = ()
    failed_stage: str | None = None
    reason: str | None = None
    skipped: tuple = ()
    flags: tuple = ()
    notes: tuple = ()
    stopped_after: str | None = None
    retry: bool | None = None
    traceback: str | None = None
    running: str | None = None

    def with_(self, flags=(), notes=()) -> Status:
        """This status with ``flags`` and ``notes`` appended."""
        return replace(self, flags=self.flags + tuple(flags), notes=self.notes + tuple(notes))

    def to_dict(self) -> dict:
        """The JSON form (the optional keys only when set)."""
        d = {
            "ok": self.ok,
            "completed": list(self.completed),
            "failed_stage": self.failed_stage,
            "reason": self.reason,
            "skipped": list(self.skipped),
            "flags": list(self.flags),
            "notes": list(self.notes),
        }
        d.update(
            {
                k: getattr(self, k)
                for k in ("stopped_after", "retry", "traceback", "running")
                if getattr(self, k) is not None
            }
        )
        return d


@dataclass(frozen=True)
class InputInfo:
    """What was read: the source path, its bytes' sha256 (None until read), and once ingested the
    fair format's record of what was done to it, the reader and the ground truth used."""

    source: str
    sha256: str | None = None
    fair_format: dict | None = None
    reader: str | None = None
    gt_path: str | None = None

    def to_dict(self) -> dict:
        """The JSON form (the ingest fields once the input was read)."""
        d = {"source": self.source, "sha256": self.sha256}
        if self.fair_format is not None:
            d.update(fair_format=self.fair_format, reader=self.reader, gt_path=self.gt_path)
        return d


@dataclass(frozen=True)
class Provenance:
    """How the numbers were made: preset (name, full config and its hash), resolved backends,
    package versions, weight hashes, seed, code (git and source hashes), device, torch threads, flow
    units."""

    preset: str
    preset_config: dict
    config_hash: str
    backends: dict
    versions: dict
    weights: dict
    seed: int
    git: str
    code_sha256: str
    device: str | None
    device_name: str
    torch_threads: int
    flow_units: dict | None = None
    stage_versions: dict | None = (
        None  # stage -> version of the code that made it (None: older profiles)
    )

    def to_dict(self) -> dict:
        """The JSON form (``flow_units`` once the flow stage ran, ``stage_versions`` where
        recorded)."""
        d = {
            f: getattr(self, f)
            for f in self.__dataclass_fields__
            if f not in ("flow_units", "stage_versions")
        }
        if self.stage_versions is not None:
            d["stage_versions"] = dict(self.stage_versions)
        return d if self.flow_units is None else {**d, "flow_units": self.flow_units}


@dataclass(frozen=True)
class GateResult:
    """The active gate's decision and its reasons (:func:`geot2v.trajectory.active_gate`): the
    profile's ``gate`` section."""

    active: bool
    flow_ok: bool
    turn_ok: bool
    camera_ok: bool
    reasons: tuple = ()

    def as_dict(self) -> dict:
        """The JSON form recorded in ``profile.json``."""
        return {
            "active": self.active,
            "flow_ok": self.flow_ok,
            "turn_ok": self.turn_ok,
            "camera_ok": self.camera_ok,
            "reasons": list(self.reasons),
        }

    @classmethod
    def from_dict(cls, d: dict) -> GateResult:
        """``as_dict``'s inverse (every key, no other: :class:`ProfileFormatError` naming it)."""
        _check_keys(d, _names(cls), _names(cls), "gate.")
        return cls(**{**d, "reasons": tuple(d["reasons"])})


class _Section:
    """A profile section as a typed record: its JSON form holds its fields (``to_dict``), read back
    strictly (``from_dict``: a missing or unknown key is a :class:`ProfileFormatError` naming
    it)."""

    def to_dict(self) -> dict:
        """The JSON form recorded in ``profile.json``."""
        return {f.name: _json_value(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_dict(cls, d: dict, where: str):
        """``to_dict``'s inverse; ``where`` names the section in an error."""
        _check_keys(d, _names(cls), _required(cls), where)
        return cls(**{k: _nan(v) if k in cls._NUMBERS else v for k, v in d.items()})

    _NUMBERS: ClassVar[tuple] = ()  # float fields whose NaN is written as null


@dataclass(frozen=True)
class Trajectory(_Section):
    """A5's descriptors of a camera path (turn, path per step, jitter, FOV range), or why there are
    none (:func:`geot2v.trajectory.trajectory_descriptors`): the profile's ``trajectory``
    section."""

    ok: bool
    reason: str = ""
    turn_deg: float = float("nan")  # Theta_s
    path_per_step: float = float("nan")  # l_s / (T-1), normalised units
    jitter: float = float("nan")  # rho_j
    hfov_range_deg: float = float("nan")
    scale: float = float("nan")
    sg_window: int = 0
    sg_order: int = 0
    centers_norm: list = field(default_factory=list)  # (T,3) raw, normalised
    centers_smooth: list = field(default_factory=list)  # (T,3)
    arc_points: list = field(default_factory=list)  # (10,3)
    hfov_deg: list = field(default_factory=list)  # (T,)

    _NUMBERS: ClassVar[tuple] = ("turn_deg", "path_per_step", "jitter", "hfov_range_deg", "scale")

    def as_dict(self) -> dict:
        """The JSON form (``to_dict``)."""
        return self.to_dict()


@dataclass(frozen=True)
class CameraSummary(_Section):
    """What the profile keeps of its cameras (:meth:`Cameras.summary`; no arrays): the ``cameras``
    section."""

    backend: str
    n_frames: int
    frac_registered: float
    frac_posed: float
    n_points: int
    frame_status: list
    evidence: dict
    provenance: dict

    _NUMBERS: ClassVar[tuple] = ("frac_registered", "frac_posed")


@dataclass(frozen=True)
class CemrSection(_Section):
    """CEMR's pairs, each pair's agreement, the flow backend and the renders' flow magnitudes, and
    the other flow backends' CEMR where asked (``backends``): the ``cemr`` section."""

    pairs: list
    per_pair: list
    flow_backend: str
    render_flow_mean_mag: list
    backends: dict | None = None

    def to_dict(self) -> dict:
        """The JSON form (``backends`` only where there are some)."""
        d = super().to_dict()
        if self.backends is None:
            del d["backends"]
        return d


@dataclass(frozen=True)
class FitSection(_Section):
    """The DeformableGS fit's history, timings, initial points, notes, training frames and final
    Gaussian count: the ``fit`` section."""

    history: list
    timings: dict
    n_init_points: int
    notes: dict
    train_frames: list
    n_gaussians: int


#: a profile's sections: the JSON forms of their stages' records, None until those ran
_SECTIONS = ("gate", "trajectory", "cameras", "cemr", "fit", "prompt_family", "video_evidence")
#: the sections read back as typed records
_TYPED = {
    "trajectory": Trajectory,
    "cameras": CameraSummary,
    "cemr": CemrSection,
    "fit": FitSection,
}


@dataclass(frozen=True)
class ClipProfile:
    """P(V, p) of one clip (paper Sec. 3.1) with its provenance: what ``profile.json`` holds.

    ``metrics`` maps the schema's metric names (``geot2v.schema.METRIC_FIELDS`` and the per-distance
    variants) to numbers (NaN: not computed, ``status.notes`` says why); ``per_frame`` maps names to
    per-frame lists; ``gate`` is the gate's :class:`GateResult`; the sections ``trajectory``,
    ``cameras``, ``cemr``, ``fit``, ``prompt_family`` and ``video_evidence`` (context descriptors,
    :mod:`geot2v.metrics.evidence`) are the JSON forms of their stages' records; each is None until
    its stage ran. Each stage's record adds its part (``apply``);
    :func:`geot2v.profile.write_profile` is the one writer.
    """

    clip_id: str
    input: InputInfo
    provenance: Provenance
    metrics: dict
    prompt: str | None = None
    per_frame: dict = field(default_factory=dict)
    status: Status = Status()
    gate: GateResult | None = None
    trajectory: Trajectory | None = None
    cameras: CameraSummary | None = None
    cemr: CemrSection | None = None
    fit: FitSection | None = None
    prompt_family: dict | None = None
    video_evidence: dict | None = None
    timings: dict = field(default_factory=dict)
    evaluation_frames: list | None = None
    schema_version: int = PROFILE_SCHEMA_VERSION

    def replace(self, **kw) -> ClipProfile:
        """This profile with fields changed."""
        return replace(self, **kw)

    def with_metrics(
        self, metrics: dict | None = None, per_frame: dict | None = None
    ) -> ClipProfile:
        """This profile with ``metrics`` and ``per_frame`` entries set."""
        return replace(
            self,
            metrics={**self.metrics, **(metrics or {})},
            per_frame={**self.per_frame, **(per_frame or {})},
        )

    def to_dict(self) -> dict:
        """The JSON form written as ``profile.json`` (``geot2v.schema.PROFILE_SCHEMA`` describes
        it)."""
        d = {
            "schema_version": self.schema_version,
            "clip_id": self.clip_id,
            "input": self.input.to_dict(),
            "prompt": self.prompt,
            "metrics": dict(self.metrics),
            "per_frame": _json_value(self.per_frame),
            "status": self.status.to_dict(),
            "gate": self.gate.as_dict() if self.gate else None,
            **{
                k: getattr(self, k).to_dict() if getattr(self, k) is not None else None
                for k in _TYPED
            },
            "prompt_family": self.prompt_family,
            "video_evidence": self.video_evidence,
            "timings": dict(self.timings),
            "provenance": self.provenance.to_dict(),
        }
        if self.evaluation_frames is not None:
            d["evaluation_frames"] = list(self.evaluation_frames)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ClipProfile:
        """A profile read back from its JSON form (``to_dict``'s inverse; null numbers as NaN). A
        missing or unknown key, here or in ``status``, ``input`` or ``provenance``, is a
        :class:`ProfileFormatError`."""
        _check_keys(
            d,
            _names(cls),
            {"schema_version", "clip_id", "input", "metrics", "status", "provenance"},
            "",
        )
        st, inp, pv = d["status"], d["input"], d["provenance"]
        _check_keys(st, _names(Status), {"ok"}, "status.")
        _check_keys(inp, _names(InputInfo), _required(InputInfo), "input.")
        _check_keys(pv, _names(Provenance), _required(Provenance), "provenance.")
        status = Status(
            **{
                **st,
                **{k: tuple(st.get(k) or ()) for k in ("completed", "skipped", "flags", "notes")},
            }
        )
        kw = {k: d.get(k) for k in _SECTIONS + ("prompt", "evaluation_frames")}
        kw["gate"] = GateResult.from_dict(kw["gate"]) if kw["gate"] is not None else None
        for k, cls_ in _TYPED.items():
            kw[k] = cls_.from_dict(kw[k], f"{k}.") if kw[k] is not None else None
        return cls(
            clip_id=d["clip_id"],
            input=InputInfo(**inp),
            provenance=Provenance(**pv),
            metrics={k: _nan(v) for k, v in d["metrics"].items()},
            per_frame=dict(d.get("per_frame") or {}),
            status=status,
            timings=dict(d.get("timings") or {}),
            schema_version=d["schema_version"],
            **kw,
        )
