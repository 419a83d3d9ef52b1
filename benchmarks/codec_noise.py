"""The encoder's noise floor under CEMR: apparent flow between the frames of frozen clips.

A frozen control repeats one source frame 49 times; ``controlbench build`` encodes it as H.264 (crf
12), and the profile reads it back at the preset's size. Whatever flow Farneback then measures
between two frames is codec noise, not motion, and CEMR's still floor
(``geot2v.metrics.flow.CEMR_STILL_PX``) must lie above it or a frozen clip's pair reads as "motion
the static render fails to explain". This script builds such clips from evenly spaced frames of
every continuous source of one split, measures the flow of every adjacent pair exactly as the
profile does (fair format at ``--size``, px/frame at 256^2), and prints and writes the distribution.
The floor is chosen on the calibration split:

    python benchmarks/codec_noise.py --split calibration --json benchmarks/codec_noise.json
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np


def frozen_pair_flows(frame: np.ndarray, size: int, crf: int) -> list[float]:
    """The per-pair flow (px/frame at 256^2) of a 49-frame frozen clip of ``frame`` after the
    suite's encode and the profile's fair format at ``size``."""
    from geot2v.clip import FairFormat, spatial_fair
    from geot2v.flow import get_flow_backend
    from geot2v.io.video import load_fair, write_mp4
    from geot2v.metrics.flow import flow_in_reference_units, mean_flow_magnitude

    fb = get_flow_backend("farneback")
    with tempfile.TemporaryDirectory() as d:
        write_mp4(f"{d}/frozen.mp4", np.stack([spatial_fair(frame, 256)] * 49), 8.0, crf=crf)
        c = load_fair(f"{d}/frozen.mp4", FairFormat(size=size))
    mags = [mean_flow_magnitude(fb(c.frames[k], c.frames[k + 1])) for k in range(len(c.frames) - 1)]
    return flow_in_reference_units(mags, size)[1]


def main(argv=None) -> int:
    from controlbench.suite import _load_source, load_spec, real_sources, survey
    from geot2v.metrics.flow import CEMR_STILL_PX

    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--split", default="calibration", choices=("calibration", "validation"))
    ap.add_argument(
        "--spec", default="estimated-cpu", help="the spec whose real root and split rule are used"
    )
    ap.add_argument(
        "--frames", type=int, default=6, help="frozen clips per source (evenly spaced frames)"
    )
    ap.add_argument(
        "--size", type=int, default=64, help="the preset's fair-format size (smoke: 64)"
    )
    ap.add_argument("--crf", type=int, default=12, help="the suite's encoder quality")
    ap.add_argument("--json", default="")
    a = ap.parse_args(argv)
    spec = load_spec(a.spec)
    _, sources = real_sources(spec, None)
    rows = []
    for r in survey(spec, sources, 49):
        if r["split"] != a.split or r["kind"].kind != "continuous":
            continue
        src = r["source"]
        clip, _ = _load_source(src.path, src.poses, src.order)
        for i in np.linspace(0, clip.n_frames - 1, a.frames).astype(int):
            m = frozen_pair_flows(clip.frames[i], a.size, a.crf)
            rows.append(
                {
                    "source": src.name,
                    "frame": int(i),
                    "mean": float(np.mean(m)),
                    "max": float(np.max(m)),
                }
            )
            print(
                f"{src.name:28s} frame {i:4d}  pair flow mean "
                f"{np.mean(m):.3f}  max {np.max(m):.3f} px/frame"
            )
    if not rows:
        print(f"no continuous source in the {a.split} split")
        return 1
    mx = np.array([r["max"] for r in rows])
    summary = {
        "split": a.split,
        "n_clips": len(rows),
        "size": a.size,
        "crf": a.crf,
        "pair_max_median": float(np.median(mx)),
        "pair_max_p90": float(np.percentile(mx, 90)),
        "pair_max": float(mx.max()),
        "floor": CEMR_STILL_PX,
        "clips_over_floor": int((mx > CEMR_STILL_PX).sum()),
    }
    print(
        f"\n{len(rows)} frozen clips ({a.split}): largest "
        f"pair flow median {summary['pair_max_median']:.3f}, "
        f"90% {summary['pair_max_p90']:.3f}, max {summary['pair_max']:.3f} "
        f"px/frame; CEMR's still floor "
        f"{CEMR_STILL_PX} ({summary['clips_over_floor']} clip(s) above it)"
    )
    if a.json:
        from geot2v.io.atomic import write_json

        write_json(a.json, {"summary": summary, "clips": rows, "date": time.strftime("%Y-%m-%d")})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
