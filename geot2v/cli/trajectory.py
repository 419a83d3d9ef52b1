"""``geot2v trajectory DIR``: A5 trajectory descriptors and the A1-style figure of a folder's
cameras."""

from __future__ import annotations

from pathlib import Path

from geot2v.errors import InputError
from geot2v.io.atomic import read_json, write_json


def add(sub) -> None:
    """``geot2v trajectory DIR``."""
    t = sub.add_parser(
        "trajectory", help="A5 trajectory descriptors and the A1-style figure for DIR"
    )
    t.add_argument("dir")
    t.set_defaults(fn=run)


def run(a) -> int:
    """A5 descriptors and the trajectory figure of the cameras in a folder (``geot2v cameras``
    output or a COLMAP model)."""
    import numpy as np  # startup

    from geot2v.figures import trajectory_figure  # startup
    from geot2v.trajectory import trajectory_descriptors  # startup

    d = Path(a.dir)
    if (d / "cameras.npz").exists():
        try:
            z = np.load(d / "cameras.npz")
            K, T = z["K"], z["T"]
            frames = np.load(d / "frames.npz")["frames"] if (d / "frames.npz").exists() else None
        except Exception as e:  # zip, pickle and key errors alike: not what `geot2v cameras` wrote
            raise InputError(
                d / "cameras.npz", f"not a readable cameras file ({type(e).__name__}: {e})"
            ) from None
    elif (d / "cameras.txt").exists() or (d / "colmap").exists():
        from geot2v.io.colmap_model import read_colmap_model  # startup

        cams = read_colmap_model(d / "colmap" if (d / "colmap").exists() else d)
        K, T, frames = cams.K, cams.T_w2c, None
    else:
        raise InputError(d, "no cameras.npz or COLMAP model here (run 'geot2v cameras' first)")
    width = frames.shape[2] if frames is not None else int(round(2 * K[0, 0, 2]))
    traj = trajectory_descriptors(T, K, width)
    write_json(d / "trajectory.json", traj.as_dict())
    title = (
        read_json(d / "cameras.json").get("clip", "") if (d / "cameras.json").exists() else str(d)
    )
    trajectory_figure(d / "trajectory.png", traj, frames, title=Path(title).name)
    if traj.ok:
        print(
            f"turn {traj.turn_deg:.1f} deg, path/step {traj.path_per_step:.4f}, "
            f"jitter {traj.jitter:.3f}, "
            f"FOV range {traj.hfov_range_deg:.2f} deg"
        )
    else:
        print(f"failed camera diagnostic: {traj.reason}")
    print(f"  wrote {d}/trajectory.json, trajectory.png")
    return 0
