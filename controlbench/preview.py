"""Contact sheets of a built suite: one PNG per family, clips as rows, frames across time."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

from controlbench.suite import read_manifest
from geot2v.io.images import grid, label, write_image
from geot2v.io.video import read_clip


def preview_suite(
    suite_dir: str | Path,
    out_dir: str | Path | None = None,
    per_family: int = 4,
    n_time: int = 7,
    tile: int = 128,
) -> list[Path]:
    """Contact sheets of a built suite's clips under ``suite/preview/``."""
    suite_dir = Path(suite_dir)
    out_dir = Path(out_dir) if out_dir else suite_dir / "preview"
    fams = defaultdict(list)
    for row in read_manifest(suite_dir):
        fams[row["family"]].append(row)
    written = []
    for fam, rows in sorted(fams.items()):
        sheet_rows = []
        for row in rows[:per_family]:
            clip = read_clip(suite_dir / row["video_path"])
            idx = np.round(np.linspace(0, clip.n_frames - 1, n_time)).astype(int)
            tiles = [
                label(
                    cv2.resize(clip.frames[i], (tile, tile), interpolation=cv2.INTER_AREA), f"t={i}"
                )
                for i in idx
            ]
            name = label(np.full((tile, tile, 3), 240, np.uint8), row["clip_id"][:40])
            sheet_rows.append([name] + tiles)
        p = out_dir / f"{fam}.png"
        write_image(p, grid(sheet_rows))
        written.append(p)
    return written
