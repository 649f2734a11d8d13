"""Photometric augmentations, drawn independently per view. They change pixel values only.

Defaults follow the MapAnything recipe (``colorjitter+grayscale+gaublur``): colour jitter
(brightness 0.3, contrast 0.4, saturation 0.2, hue 0.1) with p = 0.75, grayscale with p = 0.05,
Gaussian blur (5x5, sigma in [0.1, 1.0]) with p = 0.05. No flip, rotation or crop lives here:
geometry is never augmented, so ``K``, pose and depth stay exact.

Every colour operation is affine in RGB, so the four jitters (in random order, as torchvision
does) and grayscale are composed into one ``x -> A x + b``, applied in one pass (``cv2.transform``)
and clipped to [0, 255] once at the end (torchvision clips after each step; the difference is
confined to saturated pixels). Hue is a
rotation about the grey axis; saturation and grayscale blend with the luma grey
(0.299, 0.587, 0.114); contrast blends with the mean grey of the image at that step. The blur is
applied to the uint8 image first: a linear filter commutes with an affine colour map.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

LUMA = np.array([0.299, 0.587, 0.114])
_GREY_AXIS = np.ones(3) / np.sqrt(3)


def hue_rotation(turns: float) -> np.ndarray:
    """(3, 3) rotation of RGB about the grey axis by ``turns`` of a full circle."""
    a = 2 * np.pi * turns
    u = _GREY_AXIS
    cross = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    return np.cos(a) * np.eye(3) + np.sin(a) * cross + (1 - np.cos(a)) * np.outer(u, u)


@dataclass
class Photometric:
    brightness: float = 0.3
    contrast: float = 0.4
    saturation: float = 0.2
    hue: float = 0.1
    """Maximum hue rotation as a fraction of the full circle."""
    p_jitter: float = 0.75
    p_grayscale: float = 0.05
    p_blur: float = 0.05
    blur_sigma: tuple[float, float] = (0.1, 1.0)

    def __call__(self, image: np.ndarray, rng: np.random.Generator, *, bgr: bool = False) -> np.ndarray:
        """(H, W, 3) uint8 RGB (BGR if ``bgr``) -> the augmented image, same size, order and type."""
        image, colour = self.draw(image, rng, bgr=bgr)
        return apply_colour(image, colour, bgr=bgr)

    def draw(self, image: np.ndarray, rng: np.random.Generator, *, bgr: bool = False
             ) -> tuple[np.ndarray, np.ndarray | None]:
        """(possibly blurred image, (3, 4) colour map ``[A | b]`` or None): ``rgb' = A @ rgb + b`` on [0, 255]."""
        jitter, grey, blur = (rng.random() < p for p in (self.p_jitter, self.p_grayscale, self.p_blur))
        A, b = np.eye(3), np.zeros(3)
        if jitter:
            mean_rgb = np.array(cv2.mean(image)[:3])  # contiguous: 4x faster than a strided subsample
            if bgr:
                mean_rgb = mean_rgb[::-1]
            for op in rng.permutation(4):
                if op == 0:
                    M, c = np.eye(3) * rng.uniform(1 - self.brightness, 1 + self.brightness), np.zeros(3)
                elif op == 1:
                    f = rng.uniform(1 - self.contrast, 1 + self.contrast)
                    grey_mean = LUMA @ (A @ mean_rgb + b)
                    M, c = np.eye(3) * f, np.full(3, (1 - f) * grey_mean)
                elif op == 2:
                    f = rng.uniform(1 - self.saturation, 1 + self.saturation)
                    M, c = f * np.eye(3) + (1 - f) * np.outer(np.ones(3), LUMA), np.zeros(3)
                else:
                    M, c = hue_rotation(rng.uniform(-self.hue, self.hue)), np.zeros(3)
                A, b = M @ A, M @ b + c
        if grey:
            G = np.outer(np.ones(3), LUMA)
            A, b = G @ A, G @ b
        if blur:
            image = cv2.GaussianBlur(image, (5, 5), float(rng.uniform(*self.blur_sigma)))
        if not (jitter or grey):
            return image, None
        return image, np.concatenate([A, b[:, None]], axis=1)


def apply_colour(image: np.ndarray, colour: np.ndarray | None, *, bgr: bool = False) -> np.ndarray:
    """Apply a (3, 4) RGB colour map to an (H, W, 3) uint8 image (BGR if ``bgr``), rounded and clipped to uint8."""
    if colour is None:
        return image
    colour = np.asarray(colour, dtype=np.float64)
    if bgr:  # the same map with rows and columns in BGR order
        colour = np.concatenate([colour[::-1, 2::-1], colour[::-1, 3:]], axis=1)
    return cv2.transform(image, colour)
