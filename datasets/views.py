"""The view contract between the multi-view loader and the trainer.

A dataset item is a list of V view dicts (one per view, all the same H x W). ``collate_views``
turns B such items (same V, same H x W: the batch sampler guarantees it) into a list of V dicts
whose values are batched over B:

| key | batched type | meaning |
|---|---|---|
| ``img`` | float32 (B, 3, H, W) | RGB, ``(x / 255 - IMAGENET_MEAN) / IMAGENET_STD`` |
| ``depth_z`` | float32 (B, H, W) | z-depth (along the optical axis), 0 = invalid; metres when ``is_metric``, else the dataset's units |
| ``valid_mask`` | bool (B, H, W) | depth is trusted (``depth_z > 0`` wherever true) |
| ``non_ambiguous_mask`` | bool (B, H, W) | the dataset's ``nonambiguous`` mask; all true when it has none |
| ``K`` | float32 (B, 3, 3) | pinhole intrinsics in pixels of *this* image, after crop and resize |
| ``world_from_cam`` | float32 (B, 4, 4) | camera-to-world, OpenCV camera axes (x right, y down, z forward) |
| ``is_metric`` | bool (B,) | depth and translations are metres |
| ``is_synthetic`` | bool (B,) | rendered data |
| ``has_depth`` | bool (B,) | the frame has depth (false: ``depth_z`` all 0, ``valid_mask`` all false) |
| ``dataset``, ``scene``, ``frame`` | list[str] of length B | original names |
| ``true_shape`` | int64 (B, 2) | (H, W) |

**Half-pixel convention.** Pixel centres are at integer coordinates: the centre of the top-left
pixel is (0, 0) and an image of width W spans [-0.5, W - 0.5]. So ``K`` maps a camera point to the
*centre* of the pixel it falls in: ``u = fx * x / z + cx`` indexes ``img[..., round(v), round(u)]``.
Resizing by ``s`` maps ``c -> (c + 0.5) * s - 0.5`` and ``f -> f * s``; cropping ``left`` columns maps
``cx -> cx - left`` (``datasets.geometry.scale_intrinsics`` / ``crop_intrinsics``).

Geometry is never augmented: colour jitter, blur and grayscale touch ``img`` only.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# (x / 255 - mean) / std as one multiply-add per channel.
_SCALE_NP = np.array([1 / (255 * s) for s in IMAGENET_STD], np.float32)
_OFFSET_NP = np.array([-m / s for m, s in zip(IMAGENET_MEAN, IMAGENET_STD)], np.float32)

TENSOR_KEYS = ("img", "depth_z", "valid_mask", "non_ambiguous_mask", "K", "world_from_cam", "true_shape")
FLAG_KEYS = ("is_metric", "is_synthetic", "has_depth")
NAME_KEYS = ("dataset", "scene", "frame")
VIEW_KEYS = TENSOR_KEYS + FLAG_KEYS + NAME_KEYS


def normalise_image(image: np.ndarray, *, bgr: bool = False) -> torch.Tensor:
    """(H, W, 3) uint8 RGB (BGR if ``bgr``) -> (3, H, W) float32 RGB normalised with the ImageNet mean/std."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    planes = cv2.split(image)  # the fast HWC -> CHW transpose
    if bgr:
        planes = planes[::-1]
    out = np.empty((3,) + image.shape[:2], np.float32)
    for c, plane in enumerate(planes):  # uint8 -> scaled float32 in one pass per contiguous plane
        np.multiply(plane, _SCALE_NP[c], out=out[c], casting="unsafe")
        out[c] += _OFFSET_NP[c]
    return torch.from_numpy(out)


def denormalise_image(img: torch.Tensor) -> np.ndarray:
    """(3, H, W) normalised -> (H, W, 3) uint8 RGB (for previews and tests)."""
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    x = (img * std + mean).clamp(0, 1).mul(255).round().byte()
    return x.permute(1, 2, 0).numpy()


def make_view(*, image: np.ndarray, depth_z: np.ndarray | None, valid: np.ndarray | None,
              non_ambiguous: np.ndarray | None, K: np.ndarray, world_from_cam: np.ndarray,
              is_metric: bool, is_synthetic: bool, dataset: str, scene: str, frame: str,
              bgr: bool = False) -> dict:
    """One unbatched view dict from arrays already cropped and resized to the output size.

    Args:
        image: (H, W, 3) uint8 RGB, or BGR when ``bgr``.
        depth_z: (H, W) float32 z-depth, 0 = invalid, or None when the frame has no depth.
        valid: (H, W) bool, or None (then ``depth_z > 0``).
        non_ambiguous: (H, W) bool, or None (then all true).
        K: (3, 3) pinhole pixels for this H x W image, centre-at-integer.
        world_from_cam: (4, 4) camera-to-world, OpenCV axes.
    """
    h, w = image.shape[:2]
    has_depth = depth_z is not None
    if depth_z is None:
        depth_z = np.zeros((h, w), np.float32)
        valid = np.zeros((h, w), bool)
    elif valid is None:
        valid = depth_z > 0  # depth is already 0 wherever this is false: no masking pass needed
        depth_z = np.ascontiguousarray(depth_z, dtype=np.float32)
    else:
        depth_z = np.where(valid, depth_z, 0).astype(np.float32)
    if non_ambiguous is None:
        non_ambiguous = np.ones((h, w), bool)
    for name, a in (("depth_z", depth_z), ("valid", valid), ("non_ambiguous", non_ambiguous)):
        if a.shape != (h, w):
            raise ValueError(f"{name} is {a.shape}, image is {(h, w)}")
    return {
        "img": normalise_image(image, bgr=bgr),
        "depth_z": torch.from_numpy(depth_z),
        "valid_mask": torch.from_numpy(np.ascontiguousarray(valid, dtype=bool)),
        "non_ambiguous_mask": torch.from_numpy(np.ascontiguousarray(non_ambiguous, dtype=bool)),
        "K": torch.from_numpy(np.asarray(K, dtype=np.float32).reshape(3, 3).copy()),
        "world_from_cam": torch.from_numpy(np.asarray(world_from_cam, dtype=np.float32).reshape(4, 4).copy()),
        "true_shape": torch.tensor([h, w], dtype=torch.int64),
        "is_metric": bool(is_metric),
        "is_synthetic": bool(is_synthetic),
        "has_depth": has_depth,
        "dataset": dataset,
        "scene": scene,
        "frame": frame,
    }


def collate_views(items: list[list[dict]]) -> list[dict]:
    """B items of V view dicts -> V dicts batched over B (see the module docstring)."""
    if not items:
        raise ValueError("cannot collate an empty batch")
    n_views = len(items[0])
    if any(len(item) != n_views for item in items):
        raise ValueError(f"items have different view counts: {sorted({len(i) for i in items})}")
    out = []
    for v in range(n_views):
        views = [item[v] for item in items]
        batch = {k: torch.stack([x[k] for x in views]) for k in TENSOR_KEYS}
        batch.update({k: torch.tensor([bool(x[k]) for x in views], dtype=torch.bool) for k in FLAG_KEYS})
        batch.update({k: [str(x[k]) for x in views] for k in NAME_KEYS})
        out.append(batch)
    return out
