"""A trained correspondence estimator, ready to servo (``lvs.corrnet`` is the network): one pair of
uint8 RGB images in, the CONTRACTS §2 map out, with the goal image's backbone features kept for the
episode, optional test-time mirroring (the flipped pass on a second core where there is one) and
``torch.compile`` under ``lvs eval --compile``."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from lvs.corrnet import CorrConfig, build, read_config, to_map
from lvs.errors import UserError


class Estimator:
    """A trained estimator, ready to servo: ``estimate(rgb, goal_rgb)`` gives the H x W x 3 map.
    The goal image's backbone features are kept until a new goal image arrives.

    With ``compile`` (by default ``lvs.proc.compile_default()``, i.e. ``lvs eval --compile``), the
    batch-1 backbone and match of ``estimate`` run through ``torch.compile`` (``lvs.proc.compiled``;
    the cost volume's 49 products and the attention's small ops fused), compiled here on a blank
    pair; the maps differ from eager ones only by float rounding (~1e-4 px)."""

    def __init__(self, run: Path, resolution: int | None = None, device: str = "cpu", what: str = "correspondence run",
                 threshold: float = 0.5, compile: bool | None = None):
        import torch
        from safetensors.torch import load_file

        self.run = Path(run)
        cfg = read_config(self.run, what)
        self.cfg = CorrConfig.from_dict(cfg["model"])
        if resolution is not None and resolution != self.cfg.resolution:
            raise UserError(f"{what} {run} was trained at {self.cfg.resolution}x{self.cfg.resolution} but the images are "
                            f"{resolution}x{resolution}; train an estimator at {resolution} (`lvs pretrain --model corr` on such a dataset)")
        self.net = build(self.cfg)
        try:
            self.net.load_state_dict(load_file(str(self.run / "model.safetensors"), device=device))
        except Exception as e:
            raise UserError(f"{self.run / 'model.safetensors'} is missing or corrupt ({type(e).__name__}); "
                            "rerun the `lvs pretrain --model corr` command that wrote it") from None
        self.net.to(device).eval()
        self.device, self.threshold = device, float(threshold)
        self._goal_cache: dict = {}  # the goal image's features (and its mirror's), until a new goal arrives
        self.last_output: dict | None = None  # CorrNet.match's output of the last estimate()
        self._torch = torch
        from lvs.proc import compile_default, compiled

        self.compiled = compile_default() if compile is None else bool(compile)
        self._encode, self._match = self.net.encode, self.net.match
        if self.compiled:
            print(f"compiling the estimator {self.run} (torch.compile, once per process) ...", file=sys.stderr, flush=True)
            # a blank image made as a step makes one (uint8 H x W x 3, permuted: channels-last strides),
            # so that the first step does not compile again (TorchDynamo guards on strides), where the
            # mirror thread may be running another compiled network (a compile then breaks it)
            blank = self.net.normalise(torch.zeros(1, self.cfg.resolution, self.cfg.resolution, 3, dtype=torch.uint8, device=device))
            self._encode = compiled(self.net.encode, blank, what=f"the estimator {self.run}")
            with torch.inference_mode():
                f = self._encode(blank.clone())  # features made in inference mode, as in a servo step
            self._match = compiled(self.net.match, f, f, what=f"the estimator {self.run}")

    def _goal(self, goal_rgb: np.ndarray, *sides: bool):
        """The goal image's features for each side (``True``: flipped left-right; by default the
        plain side only), encoded once per goal image: the image is hashed once per call."""
        key = (goal_rgb.shape, hash(goal_rgb.tobytes()))
        if self._goal_cache.get("key") != key:
            self._goal_cache = {"key": key}
        for mirrored in sides or (False,):
            if mirrored not in self._goal_cache:
                img = goal_rgb[:, ::-1] if mirrored else goal_rgb
                g = self._torch.from_numpy(np.ascontiguousarray(img))[None].to(self.device)
                self._goal_cache[mirrored] = self._encode(self.net.normalise(g))
        return self._goal_cache[sides[0] if sides else False]

    def estimate(self, rgb: np.ndarray, goal_rgb: np.ndarray, fb: float = 0.0, mirror: bool = False, flip: bool = False) -> np.ndarray:
        """The (H, W, 3) float32 map current -> goal of one pair of uint8 RGB images; with ``fb`` > 0
        a match is kept only where the goal -> current estimate, read at its target, returns within
        ``fb`` px (``lvs.correspondence.forward_backward``; one more match, no more backbone passes).
        With ``mirror``, test-time mirror augmentation: the map is averaged with that of the pair
        flipped left-right (``lvs.correspondence.mirror_average``; one more backbone pass). With
        ``flip``, the map of the pair flipped left-right, as estimated (the flipped goal's features
        are kept beside the goal's)."""
        torch = self._torch
        if flip and (mirror or fb > 0):
            raise ValueError("flip is a plain estimate of the flipped pair: use it without mirror or fb")
        from lvs.correspondence import forward_backward, mirror_average

        if mirror and fb <= 0:
            (fwd, _), (mirrored, _) = self.estimate_pair(rgb, goal_rgb)
            return mirror_average(fwd, mirrored)
        with torch.inference_mode():
            g = self._goal(goal_rgb, flip, *((True,) if mirror else ()))
        fwd, self.last_output, c = self._pass(rgb, flip)  # the raw output (offsets, validity logit, match), for train.pose
        with torch.inference_mode():
            if mirror:
                mirrored = self._pass(rgb, True)[0]
            if fb > 0:
                bwd = to_map(self._match(g, c), rgb.shape[0], self.threshold)[0]
        if mirror:
            fwd = mirror_average(fwd, mirrored)
        return forward_backward(fwd, bwd, fb) if fb > 0 else fwd

    def _pass(self, rgb: np.ndarray, flip: bool, threads: int | None = None):
        """One plain estimate of the current image (flipped left-right with ``flip``) against the
        cached goal features of the same side: ``(map, raw output, current features)``. Safe to run
        on two threads at once for the two sides, once both goal features are cached; ``threads``:
        the torch threads to run it on (the caller's, on the mirror thread: the same sums, so the
        same bits)."""
        from lvs.proc import on_threads

        torch = self._torch
        on_threads(threads)
        img = rgb[:, ::-1] if flip else rgb
        with torch.inference_mode():
            c = self._encode(self.net.normalise(torch.from_numpy(np.ascontiguousarray(img))[None].to(self.device)))
            out = self._match(c, self._goal_cache[flip])
            return to_map(out, rgb.shape[0], self.threshold)[0], out, c

    def estimate_pair(self, rgb: np.ndarray, goal_rgb: np.ndarray, then=None):
        """``((map, output), (flipped map, flipped output))``: the plain estimate of the pair and that
        of the pair flipped left-right (as estimated, not mirrored back), for test-time mirror
        augmentation. Where this process may use a second core (``lvs.proc.mirror_thread``), the
        flipped pass runs on a second thread beside the first. Each pass is the same computation on
        one torch thread either way, so the maps are identical; the step then costs about one pass
        instead of two (README, Benchmarks). With ``then``, each side's value is
        ``then(map, output, flip)`` instead, computed on that side's thread (a pose regressor's
        reading of it, say, so that it too runs beside the other side's)."""
        from lvs.proc import mirror_thread

        torch = self._torch
        with torch.inference_mode():
            self._goal(goal_rgb, False, True)  # both cached here, before the passes share the cache

        raw: dict = {}

        def side(flip: bool, threads: int | None = None):
            m, raw[flip], _ = self._pass(rgb, flip, threads)
            return (m, raw[flip]) if then is None else then(m, raw[flip], flip)

        pool = mirror_thread()
        if pool is None:
            plain, flipped = side(False), side(True)
        else:
            job = pool.submit(side, True, torch.get_num_threads())  # as many torch threads as here
            plain = side(False)
            flipped = job.result()
        self.last_output = raw[False]
        return plain, flipped

    def estimate_batch(self, rgb: np.ndarray, goal_rgb: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) maps of B pairs (no goal caching)."""
        torch = self._torch
        with torch.inference_mode():
            a = self.net.normalise(torch.from_numpy(np.ascontiguousarray(rgb)).to(self.device))
            b = self.net.normalise(torch.from_numpy(np.ascontiguousarray(goal_rgb)).to(self.device))
            return to_map(self.net(a, b), rgb.shape[1], self.threshold)
