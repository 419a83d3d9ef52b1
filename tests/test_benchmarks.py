"""The GPU fit benchmark at toy scale on the CPU (torch rasterizer, a few iterations): it runs, a
second run over the same work folder is timed again, and a failed or cached fit is never reported as
a timing."""

import importlib.util
import json
import os
from pathlib import Path
from types import SimpleNamespace

import pytest

ROOT = Path(__file__).resolve().parents[1]
CLIP = (
    Path(os.environ.get("GEOT2V_SHARED", ROOT.parent / "shared")) / "benchmarks" / "synth_orbit49"
)


def _bench():
    spec = importlib.util.spec_from_file_location(
        "bench_gpu_fit", ROOT / "benchmarks" / "bench_gpu_fit.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.realdata
def test_the_fit_benchmark_runs_twice_over_one_work_folder_on_the_cpu(tmp_path):
    if not CLIP.exists():
        pytest.skip(f"anchor clip not present at {CLIP}")
    bench = _bench()
    out = tmp_path / "out.json"
    args = [
        "--clip",
        str(CLIP),
        "--rasterizer",
        "torch",
        "--iterations",
        "30",
        "--set",
        "fmt.size=64",
        "--json",
        str(out),
        "--work",
        str(tmp_path / "w"),
    ]
    assert bench.main(args) == 0
    assert bench.main(args) == 0
    rows = json.loads(out.read_text())
    assert len(rows) == 2
    for r in rows:  # each run trained its own fit: timed, with its card, commit and settings
        assert r["ok"] and r["timed"] and not r["cached"] and r["card"] == "cpu" and r["git"]
        assert r["settings"]["train.iterations"] == 30 and r["settings"]["rasterizer"] == "torch"
        assert r["fit_s"] > 0 and r["clips_per_gpu_hour"] == pytest.approx(
            3600 / r["whole_profile_s"]
        )
    assert rows[0]["stage_caches_cleared"] == 0 and rows[1]["stage_caches_cleared"] > 0


class _Prof:
    def __init__(self, d):
        self.d = d

    def to_dict(self):
        return self.d


def _row(bench, profs):
    from geot2v.presets import get_preset

    base = get_preset("offline")
    a = SimpleNamespace(label="", rasterizer="torch", pack=len(profs), tf32=False)
    return bench.result_row(a, profs, 10.0, base.train, base, base, 0, "cpu", "x", float("nan"))


def test_a_cached_or_failed_fit_has_no_timing_and_no_throughput():
    bench = _bench()
    prof = {
        "status": {"ok": True, "reason": ""},
        "provenance": {"git": "abc"},
        "metrics": {},
        "timings": {"fit_s": 0.01},
        "fit": {"timings": {"fit_s": 40.0}},
    }
    cached = _row(bench, [_Prof(prof)])
    assert cached["cached"] and not cached["timed"] and cached["clips_per_gpu_hour"] is None
    assert "stage cache" in cached["why_not_timed"] and "not timed" in bench.table(cached)
    failed = _row(bench, [RuntimeError("capture invalidated")])
    assert (
        not failed["ok"]
        and failed["clips_per_gpu_hour"] is None
        and "capture invalidated" in failed["reason"]
    )
    timed = _row(bench, [_Prof(prof | {"timings": {"fit_s": 41.0}})])
    assert timed["timed"] and timed["clips_per_gpu_hour"] == pytest.approx(360.0)
