"""The benchmarks at toy scale on the CPU: the GPU fit benchmark (torch rasterizer, a few
iterations) runs, a second run over the same work folder is timed again, and a failed or cached fit
is never reported as a timing; the camera benchmark's settings variants run on a suite's posed
clips against its ground truth."""

import importlib.util
import json
import os
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

ROOT = Path(__file__).resolve().parents[1]
CLIP = (
    Path(os.environ.get("GEOT2V_SHARED", ROOT.parent / "shared")) / "benchmarks" / "synth_orbit49"
)


def _bench(name: str = "bench_gpu_fit"):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # importable by name: a worker process unpickles its functions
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


def test_camera_variants_run_on_a_suites_posed_clips_against_its_ground_truth(validated, tmp_path):
    """Two settings of the camera stage on one procedural clip of the smoke suite: a row each, with
    the phases' seconds, the model's points and finite errors against the rendered cameras."""
    import numpy as np

    root, _ = validated
    bench = _bench("bench_cameras")
    out = tmp_path / "variants.json"
    args = ["--suite", str(root / "suite"), "--family", "procedural_static"]
    args += ["--only", "object_centric", "--variant", "in_use={}"]
    args += ["--variant", 'window5={"overlap": 5}', "--workers", "1"]
    assert bench.main([*args, "--work", str(tmp_path / "w"), "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["complete"] and d["variants"]["window5"] == {
        "read_size": None,
        "settings": {"overlap": 5},
    }
    assert sorted(r["variant"] for r in d["rows"]) == ["in_use", "window5"]
    for r in d["rows"]:
        assert r["kind"] == "variant" and r["read_size"] == 64 and r["n_points"] > 0
        assert set(bench.PHASES) <= set(r["timings"]) and r["time_s"] > 0
        assert np.isfinite(r["rel_rot_err_deg"]) and r["rel_rot_err_deg"] < 5.0
        assert np.isfinite(r["centre_err_pct"])


@pytest.mark.parametrize(
    "text, why",
    [
        ("in_use", "NAME=JSON"),
        ("v={x", "not JSON"),
        ("v=[1]", "JSON object"),
        ('v={"nope": 1}', "nope"),
    ],
)
def test_a_camera_variant_that_cannot_run_is_refused_before_any_clip(text, why):
    with pytest.raises(ValueError, match=why):
        _bench("bench_cameras").parse_variant(text)


def test_repeated_profiles_of_a_clip_keep_each_timings_median_and_every_runs_total():
    """``bench_profile_cpu --repeats``: the runs of one clip by one code become one row, each
    timing the median of the runs' (a timing a run lacks left out), the metrics the first run's
    with whether all agree, every run's whole profile kept; one run is itself."""
    bench = _bench("bench_profile_cpu")

    def run(total, fit, cemr, rc=0, bundle=None):
        return {
            "clip": "c",
            "ok": rc == 0,
            "rc": rc,
            "wall_s": total + 4,
            "stages": {"total_s": total, "fit_s": fit},
            "colmap": {"bundle_adjustment_s": bundle},
            "fit": {"phase_forward_s": fit / 2},
            "metrics": {"cemr": cemr},
        }

    runs = [run(10.0, 3.0, 0.5, bundle=1.0), run(14.0, 2.0, 0.5), run(11.0, 4.0, 0.5, bundle=3.0)]
    row = bench.combine(runs)
    assert row["stages"] == {"total_s": 11.0, "fit_s": 3.0}
    assert row["wall_s"] == 15.0 and row["fit"]["phase_forward_s"] == 1.5
    assert row["colmap"]["bundle_adjustment_s"] == 2.0
    assert row["repeats"] == {"n": 3, "total_s": [10.0, 14.0, 11.0], "same_metrics": True}
    assert row["ok"] and row["rc"] == 0
    odd = bench.combine([run(10.0, 3.0, 0.5), run(12.0, 3.0, 0.6, rc=1)])
    assert odd["repeats"]["same_metrics"] is False and not odd["ok"] and odd["rc"] == 1
    assert odd["metrics"] == {"cemr": 0.5}
    assert bench.combine(runs[:1]) is runs[0]


def test_two_codes_agreement_is_the_panels_rule_over_the_clips_both_profiled():
    """``bench_profile_cpu``'s agreement of two codes: per metric the same numbers as two panels'
    (:func:`geot2v.report.agreement.metric_agreement`), a clip lacking the metric left out."""
    import math

    from geot2v.report.agreement import metric_agreement

    bench = _bench("bench_profile_cpu")
    old = [{"metrics": {"cemr": v, "flow": 1.0}} for v in (0.1, 0.2, 0.3, 0.4)]
    new = [{"metrics": {"cemr": v, "flow": 1.0}} for v in (0.15, 0.2, 0.35, 0.3)]
    del new[3]["metrics"]["flow"]
    agree = bench.agreement(new, old)
    ref = metric_agreement("cemr", [0.1, 0.2, 0.3, 0.4], [0.15, 0.2, 0.35, 0.3])
    assert agree["cemr"]["spearman"] == ref.spearman == 0.8
    assert (agree["cemr"]["ci_lo"], agree["cemr"]["ci_hi"]) == (ref.ci_lo, ref.ci_hi)
    assert agree["cemr"]["median_abs_change"] == pytest.approx(0.05)  # 0.05, 0, 0.05, 0.1
    assert agree["flow"]["n"] == 3 and math.isnan(agree["flow"]["spearman"])
    assert "constant" in agree["flow"]["reason"]
    assert "| cemr | 4 | 0.800 | [" in bench.agreement_table(agree)
