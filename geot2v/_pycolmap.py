"""The one place pycolmap is imported.

pycolmap's and OpenCV's wheels both bundle zlib/libpng. When pycolmap is loaded first, OpenCV's
PNG writer later frees memory with the other library's allocator and the process aborts
("double free or corruption" in deflateEnd). Loading cv2 first avoids it, so every module
imports pycolmap through here.
"""

import cv2  # noqa: F401  (must be loaded before pycolmap)
import pycolmap  # noqa: E402

pycolmap.logging.minloglevel = 2  # COLMAP's own INFO log is noise inside a panel

__all__ = ["pycolmap"]
