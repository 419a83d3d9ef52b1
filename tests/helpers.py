"""Helpers shared by several test modules (one home each)."""

import contextlib
import dataclasses
from pathlib import Path

import numpy as np
import torch


def fit_clip(frames, gt, **kw):
    """A small seeded fit of a clip along its ground-truth cameras (train settings overridable by
    ``kw``)."""
    from geot2v.camera.oracle import OracleCameras
    from geot2v.splat.train import TrainConfig, Trainer

    cams = OracleCameras(max_points=800).estimate(frames, None, gt)
    base = dict(
        iterations=60,
        warmup=30,
        densify_from=10,
        densify_every=20,
        densify_until=50,
        sh_degree=1,
        sh_increase_every=30,
        deform_width=32,
        deform_depth=4,
    )
    cfg = dataclasses.replace(TrainConfig(), **(base | kw))
    return Trainer(cfg).fit(frames, cams.K, cams.T_w2c, cams.points, cams.colors), cams


class NoHostSync:
    """A dispatch mode that fails on the operations a CUDA graph capture refuses or that read the
    device from the host: a scalar read (``.item()``, ``int()``, ``bool()``), ``nonzero`` and the
    shapes it decides (boolean indexing, ``masked_select``, ``unique``), and a tensor made from host
    values (``torch.tensor``, a host-to-device copy on CUDA)."""

    REFUSED = {
        "aten._local_scalar_dense.default",
        "aten.nonzero.default",
        "aten.lift_fresh.default",
        "aten.masked_select.default",
        "aten._unique2.default",
        "aten.unique_dim.default",
    }

    _paused = [False]

    def __new__(cls, checking: bool = True):
        from torch.utils._python_dispatch import TorchDispatchMode

        class Mode(TorchDispatchMode):
            def __torch_dispatch__(self, func, types, args=(), kwargs=None):
                name = str(func)
                bool_index = name.startswith(("aten.index.", "aten.index_put")) and any(
                    isinstance(i, torch.Tensor) and i.dtype == torch.bool
                    for i in (args[1] or [])
                    if i is not None
                )
                if checking and not cls._paused[0] and (name in cls.REFUSED or bool_index):
                    raise AssertionError(
                        f"{name} inside a captured piece: a CUDA graph cannot hold it"
                    )
                return func(*args, **(kwargs or {}))

        return Mode()

    @classmethod
    @contextlib.contextmanager
    def paused(cls):
        """No check inside (a piece that runs on the CPU only, as the reference rasterizer)."""
        was, cls._paused[0] = cls._paused[0], True
        try:
            yield
        finally:
            cls._paused[0] = was


def textured(h=96, w=96, seed=0):
    """A smooth random grey texture (uint8 RGB): features for flow and matching."""
    import cv2

    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.5)
    img = (img - img.min()) / np.ptp(img)
    return np.repeat((img * 255).astype(np.uint8)[..., None], 3, -1)


FIX = Path(__file__).resolve().parents[1] / "fixtures" / "tiny_orbit"


def random_frames(T, h, w, seed=0):
    """Random uint8 RGB frames (T, h, w, 3)."""
    return np.random.default_rng(seed).integers(0, 255, (T, h, w, 3), dtype=np.uint8)


def powered_copy(doc: dict, n: int = 120) -> dict:
    """A validation document whose required rows are restated on ``n`` clips each, their rates kept
    and a paired row's missing bound read from its median effect: a stand-in for a powered passing
    validation of the same settings, for tests of the report's plumbing (a verdict is recomputed
    from these numbers)."""

    def restated(r):
        bound = r["bound"] if r.get("bound") is not None else r.get("effect_median")
        return r | {"n": max(r["n"], n), "n_evaluable": max(r["n_evaluable"], n), "bound": bound}

    # the rows whose direction holds, restated; a required claim the small run saw fail is left out
    # (the powered validation's findings name those), so the stand-in can pass
    rows = [
        restated(r) if r["required"] and r["n"] else r
        for r in doc["expectations"]
        if not (r["required"] and r["n"] and not r["holds"])
    ]
    return doc | {"expectations": rows, "n_clips": max(doc["n_clips"], n)}


def profile_doc(clip_id: str, **sections) -> dict:
    """The JSON form of a made-up but well-formed profile of ``clip_id`` (placeholder provenance),
    with ``sections`` (e.g. ``trajectory=...``, ``status=Status(...)``) set: what a report test
    writes as a clip's ``profile.json``."""
    import json

    from geot2v.io.atomic import canonical_json
    from geot2v.presets import get_preset
    from geot2v.records import ClipProfile, InputInfo, Provenance

    config = json.loads(json.dumps(dataclasses.asdict(get_preset("smoke")), default=str))
    pv = Provenance(
        preset="smoke",
        preset_config=config,
        config_hash="h",
        backends={},
        versions={},
        weights={},
        seed=0,
        git="g",
        code_sha256="c",
        device="cpu",
        device_name="cpu",
        torch_threads=1,
    )
    sections = {"metrics": {}, "input": InputInfo(source=""), "provenance": pv} | sections
    # strict JSON, as the writer writes it (NaN as null)
    return json.loads(canonical_json(ClipProfile(clip_id=clip_id, **sections).to_dict()))
