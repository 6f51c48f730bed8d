"""Plotter set-up shared by the apps: off-screen EGL, a fast theme, textured image quads, screenshots."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["plotter", "image_quad", "set_image", "fit_image_camera", "write_screenshot", "has_display"]


def has_display() -> bool:
    """Whether an X or Wayland display is available for an interactive window."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def plotter(*, off_screen: bool | None, window_size, **kwargs):
    """A ``pyvista.Plotter`` that renders off-screen through EGL when there is no display.

    Without a display, VTK would first try X (and print a warning) before it
    falls back to EGL; ``VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow`` makes
    it use EGL directly (Mesa's llvmpipe on a machine without a GPU). Multi-
    sample anti-aliasing is off: pyvista's default of 8 samples costs 8x the
    fill rate of a software renderer.
    """
    if off_screen is None:
        off_screen = os.environ.get("PYVISTA_OFF_SCREEN", "").lower() == "true" or not has_display()
    if off_screen and not has_display():
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import pyvista as pv

    theme = pv.themes.DocumentTheme()
    theme.anti_aliasing = None
    theme.multi_samples = 1
    theme.background = "black"
    theme.font.color = "white"
    p = pv.Plotter(off_screen=bool(off_screen), window_size=list(window_size), theme=theme, **kwargs)
    return p


def image_quad(width: int, height: int, z: float = 0.0):
    """A (width x height) quad in the plane z, pixel (u, v) at x = u, y = v, with texture coordinates.

    Seen by :func:`fit_image_camera` (looking along +z, up = -y) it shows a
    texture made by :func:`set_image` upright, row 0 at the top.
    """
    import pyvista as pv

    pts = np.array([[0, 0, z], [width, 0, z], [width, height, z], [0, height, z]], dtype=np.float32)
    quad = pv.PolyData(pts, faces=np.array([4, 0, 1, 2, 3]))
    # pv.Texture stores numpy row 0 at t = 1 (VTK images start at the bottom)
    quad.active_texture_coordinates = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], dtype=np.float32)
    return quad


def new_texture(rgb8: np.ndarray):
    """A ``pyvista.Texture`` of an (H, W, 3) uint8 image, nearest-neighbour (pixels stay pixels)."""
    import pyvista as pv

    tex = pv.Texture(np.ascontiguousarray(rgb8))
    tex.interpolate = False
    return tex


def set_image(texture, rgb8: np.ndarray) -> None:
    """Replace a texture's pixels in place (same size): one upload on the next render, no new actor."""
    img = texture.to_image()
    arr = img.point_data.active_scalars
    h, w = rgb8.shape[:2]
    arr[:] = rgb8[::-1].reshape(h * w, -1)  # VTK image rows start at the bottom
    arr.VTKObject.Modified()
    img.Modified()
    texture.Modified()


def fit_image_camera(renderer, width: float, height: float, *, x0: float = 0.0, y0: float = 0.0,
                     pad: float = 1.0, align: str = "center") -> None:
    """Parallel camera looking along +z with up = -y, framing the rectangle [x0, x0+width] x [y0, y0+height]."""
    vx0, vy0, vx1, vy1 = renderer.GetViewport()
    win = renderer.GetRenderWindow().GetSize() if renderer.GetRenderWindow() else (1, 1)
    aspect = max((vx1 - vx0) * win[0], 1.0) / max((vy1 - vy0) * win[1], 1.0)
    half_h = max(height / 2.0, width / 2.0 / aspect) * pad
    cx = x0 + width / 2.0
    if align == "left":  # the rectangle at the viewport's left edge
        cx = x0 + half_h * aspect - (pad - 1.0) * width / 2.0
    cy = y0 + height / 2.0
    cam = renderer.GetActiveCamera()
    cam.ParallelProjectionOn()
    cam.SetFocalPoint(cx, cy, 0.0)
    cam.SetPosition(cx, cy, -10.0 * max(width, height))
    cam.SetViewUp(0.0, -1.0, 0.0)
    cam.SetParallelScale(half_h)
    renderer.ResetCameraClippingRange()


def write_screenshot(plotter, path, *, overwrite: bool = False) -> np.ndarray:
    """Render the window and write it as a PNG atomically (:func:`geo_relight.outputs.atomic_file`).

    Returns the (H, W, 3) uint8 RGB picture.
    """
    import cv2

    from geo_relight.outputs import atomic_file

    out = Path(path)
    if out.suffix.lower() != ".png":
        raise ValueError(f"screenshot must be a .png file, got {out.name!r}")
    img = np.asarray(plotter.screenshot(return_img=True))[..., :3]

    def write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(img[..., ::-1])):
            raise ValueError(f"could not write {out}")

    atomic_file(out, write, overwrite=overwrite)
    return img
