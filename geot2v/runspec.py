"""What a run is, resolved once: the preset with its settings, the weights folder, the device and
where to stop. The CLI builds one :class:`RunSpec`; panels carry it whole (pickled) to their worker
processes and Ray tasks, so no process parses a preset name again or receives a setting by a second
channel (``--camera X`` is the setting ``camera=X``: it renames the preset like any other).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from geot2v.config import config_dict
from geot2v.errors import SpecError
from geot2v.io.atomic import hash_obj
from geot2v.presets import Preset, get_preset, preset_spec
from geot2v.splat.render import gsplat_available

#: the stages of a profile, in order (``geot2v.stages`` declares them; ``until`` names one of them)
STAGE_NAMES = ("ingest", "flow", "evidence", "cameras", "trajectory", "fit", "static", "metrics")


def check_until(until: str | None) -> None:
    """``until`` must name a stage that has a later one (a typed error, before any work)."""
    if until is not None and until not in STAGE_NAMES[:-1]:
        raise SpecError(
            "until", f"cannot stop after {until!r} (stages: {', '.join(STAGE_NAMES[:-1])})"
        )


@dataclass(frozen=True)
class RunSpec:
    """One run's whole configuration.

    ``preset``: the resolved :class:`~geot2v.presets.Preset` (its name canonical, settings
    included); ``weights_dir``: where pretrained weights are looked for first; ``device``: ``None``
    picks CUDA when the process running a clip has it (a panel worker pinned to one GPU sees
    ``cuda``); ``until``: stop every clip after that stage.

    >>> RunSpec.build("smoke", settings=["camera=colmap"]).preset.name
    'smoke:camera=colmap'
    """

    preset: Preset
    weights_dir: str | None = None
    device: str | None = None
    until: str | None = None

    def __post_init__(self):
        check_until(self.until)

    @classmethod
    def build(
        cls,
        preset: Preset | str | RunSpec = "offline",
        settings=(),
        weights_dir=None,
        device=None,
        until=None,
    ) -> RunSpec:
        """A spec from a preset (object or name, with ``FIELD=VALUE`` settings); a spec is returned
        as is."""
        if isinstance(preset, RunSpec):
            if settings or weights_dir or device or until:
                raise SpecError(
                    "run", "a RunSpec is already resolved: give its fields to RunSpec.build instead"
                )
            return preset
        if isinstance(preset, str):
            preset = get_preset(preset_spec(preset, settings))
        elif settings:
            preset = get_preset(preset_spec(preset.name, settings))
        return cls(preset, None if weights_dir is None else str(weights_dir), device, until)

    def replace(self, **kw) -> RunSpec:
        """This spec with fields changed (e.g. ``until``)."""
        return dataclasses.replace(self, **kw)

    @property
    def config_hash(self) -> str:
        """The preset's config hash: what a finished profile must carry to be reused, and a
        validation to vouch."""
        return hash_obj(config_dict(self.preset))

    def resolved_device(self) -> str:
        """``device``, or CUDA when this process has it, else the CPU."""
        if self.device:
            return self.device
        return "cuda" if torch.cuda.is_available() else "cpu"

    def rasterizer(self, device: str) -> str:
        """The preset's rasterizer on ``device``: ``auto`` is gsplat on CUDA with gsplat installed,
        the compiled CPU kernel (``cpu``) on the CPU, else the PyTorch reference (``torch``)."""
        if self.preset.rasterizer != "auto":
            return self.preset.rasterizer
        if device.startswith("cuda"):
            return "gsplat" if gsplat_available() else "torch"
        return "cpu" if device == "cpu" else "torch"
