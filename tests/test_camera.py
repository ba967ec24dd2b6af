"""Intrinsics match TinyRenderer's pixels: known 3D points project onto the centroids of rendered
discs (the simulator's own calibration target, ``World.add_disc``)."""

import numpy as np
import pytest

from lvs.camera import camera_center, project, renderer_intrinsics, world_to_camera
from lvs.scenes import Scene
from lvs.sim import World

POSE = (0.0, 0.0, 0.0)  # looks along +x


def _empty_world(size):
    return World(Scene("textured_0000", "textured", 0, "train", 1.0, np.zeros((1, 1), dtype=int), [], 2.5), size)


def _disc_centroid(world, center, radius):
    body = world.add_disc(center, radius)
    rgb, _ = world.render(POSE)
    world.remove_body(body)
    mask = (rgb[..., 0].astype(int) - rgb[..., 1]) > 80  # the red disc on the white background
    assert mask.sum() > 100
    vs, us = np.nonzero(mask)
    return np.array([us.mean(), vs.mean()])


@pytest.mark.parametrize("size", [128, 256])
def test_points_project_to_rendered_centroids(size):
    world = _empty_world(size)
    K = world.intrinsics
    rng = np.random.default_rng(0)
    errs = []
    for _ in range(12):
        z = rng.uniform(1.5, 3.0)
        center = np.array([z, -rng.uniform(-0.7, 0.7) * z, camera_center(POSE)[2] - rng.uniform(-0.7, 0.7) * z])
        got = _disc_centroid(world, center, 7.0 * z / K.fx)  # about 7 px radius
        errs.append(np.hypot(*(got - project(world_to_camera(center[None], POSE), K)[0])))
    world.close()
    assert max(errs) < 0.25, errs


@pytest.mark.parametrize("size", [128, 256])
def test_principal_point_is_measured_not_assumed(size):
    """A disc on the optical axis lands on (cx, cy) - one pixel above the naive centre - and the
    focal length is the 90 degree field of view's."""
    K = renderer_intrinsics(size)
    assert K.fx == K.fy == pytest.approx(size / 2)
    world = _empty_world(size)
    got = _disc_centroid(world, np.array([2.0, 0.0, camera_center(POSE)[2]]), 7.0 * 2.0 / K.fx)
    world.close()
    assert np.hypot(got[0] - K.cx, got[1] - K.cy) < 0.2, (got, K)
    naive = size / 2.0  # the ideal pinhole centre in pixel-edge coordinates, which TinyRenderer is not
    assert abs(got[1] - naive) > 0.8, got
