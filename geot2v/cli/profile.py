"""``geot2v profile CLIP --out DIR``: one clip's profile, P(V, p), into DIR/profile.json."""

from __future__ import annotations

import sys
from pathlib import Path

from geot2v.cli.common import positive, preset_arguments, run_spec


def add(sub) -> None:
    """``geot2v profile``: one clip's profile."""
    p = sub.add_parser("profile", help="profile one clip into DIR/profile.json")
    p.add_argument("clip")
    preset_arguments(p, "offline")
    p.add_argument("--out", required=True)
    p.add_argument(
        "--gt", default=None, help="ground-truth npz (ControlBench) for the oracle backend"
    )
    p.add_argument(
        "--camera", default=None, help="the preset's camera backend (same as --set camera=X)"
    )
    p.add_argument(
        "--fps", type=positive(float), default=None, help="frame rate of a frame folder (default 8)"
    )
    p.add_argument("--prompt", default=None, help="prompt text, for prompt-family compliance")
    p.add_argument(
        "--heldout-every",
        type=positive(int, zero=True),
        default=None,
        help="withhold every k-th frame from fitting",
    )
    p.add_argument("--weights-dir", default=None)
    p.add_argument("--device", default=None)
    p.add_argument(
        "--until",
        default=None,
        help="stop after this stage; a rerun without it resumes from the cache",
    )
    p.set_defaults(fn=run)


def run(a) -> int:
    """Profile one clip; print its headline metrics and gate (exit 1 when a stage failed, 0 for a
    stop that ``--until`` asked for)."""
    from geot2v.profile import Profiler  # startup

    spec = run_spec(a, a.heldout_every and f"heldout_every={a.heldout_every}")

    # progress on stderr: the stage just finished, and the fit's iterations
    def say(stage, seconds):
        print(f"  {stage} done ({seconds:.1f} s)", file=sys.stderr, flush=True)

    tenths = [-1]

    def fit_progress(it, total, _row):  # called every 100 iterations: a line per tenth of the fit
        if it * 10 // total > tenths[0]:
            tenths[0] = it * 10 // total
            print(f"  fit: iteration {it}/{total}", file=sys.stderr, flush=True)

    prof = Profiler(spec, out=a.out, on_stage=say, progress=fit_progress).run(
        a.clip, gt_path=a.gt, fps=a.fps, prompt=a.prompt
    )
    m, s = prof.metrics, prof.status
    if s.stopped_after:  # a deliberate stop (--until) is no failure: say so, exit 0
        print(
            f"{a.clip}: stopped after {s.stopped_after} as "
            f"asked; run again without --until to finish"
        )
        print(f"  wrote {Path(a.out) / 'profile.json'}")
        return 0
    print(
        f"{a.clip}: {'ok' if s.ok else 'stopped at ' + str(s.failed_stage) + ': ' + str(s.reason)}"
    )
    keys = (
        "flow",
        "turn",
        "e_fit",
        "e_med",
        "cemr",
        "sf_gap",
        "e_deform",
        "psnr_med",
        "camera_confidence",
    )
    print(
        "  "
        + "  ".join(
            f"{k}={m[k]:.4g}" if isinstance(m.get(k), float) else f"{k}={m.get(k)}" for k in keys
        )
    )
    if prof.gate:
        print(f"  active={prof.gate.active} {'; '.join(prof.gate.reasons)}")
    print(f"  wrote {Path(a.out) / 'profile.json'}")
    return 0 if s.ok else 1
