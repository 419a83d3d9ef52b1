"""``geot2v panel run``: profile every clip of a manifest into ``RUN/clips/<id>/``.

* Resumable: a clip whose ``profile.json`` exists for the same preset config hash is not redone;
  a killed run picks up where it stopped (and within a clip, the stage cache resumes).
* Isolated: each pack of clips (``--pack K``, default 1) runs in its own process (locally a worker
  forked from the run's launcher, which imports the profiling stack once:
  :mod:`geot2v.panel.worker`; a task under Ray); the fits of a pack train together in one batched
  loop (``Trainer.fit_pack``), every other stage and every failure stays per clip. A clip that
  raises, crashes its backend or kills its worker gets a ``profile.json`` with the status that says
  so; the rest of the panel goes on. A worker that died or timed out is marked ``retry`` (the clip
  is tried again on resume); a clip that failed inside its profile is final.
* Safe: clip ids go through :func:`safe_join`, so a manifest can never write outside RUN.
* Local executor: N worker slots; with GPUs, slot k is pinned to GPU ``k % n_gpus`` through
  ``CUDA_VISIBLE_DEVICES`` (several slots per GPU share it by time-slicing, which measured no
  gain for full-settings fits; ``--pack`` is the way to share one). Ray executor: one task per
  pack requesting ``gpus_per_clip`` (fractional: several tasks per GPU) on a cluster
  (``--address``) or a local ``ray.init()``; the same function (``profile_rows``) runs in both.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from tqdm import tqdm

import geot2v
from geot2v.errors import BackendUnavailable, InputError, SpecError, Stopped
from geot2v.io.atomic import safe_join, sha256_file, write_json
from geot2v.io.lock import RunLock
from geot2v.io.profiles import read_profile
from geot2v.io.video import input_sha256
from geot2v.panel.collect import collect
from geot2v.panel.manifest import read_manifest
from geot2v.panel.worker import Launcher
from geot2v.profile import Profiler, check_preset_ready, git_hash, profile_pack, write_failure
from geot2v.runspec import RunSpec
from geot2v.stages import STAGE_VERSIONS

log = logging.getLogger(__name__)


def _done(clip_dir: Path, phash: str, source=None, retry_failed: bool = False) -> bool:
    """A finished profile of the same preset config and stage versions and, when ``source`` is
    given, of the same input bytes: a clip replaced under the same id is redone, and so is a failed
    clip whose input changed (a missing or empty file that is now there), and a clip of other code
    (its unchanged stages come back from their caches). ``retry_failed`` redoes every failed
    clip."""
    p = clip_dir / "profile.json"
    if not p.exists():
        return False
    try:
        prof = read_profile(p)
    except InputError:
        return False
    status, pv = prof.status, prof.provenance
    if pv.config_hash != phash or status.retry or pv.stage_versions != STAGE_VERSIONS:
        return False
    if retry_failed and not status.ok:
        return False
    if source is not None:
        recorded = prof.input.sha256
        try:
            now = input_sha256(source)
        except OSError:
            now = None
        if recorded != now and (recorded is not None or not status.ok):
            return False
    return True


def _ok(clip_dir: Path) -> bool:
    try:
        return read_profile(clip_dir / "profile.json").status.ok
    except (InputError, OSError):
        return False


def profile_rows(rows: list[dict], spec: RunSpec, clip_dirs: list[str]) -> list[dict]:
    """Profile manifest rows together (the unit of work of every executor: one process or Ray task).
    Their fits train as one pack (``geot2v.profile.profile_pack``); every other stage is per clip.
    Never raises: a clip that fails past the profile's own handling gets a failure record."""
    items, slots, out = [], [], [None] * len(rows)
    for k, (row, clip_dir) in enumerate(zip(rows, clip_dirs)):
        try:
            prof = Profiler(spec, out=clip_dir)
            items.append(
                (
                    prof,
                    prof.steps(
                        row["path"],
                        gt_path=row.get("gt_path") or None,
                        prompt=row.get("prompt") or None,
                        clip_id=row["clip_id"],
                    ),
                )
            )
            slots.append(k)
        except Exception as e:  # noqa: BLE001 - recorded for this clip
            out[k] = e
    for k, res in zip(slots, profile_pack(items)):
        out[k] = res
    results = []
    for row, clip_dir, res in zip(rows, clip_dirs, out):
        if isinstance(res, BaseException):  # a backend that raised past the profile's own handling
            write_failure(clip_dir, spec, row, f"{type(res).__name__}: {res}", "profile")
            results.append({"clip_id": row["clip_id"], "ok": False, "reason": str(res)})
        else:
            results.append(
                {"clip_id": row["clip_id"], "ok": res.status.ok, "reason": res.status.reason}
            )
    return results


def _gpu_count() -> int:
    vis = os.environ.get("CUDA_VISIBLE_DEVICES")
    if vis is not None:
        return len([v for v in vis.split(",") if v.strip()])
    try:
        out = subprocess.run(
            ["nvidia-smi", "-L"], capture_output=True, text=True, timeout=10
        ).stdout
        return sum(1 for ln in out.splitlines() if ln.startswith("GPU "))
    except (OSError, subprocess.SubprocessError):
        return 0


def _packs(todo: list[dict], pack: int) -> list[list[dict]]:
    return [todo[i : i + pack] for i in range(0, len(todo), pack)]


#: the variables that set the thread pools of OpenMP, MKL, OpenBLAS and OpenCV in a process started
#: with them: concurrent processes that each take every core oversubscribe them, and the pools
#: spin-wait (~10x slower here); OpenCV's results do not depend on its thread count (Farneback, DIS,
#: resize, remap)
THREAD_VARS = (
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "OPENCV_FOR_THREADS_NUM",
)


@contextlib.contextmanager
def stop_on_signals(signals=(signal.SIGTERM, signal.SIGINT)):
    """SIGTERM and SIGINT raise :class:`~geot2v.errors.Stopped` in the main thread while the block
    runs (the executors then stop their workers and record their clips for a retry); elsewhere a
    no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        raise Stopped(signum)

    old = {s: signal.signal(s, stop) for s in signals}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _record_unfinished(rows: list[dict], clip_dirs: list, spec: RunSpec, reason: str) -> list[dict]:
    """Each clip of a pack whose worker ended without its result: a failure record marked for a
    retry, unless the clip had finished; the pack's results."""
    res = []
    for row, clip_dir in zip(rows, clip_dirs):
        if _done(clip_dir, spec.config_hash):  # a clip of the pack may have finished
            res.append({"clip_id": row["clip_id"], "ok": True, "reason": None})
        else:
            write_failure(clip_dir, spec, row, reason, "worker", retry=True)
            res.append({"clip_id": row["clip_id"], "ok": False, "reason": reason})
    return res


def _stop_reason(e: BaseException) -> str:
    """What a clip's retry record says when its run was stopped by ``e``."""
    return str(e) if isinstance(e, Stopped) else f"stopped by {type(e).__name__}"


def _stop_workers(running: dict, spec: RunSpec, why: str, grace_s: float = 5.0) -> None:
    """Terminate every running worker (kill it after ``grace_s``) and record its unfinished clips
    for a retry: a resumed run redoes them from their stage caches."""
    for proc, *_ in running.values():
        if proc.poll() is None:
            proc.terminate()
    deadline = time.monotonic() + grace_s
    for proc, rows, clip_dirs, *_ in running.values():
        try:
            proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        _record_unfinished(rows, clip_dirs, spec, why)
    running.clear()


#: what a worker would otherwise import for its first clip, imported once by the run's launcher:
#: this module (the profiling stack), the compiler front end that torch's fused Adam pulls in (a fit
#: on CUDA; the CPU fit's own Adam does not) and pycolmap (through its one importer, after OpenCV):
#: what a profile imports after its start (``benchmarks/bench_panel_cpu.py`` measures what it saves)
PRELOAD = (__name__, "torch._dynamo", "geot2v._pycolmap")


def _run_local(todo, spec: RunSpec, clips_root, workers, bar, timeout_s, pack=1):
    """:func:`_run_local_loop`, its workers stopped and recorded when the run is stopped (a signal,
    an error)."""
    running: dict[int, tuple] = {}
    logs = Path(clips_root).parent / "logs"  # each worker's stderr (fit progress, warnings), kept
    logs.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    # concurrent workers must not oversubscribe the cores
    threads = str(max(1, (os.cpu_count() or 1) // workers))
    for var in THREAD_VARS:
        env.setdefault(var, threads)
    env["GEOT2V_PANEL_PARENT"] = str(os.getpid())  # the launcher and its workers die with this one
    launcher = Launcher(env, logs / f"launcher-{os.getpid()}.log", PRELOAD)
    try:
        return _run_local_loop(
            todo, spec, clips_root, workers, bar, timeout_s, pack, running, launcher, logs
        )
    except BaseException as e:
        _stop_workers(running, spec, _stop_reason(e))
        raise
    finally:
        launcher.close()


def _run_local_loop(
    todo, spec: RunSpec, clips_root, workers, bar, timeout_s, pack, running: dict, launcher, logs
):
    """Each pack of ``pack`` clips in a fresh worker process; ``workers`` at a time; GPU pinning by
    slot."""
    n_gpus = _gpu_count()
    if n_gpus and workers > n_gpus and spec.until is None:
        log.warning(
            "%d workers on %d GPU(s): processes sharing a "
            "GPU time-slice it; 8 full-settings fits on one "
            "H200 finished none in 330 s against ~167 s for "
            "one alone (benchmarks/RESULTS.md); --pack "
            "fits several clips in one process instead",
            workers,
            n_gpus,
        )
    pending = _packs(todo, pack)
    results = []
    n_started = 0
    while pending or running:
        free = [s for s in range(workers) if s not in running]
        while pending and free:
            slot = free.pop(0)
            n_started += 1
            log_path = logs / f"worker-{os.getpid()}-{n_started:05d}.log"
            running[slot] = _start_worker(
                launcher, pending.pop(0), spec, clips_root, slot, n_gpus, log_path
            )
        time.sleep(0.2)
        for slot, (proc, rows, clip_dirs, t0, log_path) in list(running.items()):
            rc = proc.poll()
            timed_out = rc is None and timeout_s and time.monotonic() - t0 > timeout_s
            if timed_out:
                proc.kill()
                rc = proc.wait()
            if rc is None:
                continue
            del running[slot]
            reason = f"timed out after {timeout_s} s" if timed_out else None
            for r in _worker_results(proc, rc, rows, clip_dirs, spec, log_path, reason):
                results.append(r)
                bar.update(r)
    return results


def _start_worker(launcher, rows, spec: RunSpec, clips_root, slot: int, n_gpus: int, log_path):
    """A worker profiling one pack of clips, its stderr in ``log_path``: the entry of
    ``running``."""
    clip_dirs = [safe_join(clips_root, r["clip_id"]) for r in rows]
    env = {"CUDA_VISIBLE_DEVICES": str(slot % n_gpus)} if n_gpus else {}
    with open(log_path, "w") as lf:
        lf.write("clips: " + " ".join(r["clip_id"] for r in rows) + "\n")
    proc = launcher.start(profile_rows, (rows, spec, [str(d) for d in clip_dirs]), log_path, env)
    return proc, rows, clip_dirs, time.monotonic(), log_path


def _worker_results(
    proc, rc: int, rows, clip_dirs, spec: RunSpec, log_path: Path, reason: str | None
):
    """A finished worker's records: the ones it printed, or each clip recorded unfinished with why
    (``reason``, else its exit)."""
    err = log_path.read_text(errors="replace").strip()
    res = proc.results() if rc == 0 and reason is None else None
    if res is not None and len(res) == len(rows):
        return res
    if reason is None and proc.lost:
        reason = f"the workers' launcher ended (log: {proc.launcher_log})"
    if reason is None:
        reason = (
            "worker wrote no result"
            if rc == 0
            else (
                f"worker exited with code {rc}"
                + (f": {err.splitlines()[-1]}" if err else "")
                + f" (log: {log_path})"
            )
        )
    return _record_unfinished(rows, clip_dirs, spec, reason)


def _run_ray(todo, spec: RunSpec, clips_root, address, gpus_per_clip, bar, pack=1):
    try:
        import ray  # optional
    except ImportError as e:
        raise BackendUnavailable(
            f"--executor ray needs the 'ray' extra (pip install '.[ray]'): {e}"
        ) from None
    started = False
    if not ray.is_initialized():
        ray.init(
            address=address, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True
        )
        started = True
    try:
        gpus = ray.cluster_resources().get("GPU", 0)
        remote = ray.remote(num_cpus=1, num_gpus=gpus_per_clip if gpus else 0, max_retries=0)(
            profile_rows
        )
        refs = {}
        for rows in _packs(todo, pack):
            dirs = [str(safe_join(clips_root, r["clip_id"])) for r in rows]
            refs[remote.remote(rows, spec, dirs)] = rows
        results = []
        try:
            _collect_ray(ray, refs, results, spec, clips_root, bar)
        # stopped: cancel the tasks in flight, record their clips for a retry
        except BaseException as e:
            for ref, rows in refs.items():
                ray.cancel(ref, force=True)
                _record_unfinished(
                    rows, [safe_join(clips_root, r["clip_id"]) for r in rows], spec, _stop_reason(e)
                )
            raise
        return results
    finally:
        if started:
            ray.shutdown()


def _collect_ray(ray, refs: dict, results: list, spec: RunSpec, clips_root, bar) -> None:
    """Wait for the Ray tasks in ``refs`` one by one (removing each), recording what they return."""
    while refs:
        ready, _ = ray.wait(list(refs), num_returns=1)
        for ref in ready:
            rows = refs.pop(ref)
            try:
                res = ray.get(ref)
            except Exception as e:  # the worker died: record it, keep going
                reason = f"ray task failed: {type(e).__name__}: {e}"
                res = []
                for row in rows:
                    write_failure(
                        safe_join(clips_root, row["clip_id"]),
                        spec,
                        row,
                        reason,
                        "worker",
                        retry=True,
                    )
                    res.append({"clip_id": row["clip_id"], "ok": False, "reason": reason})
            for r in res:
                results.append(r)
                bar.update(r)


class _Progress:
    """Clips done of the total, failures, rate and ETA: a bar on a terminal, lines on stderr
    otherwise (a log, a batch job, a terminal whose width reads 0): one per clip finished and, while
    clips run, one at least every ``heartbeat_s`` naming the stage each clip in flight is at."""

    def __init__(self, total, skipped, stream=None, clip_dirs=(), heartbeat_s: float = 15.0):
        self.stream = stream or sys.stderr
        self.clip_dirs = list(clip_dirs)  # the clips to run: the stage of those in flight
        self.total, self.done, self.first, self.failed = total, skipped, skipped, 0
        self.t0 = self.last = time.perf_counter()
        self.bar = None
        self._stop = threading.Event()
        tty = getattr(self.stream, "isatty", lambda: False)()
        if tty and shutil.get_terminal_size((0, 0)).columns > 0:
            self.bar = tqdm(
                total=total, initial=skipped, unit="clip", desc="geot2v panel", file=self.stream
            )
            threading.Thread(target=self._watch, daemon=True).start()
        elif total:
            print(
                f"geot2v panel: {total} clips, {skipped} done before", file=self.stream, flush=True
            )
            if total > skipped:
                threading.Thread(target=self._heartbeat, args=(heartbeat_s,), daemon=True).start()

    def _eta(self) -> str:
        dt = time.perf_counter() - self.t0
        if self.done == self.first:
            return f"{dt:.0f} s"
        return f"{dt:.0f} s, ETA {dt / (self.done - self.first) * (self.total - self.done):.0f} s"

    def update(self, res):
        self.done += 1
        self.failed += 0 if res.get("ok") else 1
        if self.bar is not None:
            self.bar.set_postfix(failed=self.failed)
            self.bar.update()
            return
        what = "ok" if res.get("ok") else f"not ok: {str(res.get('reason') or '')[:160]}"
        self.last = time.perf_counter()
        print(
            f"[{self.done}/{self.total}] {res.get('clip_id')}: {what} ({self._eta()})",
            file=self.stream,
            flush=True,
        )

    def _running(self) -> list[str]:
        return [s for s in (running_stage(d) for d in self.clip_dirs) if s]

    def _heartbeat(self, every: float):  # a line at least every ``every`` s while clips run
        while not self._stop.wait(1.0):
            if time.perf_counter() - self.last >= every and self.done < self.total:
                now = self._running()
                self.last = time.perf_counter()
                print(
                    f"[{self.done}/{self.total}] {self.failed} "
                    f"failed; running: {', '.join(now[:4]) or 'starting'} "
                    f"({self._eta()})",
                    file=self.stream,
                    flush=True,
                )

    # every 2 s: the stage each clip in flight is running, from its unfinished record
    def _watch(
        self,
    ):
        while not self._stop.wait(2.0):
            now = self._running()
            if now:
                self.bar.set_postfix_str(f"failed={self.failed} running: " + ", ".join(now[:3]))

    def close(self):
        self._stop.set()
        if self.bar is not None:
            self.bar.close()


def running_stage(clip_dir: Path) -> str | None:
    """``"<clip>: <stage>"`` for a clip whose run is under way (its unfinished record), else
    None."""
    try:
        st = read_profile(Path(clip_dir) / "profile.json").status
    except (InputError, OSError):
        return None
    return f"{Path(clip_dir).name}: {st.running}" if st.running and not st.ok else None


def _seed_stages(todo: list[dict], src_root: Path, clips_root: Path) -> None:
    """Start each clip's stage cache from the same clip's in ``src_root`` (hard links where the file
    system allows, else copies): results are content-addressed, so those of other settings go
    unused."""
    for r in todo:
        src = safe_join(src_root, r["clip_id"]) / "stages"
        dst = safe_join(clips_root, r["clip_id"]) / "stages"
        if not src.is_dir():
            continue
        dst.mkdir(parents=True, exist_ok=True)
        for f in src.iterdir():
            if f.is_file() and not (dst / f.name).exists():
                try:
                    os.link(f, dst / f.name)
                except OSError:
                    shutil.copy2(f, dst / f.name)


def run_panel(manifest, spec: RunSpec | str = "offline", out="run", **kw) -> dict:
    """:func:`_run_panel` holding ``out``'s lock (:class:`~geot2v.io.lock.RunLock`): one writer per
    run folder, refused with the holder's PID and start time."""
    # bad options fail before any output, the lock's too
    if kw.get("executor", "local") not in (
        "local",
        "ray",
    ):
        raise InputError(kw["executor"], "executor must be local or ray")
    if int(kw.get("pack", 1)) < 1:
        raise SpecError("pack", f"must be at least 1 (got {kw['pack']})")
    with RunLock(out):
        return _run_panel(manifest, spec, out, **kw)


def _run_panel(
    manifest,
    spec: RunSpec | str = "offline",
    out="run",
    executor: str = "local",
    workers: int = 1,
    address=None,
    gpus_per_clip: float = 1.0,
    limit=None,
    timeout_s: float | None = None,
    collect_after: bool = True,
    pack: int = 1,
    retry_failed: bool = False,
    only=None,
    stages_from=None,
) -> dict:
    """Profile every manifest row into ``out/clips/<id>/`` (resumable) as ``spec`` says (a
    :class:`RunSpec`, or a preset name); its ``until`` stops each clip after that stage (CPU stages
    on one machine, GPU stages later on another); ``pack`` clips per process (or Ray task) have
    their fits trained together (one batched training loop). ``only``: profile just these clip ids
    of the manifest; ``stages_from``: another run's ``clips`` folder whose stage caches each clip
    starts from (a protocol of :mod:`geot2v.protocols` reuses the panel's stages that its settings
    leave alone)."""
    spec = RunSpec.build(spec)  # (executor and pack were checked by run_panel, before the lock)
    out = Path(out)
    clips_root = out / "clips"
    rows, rejected = read_manifest(manifest)
    if only is not None:
        only = set(only)
        rows = [r for r in rows if r["clip_id"] in only]
    check_preset_ready(spec.preset, spec.weights_dir)  # fail up front, not once per clip
    for r in rows:  # refuse escaping ids before any work (and before any output)
        safe_join(clips_root, r["clip_id"])
    clips_root.mkdir(parents=True, exist_ok=True)
    # ``limit``: only the manifest's first rows are profiled this time; the run still records the
    # whole manifest, so a later run with a larger limit (or none) resumes it and collect lists
    # every clip
    eligible = rows[:limit] if limit else rows
    write_json(
        out / "run.json",
        _run_record(spec, manifest, executor, workers, pack, gpus_per_clip, rejected, len(rows)),
    )
    write_json(out / "manifest_rows.json", rows)
    todo = [
        r
        for r in eligible
        if not _done(safe_join(clips_root, r["clip_id"]), spec.config_hash, r["path"], retry_failed)
    ]
    todo_ids = {r["clip_id"] for r in todo}
    if stages_from is not None:
        _seed_stages(todo, Path(stages_from), clips_root)
    done_ok = sum(
        1
        for r in eligible
        if r["clip_id"] not in todo_ids and _ok(safe_join(clips_root, r["clip_id"]))
    )
    bar = _Progress(
        len(eligible),
        len(eligible) - len(todo),
        clip_dirs=[safe_join(clips_root, r["clip_id"]) for r in todo],
    )
    t0 = time.perf_counter()
    try:
        with stop_on_signals():
            if executor == "local":
                results = _run_local(todo, spec, clips_root, max(1, workers), bar, timeout_s, pack)
            else:
                results = _run_ray(todo, spec, clips_root, address, gpus_per_clip, bar, pack)
    finally:
        bar.close()
    summary = _summary(results, len(eligible), len(eligible) - len(todo), done_ok, rejected, t0)
    if collect_after:
        collect(out)
    return summary


def _run_record(
    spec: RunSpec, manifest, executor, workers, pack, gpus_per_clip, rejected, n_clips
) -> dict:
    """``run.json``: how the run was asked for (preset, manifest and its hash, executor, code)."""
    return {
        "preset": spec.preset.name,
        "config_hash": spec.config_hash,
        "until": spec.until,
        "manifest": str(manifest),
        "manifest_sha256": sha256_file(manifest),
        "executor": executor,
        "workers": workers,
        "pack": pack,
        "gpus_per_clip": gpus_per_clip,
        "geot2v": geot2v.__version__,
        "git": git_hash(),
        "rejected_rows": rejected,
        "n_clips": n_clips,
    }


def _summary(
    results: list, n_clips: int, skipped: int, done_ok: int, rejected: list, t0: float
) -> dict:
    """What a run did: clips asked for, run, skipped as done (and ok), stopped, failed, rejected."""
    return {
        "clips": n_clips,
        "ran": len(results),
        "skipped_done": skipped,
        "skipped_done_ok": done_ok,
        "stopped": sum(
            1 for r in results if str(r.get("reason") or "").startswith("stopped after")
        ),
        "failed_to_run": sum(
            1 for r in results if not r["ok"] and "worker" in str(r.get("reason", ""))
        ),
        "not_ok": sum(1 for r in results if not r["ok"]),
        "rejected_rows": len(rejected),
        "wall_s": time.perf_counter() - t0,
        "rejected": rejected,
    }
