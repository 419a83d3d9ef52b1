"""The one place pycolmap is imported.

pycolmap's and OpenCV's wheels both bundle zlib/libpng. When pycolmap is loaded first, OpenCV's
PNG writer later frees memory with the other library's allocator and the process aborts
("double free or corruption" in deflateEnd). Loading cv2 first avoids it, so every module
imports pycolmap through here.
"""

from pathlib import Path

import cv2  # noqa: F401  (must be loaded before pycolmap)
import pycolmap  # noqa: E402

pycolmap.logging.minloglevel = 2  # COLMAP's own INFO log is noise inside a panel


def log_into(folder) -> None:
    """Send COLMAP's log files (glog: one per level and process, in /tmp by default) into
    ``folder``."""
    Path(folder).mkdir(parents=True, exist_ok=True)
    for level in (pycolmap.logging.INFO, pycolmap.logging.WARNING, pycolmap.logging.ERROR):
        pycolmap.logging.set_log_destination(level, str(Path(folder) / "colmap."))


__all__ = ["pycolmap", "log_into"]
