"""A trained network (an ``lvs pretrain`` run) as a Controller, with the correspondence sources the
paper studies at test time: ground truth, smoothed, corrupted (offset noise, coverage), or
estimated from the two images with OpenCV's DIS optical flow (no ground truth at all)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lvs.correspondence import add_offset_noise, drop_coverage, smooth
from lvs.errors import UserError


@dataclass
class CorrespondenceSource:
    smooth: int = 0  # averaging filter size (0 = off)
    sigma: float = 0.0  # Gaussian offset noise, px
    coverage: float = 1.0  # probability that a correspondence is kept
    estimate: str = "gt"  # gt | dis | sift
    mirror: bool = False  # test-time augmentation: average the outputs on the input and its mirror image

    def __post_init__(self):
        self._sift = None

    def reset(self) -> None:
        """A new episode (a new goal image)."""
        if self._sift is not None:
            self._sift.reset_goal()

    @classmethod
    def parse(cls, opts: list[str]) -> "CorrespondenceSource":
        """``["smooth5", "sigma8", "coverage0.6", "dis"]`` -> a source."""
        src = cls()
        for o in opts:
            try:
                if o.startswith("smooth"):
                    src.smooth = int(o[6:] or 5)
                elif o.startswith("sigma"):
                    src.sigma = float(o[5:])
                elif o.startswith("coverage"):
                    src.coverage = float(o[8:])
                elif o in ("dis", "sift", "gt"):
                    src.estimate = o
                elif o == "mirror":
                    src.mirror = True
                else:
                    raise ValueError(o)
            except ValueError:
                raise UserError(f"unknown correspondence option @{o}; use @smoothK, @sigmaPX, @coverageP, @dis, @sift or @mirror") from None
        return src

    @property
    def tag(self) -> str:
        parts = [] if self.estimate == "gt" else [self.estimate]
        if self.sigma:
            parts.append(f"sigma{self.sigma:g}")
        if self.coverage < 1:
            parts.append(f"coverage{self.coverage:g}")
        if self.smooth:
            parts.append(f"smooth{self.smooth}")
        if self.mirror:
            parts.append("mirror")
        return "@".join(parts)

    def apply(self, obs: dict, rng: np.random.Generator) -> np.ndarray:
        if self.estimate == "dis":
            cmap = dis_correspondence(obs["rgb"], obs["goal_rgb"])
        elif self.estimate == "sift":
            if self._sift is None:
                from eval.ibvs import IBVS

                self._sift = IBVS("sift", "gtdepth")
                self._sift.reset_goal()
            cur, goal = self._sift.matches(obs)  # SIFT, ratio test, epipolar RANSAC (as IBVS-SIFT)
            cmap = densify_matches(cur, goal, obs["rgb"].shape[:2])
        else:
            cmap = obs["correspondence"]
        if self.sigma:
            cmap = add_offset_noise(cmap, self.sigma, rng)
        if self.coverage < 1:
            cmap = drop_coverage(cmap, self.coverage, rng)
        if self.smooth > 1:
            cmap = smooth(cmap, self.smooth)
        return cmap


_DIS = None


def dis_correspondence(rgb: np.ndarray, goal_rgb: np.ndarray, max_fb_px: float = 1.0) -> np.ndarray:
    """Dense correspondence current -> goal from DIS optical flow, kept where the backward flow
    returns within ``max_fb_px`` (forward-backward consistency) and the target is inside the image."""
    global _DIS
    if _DIS is None:
        _DIS = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    a = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    b = cv2.cvtColor(goal_rgb, cv2.COLOR_RGB2GRAY)
    fwd = _DIS.calc(a, b, None)
    bwd = _DIS.calc(b, a, None)
    h, w = a.shape
    u = np.arange(w, dtype=np.float32)[None, :] + fwd[..., 0]
    v = np.arange(h, dtype=np.float32)[:, None] + fwd[..., 1]
    back = cv2.remap(bwd, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(1e4, 1e4))
    fb = np.hypot(fwd[..., 0] + back[..., 0], fwd[..., 1] + back[..., 1])
    valid = (fb < max_fb_px) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
    out = np.zeros((h, w, 3), np.float32)
    out[..., 0] = np.where(valid, fwd[..., 0], 0)
    out[..., 1] = np.where(valid, fwd[..., 1], 0)
    out[..., 2] = valid
    return out


def densify_matches(cur: np.ndarray, goal: np.ndarray, shape: tuple[int, int], radius_frac: float = 1 / 8) -> np.ndarray:
    """A dense correspondence map from sparse matches (``cur`` -> ``goal`` pixel positions): every
    pixel takes the offset of its nearest match (OpenCV's labelled distance transform), valid within
    ``radius_frac`` of the image width of that match."""
    h, w = shape
    out = np.zeros((h, w, 3), np.float32)
    if len(cur) == 0:
        return out
    ui = np.clip(np.round(cur[:, 0]).astype(int), 0, w - 1)
    vi = np.clip(np.round(cur[:, 1]).astype(int), 0, h - 1)
    seeds = np.full((h, w), 255, np.uint8)
    seeds[vi, ui] = 0
    dist, labels = cv2.distanceTransformWithLabels(seeds, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    lut = np.zeros(int(labels.max()) + 1, np.int64)
    lut[labels[vi, ui]] = np.arange(len(cur))  # label of each seed pixel -> its match
    m = lut[labels]
    off = (goal - cur).astype(np.float32)
    valid = dist <= radius_frac * w
    out[..., 0] = np.where(valid, off[m, 0], 0)
    out[..., 1] = np.where(valid, off[m, 1], 0)
    out[..., 2] = valid
    return out


class PolicyController:
    """Greedy policy of a trained network (argmax of its 7 outputs)."""

    def __init__(self, run_dir: Path, source: CorrespondenceSource | None = None, seed: int = 0, device: str = "cpu"):
        from train.models import load_model

        run_dir = Path(run_dir)
        try:
            cfg = json.loads((run_dir / "config.json").read_text())
        except (OSError, ValueError):
            raise UserError(f"{run_dir} is not a run directory (no config.json); give an `lvs pretrain` run") from None
        if "model" not in cfg or not (run_dir / "model.safetensors").exists():
            raise UserError(f"{run_dir} holds no model (config.json + model.safetensors); give an `lvs pretrain` run")
        self.model = load_model(run_dir, device)
        self.cfg = self.model.cfg
        self.source = source or CorrespondenceSource(smooth=self.cfg.smooth)
        self.device = device
        self.seed = seed
        tag = self.source.tag
        base = run_dir.name if run_dir.name != "best" else f"{run_dir.parent.name}-best"  # a finetune run's best/
        self.name = base + (f"@{tag}" if tag else "")
        self.values = np.zeros(7, dtype=np.float32)

    @property
    def resolution(self) -> int:
        return self.cfg.resolution

    def reset(self, episode) -> None:
        self._prev = None
        self.source.reset()
        self.rng = np.random.default_rng([self.seed, *[int(abs(x) * 1000) for x in episode.start_pose]])

    def act(self, observation: dict, info: dict) -> int:
        import torch

        from train.data import image_input, correspondence_input

        rgb = observation["rgb"][None]
        views = []
        for name in self.cfg.inputs:
            if name == "correspondence":
                cmap = self.source.apply(observation, self.rng)[None]
                self.last_correspondence = cmap[0]  # what the policy saw (for videos)
                views.append(correspondence_input(cmap, self.cfg.resolution, self.cfg.use_valid_mask))
            elif name == "rgb":
                views.append(image_input(rgb))
            elif name in ("goal_rgb", "next_rgb"):  # inverse dynamics as a policy: "which action leads to I_g"
                views.append(image_input(observation["goal_rgb"][None]))
            elif name == "prev_rgb":
                views.append(image_input(self._prev if self._prev is not None else rgb))
        self._prev = rgb
        if self.cfg.name == "locomotion":
            views = [torch.cat(views, 1)]
        views = [v.to(self.device) for v in views]
        with torch.no_grad():
            if self.source.mirror:
                from train.data import mirror_average

                out = mirror_average(self.model, views, self.cfg)
            else:
                out = self.model(*views)
            q = out[0].cpu().numpy()
        self.values = q.astype(np.float32)
        return int(np.argmax(q))
