"""Classical image-based visual servoing (IBVS) for the planar robot, as a Controller.

Camera velocity ``[v_x, v_z, omega_y]`` (OpenCV camera frame); the robot can move forward (``v_z``)
and turn (``omega_y``, about the camera's downward y axis, so a CCW robot turn is ``-omega_y``).
The interaction matrix of an image point (u, v) at depth Z, with (u0, v0) the principal point:

    [[-f/Z, (u-u0)/Z, -(f + (u-u0)^2/f)],
     [0,    (v-v0)/Z, -(u-u0)(v-v0)/f]]

The lateral column is dropped (no side motion). Control law: ``[v_z, omega_y] = -gain * L^+ (s - s*)``
over the stacked points, with ``s`` the current and ``s*`` the goal image positions of the matched
features, ``L`` taken at the current features and depths. Without depth only the omega column is used
and ``v = 0.1`` m/step.

Execution as a discrete action, as the authors' IBVS ("executed as one unicycle step"): the command
is per step, so the step's heading change is ``theta_dot * 1 step``, clipped to [-pi/4, pi/4], and
the nearest of the 7 heading offsets is taken; the robot then moves its fixed 0.1 m (the commanded
``v`` only enters through the least-squares coupling with omega). Measured on the first 30
paper-test episodes, this beat reading the command as a curvature (53% vs. 20% success with gt4). Stopping rule: IBVS stops (``STOP``) when the RMS feature error is
below 5 px at 256x256 (scaled with the resolution) or fewer than 4 features are matched (the views no
longer overlap) - the episode then ends, a failure unless the robot is already within 0.2 m.
"""

from __future__ import annotations

import math
import zlib

import numpy as np

from lvs.camera import Intrinsics
from lvs.controllers import STOP, Explanation
from lvs.sources import KEYPOINTS, KeypointMatcher
from lvs.geometry import HEADING_OFFSETS, STEP_FORWARD

FEATURES = ("gt4", "gtdense", "sift", "orb", "akaze")
DEPTHS = ("gtdepth", "constdepth", "noisydepth", "nodepth")
CONST_DEPTH = 4.0
NOISY_DEPTH_SIGMA = 0.5


def interaction_matrix(uv: np.ndarray, Z: np.ndarray, K: Intrinsics) -> np.ndarray:
    """Stacked ``(2N, 3)`` planar interaction matrix for columns ``[v_x, v_z, omega_y]``."""
    f = K.fx
    x = uv[:, 0] - K.cx
    y = uv[:, 1] - K.cy
    L = np.zeros((2 * len(uv), 3))
    L[0::2, 0] = -f / Z
    L[0::2, 1] = x / Z
    L[0::2, 2] = -(f + x * x / f)
    L[1::2, 1] = y / Z
    L[1::2, 2] = -x * y / f
    return L


def _nms_top(points: np.ndarray, score: np.ndarray, k: int, min_dist: float) -> np.ndarray:
    order = np.argsort(-score)
    keep: list[int] = []
    for i in order:
        if all(np.hypot(*(points[i] - points[j])) >= min_dist for j in keep):
            keep.append(i)
            if len(keep) == k:
                break
    return np.asarray(keep, dtype=int)


class IBVS:
    """IBVS with a chosen feature source and depth source (see module docstring)."""

    def __init__(self, features: str = "gt4", depth: str = "gtdepth", gain: float = 0.25, seed: int = 0,
                 dense_stride: int = 4):
        if features not in FEATURES:
            raise ValueError(f"unknown IBVS features {features!r}; use one of {', '.join(FEATURES)}")
        if depth not in DEPTHS:
            raise ValueError(f"unknown IBVS depth {depth!r}; use one of {', '.join(DEPTHS)}")
        self.features, self.depth, self.gain = features, depth, gain
        self.name = f"ibvs-{features}-{depth}"
        self.seed = seed
        self.dense_stride = dense_stride
        self.K: Intrinsics | None = None
        self._matcher = KeypointMatcher(features) if features in KEYPOINTS else None
        self._values = np.zeros(len(HEADING_OFFSETS), dtype=np.float32)

    def reset(self, episode) -> None:
        self.rng = np.random.default_rng([self.seed, zlib.crc32(episode.scene.encode())])  # hash() is salted per process
        self.reset_goal()

    def reset_goal(self) -> None:
        """Forget the goal image's keypoints (detected once per goal)."""
        if self._matcher is not None:
            self._matcher.reset_goal()

    def explain(self) -> Explanation:
        return Explanation(self._values.copy())

    # ------------------------------------------------------------------ features
    def matches(self, obs: dict) -> tuple[np.ndarray, np.ndarray]:
        """Current and goal pixel positions ``(N, 2)`` of the matched features."""
        cmap = obs["correspondence"]
        n = cmap.shape[0]
        if self.features in ("gt4", "gtdense"):
            v, u = np.nonzero(cmap[..., 2] > 0.5)
            if self.features == "gtdense":
                keep = (u % self.dense_stride == 0) & (v % self.dense_stride == 0)
                u, v = u[keep], v[keep]
            cur = np.stack([u, v], 1).astype(float)
            goal = cur + cmap[v, u, :2]
            if self.features == "gt4" and len(cur) > 4:
                mag = np.hypot(cmap[v, u, 0], cmap[v, u, 1])
                sel = _nms_top(cur, mag, 4, min_dist=n / 16)
                cur, goal = cur[sel], goal[sel]
            return cur, goal
        return self._matcher.match(obs["rgb"], obs["goal_rgb"])

    def _depths(self, obs: dict, cur: np.ndarray) -> np.ndarray:
        if self.depth == "constdepth":
            return np.full(len(cur), CONST_DEPTH)
        n = obs["depth"].shape[0]
        ui = np.clip(np.rint(cur[:, 0]).astype(int), 0, n - 1)
        vi = np.clip(np.rint(cur[:, 1]).astype(int), 0, n - 1)
        z = obs["depth"][vi, ui].astype(float)
        if self.depth == "noisydepth":
            z = np.maximum(z + self.rng.normal(0.0, NOISY_DEPTH_SIGMA, len(z)), 0.1)
        return z

    # ------------------------------------------------------------------ control
    def command(self, obs: dict) -> tuple[float, float] | None:
        """``(v, theta_dot)`` for the robot, or None when IBVS stops."""
        cur, goal = self.matches(obs)
        n = obs["rgb"].shape[0]
        if len(cur) < 4:
            return None
        err = (cur - goal).reshape(-1)
        if math.sqrt(float(np.mean(np.sum((cur - goal) ** 2, 1)))) < 5.0 * n / 256:
            return None
        K = self.K
        if self.depth == "nodepth":
            L = interaction_matrix(cur, np.ones(len(cur)), K)[:, 2:3]
            w = float(-self.gain * (np.linalg.pinv(L) @ err)[0])
            return STEP_FORWARD, -w
        L = interaction_matrix(cur, self._depths(obs, cur), K)[:, 1:3]
        vz, w = -self.gain * (np.linalg.pinv(L) @ err)
        return float(vz), float(-w)

    def act(self, observation: dict, info: dict) -> int:
        if self.K is None or self.K.width != observation["rgb"].shape[1]:
            from lvs.camera import renderer_intrinsics

            self.K = renderer_intrinsics(observation["rgb"].shape[1])
        cmd = self.command(observation)
        if cmd is None:
            return STOP
        _, th_dot = cmd
        dtheta = float(np.clip(th_dot, -math.pi / 4, math.pi / 4))
        offs = np.asarray(HEADING_OFFSETS)
        self._values = -np.abs(offs - dtheta).astype(np.float32)
        return int(np.argmax(self._values))
