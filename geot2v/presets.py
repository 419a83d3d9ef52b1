"""Named presets: whole backend sets, so numbers stay comparable (docs/DESIGN.md).

========  ======================  ============  ==========================  ====================
preset    cameras                 flow          distance d (primary first)  Gaussians
========  ======================  ============  ==========================  ====================
paper     VGGT                    RAFT-Large    LPIPS-Alex, SSIM, PSNR      A6, 10k iterations
offline   COLMAP (global, prior)  Farneback     DSSIM, PSNR, L1 (+LPIPS)    A6, 10k iterations
smoke     oracle (ground truth)   Farneback     DSSIM, PSNR, L1             64^2, 240 iterations
========  ======================  ============  ==========================  ====================

A preset never falls back to another backend: ``paper`` checks its package and weights up front
and fails with the missing file's name. ``offline`` adds LPIPS only when its weights are present,
and records whether it did. The rasterizer ``auto`` resolves to gsplat on a CUDA device with
gsplat installed, to the compiled CPU kernel (``cpu``) on the CPU, else the PyTorch reference; the
resolved choice is recorded in every profile and keys the fit and its renders.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
from dataclasses import dataclass, field
from typing import ClassVar

from geot2v.camera import BACKENDS as CAMERAS
from geot2v.clip import FairFormat
from geot2v.config import LABEL, RESULT, Later
from geot2v.errors import SpecError
from geot2v.flow import BACKENDS as FLOWS
from geot2v.metrics.discipline import SMOKE_DISCIPLINE, DisciplineConfig
from geot2v.registry import check
from geot2v.splat.render import BACKENDS as _RASTERIZERS
from geot2v.splat.train import TrainConfig
from geot2v.trajectory import GateConfig

RASTERIZERS = dict.fromkeys(("auto", *_RASTERIZERS))  # auto: see the module's docstring


@dataclass(frozen=True)
class Preset:
    """A whole backend set with its settings (presets.py's table); its hash names its results."""

    name: str
    description: str
    camera: str
    camera_config: dict = field(default_factory=dict)
    flow: str = "farneback"
    flow_config: dict = field(default_factory=dict)
    distances: tuple = ("dssim", "psnr", "l1", "ssim")
    primary: str = "dssim"  # the distance d of E_fit, E_med and Delta_stat
    lpips: str = "if-available"  # required | if-available | off
    fmt: FairFormat = FairFormat()
    train: TrainConfig = TrainConfig()
    gate: GateConfig = GateConfig()
    max_init_points: int = 120_000  # A6
    min_init_points: int = 1_000  # below this, random frustum points supplement the init
    rasterizer: str = "auto"
    deform_energy_times: int = 16  # A6
    deform_energy_max_gaussians: int = 50_000  # A6
    deform_energy_chunk: int = 32_768  # A6
    heldout_every: int = 0  # >0: withhold every k-th frame from fitting, evaluate on them
    # estimated cameras (not the oracle) from frames at this size when it exceeds fmt.size,
    # intrinsics then scaled to fmt.size: COLMAP finds too few features at 64^2 (75 points,
    # confidence 0.25 on a shared generated clip) for a small CPU preset to say anything about a
    # real clip
    camera_size: int = 0
    # flow-backend sensitivity (Table A13): further flow backends, '+'-separated (e.g. "dis+raft"),
    # whose CEMR (``cemr_<backend>``) is computed on the same frames and the same MedianGS renders,
    # no refit
    cemr_flows: str = ""
    # the profile's deformation-discipline flag (geot2v.metrics.discipline): calibrated thresholds
    # or none
    discipline: DisciplineConfig = DisciplineConfig()

    # every field's role in config hashes (geot2v.config)
    HASHED: ClassVar[dict] = {
        "name": LABEL,
        "description": LABEL,
        **dict.fromkeys(
            (
                "camera",
                "camera_config",
                "flow",
                "flow_config",
                "distances",
                "primary",
                "lpips",
                "fmt",
                "train",
                "gate",
                "max_init_points",
                "min_init_points",
                "rasterizer",
                "deform_energy_times",
                "deform_energy_max_gaussians",
                "deform_energy_chunk",
                "heldout_every",
            ),
            RESULT,
        ),
        "camera_size": Later(0),
        "cemr_flows": Later(""),
        "discipline": Later(DisciplineConfig()),
    }

    def replace(self, **kw) -> Preset:
        """This preset with fields changed (keeps its name: use ``preset_spec`` for a named
        variant)."""
        return dataclasses.replace(self, **kw)


PRESETS = {
    "paper": Preset(
        "paper",
        "reproduce the paper: VGGT cameras, RAFT-Large flow, LPIPS-AlexNet",
        camera="vggt",
        flow="raft",
        distances=("lpips", "ssim", "psnr", "l1"),
        primary="lpips",
        lpips="required",
    ),
    "offline": Preset(
        "offline",
        "any machine, no weights: COLMAP cameras, Farneback flow, DSSIM/PSNR/L1",
        camera="colmap",
    ),
    "smoke": Preset(
        "smoke",
        "tests and CPU demos: ground-truth cameras, 64^2, 240 iterations",
        camera="oracle",
        lpips="off",
        fmt=FairFormat(size=64),
        train=dataclasses.replace(
            TrainConfig(),
            iterations=240,
            warmup=120,
            densify_from=40,
            densify_every=40,
            densify_until=200,
            sh_degree=1,
            sh_increase_every=80,
            deform_width=64,
            deform_depth=4,
            deform_out_scale=0.0,
        ),
        max_init_points=2_500,
        min_init_points=300,
        camera_size=256,
        discipline=SMOKE_DISCIPLINE,
    ),
}


def get_preset(name: str, **overrides) -> Preset:
    """A named preset, or one with settings changed: ``"offline:train.tf32=True"`` (see
    :func:`preset_spec`). The name travels as this string through panels, workers and Ray tasks, is
    recorded (canonical) in every profile, and a validation vouches only for the same name."""
    p = _resolve(name)
    return p.replace(**{k: v for k, v in overrides.items() if v is not None}) if overrides else p


def preset_spec(name: str, settings=()) -> str:
    """The canonical name of preset ``name`` with ``FIELD=VALUE`` settings (``--set``): e.g.
    ``preset_spec("offline", ["train.tf32=true"]) == "offline:train.tf32=True"``. FIELD is a scalar
    field of :class:`Preset` or, dotted, of its ``train`` / ``gate`` / ``fmt`` configs; VALUE a
    Python literal (``true``/``false`` too); ``camera_config.KEY`` and ``flow_config.KEY`` set a
    backend option. Settings equal to the preset's own values drop out and the rest are sorted, so
    equal settings give equal names (and equal config hashes)."""
    return _resolve(name, settings).name


def _resolve(name: str, settings=()) -> Preset:
    """The preset ``name`` (``base[:settings]``) with ``settings`` applied, named canonically."""
    base, _, old = name.partition(":")
    kv = _parse_settings([x for x in old.split(",") if x] + list(settings))
    p = _base_preset(base)
    if not kv:
        return p
    changed = _apply(p, kv)
    _check_backends(changed)
    keep = {k: _field(changed, k) for k in kv if _field(changed, k) != _field(p, k)}
    spec = ",".join(f"{k}={_literal(keep[k])}" for k in sorted(keep))
    return changed.replace(name=f"{base}:{spec}" if spec else base)


def _check_backends(p: Preset) -> None:
    """Refuse a backend name no registry knows when the preset is named, not when its stage runs."""
    check("camera", CAMERAS, p.camera)
    check("flow", FLOWS, p.flow)
    check("rasterizer", RASTERIZERS, p.rasterizer)
    for b in [b for b in p.cemr_flows.split("+") if b]:
        check("flow", FLOWS, b, field="cemr_flows")


def _literal(v) -> str:  # a setting's value as written in a name: bare words stay bare
    bare = isinstance(v, str) and v.isidentifier() and v.lower() not in ("true", "false", "none")
    return v if bare else repr(v)


def _base_preset(base: str) -> Preset:
    if base not in PRESETS:
        near = difflib.get_close_matches(base, PRESETS, n=1)
        raise SpecError(
            "preset",
            f"unknown preset {base!r}"
            + (f"; did you mean {near[0]}?" if near else "")
            + f" (known: {', '.join(PRESETS)})",
        )
    return PRESETS[base]


def _parse_settings(items) -> dict:
    kv = {}
    for item in items:
        key, eq, raw = item.partition("=")
        key, raw = key.strip(), raw.strip()
        if not eq or not key:
            raise SpecError("preset setting", f"{item!r} is not FIELD=VALUE")
        if raw.lower() in ("true", "false"):
            kv[key] = raw.lower() == "true"
            continue
        try:
            kv[key] = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            kv[key] = raw  # a bare word is a string
    return kv


def _field(p: Preset, key: str):
    head, _, leaf = key.partition(".")
    if not leaf:
        return getattr(p, head)
    owner = getattr(p, head)
    return owner.get(leaf) if isinstance(owner, dict) else getattr(owner, leaf)


def _set_in_dict(p: Preset, key: str, value, nested: dict) -> None:
    """A backend option (``camera_config.mapper=incremental``): any scalar key, checked by the
    backend when it is built; the type of a key the preset already sets must stay the same."""
    head, _, leaf = key.partition(".")
    old = getattr(p, head).get(leaf)
    if (
        "." in leaf
        or isinstance(value, (list, dict, tuple))
        or (old is not None and type(old) is not type(value))
    ):
        raise SpecError(
            "preset setting",
            f"{key}={value!r}: a backend option takes one scalar"
            + (f" of the type of the preset's {old!r}" if old is not None else ""),
        )
    nested.setdefault(head, dict(getattr(p, head)))[leaf] = value


def _apply(p: Preset, kv: dict) -> Preset:
    """``p`` with scalar fields set, each checked against the field's type."""
    nested: dict[str, dict] = {}
    dicts: dict[str, dict] = {}  # camera_config, flow_config
    top: dict = {}
    for key, value in kv.items():
        head, _, leaf = key.partition(".")
        if leaf and isinstance(getattr(p, head, None), dict):
            _set_in_dict(p, key, value, dicts)
            continue
        owner = getattr(p, head, None) if leaf else p
        fname = leaf or head
        known = (
            {f.name for f in dataclasses.fields(owner)}
            if dataclasses.is_dataclass(owner)
            else set()
        )
        if fname not in known or "." in leaf or key in ("name", "description"):
            raise SpecError(
                "preset setting",
                f"{key!r} is not a settable field of preset {p.name!r}"
                + (f" (fields of {head}: {', '.join(sorted(known))})" if leaf and known else ""),
            )
        old = getattr(owner, fname)
        if isinstance(old, bool) or isinstance(value, bool):
            ok = isinstance(old, bool) and isinstance(value, bool)
        elif isinstance(old, float):
            ok = isinstance(value, (int, float))
            value = float(value) if ok else value
        else:
            ok = type(old) in (int, str) and type(value) is type(old)
        if not ok:
            raise SpecError(
                "preset setting",
                f"{key}={value!r}: expected {type(old).__name__} (the preset has "
                f"{old!r}); only scalar fields can be set",
            )
        (nested.setdefault(head, {}) if leaf else top)[fname] = value
    for head, fields in nested.items():
        top[head] = dataclasses.replace(getattr(p, head), **fields)
    return p.replace(**top, **dicts)
