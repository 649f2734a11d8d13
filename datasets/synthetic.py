"""An analytic, textured scene with exact ray casting: the ground truth for tests and the demo.

The scene is a room (an axis-aligned box seen from inside) with solid boxes in it. Every
surface has a 3D procedural texture, so all views of one point get the same colour. Depth is
computed in closed form, so any camera (any K, any pose) has an exact z-depth map: converter
tests render the truth with the *converted* intrinsics and compare.

Conventions: world y points down (OpenCV-like), units are metres, cameras are OpenCV
(x right, y down, z forward), ``world_from_cam`` maps camera to world.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import check_shape, pixel_grid


@dataclass
class Box:
    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    inside: bool = False  # True: the room, hit from inside (its far wall)
    colour: tuple[int, int, int] = (180, 180, 180)


@dataclass
class AnalyticScene:
    boxes: list[Box] = field(default_factory=list)
    texture_period: float = 0.25  # metres per checker cell

    @classmethod
    def room(cls, scale: float = 1.0) -> "AnalyticScene":
        """The default scene: an 8 x 4 x 8 m room with two boxes on its floor (y = 1.5 m is down)."""
        s = scale
        return cls(boxes=[
            Box((-4 * s, -2.5 * s, -4 * s), (4 * s, 1.5 * s, 4 * s), inside=True, colour=(200, 190, 170)),
            Box((-0.7 * s, 0.2 * s, -0.7 * s), (0.7 * s, 1.5 * s, 0.7 * s), colour=(60, 120, 220)),
            Box((1.5 * s, 0.5 * s, -2.0 * s), (2.3 * s, 1.5 * s, -1.2 * s), colour=(220, 90, 60)),
        ], texture_period=0.25 * s)

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit along rays.

        Args:
            origins: (N, 3) world ray origins. dirs: (N, 3) world ray directions (any length).
        Returns:
            t (N,) hit parameter in units of ``dirs`` (inf on a miss) and the index (N,) of the box hit (-1).
        """
        origins = check_shape("origins", origins, (None, 3)).astype(np.float64)
        dirs = check_shape("dirs", dirs, (None, 3)).astype(np.float64)
        best = np.full(len(origins), np.inf)
        which = np.full(len(origins), -1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dirs
        for i, box in enumerate(self.boxes):
            lo, hi = np.asarray(box.lo), np.asarray(box.hi)
            with np.errstate(invalid="ignore"):
                t1, t2 = (lo - origins) * inv, (hi - origins) * inv
            tmin = np.nanmax(np.minimum(t1, t2), axis=1)
            tmax = np.nanmin(np.maximum(t1, t2), axis=1)
            if box.inside:
                t = np.where((tmax > 1e-9) & (tmin <= tmax), tmax, np.inf)
            else:
                t = np.where((tmin > 1e-9) & (tmin <= tmax), tmin, np.inf)
            closer = t < best
            best[closer], which[closer] = t[closer], i
        return best, which

    def colour(self, points: np.ndarray, which: np.ndarray) -> np.ndarray:
        """(N, 3) uint8 RGB texture at world points on box ``which`` (checker x smooth gradient)."""
        # The 0.37 offset keeps cell boundaries off the box faces (faces sit at round coordinates).
        cell = np.floor(points / self.texture_period + 0.37).astype(np.int64).sum(axis=1) % 2
        base = np.array([self.boxes[w].colour if w >= 0 else (0, 0, 0) for w in range(len(self.boxes))] + [(0, 0, 0)])
        rgb = base[which].astype(np.float64)
        wave = 0.5 + 0.5 * np.sin(points @ np.array([1.3, 2.1, 0.7]) / self.texture_period)
        rgb = rgb * (0.55 + 0.45 * cell[:, None]) * (0.75 + 0.25 * wave[:, None])
        rgb[which < 0] = 0
        return np.clip(rgb, 0, 255).astype(np.uint8)

    def render(self, K: np.ndarray, world_from_cam: np.ndarray, width: int, height: int
               ) -> tuple[np.ndarray, np.ndarray]:
        """Render a pinhole view: (H, W, 3) uint8 RGB and (H, W) float64 z-depth (0 on a miss)."""
        u, v = pixel_grid(width, height)
        return self.render_rays(K, world_from_cam, u, v)

    def render_rays(self, K, world_from_cam, u, v):
        """Render at arbitrary pixel coordinates u, v (any equal shapes) of a pinhole camera."""
        K = check_shape("K", K, (3, 3))
        T = check_shape("world_from_cam", world_from_cam, (4, 4))
        d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
        return self.render_camera_rays(d_cam, T)

    def render_camera_rays(self, d_cam: np.ndarray, world_from_cam: np.ndarray):
        """Render camera-frame rays d_cam (..., 3) with d_z = 1: returns RGB (..., 3) and z-depth (...).

        Rays with z = 1 make the hit parameter the z-depth itself; this is how fisheye or any
        other camera model is rendered (compute its unit-z rays, then call this).
        """
        shape = d_cam.shape[:-1]
        d = d_cam.reshape(-1, 3)
        T = world_from_cam
        dirs = d @ T[:3, :3].T
        origins = np.broadcast_to(T[:3, 3], dirs.shape)
        t, which = self.cast(origins, dirs)
        hit = np.isfinite(t)
        pts = origins + dirs * np.where(hit, t, 0)[:, None]
        rgb = self.colour(pts, np.where(hit, which, -1))
        depth = np.where(hit, t * d[:, 2], 0.0)
        return rgb.reshape(*shape, 3), depth.reshape(shape)


def look_at(centre, target, down=(0.0, 1.0, 0.0)) -> np.ndarray:
    """(4, 4) world_from_cam of an OpenCV camera at ``centre`` looking at ``target``, image y along ``down``."""
    c, tgt, dn = (np.asarray(x, dtype=np.float64) for x in (centre, target, down))
    z = tgt - c
    z /= np.linalg.norm(z)
    x = np.cross(dn, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = c
    return T


def orbit_cameras(n: int, radius: float = 2.8, height: float = -0.2, target=(0.0, 0.7, 0.0),
                  arc_degrees: float = 90.0, scale: float = 1.0) -> list[np.ndarray]:
    """``n`` world_from_cam poses on an arc around ``target`` (neighbours overlap strongly)."""
    out = []
    for i in range(n):
        a = np.deg2rad(-arc_degrees / 2 + arc_degrees * i / max(n - 1, 1)) + 0.3
        centre = np.array([radius * np.sin(a), height + 0.15 * np.cos(3 * a), -radius * np.cos(a)]) * scale
        out.append(look_at(centre, np.asarray(target) * scale))
    return out


def default_K(width: int, height: int, fov_degrees: float = 70.0) -> np.ndarray:
    f = 0.5 * width / np.tan(np.deg2rad(fov_degrees) / 2)
    return np.array([[f, 0, (width - 1) / 2 + 0.3], [0, f * 1.001, (height - 1) / 2 - 0.2], [0, 0, 1]])
