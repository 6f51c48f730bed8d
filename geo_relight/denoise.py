"""Noise level and denoising of a dim photo, so relighting does not amplify its sensor noise.

Relighting multiplies the reflectance ``R = I / (S H)`` by the new shading.
In a dim photo ``R`` carries all of the sensor noise, so an added light that
brightens a region four times brightens its noise four times too; the
ground truth of the synthetic rooms has none. Neither the paper nor §3.2
treats noise (the energy's data term keeps it in ``R``), so this module is
an extension: :class:`geo_relight.relight.Relighter` renders with a denoised
reflectance by default (``denoise=``).

The noise is estimated and removed in the 8-bit sRGB encoding of the image,
where shot plus read noise is close to uniform across intensities (the
sRGB slope falls about as fast as the shot noise grows), so one NL-means
strength fits the whole image.

References
----------
Immerkær, J., 1996. Fast noise variance estimation. Computer Vision and
Image Understanding 64(2).
Tai, S.-C., Yang, S.-M., 2008. A fast method for image noise estimation
using Laplacian operator and adaptive edge detection. ISCCSP.
Buades, A., Coll, B., Morel, J.-M., 2005. A non-local algorithm for image
denoising. CVPR.
"""

from __future__ import annotations

import math

import numpy as np

from .io import linear_to_srgb, srgb_to_linear

__all__ = ["noise_sigma", "relative_noise", "denoise", "DEFAULT_STRENGTH", "DEFAULT_TEMPLATE", "DEFAULT_SECOND_PASS"]

#: NL-means ``h`` in units of the estimated noise sigma. Chosen on synthetic
#: room seed 0 (the tuning scene; real pipeline, 320x240, mean si-PSNR of the
#: benchmark's 10 add_light edits with cast shadows). With 7x7 patches and one
#: pass (run of 2026-12-13; 30.04 dB without denoising): 0.3: 30.63, 0.5: 31.44,
#: 0.6: 31.52, 0.7: 31.55, 0.8: 31.54, 1.0: 31.21, 1.4: 29.62, 2.0: 28.09 dB.
#: Stronger filtering flattens texture, and the relit image shows it. With the
#: 3x3 patches and the second pass of 2026-12-15 see :data:`DEFAULT_TEMPLATE`.
DEFAULT_STRENGTH = 0.7

#: NL-means patch (template) size in pixels. 3 since 2026-12-15 (7, OpenCV's default, before). Seed 0,
#: real pipeline, 320x240, the 10 add_light edits (si-PSNR dB / SSIM / log-luma gradient error), one
#: pass: 7x7 at 0.7: 31.52 / 0.937 / 0.0584; 5x5 at 0.7: 31.76 / 0.944 / 0.0519; 3x3 at 0.6 / 0.7 /
#: 0.8 / 0.9: 31.96 / 32.02 / 32.02 / 31.96 dB, gradient error 0.0484 / 0.0453 / 0.0438 / 0.0438.
#: Smaller patches find more similar neighbours in texture and in the dark, so they remove more
#: noise for the same blur (docs/notes/relight_holes_noise.md).
DEFAULT_TEMPLATE = 3

#: ``h`` of a second NL-means pass over the first one's output, as a fraction of the first's (0: one
#: pass). The second pass matches patches on an image with less noise, so it removes what the first
#: left without flattening more texture. Seed 0 as above (with the inpainted holes), 3x3 patches:
#: one pass at 0.8: 32.51 dB / 0.953 / 0.0418; 0.7 then 0.4: 32.46 / 0.953 / 0.0384; 0.6 then 0.6:
#: 32.43 / 0.953 / 0.0385; 0.5 then 0.5: 32.43 / 0.953 / 0.0408. At 640x480 (seed 0, true shading
#: ratio on the denoised input, 4 edits): one pass 0.7: 41.90 dB / 0.980 / 0.0311; 0.7 then 0.4:
#: 42.04 / 0.986 / 0.0194.
DEFAULT_SECOND_PASS = 0.6

#: Share of the pixels (by Sobel gradient magnitude) that the noise estimate keeps (Tai & Yang 2008).
_EDGE_PERCENTILE = 90.0

_LUMA = np.array([0.299, 0.587, 0.114])


def _encode(rgb: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """8-bit sRGB of ``rgb / white`` (clipped), ``white`` (the 99.9th percentile, at least tiny), ``rgb`` NaN-free."""
    raw = np.asarray(rgb, dtype=np.float32)
    img = np.nan_to_num(raw, nan=0.0, posinf=0.0, neginf=0.0)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"rgb must have shape (H, W, 3), got {img.shape}")
    if min(img.shape[:2]) < 3:
        raise ValueError(f"rgb must be at least 3x3 pixels, got {img.shape[1]}x{img.shape[0]}")
    white = max(float(np.percentile(img, 99.9)), 1e-12)
    q = np.round(linear_to_srgb(np.clip(img / white, 0.0, 1.0)) * 255.0).astype(np.uint8)
    return q, white, np.nan_to_num(raw, nan=0.0)


def _sigma_of_encoded(q: np.ndarray) -> float:
    import cv2

    g = q.astype(np.float64) @ _LUMA
    lap = np.abs(cv2.filter2D(g, -1, np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float64)))[1:-1, 1:-1]
    grad = np.hypot(cv2.Sobel(g, -1, 1, 0), cv2.Sobel(g, -1, 0, 1))[1:-1, 1:-1]
    keep = grad <= np.percentile(grad, _EDGE_PERCENTILE)
    return float(math.sqrt(math.pi / 2.0) * np.mean(lap[keep]) / 6.0) if keep.any() else 0.0


def noise_sigma(rgb: np.ndarray) -> float:
    """Noise standard deviation of an image's luma, in 8-bit sRGB levels (0-255).

    Immerkær's (1996) estimator, ``sqrt(pi / 2) / 6 * mean |I * N|`` with
    ``N`` the 3x3 difference of two Laplacians, over the pixels whose Sobel
    gradient is in the lowest 90 % (Tai & Yang 2008), so edges and texture
    are not counted as noise. The image is encoded as in :func:`denoise`
    (divided by its 99.9th percentile, sRGB, 8 bits).

    Parameters
    ----------
    rgb : (H, W, 3) float
        Linear RGB, any scale.

    Returns
    -------
    sigma : float
        Of the luma: independent channel noise ``s`` gives ``0.67 s``. On the
        synthetic rooms (dim 8-bit capture, seeds 0-3 at 640x480) 5.2-6.0
        against a true 5.2-5.7; at 320x240 (seed 4) 8.1 against 7.2, since
        fine texture passes for noise.
    """
    return _sigma_of_encoded(_encode(rgb)[0])


def relative_noise(rgb: np.ndarray) -> float:
    """Visible noise of an image: its :func:`noise_sigma` over its mean encoded luma (both in 8-bit levels).

    Invariant to the image's scale (both are measured in the encoding of
    :func:`noise_sigma`, relative to the 99.9th percentile). Issue 13's
    criterion: an edit must not raise it above the input's.

    Parameters
    ----------
    rgb : (H, W, 3) float
        Linear RGB, any scale.

    Returns
    -------
    ratio : float
        0 for a noise-free flat image; 0 too for an all-black one.
    """
    q = _encode(rgb)[0]
    mean = float((q.astype(np.float64) @ _LUMA).mean())
    return _sigma_of_encoded(q) / mean if mean > 0 else 0.0


def denoise(rgb: np.ndarray, *, strength: float = DEFAULT_STRENGTH, sigma: float | None = None,
            template: int = DEFAULT_TEMPLATE, second_pass: float = DEFAULT_SECOND_PASS) -> np.ndarray:
    """NL-means denoising of a linear image in its 8-bit sRGB encoding.

    OpenCV's ``fastNlMeansDenoisingColored`` (Buades et al. 2005;
    ``template`` x ``template`` patches, 21x21 search, luma and colour
    filtered with the same ``h``) with ``h = strength * sigma``, then once
    more over its own output with ``second_pass * h``. Only the denoiser's *change* is decoded
    and added to the input, so an input finer than 8 bits keeps its
    precision where nothing was removed.

    Parameters
    ----------
    rgb : (H, W, 3) float
        Linear RGB, any scale (encoded relative to its 99.9th percentile;
        brighter pixels are clipped in the encoding, so they change little).
    strength : float
        ``h`` in units of ``sigma`` (>= 0; 0 returns a copy).
    sigma : float, optional
        Noise of the encoded luma in 8-bit levels; default :func:`noise_sigma`.
    template : int
        Patch size in pixels, odd, >= 1 (:data:`DEFAULT_TEMPLATE`).
    second_pass : float
        ``h`` of the second pass as a fraction of the first's, >= 0; 0: one
        pass (:data:`DEFAULT_SECOND_PASS`).

    Returns
    -------
    denoised : (H, W, 3) float32
        Linear, same units as ``rgb``, >= 0. About 0.6 s at 640x480 (two passes).
    """
    import cv2

    if not (math.isfinite(strength) and strength >= 0):
        raise ValueError(f"strength must be a number >= 0, got {strength!r}")
    if sigma is not None and not (math.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"sigma must be a number >= 0 (8-bit levels), got {sigma!r}")
    if int(template) != template or template < 1 or template % 2 == 0:
        raise ValueError(f"template must be an odd patch size >= 1 in pixels, got {template!r}")
    if not (math.isfinite(second_pass) and second_pass >= 0):
        raise ValueError(f"second_pass must be a number >= 0 (a fraction of h; 0: one pass), got {second_pass!r}")
    q, white, img = _encode(rgb)
    h = float(strength) * (_sigma_of_encoded(q) if sigma is None else float(sigma))
    if h <= 0:
        return np.maximum(img, 0.0)
    d = cv2.fastNlMeansDenoisingColored(np.ascontiguousarray(q), None, h, h, int(template), 21)
    if second_pass > 0:
        h2 = float(second_pass) * h
        d = cv2.fastNlMeansDenoisingColored(d, None, h2, h2, int(template), 21)
    change = srgb_to_linear(d.astype(np.float32) / 255.0) - srgb_to_linear(q.astype(np.float32) / 255.0)
    return np.maximum(img + white * change, 0.0).astype(np.float32)
