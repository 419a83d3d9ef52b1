"""Small image helpers for contact sheets and galleries (PNG or JPEG out, labels drawn with
OpenCV)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from geot2v.io.atomic import write_bytes


def label(img: np.ndarray, text: str, scale: float = 0.4) -> np.ndarray:
    """Return ``img`` with a text banner on top."""
    h, w = img.shape[:2]
    banner = np.full((16, w, 3), 255, np.uint8)
    cv2.putText(
        banner,
        text[: max(4, w // 6)],
        (2, 12),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    return np.concatenate([banner, img], 0)


def grid(rows: list[list[np.ndarray]], pad: int = 2) -> np.ndarray:
    """Tile equally sized RGB images row by row, white padding."""
    h = max(im.shape[0] for r in rows for im in r)
    w = max(im.shape[1] for r in rows for im in r)
    ncol = max(len(r) for r in rows)
    out = np.full((len(rows) * (h + pad) + pad, ncol * (w + pad) + pad, 3), 255, np.uint8)
    for i, r in enumerate(rows):
        for j, im in enumerate(r):
            y, x = pad + i * (h + pad), pad + j * (w + pad)
            out[y : y + im.shape[0], x : x + im.shape[1]] = im
    return out


def write_image(path, rgb: np.ndarray, jpeg_quality: int = 90) -> None:
    """An RGB image, PNG or JPEG by the path's suffix (JPEG for photographic sheets: ~10x
    smaller)."""
    ext = Path(path).suffix.lower()
    if ext not in (".png", ".jpg", ".jpeg"):
        raise ValueError(f"{path}: write_image writes .png or .jpg, not {ext!r}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if ext != ".png" else []
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(rgb[:, :, ::-1]), params)
    if not ok:
        raise RuntimeError(f"{path}: {ext} encoding failed")
    write_bytes(path, buf.tobytes())


def flow_to_rgb(flow: np.ndarray, max_mag: float) -> np.ndarray:
    """Colour-code flow (H,W,2): hue = direction, value = magnitude / max_mag (shared scale)."""
    mag, ang = cv2.cartToPolar(flow[..., 0].astype(np.float32), flow[..., 1].astype(np.float32))
    hsv = np.zeros(flow.shape[:2] + (3,), np.uint8)
    hsv[..., 0] = (ang * 90 / np.pi).astype(np.uint8)
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(mag / max(max_mag, 1e-6) * 255, 0, 255).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def stack(blocks: list[np.ndarray], pad: int = 6) -> np.ndarray:
    """RGB images one under another, left-aligned on a white background as wide as the widest."""
    w = max(b.shape[1] for b in blocks)
    out = np.full((sum(b.shape[0] for b in blocks) + pad * (len(blocks) - 1), w, 3), 255, np.uint8)
    y = 0
    for b in blocks:
        out[y : y + b.shape[0], : b.shape[1]] = b
        y += b.shape[0] + pad
    return out


def heat(err: np.ndarray, vmax: float) -> np.ndarray:
    """An error map as a heat-map RGB image on the scale [0, ``vmax``]."""
    e = np.clip(err / max(vmax, 1e-9), 0, 1)
    return cv2.applyColorMap((e * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)[:, :, ::-1].copy()
