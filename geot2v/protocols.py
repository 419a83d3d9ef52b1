"""The paper's protocol checks as data: each is a set of extra profiles of a panel's clips with
named settings on top of the panel's own preset (``geot2v panel run ... --protocol NAME``).

A protocol's profiles live in ``RUN/protocols/<name>/`` (a panel run of their own: resumable,
collected into their own ``panel.parquet``) and start from a copy of each clip's stage cache, so a
protocol that changes only a late stage reuses the earlier ones (``flow_backends`` refits nothing;
``colmap_incremental`` stops after the cameras). ``geot2v report`` pairs every protocol's rows with
the panel's own clip by clip (:mod:`geot2v.report.protocols`).

==================  =========================================  =================================
protocol            settings on top of the panel's preset        paper
==================  =========================================  =================================
flow_backends       CEMR by DIS and RAFT (where weights exist)    tab:flow-backend-ablation (A13)
capacity_stress     relaxed DeformableGS: 1.5x iterations,        tab:deformation-capacity-stress
                    earlier warm-up, 2x geometry and              (A14)
                    deformation lrs, densify to the end
static_3dgs         a direct static 3DGS fit, same cameras        fig:direct-static3dgs-a1-baseline
heldout             fit on interleaved frames, score the others   tab:protocol-checks
colmap_incremental  COLMAP incremental mapping instead of the     tab:colmap-ba-sanity
                    global mapper (cameras only)
native_format       every source frame at its native frame rate   tab:native-format-reversal (A16),
                    and resolution (no fair-format resampling)    tab:protocol-checks
==================  =========================================  =================================

The capacity-stress settings are relative to the panel's preset, so the paper's (10k -> 15k
iterations, densification through 15k) follow from A6 and a smoke-scale panel gets a relaxed smoke
fit. Settings given with ``--protocol-set`` go on top of a protocol's own:
``--protocol native_format --protocol-set fmt.spatial=aspect`` keeps every frame and the native
aspect ratio at the preset's size (a CPU-sized native format).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from geot2v.errors import SpecError
from geot2v.presets import Preset


def _capacity_stress(p: Preset) -> list[str]:
    t = p.train
    it = int(round(1.5 * t.iterations))
    # the deformation field's learning rate is the geometry one's (times the spatial scale): both
    # double
    return [
        f"train.iterations={it}",
        f"train.warmup={t.warmup // 2}",
        f"train.densify_until={it}",
        f"train.position_lr_init={2 * t.position_lr_init!r}",
    ]


@dataclass(frozen=True)
class Protocol:
    """One protocol check: its settings (a function of the panel's preset, as ``FIELD=VALUE``), the
    stage it stops after (``None``: all of them), how many clips of each stratum it profiles (0:
    every clip), and where the paper reports it."""

    name: str
    doc: str
    paper: str
    settings_of: Callable[[Preset], list[str]]
    until: str | None = None
    per_stratum: int = 0  # >0: a stratified subset of the panel's completed clips

    def settings(self, preset: Preset) -> list[str]:
        """The ``--set`` settings this protocol adds to ``preset``."""
        return self.settings_of(preset)


PROTOCOLS = {
    p.name: p
    for p in (
        Protocol(
            "flow_backends",
            "CEMR recomputed by further flow backends on the same MedianGS renders",
            "tab:flow-backend-ablation",
            lambda p: ["cemr_flows=dis+raft"],
        ),
        Protocol(
            "capacity_stress",
            "relaxed DeformableGS on a stratified subset: how many clips become activated-like",
            "tab:deformation-capacity-stress",
            _capacity_stress,
            per_stratum=20,
        ),
        Protocol(
            "static_3dgs",
            "a vanilla static 3DGS fitted directly on the clip with the same cameras",
            "fig:direct-static3dgs-a1-baseline",
            lambda p: ["train.deform=false"],
        ),
        Protocol(
            "heldout",
            "fit on interleaved frames (every 4th withheld), score the held-out ones",
            "tab:protocol-checks",
            lambda p: ["heldout_every=4"],
        ),
        Protocol(
            "colmap_incremental",
            "COLMAP incremental SfM + BA against the panel's cameras, per stratum",
            "tab:colmap-ba-sanity",
            lambda p: ["camera=colmap", "camera_config.mapper=incremental"],
            until="cameras",
        ),
        Protocol(
            "native_format",
            "the clips at their native length, frame rate "
            "and resolution (no fair-format resampling)",
            "tab:native-format-reversal",
            lambda p: ["fmt.temporal=native", "fmt.spatial=native"],
        ),
    )
}


def get_protocol(name: str) -> Protocol:
    """The protocol registered as ``name``."""
    if name not in PROTOCOLS:
        raise SpecError("protocol", f"unknown protocol {name!r} (known: {', '.join(PROTOCOLS)})")
    return PROTOCOLS[name]
