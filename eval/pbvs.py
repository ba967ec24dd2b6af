"""Depth-free position-based visual servoing (PBVS) from the planar essential matrix, as a Controller.

The robot moves in the plane and its camera's axis is horizontal, so the goal camera differs from
the current one by a yaw ``psi`` about the camera's y axis and a translation in the camera's x-z
plane, ``t = (sin phi, 0, cos phi)`` up to scale. With ``gam = phi - psi`` the essential matrix is::

    E = [[0, -cos phi, 0], [cos gam, 0, -sin gam], [0, sin phi, 0]]

and each match ``(a1, b1) -> (a2, b2)`` (normalised image coordinates) gives one linear equation in
``(sin phi, cos phi, cos gam, sin gam)``: ``b1 (sin phi - a2 cos phi) + b2 (a1 cos gam - sin gam) = 0``.
Two degrees of freedom, against the five of a general essential matrix, so three matches are a
sample. ``planar_essential`` fits it robustly: 3-point linear samples (256) ranked by the truncated
Sampson error (MSAC) of 256 random matches, then least squares on all the inliers; a cheirality check (the inliers in front
of both cameras) picks the sign of ``t``.

From the fit, the goal's bearing ``alpha`` in the robot's frame and its heading ``psi`` are known,
but not its distance. That is all the goal-frame unicycle law (K_alpha 1, K_beta -0.3, the
oracle's) needs for the heading change, and every action moves 0.1 m: ``pbvs`` steers by it and
needs no depth at all, where IBVS needs each feature's depth. It does not stop (success ends the
episode); where no model fits (fewer than 6 matches), it keeps its last heading change.

Features are IBVS's (``eval.ibvs``): ``gtdense`` (every ``dense_stride``-th pixel of the GT map),
``corr:RUN`` (the learned estimator's map, read the same way) or keypoints (``sift``, ``orb``,
``akaze``). Method names: ``pbvs`` (= ``pbvs-gtdense``), ``pbvs-sift``, ``pbvs-corr:RUN``, with
options ``@thrPX``, ``@kbetaK``, ``@turnDEG``, ``@strideN``, ``@itersN`` (the RANSAC's samples), on ``corr:RUN`` ``@validP`` (the
estimator's co-visibility threshold, 0.5 by default) and ``@mirror`` (the estimator's map averaged
with that of the mirrored pair, ``lvs.correspondence.mirror_average``), and ``@odo`` / ``@odoSIGMA``: steer by the
fits of the whole episode fused with the robot's odometry (``eval.goalfilter``; SIGMA the fit's
angular noise in degrees, 6 by default) instead of by the last fit alone. ``@gtdepth`` is a
diagnosis, not depth-free: ``planar_pnp`` on the features' GT depth instead of the essential matrix
(is the estimate's failure the ill-conditioned depth-free geometry, or the matches themselves?).
"""

from __future__ import annotations

import math

import numpy as np

from eval.goalfilter import GoalFilter
from eval.ibvs import IBVS
from lvs.controllers import STOP
from lvs.camera import Intrinsics
from lvs.geometry import HEADING_OFFSETS, K_BETA, STEP_FORWARD, unicycle_command

FEATURES = ("gtdense", "sift", "orb", "akaze")
#: defaults: the Sampson threshold in px at 128x128 (scaled with the resolution; 1 px against 0.5
#: and 2 on the 60 val episodes, README "A depth-free classical servo"), the RANSAC samples and the
#: dense stride (chosen for speed: 6.5 ms per fit on one thread), and the largest turn (the action range)
THRESHOLD_PX, ITERATIONS, DENSE_STRIDE, MAX_TURN = 1.0, 256, 2, math.pi / 4
#: matches that rank the RANSAC's hypotheses (a random subset); the least squares uses them all
SCORED = 256
MIN_MATCHES = 6


def _unit_pairs(V: np.ndarray) -> np.ndarray:
    """Rows ``(sin phi, cos phi, cos gam, sin gam)`` with each pair scaled to unit length."""
    a = np.linalg.norm(V[:, :2], axis=1, keepdims=True)
    b = np.linalg.norm(V[:, 2:], axis=1, keepdims=True)
    return np.concatenate([V[:, :2] / np.maximum(a, 1e-12), V[:, 2:] / np.maximum(b, 1e-12)], 1)


def _normalised(px: np.ndarray, K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions ``(N, 2)`` -> normalised image coordinates ``(a, b)``."""
    return (px[:, 0] - K.cx) / K.fx, (px[:, 1] - K.cy) / K.fx


def _msac(n: int, fit, cost, threshold_px: float, iterations: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The robust fit shared by both solvers: ``iterations`` samples of 3 distinct matches, each
    model ``fit(idx)`` (``(H, k)`` match indices -> ``(H, 4)`` models) ranked by its truncated cost
    (``cost(V, i)``: squared px errors ``(H, N)`` of matches ``i``) on ``SCORED`` random matches
    (MSAC), then up to 3 refits on all the inliers. Returns the model and the inlier mask."""
    rng = np.random.default_rng(seed)
    samples = rng.integers(0, n, (iterations, 3))
    while (dup := (samples[:, 0] == samples[:, 1]) | (samples[:, 0] == samples[:, 2]) | (samples[:, 1] == samples[:, 2])).any():
        samples[dup] = rng.integers(0, n, (int(dup.sum()), 3))  # 3 distinct matches per sample
    V = fit(samples)
    ranked = slice(None) if n <= SCORED else rng.choice(n, SCORED, replace=False)  # hypotheses are ranked on a subset
    best = V[int(np.argmin(np.minimum(cost(V, ranked), threshold_px ** 2).sum(1)))]
    inl = cost(best[None])[0] < threshold_px ** 2
    for _ in range(3):  # least squares on the inliers
        if inl.sum() < 4:
            break
        best = fit(np.nonzero(inl)[0][None])[0]
        inl = cost(best[None])[0] < threshold_px ** 2
    return best, inl


def planar_essential(cur: np.ndarray, goal: np.ndarray, K: Intrinsics, threshold_px: float = THRESHOLD_PX,
                     iterations: int = ITERATIONS, seed: int = 0) -> tuple[float, float, int] | None:
    """``(psi, alpha, inliers)`` of matches ``cur -> goal`` (pixel positions ``(N, 2)``): the goal
    camera's yaw relative to the current one (CCW positive), the bearing of its position in the
    current robot frame (left positive), and the number of inliers; None below ``MIN_MATCHES``."""
    n = len(cur)
    if n < MIN_MATCHES:
        return None
    f = K.fx
    (a1, b1), (a2, b2) = _normalised(cur, K), _normalised(goal, K)
    M = np.stack([b1, -b1 * a2, b2 * a1, -b2], 1)

    def sampson(V: np.ndarray, i=slice(None)) -> np.ndarray:  # (H, 4) -> (H, N) squared Sampson error of matches i, px^2
        sp, cp, cg, sg = (V[:, k:k + 1] for k in range(4))
        grad = (cp * b1[i]) ** 2 + (cg * a1[i] - sg) ** 2 + (cg * b2[i]) ** 2 + (sp - cp * a2[i]) ** 2
        return (V @ M[i].T) ** 2 / np.maximum(grad, 1e-12) * f * f

    best, inl = _msac(n, lambda idx: _unit_pairs(np.linalg.svd(M[idx], full_matrices=True)[2][:, -1, :]), sampson,
                      threshold_px, iterations, seed)
    sp, cp, cg, sg = best
    phi, gam = math.atan2(sp, cp), math.atan2(sg, cg)
    psi = math.atan2(math.sin(phi - gam), math.cos(phi - gam))
    R = np.array([[math.cos(psi), 0, math.sin(psi)], [0, 1, 0], [-math.sin(psi), 0, math.cos(psi)]])
    t = np.array([math.sin(phi), 0.0, math.cos(phi)])
    x1 = np.stack([a1, b1, np.ones(n)], 1)[inl] @ R.T  # R x1
    x2 = np.stack([a2, b2, np.ones(n)], 1)[inl]

    def in_front(tt: np.ndarray) -> int:  # z1 from x2 ~ z1 R x1 + t, then both depths positive
        c1, c2 = np.cross(x2, x1), -np.cross(x2, np.broadcast_to(tt, x2.shape))
        z1 = (c1 * c2).sum(1) / np.maximum((c1 * c1).sum(1), 1e-12)
        return int(np.sum((z1 > 0) & (z1 * x1[:, 2] + tt[2] > 0)))

    if in_front(-t) > in_front(t):
        t = -t
    c = -R.T @ t  # the goal camera's centre in the current camera frame (x right, z forward)
    return psi, math.atan2(-c[0], c[2]), int(inl.sum())


def planar_pnp(cur: np.ndarray, goal: np.ndarray, Z: np.ndarray, K: Intrinsics, threshold_px: float = THRESHOLD_PX,
               iterations: int = ITERATIONS, seed: int = 0) -> tuple[float, float, int] | None:
    """``(psi, alpha, inliers)`` as ``planar_essential``, from matches whose current-frame depth ``Z``
    is known: the goal camera's ``x2 = R(psi) x1 + t`` with ``t = (tx, 0, tz)``. Each match's
    horizontal coordinate gives one linear equation in ``(cos psi, sin psi, tx, tz)``:
    ``c (X - a2 Z) + s (Z + a2 X) + tx - a2 tz = 0``, so three matches are a sample (the null vector,
    scaled to ``c^2 + s^2 = 1`` and signed so that the points lie in front of the goal camera);
    ranked by the reprojection error in the goal image (both coordinates), refit on the inliers."""
    n = len(cur)
    if n < MIN_MATCHES:
        return None
    f = K.fx
    (a1, b1), (a2, b2) = _normalised(cur, K), _normalised(goal, K)
    X, Y = a1 * Z, b1 * Z
    A = np.stack([X - a2 * Z, Z + a2 * X, np.ones(n), -a2], 1)

    def solve(idx: np.ndarray) -> np.ndarray:  # (H, k) match indices -> (H, 4) null vectors, c^2 + s^2 = 1, in front
        v = np.linalg.svd(A[idx], full_matrices=True)[2][:, -1, :]
        v = v / np.maximum(np.linalg.norm(v[:, :2], axis=1, keepdims=True), 1e-12)
        zf = -v[:, 1:2] * X + v[:, 0:1] * Z + v[:, 3:4]  # (H, N) depth in the goal camera
        return v * np.where(np.median(zf, 1, keepdims=True) < 0, -1.0, 1.0)

    def err2(v: np.ndarray, i=slice(None)) -> np.ndarray:  # (H, 4) -> (H, N) squared reprojection error, px^2
        c, s, tx, tz = (v[:, k:k + 1] for k in range(4))
        zf = -s * X[i] + c * Z[i] + tz
        bad = zf <= 1e-3
        zf = np.maximum(zf, 1e-3)
        e = ((c * X[i] + s * Z[i] + tx) / zf - a2[i]) ** 2 + (Y[i] / zf - b2[i]) ** 2
        return np.where(bad, 1e6, e * f * f)

    best, inl = _msac(n, solve, err2, threshold_px, iterations, seed)
    c, s, tx, tz = best
    psi = math.atan2(s, c)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    ctr = -R.T @ np.array([tx, 0.0, tz])
    return psi, math.atan2(-ctr[0], ctr[2]), int(inl.sum())


class PBVS(IBVS):
    """Depth-free PBVS on IBVS's feature sources (see the module docstring)."""

    def __init__(self, features: str = "gtdense", threshold_px: float = THRESHOLD_PX, k_beta: float = K_BETA,
                 max_turn: float = MAX_TURN, dense_stride: int = DENSE_STRIDE, iterations: int = ITERATIONS,
                 seed: int = 0, corr_run: str | None = None, valid: float = 0.5, odo_sigma: float | None = None,
                 mirror: bool = False, pnp_depth: str | None = None):
        if features not in FEATURES + ("corr",):
            raise ValueError(f"unknown PBVS features {features!r}; use one of {', '.join(FEATURES)} or corr")
        super().__init__(features, pnp_depth or "nodepth", seed=seed, dense_stride=dense_stride, max_turn=max_turn,
                         corr_run=corr_run, corr_threshold=valid, corr_mirror=mirror)
        self.threshold_px, self.k_beta, self.iterations = threshold_px, k_beta, iterations
        self.name = "pbvs-" + (features if features != "corr" else f"corr:{corr_run}")
        self._turn = 0.0
        self.last_fit: tuple[float, float, int] | None = None
        self.pnp_depth = pnp_depth  # @gtdepth: a planar PnP on the features' depth instead of the essential matrix
        self.filter = GoalFilter(odo_sigma) if odo_sigma is not None else None  # @odo: fuse the fits over the episode

    def reset(self, episode) -> None:
        super().reset(episode)
        self._turn = 0.0
        if self.filter is not None:
            self.filter.reset()

    def command(self, obs: dict) -> tuple[float, float]:
        cur, goal = self.matches(obs)
        n = obs["rgb"].shape[0]
        if self.pnp_depth is not None:
            self.last_fit = planar_pnp(cur, goal, self._depths(obs, cur), self.K, self.threshold_px * n / 128,
                                       self.iterations, self.seed)
        else:
            self.last_fit = planar_essential(cur, goal, self.K, self.threshold_px * n / 128, self.iterations, self.seed)
        if self.filter is not None and self.last_fit is not None:
            self.filter.update(self.last_fit[1], self.last_fit[0])
        est = self.filter.estimate() if self.filter is not None else None
        if est is not None:
            alpha, psi = est
            self._turn = unicycle_command((0.0, 0.0, 0.0), (math.cos(alpha), math.sin(alpha), psi), k_beta=self.k_beta,
                                          max_turn=self.max_turn)[1]
        elif self.last_fit is not None:
            psi, alpha, _ = self.last_fit
            target = (math.cos(alpha), math.sin(alpha), psi)  # unit distance: the law's turn needs only the angles
            self._turn = unicycle_command((0.0, 0.0, 0.0), target, k_beta=self.k_beta, max_turn=self.max_turn)[1]
        return STEP_FORWARD, self._turn

    def act(self, observation: dict, info: dict):
        a = super().act(observation, info)
        if self.filter is not None and a != STOP:  # the odometry of the step about to be executed (PBVS acts by action index)
            self.filter.move(STEP_FORWARD, HEADING_OFFSETS[int(a)])
        return a


def bench_pbvs(resolution: int = 128, reps: int = 30, seed: int = 0) -> dict:
    """``lvs benchmark``'s ``pbvs`` block: ms per step of the planar-essential fit and of the whole
    ``PBVS.command`` on the GT map of real rendered pairs (a curve of 0.5-1.5 m in the default train
    scene), on one thread; the match count is that of the map at the default stride. The estimator's
    own ms per pair is the ``corr`` block's."""
    import time

    from lvs.env import ServoNavEnv
    from lvs.episodes import Episode
    from lvs.geometry import step_pose
    from lvs.proc import use_servo_threads

    env = ServoNavEnv(scenes="train", resolution=resolution)
    sid = env.scene_ids[0]
    scene = env.world_for(sid).scene
    rng = np.random.default_rng(seed)
    ctrl, fit_ms, step_ms, matches = PBVS("gtdense"), [], [], []
    threads = use_servo_threads()
    try:
        while len(step_ms) < reps:
            start = scene.sample_open_pose(rng, 0.6, 2.0)
            goal = start
            for a in rng.integers(2, 5, int(rng.integers(5, 15))):
                goal = step_pose(goal, int(a))
            obs, _ = env.reset(options={"episode": Episode(sid, start, goal)})
            ctrl.reset(env.episode)
            ctrl.act(obs, {})  # sets K
            cur, tgt = ctrl.matches(obs)
            if len(cur) < MIN_MATCHES:
                continue
            t0 = time.perf_counter()
            planar_essential(cur, tgt, ctrl.K)
            t1 = time.perf_counter()
            ctrl.command(obs)
            step_ms.append((time.perf_counter() - t1) * 1e3)
            fit_ms.append((t1 - t0) * 1e3)
            matches.append(len(cur))
    finally:
        env.close()
        import torch

        torch.set_num_threads(threads)
    return {"fit_ms_median": round(float(np.median(fit_ms)), 2), "command_ms_median": round(float(np.median(step_ms)), 2),
            "matches_median": int(np.median(matches)), "pairs": reps, "resolution": resolution}
