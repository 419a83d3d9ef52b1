"""The per-clip pipeline's driver: runs the declared stages (:mod:`geot2v.stages`) of one clip, or
of several whose fits train as one pack, into the clip's folder, and writes its ``profile.json``,
the one place that file is written (:func:`write_profile`), failures and unfinished runs included.

A stage's result is cached under ``OUT/stages/<stage>-<key>.*`` (the key hashes the stage, its
version, its inputs' keys, its config slice and the package version), so a rerun or a killed run
resumes. A stage that cannot produce a result records why in the status, and the later ones are
marked skipped.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import inspect
import json
import logging
import math
import platform
import shutil
import subprocess
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

import cv2
import torch

import geot2v
from geot2v.errors import BackendUnavailable, GeoT2VError, StageFailed, WeightsMissing
from geot2v.io.atomic import read_json, write_json
from geot2v.io.video import input_sha256
from geot2v.presets import Preset
from geot2v.records import ClipProfile, InputInfo, Provenance, Status
from geot2v.runspec import RunSpec
from geot2v.schema import METRIC_FIELDS
from geot2v.splat.train import Trainer
from geot2v.stages import (
    STAGE_VERSIONS,
    STAGES,
    Context,
    FitRequest,
    StageCache,
    wire,
    write_artifacts,
)
from geot2v.weights import ALEXNET, LPIPS_ALEX, RAFT_LARGE, VGGT_1B, find_all

log = logging.getLogger(__name__)
_START = object()  # _advance: start a generator rather than send it a fit


def git_hash() -> str:
    """HEAD of the checkout this package runs from, with ``-dirty`` when tracked files differ from
    it (a copied working tree, e.g. one sent to a GPU machine, is then not mistaken for that
    commit)."""
    here = Path(__file__).parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, cwd=here
        ).stdout.strip()
        if not head:
            return "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
            cwd=here,
        ).stdout.strip()
        return head + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def code_sha256(root: Path | None = None) -> str:
    """Hash of the package's Python sources (paths and bytes; first 16 hex digits): names the code
    that ran where ``git`` cannot, e.g. a copied tree whose ``.git`` is stale. Compare with the
    value at a commit: ``python -c "from geot2v.profile import code_sha256; print(code_sha256())"``.
    The running package's own hash is computed once per process (every profile records it)."""
    return _own_code_sha256() if root is None else _sources_sha256(Path(root))


@functools.lru_cache(maxsize=1)
def _own_code_sha256() -> str:
    return _sources_sha256(Path(__file__).parent)


def _sources_sha256(root: Path) -> str:
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def check_preset_ready(preset: Preset, weights_dir=None) -> dict:
    """Fail up front when a required backend package or weight is missing."""
    found = {}
    if preset.lpips == "required" or preset.flow == "raft" or preset.camera == "vggt":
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
                import vggt  # noqa: F401 - optional
            except ImportError as e:
                raise BackendUnavailable(
                    f"preset {preset.name!r} needs the 'vggt' package: {e}"
                ) from None
    return found


class _Stopped(Exception):
    """Raised after the stage named by the run's ``until``."""


class Profiler:
    """Runs the stages of one clip into one output directory, as the :class:`RunSpec` says (a preset
    or its name is the spec of that preset); ``progress(it, total, row)`` hears from the fit,
    ``on_stage(stage, seconds)`` after each stage."""

    # a clip's own files
    OUTPUTS = (
        "contact_sheet.png",
        "previews.npz",
        "gaussians.ply",
        "colmap",
        "work",
    )

    def __init__(
        self, spec: RunSpec | Preset | str = "offline", out=".", progress=None, on_stage=None
    ):
        self.spec = RunSpec.build(spec) if isinstance(spec, (RunSpec, str)) else RunSpec(spec)
        self.preset = self.spec.preset
        self.out = Path(out)
        self.cache = StageCache(self.out)
        self.device = self.spec.resolved_device()
        self.rasterizer = self.spec.rasterizer(self.device)
        self.progress = progress
        self.on_stage = on_stage
        self.weight_hashes = check_preset_ready(self.preset, self.spec.weights_dir)

    def run(
        self, source, gt_path=None, fps=None, prompt: str | None = None, clip_id: str | None = None
    ) -> ClipProfile:
        """Profile one clip; always returns (and writes) its profile, even on failure. With the
        spec's ``until``, the profile stops after that stage, marked ``retry`` and not ok; a later
        run resumes from the stage cache."""
        res = profile_pack([(self, self.steps(source, gt_path, fps, prompt, clip_id))])[0]
        if isinstance(res, BaseException):
            raise res
        return res

    def steps(
        self, source, gt_path=None, fps=None, prompt: str | None = None, clip_id: str | None = None
    ):
        """:meth:`run` as a generator: it yields one :class:`~geot2v.stages.FitRequest` when its fit
        stage needs the trainer (not when the fit is cached), expects the fit sent back (or the
        :class:`StageFailed` thrown in), and returns the profile. :func:`profile_pack` drives
        several."""
        t_all = time.perf_counter()
        ctx = Context(
            self.spec,
            self.device,
            self.rasterizer,
            self.out,
            self.cache,
            source,
            gt_path,
            fps,
            prompt,
            self.progress,
        )
        profile = new_profile(
            self.spec,
            source,
            clip_id,
            prompt,
            gt_path,
            self.rasterizer,
            self.weight_hashes,
            self.device,
        )
        self._clear_stale_outputs(source)
        timings, completed, end = {}, [], {}
        stage = STAGES[0]
        try:
            for stage in STAGES:
                write_profile(self.out, _unfinished(profile, stage.name, completed, timings))
                t = time.perf_counter()
                args = wire(stage.run, ctx.records)
                rec = (
                    (yield from stage.run(ctx, **args))
                    if inspect.isgeneratorfunction(stage.run)
                    else stage.run(ctx, **args)
                )
                timings[f"{stage.name}_s"] = time.perf_counter() - t
                ctx.records[stage.name] = rec
                profile = rec.apply(profile)
                completed.append(stage.name)
                if self.on_stage is not None:
                    self.on_stage(stage.name, time.perf_counter() - t_all)
                if self.spec.until == stage.name:
                    raise _Stopped(stage.name)
            write_artifacts(ctx, profile, **wire(write_artifacts, ctx.records))
        except _Stopped as e:
            end = {
                "stopped_after": str(e),
                "retry": True,
                "reason": f"stopped after the {e} stage (until={e}); a later run resumes from the "
                "stage cache",
                "skipped": tuple(s.name for s in STAGES if s.name not in completed),
            }
        except (GeoT2VError, RuntimeError, ValueError, OSError) as e:
            if isinstance(e, (WeightsMissing, BackendUnavailable)):
                raise
            end = _failure(e, stage.name, completed)
            if getattr(e, "record", None) is not None:  # what a failed stage still found
                profile = e.record.apply(profile)
            log.warning("profile of %s stopped at %s: %s", source, stage.name, end["reason"])
        timings["total_s"] = time.perf_counter() - t_all
        profile = self._finished(profile, completed, end, timings)
        write_profile(self.out, profile)
        return profile

    def _finished(
        self, profile: ClipProfile, completed: list, end: dict, timings: dict
    ) -> ClipProfile:
        """The profile with its final status (the stages completed, how it ended, the stage cache's
        notes) and its timings."""
        notes = (
            ("unreadable stage cache discarded and recomputed: " + "; ".join(self.cache.discarded),)
            if self.cache.discarded
            else ()
        )
        status = dataclasses.replace(
            profile.status,
            completed=tuple(completed),
            notes=profile.status.notes + notes,
            ok=not end,
            **end,
        )
        return profile.replace(status=status, timings=timings)

    def _clear_stale_outputs(self, source) -> None:
        """Remove the user-facing files of an earlier run of another input (or of an unreadable
        record) from this folder, so that it never shows one clip's renders beside another's
        profile. The stage cache stays: it is content-addressed."""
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


def _unfinished(profile: ClipProfile, stage: str, completed: list, timings: dict) -> ClipProfile:
    """The record a clip's folder holds while ``stage`` runs: never an older ok record, and it says
    which stage."""
    status = dataclasses.replace(
        profile.status,
        completed=tuple(completed),
        ok=False,
        failed_stage=stage,
        retry=True,
        running=stage,
        reason=f"unfinished: running the {stage} stage",
    )
    return profile.replace(status=status, timings=dict(timings))


def _failure(e: Exception, stage: str, completed: list) -> dict:
    """The status fields of a profile that failed at ``stage`` with ``e``."""
    end = {
        "failed_stage": stage,
        "reason": str(e.reason) if isinstance(e, StageFailed) else f"{type(e).__name__}: {e}",
        "skipped": tuple(s.name for s in STAGES if s.name not in completed and s.name != stage),
    }
    if not isinstance(e, GeoT2VError):
        end["traceback"] = traceback.format_exc(limit=6)
    return end


def write_profile(out, profile: ClipProfile) -> Path:
    """Write ``profile`` as ``out/profile.json`` (atomically): the one writer of that file."""
    path = Path(out) / "profile.json"
    write_json(path, profile.to_dict())
    return path


def new_profile(
    spec: RunSpec,
    source,
    clip_id=None,
    prompt=None,
    gt_path=None,
    rasterizer: str | None = None,
    weight_hashes: dict | None = None,
    device: str | None = None,
) -> ClipProfile:
    """A profile before any stage ran (every metric NaN, status not ok): the skeleton of the
    Profiler's records and of the panel's records of clips whose worker died."""
    pr = spec.preset
    prov = Provenance(
        preset=pr.name,
        preset_config=json.loads(json.dumps(asdict(pr), default=str)),
        config_hash=spec.config_hash,
        backends={
            "camera": pr.camera,
            "flow": pr.flow,
            "rasterizer": rasterizer or pr.rasterizer,
            "distance": pr.primary,
        },
        versions={
            "geot2v": geot2v.__version__,
            "torch": torch.__version__,
            "python": platform.python_version(),
            **_pkg_versions(),
        },
        weights=dict(weight_hashes or {}),
        seed=pr.train.seed,
        git=git_hash(),
        code_sha256=code_sha256(),
        device=device,
        device_name=_device_name(device),
        # CPU results are bit-identical for the same seed *and* thread count (reduction order)
        torch_threads=torch.get_num_threads(),
        stage_versions=dict(STAGE_VERSIONS),
    )
    metrics = dict.fromkeys(
        METRIC_FIELDS + ("psnr_fit", "ssim_fit", "path_per_step", "jitter", "hfov_range"), math.nan
    )
    return ClipProfile(
        clip_id=clip_id or Path(str(source)).stem,
        prompt=prompt,
        provenance=prov,
        metrics=metrics,
        input=InputInfo(str(source), gt_path=str(gt_path) if gt_path else None),
    )


def write_failure(
    out, spec: RunSpec, row: dict, reason: str, stage: str, retry: bool = False
) -> Path:
    """A failure record for a manifest row whose profile never ran to its own end (its worker died,
    or a backend raised past the profile's handling)."""
    prof = new_profile(spec, row.get("path"), row["clip_id"], row.get("prompt") or None)
    prof = prof.replace(status=Status(failed_stage=stage, reason=reason, retry=retry))
    Path(out).mkdir(parents=True, exist_ok=True)
    return write_profile(out, prof)


def profile_pack(items: list, threads: int | None = None) -> list:
    """Drive several clips' :meth:`Profiler.steps` generators: each runs its stages up to the fit;
    the fits that have to be trained go to the trainer together, one pack per (config, device,
    frame size) (``Trainer.fit_pack``: one training loop, batched kernels), and each clip then
    finishes its own later stages. One clip's failure, at any stage, is that clip's profile only.
    Returns, in the order of ``items`` ((profiler, generator) pairs), each clip's profile, or the
    exception that a profile does not record itself (a missing weight or backend).

    The clips' own stages before and after the fit are independent of each other and run on
    ``threads`` threads (default: one per clip, at most the process's torch threads, which a panel
    worker gets as its share of the cores); decoding, Farneback, the metrics and the artifacts'
    encoding release the GIL, and GPU renders queue on the device. While they run, each thread's
    torch and OpenCV kernels get its share of the cores (``cores // threads``), not all of them each
    (16 clips' metrics on 16 threads had taken 26x their time alone, benchmarks/RESULTS.md,
    2026-12-14); the fit between the two phases gets every core back. Camera estimation (COLMAP,
    VGGT) runs one clip at a time (:data:`_ESTIMATE_LOCK`)."""
    n = len(items)
    cores = torch.get_num_threads()
    threads = max(1, min(n, threads or cores))
    pool = ThreadPoolExecutor(threads, thread_name_prefix="clip") if threads > 1 else None
    share = max(1, cores // threads)

    def run(fn, *its):  # one phase of the clips' own stages, each thread on its share of the cores
        if pool is None:
            return list(map(fn, *its))
        cv_threads = cv2.getNumThreads()
        cv2.setNumThreads(share)
        try:
            return list(pool.map(functools.partial(_on_threads, share, fn), *its))
        finally:
            # the workers' setting is process-wide for MKL: the fit gets all
            torch.set_num_threads(cores)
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
            # the pack as a whole (e.g. out of memory): each clip says so
            except (
                RuntimeError,
                ValueError,
            ) as e:
                reason = f"the packed fit of {len(group)} clip(s) failed: {type(e).__name__}: {e}"
                fits = [StageFailed("fit", reason)] * len(group)
            done = run(_advance, [items[i][1] for i, _ in group], fits)
            for (i, _), step in zip(group, done):
                results[i] = (
                    RuntimeError("a profile asked for a second fit")
                    if isinstance(step, FitRequest)
                    else step
                )
        return results
    finally:
        if pool:
            pool.shutdown()


def _on_threads(n: int, fn, *args):
    """``fn(*args)`` with this thread's torch kernels on ``n`` threads (profile_pack's workers)."""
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


def _device_name(device) -> str:
    """The accelerator's name (e.g. "NVIDIA H200") for timings to be read against, or the CPU's
    architecture and model: the same code's floats differ between CPU models at rounding (the fit's,
    COLMAP's), so a bit-for-bit comparison of two profiles holds only where these agree."""
    if device is not None and str(device).startswith("cuda") and torch.cuda.is_available():
        return torch.cuda.get_device_name(torch.device(device))
    model = _cpu_model()
    return f"cpu ({platform.machine()}, {model})" if model else f"cpu ({platform.machine()})"


@functools.lru_cache(maxsize=1)
def _cpu_model() -> str:
    """The CPU's model name where the system gives it (``/proc/cpuinfo``), else ``platform``'s
    processor string (often empty)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _pkg_versions() -> dict:
    out = {}
    for mod in ("numpy", "cv2", "pycolmap", "gsplat"):
        try:
            out[mod] = __import__(mod).__version__
        except Exception:
            pass
    return out
