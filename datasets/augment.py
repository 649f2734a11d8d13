"""Photometric augmentations, drawn independently per view. They change pixel values only.

Defaults follow the MapAnything recipe (``colorjitter+grayscale+gaublur``): colour jitter
(brightness 0.3, contrast 0.4, saturation 0.2, hue 0.1) with p = 0.75, grayscale with p = 0.05,
Gaussian blur (5x5, sigma in [0.1, 1.0]) with p = 0.05. No flip, rotation or crop lives here:
geometry is never augmented, so ``K``, pose and depth stay exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Photometric:
    brightness: float = 0.3
    contrast: float = 0.4
    saturation: float = 0.2
    hue: float = 0.1
    """Maximum hue shift as a fraction of the full circle."""
    p_jitter: float = 0.75
    p_grayscale: float = 0.05
    p_blur: float = 0.05
    blur_sigma: tuple[float, float] = (0.1, 1.0)

    def __call__(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(H, W, 3) uint8 RGB -> augmented (H, W, 3) uint8 RGB of the same size."""
        out = rgb
        if rng.random() < self.p_jitter:
            out = self._jitter(out, rng)
        if rng.random() < self.p_grayscale:
            grey = cv2.cvtColor(out, cv2.COLOR_RGB2GRAY)
            out = np.repeat(grey[:, :, None], 3, axis=2)
        if rng.random() < self.p_blur:
            out = cv2.GaussianBlur(out, (5, 5), float(rng.uniform(*self.blur_sigma)))
        return out

    def _jitter(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x = rgb.astype(np.float32)
        # The four jitters in random order, as torchvision's ColorJitter does.
        for op in rng.permutation(4):
            if op == 0:
                x = x * rng.uniform(1 - self.brightness, 1 + self.brightness)
            elif op == 1:
                mean = cv2.cvtColor(np.clip(x, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY).mean()
                x = (x - mean) * rng.uniform(1 - self.contrast, 1 + self.contrast) + mean
            elif op == 2:
                grey = cv2.cvtColor(np.clip(x, 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)[:, :, None]
                x = (x - grey) * rng.uniform(1 - self.saturation, 1 + self.saturation) + grey
            else:
                hsv = cv2.cvtColor(np.clip(x, 0, 255).astype(np.uint8), cv2.COLOR_RGB2HSV_FULL)
                shift = int(round(rng.uniform(-self.hue, self.hue) * 256))
                hsv[:, :, 0] = ((hsv[:, :, 0].astype(np.int32) + shift) % 256).astype(np.uint8)
                x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL).astype(np.float32)
        return np.clip(x + 0.5, 0, 255).astype(np.uint8)
