"""A robust, odometry-aided filter of the goal's pose for depth-free PBVS (``pbvs...@odo``).

Each step's planar-essential fit (``eval.pbvs.planar_essential``) gives the goal's bearing
``alpha`` and relative heading ``psi`` from the two images alone, and with a learned estimator's
map many single fits are wrong (README "Servoing from images alone": about half the frames give a
bearing more than 10 degrees off). The robot, though, knows the motions it commanded: each step
rotates by the executed heading offset, then moves 0.1 m. In the frame of the episode's first pose
(the *odometry frame*) the goal is a fixed pose ``(gx, gy, g_theta)``, so every fit is one more
measurement of the same thing, and the bearings taken from different places triangulate its
position (its distance included, which no single fit has).

The posterior is kept on grids, as a histogram filter (no sampling, so deterministic):

- the position ``(gx, gy)`` on a square grid (``cell`` m, within ``radius`` m of the start);
- the heading ``g_theta`` on ``bins`` bins of the circle, independently of the position.

A fit's likelihood is a mixture of a von Mises density of width ``sigma`` about the measured angle
and a uniform outlier share ``outlier``, so a wrong fit flattens the posterior a little instead of
moving it. The command then uses the posterior's *mode* of the bearing seen from the current pose
(the marginal over the position grid, binned) and of the heading, each refined by the circular mean
of its ``window`` about the mode.

The odometry here is the commanded motion, which the simulator executes exactly; on a robot it would
be wheel odometry, whose drift over an episode's few metres is small against the fits' errors.
"""

from __future__ import annotations

import math

import numpy as np

from lvs.geometry import move_pose, wrap

SIGMA_DEG, OUTLIER, RADIUS, CELL, BINS, WINDOW_DEG = 6.0, 0.5, 6.0, 0.05, 360, 10.0
#: GoalMemory(fuse=True) weighs a placement by the co-visible share over its read distance squared, floored here (m)
FUSE_RHO_FLOOR = 0.2


class GoalFilter:
    """Histogram filter of a static goal pose in the odometry frame (see the module docstring)."""

    def __init__(self, sigma_deg: float = SIGMA_DEG, outlier: float = OUTLIER, radius: float = RADIUS,
                 cell: float = CELL, bins: int = BINS, window_deg: float = WINDOW_DEG):
        if not (sigma_deg > 0 and 0 <= outlier < 1 and radius > 0 and cell > 0 and bins >= 8):
            raise ValueError(f"GoalFilter needs sigma > 0, 0 <= outlier < 1, radius, cell > 0, bins >= 8; got "
                             f"{sigma_deg}, {outlier}, {radius}, {cell}, {bins}")
        self.kappa = 1.0 / math.radians(sigma_deg) ** 2
        self.outlier = float(outlier)
        c = np.arange(-radius + cell / 2, radius, cell)
        gx, gy = np.meshgrid(c, c, indexing="ij")
        inside = gx ** 2 + gy ** 2 <= radius ** 2
        self.gx, self.gy = gx[inside], gy[inside]
        self.headings = (np.arange(bins) + 0.5) * (2 * math.pi / bins) - math.pi
        self.bins, self.window = int(bins), math.radians(window_deg)
        self.reset()

    def reset(self) -> None:
        self.pose = (0.0, 0.0, 0.0)
        self.log_pos = np.zeros(self.gx.shape)
        self.log_head = np.zeros(self.bins)
        self.updates = 0
        self._cached_pose: tuple | None = None

    def move(self, forward: float, heading_offset: float) -> None:
        """The robot executed a step: rotate by ``heading_offset``, then ``forward`` m (as ``move_pose``)."""
        self.pose = move_pose(self.pose, forward, heading_offset)

    def _log_like(self, d: np.ndarray) -> np.ndarray:
        """Log of the robust angular likelihood of errors ``d`` (rad; any multiple of 2 pi)."""
        k = self.kappa
        inlier = (1 - self.outlier) * math.sqrt(k / (2 * math.pi)) * np.exp(k * (np.cos(d) - 1.0))
        return np.log(inlier + self.outlier / (2 * math.pi))

    def _bearings(self) -> np.ndarray:
        """Each cell's bearing from the current pose (computed once per pose: update, then estimate)."""
        if self._cached_pose != self.pose:
            x, y, th = self.pose
            self._cached = np.arctan2(self.gy - y, self.gx - x) - th
            self._cached_pose = self.pose
        return self._cached

    def update(self, alpha: float, psi: float, rho: float | None = None, valid: float | None = None) -> None:
        """One fit: the goal's bearing ``alpha`` and relative heading ``psi`` from the current pose
        (the reading's distance ``rho`` and the map's co-visible share ``valid``, which the same call
        gives :class:`GoalMemory`, are not used here)."""
        self.log_pos += self._log_like(self._bearings() - alpha)
        self.log_head += self._log_like(self.headings - (self.pose[2] + psi))
        self.updates += 1

    def _mode(self, angles: np.ndarray, weights: np.ndarray) -> float:
        """The circular mode of weighted ``angles``: the heaviest bin, refined by the weighted
        circular mean of the angles within ``window`` of it."""
        width = 2 * math.pi / self.bins
        idx = np.floor((np.mod(angles + math.pi, 2 * math.pi)) / width).astype(np.int64) % self.bins
        hist = np.bincount(idx, weights=weights, minlength=self.bins)
        k = max(1, int(round(self.window / width)))
        smooth = sum(np.roll(hist, s) for s in range(-k, k + 1))  # the window's mass about each bin
        centre = (int(np.argmax(smooth)) + 0.5) * width - math.pi
        near = np.cos(angles - centre) >= math.cos(self.window)
        w = weights * near
        return math.atan2(float((w * np.sin(angles)).sum()), float((w * np.cos(angles)).sum()))

    def estimate(self) -> tuple[float, float] | None:
        """``(alpha, psi)`` of the posterior's modes in the current robot frame; None before any update."""
        if self.updates == 0:
            return None
        p = np.exp(self.log_pos - self.log_pos.max())
        alpha = self._mode(self._bearings(), p)
        h = np.exp(self.log_head - self.log_head.max())
        psi = self._mode(self.headings - self.pose[2], h)
        return alpha, psi

    def position(self) -> tuple[float, float]:
        """The posterior's most likely cell for the goal's position in the odometry frame (a diagnostic)."""
        i = int(np.argmax(self.log_pos))
        return float(self.gx[i]), float(self.gy[i])



class GoalMemory:
    """Dead reckoning where a single reading is not to be trusted (``RUN@commitR`` and ``RUN@keepV``
    of a pose regressor).

    - ``commit``: near the goal a single view says little about where the goal is (the baseline is
      small against the scene's depth), and the regressor, read there, mostly says "ahead" while the
      robot passes by it (docs/images-only-history.md, session 33).
    - ``keep``: where the estimator finds little of the goal view in the current image (the map's
      co-visible share below ``keep``), the goal has mostly left the field of view and the reading's
      bearing is a guess (a median error of 94 degrees below a 10% share, session 33).

    Each trusted reading places the goal in the odometry frame (the current pose, then the predicted
    ``rho`` along ``alpha``); on an untrusted one the robot steers toward the mean of the last ``k``
    placements instead of the reading (the first reading is placed whatever it says).

    - ``reach`` (``@reachR``): a placement the robot has come within ``reach`` m of without
      succeeding is spent. Where the goal never shows (a co-visible share below ``keep`` all along),
      the robot would otherwise drive to the first reading's placement and circle it until the
      episode times out (16 of the 47 val timeouts of session 37's ensemble). Instead the memory is
      cleared and the current reading is followed and placed, as the first one is.
    - ``search`` (``@searchN``, with ``reach``): before a reached placement is spent, the robot
      turns at its sharpest for up to ``N`` doubted steps (8 steps of 45 degrees are one full
      circle), toward the side the reading points to, to look around for the goal; a reading it
      trusts ends the search. ``@reach`` alone follows the reading at once, and loses episodes the
      memory-only servo won by circling near the placement (session 39).
    - ``fuse`` (``@fuse``): the robot steers toward the mean of all the placements since the memory
      was last cleared, each weighted by the map's co-visible share over the squared read distance
      (floored at 0.2 m), on trusted readings as well as doubted ones, instead of following each
      reading. Near the goal in the flat-shaded rooms the readings' bearings contradict each other
      from step to step, and the robot chatters between its sharpest turns (session 43)."""

    def __init__(self, commit: float | None = None, k: int = 3, keep: float | None = None, reach: float | None = None,
                 search: int | None = None, fuse: bool = False):
        if not ((commit is None or commit > 0) and (keep is None or 0 < keep < 1) and k >= 1 and (commit, keep) != (None, None)
                and (reach is None or reach > 0) and (search is None or (reach is not None and int(search) == search >= 1))):
            raise ValueError(f"GoalMemory needs commit > 0 and/or 0 < keep < 1, k >= 1, reach > 0 and an integer search >= 1 "
                             f"with reach; got {commit}, {keep}, {k}, {reach}, {search}")
        self.commit, self.keep, self.k, self.reach = commit, keep, int(k), reach
        self.search = None if search is None else int(search)
        self.fuse = bool(fuse)
        self.reset()

    def reset(self) -> None:
        self.pose = (0.0, 0.0, 0.0)
        self.points: list[tuple[float, float, float, float]] = []  # (x, y, goal heading, @fuse's weight) in the odometry frame
        self.reading: tuple[float, float] | None = None
        self.committed = False  # the last update steered by the memory
        self.turned = 0  # @search: the doubted steps turned so far at the reached placement
        self.side = 1.0  # and the side turned to

    def move(self, forward: float, heading_offset: float) -> None:
        self.pose = move_pose(self.pose, forward, heading_offset)

    def update(self, alpha: float, psi: float, rho: float | None = None, valid: float | None = None) -> None:
        x, y, th = self.pose
        self.reading = (alpha, psi)
        doubt = ((self.commit is not None and rho is not None and rho < self.commit)
                 or (self.keep is not None and valid is not None and valid < self.keep))
        if not doubt:
            self.turned = 0
        elif self.turned or (self.points and self.reach is not None and math.dist(self._placed()[:2], (x, y)) < self.reach):
            # the robot is where the memory put the goal, and the goal is not there: look around, then spend it
            if self.search is not None and self.turned < self.search:
                self.side = self.side if self.turned else (1.0 if alpha >= 0 else -1.0)
                self.turned += 1
                self.committed = True
                return
            self.points.clear()
            self.turned = 0
        self.committed = doubt and bool(self.points)
        if not self.committed and rho is not None:
            w = (1.0 if valid is None else max(float(valid), 1e-6)) / max(rho, FUSE_RHO_FLOOR) ** 2  # @fuse's weight
            self.points.append((x + rho * math.cos(th + alpha), y + rho * math.sin(th + alpha), th + psi, w))

    def estimate(self) -> tuple[float, float] | None:
        if self.reading is None:
            return None
        if not self.committed and not (self.fuse and self.points):
            return self.reading
        if self.turned:
            return self.side * math.pi / 2, self.side * math.pi / 2  # the sharpest turn toward ``side``
        x, y, th = self.pose
        gx, gy, g_th = self._placed()
        return wrap(math.atan2(gy - y, gx - x) - th), wrap(g_th - th)

    def _placed(self) -> tuple[float, float, float]:
        """The goal pose the memory steers to: the mean of the last ``k`` placements, or with ``fuse``
        the weighted mean of all of them."""
        pts = np.asarray(self.points if self.fuse else self.points[-self.k :])
        w = pts[:, 3] if self.fuse else np.ones(len(pts))
        return (float(np.average(pts[:, 0], weights=w)), float(np.average(pts[:, 1], weights=w)),
                math.atan2(float(np.average(np.sin(pts[:, 2]), weights=w)), float(np.average(np.cos(pts[:, 2]), weights=w))))
