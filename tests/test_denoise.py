"""Noise estimation and NL-means denoising (geo_relight.denoise), and their use in relighting and LIME."""

import numpy as np
import pytest

from geo_relight import baselines, denoise, relight, synthetic
from geo_relight.io import linear_to_srgb, srgb_to_linear
from geo_relight.metrics import si_psnr


def noisy_srgb(clean_srgb, sigma_levels, seed=0):
    """Linear image whose 8-bit sRGB encoding is ``clean_srgb`` plus Gaussian noise of ``sigma_levels``.

    A white block (1 % of the pixels) pins the encoder's 99.9th-percentile white at 1.
    """
    rng = np.random.default_rng(seed)
    s = clean_srgb + rng.normal(0.0, sigma_levels / 255.0, clean_srgb.shape)
    s[:4, :24] = 1.0
    return srgb_to_linear(np.clip(s, 0.0, 1.0)).astype(np.float32)


def test_noise_sigma_known_answer_on_smooth_and_textured_images():
    h, w = 96, 128
    v, u = np.mgrid[0:h, 0:w]
    smooth = np.repeat((0.3 + 0.3 * u / w)[..., None], 3, axis=2)
    stripes = np.repeat(np.where((u // 8) % 2 == 0, 0.25, 0.65)[..., None], 3, axis=2)
    luma = float(np.linalg.norm([0.299, 0.587, 0.114]))  # independent channel noise, averaged into luma
    for clean in (smooth, stripes):
        for sigma in (2.0, 6.0):
            est = denoise.noise_sigma(noisy_srgb(clean, sigma))
            assert abs(est - luma * sigma) < 0.1 * luma * sigma, (sigma, est)
    assert denoise.noise_sigma(noisy_srgb(smooth, 0.0)) < 0.5  # 8-bit rounding only


def test_noise_sigma_on_a_synthetic_capture_matches_its_true_noise():
    scene = synthetic.make_room_scene(seed=4, width=320, height=240)  # 8.1 against 7.2 (textures count a little)
    white = float(np.percentile(scene.rgb, 99.9))
    enc = lambda x: linear_to_srgb(np.clip(x / white, 0.0, 1.0)) * 255.0  # noqa: E731 - the encoder's
    true = float(np.std((enc(scene.rgb) - enc(scene.rgb_clean)) @ np.array([0.299, 0.587, 0.114])))
    assert abs(denoise.noise_sigma(scene.rgb) - true) < 0.2 * true


def test_denoise_removes_noise_and_keeps_edges():
    h, w = 96, 128
    v, u = np.mgrid[0:h, 0:w]
    clean_s = np.repeat(np.where((u // 16 + v // 16) % 2 == 0, 0.3, 0.6)[..., None], 3, axis=2)
    clean_s[:4, :24] = 1.0
    clean = srgb_to_linear(clean_s)
    noisy = noisy_srgb(clean_s, 6.0)
    out = denoise.denoise(noisy)
    assert out.dtype == np.float32 and out.shape == noisy.shape and out.min() >= 0
    assert si_psnr(out, clean) > si_psnr(noisy, clean) + 4.0
    # the checker edges stay: mean level on either side of an edge within 2 levels of the truth
    sides = linear_to_srgb(out)[20:28, [14, 17]].mean(axis=(0, 2)) * 255
    np.testing.assert_allclose(sides, [0.6 * 255, 0.3 * 255], atol=2.0)


def test_denoise_carries_only_the_change():
    img = np.full((32, 40, 3), 0.123456, np.float32)  # finer than 8 bits, nothing to remove
    np.testing.assert_allclose(denoise.denoise(img), img, rtol=0, atol=1e-7)
    noisy = noisy_srgb(np.full((32, 40, 3), 0.5), 4.0)
    np.testing.assert_array_equal(denoise.denoise(noisy, strength=0.0), noisy)
    scaled = denoise.denoise(10.0 * noisy)  # any scale: encoded relative to the image's white
    np.testing.assert_allclose(scaled, 10.0 * denoise.denoise(noisy), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("kw", [{"strength": -1.0}, {"strength": float("nan")}, {"sigma": -2.0}])
def test_denoise_errors(kw):
    with pytest.raises(ValueError):
        denoise.denoise(np.zeros((8, 8, 3), np.float32), **kw)
    with pytest.raises(ValueError, match="shape"):
        denoise.noise_sigma(np.zeros((8, 8), np.float32))


def flat_relighter(noise_levels, **kw):
    """A lit plane of constant reflectance whose input carries sRGB noise: R = I / S."""
    h, w = 48, 64
    n = np.zeros((h, w, 3), np.float32)
    n[..., 2] = -1.0
    s = np.full((h, w), 0.5, np.float32)
    r_clean = np.full((h, w, 3), 0.4, np.float32)
    noisy = noisy_srgb(np.full((h, w, 3), float(linear_to_srgb(np.float32(0.2)))), noise_levels)
    e = np.zeros(9)
    e[0] = 1.0
    r = noisy / s[..., None]
    return relight.Relighter(r, s, np.ones_like(s), n, np.ones((h, w), bool), e, **kw), r_clean * s[..., None], noisy


def test_relighter_denoises_by_default_and_keeps_the_photo_on_request():
    rel, clean, noisy = flat_relighter(5.0)
    light = [{"type": "add_light", "direction": [0, 0, -1], "radius_deg": 30, "intensity": 4}]
    np.testing.assert_allclose(rel.render([], denoise=False), noisy, rtol=1e-6)
    body = (slice(8, None), slice(None))  # away from the white block
    gain = si_psnr(rel.render(light)[body], clean[body]) - si_psnr(rel.render(light, denoise=False)[body], clean[body])
    assert gain > 4.0
    assert not rel.reflectance().flags.writeable
    assert rel.reflectance(denoise=False) is not rel.reflectance()
    off, _, _ = flat_relighter(5.0, denoise=0.0)
    np.testing.assert_allclose(off.render(light), rel.render(light, denoise=False), rtol=1e-6)
    with pytest.raises(ValueError, match="denoise"):
        flat_relighter(5.0, denoise=-1.0)


def test_lime_denoising_step_helps_on_a_noisy_dim_image():
    scene = synthetic.make_room_scene(seed=4, width=320, height=240)
    ref = baselines.lime(scene.rgb_clean, gamma=0.7)
    plain = baselines.lime(scene.rgb, gamma=0.7)
    dn = baselines.lime(scene.rgb, gamma=0.7, denoise=0.7)
    assert si_psnr(dn, ref) > si_psnr(plain, ref) + 0.5  # measured 32.05 against 31.23 dB
    with pytest.raises(ValueError, match="denoise"):
        baselines.lime(scene.rgb, denoise=-1.0)
