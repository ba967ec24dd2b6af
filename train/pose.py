"""The learned pose regressor (``lvs pretrain --model pose``), for a controller (``train.poseservo``)
that is PBVS steered by a network's reading of the estimator's map instead of a geometric fit, RGB only.

The learned estimator's map current -> goal (``lvs.corrnet``), average-pooled to 32 x 32 cells
(du and dv over 32 px at 128x128, the co-visible share) with two coordinate channels, goes through
a small CNN that regresses the goal's pose in the robot's frame (CONTRACTS §1): its bearing
``alpha`` and relative heading ``psi`` as sin / cos, and ``log rho``. Those are the unicycle law's
inputs (``lvs.geometry.unicycle_command``, the oracle's K_alpha 1, K_beta -0.3): the controller
turns toward that pose and moves one 0.1 m step, as ``eval.pbvs`` does with its essential-matrix
fit; ``rho`` is not needed to steer (it is learned as an auxiliary target). Where the fit reads
only the matches, the regressor also learns what the map's shape says about pose, from exact
simulator labels (``train.posetrain``). With ``inputs="native"`` it also reads what the threshold
throws away (:func:`native`): the estimator's own 1/4-resolution offsets where it doubts
co-visibility, its co-visibility probability and how peaked its global match is. With
``inputs="rgb"`` it reads, beside the map, the two images themselves at 32 x 32 (:func:`images`):
in the flat-shaded scenes the estimator finds few matches, but the layout of walls and floor still
says where the goal is.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from lvs.errors import UserError
from lvs.geometry import polar_errors, wrap

POSE_KIND = "lvs-pose"
#: the pooled map's side: the regressor reads 32 x 32 cells at every resolution
CELLS = 32
#: what the regressor can read (``PoseConfig.inputs``) -> its channels, besides the two coordinates
INPUTS = {"map": 3, "native": 7, "rgb": 9}
#: the channels holding horizontal offsets (negated by a left-right mirror), by the number of input channels
DU_CHANNELS = {3: (0,), 7: (0, 3), 9: (0,)}
#: a left-right mirror's effect on the regressor's 5 outputs / targets (sin / cos of alpha and psi, log rho)
OUTPUT_MIRROR = (-1.0, 1.0, -1.0, 1.0, 1.0)
#: the first channels of the current and goal images with ``inputs="rgb"``
RGB_CHANNELS = (3, 6)


@dataclass
class PoseConfig:
    corr: str = ""
    """The correspondence estimator run (`lvs pretrain --model corr`) whose maps the regressor reads, in training and at test time."""
    resolution: int = 128
    """Image size in pixels: the estimator's."""
    width: int = 64
    """Channels of the regressor's first convolutions (twice that in the deeper ones)."""
    inputs: str = "map"
    """What it reads: map (the estimator's thresholded map pooled to 32x32: du, dv, valid share); native (that, plus the estimator's own 1/4-resolution offsets before the threshold, its co-visibility probability and its global match's peak probability); or rgb (the map, plus the current and goal images average-pooled to 32x32)."""

    def __post_init__(self):
        if self.resolution % CELLS:
            raise UserError(f"the pose regressor pools the map to {CELLS}x{CELLS}; resolution {self.resolution} is not a multiple")
        if self.width < 8 or self.width % 8:
            raise UserError(f"--pose-width must be a positive multiple of 8 (GroupNorm of 8 groups), got {self.width}")
        if self.inputs not in INPUTS:
            raise UserError(f"--pose-inputs must be one of {', '.join(INPUTS)}, got {self.inputs!r}")

    def to_dict(self) -> dict:
        return {"kind": "pose-model", **asdict(self)}

    @classmethod
    def from_dict(cls, d: dict) -> "PoseConfig":
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})


def pose_targets(pose, goal) -> tuple[float, float, float]:
    """``(alpha, psi, rho)``: the goal's bearing and heading relative to the robot, and its distance
    (``lvs.geometry.polar_errors``; alpha is 0 within 5 cm)."""
    rho, alpha, _ = polar_errors(pose, goal)
    return alpha, wrap(goal[2] - pose[2]), rho


def pooled(maps: np.ndarray):
    """``(N, R, R, 3)`` correspondence maps -> ``(N, 3, 32, 32)`` float tensor: du and dv over the
    cell size in px at 128 (so 1 = a quarter of the image), and the co-visible share."""
    import torch
    import torch.nn.functional as Fn

    x = torch.from_numpy(np.ascontiguousarray(maps, np.float32)).permute(0, 3, 1, 2)
    r = x.shape[-1]
    x = Fn.avg_pool2d(x, r // CELLS)
    x[:, :2] /= r / 4
    return x


def native(out: dict, resolution: int):
    """``CorrNet.match`` output -> ``(N, 4, 32, 32)``: the 1/4-resolution offsets before the
    validity threshold (scaled as in :func:`pooled`), the co-visibility probability, and the peak
    probability of the global match at 1/8 (how sure the match is), upsampled bilinearly."""
    import torch
    import torch.nn.functional as Fn

    flow, logit, logp = out["flow"].float(), out["valid_logit"].float(), out["match_logp"].float()
    h4 = flow.shape[-1]
    h8 = math.isqrt(logp.shape[1])
    conf = logp[..., : h8 * h8].exp().amax(-1).reshape(-1, 1, h8, h8)
    conf = Fn.interpolate(conf, size=(h4, h4), mode="bilinear", align_corners=False)
    x = torch.cat([flow / (resolution / 4), torch.sigmoid(logit), conf], 1)
    return x if h4 == CELLS else Fn.adaptive_avg_pool2d(x, CELLS)


def images(rgb: np.ndarray, goal_rgb: np.ndarray):
    """One pair's ``(R, R, 3)`` uint8 images -> ``(1, 6, 32, 32)``: each average-pooled to 32 x 32
    and scaled to [-0.5, 0.5], the current image's channels first."""
    import torch
    import torch.nn.functional as Fn

    x = torch.from_numpy(np.concatenate([rgb, goal_rgb], -1).astype(np.float32)).permute(2, 0, 1)[None]
    return Fn.avg_pool2d(x, x.shape[-1] // CELLS) / 255.0 - 0.5


def features(estimator, rgb: np.ndarray, goal_rgb: np.ndarray, inputs: str = "map", flip: bool = False):
    """The estimator's map of one pair and what the regressor reads of it, ``(C, 32, 32)``; with
    ``flip``, of the pair flipped left-right (``RUN@mirror``)."""
    cmap = estimator.estimate(rgb, goal_rgb, flip=flip)
    return cmap, _inputs(cmap, estimator.last_output, rgb, goal_rgb, inputs, flip)


def mirror_mean(out, flipped_out):
    """A ``(1, 5)`` output averaged with that of the pair flipped left-right, mirrored back (the
    sines of alpha and psi negated), as an ensemble's members are averaged (:func:`ensemble`)."""
    return (out + flipped_out * out.new_tensor(OUTPUT_MIRROR)) / 2


def read_mirrored(estimator, forward, rgb: np.ndarray, goal_rgb: np.ndarray, inputs: str = "map"):
    """``(map, input, output)``: ``forward``'s ``(1, 5)`` output on the pair's input, averaged with
    that on the pair flipped left-right (:func:`mirror_mean`). Each side's estimate and regressor
    read run on its own thread where there is a core for each (``Estimator.estimate_pair``); each
    read is at batch 1, so the values are the same either way."""
    import torch

    def read(cmap, out, flip):
        x = _inputs(cmap, out, rgb, goal_rgb, inputs, flip)
        with torch.no_grad():
            return cmap, x, forward(x[None])

    (cmap, x, o), (_, _, of) = estimator.estimate_pair(rgb, goal_rgb, then=read)
    return cmap, x, mirror_mean(o, of)


def _inputs(cmap: np.ndarray, out: dict, rgb: np.ndarray, goal_rgb: np.ndarray, inputs: str, flip: bool):
    import torch

    x = pooled(cmap[None])
    if inputs == "native":
        x = torch.cat([x, native(out, cmap.shape[0])], 1)
    elif inputs == "rgb":
        x = torch.cat([x, images(rgb[:, ::-1], goal_rgb[:, ::-1]) if flip else images(rgb, goal_rgb)], 1)
    return x[0]


def targets(poses: np.ndarray):
    """``(N, 3)`` rows ``(alpha, psi, rho)`` -> ``(N, 5)``: sin / cos of alpha and psi, log rho."""
    import torch

    a, p, r = np.asarray(poses, np.float64).T
    t = np.stack([np.sin(a), np.cos(a), np.sin(p), np.cos(p), np.log(np.maximum(r, 0.05))], 1)
    return torch.from_numpy(t.astype(np.float32))


def angles(out) -> tuple[np.ndarray, np.ndarray]:
    """The regressor's ``(N, 5)`` outputs -> ``(alpha, psi)`` in radians."""
    import torch

    return torch.atan2(out[:, 0], out[:, 1]).cpu().numpy(), torch.atan2(out[:, 2], out[:, 3]).cpu().numpy()


def mirrored(x, y):
    """A left-right mirror of the regressor's inputs and their targets: u flipped, du, alpha and psi negated."""
    x = x.flip(-1).clone()
    for c in DU_CHANNELS[x.shape[1]]:
        x[:, c] = -x[:, c]
    return x, y * y.new_tensor(OUTPUT_MIRROR)


def recoloured(x, perms):
    """``inputs="rgb"`` batches with each pair's colour channels permuted by its row of ``perms``
    (``(N, 3)``, the same for both images), as the estimator is trained: the test scenes' colours
    and textures are unseen. Other inputs pass through."""
    import torch

    if x.shape[1] != INPUTS["rgb"]:
        return x
    perms = torch.as_tensor(perms, device=x.device)
    idx = torch.cat([torch.arange(3, device=x.device).expand(len(x), 3)] + [c + perms for c in RGB_CHANNELS], 1)
    return torch.gather(x, 1, idx[:, :, None, None].expand_as(x))


def build(cfg: PoseConfig):
    import torch
    from torch import nn

    class PoseNet(nn.Module):
        def __init__(self, cfg: PoseConfig):
            super().__init__()
            self.cfg = cfg
            w = cfg.width
            yy, xx = torch.meshgrid(torch.linspace(-1, 1, CELLS), torch.linspace(-1, 1, CELLS), indexing="ij")
            self.register_buffer("coord", torch.stack([xx, yy])[None], persistent=False)

            def blk(i, o, stride):
                return nn.Sequential(nn.Conv2d(i, o, 3, stride, 1), nn.GroupNorm(8, o), nn.ReLU())

            self.features = nn.Sequential(blk(INPUTS[cfg.inputs] + 2, w, 2), blk(w, w, 1), blk(w, 2 * w, 2), blk(2 * w, 2 * w, 1), blk(2 * w, 2 * w, 2))
            self.head = nn.Sequential(nn.Flatten(), nn.Linear(2 * w * (CELLS // 8) ** 2, 256), nn.ReLU(), nn.Dropout(0.2),
                                      nn.Linear(256, 5))

        def forward(self, x):
            return self.head(self.features(torch.cat([x, self.coord.expand(len(x), -1, -1, -1)], 1)))

    return PoseNet(cfg)


def save_pose(net, run_dir: Path, extra: dict | None = None) -> None:
    """``model.safetensors`` + ``config.json`` of a pose regressor, each atomically."""
    from train.rundir import write_json_atomic, write_tensors

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_tensors(net.state_dict(), run_dir / "model.safetensors")
    write_json_atomic(run_dir / "config.json", {**(extra or {}), "kind": POSE_KIND, "model": net.cfg.to_dict()})


def is_pose_run(run: Path) -> bool:
    try:
        return json.loads((Path(run) / "config.json").read_text()).get("kind") == POSE_KIND
    except (OSError, ValueError):
        return False


def estimator_of(run: Path, net) -> Path:
    """The estimator ``net`` (the regressor of pose run ``run``) reads: ``corr`` as recorded, relative
    to the working directory or else to the run folder (a shipped ``models/`` pair)."""
    corr, run = Path(net.cfg.corr), Path(run)
    return run / corr if not corr.is_absolute() and not corr.exists() and (run / corr).exists() else corr


def load_pose(run: Path, device: str = "cpu"):
    """The regressor of a pose run folder (or one of its ``rounds/rK``), in eval mode."""
    from train.rundir import read_run_config, read_tensors

    cfg = read_run_config(Path(run), "pose run")
    if cfg.get("kind") != POSE_KIND or "model" not in cfg:
        raise UserError(f"{run} is a {cfg.get('kind', 'unknown')!r} run, not a pose regressor; train one with "
                        "`lvs pretrain --model pose --corr CORR_RUN --out RUN`")
    net = build(PoseConfig.from_dict(cfg["model"]))
    try:
        net.load_state_dict(read_tensors(Path(run) / "model.safetensors", device))
    except RuntimeError:
        raise UserError(f"{Path(run) / 'model.safetensors'} does not fit the pose regressor of its config.json; "
                        "rerun the `lvs pretrain --model pose` command that wrote it") from None
    return net.to(device).eval()


def ensemble(nets):
    """Several regressors read as one: their ``(N, 5)`` outputs averaged (for the angles, the mean of
    their sin / cos, i.e. the circular mean). ``cfg`` is the first member's; every member must read
    the same input (``train.poseservo.PoseController.from_run`` groups them by estimator)."""
    from torch import nn

    class PoseEnsemble(nn.Module):
        def __init__(self, nets):
            super().__init__()
            self.members = nn.ModuleList(nets)
            self.cfg = nets[0].cfg

        def forward(self, x):
            return sum(m(x) for m in self.members) / len(self.members)

    return PoseEnsemble(list(nets)).eval()
