"""``geot2v cameras CLIP --out DIR``: a clip's cameras only (any backend), as npz, JSON and COLMAP
text."""

from __future__ import annotations

import sys
from pathlib import Path

from geot2v.cli.common import positive
from geot2v.io.atomic import write_json, write_npz


def add(sub) -> None:
    """``geot2v cameras``: a clip's cameras only."""
    c = sub.add_parser("cameras", help="estimate cameras of a clip into DIR")
    c.add_argument("clip")
    c.add_argument("--backend", default="colmap", help="colmap | vggt | oracle")
    c.add_argument("--out", required=True)
    c.add_argument("--gt", default=None)
    c.add_argument("--size", type=positive(), default=256)
    c.add_argument("--weights-dir", default=None)
    c.set_defaults(fn=run)


def run(a) -> int:
    """Estimate the cameras of one clip with one backend; write them as npz, JSON and a COLMAP
    model."""
    from geot2v.camera import get_camera_backend  # startup
    from geot2v.clip import FairFormat  # startup
    from geot2v.io.colmap_model import write_colmap_text  # startup
    from geot2v.io.video import load_fair  # startup

    out = Path(a.out)
    clip = load_fair(a.clip, FairFormat(size=a.size))
    gt = None
    if a.gt:
        from geot2v.groundtruth import GroundTruth  # startup

        gt = GroundTruth.load(a.gt).to_fair(clip.meta["fair_format"])
    kw = {"weights_dir": a.weights_dir} if a.backend == "vggt" else {}
    cams = get_camera_backend(a.backend, **kw).estimate(clip.frames, out / "work", gt=gt)
    write_npz(out / "cameras.npz", K=cams.K, T=cams.T_w2c, points=cams.points, colors=cams.colors)
    write_npz(out / "frames.npz", frames=clip.frames)
    summary = cams.summary().to_dict()
    write_json(out / "cameras.json", summary | {"clip": str(a.clip), "sha256": clip.sha256})
    if cams.posed.any():
        write_colmap_text(cams, clip.hw, out / "colmap")
    ev = cams.evidence
    print(
        f"{a.clip}: {sum(cams.registered)}/{cams.n_frames} "
        f"registered, {sum(cams.posed)}/{cams.n_frames} posed, "
        f"confidence {ev.get('camera_confidence', float('nan')):.3f}"
        + (f", error: {cams.provenance['error']}" if cams.provenance.get("error") else "")
    )
    print(f"  wrote {out}/cameras.json, cameras.npz" + (", colmap/" if cams.posed.any() else ""))
    # a frame without a pose is no usable camera path: say so in the exit status too
    if not cams.ok:
        print(
            f"geot2v: error: {a.clip}: {int((~cams.posed).sum())} "
            f"of {cams.n_frames} frames have no pose",
            file=sys.stderr,
        )
        return 1
    return 0
