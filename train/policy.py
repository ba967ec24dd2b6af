"""A trained network as a Controller: the greedy policy (argmax of its 7 outputs) of a pretrained
``ServoNet`` or of the finetune's Q-network, fed through the one input adapter
(``train.inputs``) with a correspondence source (``lvs.sources``: ground truth, smoothed,
corrupted or estimated from the images) and optional mirror test-time augmentation. ``lvs eval``
and the finetune's periodic evaluation both use it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lvs.controllers import Explanation
from lvs.sources import CorrespondenceSource


class PolicyController:
    def __init__(self, net, source: CorrespondenceSource | None = None, seed: int = 0, device: str = "cpu",
                 name: str = "policy"):
        self.net, self.cfg = net, net.cfg
        self.source = source or CorrespondenceSource.for_model(self.cfg)
        self.seed, self.device, self.name = seed, device, name
        self._values = np.zeros(self.cfg.num_actions, dtype=np.float32)
        self._cmap = None
        self._prev = None

    @classmethod
    def from_run(cls, run_dir: Path, source: CorrespondenceSource | None = None, seed: int = 0,
                 device: str = "cpu") -> "PolicyController":
        """The model of an ``lvs pretrain`` or ``lvs finetune`` run folder (or its ``best/``), named
        after the run and its correspondence options."""
        from train.models import load_model

        run_dir = Path(run_dir)
        ctrl = cls(load_model(run_dir, device, what="method"), source, seed, device)
        ctrl.source.load(ctrl.resolution)  # a learned estimator of another resolution fails here
        tag = ctrl.source.tag
        base = run_dir.name if run_dir.name != "best" else f"{run_dir.parent.name}-best"  # a finetune run's best/
        ctrl.name = base + (f"@{tag}" if tag else "")
        return ctrl

    @property
    def resolution(self) -> int:
        return self.cfg.resolution

    def reset(self, episode) -> None:
        self._prev = None
        self.source.reset()
        self.rng = np.random.default_rng([self.seed, *[int(abs(x) * 1000) for x in episode.start_pose]])

    def act(self, observation: dict, info: dict) -> int:
        import torch

        from train.inputs import mirror_average, observation_inputs, to_tensors

        self._cmap = self.source.apply(observation, self.rng) if "correspondence" in self.cfg.inputs else None
        arrays = observation_inputs(observation, self.cfg, self._cmap, self._prev)
        self._prev = observation["rgb"]
        views = [v.to(self.device) for v in to_tensors({k: a[None] for k, a in arrays.items()}, self.cfg)]
        with torch.no_grad():
            out = mirror_average(self.net, views, self.cfg) if self.source.mirror else self.net(*views)
        self._values = out[0].float().cpu().numpy().astype(np.float32)
        return int(np.argmax(self._values))

    def explain(self) -> Explanation:
        return Explanation(self._values.copy(), self._cmap)
