import numpy as np
import pytest
import torch

from datasets.augment import LUMA, Photometric, apply_colour, hue_rotation
from datasets.views import denormalise_image, normalise_image


def _image(seed=0):
    return np.random.default_rng(seed).integers(30, 220, (20, 30, 3), dtype=np.uint8)


def test_seeded_and_off_when_probabilities_are_zero():
    rgb = _image()
    aug = Photometric(p_jitter=1.0, p_grayscale=0.0, p_blur=1.0, blur_sigma=(1.0, 1.0))
    out, colour = aug(rgb, np.random.default_rng(1))
    assert out.shape == rgb.shape and out.dtype == np.uint8 and not np.array_equal(out, rgb)  # blurred
    again, colour2 = aug(rgb, np.random.default_rng(1))
    np.testing.assert_array_equal(out, again)
    np.testing.assert_array_equal(colour, colour2)
    same, none = Photometric(p_jitter=0, p_grayscale=0, p_blur=0)(rgb, np.random.default_rng(2))
    assert none is None and same is rgb


def test_grayscale_gives_equal_channels():
    rgb = _image()
    _, colour = Photometric(p_jitter=0.0, p_grayscale=1.0, p_blur=0.0)(rgb, np.random.default_rng(3))
    grey = apply_colour(rgb, colour)
    assert np.abs(grey[..., 0].astype(int) - grey[..., 2]).max() <= 1
    np.testing.assert_allclose(grey[..., 0], rgb @ LUMA, atol=1)


def test_hue_rotation_keeps_grey_and_brightness_scales():
    np.testing.assert_allclose(hue_rotation(0.1) @ np.ones(3), np.ones(3), atol=1e-12)
    R = hue_rotation(0.25)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    flat = np.full((4, 4, 3), 100, np.uint8)
    for seed in range(30):
        _, colour = Photometric(p_jitter=1.0, p_grayscale=0, p_blur=0)(flat, np.random.default_rng(seed))
        out = apply_colour(flat, colour)
        # on a grey image only brightness acts (contrast keeps the mean, saturation and hue keep grey)
        assert 100 * 0.7 - 1 <= out.mean() <= 100 * 1.3 + 1
        assert np.ptp(out) <= 1


def test_normalise_applies_the_colour_map_and_clips():
    rgb = _image()
    _, colour = Photometric(p_jitter=1.0, p_grayscale=0, p_blur=0, brightness=0.9)(rgb, np.random.default_rng(5))
    got = denormalise_image(normalise_image(rgb, colour))
    assert np.abs(got.astype(int) - apply_colour(rgb, colour)).max() <= 1
    with pytest.raises(ValueError):
        normalise_image(rgb.astype(np.float32))
    assert normalise_image(rgb).dtype == torch.float32
