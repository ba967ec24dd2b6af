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

def _quiet_import():
    """Import pybullet without its 'pybullet build time' banner on stderr/stdout."""
    import sys

    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        import pybullet
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)
    return pybullet


p = _quiet_import()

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
from lvs.cache import cache_dir
from lvs.scenes import TEXTURE_TILE_M, Box, Scene
from lvs.textures import TextureSpec, make_texture

LIGHT_DIRECTION = (0.6, 0.35, 0.7)  # oblique, so walls of different orientation differ in shade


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


def _box_faces(box: Box):
    """Visible faces of a box as (4 corners, normal, 4 uvs). UVs come from world coordinates, so the
    texture tiles every ``TEXTURE_TILE_M`` metres and continues across neighbouring boxes; the
    texture's top row is up (TinyRenderer's v runs bottom-up)."""
    (cx, cy, cz), (hx, hy, hz) = box.center, box.half
    x0, x1, y0, y1, z0, z1 = cx - hx, cx + hx, cy - hy, cy + hy, cz - hz, cz + hz
    t = TEXTURE_TILE_M
    faces = []
    if box.kind in ("wall", "furniture"):
        # (corner list bottom-left, bottom-right, top-right, top-left as seen from outside)
        faces.append(([(x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)], (-1, 0, 0), (-y1, -y0)))
        faces.append(([(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)], (1, 0, 0), (y0, y1)))
        faces.append(([(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)], (0, -1, 0), (x0, x1)))
        faces.append(([(x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)], (0, 1, 0), (-x1, -x0)))
        for quad, n, (ua, ub) in faces:
            yield quad, n, [(ua / t, z0 / t), (ub / t, z0 / t), (ub / t, z1 / t), (ua / t, z1 / t)]
    if box.kind in ("floor", "furniture"):
        quad = [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]
        yield quad, (0, 0, 1), [(x0 / t, y0 / t), (x1 / t, y0 / t), (x1 / t, y1 / t), (x0 / t, y1 / t)]
    if box.kind == "ceiling":
        quad = [(x0, y1, z0), (x1, y1, z0), (x1, y0, z0), (x0, y0, z0)]
        yield quad, (0, 0, -1), [(x0 / t, y1 / t), (x1 / t, y1 / t), (x1 / t, y0 / t), (x0 / t, y0 / t)]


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
        """One static mesh body per look: the faces of every box sharing a texture (or plain colour)."""
        c = self.client
        groups: dict[str, tuple[TextureSpec, list]] = {}
        for box in scene.boxes:
            groups.setdefault(box.texture.key, (box.texture, []))[1].append(box)
        for spec, boxes in groups.values():
            verts, idx, uvs, normals = [], [], [], []
            for box in boxes:
                for quad, n, uv in _box_faces(box):
                    base = len(verts)
                    verts.extend(quad)
                    uvs.extend(uv)
                    normals.extend([n] * 4)
                    idx.extend([base, base + 1, base + 2, base, base + 2, base + 3])
            plain = spec.pattern == "plain"
            rgba = [*spec.base_rgb, 1.0] if plain else [1.0, 1.0, 1.0, 1.0]
            vs = p.createVisualShape(p.GEOM_MESH, vertices=verts, indices=idx, uvs=uvs, normals=normals,
                                     rgbaColor=rgba, physicsClientId=c)
            body = p.createMultiBody(baseMass=0, baseVisualShapeIndex=vs, physicsClientId=c)
            if not plain:
                tex = p.loadTexture(str(texture_file(spec)), physicsClientId=c)
                p.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=c)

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
            lightAmbientCoeff=0.6,
            lightDiffuseCoeff=0.45,
            lightSpecularCoeff=0.0,
            renderer=self._renderer,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(n, n, 4)[..., :3]
        depth = zbuffer_to_depth(np.asarray(zbuf, dtype=np.float32).reshape(n, n))
        return np.ascontiguousarray(rgb), depth

    def add_disc(self, center, radius: float, rgba=(1.0, 0.0, 0.0, 1.0)) -> int:
        """A thin disc (2 mm) at ``center`` whose faces point along the world x axis - facing a camera
        at heading 0 - as a calibration target: a circle parallel to the image plane projects to a
        circle centred on the projection of its centre. Returns the body id."""
        vs = p.createVisualShape(p.GEOM_CYLINDER, radius=radius, length=0.002, rgbaColor=list(rgba),
                                 physicsClientId=self.client)
        q = p.getQuaternionFromEuler([0, math.pi / 2, 0])
        return p.createMultiBody(baseMass=0, baseVisualShapeIndex=vs, basePosition=list(center), baseOrientation=q,
                                 physicsClientId=self.client)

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
