"""Panels: manifests, resumable local and Ray runs, their failures."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from geot2v.cli import main as geot2v_main
from geot2v.errors import InputError, SpecError
from geot2v.io.video import write_png_folder
from geot2v.panel.manifest import read_manifest, write_manifest
from geot2v.records import InputInfo, Status
from geot2v.runspec import RunSpec
from tests.helpers import FIX, profile_doc


def test_a_failed_input_is_retried_once_it_is_there(tmp_path):
    """A clip that failed because its file was missing is redone when the file appears (its bytes
    changed); one that failed on the same bytes is kept unless --retry-failed."""
    from geot2v.panel.run import run_panel

    clip = tmp_path / "clip"
    man = tmp_path / "m.csv"
    man.write_text(f"clip_id,path,gt_path\na,{clip},{FIX / 'gt.npz'}\n")
    s = run_panel(man, RunSpec.build("smoke", until="flow"), out=tmp_path / "run")
    assert s["not_ok"] == 1
    assert (
        json.loads((tmp_path / "run/clips/a/profile.json").read_text())["status"]["failed_stage"]
        == "ingest"
    )
    s = run_panel(man, RunSpec.build("smoke", until="flow"), out=tmp_path / "run")
    assert s["ran"] == 0 and s["skipped_done"] == 1  # still missing: nothing to retry
    shutil.copytree(FIX / "frames", clip)
    s = run_panel(man, RunSpec.build("smoke", until="flow"), out=tmp_path / "run")
    assert s["ran"] == 1
    st = json.loads((tmp_path / "run/clips/a/profile.json").read_text())["status"]
    assert st["stopped_after"] == "flow"


def test_panel_run_says_what_it_rejected_and_fails_when_nothing_is_usable(tmp_path, capsys):
    man = tmp_path / "m.csv"
    man.write_text("clip_id,path\n../x,/a.mp4\nb/,/b.mp4\nb,/c.mp4\n")
    rc = geot2v_main(
        ["panel", "run", str(man), "--preset", "smoke", "--out", str(tmp_path / "run")]
    )
    io = capsys.readouterr()
    assert rc == 1
    assert "rejected manifest row 2 (../x)" in io.err and "same folder" in io.err
    assert "panel: 0 ok (0 done before), 1 not ok, 2 rejected rows of 3" in io.out
    # one progress line per clip where stderr is not a terminal
    assert "[1/1] b: not ok: " in io.err


# provenance of *when and from which commit* a clip ran, not of what it measured
TIME_COLS = ("time_total_s", "git")


def _subset_manifest(root, out, n=3):
    rows, _ = read_manifest(root / "validate" / "manifest.csv")
    keep = [r for r in rows if r["family"] in ("procedural_static", "frozen_procedural")][:n]
    write_manifest(keep, out)
    return keep


def test_killed_panel_resumes_to_the_same_table(validated, tmp_path):
    root, _ = validated
    man = tmp_path / "m.csv"
    keep = _subset_manifest(root, man, n=3)
    run = tmp_path / "run"
    # two workers, as in the validation run: bit-identical CPU results need the same thread count
    cmd = [
        sys.executable,
        "-m",
        "geot2v.cli",
        "panel",
        "run",
        str(man),
        "--preset",
        "smoke",
        "--out",
        str(run),
        "--workers",
        "2",
    ]
    proc = subprocess.Popen(
        cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    t0 = time.time()

    def finished():  # a clip's record says unfinished until its run writes the result
        return [
            f
            for f in run.glob("clips/**/profile.json")
            if json.loads(f.read_text())["status"]["ok"]
        ]

    while time.time() - t0 < 300:
        if finished():
            break
        time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGKILL)  # kill the runner and the clip in flight
    proc.wait()
    assert 1 <= len(finished()) < len(keep)
    unfinished = [
        f
        for f in run.glob("clips/**/profile.json")
        if not json.loads(f.read_text())["status"]["ok"]
    ]
    # never an ok record
    assert all(json.loads(f.read_text())["status"]["retry"] for f in unfinished)
    from geot2v.panel.run import run_panel

    summary = run_panel(man, "smoke", out=run, workers=2)
    assert summary["skipped_done"] >= 1 and summary["not_ok"] == 0
    resumed = (
        pd.read_parquet(run / "panel.parquet").drop(columns=list(TIME_COLS)).set_index("clip_id")
    )
    full = (
        pd.read_parquet(root / "validate" / "panel.parquet")
        .drop(columns=list(TIME_COLS))
        .set_index("clip_id")
    )
    full = full.loc[resumed.index, resumed.columns]
    pd.testing.assert_frame_equal(resumed, full, check_dtype=False)


def test_packed_panel_matches_the_unpacked_one(validated, tmp_path):
    """``--pack 2``: two clips' fits train in one batched loop; every clip's profile stays its own
    (status, flags, gate) and its metrics match the clip profiled alone to float rounding, which
    densification may amplify a little (tests/geot2v/splat/test_train.py)."""
    from geot2v.io.atomic import read_json
    from geot2v.panel.run import run_panel

    root, _ = validated
    man = tmp_path / "m.csv"
    keep = _subset_manifest(root, man, n=2)
    s = run_panel(man, "smoke", out=tmp_path / "run", pack=2)
    assert s["ran"] == 2 and s["not_ok"] == 0
    a = pd.read_parquet(tmp_path / "run" / "panel.parquet").set_index("clip_id")
    b = pd.read_parquet(root / "validate" / "panel.parquet").set_index("clip_id").loc[a.index]
    for col in ("ok", "active", "flags", "failed_stage"):
        if col in a:
            assert a[col].astype(str).tolist() == b[col].astype(str).tolist(), col
    for col, tol in (
        ("flow", 1e-9),
        ("turn", 1e-9),
        ("e_fit", 0.01),
        ("e_med", 0.01),
        ("cemr", 0.05),
    ):
        assert np.allclose(a[col], b[col], atol=tol, equal_nan=True), (
            col,
            a[col].tolist(),
            b[col].tolist(),
        )
    for r in keep:
        prof = read_json(tmp_path / "run" / "clips" / r["clip_id"] / "profile.json")
        assert prof["fit"]["timings"]["clips_in_pack"] == 2


def test_bad_manifest_rows_are_recorded(tmp_path):
    man = tmp_path / "m.csv"
    man.write_text(
        "clip_id,path,model,seed\n"
        "a,/nonexistent/a.mp4,m,0\n"
        "a,/nonexistent/b.mp4,m,0\n"
        ",,m,0\n"
        "c,/x.mp4,m,zero\n"
    )
    good, bad = read_manifest(man)
    assert [g["clip_id"] for g in good] == ["a"]
    reasons = " ".join(b["reason"] for b in bad)
    assert (
        "same folder clips/a as 'a' (row 2)" in reasons
        and "empty path" in reasons
        and "not an integer" in reasons
    )
    from geot2v.panel.run import run_panel

    s = run_panel(man, "smoke", out=tmp_path / "run")
    assert s["rejected_rows"] == 3 and s["not_ok"] == 1
    df = pd.read_parquet(tmp_path / "run" / "panel.parquet")
    assert df.loc[0, "failed_stage"] == "ingest" and "no such file" in df.loc[0, "reason"]


def test_ids_cannot_escape_the_run(tmp_path):
    from geot2v.io.atomic import safe_join
    from geot2v.panel.run import run_panel

    man = tmp_path / "m.csv"
    man.write_text("clip_id,path\n../../evil,/x.mp4\n/abs,/x.mp4\n.,/x.mp4\n")
    s = run_panel(man, "smoke", out=tmp_path / "run")
    assert s["rejected_rows"] == 3 and s["ran"] == 0
    assert not (tmp_path / "evil").exists() and not any((tmp_path / "run" / "clips").glob("*"))
    # the last line of defence, below the manifest's check
    with pytest.raises(InputError, match="escapes"):
        safe_join(tmp_path / "run", "../../evil")


def test_ids_naming_one_folder_are_rejected_naming_both_rows(tmp_path):
    """'d', 'd/', './d' (and 'a//b', 'a/./b') are one folder: the first keeps it, the others are
    rejected rows naming the first, and the kept id is the normalised one."""
    man = tmp_path / "m.csv"
    man.write_text("clip_id,path\nd/,/x.mp4\nd,/y.mp4\n./d,/z.mp4\na//b,/x.mp4\na/./b,/x.mp4\n")
    good, bad = read_manifest(man)
    assert [g["clip_id"] for g in good] == ["d", "a/b"]
    assert [b["row"] for b in bad] == [3, 4, 6]
    assert all("same folder" in b["reason"] for b in bad) and "'d/' (row 2)" in bad[0]["reason"]
    assert "'a//b' (row 5)" in bad[2]["reason"]


def test_ray_executor_on_one_machine(validated, tmp_path):
    """Ray tasks run the clips (from the validation run's stage caches: what is tested is the
    executor, the profile itself is the same as a local one's) and the table they give is the local
    run's."""
    pytest.importorskip("ray")
    from geot2v.panel.run import run_panel

    root, _ = validated
    man = tmp_path / "m.csv"
    _subset_manifest(root, man, n=2)
    s = run_panel(
        man, "smoke", out=tmp_path / "run", executor="ray", stages_from=root / "validate" / "clips"
    )
    assert s["ran"] == 2 and s["not_ok"] == 0
    a = (
        pd.read_parquet(tmp_path / "run" / "panel.parquet")
        .drop(columns=list(TIME_COLS))
        .set_index("clip_id")
    )
    b = (
        pd.read_parquet(root / "validate" / "panel.parquet")
        .drop(columns=list(TIME_COLS))
        .set_index("clip_id")
    )
    pd.testing.assert_frame_equal(a, b.loc[a.index, a.columns], check_dtype=False)


def test_manifest_from_shared_layout(shared_data, tmp_path):
    from geot2v.panel.manifest import manifest_from_layout

    rows = manifest_from_layout(shared_data / "generated", prompts_tsv=shared_data / "MANIFEST.tsv")
    assert len(rows) == 18 and {r["model"] for r in rows} >= {"cogvideox-2b", "open-sora-1.1"}
    cog = [r for r in rows if r["model"] == "cogvideox-2b"]
    assert all(r["prompt"] for r in cog)


def test_resume_redoes_a_clip_replaced_under_the_same_id(tmp_path):
    from geot2v.io.atomic import write_json
    from geot2v.io.video import input_sha256
    from geot2v.panel.run import _done
    from geot2v.stages import STAGE_VERSIONS

    src = tmp_path / "clip"
    write_png_folder(src, np.zeros((3, 8, 8, 3), np.uint8))
    cdir = tmp_path / "run" / "c"
    prof = profile_doc("c", input=InputInfo(source=str(src), sha256=input_sha256(src)))
    prof["provenance"] |= {"config_hash": "h", "stage_versions": STAGE_VERSIONS}
    write_json(cdir / "profile.json", prof)
    assert _done(cdir, "h", src) and not _done(cdir, "other", src)
    # a profile of other code is redone (its unchanged stages come back from their caches)
    older = {
        **prof,
        "provenance": {k: v for k, v in prof["provenance"].items() if k != "stage_versions"},
    }
    write_json(cdir / "profile.json", older)
    assert not _done(cdir, "h", src)
    write_json(cdir / "profile.json", prof)
    write_png_folder(src, np.full((3, 8, 8, 3), 7, np.uint8))  # new content, same id
    assert not _done(cdir, "h", src)


def test_unknown_until_stage_fails_before_any_clip(tmp_path):
    from geot2v.panel.run import run_panel

    man = tmp_path / "m.csv"
    man.write_text("clip_id,path\na,/nonexistent/a.mp4\n")
    with pytest.raises(SpecError, match="cannot stop after 'metrics'"):
        run_panel(man, RunSpec.build("smoke", until="metrics"), out=tmp_path / "run")
    assert not list((tmp_path / "run").glob("clips/**/profile.json"))


def test_bad_panel_options_fail_before_any_output(tmp_path):
    from geot2v.panel.run import run_panel

    man = tmp_path / "m.csv"
    man.write_text("clip_id,path\na,/x.mp4\n")
    with pytest.raises(SpecError, match="pack"):
        run_panel(man, "smoke", out=tmp_path / "run", pack=0)
    with pytest.raises(InputError, match="executor"):
        run_panel(man, "smoke", out=tmp_path / "run", executor="slurm")
    assert not (tmp_path / "run").exists()


def test_a_timed_out_worker_is_recorded_and_redone_on_resume(tmp_path):
    """A worker killed at its timeout (here mid-fit: the launcher has the profiling stack imported,
    so the clip is well under way after a second) leaves a `worker` failure marked retry; the next
    run tries the clip again."""
    from geot2v.io.atomic import read_json
    from geot2v.panel.run import run_panel

    man = tmp_path / "m.csv"
    man.write_text(f"clip_id,path,gt_path\nm/a,{FIX / 'frames'},{FIX / 'gt.npz'}\n")
    s = run_panel(man, "smoke", out=tmp_path / "run", timeout_s=1.0)
    st = read_json(tmp_path / "run" / "clips" / "m" / "a" / "profile.json")["status"]
    assert s["not_ok"] == 1 and st["failed_stage"] == "worker" and st["retry"]
    assert "timed out after 1.0 s" in st["reason"]
    s2 = run_panel(man, RunSpec.build("smoke", until="flow"), out=tmp_path / "run")
    st = read_json(tmp_path / "run" / "clips" / "m" / "a" / "profile.json")["status"]
    assert s2["ran"] == 1 and s2["skipped_done"] == 0 and st["stopped_after"] == "flow"


def test_a_limited_run_records_the_whole_manifest_and_a_later_run_resumes_it(tmp_path):
    """``--limit N`` profiles the first N rows only; the run (and collect) still hold every row, the
    rest as not run, and a run without the limit does the rest without redoing the first."""
    from geot2v.io.atomic import read_json
    from geot2v.panel.run import run_panel

    rows = []
    for i in range(3):
        write_png_folder(tmp_path / f"v{i}", np.full((4, 16, 16, 3), 40 * i, np.uint8))
        rows.append(f"m/c{i},{tmp_path / f'v{i}'},m")
    man = tmp_path / "m.csv"
    man.write_text("clip_id,path,model\n" + "\n".join(rows) + "\n")
    s = run_panel(man, RunSpec.build("smoke", until="ingest"), out=tmp_path / "run", limit=1)
    assert s["clips"] == 1 and s["ran"] == 1
    assert len(read_json(tmp_path / "run" / "manifest_rows.json")) == 3
    df = pd.read_parquet(tmp_path / "run" / "panel.parquet").set_index("clip_id")
    assert len(df) == 3 and (df.loc[["m/c1", "m/c2"], "failed_stage"] == "not_run").all()
    assert df.loc["m/c0", "failed_stage"] != "not_run" and not df["gated"].any()
    s2 = run_panel(man, RunSpec.build("smoke", until="ingest"), out=tmp_path / "run")
    # stopped clips are redone (resumed from their stage cache)
    assert s2["clips"] == 3 and s2["ran"] == 3


def _tagged(tag: str) -> list[int]:
    """PIDs of the processes whose environment carries ``tag`` (a run and every worker it
    started)."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/environ", "rb") as f:
                    if tag.encode() in f.read():
                        out.append(int(d))
            except OSError:
                pass
    return out


def test_sigterm_stops_the_workers_and_the_run_resumes_to_the_same_table(validated, tmp_path):
    """SIGTERM (what timeout, schedulers and systemctl send) mid-fit: the run stops its workers,
    records their clips for a retry and exits 143; no process of it is left; a resumed run gives the
    same table."""
    from geot2v.panel.run import run_panel, running_stage

    root, _ = validated
    man = tmp_path / "m.csv"
    keep = _subset_manifest(root, man, n=2)
    run = tmp_path / "run"
    tag = f"GEOT2V_TEST_TAG={os.getpid()}-{time.time_ns()}"
    env = dict(os.environ, GEOT2V_TEST_TAG=tag.split("=", 1)[1])
    cmd = [
        sys.executable,
        "-m",
        "geot2v.cli",
        "panel",
        "run",
        str(man),
        "--preset",
        "smoke",
        "--out",
        str(run),
        "--workers",
        "2",
    ]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.time()
    while time.time() - t0 < 300 and not any(
        (running_stage(d) or "").endswith(": fit") for d in run.glob("clips/*/*")
    ):
        time.sleep(0.2)
    assert proc.poll() is None, "the run ended before any fit started"
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=60)
    err = proc.stderr.read().decode()
    assert rc == 143 and "stopped by signal 15 (SIGTERM)" in err and "Traceback" not in err, err
    t1 = time.time()
    while _tagged(tag.split("=", 1)[1]) and time.time() - t1 < 10:
        time.sleep(0.2)
    assert not _tagged(tag.split("=", 1)[1])  # no orphaned worker
    records = [json.loads(f.read_text())["status"] for f in run.glob("clips/**/profile.json")]
    assert records and all(st["ok"] or st["retry"] for st in records)
    summary = run_panel(man, "smoke", out=run, workers=2)
    assert summary["not_ok"] == 0 and summary["clips"] == len(keep)
    resumed = (
        pd.read_parquet(run / "panel.parquet").drop(columns=list(TIME_COLS)).set_index("clip_id")
    )
    full = (
        pd.read_parquet(root / "validate" / "panel.parquet")
        .drop(columns=list(TIME_COLS))
        .set_index("clip_id")
    )
    pd.testing.assert_frame_equal(
        resumed, full.loc[resumed.index, resumed.columns], check_dtype=False
    )


def test_one_writer_per_run_folder(tmp_path, caplog):
    """A second run on a folder in use is refused naming the holder; once the holder is gone its
    lock is taken over (the operating system released it), and the taking says so."""
    from geot2v.io.lock import RunInUse, RunLock
    from geot2v.panel.run import run_panel

    run = tmp_path / "run"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\nfrom geot2v.io.lock import RunLock\n"
            f"with RunLock({str(run)!r}):\n    print('held', flush=True)\n    time.sleep(60)\n",
        ],
        stdout=subprocess.PIPE,
    )
    assert holder.stdout.readline().strip() == b"held"
    man = tmp_path / "m.csv"
    man.write_text(f"clip_id,path\na,{FIX / 'frames'}\n")
    with pytest.raises(RunInUse, match=f"in use by PID {holder.pid} on .* since "):
        run_panel(man, RunSpec.build("smoke", until="ingest"), out=run)
    assert (
        geot2v_main(
            ["panel", "run", str(man), "--preset", "smoke", "--until", "ingest", "--out", str(run)]
        )
        == 2
    )
    holder.kill()
    holder.wait()
    with caplog.at_level("WARNING", logger="geot2v.io.lock"):
        with RunLock(run), RunLock(run):  # re-entrant in one process
            pass
    assert f"took over the lock left by PID {holder.pid}" in caplog.text
    assert run_panel(man, RunSpec.build("smoke", until="ingest"), out=run)["clips"] == 1


def test_a_profile_with_non_finite_numbers_is_its_clip_row_and_an_infinite_table_is_refused(
    tmp_path,
):
    """NaN/Infinity literals (which the profile writer never writes: NaN is null) make that clip's
    row a failure naming the file, never a value aggregated; a panel table with an infinity is
    refused."""
    from geot2v.io.atomic import write_json
    from geot2v.panel.collect import collect
    from geot2v.report.build import read_panel

    run = tmp_path / "run"
    write_json(
        run / "manifest_rows.json", [{"clip_id": "a", "path": "x"}, {"clip_id": "b", "path": "y"}]
    )
    (run / "clips" / "a").mkdir(parents=True)
    (run / "clips" / "a" / "profile.json").write_text(
        '{"metrics": {"e_med": Infinity}, "status": {"ok": true}}'
    )
    collect(run)
    df = pd.read_parquet(run / "panel.parquet").set_index("clip_id")
    assert not df.loc["a", "ok"] and df.loc["a", "failed_stage"] == "collect"
    assert (
        "non-finite number Infinity" in df.loc["a", "reason"]
        and "profile.json" in df.loc["a", "reason"]
    )
    assert df.loc["b", "failed_stage"] == "not_run"
    df = df.reset_index().assign(
        model="m",
        preset="p",
        camera_backend="c",
        flow_backend="f",
        config_hash="h",
        e_med=[float("inf"), 0.1],
    )
    df.to_parquet(run / "panel.parquet")
    with pytest.raises(InputError, match="infinite values in column"):
        read_panel(run)


def test_progress_in_a_log_says_where_the_run_is_at_least_every_few_seconds(tmp_path):
    """Where stderr is not a terminal (a log, a batch job), the progress prints a line per finished
    clip and, while clips run, one at least every heartbeat naming their stages."""
    import io

    from geot2v.io.atomic import write_json
    from geot2v.panel.run import _Progress

    d = tmp_path / "clips" / "a"
    write_json(
        d / "profile.json",
        profile_doc(
            "a",
            status=Status(
                retry=True, failed_stage="fit", running="fit", reason="a reason in any words"
            ),
        ),
    )
    out = io.StringIO()
    bar = _Progress(2, 0, stream=out, clip_dirs=[d], heartbeat_s=0.5)
    time.sleep(2.2)
    bar.update({"clip_id": "a", "ok": True})
    bar.close()
    lines = out.getvalue().splitlines()
    assert lines[0] == "geot2v panel: 2 clips, 0 done before"
    beats = [ln for ln in lines if "running: a: fit" in ln]
    assert len(beats) >= 2 and beats[0].startswith("[0/2] 0 failed;")
    assert lines[-1].startswith("[1/2] a: ok (")
