"""Classical image-based visual servoing (IBVS) for the planar robot, as a Controller, executed as
the authors' code does (GMU-vision-robotics/View-Invariant-Visual-Servoing-for-Navigation,
``visual_servoing/util_visual_servoing.py``).

1. **Features.** ``gt4``: the ground-truth correspondences of a grid of pixels - the authors' is
   7 x 7, at 256x256 the first point 31 px in, spacing 32 px, so every feature keeps a margin from
   the border; scaled to the resolution - the 4 with the largest L1 offset (our default grid is
   denser: see ``GAIN`` below); ``gtdense``: every 4th valid pixel of the GT map;
   ``sift`` / ``orb`` / ``akaze``: keypoints matched between the current and the goal image;
   ``corr:RUN``: every 4th pixel the learned estimator (``lvs.corrnet``) marks valid, read from its
   map of the two images as ``gtdense`` reads the GT map (the paper's LearnedCorr row).
2. **Control law.** The camera velocity ``[v_x, v_z, omega_y]`` (OpenCV camera frame: x right, y down,
   z forward) is ``v_c = -gain L^+ (s - s*)`` over the stacked points, with the planar interaction
   matrix of a point (u, v) at depth Z, (u0, v0) the principal point::

       [[-f/Z, (u-u0)/Z, -(f + (u-u0)^2/f)],
        [0,    (v-v0)/Z, -(u-u0)(v-v0)/f]]

   A CCW robot turn is ``-omega_y`` (the camera's y axis points down).
3. **Execution.** ``(v_x, v_z, -omega_y)`` is a *virtual target pose* relative to the robot: ``v_z``
   ahead, ``v_x`` to the right, the heading turned by ``-omega_y``. The robot takes one step toward it
   with the goal-frame unicycle law (K_alpha 1, K_beta -0.3, ``v = min(0.5 rho, 0.1)``, omega clipped
   to +-pi/4 by the authors, +-pi/15 by default here): snapped to the nearest of the 7 actions (0.1 m each; the default), or as a continuous
   step of length ``v`` (``continuous``, for comparison).
4. **Stopping.** IBVS stops (``STOP``) when the mean squared point error is below 25 px^2 at 256x256
   (scaled with the resolution) or when no feature matches; the authors also stop when the law's
   ``v`` falls below 0.02 m (``min_v``; off by default, chosen on val).

Without depth (``nodepth``) only omega is computed, from the rotation column (gain 0.5, stopping
below 500 px^2 at 256x256, as the authors), and the robot moves 0.1 m per step. The other depth
sources: ``gtdepth``, ``constdepth`` (4 m), ``noisydepth`` (GT + N(0, 0.5 m)).
"""

from __future__ import annotations

import math
import zlib

import numpy as np

from lvs.camera import Intrinsics
from lvs.controllers import STOP, Explanation, Motion
from lvs.geometry import HEADING_OFFSETS, nearest_action, unicycle_command
from lvs.sources import KEYPOINTS, KeypointMatcher

FEATURES = ("gt4", "gtdense", "sift", "orb", "akaze")
DEPTHS = ("gtdepth", "constdepth", "noisydepth", "nodepth")
CONST_DEPTH = 4.0
NOISY_DEPTH_SIGMA = 0.5
#: the authors' settings, at 256x256 where they are in pixels (their gain 0.25, their stop on a
#: unicycle step below 0.02 m and their +-pi/4 turns: ``ibvs@grid7@margin31@gain0.25@minv0.02@turn45``)
GAIN_NODEPTH = 0.5
STOP_MSE_PX2, STOP_MSE_NODEPTH_PX2 = 25.0, 500.0
GRID_MARGIN_PX, GRID_POINTS = 31, 7
#: our defaults, chosen on the validation split (180 episodes of `lvs datagen --split val --seed 1`,
#: README "IBVS"): a denser 49 x 49 grid 15 px in from the border and gain 0.15 (81.1% there, the
#: authors' 7 x 7 grid, 31 px, gain 0.25: 65.6%), and no stop on a short step toward the virtual
#: target (``min_v`` 0: the same 81.1% with GT depth, 46.1% instead of 20.6% with noisy depth, where
#: one near-zero depth shrinks the whole translation), and turns of at most 12 degrees per step
#: (``max_turn`` pi/15, the gentlest turning action: 92.2% there, 81.1% at the authors' pi/4, whose
#: hard turns swing the view off the goal's features); the image-error stopping rule is theirs
GAIN, DEFAULT_GRID, DEFAULT_MARGIN_PX, DEFAULT_MIN_V, DEFAULT_MAX_TURN = 0.15, 49, 15.0, 0.0, math.pi / 15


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


def camera_velocity(cur: np.ndarray, goal: np.ndarray, Z: np.ndarray, K: Intrinsics, gain: float = GAIN) -> np.ndarray:
    """``[v_x, v_z, omega_y] = -gain L^+ (s - s*)`` for current / goal pixel positions ``(N, 2)``."""
    return -gain * (np.linalg.pinv(interaction_matrix(cur, Z, K)) @ (cur - goal).reshape(-1))


def virtual_target(vx: float, vz: float, omega_y: float) -> tuple[float, float, float]:
    """The camera velocity as a target pose in the robot's frame (x forward, y left, heading CCW):
    ``v_z`` ahead, ``v_x`` to the right, turned by ``-omega_y``."""
    return (vz, -vx, -omega_y)


def grid_pixels(resolution: int, margin_px: float = GRID_MARGIN_PX, points: int = GRID_POINTS) -> np.ndarray:
    """The authors' feature grid - 7 x 7, ``margin_px`` in from the border, 32 px apart at 256x256 -
    scaled to ``resolution`` (``points`` per side for a denser one): ``(points^2, 2)`` integer pixel
    positions (u, v), each pixel once (a dense grid at a low resolution repeats pixels)."""
    g = np.unique(np.floor(np.linspace(margin_px, 254 - margin_px, points) * resolution / 256.0).astype(int))
    u, v = np.meshgrid(g, g)
    return np.stack([u.ravel(), v.ravel()], 1)


class IBVS:
    """IBVS with a feature source and a depth source (see the module docstring)."""

    def __init__(self, features: str = "gt4", depth: str = "gtdepth", gain: float | None = None, seed: int = 0,
                 dense_stride: int = 4, continuous: bool = False, stop_mse: float | None = None,
                 margin_px: float = DEFAULT_MARGIN_PX, grid: int = DEFAULT_GRID, min_v: float = DEFAULT_MIN_V,
                 max_turn: float = DEFAULT_MAX_TURN, median_depth: bool | None = None, corr_run: str | None = None,
                 corr_threshold: float = 0.5, corr_mirror: bool = False):
        self._estimator = None
        self.corr_threshold = float(corr_threshold)  # corr: the estimator's co-visibility threshold (PBVS's @validP)
        self.corr_mirror = bool(corr_mirror)  # corr: test-time mirror augmentation of the estimate (PBVS's @mirror)
        if features == "corr":
            from lvs.corrnet import read_config

            read_config(corr_run, "IBVS features corr:")  # a run that is not an estimator fails here
            self.corr_run = corr_run
        elif features not in FEATURES:
            raise ValueError(f"unknown IBVS features {features!r}; use one of {', '.join(FEATURES)}")
        if depth not in DEPTHS:
            raise ValueError(f"unknown IBVS depth {depth!r}; use one of {', '.join(DEPTHS)}")
        self.features, self.depth = features, depth
        self.gain = gain if gain is not None else (GAIN_NODEPTH if depth == "nodepth" else GAIN)
        self.stop_mse = stop_mse if stop_mse is not None else (STOP_MSE_NODEPTH_PX2 if depth == "nodepth" else STOP_MSE_PX2)
        self.continuous, self.margin_px, self.grid, self.min_v = continuous, margin_px, int(grid), min_v
        self.max_turn = max_turn
        # one median depth for all features: chosen on val for noisy depth only (81.1% vs. 45.0%
        # per point; with GT depth per point is better, 92.2% vs. 79.4%)
        self.median_depth = (depth == "noisydepth") if median_depth is None else median_depth
        self.name = f"ibvs-{features if features != 'corr' else 'corr:' + str(corr_run)}-{depth}"
        self.seed = seed
        self.dense_stride = dense_stride
        self.K: Intrinsics | None = None
        self._matcher = KeypointMatcher(features) if features in KEYPOINTS else None
        self._values = np.zeros(len(HEADING_OFFSETS), dtype=np.float32)
        self._cmap: np.ndarray | None = None  # corr: the estimator's last map (for explain() and the videos)

    def reset(self, episode) -> None:
        self.rng = np.random.default_rng([self.seed, zlib.crc32(episode.scene.encode())])  # hash() is salted per process
        self._cmap = None
        self.reset_goal()

    def reset_goal(self) -> None:
        """Forget the goal image's keypoints (detected once per goal)."""
        if self._matcher is not None:
            self._matcher.reset_goal()

    def explain(self) -> Explanation:
        return Explanation(self._values.copy(), self._cmap)

    # ------------------------------------------------------------------ features
    def matches(self, obs: dict) -> tuple[np.ndarray, np.ndarray]:
        """Current and goal pixel positions ``(N, 2)`` of the matched features."""
        if self.features not in ("gt4", "gtdense", "corr"):
            return self._matcher.match(obs["rgb"], obs["goal_rgb"])
        if self.features == "corr":
            if self._estimator is None:
                from lvs.estimator import Estimator

                self._estimator = Estimator(self.corr_run, obs["rgb"].shape[0], what="IBVS features corr:",
                                            threshold=self.corr_threshold)
            cmap = self._cmap = self._estimator.estimate(obs["rgb"], obs["goal_rgb"], mirror=self.corr_mirror)
        else:
            cmap = obs["correspondence"]
        if self.features == "gt4":
            u, v = grid_pixels(cmap.shape[0], self.margin_px, self.grid).T
            keep = cmap[v, u, 2] > 0.5
            u, v = u[keep], v[keep]
        else:
            v, u = np.nonzero(cmap[..., 2] > 0.5)
            keep = (u % self.dense_stride == 0) & (v % self.dense_stride == 0)
            u, v = u[keep], v[keep]
        cur = np.stack([u, v], 1).astype(float)
        off = cmap[v, u, :2].astype(float)
        if self.features == "gt4" and len(cur) > 4:
            top = np.argsort(np.abs(off).sum(1), kind="stable")[-4:]  # the 4 largest L1 offsets
            cur, off = cur[top], off[top]
        return cur, cur + off

    def _depths(self, obs: dict, cur: np.ndarray) -> np.ndarray:
        if self.depth == "constdepth":
            return np.full(len(cur), CONST_DEPTH)
        n = obs["depth"].shape[0]
        ui = np.clip(np.rint(cur[:, 0]).astype(int), 0, n - 1)
        vi = np.clip(np.rint(cur[:, 1]).astype(int), 0, n - 1)
        z = obs["depth"][vi, ui].astype(float)
        if self.depth == "noisydepth":
            z = np.maximum(z + self.rng.normal(0.0, NOISY_DEPTH_SIGMA, len(z)), 0.1)
        if self.median_depth:  # one depth for every feature: robust to a single bad reading
            z = np.full(len(z), float(np.median(z)))
        return z

    # ------------------------------------------------------------------ control
    def command(self, obs: dict) -> tuple[float, float] | None:
        """The step's ``(v, heading change)`` in metres and radians, or None when IBVS stops."""
        cur, goal = self.matches(obs)
        n = obs["rgb"].shape[0]
        if len(cur) == 0:
            return None
        if float(np.mean(np.sum((cur - goal) ** 2, 1))) < self.stop_mse * (n / 256.0) ** 2:
            return None
        if self.depth == "nodepth":  # omega only, from the rotation column; v = 0.1 m
            L = interaction_matrix(cur, np.ones(len(cur)), self.K)[:, 2:3]
            w_y = float(-self.gain * (np.linalg.pinv(L) @ (cur - goal).reshape(-1))[0])
            return 0.1, float(np.clip(-w_y, -self.max_turn, self.max_turn))
        vx, vz, w_y = camera_velocity(cur, goal, self._depths(obs, cur), self.K, self.gain)
        v, w = unicycle_command((0.0, 0.0, 0.0), virtual_target(vx, vz, w_y), max_turn=self.max_turn)
        return None if v < self.min_v else (v, w)

    def act(self, observation: dict, info: dict):
        if self.K is None or self.K.width != observation["rgb"].shape[1]:
            from lvs.camera import renderer_intrinsics

            self.K = renderer_intrinsics(observation["rgb"].shape[1])
        cmd = self.command(observation)
        if cmd is None:
            return STOP
        v, dtheta = cmd
        self._values = -np.abs(np.asarray(HEADING_OFFSETS) - dtheta).astype(np.float32)
        return Motion(v, dtheta) if self.continuous else nearest_action(dtheta)
