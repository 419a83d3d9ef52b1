"""Suite specs, the builder, the manifest, rebuild and bad specs."""

import dataclasses
import hashlib

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controlbench.cli import main as cb_main
from controlbench.suite import (
    allocate,
    build_suite,
    load_spec,
    parse_spec,
    quarter_cap,
    read_manifest,
)
from geot2v.errors import InputError, SpecError
from geot2v.groundtruth import GroundTruth

TINY = {
    "version": 1,
    "name": "tiny",
    "format": {"n_frames": 9, "size": 32},
    "render": {"ss": 1},
    "procedural": {
        "scenes": ["object_centric"],
        "paths": ["orbit"],
        "speeds": ["slow"],
        "seeds": [0],
    },
    "controls": [{"family": "frozen", "count": 1}, {"family": "shuffled", "count": 1, "seed": 3}],
    "output": {"png": True},
}


def digest(d):
    h = hashlib.sha256()
    for p in sorted(d.rglob("*")):
        if p.is_file() and "manifest" not in p.name:
            h.update(p.relative_to(d).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_build_is_deterministic(tmp_path):
    spec = parse_spec(TINY)
    build_suite(spec, tmp_path / "a", progress=False)
    build_suite(spec, tmp_path / "b", progress=False)
    assert digest(tmp_path / "a") == digest(tmp_path / "b")
    ta = pq.read_table(tmp_path / "a/manifest.parquet").to_pylist()
    tb = pq.read_table(tmp_path / "b/manifest.parquet").to_pylist()
    assert ta == tb


def test_manifest_rows_and_gt(tmp_path):
    rows = build_suite(parse_spec(TINY), tmp_path, progress=False)
    # no real source: the controls come from the procedural scene and are named as such
    assert [r["family"] for r in rows] == [
        "procedural_static",
        "frozen_procedural",
        "shuffled_procedural",
    ]
    fro = rows[1]
    assert fro["base_clip_id"] == rows[0]["clip_id"] and fro["spec_version"] == 1
    gt = GroundTruth.load(tmp_path / fro["gt_path"])
    assert np.all(gt.flow == 0)
    assert (tmp_path / fro["png_dir"] / "000.png").exists()
    assert read_manifest(tmp_path) == rows


def test_rebuild_skips_and_repairs(tmp_path):
    spec = parse_spec(TINY)
    rows = build_suite(spec, tmp_path, progress=False)
    vid = tmp_path / rows[0]["video_path"]
    mtime = vid.stat().st_mtime_ns
    build_suite(spec, tmp_path, progress=False)
    assert vid.stat().st_mtime_ns == mtime  # skipped
    vid.write_bytes(b"corrupted")
    rows2 = build_suite(spec, tmp_path, progress=False)
    assert rows2 == rows  # rebuilt to the same bytes


def test_a_second_encode_rebuilds_every_clip_at_its_quality(tmp_path):
    """``output.crf`` (or ``build --crf``) re-encodes the same frames: a suite built at 12 and
    rebuilt at 18 keeps its frames and ground truth, changes its videos, and records the quality in
    every row."""
    spec = parse_spec(TINY)
    rows = build_suite(spec, tmp_path, progress=False)
    again = build_suite(dataclasses.replace(spec, crf=18), tmp_path, progress=False)
    assert [r["crf"] for r in rows] == [12] * 3 and [r["crf"] for r in again] == [18] * 3
    assert [r["frames_sha256"] for r in rows] == [r["frames_sha256"] for r in again]
    assert all(a["sha256"] != b["sha256"] for a, b in zip(rows, again))
    gt = lambda r: GroundTruth.load(tmp_path / r["gt_path"]).T_w2c
    assert all(np.array_equal(gt(a), gt(b)) for a, b in zip(rows[:1], again[:1]))
    assert cb_main(["build", "smoke", "--out", str(tmp_path / "x"), "--crf", "99"]) == 2


def test_no_partial_files_after_failure(tmp_path, monkeypatch):
    import controlbench.suite as S

    spec = parse_spec(TINY)

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(S.GroundTruth, "save", boom)
    with pytest.raises(RuntimeError):
        build_suite(spec, tmp_path, progress=False)
    leftovers = [p.name for p in tmp_path.rglob("*") if ".tmp" in p.name]
    assert leftovers == []
    assert not (tmp_path / "manifest.parquet").exists()


def test_an_absurd_plan_is_refused_before_anything_is_written(tmp_path, capsys):
    """10^6 seeds: the plan's clips and size are named and the cap refuses it; an output folder
    without the room for a plan is refused likewise; nothing is written."""
    huge = {**TINY, "procedural": {**TINY["procedural"], "seeds": list(range(1_000_000))}}
    with pytest.raises(
        SpecError, match=r"plans 1000002 clips \(about .* GB\), over the cap of 20000"
    ):
        build_suite(parse_spec(huge), tmp_path / "s", progress=False)
    assert not (tmp_path / "s").exists()
    spec = tmp_path / "huge.toml"
    spec.write_text(
        'version = 1\nname = "huge"\n[format]\nsize = 32\nn_frames = 9\n[procedural]\n'
        'scenes = ["object_centric"]\npaths = ["orbit"]\nseeds = ['
        + ", ".join(map(str, range(30)))
        + "]\n"
    )
    assert (
        cb_main(["build", str(spec), "--out", str(tmp_path / "s2"), "--max-clips", "10", "--quiet"])
        == 2
    )
    assert "plans 30 clips" in capsys.readouterr().err and not (tmp_path / "s2").exists()


def test_a_build_needs_the_room_it_plans(tmp_path, monkeypatch):
    import shutil as sh
    from collections import namedtuple

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(sh, "disk_usage", lambda p: usage(10**9, 10**9 - 1000, 1000))
    with pytest.raises(
        InputError, match=r"not enough free space: the build needs about .* GB \(3 clips\)"
    ):
        build_suite(parse_spec(TINY), tmp_path / "s", progress=False)
    assert not (tmp_path / "s").exists()


def test_an_interrupted_build_says_so_and_resumes(tmp_path, monkeypatch):
    import controlbench.suite as S

    spec = parse_spec(TINY)
    real_build_one, calls = S.build_one, []

    def stop_after_one(*a, **k):
        if calls:
            raise KeyboardInterrupt
        calls.append(1)
        return real_build_one(*a, **k)

    monkeypatch.setattr(S, "build_one", stop_after_one)
    with pytest.raises(KeyboardInterrupt):
        build_suite(spec, tmp_path, progress=False)
    with pytest.raises(
        InputError, match="stopped before it finished: run the same controlbench build again"
    ):
        read_manifest(tmp_path)
    monkeypatch.setattr(S, "build_one", real_build_one)
    rows = build_suite(spec, tmp_path, progress=False)
    assert len(read_manifest(tmp_path)) == len(rows) == 3


@pytest.mark.parametrize(
    "patch,field",
    [
        ({"colour": 1}, "colour"),
        ({"format": {"size": 4}}, "format.size"),
        ({"format": {"frames": 9}}, "format.frames"),
        ({"procedural": {"scenes": ["castle"]}}, "procedural.scenes"),
        ({"controls": [{"family": "frozn"}]}, "controls[0].family"),
        (
            {"controls": [{"family": "tps_warp", "params": {"strength": 9.0}}]},
            "controls[0].params.strength",
        ),
        ({"controls": [{"family": "frozen", "count": -1}]}, "controls[0].count"),
        ({"version": 99}, "version"),
    ],
)
def test_bad_specs_name_the_field(patch, field):
    bad = {**TINY, **patch}
    with pytest.raises(SpecError) as e:
        parse_spec(bad, origin="spec.toml")
    assert field in str(e.value) and "spec.toml" in str(e.value)


def test_presets_parse_and_have_paper_proportions():
    d = load_spec("default")
    counts = {c["family"]: c["count"] for c in d.controls}
    assert {
        k: counts[k]
        for k in ("frozen", "digital_zoom", "lateral_warp", "texture_repaint", "tps_warp")
    } == dict.fromkeys(
        ("frozen", "digital_zoom", "lateral_warp", "texture_repaint", "tps_warp"), 100
    )
    assert d.real["count"] == 1000 and d.real["strides"] == [1, 2, 3, 4]
    # the paper's controls are real-derived
    assert all(c.get("from", "real") == "real" for c in d.controls)
    assert len(d.procedural["scenes"]) == 5 and len(d.procedural["paths"]) == 5
    assert load_spec("paper").real["required"]


def test_missing_spec_and_bad_toml(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_spec(str(tmp_path / "nope.toml"))
    (tmp_path / "bad.toml").write_text("version = = 1")
    with pytest.raises(InputError, match="TOML"):
        load_spec(str(tmp_path / "bad.toml"))


def test_cli_reports_spec_errors(tmp_path, capsys):
    (tmp_path / "s.toml").write_text('version = 1\nname = "x"\n[format]\nsize = 3\n')
    assert (
        cb_main(["build", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    )
    assert "format.size" in capsys.readouterr().err


def test_cli_ls(capsys):
    assert cb_main(["ls"]) == 0
    out = capsys.readouterr().out
    for name in ("frozen", "tps_warp", "occlusion_swap", "smoke", "orbit"):
        assert name in out


@pytest.mark.realdata
def test_smoke_preset_builds_with_real_source(tmp_path, shared_data):
    rows = build_suite(
        load_spec("smoke"), tmp_path, real_root=str(shared_data / "real_static"), progress=False
    )
    fams = {r["family"] for r in rows}
    # the smoke suite draws its controls from procedural scenes: families of their own
    assert {
        "public_real",
        "procedural_static",
        "frozen_procedural",
        "tps_warp_procedural",
        "shuffled_procedural",
    } <= fams
    real = [r for r in rows if r["family"] == "public_real"][0]
    gt = GroundTruth.load(tmp_path / real["gt_path"])
    # one camera per clip frame; a short source gives a short clip (the profile's fair format
    # spreads it)
    n = int(real["n_frames"])
    assert 2 <= n <= 49 and gt.has_cameras and gt.K.shape == (n, 3, 3)

    from controlbench.preview import preview_suite

    sheets = preview_suite(tmp_path)
    assert len(sheets) == len(fams) and all(p.stat().st_size > 1000 for p in sheets)


@pytest.mark.realdata
def test_default_preset_plans_paper_proportions(shared_data):
    """Every distinct sub-trajectory of every continuous source (fewer than the paper's 1000 here:
    the plan says so), no source with more than a quarter, no frame repeated; the controls in the
    paper's counts."""
    from collections import Counter

    from controlbench.sources import discover_sources
    from controlbench.suite import plan_jobs

    root = shared_data / "real_static"
    jobs, notes = plan_jobs(load_spec("default"), real_root=str(root))
    c = Counter(j.family for j in jobs)
    real = [j for j in jobs if j.family == "public_real"]
    n = notes["real"]
    kinds = n["kinds"]
    # every source found is classified
    assert set(kinds) == {s.name for s in discover_sources(root)}
    continuous = {k for k, v in kinds.items() if v["kind"] == "continuous" and v["distinct"]}
    per = Counter(j.params["source"] for j in real)
    cap = quarter_cap(n["requested"], [kinds[s]["distinct"] for s in continuous])
    assert set(per) == continuous and 4 * max(per.values()) <= len(real)
    assert (
        c["public_real"] == n["planned"] == sum(min(kinds[s]["distinct"], cap) for s in continuous)
    )
    if n["planned"] < 1000:
        assert "1000" in n["message"]
    for j in real:  # 49 distinct source frames, from a continuous source long enough
        assert (
            j.params["length"] == 49
            and kinds[j.params["source"]]["n_frames"] >= 1 + 48 * j.params["stride"]
        )
    for v in kinds.values():
        assert v["distinct"] == 0 or v["kind"] == "continuous"
        assert v["why_none"] or v["distinct"] > 0
    assert c["procedural_static"] == 50
    for fam in ("frozen", "digital_zoom", "lateral_warp", "texture_repaint", "tps_warp"):
        assert c[fam] == 100 and all(
            j.params["base"]["kind"] == "real" for j in jobs if j.family == fam
        )
    assert c["occlusion_swap"] == c["shuffled"] == 20
    assert len({j.clip_id for j in jobs}) == len(jobs)


@pytest.mark.realdata
def test_a_split_draws_from_its_own_sources_only(shared_data):
    """The powered CPU validation draws public real (and so its controls) from the validation split
    only; the calibration split gives the same composition from the other sources."""
    from collections import Counter

    from controlbench.sources import split_of
    from controlbench.suite import plan_jobs

    root = str(shared_data / "real_static")
    spec = load_spec("estimated-cpu")
    jobs, notes = plan_jobs(spec, real_root=root)
    real = [j for j in jobs if j.family == "public_real"]
    assert {split_of(j.params["source"]) for j in real} == {"validation"}
    for j in jobs:
        if j.kind == "control" and j.params["base"]["kind"] == "real":
            assert split_of(j.params["base"]["params"]["source"]) == "validation"
    cal, _ = plan_jobs(
        dataclasses.replace(spec, real={**spec.real, "split": "calibration"}), real_root=root
    )
    cal_sources = {j.params["source"] for j in cal if j.family == "public_real"}
    assert cal_sources and not cal_sources & {j.params["source"] for j in real}
    assert 4 * max(Counter(j.params["source"] for j in real).values()) <= len(real)


@pytest.mark.realdata
def test_posed_only_draws_public_real_from_the_sources_with_poses(shared_data):
    """``real.posed_only`` keeps the sources with reference poses: the camera-settings suite's
    public-real runs all have them, and the same spec without it draws from more sources."""
    from controlbench.sources import discover_sources
    from controlbench.suite import plan_jobs

    root = shared_data / "real_static"
    posed = {s.name for s in discover_sources(root) if s.poses}
    spec = load_spec("posed-calibration-cpu")
    jobs, _ = plan_jobs(spec, real_root=str(root))
    real = {j.params["source"] for j in jobs if j.family == "public_real"}
    every, _ = plan_jobs(
        dataclasses.replace(spec, real={**spec.real, "posed_only": False}), real_root=str(root)
    )
    if not real:
        pytest.skip("no posed continuous source in the calibration split of the shared data")
    assert real <= posed
    assert {j.params["source"] for j in every if j.family == "public_real"} - posed
    assert sum(j.family == "procedural_static" for j in jobs) == 6
    assert not any(j.kind == "control" for j in jobs)


@pytest.mark.realdata
def test_a_posed_source_gives_only_runs_whose_true_path_is_one_sweep(shared_data):
    """With ``real.single_sweep`` (the default) a posed source keeps the runs whose ground-truth
    path turns at most the gate's 360 deg, and the others are counted; without it every distinct run
    is kept."""
    from controlbench.sources import discover_sources
    from controlbench.suite import gt_turns, survey
    from geot2v.trajectory import TURN_THRESHOLD

    spec = parse_spec({"name": "x", "real": {"count": 10, "strides": [1, 2, 3, 4]}})
    sources = [s for s in discover_sources(shared_data / "real_static")]
    rows = {r["source"].name: r for r in survey(spec, sources, 49)}
    every = {
        r["source"].name: r
        for r in survey(
            dataclasses.replace(spec, real={**spec.real, "single_sweep": False}), sources, 49
        )
    }
    posed = [n for n, r in every.items() if r["windows"] and r["kind"].posed]
    if not posed:
        pytest.skip("no posed continuous source in the shared data")
    for n in every:
        r, e = rows[n], every[n]
        assert len(r["windows"]) + r["multi_sweep"] == len(e["windows"])
        if not r["kind"].posed:
            assert r["windows"] == e["windows"] and r["multi_sweep"] == 0
            continue
        src = r["source"]
        kept = gt_turns(
            src.path,
            src.poses,
            src.order,
            tuple((w.start, w.stride, w.length) for w in r["windows"]),
        )
        assert all(t <= TURN_THRESHOLD for t in kept)
        dropped = [w for w in e["windows"] if w not in r["windows"]]
        out = gt_turns(
            src.path, src.poses, src.order, tuple((w.start, w.stride, w.length) for w in dropped)
        )
        assert all(t > TURN_THRESHOLD for t in out)


@pytest.mark.realdata
def test_a_count_below_the_distinct_windows_is_spread_evenly(shared_data):
    from collections import Counter

    from controlbench.suite import plan_jobs

    spec = parse_spec({"name": "x", "real": {"count": 30, "strides": [1, 2]}})
    jobs, notes = plan_jobs(spec, real_root=str(shared_data / "real_static"))
    per = Counter(j.params["source"] for j in jobs)
    avail = {k: v["distinct"] for k, v in notes["real"]["kinds"].items() if v["distinct"]}
    assert len(jobs) == 30 == notes["real"]["planned"] and "message" not in notes["real"]
    # water-filling: a source short of the share gives all it has, the others differ by at most one
    assert all(per[k] <= avail[k] for k in avail)
    unexhausted = [per[k] for k in avail if per[k] < avail[k]]
    assert not unexhausted or max(per.values()) - min(unexhausted) <= 1


@pytest.mark.realdata
def test_build_and_ls_report_the_distinct_real_subtrajectories(tmp_path, shared_data, capsys):
    from controlbench.sources import discover_sources

    spec = tmp_path / "s.toml"
    spec.write_text(
        'version = 1\nname = "x"\n[format]\nsize = 32\n[real]\ncount = 500\nstrides = [1]\n'
        'sources = ["juice", "re10k_0bf152ef84195293", "llff_fern"]\n'
    )
    assert (
        cb_main(
            [
                "build",
                str(spec),
                "--out",
                str(tmp_path / "suite"),
                "--quiet",
                "--real-root",
                str(shared_data / "real_static"),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    # 64 juice frames hold one 49-frame run; the 25-frame clip is too short, the 20 fern views a
    # view set
    assert (
        "public real: 1 distinct sub-trajectories planned of 500 asked for; 1 distinct ones" in out
    )
    rows = [r for r in read_manifest(tmp_path / "suite") if r["family"] == "public_real"]
    assert len(rows) == 1 and "juice" in rows[0]["clip_id"]
    assert cb_main(["ls", "--real-root", str(shared_data / "real_static")]) == 0
    ls = capsys.readouterr().out
    for s in discover_sources(shared_data / "real_static"):
        assert f"  {s.name} " in ls
    assert "too short: 25 frames" in ls and "view_set" in ls


@settings(max_examples=200, deadline=None)
@given(
    st.integers(4, 400),
    st.lists(st.integers(1, 60), min_size=4, max_size=10),
)
def test_no_source_holds_more_than_a_quarter_of_the_runs_planned(want, available):
    """With four sources or more, no source gives more than a quarter of what is planned, and the
    cap is the largest that does (one more run a source breaks the rule or plans nothing more)."""
    cap = quarter_cap(want, available)
    per = allocate(want, [min(a, cap) for a in available])
    assert sum(per) <= want and 4 * max(per) <= sum(per)
    more = allocate(want, [min(a, cap + 1) for a in available])
    assert 4 * max(more) > sum(more) or more == per


def _pan(width: int, speed: float, n: int = 60) -> np.ndarray:
    """A smooth texture panned ``speed`` px/frame across a 64x64 window."""
    import cv2

    rng = np.random.default_rng(1)
    tex = cv2.GaussianBlur(rng.random((64, width)).astype(np.float32), (0, 0), 3)
    tex = (255 * (tex - tex.min()) / np.ptp(tex)).astype(np.uint8)
    rgb = np.repeat(tex[..., None], 3, -1)
    return np.stack([rgb[:, round(t * speed) : round(t * speed) + 64] for t in range(n)])


def test_a_motion_ceiling_keeps_the_runs_that_move_slowly_enough(tmp_path, capsys):
    """``real.max_flow``: a run whose apparent flow (measured on its source frames, px/frame at
    256^2) exceeds the ceiling is no public real and is counted apart; a source all of whose runs
    move faster gives none and says why; ``build`` names the ceiling."""
    from controlbench.suite import plan_jobs
    from geot2v.io.video import write_png_folder

    write_png_folder(tmp_path / "real" / "slow", _pan(400, 1.0))  # 4 px/frame at 256
    write_png_folder(tmp_path / "real" / "fast", _pan(400, 2.5))  # 10
    base = {"name": "x", "format": {"size": 32}, "real": {"count": 10, "strides": [1]}}
    spec = parse_spec(base | {"real": {**base["real"], "max_flow": 8.0}})
    jobs, notes = plan_jobs(spec, real_root=str(tmp_path / "real"))
    kinds = notes["real"]["kinds"]
    assert {j.params["source"] for j in jobs if j.family == "public_real"} == {"slow"}
    assert kinds["slow"]["distinct"] == 1 and 3.0 < kinds["slow"]["flow_range"][0] < 5.0
    assert kinds["fast"]["distinct"] == 0 and kinds["fast"]["too_fast"] == 1
    assert "faster than 8 px/frame" in kinds["fast"]["why_none"]
    every, every_notes = plan_jobs(parse_spec(base), real_root=str(tmp_path / "real"))
    assert {j.params["source"] for j in every if j.family == "public_real"} == {"slow", "fast"}
    # ls: each source's runs, and how many of them stay under the ceiling at which speeds
    from controlbench.cli.build import source_lines

    lines = {ln.split()[0]: ln for ln in source_lines(every_notes["real"], notes["real"])}
    assert "; 1 at most 8 px/frame (" in lines["slow"] and "; 0 at most 8" in lines["fast"]
    spec_file = tmp_path / "s.toml"
    spec_file.write_text(
        'version = 1\nname = "x"\n[format]\nsize = 32\n[real]\ncount = 10\nstrides = [1]\n'
        "max_flow = 8.0\n"
    )
    args = ["build", str(spec_file), "--out", str(tmp_path / "suite"), "--quiet"]
    assert cb_main([*args, "--real-root", str(tmp_path / "real")]) == 0
    assert "at most 8 px/frame" in capsys.readouterr().out
    with pytest.raises(SpecError, match="real.max_flow"):
        parse_spec(base | {"real": {**base["real"], "max_flow": -1.0}})
