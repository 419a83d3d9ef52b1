"""The staged per-clip pipeline: fair format -> flow -> cameras -> trajectory/gate ->
DeformableGS -> MedianGS (+ mean collapse) -> metrics -> ``profile.json`` (P(V,p), Sec. 3.1).

Every stage is a function of its inputs and config; its result is cached under
``OUT/stages/<stage>-<key>.*`` where the key hashes the stage name, its input keys, its config and
the code version, so a rerun or a killed run resumes. A stage that cannot produce a result
records why in the profile status and the later stages mark themselves skipped.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import platform
import subprocess
import threading
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

import geot2v
from geot2v.config import config_dict
from geot2v.errors import BackendUnavailable, GeoT2VError, SpecError, StageFailed, WeightsMissing
from geot2v.io.atomic import atomic_path, hash_obj, read_json, write_json, write_npz
from geot2v.presets import Preset, get_preset

log = logging.getLogger(__name__)
PROFILE_SCHEMA_VERSION = 1
STAGE_VERSION = {"ingest": 1, "flow": 2, "cameras": 3, "trajectory": 2, "fit": 3, "static": 2, "metrics": 2}
STAGES = tuple(STAGE_VERSION)
_START = object()  # _advance: start a generator rather than send it a fit
# camera backends use every core themselves (COLMAP's mapper, VGGT on the GPU): the clips of a pack
# estimate theirs one at a time, whatever the threads of profile_pack
_ESTIMATE_LOCK = threading.Lock()


def git_hash() -> str:
    """HEAD of the checkout this package runs from, with ``-dirty`` when tracked files differ from it
    (a copied working tree, e.g. one sent to a GPU machine, is then not mistaken for that commit)."""
    here = Path(__file__).parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                              cwd=here).stdout.strip()
        if not head:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=10, cwd=here).stdout.strip()
        return head + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def code_sha256(root: Path | None = None) -> str:
    """Hash of the package's Python sources (paths and bytes; first 16 hex digits): names the code that
    ran where ``git`` cannot, e.g. a copied tree whose ``.git`` is stale. Compare with the value at a
    commit: ``python -c "from geot2v.profile import code_sha256; print(code_sha256())"``. The running
    package's own hash is computed once per process (every profile records it)."""
    return _own_code_sha256() if root is None else _sources_sha256(Path(root))


@functools.lru_cache(maxsize=1)
def _own_code_sha256() -> str:
    return _sources_sha256(Path(__file__).parent)


def _sources_sha256(root: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def check_until(until: str | None) -> None:
    """``until`` must name a stage that has a later one (a typed error, before any work)."""
    if until is not None and until not in STAGES[:-1]:
        raise SpecError("until", f"cannot stop after {until!r} (stages: {', '.join(STAGES[:-1])})")


class _Stopped(Exception):
    """Raised after the stage named by ``Profiler.run(until=...)``."""


INPUT_FLAGS = ("truncated_input", "short_input", "upscaled_input", "mixed_size_input")


def input_flags(meta: dict, fmt) -> list[tuple[str, str]]:
    """What the fair format had to do to a clip that a reader of its numbers must know: a decode that
    stopped early, fewer source frames than the format (repeated to fill it), frames smaller than the
    format (upscaled), frames of several sizes. Each as (flag, note).

    >>> from geot2v.clip import FairFormat
    >>> [f for f, _ in input_flags({"truncated": "EOFError", "fair_format": {"source_n_frames": 22,
    ...     "source_hw": [8, 8]}}, FairFormat())]
    ['truncated_input', 'short_input', 'upscaled_input']
    """
    ff = meta.get("fair_format", {})
    out = []
    if meta.get("truncated"):
        out.append(("truncated_input", f"the decode stopped early ({meta['truncated']}): "
                                       f"{ff.get('source_n_frames')} frames read"))
    n = ff.get("source_n_frames")
    if n is not None and n < fmt.n_frames:
        out.append(("short_input", f"{n} source frames for {fmt.n_frames}: frames repeat in the fair format"))
    hw = ff.get("source_hw")
    if hw and min(hw) < fmt.size:
        out.append(("upscaled_input", f"{hw[1]}x{hw[0]} frames upscaled to the {fmt.size}x{fmt.size} fair format"))
    if meta.get("mixed_sizes"):
        out.append(("mixed_size_input", f"frames of several sizes {meta['mixed_sizes']} brought to one"))
    return out


def _load_npz(path) -> dict:
    """Every array of an ``.npz`` stage file, read now (so a truncated file fails here, not later)."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


class StageCache:
    """``OUT/stages/<stage>-<key>.<ext>``: content-addressed stage results. A file that cannot be read
    back is named in the log and in :attr:`discarded`, removed, and its stage computed again."""

    def __init__(self, root: Path):
        self.root = Path(root) / "stages"
        self.root.mkdir(parents=True, exist_ok=True)
        self.discarded: list[str] = []

    def read(self, stage: str, key: str, ext: str, loader):
        """``loader(path)`` of the cached result, or None when there is none or it is unreadable."""
        p = self.path(stage, key, ext)
        if not p.exists():
            return None
        try:
            return loader(p)
        except Exception as e:  # a truncated or foreign file: any reader error means "not a result"
            log.warning("%s: unreadable stage cache (%s: %s); discarded, the %s stage runs again",
                        p, type(e).__name__, e, stage)
            self.discarded.append(f"{p.name}: {type(e).__name__}")
            for q in p.parent.glob(f"{stage}-{key}.*"):
                q.unlink(missing_ok=True)
            return None

    def key(self, stage: str, inputs: dict, config: dict) -> str:
        return hash_obj({"stage": stage, "v": STAGE_VERSION[stage], "code": geot2v.__version__,
                         "inputs": inputs, "config": config})

    def path(self, stage: str, key: str, ext: str) -> Path:
        return self.root / f"{stage}-{key}.{ext}"


def _resolve_rasterizer(name: str, device: str) -> str:
    from geot2v.splat.render import gsplat_available

    if name == "auto":
        return "gsplat" if device.startswith("cuda") and gsplat_available() else "torch"
    return name


def check_preset_ready(preset: Preset, weights_dir=None) -> dict:
    """Fail up front when a required backend package or weight is missing."""
    found = {}
    if preset.lpips == "required" or preset.flow == "raft" or preset.camera == "vggt":
        from geot2v.weights import ALEXNET, LPIPS_ALEX, RAFT_LARGE, VGGT_1B, find_all

        need = []
        if preset.lpips == "required":
            need += [ALEXNET, LPIPS_ALEX]
        if preset.flow == "raft":
            need.append(RAFT_LARGE)
        if preset.camera == "vggt":
            need.append(VGGT_1B)
        found.update(find_all(need, weights_dir))  # every missing or unverified file named at once
        if preset.camera == "vggt":
            try:
                import vggt  # noqa: F401
            except ImportError as e:
                raise BackendUnavailable(f"preset {preset.name!r} needs the 'vggt' package: {e}") from None
    return found


class Profiler:
    """Runs the stages for one clip into one output directory."""

    def __init__(self, preset: Preset | str = "offline", out=".", weights_dir=None, device: str | None = None,
                 camera: str | None = None, progress=None, on_stage=None):
        import torch

        self.preset = get_preset(preset) if isinstance(preset, str) else preset
        if camera:
            self.preset = self.preset.replace(camera=camera)
        self.out = Path(out)
        self.cache = StageCache(self.out)
        self.weights_dir = weights_dir
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.rasterizer = _resolve_rasterizer(self.preset.rasterizer, self.device)
        self.progress = progress
        self.on_stage = on_stage  # called with (stage, seconds since the run started) after each stage
        self.weight_hashes = check_preset_ready(self.preset, weights_dir)

    # --------------------------------------------------------------------- stages
    def _ingest(self, source, gt_path=None, fps=None):
        from geot2v.io.video import load_fair

        clip = load_fair(source, self.preset.fmt, fps=fps)
        gt = None
        if gt_path:
            from geot2v.groundtruth import GroundTruth

            gt = GroundTruth.load(gt_path)
            n_src = clip.meta["fair_format"]["source_n_frames"]
            if gt.K is not None and len(gt.K) != n_src:
                raise StageFailed("ingest", f"ground truth {gt_path} has {len(gt.K)} cameras for {n_src} frames")
            gt = gt.to_fair(clip.meta["fair_format"])
            if gt.depth is not None and gt.depth.shape[1:3] != clip.frames.shape[1:3]:
                raise StageFailed("ingest", f"ground truth {gt_path} has {gt.depth.shape[2]}x{gt.depth.shape[1]} depth maps "
                                  f"for {clip.frames.shape[2]}x{clip.frames.shape[1]} fair-format frames (render it at the "
                                  "preset's size)")
        return clip, gt

    def _flow(self, frames, key, source_indices=None):
        from geot2v.flow import get_flow_backend
        from geot2v.metrics.flow import cemr_pairs

        p = self.cache.path("flow", key, "npz")
        hit = self.cache.read("flow", key, "npz", _load_npz)
        if hit is not None:
            return hit
        fb = get_flow_backend(self.preset.flow, **self.preset.flow_config)
        pairs = cemr_pairs(len(frames), source_indices=source_indices)
        mags, sel = [], {}
        for i in range(len(frames) - 1):
            f = fb(frames[i], frames[i + 1])
            mags.append(float(np.linalg.norm(f, axis=-1).mean()))
            if i in pairs:
                sel[i] = f
        res = {"pair_mean_mag": np.array(mags), "cemr_pairs": np.array(pairs),
               "cemr_flows": np.stack([sel[i] for i in pairs])}
        write_npz(p, **res)
        return res

    def _cameras(self, frames, gt, key, source=None, fps=None, size=None):
        """Cameras of the fair-format ``frames``; estimated from the clip read at ``size`` when that is
        larger (the same centre crop, so only the intrinsics scale, up to the rounding of the crop)."""
        import dataclasses

        from geot2v.camera import get_camera_backend
        from geot2v.io.video import load_fair
        from geot2v.records import Cameras

        p = self.cache.path("cameras", key, "npz")

        def load(path):
            z = _load_npz(path)
            meta = json.loads(str(z["meta"]))
            return Cameras(K=z["K"], T_w2c=z["T"], frame_status=meta["frame_status"], points=z["points"],
                           colors=z["colors"], backend=meta["backend"], provenance=meta["provenance"],
                           evidence=meta["evidence"])
        hit = self.cache.read("cameras", key, "npz", load)
        if hit is not None:
            return hit
        kw = dict(self.preset.camera_config)
        kw.setdefault("max_points", self.preset.max_init_points)  # A6: at most 120k points
        if self.preset.camera == "vggt":
            kw.setdefault("weights_dir", self.weights_dir)
        be = get_camera_backend(self.preset.camera, **kw)
        n = frames.shape[1]
        larger = bool(size) and size != n
        src = load_fair(source, dataclasses.replace(self.preset.fmt, size=size), fps=fps).frames if larger else frames
        with _ESTIMATE_LOCK:
            cams = be.estimate(src, self.out / "work" / "cameras", gt=gt)
        if larger:
            K = cams.K.copy()
            K[:, :2] *= n / size
            cams = dataclasses.replace(cams, K=K, provenance={**cams.provenance, "estimated_at": size, "used_at": n})
        from geot2v.io.atomic import canonical_json

        meta = {"frame_status": cams.frame_status, "backend": cams.backend, "provenance": cams.provenance,
                "evidence": cams.evidence}
        write_npz(p, K=cams.K, T=cams.T_w2c, points=cams.points, colors=cams.colors, meta=np.array(canonical_json(meta)))
        return cams

    def _fit(self, frames, cams, key, train_idx):
        """The fit stage: from the cache, or a :class:`FitRequest` yielded to whoever drives this
        profile (alone, or packed with other clips' requests), which sends the fit back."""
        import dataclasses

        import torch

        from geot2v.splat.deform import DeformField
        from geot2v.splat.gaussians import random_points_in_frusta
        from geot2v.splat.train import FitJob, GaussianFit

        cfg = dataclasses.replace(self.preset.train, rasterizer=self.rasterizer)
        p = self.cache.path("fit", key, "pt")

        def load(path):
            sd = torch.load(path, map_location=self.device, weights_only=True)
            meta = json.loads(self.cache.path("fit", key, "json").read_text())
            params = {k[6:]: v.to(self.device) for k, v in sd.items() if k.startswith("gauss.")}
            field = None
            if cfg.deform:
                field = DeformField(cfg.deform_depth, cfg.deform_width, cfg.xyz_freqs, cfg.t_freqs).to(self.device)
                field.load_state_dict({k[6:]: v for k, v in sd.items() if k.startswith("field.")})
            return GaussianFit(params, field, cfg, meta["n_frames"], meta["deform_active"], meta["history"],
                               meta["timings"], meta["train_frames"]), meta
        hit = self.cache.read("fit", key, "pt", load)
        if hit is not None:
            return hit
        pts, cols = cams.points, cams.colors
        notes = {}
        if len(pts) < self.preset.min_init_points:
            from geot2v.splat.gaussians import scene_extent

            ext = scene_extent(cams.T_w2c, pts if len(pts) else None)
            n_add = self.preset.min_init_points - len(pts)
            rp, rc = random_points_in_frusta(cams.K, cams.T_w2c, n_add, 0.3 * ext, 6.0 * ext, frames.shape[2], cfg.seed)
            pts, cols = np.concatenate([pts, rp]), np.concatenate([cols, rc])
            notes["init"] = f"{n_add} random frustum points supplement {len(cams.points)} backend points"
        fit = yield FitRequest(FitJob(frames, cams.K, cams.T_w2c, pts, cols, train_idx), cfg, self.device,
                               self.progress)
        with atomic_path(p, suffix=".pt") as tmp:
            torch.save(fit.state_dict(), tmp)
        meta = {"n_frames": fit.n_frames, "deform_active": fit.deform_active, "history": fit.history,
                "timings": fit.timings, "train_frames": fit.train_frames, "n_init_points": int(len(pts)),
                "notes": notes, "config": asdict(cfg)}
        write_json(self.cache.path("fit", key, "json"), meta)
        return fit, meta

    def _static(self, fit, cams, key, size):
        from geot2v.splat.static import collapse, flexible, render_views

        p = self.cache.path("static", key, "npz")
        hit = self.cache.read("static", key, "npz", _load_npz)
        if hit is not None:
            return hit
        t0 = time.perf_counter()
        offs = fit.offsets_at([fit.tau(t) for t in range(fit.n_frames)])  # every frame's, once for all three
        flex = render_views(fit, lambda t: flexible(fit, t, offs), cams.K, cams.T_w2c, size, self.rasterizer)
        self._median_gs = collapse(fit, "median", offsets=offs)  # also the PLY's
        med = render_views(fit, self._median_gs, cams.K, cams.T_w2c, size, self.rasterizer)
        mean = render_views(fit, collapse(fit, "mean", offsets=offs), cams.K, cams.T_w2c, size, self.rasterizer)
        q = lambda x: np.clip(np.round(x * 255), 0, 255).astype(np.uint8)
        res = {"flexible": q(flex), "median": q(med), "mean": q(mean), "render_s": np.array(time.perf_counter() - t0)}
        write_npz(p, **res)
        return res

    # ----------------------------------------------------------------------- run
    def run(self, source, gt_path=None, fps=None, prompt: str | None = None, clip_id: str | None = None,
            until: str | None = None) -> dict:
        """Profile one clip; always returns (and writes) a profile dict, even on failure.

        ``until``: stop after that stage (e.g. ``cameras`` on a CPU machine, the rest later on a GPU
        one). The stopped profile is marked ``retry`` and not ok; a later run resumes from the cache.
        """
        res = profile_pack([(self, self.steps(source, gt_path, fps, prompt, clip_id, until))])[0]
        if isinstance(res, BaseException):
            raise res
        return res

    def steps(self, source, gt_path=None, fps=None, prompt: str | None = None, clip_id: str | None = None,
              until: str | None = None):
        """:meth:`run` as a generator: it yields one :class:`FitRequest` when its fit stage needs the
        trainer (not when the fit is cached), expects the :class:`GaussianFit` sent back (or the
        :class:`StageFailed` thrown in), and returns the profile. :func:`profile_pack` drives several."""
        check_until(until)
        t_all = time.perf_counter()
        pr = self.preset
        prof = empty_profile(pr, source, clip_id, prompt, self.rasterizer, self.weight_hashes, self.device)
        self._clear_stale_outputs(source)

        def unfinished(stage: str) -> None:
            # until this run writes its own record, the folder says it is unfinished (never an older ok
            # record) and which stage is running
            write_json(self.out / "profile.json", {**prof, "status": {
                **status, "ok": False, "failed_stage": stage, "retry": True,
                "reason": f"unfinished: running the {stage} stage"}})

        self._median_gs = None  # the MedianGS geometry, once the static stage computes it (not when cached)
        timings = prof["timings"]
        status = prof["status"]
        stage = "ingest"
        unfinished(stage)

        def finished(name: str) -> None:  # record a completed stage; stop here if asked to
            status["completed"].append(name)
            if name != STAGES[-1] and until != name:
                unfinished(STAGES[STAGES.index(name) + 1])
            if self.on_stage is not None:
                self.on_stage(name, time.perf_counter() - t_all)
            if until == name:
                raise _Stopped(name)

        try:
            t = time.perf_counter()
            clip, gt = self._ingest(source, gt_path, fps)
            frames = clip.frames
            timings["ingest_s"] = time.perf_counter() - t
            prof["input"].update(sha256=clip.sha256, fair_format=clip.meta["fair_format"],
                                 reader=clip.meta.get("reader"), gt_path=str(gt_path) if gt_path else None)
            in_key = hash_obj({"sha": clip.sha256, "fmt": config_dict(pr.fmt)})
            for flag, note in input_flags(clip.meta, pr.fmt):
                status["flags"].append(flag)
                status["notes"].append(note)
            finished("ingest")

            stage = "flow"
            t = time.perf_counter()
            fk = self.cache.key("flow", {"clip": in_key}, {"flow": pr.flow, "cfg": pr.flow_config})
            fl = self._flow(frames, fk, clip.meta["fair_format"].get("source_indices"))
            timings["flow_s"] = time.perf_counter() - t
            # F_orig is defined in px/frame at 256^2 (A5): a preset working at another size reports its
            # measured flow in those units (flow in pixels scales linearly with the frame size)
            from geot2v.trajectory import FLOW_REFERENCE_SIZE

            unit = FLOW_REFERENCE_SIZE / pr.fmt.size
            f_orig = unit * float(np.mean(fl["pair_mean_mag"]))
            prof["metrics"]["flow"] = f_orig
            prof["per_frame"]["flow_magnitude"] = (unit * fl["pair_mean_mag"]).tolist()
            prof["provenance"]["flow_units"] = {"px_at": FLOW_REFERENCE_SIZE, "measured_at": pr.fmt.size, "scale": unit}
            if not f_orig >= pr.gate.flow_threshold:  # evidence is a property of the video, known now
                status["flags"].append("low_evidence")
            finished("flow")

            stage = "cameras"
            t = time.perf_counter()
            gt_key = hash_obj(str(gt_path)) if gt_path else None
            cam_size = pr.camera_size if pr.camera != "oracle" and pr.camera_size > pr.fmt.size else pr.fmt.size
            ck = self.cache.key("cameras", {"clip": in_key, "gt": gt_key},
                                {"camera": pr.camera, "cfg": pr.camera_config,
                                 **({"size": cam_size} if cam_size != pr.fmt.size else {})})
            cams = self._cameras(frames, gt, ck, source=source, fps=fps, size=cam_size)
            timings["cameras_s"] = time.perf_counter() - t
            prof["cameras"] = cams.summary()
            prof["metrics"]["camera_confidence"] = cams.evidence.get("camera_confidence", float("nan"))
            self._write_camera_outputs(cams, frames.shape[1:3])
            if not cams.ok:
                raise StageFailed("cameras", cams.provenance.get("error")
                                  or f"{int((~cams.posed).sum())} of {cams.n_frames} frames have no pose")
            finished("cameras")

            stage = "trajectory"
            from geot2v.trajectory import active_gate, family_compliance, prompt_family, trajectory_descriptors

            traj = trajectory_descriptors(cams.T_w2c, cams.K, frames.shape[2])
            gate = active_gate(f_orig, traj, pr.gate)
            prof["trajectory"] = traj.as_dict()
            prof["gate"] = gate.as_dict()
            prof["metrics"].update(turn=traj.turn_deg, path_per_step=traj.path_per_step, jitter=traj.jitter,
                                   hfov_range=traj.hfov_range_deg)
            if prompt:
                fam = prompt_family(prompt)
                prof["prompt_family"] = family_compliance(fam, cams.T_w2c, traj).as_dict()
            if not gate.active:
                status["flags"].append("under_acquired")
            if not traj.ok:
                status["flags"].append("failed_camera_diagnostic")
            if cams.evidence.get("camera_confidence", 1.0) < 0.5:
                status["flags"].append("camera_untrusted")
            finished("trajectory")

            stage = "fit"
            t = time.perf_counter()
            n = len(frames)
            held = [i for i in range(n) if pr.heldout_every and i % pr.heldout_every == 0]
            train_idx = [i for i in range(n) if i not in held]
            kk = self.cache.key("fit", {"clip": in_key, "cams": ck},
                                {"train": config_dict(pr.train), "rast": self.rasterizer, "held": held,
                                 "init": [pr.max_init_points, pr.min_init_points]})
            fit, fit_meta = yield from self._fit(frames, cams, kk, train_idx)
            timings["fit_s"] = time.perf_counter() - t
            prof["fit"] = {k: fit_meta[k] for k in ("history", "timings", "n_init_points", "notes", "train_frames")}
            prof["fit"]["n_gaussians"] = int(len(fit.params["means"]))
            finished("fit")

            stage = "static"
            t = time.perf_counter()
            sk = self.cache.key("static", {"fit": kk}, {"rast": self.rasterizer})
            rend = self._static(fit, cams, sk, frames.shape[1:3])
            timings["static_s"] = time.perf_counter() - t
            finished("static")

            stage = "metrics"
            t = time.perf_counter()
            self._metrics(prof, frames, rend, fl, fit, held)
            timings["metrics_s"] = time.perf_counter() - t
            finished("metrics")
            self._write_artifacts(frames, rend, fl, fit, prof)
        except _Stopped as e:
            status["stopped_after"] = str(e)
            status["retry"] = True
            status["reason"] = f"stopped after the {e} stage (until={e}); a later run resumes from the stage cache"
            status["skipped"] = [s for s in STAGES if s not in status["completed"]]
        except (GeoT2VError, RuntimeError, ValueError, OSError) as e:
            if isinstance(e, (WeightsMissing, BackendUnavailable)):
                raise
            reason = str(e.reason) if isinstance(e, StageFailed) else f"{type(e).__name__}: {e}"
            status["failed_stage"] = stage
            status["reason"] = reason
            if not isinstance(e, GeoT2VError):
                status["traceback"] = traceback.format_exc(limit=6)
            status["skipped"] = [s for s in STAGES if s not in status["completed"] and s != stage]
            log.warning("profile of %s stopped at %s: %s", source, stage, reason)
        timings["total_s"] = time.perf_counter() - t_all
        if self.cache.discarded:
            status["notes"].append("unreadable stage cache discarded and recomputed: " + "; ".join(self.cache.discarded))
        status["ok"] = status["failed_stage"] is None and "stopped_after" not in status
        write_json(self.out / "profile.json", prof)
        return prof

    OUTPUTS = ("contact_sheet.png", "previews.npz", "gaussians.ply", "colmap", "work")  # a clip's own files

    def _clear_stale_outputs(self, source) -> None:
        """Remove the user-facing files of an earlier run of another input (or of an unreadable record)
        from this folder, so that it never shows one clip's renders beside another's profile. The stage
        cache stays: it is content-addressed."""
        import shutil

        from geot2v.io.video import input_sha256

        p = self.out / "profile.json"
        if not p.exists():
            return
        try:
            old = read_json(p).get("input", {})
            same = old.get("source") == str(source)
            if same and old.get("sha256") is not None:
                same = old["sha256"] == input_sha256(source)
        except (GeoT2VError, OSError):
            same = False
        if same:
            return
        for name in self.OUTPUTS:
            q = self.out / name
            if q.is_dir():
                shutil.rmtree(q, ignore_errors=True)
            elif q.exists():
                q.unlink()

    # --------------------------------------------------------------------- metrics
    def _metrics(self, prof, frames, rend, fl, fit, held):
        from geot2v.flow import get_flow_backend
        from geot2v.metrics.flow import CEMR_STILL_PX, cemr
        from geot2v.metrics.image import DISTANCES, per_frame_errors
        from geot2v.splat.deform import deformation_energy
        from geot2v.trajectory import FLOW_REFERENCE_SIZE

        pr = self.preset
        m, pf = prof["metrics"], prof["per_frame"]
        eval_idx = held if held else list(range(len(frames)))
        prof["evaluation_frames"] = eval_idx
        dists = dict(DISTANCES)
        lp = None
        if "lpips" in pr.distances or pr.lpips in ("required", "if-available"):
            try:
                from geot2v.weights import load_lpips

                lp = load_lpips(self.weights_dir, device=self.device)
                prof["provenance"]["weights"].update({f"lpips:{k}": v for k, v in lp.hashes.items()})
            except (WeightsMissing, BackendUnavailable) as e:
                if pr.lpips == "required":
                    raise
                prof["status"]["notes"].append(f"LPIPS not computed: {e}")
        if lp is not None:
            dists["lpips"] = lp.per_frame
        v = frames[eval_idx]
        errs = {k: per_frame_errors(v, rend[k][eval_idx], dists, self.device) for k in ("flexible", "median", "mean")}
        for name in dists:
            e_fit, e_med, e_mean = errs["flexible"][name], errs["median"][name], errs["mean"][name]
            m[f"e_fit_{name}"] = float(np.mean(e_fit))
            m[f"e_med_{name}"] = float(np.mean(e_med))
            m[f"e_mean_{name}"] = float(np.mean(e_mean))
            pf[f"e_fit_{name}"] = e_fit.tolist()
            pf[f"e_med_{name}"] = e_med.tolist()
        prim = pr.primary if f"e_med_{pr.primary}" in m else "dssim"
        m["distance"] = prim
        m["e_fit"] = m[f"e_fit_{prim}"]
        m["e_med"] = m[f"e_med_{prim}"]
        m["sf_gap"] = m["e_med"] - m["e_fit"]
        m["psnr_med"], m["psnr_fit"] = m["e_med_psnr"], m["e_fit_psnr"]
        m["ssim_med"], m["ssim_fit"] = m["e_med_ssim"], m["e_fit_ssim"]
        fb = get_flow_backend(pr.flow, **pr.flow_config)
        pairs = [int(i) for i in fl["cemr_pairs"]]
        f_med = np.stack([fb(rend["median"][i], rend["median"][i + 1]) for i in pairs])
        c, per_pair = cemr(fl["cemr_flows"], f_med, still=CEMR_STILL_PX * pr.fmt.size / FLOW_REFERENCE_SIZE)
        m["cemr"] = c
        prof["cemr"] = {"pairs": [[i, i + 1] for i in pairs], "per_pair": per_pair, "flow_backend": pr.flow,
                        "render_flow_mean_mag": [float(np.linalg.norm(f, axis=-1).mean()) for f in f_med]}
        if f_med.size and prof["metrics"]["flow"] < pr.gate.flow_threshold:
            prof["status"]["notes"].append("CEMR on a low-flow clip is a low-evidence warning (Sec. 4.5)")
        if fit.deform_active:
            m["e_deform"] = deformation_energy(fit.field, fit.params["means"], pr.deform_energy_times,
                                               pr.deform_energy_max_gaussians, pr.deform_energy_chunk, pr.train.seed)
        else:
            m["e_deform"] = float("nan")
            prof["status"]["notes"].append("deformation energy undefined: no deformation was trained")
        self._f_med = f_med  # kept for the contact sheet

    # ------------------------------------------------------------------- outputs
    def _write_camera_outputs(self, cams, hw):
        from geot2v.io.colmap_model import write_colmap_text

        if cams.posed.any():
            try:
                write_colmap_text(cams, tuple(hw), self.out / "colmap")
            except Exception as e:  # the model is an artifact; its failure must not stop the profile
                log.warning("could not write COLMAP model: %s", e)

    def _write_artifacts(self, frames, rend, fl, fit, prof):
        from geot2v.figures import cemr_contact_sheet, previews
        from geot2v.io.atomic import write_npz
        from geot2v.io.ply import write_ply

        cemr_contact_sheet(self.out / "contact_sheet.png", frames, rend["flexible"], rend["median"],
                           fl["cemr_flows"], self._f_med, [int(i) for i in fl["cemr_pairs"]], prof["metrics"])
        write_npz(self.out / "previews.npz", **previews(frames, rend["flexible"], rend["median"]))
        from geot2v.splat.static import collapse

        write_ply(self.out / "gaussians.ply", fit.params,
                  self._median_gs if self._median_gs is not None else collapse(fit, "median"))


@dataclass
class FitRequest:
    """A clip's fit stage asking for the trainer: its job, config, device and progress callback."""

    job: object  # splat.train.FitJob
    cfg: object  # splat.train.TrainConfig
    device: str
    progress: object = None

    def pack_key(self):
        """Requests with equal keys can be fitted in one pack (one config, device and frame size)."""
        return (hash_obj(asdict(self.cfg)), self.device, self.job.frames.shape[1:3])


def profile_pack(items: list, threads: int | None = None) -> list:
    """Drive several clips' :meth:`Profiler.steps` generators: each runs its stages up to the fit;
    the fits that have to be trained go to the trainer together, one pack per (config, device,
    frame size) (``Trainer.fit_pack``: one training loop, batched kernels), and each clip then
    finishes its own later stages. One clip's failure, at any stage, is that clip's profile only.
    Returns, in the order of ``items`` ((profiler, generator) pairs), each clip's profile, or the
    exception that a profile does not record itself (a missing weight or backend).

    The clips' own stages before and after the fit are independent of each other and run on
    ``threads`` threads (default: one per clip, at most the process's torch threads, which a panel
    worker gets as its share of the cores); decoding, Farneback, the
    metrics and the artifacts' encoding release the GIL, and GPU renders queue on the device.
    While they run, each thread's torch and OpenCV kernels get its share of the cores (``cores //
    threads``), not all of them each (16 clips' metrics on 16 threads had taken 26x their time alone,
    benchmarks/RESULTS.md, 2026-12-14); the fit between the two phases gets every core back.
    Camera estimation (COLMAP, VGGT) runs one clip at a time (:data:`_ESTIMATE_LOCK`)."""
    from concurrent.futures import ThreadPoolExecutor

    import torch

    from geot2v.splat.train import Trainer

    n = len(items)
    cores = torch.get_num_threads()
    threads = max(1, min(n, threads or cores))
    pool = ThreadPoolExecutor(threads, thread_name_prefix="clip") if threads > 1 else None
    share = max(1, cores // threads)

    def run(fn, *its):  # one phase of the clips' own stages, each thread on its share of the cores
        if pool is None:
            return list(map(fn, *its))
        import cv2

        cv_threads = cv2.getNumThreads()
        cv2.setNumThreads(share)
        try:
            return list(pool.map(functools.partial(_on_threads, share, fn), *its))
        finally:
            torch.set_num_threads(cores)  # the workers' setting is process-wide for MKL: the fit gets all
            cv2.setNumThreads(cv_threads)

    try:
        results: list = [None] * n
        waiting: dict = {}
        for i, step in enumerate(run(_advance, [gen for _, gen in items])):
            if isinstance(step, FitRequest):
                waiting.setdefault(step.pack_key(), []).append((i, step))
            else:
                results[i] = step
        for group in waiting.values():
            cfg, device = group[0][1].cfg, group[0][1].device
            progress = group[0][1].progress if len(group) == 1 else None
            try:
                fits = Trainer(cfg, device).fit_pack([req.job for _, req in group], progress)
            except (RuntimeError, ValueError) as e:  # the pack as a whole (e.g. out of memory): each clip says so
                reason = f"the packed fit of {len(group)} clip(s) failed: {type(e).__name__}: {e}"
                fits = [StageFailed("fit", reason)] * len(group)
            done = run(_advance, [items[i][1] for i, _ in group], fits)
            for (i, _), step in zip(group, done):
                results[i] = RuntimeError("a profile asked for a second fit") if isinstance(step, FitRequest) else step
        return results
    finally:
        if pool:
            pool.shutdown()


def _on_threads(n: int, fn, *args):
    """``fn(*args)`` with this thread's torch kernels on ``n`` threads (profile_pack's workers)."""
    import torch

    torch.set_num_threads(n)
    return fn(*args)


def _advance(gen, fit=_START):
    """One step of a clip's :meth:`Profiler.steps`: started, or sent its fit (or the fit's failure).
    Returns the next :class:`FitRequest`, the finished profile, or the exception it raised."""
    try:
        if fit is _START:
            return next(gen)
        return gen.throw(fit) if isinstance(fit, BaseException) else gen.send(fit)
    except StopIteration as done:
        return done.value
    except Exception as e:  # noqa: BLE001 - handed to the caller, the other clips go on
        return e


def empty_profile(pr: Preset, source, clip_id=None, prompt=None, rasterizer: str | None = None,
                  weight_hashes: dict | None = None, device: str | None = None) -> dict:
    """A profile before any stage ran (every metric NaN, status not ok): the one skeleton behind both
    the Profiler's records and the panel's records of clips whose worker died (``geot2v/schema.py``)."""
    import torch

    from geot2v.schema import METRIC_FIELDS

    return {
        "schema_version": PROFILE_SCHEMA_VERSION,
        "clip_id": clip_id or Path(str(source)).stem,
        "input": {"source": str(source), "sha256": None},  # filled once the input is read
        "prompt": prompt,
        "metrics": dict.fromkeys(METRIC_FIELDS + ("psnr_fit", "ssim_fit", "path_per_step", "jitter", "hfov_range"),
                                 float("nan")),
        "per_frame": {},
        "status": {"ok": False, "completed": [], "failed_stage": None, "reason": None, "skipped": [], "flags": [],
                   "notes": []},
        "gate": None, "trajectory": None, "cameras": None, "cemr": None, "fit": None, "prompt_family": None,
        "timings": {},
        "provenance": {
            "preset": pr.name, "preset_config": json.loads(json.dumps(asdict(pr), default=str)),
            "config_hash": hash_obj(config_dict(pr)),
            "backends": {"camera": pr.camera, "flow": pr.flow, "rasterizer": rasterizer or pr.rasterizer,
                         "distance": pr.primary},
            "versions": {"geot2v": geot2v.__version__, "torch": torch.__version__, "python": platform.python_version(),
                         **_pkg_versions()},
            "weights": dict(weight_hashes or {}), "seed": pr.train.seed, "git": git_hash(), "code_sha256": code_sha256(),
            "device": device, "device_name": _device_name(device),
            # CPU results are bit-identical for the same seed *and* thread count (reduction order)
            "torch_threads": torch.get_num_threads(),
        },
    }


def _device_name(device) -> str:
    """The accelerator's name (e.g. "NVIDIA H200") for timings to be read against, or the CPU's architecture."""
    import torch

    if device is not None and str(device).startswith("cuda") and torch.cuda.is_available():
        return torch.cuda.get_device_name(torch.device(device))
    return f"cpu ({platform.machine()})"


def _pkg_versions() -> dict:
    out = {}
    for mod in ("numpy", "cv2", "pycolmap", "gsplat"):
        try:
            out[mod] = __import__(mod).__version__
        except Exception:
            pass
    return out


def is_nan(x) -> bool:
    return x is None or (isinstance(x, float) and math.isnan(x))
