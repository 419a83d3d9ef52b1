"""The per-clip pipeline's driver: stages, records, caches, resume and packs of clips."""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from geot2v.cli import main as geot2v_main
from geot2v.io.video import write_png_folder
from geot2v.runspec import RunSpec
from tests.helpers import FIX


def test_profile_pack_gives_each_clip_thread_its_share_of_the_cores():
    """While the clips' own stages run on threads, each thread's torch and OpenCV kernels use its
    share of the cores (not every core each); afterwards the process has all of them back."""
    import cv2

    from geot2v.profile import profile_pack

    was, cv_was = torch.get_num_threads(), cv2.getNumThreads()
    try:
        torch.set_num_threads(4)
        cv2.setNumThreads(4)

        def clip(k):
            return {"torch": torch.get_num_threads(), "cv2": cv2.getNumThreads()}
            yield  # a generator, as Profiler.steps

        assert profile_pack([(None, clip(k)) for k in range(2)]) == [{"torch": 2, "cv2": 2}] * 2
        assert (torch.get_num_threads(), cv2.getNumThreads()) == (4, 4)
        # one clip: no threads, every core
        assert profile_pack([(None, clip(0))]) == [{"torch": 4, "cv2": 4}]
    finally:
        torch.set_num_threads(was)
        cv2.setNumThreads(cv_was)


def test_profile_pack_runs_the_clips_own_stages_on_threads_in_order():
    """profile_pack's per-clip stages (here: generators that finish before any fit) run on several
    threads; results keep the order of the items, and a clip that raises is that clip's result
    only."""
    import threading

    from geot2v.profile import profile_pack

    seen, barrier = [], threading.Barrier(3, timeout=10)

    def clip(k):
        barrier.wait()  # all three are in flight at once, or this times out (BrokenBarrierError)
        seen.append(threading.current_thread().name)
        if k == 1:
            raise ValueError("clip 1 is broken")
        return {"clip": k}
        yield  # a generator, as Profiler.steps

    res = profile_pack([(None, clip(k)) for k in range(3)], threads=3)
    assert res[0] == {"clip": 0} and res[2] == {"clip": 2}
    assert isinstance(res[1], ValueError) and "broken" in str(res[1])
    assert len(set(seen)) == 3


def test_profile_until_stops_and_resumes(tmp_path):
    """--until cameras stops after that stage (marked retry, not ok); a rerun finishes from the
    cache."""
    from controlbench.scenes import PathSpec, RenderSpec, render_clip
    from geot2v.profile import Profiler
    from geot2v.runspec import RunSpec

    preset = "smoke"
    _, gt_small = render_clip(
        "object_centric", 0, PathSpec("orbit", "fast", 49, seed=0), RenderSpec(32, 1)
    )
    frames, gt = render_clip(
        "object_centric", 0, PathSpec("orbit", "fast", 49, seed=0), RenderSpec(64, 1)
    )
    write_png_folder(tmp_path / "clip", frames)
    gt_small.save(tmp_path / "gt_small.npz")  # a ground truth that does not belong to these frames
    bad = (
        Profiler(preset, out=tmp_path / "bad")
        .run(tmp_path / "clip", gt_path=tmp_path / "gt_small.npz")
        .to_dict()
    )
    assert (
        bad["status"]["failed_stage"] == "ingest"
        and "32x32 depth maps for 64x64" in bad["status"]["reason"]
    )
    gt.save(tmp_path / "gt.npz")
    p1 = (
        Profiler(RunSpec.build(preset, until="cameras"), out=tmp_path / "out")
        .run(tmp_path / "clip", gt_path=tmp_path / "gt.npz")
        .to_dict()
    )
    st = p1["status"]
    assert not st["ok"] and st["retry"] and st["stopped_after"] == "cameras"
    assert st["completed"] == ["ingest", "flow", "evidence", "cameras"] and "fit" in st["skipped"]
    cached = sorted(p.name.split("-")[0] for p in (tmp_path / "out" / "stages").iterdir())
    assert "cameras" in cached and "fit" not in cached
    p2 = (
        Profiler(preset, out=tmp_path / "out")
        .run(tmp_path / "clip", gt_path=tmp_path / "gt.npz")
        .to_dict()
    )
    assert p2["status"]["ok"] and p2["metrics"]["flow"] == p1["metrics"]["flow"]
    from geot2v.io.atomic import read_json
    from geot2v.schema import validate

    for d in ("bad", "out"):
        assert validate(read_json(tmp_path / d / "profile.json")) == []


def test_code_hash_names_the_sources_that_ran(tmp_path):
    """Provenance's code_sha256 is a function of the package's Python sources alone: the same for a
    copy, different after a one-byte edit (a copied tree with a stale .git still says what ran)."""
    import shutil

    import geot2v
    from geot2v.profile import code_sha256

    src = Path(geot2v.__file__).parent
    copy = tmp_path / "geot2v"
    shutil.copytree(src, copy, ignore=shutil.ignore_patterns("__pycache__"))
    assert code_sha256(copy) == code_sha256() and len(code_sha256()) == 16
    f = copy / "metrics" / "__init__.py"
    f.write_text(f.read_text() + "\n")
    assert code_sha256(copy) != code_sha256()


def test_profile_records_the_preset_settings(tmp_path):
    from geot2v.io.atomic import read_json

    rc = geot2v_main(
        [
            "profile",
            str(FIX / "frames"),
            "--preset",
            "smoke",
            "--set",
            "train.iterations=100",
            "--heldout-every",
            "4",
            "--out",
            str(tmp_path / "o"),
            "--until",
            "ingest",
        ]
    )
    assert rc == 0  # stopped after ingest as asked: not ok, no failure
    prov = read_json(tmp_path / "o" / "profile.json")["provenance"]
    assert prov["preset"] == "smoke:heldout_every=4,train.iterations=100"


def test_a_corrupt_stage_cache_is_named_discarded_and_recomputed(tiny_profile, tmp_path, caplog):
    out = tmp_path / "p"
    shutil.copytree(tiny_profile, out)
    first = json.loads((out / "profile.json").read_text())
    for stage in ("flow", "cameras"):
        f = next((out / "stages").glob(f"{stage}-*.npz"))
        f.write_bytes(f.read_bytes()[:100])  # truncated
    assert (
        geot2v_main(
            [
                "profile",
                str(FIX / "frames"),
                "--preset",
                "smoke",
                "--gt",
                str(FIX / "gt.npz"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    again = json.loads((out / "profile.json").read_text())
    notes = " ".join(again["status"]["notes"])
    assert "unreadable stage cache discarded" in notes and "cameras-" in notes and "flow-" in notes
    assert again["metrics"]["flow"] == first["metrics"]["flow"]  # recomputed: the same numbers
    assert again["metrics"]["e_med"] == pytest.approx(first["metrics"]["e_med"], rel=1e-6)
    assert any("unreadable stage cache" in r.message for r in caplog.records)


def test_a_foreign_fit_checkpoint_is_not_a_result(tiny_profile, tmp_path):
    """The fit's codec (a weights-only torch checkpoint) refuses a file that is not one: the cache
    discards it (and names it) instead of handing the stage a broken fit; the real checkpoint beside
    it loads."""
    from types import SimpleNamespace

    from geot2v.presets import get_preset
    from geot2v.stages import StageCache, _fit_codec

    cache = StageCache(tmp_path)
    real = next((tiny_profile / "stages").glob("fit-*.pt"))
    key = real.stem.removeprefix("fit-")
    codec = _fit_codec(SimpleNamespace(device="cpu"), get_preset("smoke").train)
    for name in (real.name, real.with_suffix(".json").name):
        shutil.copy(real.parent / name, cache.root / name)
    fit, meta = cache.read("fit", key, codec)
    n = json.loads((tiny_profile / "profile.json").read_text())["fit"]["n_gaussians"]
    assert len(fit.params["means"]) == n and meta["n_frames"] == 49
    (cache.root / real.name).write_bytes(b"not a checkpoint")
    assert cache.read("fit", key, codec) is None
    assert not (cache.root / real.name).exists() and any(real.name in d for d in cache.discarded)


def test_a_new_input_in_an_old_folder_leaves_none_of_the_old_files(tiny_profile, tmp_path):
    out = tmp_path / "p"
    shutil.copytree(tiny_profile, out)
    assert (out / "contact_sheet.png").exists() and (out / "colmap").exists()
    assert (
        geot2v_main(
            ["profile", str(tmp_path / "other.mp4"), "--preset", "smoke", "--out", str(out)]
        )
        == 1
    )
    prof = json.loads((out / "profile.json").read_text())
    assert prof["status"]["failed_stage"] == "ingest" and prof["input"]["source"].endswith(
        "other.mp4"
    )
    for name in ("contact_sheet.png", "previews.npz", "gaussians.ply", "colmap"):
        assert not (out / name).exists(), name


def test_an_interrupted_run_never_leaves_an_ok_record(tiny_profile, tmp_path, monkeypatch):
    """A run that dies mid-way (here: a bug's exception in the fit stage) leaves the record that
    says so, not the previous run's ok one."""
    from geot2v.profile import Profiler

    out = tmp_path / "p"
    shutil.copytree(tiny_profile, out)
    shutil.rmtree(out / "stages")

    def boom(*a, **k):
        raise KeyError("a bug")
        yield  # unreachable: a generator, like the real stage

    import geot2v.profile

    monkeypatch.setattr(
        geot2v.profile,
        "STAGES",
        tuple(
            dataclasses.replace(s, run=boom) if s.name == "fit" else s
            for s in geot2v.profile.STAGES
        ),
    )
    with pytest.raises(KeyError):
        Profiler("smoke", out=out).run(str(FIX / "frames"), gt_path=str(FIX / "gt.npz"))
    st = json.loads((out / "profile.json").read_text())["status"]
    assert not st["ok"] and st["retry"] and "unfinished" in st["reason"]
    # the record says how far the run got: what a panel's progress shows for a clip in flight
    from geot2v.panel.run import running_stage

    assert (
        st["completed"] == ["ingest", "flow", "evidence", "cameras", "trajectory"]
        and running_stage(out) == "p: fit"
    )
    assert running_stage(tiny_profile) is None  # a finished record


def test_input_flags_reach_the_profile_and_the_panel_table(tmp_path):
    import cv2

    d = tmp_path / "tiny"
    d.mkdir()
    rng = np.random.default_rng(0)
    base = (rng.random((10, 10, 3)) * 255).astype(np.uint8)
    for i in range(12):
        cv2.imwrite(str(d / f"{i:03d}.png"), np.roll(base, i, axis=1))
    man = tmp_path / "m.csv"
    man.write_text(f"clip_id,path\nt,{d}\n")
    from geot2v.panel.run import run_panel

    run_panel(man, RunSpec.build("smoke", until="flow"), out=tmp_path / "run")
    st = json.loads((tmp_path / "run/clips/t/profile.json").read_text())["status"]
    assert {"upscaled_input", "short_input"} <= set(st["flags"]) and any(
        "10x10" in n for n in st["notes"]
    )

    row = pd.read_parquet(tmp_path / "run" / "panel.parquet").iloc[0]
    assert row["upscaled_input"] and row["short_input"] and not row["truncated_input"]


def test_a_prompt_gets_its_family_judged_on_the_estimated_path_and_the_record_fits_the_schema(
    tmp_path,
):
    """The fixture is an orbit: an orbit prompt complies (translation in scene-depth units, from the
    backend's points), a roll prompt does not, and both records are valid profile.json."""
    from geot2v.io.atomic import read_json
    from geot2v.schema import validate

    got = {}
    for prompt in ("the camera slowly orbits around a small still life", "a dramatic barrel roll"):
        out = tmp_path / prompt.split()[3]
        geot2v_main(
            [
                "profile",
                str(FIX / "frames"),
                "--preset",
                "smoke",
                "--gt",
                str(FIX / "gt.npz"),
                "--prompt",
                prompt,
                "--until",
                "trajectory",
                "--out",
                str(out),
            ]
        )
        prof = read_json(out / "profile.json")
        assert validate(prof) == []
        got[prof["prompt_family"]["family"]] = prof["prompt_family"]
    assert got["orbit"]["compliant"] is True and got["orbit"]["path_family"] == "orbit"
    assert got["orbit"]["unit"] == "scene depth" and got["orbit"]["rotation"] > np.radians(15)
    assert got["roll"]["compliant"] is False


def test_the_deformation_discipline_flag_follows_the_presets_thresholds(tiny_profile, tmp_path):
    """The smoke preset's calibrated thresholds leave the fixture orbit (a static scene) unflagged;
    thresholds it exceeds (set as data, in the preset's name and hash) raise the flag, with its
    note, on the same fit."""
    from geot2v.metrics.discipline import FLAG, SMOKE_DISCIPLINE

    base = json.loads((tiny_profile / "profile.json").read_text())
    m = base["metrics"]
    assert base["gate"]["active"] and FLAG not in base["status"]["flags"]
    assert m["e_deform"] < SMOKE_DISCIPLINE.e_deform or m["sf_gap"] < SMOKE_DISCIPLINE.sf_gap
    out = tmp_path / "p"
    # the fit and renders are reused: only the metrics stage runs again
    shutil.copytree(tiny_profile, out)
    below = [
        "--set",
        f"discipline.e_deform={m['e_deform'] / 2}",
        "--set",
        f"discipline.sf_gap={m['sf_gap'] - 1}",
    ]
    assert (
        geot2v_main(
            [
                "profile",
                str(FIX / "frames"),
                "--preset",
                "smoke",
                "--gt",
                str(FIX / "gt.npz"),
                "--out",
                str(out),
                *below,
            ]
        )
        == 0
    )
    p = json.loads((out / "profile.json").read_text())
    assert FLAG in p["status"]["flags"] and any(
        "deformation discipline" in n for n in p["status"]["notes"]
    )
    assert (
        p["metrics"]["e_deform"] == m["e_deform"]
        and p["provenance"]["config_hash"] != base["provenance"]["config_hash"]
    )


def test_a_written_profile_reads_back_as_the_record_it_was(tiny_profile, tmp_path):
    """``read_profile`` is ``write_profile``'s inverse: the typed record (the gate a ``GateResult``,
    NaN for null) writes back to the same JSON."""
    from geot2v.io.profiles import read_profile
    from geot2v.profile import write_profile
    from geot2v.records import GateResult

    doc = json.loads((tiny_profile / "profile.json").read_text())
    p = read_profile(tiny_profile / "profile.json")
    assert isinstance(p.gate, GateResult) and p.gate.active == doc["gate"]["active"]
    write_profile(tmp_path, p)
    assert json.loads((tmp_path / "profile.json").read_text()) == doc


def test_a_cpu_profile_names_the_cpu_model_its_floats_came_from():
    """On a CPU the provenance's device names the architecture and, where the system gives it, the
    model: the same code's results differ between CPU models at rounding."""
    import platform
    from pathlib import Path

    from geot2v.profile import _device_name

    name = _device_name(None)
    assert name.startswith(f"cpu ({platform.machine()}")
    info = Path("/proc/cpuinfo")
    models = [
        ln.split(":", 1)[1].strip()
        for ln in (info.read_text().splitlines() if info.exists() else [])
        if ln.startswith("model name")
    ]
    if models:
        assert name == f"cpu ({platform.machine()}, {models[0]})"
