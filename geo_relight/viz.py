"""Pictures for previews, the demo and benchmark reports (display only, never data)."""

from __future__ import annotations

import numpy as np

from .io import linear_to_srgb

__all__ = ["normals_to_rgb", "display", "contact_sheet"]


def normals_to_rgb(normals: np.ndarray) -> np.ndarray:
    """Display normals as ``(n + 1) / 2`` in [0, 1] (invalid pixels black); not sRGB-encoded."""
    n = np.asarray(normals, dtype=np.float32)
    valid = np.linalg.norm(n, axis=-1, keepdims=True) > 0
    return np.where(valid, (n + 1.0) * 0.5, 0.0).astype(np.float32)


def display(img: np.ndarray, *, percentile: float = 99.0) -> np.ndarray:
    """Scale a linear image so its ``percentile`` maps to 1, clipped to [0, 1]."""
    a = np.asarray(img, dtype=np.float32)
    finite = np.isfinite(a)
    hi = float(np.percentile(a[finite], percentile)) if finite.any() else 1.0
    return np.clip(np.where(finite, a, 0) / (hi if hi > 0 else 1.0), 0.0, 1.0)


def _to_u8(tile: np.ndarray, linear: bool) -> np.ndarray:
    a = np.asarray(tile, dtype=np.float32)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    a = linear_to_srgb(a) if linear else np.clip(a, 0, 1)
    return np.round(a * 255).astype(np.uint8)


def contact_sheet(tiles, *, cols: int = 4, tile_width: int = 320) -> np.ndarray:
    """Grid of labelled tiles.

    Parameters
    ----------
    tiles : list of (label, image, linear)
        ``image`` (H, W) or (H, W, 3) float in [0, 1]; ``linear`` True means it
        is sRGB-encoded for display, False that it already is display-ready.
    cols : int
    tile_width : int
        Each tile is resized to this width (aspect kept).

    Returns
    -------
    sheet : (H, W, 3) uint8 RGB
    """
    import cv2

    if not tiles:
        raise ValueError("contact_sheet needs at least one tile")
    cells = []
    for label, img, linear in tiles:
        u8 = _to_u8(img, linear)
        h = max(1, round(u8.shape[0] * tile_width / u8.shape[1]))
        u8 = cv2.resize(u8, (tile_width, h), interpolation=cv2.INTER_AREA)
        bar = np.full((22, tile_width, 3), 255, np.uint8)
        cv2.putText(bar, str(label)[:48], (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        cells.append(np.concatenate([bar, u8], 0))
    hmax = max(c.shape[0] for c in cells)
    cells = [np.pad(c, ((0, hmax - c.shape[0]), (0, 0), (0, 0)), constant_values=255) for c in cells]
    while len(cells) % cols:
        cells.append(np.full_like(cells[0], 255))
    rows = [np.concatenate(cells[i : i + cols], 1) for i in range(0, len(cells), cols)]
    return np.concatenate(rows, 0)
