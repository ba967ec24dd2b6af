"""The pose regressor's controller (``lvs eval --method POSE_RUN``): the regressor's reading of
the estimator's map -> the unicycle law's heading change -> the nearest of the 7 actions, with the
options of ``eval.methods.make_pose`` (an odometry memory or filter, test-time mirroring, an
ensemble of regressors on one or several estimators). The regressor itself is ``train.pose``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from lvs.controllers import Explanation
from lvs.errors import UserError
from lvs.geometry import HEADING_OFFSETS, K_ALPHA, K_BETA, MAX_TURN, STEP_FORWARD, nearest_action, unicycle_command
from train.pose import CELLS, INPUTS, angles, ensemble, estimator_of, features, load_pose, mirror_mean, read_mirrored


def _output(forward, x, flipped=None):
    """``forward``'s ``(1, 5)`` output on one input; with ``flipped``, averaged with that of the
    flipped pair's input, mirrored back (:func:`train.pose.mirror_mean`; each read at batch 1, as
    in a mirrored step)."""
    import torch

    with torch.no_grad():
        out = forward(x[None])
        return out if flipped is None else mirror_mean(out, forward(flipped[None]))


class PoseController:
    """The regressor's pose -> the unicycle law's heading change -> the nearest of the 7 actions
    (PBVS's execution; it never stops: success ends the episode). ``explain()`` gives the actions'
    closeness to that heading change and the estimator's map it read."""

    def __init__(self, net, estimator=None, k_beta: float = K_BETA, max_turn: float = MAX_TURN, name: str = "pose",
                 others: tuple = (), weight: float = 1.0):
        """``others``: ``(net, estimator, weight)`` of more regressors that read other estimators'
        maps (:meth:`from_run` groups an ensemble's members by estimator); the outputs of all are
        averaged with the weights (``weight`` is this ``net``'s)."""
        from lvs.estimator import Estimator
        from lvs.proc import compile_default, compiled

        self.net, self.cfg = net, net.cfg
        self.estimator = estimator or Estimator(Path(self.cfg.corr), self.cfg.resolution, what="the pose run's estimator")  # corr as recorded

        def forward(n):  # through torch.compile under lvs eval --compile (lvs.proc.compiled)
            if not compile_default():
                return n
            import torch

            return compiled(n, torch.zeros(1, INPUTS[n.cfg.inputs], CELLS, CELLS), what="the pose regressor")

        self._forward = forward(net)
        total = weight + sum(w for _, _, w in others)
        self.readers = [(self.estimator, self._forward, net.cfg.inputs, weight / total)] + [
            (e, forward(n), n.cfg.inputs, w / total) for n, e, w in others]  # (estimator, regressor, inputs, weight)
        self.k_beta, self.max_turn, self.name = k_beta, max_turn, name
        self.k_alpha = K_ALPHA  # RUN@kalphaK: the law's gain on the bearing (the regressor's bearing is shrunk toward 0)
        self.last_pose: tuple[float, float] | None = None  # the last (alpha, psi) read
        self.last_rho: float | None = None  # and the distance
        self.last_input = None  # and what it was read from
        self.filter = None  # RUN@odo: a goal filter (eval.goalfilter.GoalFilter) fusing the readings with the odometry
        self.mirror = False  # RUN@mirror: each reading averaged with that of the pair flipped left-right
        self._values = np.zeros(len(HEADING_OFFSETS), np.float32)
        self._cmap = None

    @classmethod
    def from_run(cls, run: Path | list, k_beta: float = K_BETA, max_turn: float = MAX_TURN, device: str = "cpu",
                 corr: Path | None = None) -> "PoseController":
        """The regressor of a run folder with its estimator: ``corr`` as recorded, relative to the
        working directory or else to the run folder (a shipped ``models/`` pair); with ``corr``
        given (``RUN@corr:CORR_RUN``), every member reads that estimator instead. A list of run
        folders is an ensemble (:func:`ensemble`). Members that read the same estimator's maps (the
        same weights) in the same way are one network on one estimate; members on other estimators
        (or inputs) form further groups, each on its own estimate, and every member's output counts
        equally in the mean."""
        from lvs.estimator import Estimator
        from train.posedata import estimator_key

        runs = [Path(r) for r in (run if isinstance(run, (list, tuple)) else [run])]
        groups: dict = {}  # (estimator weights, inputs) -> (estimator path, first run, nets), in the order first met
        for r in runs:
            net = load_pose(r, device)
            corr_r = estimator_of(r, net) if corr is None else Path(corr)
            first = next(iter(groups.values()), (None, r, [net]))
            if net.cfg.resolution != first[2][0].cfg.resolution:
                raise UserError(f"the pose ensemble's members must read images of one resolution: {r} reads {net.cfg.resolution}px, "
                                f"{first[1]} {first[2][0].cfg.resolution}px; join runs trained at the same resolution")
            groups.setdefault((estimator_key(corr_r), net.cfg.inputs), (corr_r, r, []))[2].append(net)
        readers = []
        for e, r, nets in groups.values():
            est = Estimator(e, nets[0].cfg.resolution, device, what=f"the estimator of pose run {r}" if corr is None else "@corr:")
            readers.append((nets[0] if len(nets) == 1 else ensemble(nets), est, float(len(nets))))
        names = [r.name if r.parent.name != "rounds" else f"{r.parent.parent.name}-{r.name}" for r in runs]
        (net, est, w), others = readers[0], tuple(readers[1:])
        return cls(net, est, k_beta=k_beta, max_turn=max_turn, name="+".join(names), others=others, weight=w)

    @property
    def resolution(self) -> int:
        return self.cfg.resolution

    def reset(self, episode) -> None:
        self.last_pose = None
        if self.filter is not None:
            self.filter.reset()

    def read(self, x, flipped=None) -> tuple[float, float]:
        """``(alpha, psi)`` the regressor reads from its ``(C, 32, 32)`` input (:func:`features`);
        its distance ``rho`` is kept in ``last_rho``. With ``flipped``, the input of the pair flipped
        left-right: its reading, mirrored back (the sines of alpha and psi negated), is averaged
        with the first as an ensemble's members are (:func:`ensemble`)."""
        return self._reading(_output(self._forward, x, flipped))

    def _reading(self, out) -> tuple[float, float]:
        import torch

        a, p = angles(out)
        self.last_rho = float(torch.exp(out[0, 4]))
        return float(a[0]), float(p[0])

    def act(self, observation: dict, info: dict) -> int:
        if observation["rgb"].shape[0] != self.resolution:
            raise UserError(f"the pose run reads {self.resolution}x{self.resolution} images, not {observation['rgb'].shape[0]}; "
                            "evaluate on a dataset of its resolution")
        rgb, goal = observation["rgb"], observation["goal_rgb"]
        out, share = 0.0, 0.0
        for i, (est, forward, inputs, w) in enumerate(self.readers):  # one estimate per estimator of the ensemble
            if self.mirror:  # the flipped side's estimate and read on the second core
                cmap, x, o = read_mirrored(est, forward, rgb, goal, inputs)
            else:
                cmap, x = features(est, rgb, goal, inputs)
                o = _output(forward, x)
            if i == 0:
                self._cmap, self.last_input = cmap, x  # the first estimator's, for explain() and the videos
            out, share = (o if len(self.readers) == 1 else out + w * o), share + w * float(x[2].mean())
        alpha, psi = self.last_pose = self._reading(out)
        if self.filter is not None:
            self.filter.update(alpha, psi, self.last_rho, share)  # GoalFilter or GoalMemory
            alpha, psi = self.filter.estimate()
        action = self.steer(alpha, psi)
        if self.filter is not None:
            self.filter.move(STEP_FORWARD, HEADING_OFFSETS[action])  # the odometry of the step about to be executed
        return action

    def steer(self, alpha: float, psi: float) -> int:
        """The action toward the goal at bearing ``alpha`` and relative heading ``psi``."""
        turn = unicycle_command((0.0, 0.0, 0.0), (math.cos(alpha), math.sin(alpha), psi), k_alpha=self.k_alpha, k_beta=self.k_beta,
                                max_turn=self.max_turn)[1]
        self._values = -np.abs(np.asarray(HEADING_OFFSETS) - turn).astype(np.float32)
        return nearest_action(turn)

    def explain(self) -> Explanation:
        return Explanation(self._values.copy(), self._cmap)
