"""Intrinsics match TinyRenderer's pixels: known 3D points project onto rendered objects' centroids."""

import math

import numpy as np
import pybullet as p
import pytest

from lvs.camera import camera_center, project, renderer_intrinsics, world_to_camera
from lvs.scenes import Scene
from lvs.sim import World


def _empty_scene():
    return Scene("textured_0000", "textured", 0, "train", 1.0, np.zeros((1, 1), dtype=int), [], 2.5)


def _disc(world, center, radius):
    """A thin red disc facing the camera (theta = 0 looks along +x): a planar circle parallel to the
    image plane projects to a circle centred exactly on the projection of its centre."""
    vs = p.createVisualShape(p.GEOM_CYLINDER, radius=radius, length=0.002, rgbaColor=[1, 0, 0, 1],
                             physicsClientId=world.client)
    q = p.getQuaternionFromEuler([0, math.pi / 2, 0])
    return p.createMultiBody(baseMass=0, baseVisualShapeIndex=vs, basePosition=center, baseOrientation=q,
                             physicsClientId=world.client)


@pytest.mark.parametrize("size", [128, 256])
def test_points_project_to_rendered_centroids(size):
    world = World(_empty_scene(), size)
    K = world.intrinsics
    pose = (0.0, 0.0, 0.0)
    rng = np.random.default_rng(0)
    errs = []
    for _ in range(12):
        z = rng.uniform(1.5, 3.0)
        lateral = rng.uniform(-0.7, 0.7) * z
        vertical = rng.uniform(-0.7, 0.7) * z
        center = np.array([z, -lateral, camera_center(pose)[2] - vertical])
        body = _disc(world, center, 7.0 * z / K.fx)  # about 7 px radius
        rgb, _ = world.render(pose)
        world.remove_body(body)
        mask = (rgb[..., 0].astype(int) - rgb[..., 1]) > 80  # the red disc on the white background
        assert mask.sum() > 100
        vs, us = np.nonzero(mask)
        uv = project(world_to_camera(center[None], pose), K)[0]
        errs.append(np.hypot(us.mean() - uv[0], vs.mean() - uv[1]))
    world.close()
    assert max(errs) < 0.25, errs


def test_intrinsics_are_not_naively_centred():
    K = renderer_intrinsics(256)
    assert K.fx == pytest.approx(128.0)
    assert (K.cx, K.cy) != (127.5, 127.5)
