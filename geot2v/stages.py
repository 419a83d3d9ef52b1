"""The declared stages of a clip's profile (P(V, p), Sec. 3.1): fair format -> flow -> video
evidence -> cameras -> trajectory and gate -> DeformableGS fit -> MedianGS (and mean collapse)
renders -> metrics.

A stage is a name, a version (in its cache key), and a function of the :class:`Context` (the run,
the clip's folder and cache) and of the records of the earlier stages it reads, declared as its
parameters by stage name (``def fit(ctx, ingest, cameras)``; the driver wires them, :func:`wire`),
that returns a small frozen record; a record's ``apply`` adds its part to the
:class:`~geot2v.records.ClipProfile`. The cached stages (flow, cameras, fit, static) key their
result on their inputs' keys and their own slice of the config, and read and store it through one
:class:`CacheEntry` (key, codec) each. The fit stage is a generator: it yields one
:class:`FitRequest` when the fit has to be trained, and :func:`geot2v.profile.profile_pack` sends
the fit back (so several clips' fits can train as one pack)."""

from __future__ import annotations

import dataclasses
import inspect
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

import geot2v
from geot2v.camera import get_camera_backend
from geot2v.config import config_dict
from geot2v.errors import BackendUnavailable, StageFailed, WeightsMissing
from geot2v.families import family_compliance, prompt_family, scene_depth
from geot2v.figures import cemr_contact_sheet, previews
from geot2v.flow import flow_pairs, get_flow_backend
from geot2v.groundtruth import GroundTruth
from geot2v.io.atomic import atomic_path, canonical_json, hash_obj, read_npz, write_json, write_npz
from geot2v.io.colmap_model import write_colmap_text
from geot2v.io.ply import write_ply
from geot2v.io.video import load_fair
from geot2v.metrics.discipline import FLAG as DISCIPLINE_FLAG
from geot2v.metrics.discipline import discipline_warning
from geot2v.metrics.evidence import video_evidence
from geot2v.metrics.flow import (
    CEMR_STILL_PX,
    FLOW_REFERENCE_SIZE,
    cemr,
    cemr_pairs,
    flow_in_reference_units,
    flow_residual,
    mean_flow_magnitude,
)
from geot2v.metrics.image import (
    DISTANCES,
    image_static_proxies,
    per_frame_errors,
    static_flexible_gap,
)
from geot2v.records import Cameras, CemrSection, ClipProfile, FitSection, GateResult
from geot2v.runspec import STAGE_NAMES, RunSpec
from geot2v.splat.deform import DeformField, deformation_energy
from geot2v.splat.gaussians import random_points_in_frusta, scene_extent
from geot2v.splat.static import collapse, flexible, render_views
from geot2v.splat.train import FitJob, GaussianFit
from geot2v.trajectory import active_gate, trajectory_descriptors
from geot2v.weights import load_lpips

log = logging.getLogger(__name__)
# camera backends use every core themselves (COLMAP's mapper, VGGT on the GPU): the clips of a pack
# estimate theirs one at a time, whatever the threads of profile_pack
ESTIMATE_LOCK = threading.Lock()


# ---------------------------------------------------------------------------------------- the cache
@dataclass(frozen=True)
class Codec:
    """How a stage's result is stored: a file extension and its writer and reader."""

    ext: str
    save: Callable  # (path, value) -> None
    load: Callable  # (path) -> value


NPZ = Codec("npz", lambda path, value: write_npz(path, **value), read_npz)


class StageCache:
    """``OUT/stages/<stage>-<key>.<ext>``: content-addressed stage results. A file that cannot be
    read back is named in the log and in :attr:`discarded`, removed, and its stage computed
    again."""

    def __init__(self, root: Path):
        self.root = Path(root) / "stages"
        self.root.mkdir(parents=True, exist_ok=True)
        self.discarded: list[str] = []

    def key(self, stage: str, inputs: dict, config: dict) -> str:
        """The key of ``stage``'s result: its name and version, the package version, its inputs'
        keys and its config."""
        return hash_obj(
            {
                "stage": stage,
                "v": STAGE_VERSIONS[stage],
                "code": geot2v.__version__,
                "inputs": inputs,
                "config": config,
            }
        )

    def path(self, stage: str, key: str, ext: str) -> Path:
        """Where ``stage``'s result of ``key`` is stored."""
        return self.root / f"{stage}-{key}.{ext}"

    def read(self, stage: str, key: str, codec: Codec):
        """The cached result, or None when there is none or it is unreadable (then discarded)."""
        p = self.path(stage, key, codec.ext)
        if not p.exists():
            return None
        try:
            return codec.load(p)
        except Exception as e:  # a truncated or foreign file: any reader error means "not a result"
            log.warning(
                "%s: unreadable stage cache (%s: %s); discarded, the %s stage runs again",
                p,
                type(e).__name__,
                e,
                stage,
            )
            self.discarded.append(f"{p.name}: {type(e).__name__}")
            for q in p.parent.glob(f"{stage}-{key}.*"):
                q.unlink(missing_ok=True)
            return None

    def write(self, stage: str, key: str, codec: Codec, value) -> None:
        """Store a result (atomically: a reader never sees half a file)."""
        codec.save(self.path(stage, key, codec.ext), value)

    def entry(self, stage: str, inputs: dict, config: dict, codec: Codec) -> CacheEntry:
        """The cache entry of ``stage``'s result for these inputs' keys and this config: what every
        cached stage uses (its key, reading it, storing it)."""
        return CacheEntry(self, stage, self.key(stage, inputs, config), codec)


@dataclass(frozen=True)
class CacheEntry:
    """One stage result's place in the cache: its key and codec; :meth:`read` it, or :meth:`store`
    it."""

    cache: StageCache
    stage: str
    key: str
    codec: Codec

    def read(self):
        """The stored result, or None (none yet, or unreadable: then discarded)."""
        return self.cache.read(self.stage, self.key, self.codec)

    def store(self, value):
        """Store ``value`` (atomically) and return it."""
        self.cache.write(self.stage, self.key, self.codec, value)
        return value


# -------------------------------------------------------------------------------------- the context
@dataclass
class Context:
    """What the stages of one clip share: the run, the resolved device and rasterizer, the clip's
    folder and cache, its inputs, and the records of the stages that ran (``records``, which the
    driver hands to each stage as the parameters it declares, :func:`wire`)."""

    run: RunSpec
    device: str
    rasterizer: str
    out: Path
    cache: StageCache
    source: str
    gt_path: str | None = None
    fps: float | None = None
    prompt: str | None = None
    progress: object = None
    records: dict = field(default_factory=dict)

    @property
    def preset(self):
        """The run's preset."""
        return self.run.preset


@dataclass(frozen=True)
class Stage:
    """A declared stage: its name, its version (part of its cache key) and its function, which takes
    the context and, by parameter name, the records of the earlier stages it reads
    (:meth:`inputs`)."""

    name: str
    version: int
    # (Context, **records) -> record; the fit stage's is a generator (yields FitRequest)
    run: Callable

    @property
    def inputs(self) -> tuple[str, ...]:
        """The stages whose records :attr:`run` takes: its parameters after the context."""
        return inputs_of(self.run)


def inputs_of(fn: Callable) -> tuple[str, ...]:
    """The stage records a stage function (or :func:`write_artifacts`) takes: its parameters named
    after a stage (the context, and the profile of ``write_artifacts``, are not)."""
    return tuple(n for n in inspect.signature(fn).parameters if n in STAGE_NAMES)


def wire(fn: Callable, records: dict) -> dict:
    """The keyword arguments of ``fn``: the records of the stages it names, from ``records`` (stage
    -> record)."""
    return {n: records[n] for n in inputs_of(fn)}


# ------------------------------------------------------------------------------------------- ingest
@dataclass(frozen=True)
class IngestRecord:
    """The fair-format clip, its ground truth (if any), the key of its bytes and format, what it
    flags."""

    clip: object  # geot2v.clip.Clip
    gt: object  # geot2v.groundtruth.GroundTruth | None
    key: str
    flags: tuple = ()

    def apply(self, p: ClipProfile) -> ClipProfile:
        """The input's record and flags."""
        inp = dataclasses.replace(
            p.input,
            sha256=self.clip.sha256,
            fair_format=self.clip.meta["fair_format"],
            reader=self.clip.meta.get("reader"),
            gt_path=p.input.gt_path,
        )
        return p.replace(
            input=inp, status=p.status.with_([f for f, _ in self.flags], [n for _, n in self.flags])
        )


#: a centre crop that keeps less of the frame than this is flagged (a 16:9 frame keeps 0.56 of its
#: width)
CROP_KEEPS_AT_LEAST = 0.5


def input_flags(meta: dict, fmt) -> list[tuple[str, str]]:
    """What the fair format had to do to a clip that a reader of its numbers must know: a decode
    that stopped early, fewer source frames than the format (repeated to fill it), more than it
    keeps (the rest of the clip is not profiled), frames smaller than the format (upscaled), a
    centre crop that drops more than half of the frame, frames of several sizes. Each as (flag,
    note).

    >>> from geot2v.clip import FairFormat
    >>> [f for f, _ in input_flags({"truncated": "EOFError", "fair_format": {"source_n_frames": 22,
    ...     "source_hw": [8, 8]}}, FairFormat())]
    ['truncated_input', 'short_input', 'upscaled_input']
    >>> [f for f, _ in input_flags({"fair_format": {"source_n_frames": 1000,
    ...     "source_indices": list(range(49)), "source_hw": [100, 2000]}}, FairFormat())]
    ['long_input', 'upscaled_input', 'cropped_input']
    """
    ff = meta.get("fair_format", {})
    out = []
    if meta.get("truncated"):
        out.append(
            (
                "truncated_input",
                f"the decode stopped early ({meta['truncated']}): "
                f"{ff.get('source_n_frames')} frames read",
            )
        )
    n = ff.get("source_n_frames")
    if n is not None and n < fmt.n_frames and fmt.temporal != "native":
        out.append(
            (
                "short_input",
                f"{n} source frames for {fmt.n_frames}: frames repeat in the fair format",
            )
        )
    idx = ff.get("source_indices")
    if n is not None and idx and fmt.temporal != "native":
        step = max(1.0, (max(idx) - min(idx)) / max(len(idx) - 1, 1))
        if n - 1 - max(idx) > step:
            out.append(
                (
                    "long_input",
                    f"{n} source frames: the fair format keeps frames {min(idx)}-{max(idx)}, "
                    f"the last {n - 1 - max(idx)} are not profiled",
                )
            )
    hw = ff.get("source_hw")
    if hw and min(hw) < fmt.size and fmt.spatial != "native":
        to = (
            f"{fmt.size}x{fmt.size} fair format"
            if fmt.spatial == "crop"
            else f"{fmt.size} px shorter side"
        )
        out.append(("upscaled_input", f"{hw[1]}x{hw[0]} frames upscaled to the {to}"))
    if hw and fmt.spatial == "crop" and min(hw) / max(hw) < CROP_KEEPS_AT_LEAST:
        out.append(
            (
                "cropped_input",
                f"{hw[1]}x{hw[0]} frames centre-cropped to a square: "
                f"{min(hw) / max(hw):.0%} of the longer side kept",
            )
        )
    if meta.get("mixed_sizes"):
        out.append(
            ("mixed_size_input", f"frames of several sizes {meta['mixed_sizes']} brought to one")
        )
    return out


def ingest(ctx: Context) -> IngestRecord:
    """The clip in the preset's fair format, and its ground truth brought to that format."""
    fmt = ctx.preset.fmt
    clip = load_fair(ctx.source, fmt, fps=ctx.fps)
    gt = None
    if ctx.gt_path:
        gt = GroundTruth.load(ctx.gt_path)
        n_src = clip.meta["fair_format"]["source_n_frames"]
        if gt.K is not None and len(gt.K) != n_src:
            raise StageFailed(
                "ingest", f"ground truth {ctx.gt_path} has {len(gt.K)} cameras for {n_src} frames"
            )
        gt = gt.to_fair(clip.meta["fair_format"])
        if gt.depth is not None and gt.depth.shape[1:3] != clip.frames.shape[1:3]:
            raise StageFailed(
                "ingest",
                f"ground truth {ctx.gt_path} has {gt.depth.shape[2]}x{gt.depth.shape[1]} depth "
                f"maps for {clip.frames.shape[2]}x{clip.frames.shape[1]} "
                f"fair-format frames (render it at "
                "the preset's size)",
            )
    key = hash_obj({"sha": clip.sha256, "fmt": config_dict(fmt)})
    return IngestRecord(clip, gt, key, tuple(input_flags(clip.meta, fmt)))


# --------------------------------------------------------------------------------------------- flow
@dataclass(frozen=True)
class FlowRecord:
    """Adjacent-pair flow magnitudes (measured units), the CEMR pairs and their input flows, and
    F_orig in the gate's units (px/frame at 256^2)."""

    arrays: dict  # pair_mean_mag (T-1,), cemr_pairs (P,), cemr_flows (P, H, W, 2)
    f_orig: float
    per_pair: list
    scale: float
    measured_at: int
    low_evidence: bool
    key: str

    def apply(self, p: ClipProfile) -> ClipProfile:
        """F_orig, the per-frame flow, the flow units, and ``low_evidence`` under the gate's
        threshold."""
        prov = dataclasses.replace(
            p.provenance,
            flow_units={
                "px_at": FLOW_REFERENCE_SIZE,
                "measured_at": self.measured_at,
                "scale": self.scale,
            },
        )
        p = p.with_metrics({"flow": self.f_orig}, {"flow_magnitude": self.per_pair}).replace(
            provenance=prov
        )
        return p.replace(status=p.status.with_(["low_evidence"])) if self.low_evidence else p


def flow(ctx: Context, ingest: IngestRecord) -> FlowRecord:
    """Apparent flow of every adjacent pair (cached): its mean magnitudes and the CEMR pairs'
    fields."""
    pr = ctx.preset
    frames = ingest.clip.frames
    entry = ctx.cache.entry(
        "flow", {"clip": ingest.key}, {"flow": pr.flow, "cfg": pr.flow_config}, NPZ
    )
    key, res = entry.key, entry.read()
    if res is None:
        fb = get_flow_backend(pr.flow, ctx.run.weights_dir, **pr.flow_config)
        pairs = cemr_pairs(
            len(frames), source_indices=ingest.clip.meta["fair_format"].get("source_indices")
        )
        flows = flow_pairs(fb, frames)  # every adjacent pair's
        res = entry.store(
            {
                "pair_mean_mag": np.array([mean_flow_magnitude(f) for f in flows]),
                "cemr_pairs": np.array(pairs),
                "cemr_flows": flows[pairs],
            }
        )
    size = ingest.clip.short_side  # the format's size (the source's own under the native format)
    f_orig, per_pair, scale = flow_in_reference_units(res["pair_mean_mag"], size)
    # evidence is a property of the video, known now
    return FlowRecord(res, f_orig, per_pair, scale, size, not f_orig >= pr.gate.flow_threshold, key)


# ----------------------------------------------------------------------------------- video evidence
@dataclass(frozen=True)
class EvidenceRecord:
    """The clip's video-evidence descriptors (context, :mod:`geot2v.metrics.evidence`)."""

    descriptors: dict

    def apply(self, p: ClipProfile) -> ClipProfile:
        """The ``video_evidence`` section."""
        return p.replace(video_evidence=dict(self.descriptors))


def evidence(ctx: Context, ingest: IngestRecord, flow: FlowRecord) -> EvidenceRecord:
    """Frame differences, flow and dynamic degree, texture, colour and exposure, flicker and
    smoothness of the fair-format frames (a few tens of ms; not cached)."""
    return EvidenceRecord(
        video_evidence(ingest.clip.frames, np.asarray(flow.per_pair), flow.f_orig)
    )


# ------------------------------------------------------------------------------------------ cameras
def _save_cameras(path, cams: Cameras) -> None:
    meta = {
        "frame_status": cams.frame_status,
        "backend": cams.backend,
        "provenance": cams.provenance,
        "evidence": cams.evidence,
    }
    write_npz(
        path,
        K=cams.K,
        T=cams.T_w2c,
        points=cams.points,
        colors=cams.colors,
        meta=np.array(canonical_json(meta)),
    )


def _load_cameras(path) -> Cameras:
    z = read_npz(path)
    meta = json.loads(str(z["meta"]))
    return Cameras(
        K=z["K"],
        T_w2c=z["T"],
        frame_status=meta["frame_status"],
        points=z["points"],
        colors=z["colors"],
        backend=meta["backend"],
        provenance=meta["provenance"],
        evidence=meta["evidence"],
    )


CAMERAS = Codec("npz", _save_cameras, _load_cameras)


@dataclass(frozen=True)
class CameraRecord:
    """The clip's cameras and their key."""

    cams: Cameras
    key: str

    def apply(self, p: ClipProfile) -> ClipProfile:
        """The cameras' summary and confidence."""
        conf = self.cams.evidence.get("camera_confidence", float("nan"))
        return p.replace(cameras=self.cams.summary()).with_metrics({"camera_confidence": conf})


def cameras(ctx: Context, ingest: IngestRecord) -> CameraRecord:
    """The clip's cameras (cached); estimated from the clip read at ``camera_size`` when that is
    larger than the fair format (the same centre crop, so only the intrinsics scale, up to the
    crop's rounding). Writes the COLMAP text model beside the profile; a frame left without a pose
    fails the stage."""
    pr = ctx.preset
    frames = ingest.clip.frames
    gt_key = hash_obj(str(ctx.gt_path)) if ctx.gt_path else None
    short = ingest.clip.short_side
    larger = pr.camera != "oracle" and pr.fmt.spatial != "native" and pr.camera_size > short
    # None: the backend reads the fair frames themselves
    read_at = pr.camera_size if larger else None
    entry = ctx.cache.entry(
        "cameras",
        {"clip": ingest.key, "gt": gt_key},
        {"camera": pr.camera, "cfg": pr.camera_config, **({"size": read_at} if larger else {})},
        CAMERAS,
    )
    key, cams = entry.key, entry.read()
    if cams is None:
        cams = entry.store(_estimate(ctx, frames, ingest.gt, read_at))
    _write_colmap(cams, frames.shape[1:3], ctx.out / "colmap")
    if not cams.ok:  # the profile still shows what the backend found
        raise StageFailed(
            "cameras",
            cams.provenance.get("error")
            or f"{int((~cams.posed).sum())} of {cams.n_frames} frames have no pose",
            CameraRecord(cams, key),
        )
    return CameraRecord(cams, key)


def _estimate(ctx: Context, frames, gt, read_at: int | None) -> Cameras:
    """The backend's cameras of the clip: from its fair frames, or from the source read again with
    the shorter side ``read_at`` (the intrinsics then scaled back to the frames' size)."""
    pr = ctx.preset
    kw = dict(pr.camera_config)
    kw.setdefault("max_points", pr.max_init_points)  # A6: at most 120k points
    be = get_camera_backend(pr.camera, ctx.run.weights_dir, **kw)
    src = (
        frames
        if read_at is None
        else load_fair(ctx.source, dataclasses.replace(pr.fmt, size=read_at), fps=ctx.fps).frames
    )
    with ESTIMATE_LOCK:
        cams = be.estimate(src, ctx.out / "work" / "cameras", gt=gt)
    if read_at is not None:
        n = min(frames.shape[1:3])
        K = cams.K.copy()
        K[:, :2] *= n / read_at
        cams = dataclasses.replace(
            cams, K=K, provenance={**cams.provenance, "estimated_at": read_at, "used_at": n}
        )
    return cams


def _write_colmap(cams: Cameras, hw, out: Path) -> None:
    if cams.posed.any():
        try:
            write_colmap_text(cams, tuple(hw), out)
        except Exception as e:  # the model is an artifact; its failure must not stop the profile
            log.warning("could not write COLMAP model: %s", e)


# --------------------------------------------------------------------------------------- trajectory
@dataclass(frozen=True)
class TrajectoryRecord:
    """The A5 descriptors, the active gate, the prompt family's compliance, and the flags they
    raise."""

    trajectory: object  # geot2v.trajectory.Trajectory
    gate: GateResult
    compliance: dict | None
    flags: tuple

    def apply(self, p: ClipProfile) -> ClipProfile:
        """The trajectory and gate sections, their metrics and flags."""
        t = self.trajectory
        p = p.replace(trajectory=t, gate=self.gate, prompt_family=self.compliance)
        p = p.with_metrics(
            {
                "turn": t.turn_deg,
                "path_per_step": t.path_per_step,
                "jitter": t.jitter,
                "hfov_range": t.hfov_range_deg,
            }
        )
        return p.replace(status=p.status.with_(self.flags))


def trajectory(
    ctx: Context, ingest: IngestRecord, flow: FlowRecord, cameras: CameraRecord
) -> TrajectoryRecord:
    """Trajectory descriptors of the cameras (A5) and the active gate on them and F_orig."""
    cams, frames = cameras.cams, ingest.clip.frames
    traj = trajectory_descriptors(cams.T_w2c, cams.K, frames.shape[2])
    gate = active_gate(flow.f_orig, traj, ctx.preset.gate)
    comp = None
    if ctx.prompt:
        depth = scene_depth(cams.T_w2c, cams.points) if cams.ok else None
        comp = family_compliance(prompt_family(ctx.prompt), cams.T_w2c, depth).as_dict()
    flags = (
        (("under_acquired",) if not gate.active else ())
        + (("failed_camera_diagnostic",) if not traj.ok else ())
        + (("camera_untrusted",) if cams.evidence.get("camera_confidence", 1.0) < 0.5 else ())
    )
    return TrajectoryRecord(traj, gate, comp, flags)


# ---------------------------------------------------------------------------------------------- fit
@dataclass
class FitRequest:
    """A clip's fit stage asking for the trainer: its job, config, device and progress callback."""

    job: object  # splat.train.FitJob
    cfg: object  # splat.train.TrainConfig
    device: str
    progress: object = None

    def pack_key(self):
        """Requests with equal keys can be fitted in one pack (one config, device and frame
        size)."""
        return (hash_obj(asdict(self.cfg)), self.device, self.job.frames.shape[1:3])


@dataclass(frozen=True)
class FitRecord:
    """The trained DeformableGS fit and its metadata (history, timings, init, train frames)."""

    fit: object  # splat.train.GaussianFit
    meta: dict
    held: tuple  # frames withheld from the fit (held-out protocol)
    key: str

    def apply(self, p: ClipProfile) -> ClipProfile:
        """The fit section."""
        sec = {
            k: self.meta[k]
            for k in ("history", "timings", "n_init_points", "notes", "train_frames")
        }
        return p.replace(fit=FitSection(**sec, n_gaussians=int(len(self.fit.params["means"]))))


def _fit_codec(ctx: Context, cfg) -> Codec:
    """The fit's codec: a ``.pt`` state dict (``weights_only``) and a ``.json`` of its metadata
    beside it."""

    def save(path, value):
        fit, meta = value
        with atomic_path(path, suffix=".pt") as tmp:
            torch.save(fit.state_dict(), tmp)
        write_json(Path(path).with_suffix(".json"), meta)

    def load(path):
        sd = torch.load(path, map_location=ctx.device, weights_only=True)
        meta = json.loads(Path(path).with_suffix(".json").read_text())
        params = {k[6:]: v.to(ctx.device) for k, v in sd.items() if k.startswith("gauss.")}
        fld = None
        if cfg.deform:
            fld = DeformField(cfg.deform_depth, cfg.deform_width, cfg.xyz_freqs, cfg.t_freqs).to(
                ctx.device
            )
            fld.load_state_dict({k[6:]: v for k, v in sd.items() if k.startswith("field.")})
        return GaussianFit(
            params,
            fld,
            cfg,
            meta["n_frames"],
            meta["deform_active"],
            meta["history"],
            meta["timings"],
            meta["train_frames"],
        ), meta

    return Codec("pt", save, load)


def fit(ctx: Context, ingest: IngestRecord, cameras: CameraRecord):
    """The DeformableGS fit (cached), trained on every frame but the held-out ones: a generator that
    yields one :class:`FitRequest` when it has to be trained and expects the fit sent back."""
    pr = ctx.preset
    frames, cams = ingest.clip.frames, cameras.cams
    cfg = dataclasses.replace(pr.train, rasterizer=ctx.rasterizer)
    n = len(frames)
    held = [i for i in range(n) if pr.heldout_every and i % pr.heldout_every == 0]
    entry = ctx.cache.entry(
        "fit",
        {"clip": ingest.key, "cams": cameras.key},
        {
            "train": config_dict(pr.train),
            "rast": ctx.rasterizer,
            "held": held,
            "init": [pr.max_init_points, pr.min_init_points],
        },
        _fit_codec(ctx, cfg),
    )
    hit = entry.read()
    if hit is not None:
        return FitRecord(*hit, tuple(held), entry.key)
    pts, cols, notes = _init_points(pr, cams, frames.shape[2], cfg.seed)
    train_idx = [i for i in range(n) if i not in held]
    g = yield FitRequest(
        FitJob(frames, cams.K, cams.T_w2c, pts, cols, train_idx), cfg, ctx.device, ctx.progress
    )
    meta = {
        "n_frames": g.n_frames,
        "deform_active": g.deform_active,
        "history": g.history,
        "timings": g.timings,
        "train_frames": g.train_frames,
        "n_init_points": int(len(pts)),
        "notes": notes,
        "config": asdict(cfg),
    }
    entry.store((g, meta))
    return FitRecord(g, meta, tuple(held), entry.key)


def _init_points(pr, cams: Cameras, width: int, seed: int):
    """The backend's points, supplemented by random frustum points when there are too few
    (noted)."""
    pts, cols = cams.points, cams.colors
    notes = {}
    if len(pts) < pr.min_init_points:
        ext = scene_extent(cams.T_w2c, pts if len(pts) else None)
        n_add = pr.min_init_points - len(pts)
        rp, rc = random_points_in_frusta(
            cams.K, cams.T_w2c, n_add, 0.3 * ext, 6.0 * ext, width, seed
        )
        pts, cols = np.concatenate([pts, rp]), np.concatenate([cols, rc])
        notes["init"] = (
            f"{n_add} random frustum points supplement {len(cams.points)} backend points"
        )
    return pts, cols, notes


# ------------------------------------------------------------------------------------------- static
@dataclass(frozen=True)
class StaticRecord:
    """The flexible, MedianGS and mean-collapse renders (uint8), and the MedianGS geometry when this
    run computed it (None from the cache)."""

    renders: dict
    median_gs: dict | None

    def apply(self, p: ClipProfile) -> ClipProfile:
        """Nothing in the profile itself (the metrics stage reads the renders)."""
        return p


def static(
    ctx: Context, ingest: IngestRecord, cameras: CameraRecord, fit: FitRecord
) -> StaticRecord:
    """Renders of the flexible fit, its MedianGS static proxy and its mean collapse from every
    camera (cached)."""
    g, cams = fit.fit, cameras.cams
    size = ingest.clip.frames.shape[1:3]
    entry = ctx.cache.entry("static", {"fit": fit.key}, {"rast": ctx.rasterizer}, NPZ)
    hit = entry.read()
    if hit is not None:
        return StaticRecord(hit, None)
    t0 = time.perf_counter()
    offs = g.offsets_at([g.tau(t) for t in range(g.n_frames)])  # every frame's, once for all three
    flex = render_views(g, lambda t: flexible(g, t, offs), cams.K, cams.T_w2c, size, ctx.rasterizer)
    median_gs = collapse(g, "median", offsets=offs)  # also the PLY's
    med = render_views(g, median_gs, cams.K, cams.T_w2c, size, ctx.rasterizer)
    mean = render_views(
        g, collapse(g, "mean", offsets=offs), cams.K, cams.T_w2c, size, ctx.rasterizer
    )
    q = lambda x: np.clip(np.round(x * 255), 0, 255).astype(np.uint8)
    res = {
        "flexible": q(flex),
        "median": q(med),
        "mean": q(mean),
        "render_s": np.array(time.perf_counter() - t0),
    }
    return StaticRecord(entry.store(res), median_gs)


# ------------------------------------------------------------------------------------------ metrics
@dataclass(frozen=True)
class MetricsRecord:
    """E_fit, E_med, E_mean per distance, the gap, CEMR and its pairs, the deformation energy; the
    render flows of the CEMR pairs (for the contact sheet), notes and weight hashes used."""

    metrics: dict
    per_frame: dict
    cemr: CemrSection
    f_med: np.ndarray
    evaluation_frames: list
    notes: tuple = ()
    weights: dict = field(default_factory=dict)
    flags: tuple = ()  # the deformation-discipline flag where raised

    def apply(self, p: ClipProfile) -> ClipProfile:
        """The metrics, per-frame errors, CEMR section, evaluation frames, flags and notes."""
        prov = dataclasses.replace(p.provenance, weights={**p.provenance.weights, **self.weights})
        p = p.with_metrics(self.metrics, self.per_frame)
        return p.replace(
            cemr=self.cemr,
            evaluation_frames=self.evaluation_frames,
            provenance=prov,
            status=p.status.with_(self.flags, self.notes),
        )


def _distances(ctx: Context) -> tuple[dict, dict, list]:
    """The preset's image distances; LPIPS when its weights load (or required: then their absence
    raises)."""
    pr = ctx.preset
    dists, weights, notes = dict(DISTANCES), {}, []
    if "lpips" in pr.distances or pr.lpips in ("required", "if-available"):
        try:
            lp = load_lpips(ctx.run.weights_dir, device=ctx.device)
            weights = {f"lpips:{k}": v for k, v in lp.hashes.items()}
            dists["lpips"] = lp.per_frame
        except (WeightsMissing, BackendUnavailable) as e:
            if pr.lpips == "required":
                raise
            notes.append(f"LPIPS not computed: {e}")
    return dists, weights, notes


def metrics(
    ctx: Context,
    ingest: IngestRecord,
    flow: FlowRecord,
    trajectory: TrajectoryRecord,
    fit: FitRecord,
    static: StaticRecord,
) -> MetricsRecord:
    """Rendering errors of the flexible fit, MedianGS and the mean collapse against the frames (the
    held-out ones when the protocol withholds frames), the gap, CEMR and the deformation energy."""
    frames, rend = ingest.clip.frames, static.renders
    eval_idx = list(fit.held) if fit.held else list(range(len(frames)))
    dists, weights, notes = _distances(ctx)
    m, pf = _render_errors(ctx, frames, rend, eval_idx, dists)
    m.update(_image_proxy_errors(frames, eval_idx, fit, dists[m["distance"]]))
    sec, f_med = _cemr_section(ctx, frames, flow, rend["median"], m, notes)
    flags = _deformation(ctx, fit.fit, trajectory.gate.active, m, notes)
    return MetricsRecord(m, pf, sec, f_med, eval_idx, tuple(notes), weights, flags)


def _render_errors(
    ctx: Context, frames, rend: dict, eval_idx: list, dists: dict
) -> tuple[dict, dict]:
    """E_fit, E_med and E_mean in every distance (and per frame), the primary distance's as
    ``e_fit``, ``e_med``, ``e_mean``, the gap, and the PSNR and SSIM of the fit and of MedianGS."""
    pr = ctx.preset
    v = frames[eval_idx]
    m, pf = {}, {}
    errs = {
        k: per_frame_errors(v, rend[k][eval_idx], dists, ctx.device)
        for k in ("flexible", "median", "mean")
    }
    for name in dists:
        e_fit, e_med, e_mean = (errs[k][name] for k in ("flexible", "median", "mean"))
        m.update(
            {
                f"e_fit_{name}": float(np.mean(e_fit)),
                f"e_med_{name}": float(np.mean(e_med)),
                f"e_mean_{name}": float(np.mean(e_mean)),
            }
        )
        pf.update({f"e_fit_{name}": e_fit.tolist(), f"e_med_{name}": e_med.tolist()})
    prim = pr.primary if f"e_med_{pr.primary}" in m else "dssim"
    m.update(
        distance=prim,
        e_fit=m[f"e_fit_{prim}"],
        e_med=m[f"e_med_{prim}"],
        e_mean=m[f"e_mean_{prim}"],
    )
    m["sf_gap"] = static_flexible_gap(m["e_med"], m["e_fit"])
    m.update(
        psnr_med=m["e_med_psnr"],
        psnr_fit=m["e_fit_psnr"],
        ssim_med=m["e_med_ssim"],
        ssim_fit=m["e_fit_ssim"],
    )
    return m, pf


def _cemr_section(ctx: Context, frames, flow: FlowRecord, median, m: dict, notes: list):
    """CEMR of the MedianGS renders against the clip's flow at its pairs (and the other flow
    backends' CEMR where asked) into ``m``; the profile's CEMR section and the renders' flows."""
    pr = ctx.preset
    fb = get_flow_backend(pr.flow, ctx.run.weights_dir, **pr.flow_config)
    pairs = [int(i) for i in flow.arrays["cemr_pairs"]]
    f_med = flow_pairs(fb, median, pairs)
    still = CEMR_STILL_PX * flow.measured_at / FLOW_REFERENCE_SIZE
    m["cemr"], per_pair = cemr(flow.arrays["cemr_flows"], f_med, still=still)
    m["flow_med_residual"] = flow_residual(flow.arrays["cemr_flows"], f_med, flow.measured_at)
    sens, sens_notes = _cemr_sensitivity(ctx, frames, median, pairs, still)
    m.update({f"cemr_{b}": v["cemr"] for b, v in sens.items()})
    sec = CemrSection(
        pairs=[[i, i + 1] for i in pairs],
        per_pair=per_pair,
        flow_backend=pr.flow,
        render_flow_mean_mag=[float(np.linalg.norm(f, axis=-1).mean()) for f in f_med],
        backends=sens or None,
    )
    notes += sens_notes
    if f_med.size and flow.f_orig < pr.gate.flow_threshold:
        notes.append("CEMR on a low-flow clip is a low-evidence warning (Sec. 4.5)")
    return sec, f_med


def _deformation(ctx: Context, g, active: bool, m: dict, notes: list) -> tuple:
    """The deformation energy into ``m`` (NaN without a trained deformation) and the profile's
    flags: the deformation-discipline flag where energy and gap both reach the preset's
    thresholds."""
    pr = ctx.preset
    if g.deform_active:
        m["e_deform"] = deformation_energy(
            g.field,
            g.params["means"],
            pr.deform_energy_times,
            pr.deform_energy_max_gaussians,
            pr.deform_energy_chunk,
            pr.train.seed,
        )
    else:
        m["e_deform"] = float("nan")
        notes.append("deformation energy undefined: no deformation was trained")
    if not discipline_warning(active, m["e_deform"], m["sf_gap"], pr.discipline):
        return ()
    notes.append(
        f"deformation discipline: E_deform {m['e_deform']:.4g} >= {pr.discipline.e_deform:g} and "
        f"static-vs-flexible gap {m['sf_gap']:.4g} >= {pr.discipline.sf_gap:g} "
        f"(the preset's thresholds): "
        "the clip may need nonphysical time-varying geometry"
    )
    return (DISCIPLINE_FLAG,)


def _image_proxy_errors(frames, eval_idx, fitrec, distance) -> dict:
    """E of the image-space static proxies (the frames' median, mean and sharpness-weighted mean,
    made from the frames the fit saw) against the evaluated frames, in the primary distance."""
    seen = [t for t in range(len(frames)) if t not in set(fitrec.held)]
    v = frames[eval_idx]
    return {
        f"e_{k}": float(np.mean(distance(v, np.repeat(img[None], len(v), 0))))
        for k, img in image_static_proxies(frames[seen]).items()
    }


def _cemr_sensitivity(ctx: Context, frames, median, pairs, still: float) -> tuple[dict, list]:
    """CEMR by each of the preset's further flow backends (``cemr_flows``) on the same frame pairs
    and MedianGS renders, with the primary CEMR's ``still``; a backend that cannot run gives NaN and
    a note naming why."""

    out, notes = {}, []
    for name in [b for b in ctx.preset.cemr_flows.split("+") if b]:
        try:
            fb = get_flow_backend(name, ctx.run.weights_dir)
            f_o, f_m = flow_pairs(fb, frames, pairs), flow_pairs(fb, median, pairs)
        except (WeightsMissing, BackendUnavailable) as e:
            out[name] = {"cemr": float("nan"), "per_pair": [], "reason": str(e)}
            notes.append(f"CEMR with {name} not computed: {e}")
            continue
        value, per_pair = cemr(f_o, f_m, still=still)
        out[name] = {"cemr": value, "per_pair": per_pair, "reason": ""}
    return out, notes


# ---------------------------------------------------------------------------------------- artifacts
def write_artifacts(
    ctx: Context,
    profile: ClipProfile,
    ingest: IngestRecord,
    flow: FlowRecord,
    fit: FitRecord,
    static: StaticRecord,
    metrics: MetricsRecord,
) -> None:
    """The clip's user-facing files beside its profile: the CEMR contact sheet, the report's
    previews and the MedianGS proxy as a PLY (drawing lives in :mod:`geot2v.figures`)."""
    frames, rend = ingest.clip.frames, static.renders
    fl, g = flow.arrays, fit.fit
    cemr_contact_sheet(
        ctx.out / "contact_sheet.png",
        frames,
        rend["flexible"],
        rend["median"],
        fl["cemr_flows"],
        metrics.f_med,
        [int(i) for i in fl["cemr_pairs"]],
        profile.metrics,
    )
    write_npz(ctx.out / "previews.npz", **previews(frames, rend["flexible"], rend["median"]))
    median_gs = static.median_gs
    write_ply(
        ctx.out / "gaussians.ply",
        g.params,
        median_gs if median_gs is not None else collapse(g, "median"),
    )


#: the pipeline, in order
STAGES = (
    Stage("ingest", 1, ingest),
    Stage("flow", 2, flow),
    Stage("evidence", 1, evidence),
    Stage("cameras", 6, cameras),  # 6: late registration pairs the right keypoints
    Stage("trajectory", 2, trajectory),
    # 7: on the CPU, the compiled kernel projects, colours and composites (its own exponential and
    # sums: float rounding); 8: and takes the loss (float rounding)
    Stage("fit", 8, fit),
    Stage("static", 5, static),  # 5: as the fit's 7
    Stage("metrics", 5, metrics),
)
STAGE_VERSIONS = {s.name: s.version for s in STAGES}
assert tuple(STAGE_VERSIONS) == STAGE_NAMES, (
    "geot2v.runspec.STAGE_NAMES must list the stages in order"
)
assert all(set(s.inputs) <= set(STAGE_NAMES[:i]) for i, s in enumerate(STAGES)), (
    "a stage reads only earlier stages"
)
