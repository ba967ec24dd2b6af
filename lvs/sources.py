"""Correspondence sources at test time: the ground-truth map as the paper corrupts it (smoothing,
offset noise, coverage), or a map estimated from the two RGB images alone - our learned estimator
(``corr:RUN``, ``lvs.corrnet``), OpenCV's DIS optical flow, or sparse keypoint matches (SIFT / ORB /
AKAZE, ratio test, epipolar RANSAC) densified. The keypoint matcher is also IBVS's feature source.
OpenCV and numpy (torch only for the learned estimator)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lvs.correspondence import add_offset_noise, drop_coverage, forward_backward, smooth
from lvs.errors import UserError

KEYPOINTS = ("sift", "orb", "akaze")
_NONE = (np.zeros((0, 2)), np.zeros((0, 2)))


class KeypointMatcher:
    """Keypoints of the current and the goal image matched with the ratio test (0.8) and verified by
    an epipolar RANSAC (the scene is not planar). The goal's keypoints are detected once per goal."""

    def __init__(self, kind: str):
        if kind == "sift":
            self.detector, self.norm = cv2.SIFT_create(), cv2.NORM_L2
        elif kind == "orb":
            self.detector, self.norm = cv2.ORB_create(nfeatures=500, fastThreshold=5, edgeThreshold=8, patchSize=15), cv2.NORM_HAMMING
        elif kind == "akaze":
            self.detector, self.norm = cv2.AKAZE_create(threshold=1e-4), cv2.NORM_HAMMING
        else:
            raise ValueError(f"unknown keypoints {kind!r}; use one of {', '.join(KEYPOINTS)}")
        self._goal_kp = None

    def reset_goal(self) -> None:
        """Forget the goal image's keypoints (a new goal)."""
        self._goal_kp = None

    def match(self, rgb: np.ndarray, goal_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Current and goal pixel positions ``(N, 2)`` of the verified matches."""
        n = rgb.shape[0]
        if self._goal_kp is None:
            self._goal_kp = self.detector.detectAndCompute(cv2.cvtColor(goal_rgb, cv2.COLOR_RGB2GRAY), None)
        kp0, d0 = self.detector.detectAndCompute(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), None)
        kp1, d1 = self._goal_kp
        if d0 is None or d1 is None or len(kp0) < 4 or len(kp1) < 4:
            return _NONE
        pairs = cv2.BFMatcher(self.norm).knnMatch(d0, d1, k=2)
        good = [m for m in (p for p in pairs if len(p) == 2) if m[0].distance < 0.8 * m[1].distance]
        if len(good) < 8:
            return _NONE
        cur = np.array([kp0[m[0].queryIdx].pt for m in good])
        goal = np.array([kp1[m[0].trainIdx].pt for m in good])
        keep = epipolar_inliers(cur, goal, 1.0 * n / 128)
        return cur[keep], goal[keep]


def epipolar_inliers(cur: np.ndarray, goal: np.ndarray, threshold_px: float) -> np.ndarray:
    """Which matches fit one fundamental matrix (RANSAC, 99% confidence), as a bool mask.

    The RANSAC is OpenCV's USAC (``USAC_DEFAULT``), whose sampler is seeded afresh on every call.
    The legacy ``FM_RANSAC`` is not a function of its input (OpenCV 4.13): the same matches gave
    other inliers on a later call in the same process, and at times a mask of values beyond 0/1, so
    an IBVS episode's outcome depended on what its process had run before it."""
    try:
        _, mask = cv2.findFundamentalMat(cur, goal, cv2.USAC_DEFAULT, threshold_px, 0.99)
    except cv2.error:  # USAC asserts when no sample gives a model (degenerate matches): none verified
        return np.zeros(len(cur), bool)
    return np.zeros(len(cur), bool) if mask is None else mask.ravel() == 1


_DIS = None


def dis_correspondence(rgb: np.ndarray, goal_rgb: np.ndarray, max_fb_px: float = 1.0) -> np.ndarray:
    """Dense correspondence current -> goal from DIS optical flow, kept where the backward flow
    returns within ``max_fb_px`` (forward-backward consistency) and the target is inside the image."""
    global _DIS
    if _DIS is None:
        _DIS = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    a = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    b = cv2.cvtColor(goal_rgb, cv2.COLOR_RGB2GRAY)
    return forward_backward(_DIS.calc(a, b, None), _DIS.calc(b, a, None), max_fb_px)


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


class TargetMemory:
    """The episode's last correspondence map that saw the target (had a valid pixel): the one
    concept behind ``@hold`` (an empty map replaced by it) and ``--memory`` models' extra input
    (``train.inputs``: the held map before the current step). ``step(cmap)`` returns the map held
    before this step (None until one saw the target), then remembers ``cmap`` if it saw it: a copy,
    as a source may reuse its output buffer, in ``dtype`` (None: ``cmap``'s own)."""

    def __init__(self, dtype=None):
        self.dtype = dtype
        self._held: np.ndarray | None = None

    def reset(self) -> None:
        self._held = None

    def step(self, cmap: np.ndarray) -> np.ndarray | None:
        before = self._held
        if np.asarray(cmap)[..., 2].any():
            self._held = np.array(cmap, dtype=self.dtype, copy=True)
        return before


@dataclass
class CorrespondenceSource:
    """Where a policy's correspondence map comes from, written ``RUN@opt@opt`` in ``lvs eval``."""

    smooth: int = 0  # averaging filter size (0 = off)
    sigma: float = 0.0  # Gaussian offset noise, px
    coverage: float = 1.0  # probability that a correspondence is kept
    estimate: str = "gt"  # gt | dis | sift | corr
    mirror: bool = False  # test-time augmentation: average the outputs on the input and its mirror image
    corr_run: str | None = None  # the estimator run of estimate == "corr"
    valid: float = 0.5  # estimate == "corr": the co-visibility probability above which a pixel is valid
    hold: bool = False  # a map with no valid pixel is replaced by the episode's last map that had one
    unloop: float = 0.0  # > 0: on a view within this tolerance of an earlier one the policy takes its best action not yet taken there (train.policy.LoopBreaker)
    eps: float = 0.0  # the policy takes a random action with this probability (seeded per episode): it breaks limit cycles
    align: bool = False  # object goals: rotate in place to put a target seen at the crop's size in its place (train.policy.Aligner)
    track: bool = False  # with the target out of view, turn toward where it was last seen (train.policy.BearingTracker)
    fb: float = 0.0  # estimate == "corr", > 0: keep a match only where the goal -> current estimate returns within this many px

    def __post_init__(self):
        self._sift: KeypointMatcher | None = None
        self._estimator = None
        self._memory = TargetMemory()  # @hold

    @classmethod
    def for_model(cls, cfg) -> "CorrespondenceSource":
        """The source a policy was trained on: its smoothing, and its estimator when it has one."""
        return cls(smooth=cfg.smooth, estimate="corr" if getattr(cfg, "corr", None) else "gt", corr_run=getattr(cfg, "corr", None))

    def load(self, resolution: int) -> None:
        """Load (and check) the learned estimator now, for images of ``resolution``."""
        if self.estimate == "corr" and self._estimator is None:
            from lvs.estimator import Estimator

            self._estimator = Estimator(Path(self.corr_run), resolution, what="@corr:", threshold=self.valid)

    def reset(self) -> None:
        """A new episode (a new goal image)."""
        self._memory.reset()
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
                elif o.startswith("corr:") and len(o) > 5:
                    from lvs.corrnet import read_config

                    src.estimate, src.corr_run = "corr", o[5:]
                    read_config(Path(src.corr_run), "@corr:")  # a run that is not an estimator fails here
                elif o == "mirror":
                    src.mirror = True
                elif o == "hold":
                    src.hold = True
                elif o == "track":
                    src.track = True
                elif o == "align":
                    src.align = True
                elif o.startswith("unloop") and float(o[6:] or 1) > 0:
                    src.unloop = float(o[6:] or 1)
                elif o.startswith("valid") and 0 < float(o[5:]) < 1:
                    src.valid = float(o[5:])
                elif o.startswith("fb") and float(o[2:]) > 0:
                    src.fb = float(o[2:])
                elif o.startswith("eps") and 0 < float(o[3:]) < 1:
                    src.eps = float(o[3:])
                else:
                    raise ValueError(o)
            except ValueError:
                raise UserError(f"unknown correspondence option @{o}; use @smoothK, @sigmaPX, @coverageP, @dis, @sift, @corr:CORR_RUN, @validP (0 < P < 1), @fbPX (PX > 0), @hold, @track, @align, @mirror, @unloop[T] (T > 0) or @epsP (0 < P < 1)") from None
        return src

    @property
    def tag(self) -> str:
        parts = [] if self.estimate == "gt" else [f"corr-{Path(self.corr_run).name}" if self.estimate == "corr" else self.estimate]
        if self.sigma:
            parts.append(f"sigma{self.sigma:g}")
        if self.coverage < 1:
            parts.append(f"coverage{self.coverage:g}")
        if self.smooth:
            parts.append(f"smooth{self.smooth}")
        if self.mirror:
            parts.append("mirror")
        if self.valid != 0.5:
            parts.append(f"valid{self.valid:g}")
        if self.fb:
            parts.append(f"fb{self.fb:g}")
        if self.hold:
            parts.append("hold")
        if self.track:
            parts.append("track")
        if self.align:
            parts.append("align")
        if self.unloop:
            parts.append("unloop" if self.unloop == 1 else f"unloop{self.unloop:g}")
        if self.eps:
            parts.append(f"eps{self.eps:g}")
        return "@".join(parts)

    def apply(self, obs: dict, rng: np.random.Generator | None) -> np.ndarray:
        """The map the policy sees for observation ``obs`` (``rng`` drives the corruptions)."""
        if self.estimate == "corr":
            self.load(obs["rgb"].shape[0])
            cmap = self._estimator.estimate(obs["rgb"], obs["goal_rgb"], self.fb)
        elif self.estimate == "dis":
            cmap = dis_correspondence(obs["rgb"], obs["goal_rgb"])
        elif self.estimate == "sift":
            if self._sift is None:
                self._sift = KeypointMatcher("sift")
            cur, goal = self._sift.match(obs["rgb"], obs["goal_rgb"])
            cmap = densify_matches(cur, goal, obs["rgb"].shape[:2])
        else:
            cmap = obs["correspondence"]
        if self.sigma:
            cmap = add_offset_noise(cmap, self.sigma, rng)
        if self.coverage < 1:
            cmap = drop_coverage(cmap, self.coverage, rng)
        if self.smooth > 1:
            cmap = smooth(cmap, self.smooth)
        if self.hold:  # a target memory: when the target leaves the view, act on where it was last seen
            before = self._memory.step(cmap)
            if before is not None and not cmap[..., 2].any():
                cmap = before
        return cmap
