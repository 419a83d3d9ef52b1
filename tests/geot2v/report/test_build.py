"""Reports: validation first, refused or marked without one."""

import json

import pandas as pd
import pytest


def _powered(root, tmp_path):
    """The smoke validation restated on enough clips to be powered (see ``powered_copy``); it needs
    the shared real clip (without it public real has no clip, which no restatement makes up)."""
    from tests.helpers import powered_copy

    doc = json.loads((root / "validate" / "validation.json").read_text())
    (tmp_path / "reg" / "smoke-powered").mkdir(parents=True)
    p = tmp_path / "reg" / "smoke-powered" / "validation.json"
    p.write_text(json.dumps(powered_copy(doc)))
    return p


def test_report_states_validation_first(validated, tmp_path, shared_data):
    from geot2v.report.build import build_report

    root, _ = validated
    rep = build_report(root / "validate", tmp_path / "r", validation=_powered(root, tmp_path))
    lines = rep.read_text().splitlines()
    assert (
        lines[0].startswith(f"**Metric semantics validated by {tmp_path / 'reg'}")
        and " clips, 20" in lines[0]
    )
    assert (tmp_path / "r" / "index.html").stat().st_size > 10_000
    assert (tmp_path / "r" / "tableA4_controlbench.csv").exists()
    assert _figures_beside_their_tables(tmp_path / "r", require_home=False) >= 1
    assert (
        list((tmp_path / "r").glob("gallery_*.jpg"))
        and "without `previews.npz`" not in rep.read_text()
    )
    assert "UNVALIDATED" not in rep.read_text() and not (
        tmp_path / "r" / "tableA4_controlbench.csv"
    ).read_text().startswith("#")
    appendix = (tmp_path / "r" / "validation.md").read_text()
    assert (
        appendix.startswith("# Appendix: metric-semantics validation")
        and "frozen_procedural.flow_zero" in appendix
    )
    assert "## Appendix: metric-semantics validation" in rep.read_text()


def test_a_report_finds_a_committed_validation_by_itself(validated, tmp_path, shared_data):
    """With no --validation the report searches the registry and names what vouches on its first
    line."""
    from geot2v.report.build import build_report

    root, _ = validated
    _powered(root, tmp_path)
    rep = build_report(root / "validate", tmp_path / "r", registry_dirs=[tmp_path / "reg"])
    assert (
        rep.read_text()
        .splitlines()[0]
        .startswith(
            f"**Metric semantics validated by "
            f"{tmp_path / 'reg' / 'smoke-powered' / 'validation.json'} ("
        )
    )


def test_report_without_validation_is_refused_or_marked(validated, tmp_path):
    """No model-panel tables without a passing, powered validation of the panel's settings and code:
    the CLI exits 2 with one line saying why and naming the command that validates; the smoke
    validation itself is underpowered and refused; with --unvalidated every page, table and CSV says
    so."""
    from geot2v.cli import main
    from geot2v.errors import NotValidated
    from geot2v.report.build import build_report

    root, _ = validated
    with pytest.raises(
        NotValidated, match="no committed validation of preset smoke.*controlbench validate suite"
    ):
        build_report(root / "validate", tmp_path / "r2", registry_dirs=[tmp_path])
    assert not (tmp_path / "r2").exists()
    assert main(["report", str(root / "validate"), "--out", str(tmp_path / "r3")]) == 2
    with pytest.raises(
        NotValidated, match="it is underpowered: frozen_procedural.flow_zero n=1<20"
    ):
        build_report(
            root / "validate", tmp_path / "r6", validation=root / "validate" / "validation.json"
        )
    v = json.loads(_powered(root, tmp_path).read_text())
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**v, "config_hash": "0123456789abcdef"}))
    with pytest.raises(NotValidated, match="ran with config 0123456789abcdef"):
        build_report(root / "validate", tmp_path / "r4", validation=other)
    assert (
        main(["report", str(root / "validate"), "--out", str(tmp_path / "r5"), "--unvalidated"])
        == 0
    )
    md = (tmp_path / "r5" / "report.md").read_text()
    assert (
        md.splitlines()[0].startswith("**NOT VALIDATED")
        and md.splitlines()[2] == "# GeoT2V-Bench report — UNVALIDATED"
    )
    # human titles, files named
    assert "## Table A4 — ControlBench families (UNVALIDATED)" in md.splitlines()
    assert all("(UNVALIDATED)" in h for h in md.splitlines() if h.startswith("## Table"))
    assert "UNVALIDATED" in (tmp_path / "r5" / "index.html").read_text()[:400]
    for f in (tmp_path / "r5").glob("*.csv"):
        assert f.read_text().startswith("# UNVALIDATED"), f
        assert len(pd.read_csv(f, comment="#"))


def test_a_malformed_validation_is_a_one_line_error(validated, tmp_path, capsys):
    from geot2v.cli import main

    root, _ = validated
    bad = tmp_path / "v.json"
    bad.write_text("[]")
    assert (
        main(
            [
                "report",
                str(root / "validate"),
                "--out",
                str(tmp_path / "r"),
                "--validation",
                str(bad),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(bad) in err and "not a validation file" in err


def _figures_beside_their_tables(out, require_home: bool) -> int:
    """How many of a report's figures stand beside their tables (``FIGURE_HOME``), each asserted to
    sit after its table's heading and before the next table and the other figures, in index.html and
    report.md; ``require_home``: every figure shown has its table in the report."""
    from geot2v.report.build import FIGURE_HOME, table_title

    page, md, placed = (out / "index.html").read_text(), (out / "report.md").read_text(), 0
    for stem, home in FIGURE_HOME.items():
        if f"<h3>{stem}</h3>" not in page or (
            not require_home and f"<h2>{table_title(home)}" not in page
        ):
            continue
        at, table = page.index(f"<h3>{stem}</h3>"), page.index(f"<h2>{table_title(home)}")
        assert table < at < page.index("<h2>Figures</h2>") and "<h2>" not in page[table + 4 : at], (
            stem
        )
        assert f"![{stem}]" in md.split(f"## {table_title(home)}")[1].split("## ")[0], stem
        placed += 1
    return placed


def _made_up_report(tmp_path):
    """A report of a made-up two-model panel with a second flow backend's CEMR, static baselines and
    a GeCo file: (its folder, the clip ids)."""
    import numpy as np

    from geot2v.cli import main

    rng = np.random.default_rng(0)
    n = 12
    ids = [f"m{i % 2}/c{i}" for i in range(n)]
    e_med = rng.uniform(0.05, 0.4, n)
    df = pd.DataFrame(
        {
            "clip_id": ids,
            "model": [f"m{i % 2}" for i in range(n)],
            "prompt_id": [f"p{i // 2}" for i in range(n)],
            "preset": "smoke",
            "scale": "8 frames, 64 px, 8 fps, 240 iterations",
            "camera_backend": "colmap",
            "flow_backend": "farneback",
            "rasterizer": "torch",
            "distance": "dssim",
            "ok": True,
            "config_hash": "h",
            "weights": "{}",
            "git": "g",
            "path": "",
            "gated": True,
            "active": True,
            "flags": "",
            "frac_posed": 1.0,
            "camera_confidence": 1.0,
            "flow": rng.uniform(1, 3, n),
            "flow_threshold": 0.5,
            "turn": 90.0,
            "e_med": e_med,
            "e_mean": e_med + 0.01,
            "e_image_median": rng.uniform(0.2, 0.5, n),
            "e_image_mean": rng.uniform(0.2, 0.5, n),
            "e_image_sharp": rng.uniform(0.2, 0.5, n),
            "cemr": rng.uniform(-0.5, 1, n),
            "cemr_dis": rng.uniform(-0.5, 1, n),
            "sf_gap": rng.uniform(0, 0.1, n),
            "e_deform": rng.uniform(0, 1, n),
            "flow_med_residual": rng.uniform(0, 2, n),
            "prompt_family": "",
            "seed": 0,
        }
    )
    # an outlier in both: the deformation-discipline warning
    df.loc[0, ["e_deform", "sf_gap"]] = [
        5.0,
        0.5,
    ]
    run = tmp_path / "run"
    for cid in ids:
        (run / "clips" / cid).mkdir(parents=True)
        (run / "clips" / cid / "profile.json").write_text("{}")
    df.to_parquet(run / "panel.parquet")
    geco = tmp_path / "geco.csv"
    pd.DataFrame(
        {
            "clip_id": ids[:10],
            "category": "x",
            "motion": 0.0,
            "depth": 0.0,
            "fused": rng.uniform(0, 1, 10),
        }
    ).to_csv(geco, index=False)
    out = tmp_path / "rep"
    assert main(["report", str(run), "--out", str(out), "--unvalidated", "--geco", str(geco)]) == 0
    return out, ids


def test_report_holds_the_sanity_tables_geco_block_and_their_sources(tmp_path):
    """The made-up panel's report carries the strata, static-baseline, flow-backend and GeCo tables
    and figures, every table says which preset and scale its rows came from, and each figure of a
    table stands beside it."""
    out, ids = _made_up_report(tmp_path)
    md = (out / "report.md").read_text()
    for name in ("sanity_strata", "sanity_static_baselines", "sanity_tableA13_flow_backends"):
        assert (out / f"{name}.csv").exists() and f"`{name}.csv`" in md
    # the outlier with the largest deformation and gap carries the deformation-discipline warning
    assert (
        "## Warnings" in md
        and f"`{ids[0]}`: E_deform 5" in md
        and (out / "fig_gap_vs_deformation.png").exists()
    )
    assert pd.read_csv(out / "tableA15_failures.csv", comment="#")["discipline"].sum() == 1
    assert "GeCo scores from" in md and "for 10 of 12 clips" in md
    a12 = pd.read_csv(out / "tableA12_relationships.csv", comment="#")
    assert (a12["comparison"] == "GeCo fused vs e_med").any() and "med_flow" in pd.read_csv(
        out / "tableA15_failures.csv", comment="#"
    )
    sources = json.loads((out / "report.json").read_text())["sources"]
    assert set(sources) == {p.stem for p in out.glob("*.csv")}
    assert all(s.startswith("preset smoke at 8 frames, 64 px") for s in sources.values())
    assert md.count("_preset smoke at 8 frames, 64 px, 8 fps, 240 iterations") == len(sources)
    assert (out / "fig_cemr_flow_backends.png").exists() and (
        out / "fig_static_baselines.png"
    ).exists()
    assert _figures_beside_their_tables(out, require_home=True) >= 6


def _browser():
    import shutil

    return next(
        (
            b
            for b in ("chromium", "chromium-browser", "google-chrome", "chrome-headless-shell")
            if shutil.which(b)
        ),
        None,
    )


@pytest.mark.skipif(_browser() is None, reason="no headless Chromium installed")
def test_the_html_report_renders_in_a_headless_browser(tmp_path):
    """The page a user opens: Chromium loads index.html, keeps its human section titles and decodes
    every embedded figure (the DOM after load, and a screenshot that is not blank)."""
    import subprocess

    import numpy as np
    from PIL import Image

    out, _ = _made_up_report(tmp_path)
    page = (out / "index.html").as_uri()
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars"]
    dom = subprocess.run(
        [_browser(), *flags, "--dump-dom", page], capture_output=True, text=True, timeout=120
    ).stdout
    assert (
        "<h2>Table 1 — active-only profile by model" in dom and "table1_active_profile (" not in dom
    )
    assert dom.count("<img") == (out / "index.html").read_text().count("<img") > 6
    shot = tmp_path / "shot.png"
    subprocess.run(
        [_browser(), *flags, f"--screenshot={shot}", "--window-size=1200,2000", page],
        capture_output=True,
        timeout=120,
    )
    px = np.asarray(Image.open(shot).convert("L"))
    assert px.std() > 10  # text, tables and figures, not a blank page


def _clip_folders(root, ids, rng, profile=lambda cid: "{}"):
    """A made-up panel's clip folders: each a ``profile.json`` (``profile(clip_id)``'s text) and
    random ``previews.npz`` (six 32² frames)."""
    import numpy as np

    for cid in ids:
        d = root / "clips" / cid
        d.mkdir(parents=True)
        (d / "profile.json").write_text(profile(cid))
        img = lambda: rng.integers(0, 255, (6, 32, 32, 3), dtype=np.uint8)  # noqa: E731
        np.savez(d / "previews.npz", index=np.arange(6), frames=img(), flexible=img(), median=img())


def test_report_holds_the_protocol_tables_and_the_capacity_stress_renders(tmp_path):
    """A made-up panel with capacity-stress and native-format protocol runs beside it: the report
    carries A14, the native-format checks and A16, and the render figure shows the clips the relaxed
    fit changed most, four rows each (frames, the panel's DeformableGS, the relaxed DeformableGS and
    MedianGS)."""
    import cv2
    import numpy as np

    from geot2v.cli import main

    rng = np.random.default_rng(1)
    n = 8
    ids = [f"m/c{i}" for i in range(n)]
    e_med = rng.uniform(0.05, 0.4, n)
    df = pd.DataFrame(
        {
            "clip_id": ids,
            "model": "m",
            "prompt_id": [f"p{i}" for i in range(n)],
            "preset": "smoke",
            "scale": "49 frames, 64 px, 8 fps, 240 iterations",
            "camera_backend": "colmap",
            "flow_backend": "farneback",
            "rasterizer": "torch",
            "distance": "dssim",
            "ok": True,
            "config_hash": "h",
            "weights": "{}",
            "git": "g",
            "path": "",
            "gated": True,
            "active": True,
            "flags": "",
            "frac_posed": 1.0,
            "camera_confidence": 1.0,
            "flow": rng.uniform(1, 3, n),
            "flow_threshold": 0.5,
            "turn": rng.uniform(10, 90, n),
            "e_med": e_med,
            "e_fit": e_med - 0.01,
            "cemr": rng.uniform(-0.5, 1, n),
            "sf_gap": rng.uniform(0, 0.1, n),
            "e_deform": rng.uniform(0.1, 1, n),
            "prompt_family": "",
            "seed": 0,
        }
    )
    run = tmp_path / "run"
    drop = np.linspace(0.0, 0.07, n)  # the relaxed fit lowers c7's error most, then c6
    proto = df.assign(e_fit=df["e_fit"] - drop, sf_gap=df["e_med"] - df["e_fit"] + drop)
    native = df.assign(
        e_med=df["e_med"] * 1.1, preset="smoke:fmt.spatial=native,fmt.temporal=native"
    )
    protocols = run / "protocols"
    for root, table in (
        (run, df),
        (protocols / "capacity_stress", proto),
        (protocols / "native_format", native),
    ):
        _clip_folders(root, ids, rng)
        table.to_parquet(root / "panel.parquet")
    out = tmp_path / "rep"
    assert main(["report", str(run), "--out", str(out), "--unvalidated"]) == 0
    md = (out / "report.md").read_text()
    for name in (
        "protocol_tableA14_capacity_stress",
        "protocol_native_checks",
        "protocol_tableA16_native_reversal",
    ):
        assert (out / f"{name}.csv").exists() and f"`{name}.csv`" in md
    a16 = pd.read_csv(out / "protocol_tableA16_native_reversal.csv", comment="#")
    assert a16["n"].sum() == n
    checks = pd.read_csv(out / "protocol_native_checks.csv", comment="#").set_index("metric")
    assert float(checks.loc["E_med Spearman rho", "value"]) == pytest.approx(1.0)
    fig = cv2.imread(str(out / "fig_capacity_stress_renders.jpg"))
    # 4 x 6 rows of 6 previews
    assert "fig_capacity_stress_renders.jpg" in md and fig.shape[0] > 2 * fig.shape[1]


def test_the_report_says_which_subset_its_figures_show():
    from geot2v.report.build import subset_notes

    df = pd.DataFrame(
        {
            "ok": True,
            "model": [f"m{i:02d}" for i in range(14)],
            "prompt_id": [f"p{i}" for i in range(14)],
        }
    )
    notes = subset_notes(df)
    assert notes[0].startswith(
        "CEMR contact sheets and trajectory panels show 12 of 14 models (the first by name: "
        "m00 to m11)"
    )
    assert notes[1].startswith("galleries show 6 of 14 prompts")
    assert subset_notes(df.head(3)) == []


def test_the_context_figures_and_tables_from_a_made_up_panel(tmp_path):
    """Video-evidence context end to end on a made-up panel of two seeds plus one ControlBench clip
    per family: Table A3 carries the group scores, Table A7 one row per seed and one for all, the
    easy-versus-hard figure shows the expected two clips (two blocks of three preview rows) and the
    ControlBench figure one block per family, each beside its table."""
    import cv2
    import numpy as np

    from geot2v.cli import main
    from geot2v.report import aggregate as A

    rng = np.random.default_rng(2)
    n = 12
    ids = [f"m{i % 2}/c{i}" for i in range(n)] + [
        f"controlbench/{f}" for f in ("frozen", "tps_warp")
    ]
    motion = np.r_[np.linspace(0.1, 5, n), 0.0, 3.0]
    e_med = np.r_[rng.uniform(0.1, 0.3, n), 0.01, 0.2]
    # c1: low motion and lowest error (easy); c11: most motion, rich, worst (hard)
    e_med[1], e_med[11] = (
        0.02,
        0.5,
    )
    df = pd.DataFrame(
        {
            "clip_id": ids,
            "model": [f"m{i % 2}" for i in range(n)]
            + ["controlbench:frozen", "controlbench:tps_warp"],
            "prompt_id": [f"p{i // 2}" for i in range(n)] + ["", ""],
            "seed": [str(i % 2) for i in range(n)] + ["", ""],
            "family": [""] * n + ["frozen", "tps_warp"],
            "preset": "smoke",
            "scale": "49 frames, 64 px, 8 fps, 240 iterations",
            "camera_backend": "colmap",
            "flow_backend": "farneback",
            "rasterizer": "torch",
            "distance": "dssim",
            "ok": True,
            "config_hash": "h",
            "weights": "{}",
            "git": "g",
            "path": "",
            "gated": True,
            "active": True,
            "flags": "",
            "frac_posed": [1.0] * (n - 1) + [0.5, 1.0, 1.0],
            "frac_registered": 1.0,
            "camera_confidence": 1.0,
            "flow": motion,
            "flow_threshold": 0.5,
            "turn": 90.0,
            "e_med": e_med,
            "cemr": rng.uniform(-0.5, 1, n + 2),
            "sf_gap": rng.uniform(0, 0.1, n + 2),
            "e_deform": rng.uniform(0, 1, n + 2),
            "prompt_family": "",
            "ev_flow": motion,
            "ev_frame_diff": motion / 50,
            "ev_dynamic_degree": motion / 5,
            "ev_entropy": np.r_[np.linspace(3, 7.5, n), 5, 5],
            "ev_sharpness": np.r_[np.linspace(0.01, 0.1, n), 0.05, 0.05],
        }
    )
    run = tmp_path / "run"
    _clip_folders(run, ids, rng)
    df.to_parquet(run / "panel.parquet")
    models = df.iloc[:n]
    assert [models.loc[i, "clip_id"] for i in A.easy_hard_cases(models)] == ["m1/c1", "m1/c11"]
    out = tmp_path / "rep"
    assert main(["report", str(run), "--out", str(out), "--unvalidated"]) == 0
    a3 = pd.read_csv(out / "tableA3_full_set.csv", comment="#")
    assert {
        "evidence_motion",
        "evidence_texture",
        "evidence_richness",
        "evidence_stability",
    } <= set(a3.columns)
    # no flicker columns
    assert a3["evidence_motion"].between(0, 1).all() and a3["evidence_stability"].isna().all()
    a7 = pd.read_csv(out / "tableA7_generation_coverage.csv", comment="#").set_index("scope")
    assert a7.loc["seed 0", "clips"] == 6 and a7.loc["all seeds", "clips"] == n
    assert (
        a7.loc["seed 1", "pose_ok_pct"] == pytest.approx(100 * 5 / 6)
        and a7.loc["seed 0", "pose_ok_pct"] == 100
    )
    # three labelled preview rows, the grid's padding and the caption
    block = 3 * (16 + 32 + 2) + 2 + 16
    easy_hard, families = (
        cv2.imread(str(out / f)) for f in ("fig_easy_vs_hard.jpg", "fig_controlbench_families.jpg")
    )
    assert easy_hard.shape[0] == 2 * block + 6 and families.shape[0] == 2 * block + 6
    assert _figures_beside_their_tables(out, require_home=False) >= 2


def test_the_composite_trajectory_figure_pairs_a_real_acquisition_with_its_frozen_control(tmp_path):
    """The A1 composite of a made-up panel: the public-real clip, its frozen control (by base clip
    id), then an active and an inactive clip of each prompt family: five rows of 3.2 inches at 90
    dpi."""
    import json

    import cv2
    import numpy as np

    from geot2v.cli import main
    from geot2v.records import Trajectory
    from tests.helpers import profile_doc

    t = np.linspace(0, np.pi, 49)
    circle = np.stack([np.cos(t), np.sin(t), 0 * t], 1).tolist()
    traj = Trajectory(
        ok=True,
        centers_smooth=circle,
        centers_norm=circle,
        arc_points=circle[::5],
        hfov_deg=[50.0] * 49,
        turn_deg=180.0,
    )
    ids = [
        "controlbench/real_a",
        "controlbench/ctrl_frozen_a",
        "m/orbit_1",
        "m/orbit_2",
        "m/pan_1",
        "m/pan_2",
    ]
    df = pd.DataFrame(
        {
            "clip_id": ids,
            "model": ["controlbench:public_real", "controlbench:frozen", "m", "m", "m", "m"],
            "family": ["public_real", "frozen", "", "", "", ""],
            "base_clip_id": ["", ids[0], "", "", "", ""],
            "prompt_family": ["", "", "orbit", "orbit", "pan", "pan"],
            "active": [True, False, True, False, True, True],
            "gated": True,
            "turn": [180.0, 0.0, 90.0, 2.0, 30.0, 40.0],
            "prompt_id": ["", "", "o", "o", "p", "p"],
            "seed": "0",
            "preset": "smoke",
            "scale": "49 frames, 64 px, 8 fps, 240 iterations",
            "camera_backend": "colmap",
            "flow_backend": "farneback",
            "rasterizer": "torch",
            "distance": "dssim",
            "ok": True,
            "config_hash": "h",
            "weights": "{}",
            "git": "g",
            "path": "",
            "flags": "",
            "frac_posed": 1.0,
            "camera_confidence": 1.0,
            "flow": 2.0,
            "flow_threshold": 0.5,
            "e_med": 0.1,
            "cemr": 0.5,
            "sf_gap": 0.01,
            "e_deform": 0.1,
            "trans": 0.5,
            "rot": 0.5,
            "family_compliant": "True",
        }
    )
    run = tmp_path / "run"
    _clip_folders(
        run,
        ids,
        np.random.default_rng(3),
        lambda cid: json.dumps(profile_doc(cid, trajectory=traj)),
    )
    df.to_parquet(run / "panel.parquet")
    out = tmp_path / "rep"
    assert main(["report", str(run), "--out", str(out), "--unvalidated"]) == 0
    fig = cv2.imread(str(out / "fig_trajectories.png"))
    assert fig.shape[:2] == (round(5 * 3.2 * 90), 13 * 90)
    assert "![fig_trajectories]" in (out / "report.md").read_text()
