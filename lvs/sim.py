"""The PyBullet world: the only module that imports ``pybullet``.

``World(scene, resolution)`` loads a scene's boxes as static visual bodies into its own PyBullet
client and renders the robot camera: RGB (uint8) and metric z-depth (float32). TinyRenderer (CPU) is
the default; ``renderer="egl"`` (or ``"auto"`` with a GPU) uses the EGL hardware renderer plugin.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pybullet as p

from lvs.camera import (
    CAMERA_HEIGHT,
    DEFAULT_FOV_DEG,
    DEFAULT_RESOLUTION,
    FAR,
    NEAR,
    Intrinsics,
    check_resolution,
    renderer_intrinsics,
    zbuffer_to_depth,
)
from lvs.scenes import Scene
from lvs.textures import TextureSpec, make_texture

LIGHT_DIRECTION = (0.4, 0.25, 1.0)


def cache_dir() -> Path:
    d = Path(os.environ.get("LVS_CACHE", Path.home() / ".cache" / "lvs"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def texture_file(spec: TextureSpec) -> Path:
    """PNG of a texture in the cache, written atomically on first use (safe across processes)."""
    d = cache_dir() / "textures"
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"{spec.key}.png"
    if not path.exists():
        img = make_texture(spec)
        fd, tmp = tempfile.mkstemp(suffix=".png", dir=d)
        os.close(fd)
        cv2.imwrite(tmp, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        os.replace(tmp, path)
    return path


def _egl_available() -> bool:
    return os.path.exists("/dev/nvidia0") or os.path.exists("/dev/dri/renderD128")


class World:
    """One PyBullet client rendering one scene from the robot's camera."""

    def __init__(
        self,
        scene: Scene,
        resolution: int = DEFAULT_RESOLUTION,
        fov_deg: float = DEFAULT_FOV_DEG,
        renderer: str = "tiny",
        camera_height: float = CAMERA_HEIGHT,
    ):
        self.scene = scene
        self.resolution = check_resolution(resolution)
        self.fov_deg = fov_deg
        self.camera_height = camera_height
        self.intrinsics: Intrinsics = renderer_intrinsics(resolution, fov_deg)
        self.client = p.connect(p.DIRECT)
        self._renderer = p.ER_TINY_RENDERER
        if renderer == "egl" or (renderer == "auto" and _egl_available()):
            import pkgutil

            egl = pkgutil.get_loader("eglRenderer")
            if egl is not None:
                p.loadPlugin(egl.get_filename(), "_eglRendererPlugin", physicsClientId=self.client)
                self._renderer = p.ER_BULLET_HARDWARE_OPENGL
        elif renderer not in ("tiny", "auto"):
            raise ValueError(f"unknown renderer {renderer!r}; use tiny, egl or auto")
        self._proj = p.computeProjectionMatrixFOV(fov_deg, 1.0, NEAR, FAR, physicsClientId=self.client)
        self._load(scene)

    def _load(self, scene: Scene) -> None:
        c = self.client
        p.configureDebugVisualizer(p.COV_ENABLE_RENDERING, 0, physicsClientId=c)
        textures: dict[str, int] = {}
        for box in scene.boxes:
            plain = box.texture.pattern == "plain"
            rgba = [*box.texture.base_rgb, 1.0] if plain else [1.0, 1.0, 1.0, 1.0]
            vs = p.createVisualShape(p.GEOM_BOX, halfExtents=box.half, rgbaColor=rgba, physicsClientId=c)
            body = p.createMultiBody(baseMass=0, baseVisualShapeIndex=vs, basePosition=box.center, physicsClientId=c)
            if not plain:
                key = box.texture.key
                if key not in textures:
                    textures[key] = p.loadTexture(str(texture_file(box.texture)), physicsClientId=c)
                p.changeVisualShape(body, -1, textureUniqueId=textures[key], physicsClientId=c)

    def view_matrix(self, pose) -> list:
        x, y, th = pose
        h = self.camera_height
        eye = (x, y, h)
        target = (x + math.cos(th), y + math.sin(th), h)
        return p.computeViewMatrix(eye, target, (0, 0, 1), physicsClientId=self.client)

    def render(self, pose) -> tuple[np.ndarray, np.ndarray]:
        """RGB ``H x W x 3`` uint8 and z-depth ``H x W`` float32 (metres) from the camera at ``pose``."""
        n = self.resolution
        _, _, rgba, zbuf, _ = p.getCameraImage(
            n,
            n,
            self.view_matrix(pose),
            self._proj,
            shadow=0,
            lightDirection=LIGHT_DIRECTION,
            lightAmbientCoeff=0.65,
            lightDiffuseCoeff=0.35,
            lightSpecularCoeff=0.0,
            renderer=self._renderer,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(n, n, 4)[..., :3]
        depth = zbuffer_to_depth(np.asarray(zbuf, dtype=np.float32).reshape(n, n))
        return np.ascontiguousarray(rgb), depth

    def add_marker(self, position, radius: float = 0.03, rgba=(1, 0, 0, 1)) -> int:
        """A small sphere (used by the calibration test)."""
        vs = p.createVisualShape(p.GEOM_SPHERE, radius=radius, rgbaColor=rgba, physicsClientId=self.client)
        return p.createMultiBody(baseMass=0, baseVisualShapeIndex=vs, basePosition=position, physicsClientId=self.client)

    def remove_body(self, body: int) -> None:
        p.removeBody(body, physicsClientId=self.client)

    def close(self) -> None:
        if self.client is not None and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = None

    def __del__(self):  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass


def numpy_enabled() -> bool:
    return bool(p.isNumpyEnabled())
