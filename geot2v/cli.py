"""``geot2v``: profile clips, estimate cameras, describe trajectories, run panels, write reports.

Subcommands mirror the pipeline stages; heavy modules are imported only by the command that
needs them, so ``--help`` stays instant.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path


def positive(kind=int, zero: bool = False):
    """An argparse type: a number of ``kind`` above 0 (at least 0 with ``zero``), else a one-line usage error.

    >>> positive()("3"), positive(float)("0.5")
    (3, 0.5)
    """
    def conv(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, got {text!r}")
        if not (v >= 0 if zero else v > 0) or v != v:
            raise argparse.ArgumentTypeError(f"must be {'>= 0' if zero else '> 0'}, got {text!r}")
        return v
    conv.__name__ = kind.__name__
    return conv


def preset_arguments(p, default: str) -> None:
    """``--preset NAME`` and repeatable ``--set FIELD=VALUE`` (one preset name results: presets.preset_spec)."""
    p.add_argument("--preset", default=default, help="paper | offline | smoke")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="settings",
                   help="change one preset setting, recorded in the preset's name and config hash (repeatable): "
                        "e.g. --set train.tf32=true (TF32 deformation MLP), --set train.densify_grad_threshold=2e-4")


def preset_name(a, *extra) -> str:
    """The canonical preset name of ``--preset`` with ``--set`` settings and ``extra`` ones."""
    from geot2v.presets import preset_spec

    return preset_spec(a.preset, list(a.settings) + [x for x in extra if x])


def run_spec(a, *extra):
    """The one :class:`~geot2v.runspec.RunSpec` of a command: ``--preset`` with ``--set`` and ``extra``
    settings, ``--camera X`` as the setting ``camera=X``, and the weights folder, device and ``--until``
    where the command has them."""
    from geot2v.runspec import RunSpec

    camera = getattr(a, "camera", None)
    return RunSpec.build(preset_name(a, *extra, camera and f"camera={camera}"),
                         weights_dir=getattr(a, "weights_dir", None), device=getattr(a, "device", None),
                         until=getattr(a, "until", None))


def _profile(a) -> int:
    from geot2v.profile import Profiler

    spec = run_spec(a, a.heldout_every and f"heldout_every={a.heldout_every}")
    def say(stage, seconds):  # progress on stderr: the stage just finished, and the fit's iterations
        print(f"  {stage} done ({seconds:.1f} s)", file=sys.stderr, flush=True)

    tenths = [-1]

    def fit_progress(it, total, _row):  # called every 100 iterations: a line per tenth of the fit
        if it * 10 // total > tenths[0]:
            tenths[0] = it * 10 // total
            print(f"  fit: iteration {it}/{total}", file=sys.stderr, flush=True)

    prof = Profiler(spec, out=a.out, on_stage=say, progress=fit_progress).run(a.clip, gt_path=a.gt, fps=a.fps,
                                                                             prompt=a.prompt)
    m, s = prof.metrics, prof.status
    print(f"{a.clip}: {'ok' if s.ok else 'stopped at ' + str(s.failed_stage) + ': ' + str(s.reason)}")
    keys = ("flow", "turn", "e_fit", "e_med", "cemr", "sf_gap", "e_deform", "psnr_med", "camera_confidence")
    print("  " + "  ".join(f"{k}={m[k]:.4g}" if isinstance(m.get(k), float) else f"{k}={m.get(k)}" for k in keys))
    if prof.gate:
        print(f"  active={prof.gate['active']} {'; '.join(prof.gate['reasons'])}")
    print(f"  wrote {Path(a.out) / 'profile.json'}")
    return 0 if s.ok else 1


def _cameras(a) -> int:
    from geot2v.camera import get_camera_backend
    from geot2v.clip import FairFormat
    from geot2v.io.atomic import write_json, write_npz
    from geot2v.io.colmap_model import write_colmap_text
    from geot2v.io.video import load_fair

    out = Path(a.out)
    clip = load_fair(a.clip, FairFormat(size=a.size))
    gt = None
    if a.gt:
        from geot2v.groundtruth import GroundTruth

        gt = GroundTruth.load(a.gt).to_fair(clip.meta["fair_format"])
    kw = {"weights_dir": a.weights_dir} if a.backend == "vggt" else {}
    cams = get_camera_backend(a.backend, **kw).estimate(clip.frames, out / "work", gt=gt)
    write_npz(out / "cameras.npz", K=cams.K, T=cams.T_w2c, points=cams.points, colors=cams.colors)
    write_npz(out / "frames.npz", frames=clip.frames)
    write_json(out / "cameras.json", cams.summary() | {"clip": str(a.clip), "sha256": clip.sha256})
    if cams.posed.any():
        write_colmap_text(cams, clip.hw, out / "colmap")
    ev = cams.evidence
    print(f"{a.clip}: {sum(cams.registered)}/{cams.n_frames} registered, {sum(cams.posed)}/{cams.n_frames} posed, "
          f"confidence {ev.get('camera_confidence', float('nan')):.3f}"
          + (f", error: {cams.provenance['error']}" if cams.provenance.get("error") else ""))
    print(f"  wrote {out}/cameras.json, cameras.npz" + (", colmap/" if cams.posed.any() else ""))
    if not cams.ok:  # a frame without a pose is no usable camera path: say so in the exit status too
        print(f"geot2v: error: {a.clip}: {int((~cams.posed).sum())} of {cams.n_frames} frames have no pose",
              file=sys.stderr)
        return 1
    return 0


def _trajectory(a) -> int:
    import numpy as np

    from geot2v.figures import trajectory_figure
    from geot2v.io.atomic import read_json, write_json
    from geot2v.trajectory import trajectory_descriptors

    d = Path(a.dir)
    if (d / "cameras.npz").exists():
        try:
            z = np.load(d / "cameras.npz")
            K, T = z["K"], z["T"]
            frames = np.load(d / "frames.npz")["frames"] if (d / "frames.npz").exists() else None
        except Exception as e:  # zip, pickle and key errors alike: not what `geot2v cameras` wrote
            from geot2v.errors import InputError

            raise InputError(d / "cameras.npz", f"not a readable cameras file ({type(e).__name__}: {e})") from None
    elif (d / "cameras.txt").exists() or (d / "colmap").exists():
        from geot2v.io.colmap_model import read_colmap_model

        cams = read_colmap_model(d / "colmap" if (d / "colmap").exists() else d)
        K, T, frames = cams.K, cams.T_w2c, None
    else:
        from geot2v.errors import InputError

        raise InputError(d, "no cameras.npz or COLMAP model here (run 'geot2v cameras' first)")
    width = frames.shape[2] if frames is not None else int(round(2 * K[0, 0, 2]))
    traj = trajectory_descriptors(T, K, width)
    write_json(d / "trajectory.json", traj.as_dict())
    title = read_json(d / "cameras.json").get("clip", "") if (d / "cameras.json").exists() else str(d)
    trajectory_figure(d / "trajectory.png", traj.as_dict(), frames, title=Path(title).name)
    if traj.ok:
        print(f"turn {traj.turn_deg:.1f} deg, path/step {traj.path_per_step:.4f}, jitter {traj.jitter:.3f}, "
              f"FOV range {traj.hfov_range_deg:.2f} deg")
    else:
        print(f"failed camera diagnostic: {traj.reason}")
    print(f"  wrote {d}/trajectory.json, trajectory.png")
    return 0


def _schema(a) -> int:
    """Print the profile.json JSON Schema, or check profile files against it (exit 1 on a violation)."""
    import json

    from geot2v.io.atomic import read_json
    from geot2v.schema import PROFILE_SCHEMA, validate

    if not a.files:
        print(json.dumps(PROFILE_SCHEMA, indent=2))
        return 0
    bad = 0
    for f in a.files:
        errors = validate(read_json(Path(f)))
        bad += bool(errors)
        print(f"{f}: " + ("valid" if not errors else f"{len(errors)} violation(s)"))
        for e in errors[:20]:
            print("  " + e)
    return 1 if bad else 0


def _weights(a) -> int:
    from geot2v.weights import weights_status

    for w in weights_status(a.weights_dir):
        print(f"{'present' if w['present'] else 'missing':8s} {w['key']:11s} {w['name']}")
        print("         " + (w["path"] + "  sha256 " + w["sha256"][:16] if w["present"] else w["error"]))
    return 0


def _panel_manifest(a) -> int:
    from geot2v.panel.manifest import manifest_from_layout, write_manifest

    rows = manifest_from_layout(a.root, prompts_tsv=a.prompts, suite=a.suite)
    write_manifest(rows, a.out)
    print(f"wrote {len(rows)} clips to {a.out}")
    return 0


def _panel_run(a) -> int:
    from geot2v.panel.run import run_panel

    summary = run_panel(a.manifest, run_spec(a), out=a.out, executor=a.executor, workers=a.workers,
                        address=a.address, gpus_per_clip=a.gpus_per_clip, limit=a.limit, pack=a.pack,
                        retry_failed=a.retry_failed)
    for r in summary.get("rejected", []):
        print(f"rejected manifest row {r['row']} ({r.get('clip_id') or '-'}): {r['reason']}", file=sys.stderr)
    ok = summary["ran"] - summary["not_ok"]
    usable = ok + summary["skipped_done_ok"] + summary["stopped"]  # a clip stopped by --until is on its way
    print(f"panel: {usable} ok ({summary['skipped_done_ok']} done before), "
          f"{summary['not_ok'] + summary['skipped_done'] - summary['skipped_done_ok']} not ok, "
          f"{summary['rejected_rows']} rejected rows of {summary['clips'] + summary['rejected_rows']}")
    print(json.dumps({k: v for k, v in summary.items() if k != "rejected"}))
    # non-zero when a worker died, or when nothing usable came out (every row rejected, every clip failed)
    return 0 if summary["failed_to_run"] == 0 and usable > 0 else 1


def _panel_collect(a) -> int:
    from geot2v.panel.collect import collect

    p, n = collect(a.run)
    print(f"wrote {p} ({n} rows)")
    return 0


def _report(a) -> int:
    from geot2v.report.build import build_report

    p = build_report(a.run, a.out, validation=a.validation, unvalidated=a.unvalidated)
    print(f"wrote {p}")
    return 0


def dispatch(ap: argparse.ArgumentParser, argv) -> int:
    """Parse ``argv`` and run the chosen sub-command (``fn`` of its parser): logging as ``-v`` says,
    and a :class:`GeoT2VError` (or the file system's refusal, an ``OSError`` naming its path) as one
    ``PROG: error: ...`` line on stderr and exit status 2. Both command lines end here."""
    from geot2v.errors import GeoT2VError

    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if a.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return a.fn(a)
    except GeoT2VError as e:
        print(f"{ap.prog}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the file system refused (an output folder that is a file, no space, no permission)
        where = e.filename or "?"
        print(f"{ap.prog}: error: {where}: {e.strerror or type(e).__name__}", file=sys.stderr)
        return 2


def _add_profile(sub) -> None:
    """``geot2v profile``: one clip's profile."""
    p = sub.add_parser("profile", help="profile one clip into DIR/profile.json")
    p.add_argument("clip")
    preset_arguments(p, "offline")
    p.add_argument("--out", required=True)
    p.add_argument("--gt", default=None, help="ground-truth npz (ControlBench) for the oracle backend")
    p.add_argument("--camera", default=None, help="the preset's camera backend (same as --set camera=X)")
    p.add_argument("--fps", type=positive(float), default=None, help="frame rate of a frame folder (default 8)")
    p.add_argument("--prompt", default=None, help="prompt text, for prompt-family compliance")
    p.add_argument("--heldout-every", type=positive(int, zero=True), default=None, help="withhold every k-th frame from fitting")
    p.add_argument("--weights-dir", default=None)
    p.add_argument("--device", default=None)
    p.add_argument("--until", default=None, help="stop after this stage; a rerun without it resumes from the cache")
    p.set_defaults(fn=_profile)


def _add_cameras(sub) -> None:
    """``geot2v cameras``: a clip's cameras only."""
    c = sub.add_parser("cameras", help="estimate cameras of a clip into DIR")
    c.add_argument("clip")
    c.add_argument("--backend", default="colmap", help="colmap | vggt | oracle")
    c.add_argument("--out", required=True)
    c.add_argument("--gt", default=None)
    c.add_argument("--size", type=positive(), default=256)
    c.add_argument("--weights-dir", default=None)
    c.set_defaults(fn=_cameras)


def _add_small(sub) -> None:
    """``geot2v trajectory``, ``weights`` and ``schema``."""
    t = sub.add_parser("trajectory", help="A5 trajectory descriptors and the A1-style figure for DIR")
    t.add_argument("dir")
    t.set_defaults(fn=_trajectory)

    w = sub.add_parser("weights", help="list which pretrained weights are present")
    w.add_argument("--weights-dir", default=None)
    w.set_defaults(fn=_weights)

    sc = sub.add_parser("schema", help="print the profile.json JSON Schema, or check profile files against it")
    sc.add_argument("files", nargs="*")
    sc.set_defaults(fn=_schema)


def _add_panel(sub) -> None:
    """``geot2v panel manifest | run | collect``."""
    pn = sub.add_parser("panel", help="panels: manifest, run, collect")
    ps = pn.add_subparsers(dest="panel_cmd", required=True)
    m = ps.add_parser("manifest", help="build a panel manifest from MODEL/PROMPTID_SEED.mp4 folders")
    m.add_argument("root", nargs="?", default=None)
    m.add_argument("--prompts", default=None, help="TSV with path and prompt columns (e.g. shared MANIFEST.tsv)")
    m.add_argument("--suite", default=None, help="also include a built ControlBench suite")
    m.add_argument("--out", required=True)
    m.set_defaults(fn=_panel_manifest)
    r = ps.add_parser("run", help="profile every clip of a manifest into RUN/clips/<id>/ (resumable)")
    r.add_argument("manifest")
    preset_arguments(r, "offline")
    r.add_argument("--out", required=True)
    r.add_argument("--executor", default="local", choices=["local", "ray"])
    r.add_argument("--workers", type=positive(), default=1)
    r.add_argument("--address", default=None, help="Ray cluster address (default: start one locally)")
    r.add_argument("--pack", type=positive(), default=1, help="clips per process (or Ray task) whose fits train together "
                   "in one batched loop (one config, one frame size); on a GPU this is how several clips share it")
    r.add_argument("--gpus-per-clip", type=positive(float), default=1.0, help="GPUs each process / Ray task requests "
                   "(fractional: several packs share a GPU)")
    r.add_argument("--camera", default=None, help="the preset's camera backend (same as --set camera=X)")
    r.add_argument("--limit", type=positive(), default=None,
                   help="profile only the manifest's first N rows this time (the run still records all of them)")
    r.add_argument("--until", default=None, help="stop every clip after this stage (e.g. cameras on a CPU machine; "
                   "a later run without it resumes from the stage cache)")
    r.add_argument("--retry-failed", action="store_true",
                   help="profile failed clips again (a failed clip whose input bytes changed is redone anyway)")
    r.add_argument("--weights-dir", default=None)
    r.set_defaults(fn=_panel_run)
    co = ps.add_parser("collect", help="compile RUN/clips/*/profile.json into RUN/panel.parquet")
    co.add_argument("run")
    co.set_defaults(fn=_panel_collect)


def _add_report(sub) -> None:
    """``geot2v report``: tables and figures of a collected panel."""
    rp = sub.add_parser("report", help="tables and figures from a collected panel")
    rp.add_argument("run")
    rp.add_argument("--out", required=True)
    rp.add_argument("--validation", default=None, help="validation.json that must vouch for the preset")
    rp.add_argument("--unvalidated", action="store_true",
                    help="write the report without a passing validation; every page, table and CSV says so")
    rp.set_defaults(fn=_report)


def main(argv=None) -> int:
    """``geot2v``'s entry point: parse ``argv`` and run the command (exit status: 0 ok, 1 nothing usable,
    2 a bad input named on one line)."""
    ap = argparse.ArgumentParser(prog="geot2v", description=__doc__)
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="cmd", required=True)
    for add in (_add_profile, _add_cameras, _add_small, _add_panel, _add_report):
        add(sub)
    return dispatch(ap, argv)


if __name__ == "__main__":
    sys.exit(main())
