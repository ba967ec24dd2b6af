"""Pinhole camera on the robot (CONTRACTS §2). numpy only.

OpenCV camera frame: x right, y down, z forward. The camera sits at ``CAMERA_HEIGHT`` with its optical
axis horizontal along the robot's heading. Intrinsics are the ones PyBullet's TinyRenderer actually
produces; ``tests/test_camera.py`` verifies them at sub-pixel level against rendered geometry.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

CAMERA_HEIGHT = 0.5
DEFAULT_RESOLUTION = 128
SUPPORTED_RESOLUTIONS = (64, 128, 256)
DEFAULT_FOV_DEG = 90.0
NEAR = 0.02
FAR = 30.0

# TinyRenderer's pixel grid relative to the ideal pinhole centred at (W/2, H/2) in "pixel-edge"
# coordinates. Measured by tests/test_camera.py::test_principal_point (see README, "Camera"):
# the renderer samples pixel (u, v) at its centre in u, but its rows are shifted up by one pixel.
RENDER_CX_OFFSET = 0.0
RENDER_CY_OFFSET = -1.0


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        return cls(**{k: d[k] for k in ("fx", "fy", "cx", "cy", "width", "height")})

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def check_resolution(size: int) -> int:
    if int(size) not in SUPPORTED_RESOLUTIONS:
        raise ValueError(
            f"unsupported resolution {size}; use one of {', '.join(map(str, SUPPORTED_RESOLUTIONS))}"
        )
    return int(size)


def renderer_intrinsics(size: int = DEFAULT_RESOLUTION, fov_deg: float = DEFAULT_FOV_DEG) -> Intrinsics:
    """Intrinsics of a square TinyRenderer image of ``size`` pixels and horizontal FOV ``fov_deg``."""
    f = (size / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return Intrinsics(
        fx=f,
        fy=f,
        cx=size / 2.0 + RENDER_CX_OFFSET,
        cy=size / 2.0 + RENDER_CY_OFFSET,
        width=int(size),
        height=int(size),
    )


def camera_axes(theta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-frame unit vectors of the camera's x (right), y (down) and z (forward) axes."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([s, -c, 0.0]), np.array([0.0, 0.0, -1.0]), np.array([c, s, 0.0])


def camera_center(pose, height: float = CAMERA_HEIGHT) -> np.ndarray:
    return np.array([pose[0], pose[1], height], dtype=float)


def world_to_camera(points: np.ndarray, pose, height: float = CAMERA_HEIGHT) -> np.ndarray:
    """Transform ``(N, 3)`` world points into the camera frame of the robot at ``pose``."""
    xa, ya, za = camera_axes(pose[2])
    R = np.stack([xa, ya, za])
    return (np.asarray(points, dtype=float) - camera_center(pose, height)) @ R.T


def project(points_cam: np.ndarray, K: Intrinsics) -> np.ndarray:
    """Pixel coordinates ``(N, 2)`` (u = column, v = row) of camera-frame points."""
    p = np.asarray(points_cam, dtype=float)
    return np.stack([K.fx * p[:, 0] / p[:, 2] + K.cx, K.fy * p[:, 1] / p[:, 2] + K.cy], axis=1)


def pixel_rays(K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Normalised ray slopes ``((u - cx)/fx, (v - cy)/fy)`` for every pixel, as ``H x W`` float32 arrays."""
    u = (np.arange(K.width, dtype=np.float64) - K.cx) / K.fx
    v = (np.arange(K.height, dtype=np.float64) - K.cy) / K.fy
    ru, rv = np.meshgrid(u, v)
    return ru.astype(np.float32), rv.astype(np.float32)


def zbuffer_to_depth(zbuf: np.ndarray, near: float = NEAR, far: float = FAR) -> np.ndarray:
    """OpenGL z-buffer values in [0, 1] to metric z-depth."""
    z = np.asarray(zbuf, dtype=np.float32)
    return (far * near / (far - (far - near) * z)).astype(np.float32)
