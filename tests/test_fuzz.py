"""Hostile but fair inputs at every entry point: each gives a typed one-line error (``PROG: error:
...``, non-zero exit) or a flagged result (a profile that says what is wrong), never a traceback and
never an output that claims success.

The corpus is generated here, case by case (:data:`CASES`); every case is fast (profiles stop after
the flow stage, no fit runs). Each case returns the command line to run and what counts as handled.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from controlbench.cli import main as cb_main
from geot2v.cli import main as geot2v_main

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "tiny_orbit"
CASES: dict[str, callable] = {}


def case(fn):
    CASES[fn.__name__] = fn
    return fn


def _frames(n=12, h=40, w=40, seed=0):
    rng = np.random.default_rng(seed)
    f = (rng.random((n, h, w, 3)) * 255).astype(np.uint8)
    return np.stack([np.roll(f[0], 2 * t, axis=1) for t in range(n)])


def _png_folder(d: Path, frames) -> Path:
    import cv2

    d.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        cv2.imwrite(str(d / f"{i:03d}.png"), f[:, :, ::-1])
    return d


def _mp4(p: Path, frames) -> Path:
    from geot2v.io.video import write_mp4

    write_mp4(p, frames, 8.0)
    return p


def _profile(clip, out, *extra):
    return (
        "geot2v",
        [
            "profile",
            str(clip),
            "--preset",
            "smoke",
            "--camera",
            "colmap",
            "--until",
            "flow",
            "--out",
            str(out),
            *extra,
        ],
    )


# ------------------------------------------------------------------------------- clip inputs
@case
def clip_missing(t):
    return _profile(t / "nope.mp4", t / "o"), "failed:ingest"


@case
def clip_empty_file(t):
    (t / "e.mp4").write_bytes(b"")
    return _profile(t / "e.mp4", t / "o"), "failed:ingest"


@case
def clip_random_bytes(t):
    (t / "r.mp4").write_bytes(os.urandom(5000))
    return _profile(t / "r.mp4", t / "o"), "failed:ingest"


@case
def clip_text_named_gif(t):
    (t / "x.gif").write_text("not a gif")
    return _profile(t / "x.gif", t / "o"), "failed:ingest"


@case
def clip_unknown_suffix(t):
    np.save(t / "x.npy", np.zeros(3))
    return _profile(t / "x.npy", t / "o"), "failed:ingest"


@case
def clip_truncated_mp4(t):
    p = _mp4(t / "v.mp4", _frames(49, 64, 64))
    data = p.read_bytes()
    (t / "half.mp4").write_bytes(data[: len(data) // 2])
    return _profile(t / "half.mp4", t / "o"), "flag:truncated_input|failed:ingest"


@case
def clip_empty_folder(t):
    (t / "f").mkdir()
    return _profile(t / "f", t / "o"), "failed:ingest"


@case
def clip_zero_byte_png(t):
    d = _png_folder(t / "f", _frames(4))
    (d / "004.png").write_bytes(b"")
    return _profile(d, t / "o"), "failed:ingest"


@case
def clip_corrupt_png_among_good(t):
    d = _png_folder(t / "f", _frames(6))
    (d / "003.png").write_bytes((d / "003.png").read_bytes()[:40])
    return _profile(d, t / "o"), "failed:ingest"


@case
def clip_tiny_frames(t):
    return _profile(_png_folder(t / "f", _frames(12, 8, 8)), t / "o"), "flag:upscaled_input"


@case
def clip_mixed_sizes_one_aspect(t):
    d = _png_folder(t / "f", _frames(6, 40, 40))
    _png_folder(d, [])  # keep
    import cv2

    big = _frames(6, 80, 80, seed=1)
    for i, f in enumerate(big):
        cv2.imwrite(str(d / f"{10 + i:03d}.png"), f[:, :, ::-1])
    return _profile(d, t / "o"), "flag:mixed_size_input"


@case
def clip_mixed_aspect_ratios(t):
    import cv2

    d = _png_folder(t / "f", _frames(6, 40, 40))
    cv2.imwrite(str(d / "100.png"), _frames(1, 40, 90)[0])
    return _profile(d, t / "o"), "failed:ingest|flag:mixed_size_input"


@case
def clip_one_frame(t):
    return _profile(_png_folder(t / "f", _frames(1)), t / "o"), "flag:short_input|failed:ingest"


@case
def clip_all_white(t):
    # blank clips: no flow, no features; the fit of a white one grows deep overlapping Gaussians,
    # whose renders the rasterizer bounds (tests/geot2v/splat/test_raster_torch.py, the
    # front-to-back slices)
    return _profile(
        _png_folder(t / "f", np.full((12, 40, 40, 3), 255, np.uint8)), t / "o"
    ), "flag:low_evidence"


@case
def clip_all_black(t):
    return _profile(
        _png_folder(t / "f", np.zeros((12, 40, 40, 3), np.uint8)), t / "o"
    ), "flag:low_evidence"


@case
def clip_grey_and_rgba(t):
    import cv2

    d = t / "f"
    d.mkdir()
    f = _frames(10)
    for i in range(5):
        cv2.imwrite(str(d / f"{i:03d}.png"), cv2.cvtColor(f[i], cv2.COLOR_RGB2GRAY))
    for i in range(5, 10):
        cv2.imwrite(str(d / f"{i:03d}.png"), cv2.cvtColor(f[i], cv2.COLOR_RGB2BGRA))
    return _profile(d, t / "o"), "ok|flag:short_input"


@case
def clip_symlink_loop(t):
    (t / "a").symlink_to(t / "b")
    (t / "b").symlink_to(t / "a")
    return _profile(t / "a", t / "o"), "failed:ingest:loop"


@case
def clip_out_is_a_file(t):
    (t / "o").write_text("x")
    return _profile(FIX / "frames", t / "o"), "error"


@case
def profile_fps_zero(t):
    return _profile(FIX / "frames", t / "o", "--fps", "0"), "error"


@case
def profile_fps_word(t):
    return _profile(FIX / "frames", t / "o", "--fps", "fast"), "error"


@case
def profile_unknown_preset(t):
    return (
        "geot2v",
        ["profile", str(FIX / "frames"), "--preset", "offlin", "--out", str(t / "o")],
    ), "error"


@case
def profile_bad_setting(t):
    return (
        "geot2v",
        [
            "profile",
            str(FIX / "frames"),
            "--preset",
            "smoke",
            "--set",
            "train.iterations=many",
            "--out",
            str(t / "o"),
        ],
    ), "error"


@case
def profile_bad_until(t):
    return (
        "geot2v",
        [
            "profile",
            str(FIX / "frames"),
            "--preset",
            "smoke",
            "--until",
            "dinner",
            "--out",
            str(t / "o"),
        ],
    ), "error"


@case
def profile_gt_missing(t):
    return (
        "geot2v",
        [
            "profile",
            str(FIX / "frames"),
            "--preset",
            "smoke",
            "--gt",
            str(t / "no.npz"),
            "--until",
            "flow",
            "--out",
            str(t / "o"),
        ],
    ), "failed:ingest|error"


@case
def profile_gt_corrupt(t):
    (t / "g.npz").write_bytes(os.urandom(100))
    return (
        "geot2v",
        [
            "profile",
            str(FIX / "frames"),
            "--preset",
            "smoke",
            "--gt",
            str(t / "g.npz"),
            "--until",
            "flow",
            "--out",
            str(t / "o"),
        ],
    ), "failed:ingest|error"


# ---------------------------------------------------------------------------------- cameras
@case
def cameras_of_noise(t):
    rng = np.random.default_rng(3)
    d = _png_folder(t / "f", (rng.random((10, 48, 48, 3)) * 255).astype(np.uint8))
    return (
        "geot2v",
        ["cameras", str(d), "--backend", "colmap", "--size", "48", "--out", str(t / "o")],
    ), "exit1"


@case
def cameras_unknown_backend(t):
    return (
        "geot2v",
        ["cameras", str(FIX / "frames"), "--backend", "colmapp", "--out", str(t / "o")],
    ), "error"


@case
def trajectory_empty_dir(t):
    (t / "d").mkdir()
    return ("geot2v", ["trajectory", str(t / "d")]), "error"


@case
def trajectory_corrupt_npz(t):
    (t / "d").mkdir()
    (t / "d" / "cameras.npz").write_bytes(b"PK\x03\x04garbage")
    return ("geot2v", ["trajectory", str(t / "d")]), "error"


# ------------------------------------------------------------------------------------ schema
@case
def schema_on_a_folder(t):
    return ("geot2v", ["schema", str(t)]), "error"


@case
def schema_on_corrupt_json(t):
    (t / "p.json").write_text("{not json")
    return ("geot2v", ["schema", str(t / "p.json")]), "error"


@case
def schema_on_a_list(t):
    (t / "p.json").write_text("[1, 2]")
    return ("geot2v", ["schema", str(t / "p.json")]), "exit1"


# --------------------------------------------------------------------------------- manifests
def _panel(man, t, *extra):
    return (
        "geot2v",
        [
            "panel",
            "run",
            str(man),
            "--preset",
            "smoke",
            "--camera",
            "colmap",
            "--until",
            "flow",
            "--out",
            str(t / "run"),
            *extra,
        ],
    )


@case
def manifest_missing(t):
    return _panel(t / "none.csv", t), "error"


@case
def manifest_empty(t):
    (t / "m.csv").write_text("")
    return _panel(t / "m.csv", t), "error"


@case
def manifest_header_only(t):
    (t / "m.csv").write_text("clip_id,path\n")
    return _panel(t / "m.csv", t), "error"


@case
def manifest_no_path_column(t):
    (t / "m.csv").write_text("clip_id,video\na,x.mp4\n")
    return _panel(t / "m.csv", t), "error"


@case
def manifest_broken_quote(t):
    (t / "m.csv").write_text('clip_id,path\n"a,/x.mp4\nb,/y.mp4\n')
    return _panel(t / "m.csv", t), "error|exit1"


@case
def manifest_binary(t):
    (t / "m.csv").write_bytes(os.urandom(300))
    return _panel(t / "m.csv", t), "error|exit1"


@case
def manifest_wrong_suffix(t):
    (t / "m.txt").write_text("clip_id,path\na,/x.mp4\n")
    return _panel(t / "m.txt", t), "error"


@case
def manifest_corrupt_parquet(t):
    (t / "m.parquet").write_bytes(b"PAR1" + os.urandom(200))
    return _panel(t / "m.parquet", t), "error"


@case
def manifest_every_row_rejected(t):
    (t / "m.csv").write_text("clip_id,path,seed\n../x,/a.mp4,0\n.,/b.mp4,0\nc,/c.mp4,zero\n")
    return _panel(t / "m.csv", t), "exit1"


@case
def manifest_every_clip_fails(t):
    (t / "m.csv").write_text(f"clip_id,path\na,{t}/a.mp4\nb,{t}/b.mp4\n")
    return (
        "geot2v",
        ["panel", "run", str(t / "m.csv"), "--preset", "smoke", "--out", str(t / "run")],
    ), "exit1"


@case
def manifest_negative_limit(t):
    (t / "m.csv").write_text(f"clip_id,path\na,{FIX / 'frames'}\n")
    return _panel(t / "m.csv", t, "--limit", "-1"), "error"


@case
def manifest_zero_workers(t):
    (t / "m.csv").write_text(f"clip_id,path\na,{FIX / 'frames'}\n")
    return _panel(t / "m.csv", t, "--workers", "0"), "error"


@case
def panel_out_is_a_file(t):
    (t / "m.csv").write_text(f"clip_id,path\na,{FIX / 'frames'}\n")
    (t / "run").write_text("x")
    return _panel(t / "m.csv", t), "error"


# ------------------------------------------------------------------------- collect and report
@case
def collect_not_a_run(t):
    return ("geot2v", ["panel", "collect", str(t)]), "error"


@case
def collect_corrupt_rows(t):
    (t / "manifest_rows.json").write_text("{broken")
    return ("geot2v", ["panel", "collect", str(t)]), "error"


@case
def report_without_panel(t):
    return ("geot2v", ["report", str(t), "--out", str(t / "r")]), "error"


@case
def report_corrupt_panel(t):
    (t / "panel.parquet").write_bytes(b"PAR1garbagePAR1")
    return ("geot2v", ["report", str(t), "--out", str(t / "r"), "--unvalidated"]), "error"


@case
def report_zero_row_panel(t):
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"clip_id": pa.array([], pa.string())}), t / "panel.parquet")
    return ("geot2v", ["report", str(t), "--out", str(t / "r"), "--unvalidated"]), "error"


@case
def report_corrupt_validation(t):
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(
        pa.table(
            {
                "clip_id": ["a"],
                "preset": ["smoke"],
                "camera_backend": ["oracle"],
                "flow_backend": ["farneback"],
            }
        ),
        t / "panel.parquet",
    )
    (t / "v.json").write_text("{")
    return (
        "geot2v",
        ["report", str(t), "--out", str(t / "r"), "--validation", str(t / "v.json")],
    ), "error"


# ------------------------------------------------------------------------------ suite specs
def _spec(t, text):
    (t / "s.toml").write_text(text)
    return ("controlbench", ["build", str(t / "s.toml"), "--out", str(t / "suite"), "--quiet"])


@case
def spec_not_toml(t):
    return _spec(t, "version = = 1"), "error"


@case
def spec_unknown_key(t):
    return _spec(t, 'version = 1\nname = "x"\ncolour = 3\n'), "error"


@case
def spec_fps_word(t):
    return _spec(t, 'version = 1\nname = "x"\n[format]\nfps = "fast"\n'), "error"


@case
def spec_size_too_small(t):
    return _spec(t, 'version = 1\nname = "x"\n[format]\nsize = 3\n'), "error"


@case
def spec_negative_count(t):
    return _spec(
        t, 'version = 1\nname = "x"\n[[controls]]\nfamily = "frozen"\ncount = -2\n'
    ), "error"


@case
def spec_unknown_family(t):
    return _spec(t, 'version = 1\nname = "x"\n[[controls]]\nfamily = "frozn"\n'), "error"


@case
def spec_param_out_of_range(t):
    return _spec(
        t, 'version = 1\nname = "x"\n[[controls]]\nfamily = "tps_warp"\nparams = { strength = 9 }\n'
    ), "error"


@case
def spec_future_version(t):
    return _spec(t, "version = 99\n"), "error"


@case
def spec_zero_stride(t):
    return _spec(t, 'version = 1\nname = "x"\n[real]\ncount = 2\nstrides = [0]\n'), "error"


@case
def spec_controls_not_a_list(t):
    return _spec(t, 'version = 1\nname = "x"\ncontrols = 3\n'), "error"


@case
def spec_missing(t):
    return ("controlbench", ["build", str(t / "none.toml"), "--out", str(t / "suite")]), "error"


@case
def validate_not_a_suite(t):
    return ("controlbench", ["validate", str(t), "--out", str(t / "v")]), "error"


@case
def validate_corrupt_manifest(t):
    (t / "manifest.parquet").write_bytes(b"garbage")
    return ("controlbench", ["validate", str(t), "--out", str(t / "v")]), "error"


@case
def clip_is_a_fifo(t):
    os.mkfifo(t / "pipe.mp4")  # would block a decoder forever
    return _profile(t / "pipe.mp4", t / "o"), "failed:ingest"


@case
def manifest_long_id(t):
    (t / "m.csv").write_text(f"clip_id,path\n{'x' * 300},{FIX / 'frames'}\nok,{FIX / 'frames'}\n")
    # the long id is one rejected row, the other clip runs
    return _panel(t / "m.csv", t), "rejected"


@case
def manifest_unclosed_quote(t):
    (t / "m.csv").write_text(f'clip_id,path\na,"{FIX / "frames"}\nb,{FIX / "frames"}\n')
    return _panel(t / "m.csv", t), "error"


@case
def preset_unknown_camera(t):
    return (
        "geot2v",
        [
            "profile",
            str(FIX / "frames"),
            "--preset",
            "smoke",
            "--set",
            "camera=bogus",
            "--out",
            str(t / "o"),
        ],
    ), "error"


@case
def report_panel_with_infinity(t):
    import pandas as pd

    pd.DataFrame(
        {
            "clip_id": ["a"],
            "model": ["m"],
            "preset": ["smoke"],
            "camera_backend": ["colmap"],
            "flow_backend": ["farneback"],
            "ok": [True],
            "config_hash": ["h"],
            "e_med": [float("-inf")],
        }
    ).to_parquet(t / "panel.parquet")
    return ("geot2v", ["report", str(t), "--out", str(t / "r"), "--unvalidated"]), "error"


@case
def build_absurd_plan(t):
    (t / "s.toml").write_text(
        'version = 1\nname = "x"\n[procedural]\nscenes = ["object_centric"]\n'
        'paths = ["orbit"]\nseeds = [' + ",".join(map(str, range(30000))) + "]\n"
    )
    return (
        "controlbench",
        ["build", str(t / "s.toml"), "--out", str(t / "suite"), "--quiet"],
    ), "error"


@case
def report_validation_a_list(t):
    (t / "v.json").write_text("[]")
    return (
        "geot2v",
        ["report", str(t), "--out", str(t / "r"), "--validation", str(t / "v.json")],
    ), "error"


# ------------------------------------------------------------------------------ the check
@pytest.mark.parametrize("name", sorted(CASES))
def test_hostile_input_is_handled(name, tmp_path, capsys):
    (prog, argv), expect = CASES[name](tmp_path)
    main = geot2v_main if prog == "geot2v" else cb_main
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own usage errors: one line, exit 2
        rc = e.code
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    outcomes = set(expect.split("|"))
    got = set()
    last = err.strip().splitlines()[-1] if err.strip() else ""
    # one line says what is wrong (argparse prints its usage above it): "geot2v[ panel run]: error:
    # ..."
    if rc == 2 and re.match(rf"^{prog}( [\w-]+)*: error: ", last) and err.count(": error:") == 1:
        got.add("error")
    if rc == 1:
        got.add("exit1")
    if "rejected manifest row" in err:  # a row the panel could not use, named, the rest run
        got.add("rejected")
    out = Path(argv[argv.index("--out") + 1]) if "--out" in argv else None
    prof = out / "profile.json" if out is not None else None
    if prof is not None and prof.is_file():
        p = json.loads(prof.read_text())
        st = p["status"]
        if st["failed_stage"]:
            assert not st["ok"] and st["reason"], st
            got.add(f"failed:{st['failed_stage']}")
            if "loop" in st["reason"]:
                got.add(f"failed:{st['failed_stage']}:loop")
        got |= {f"flag:{f}" for f in st["flags"]}
        if st["ok"] or st.get("stopped_after"):
            got.add("ok")
    assert got & outcomes, (name, rc, err[-400:], got)
    if "error" in got:  # a typed error leaves nothing that claims success
        assert not (
            prof is not None and prof.is_file() and json.loads(prof.read_text())["status"]["ok"]
        )


def test_the_corpus_is_large_enough():
    assert len(CASES) >= 50
