"""OpenCV flow backends: Farneback (the offline preset's) and DIS (fast)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)


class _OpenCVFlow:
    """What both OpenCV backends report about themselves: OpenCV's version and their parameters."""

    @property
    def version(self) -> str:
        return f"opencv-{cv2.__version__}"

    def config(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Farneback(_OpenCVFlow):
    """Farneback (2003) dense flow; parameters are cv2.calcOpticalFlowFarneback's."""

    pyr_scale: float = 0.5
    levels: int = 4
    winsize: int = 15
    iterations: int = 3
    poly_n: int = 5
    poly_sigma: float = 1.2
    name: str = "farneback"

    def __call__(self, img0, img1):
        f = cv2.calcOpticalFlowFarneback(
            _gray(img0),
            _gray(img1),
            None,
            self.pyr_scale,
            self.levels,
            self.winsize,
            self.iterations,
            self.poly_n,
            self.poly_sigma,
            0,
        )
        return f.astype(np.float32)


@dataclass(frozen=True)
class DIS(_OpenCVFlow):
    """Dense Inverse Search (Kroeger et al. 2016), OpenCV preset ``medium`` by default."""

    preset: str = "medium"
    name: str = "dis"

    def __call__(self, img0, img1):
        p = {
            "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
            "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
            "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
        }[self.preset]
        dis = cv2.DISOpticalFlow_create(p)
        return dis.calc(_gray(img0), _gray(img1), None).astype(np.float32)
