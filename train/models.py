"""Models: the paper's perception module + action module, and the learned baselines.

Every model is a config dataclass plus a module with a separable ``encoder`` (perception) and
``head`` (action module), saved as ``model.safetensors`` + ``config.json``.

Perception module (Li & Kosecka 2020): conv 5x5x16 stride 2 -> maxpool -> conv 3x3x32 -> maxpool
-> conv 3x3x64 -> maxpool -> conv 1x1x1, every conv with BatchNorm + ReLU, giving a 16x16x1 map at
256x256 input. At other resolutions the number of 2x2 max-pools adapts so the map stays 16x16:
256 -> 3 pools (the paper), 128 -> 2 (the pool after the third conv is dropped), 64 -> 1 (only the
pool after the first conv is kept). Dropping the *latest* pools keeps the early downsampling, so a
128x128 step costs about a third of dropping the first pool (the convs run at 32x32 and 16x16).
The action module flattens the 256 values and maps them to 7 outputs with one linear layer.

Two options beyond the paper, for ``lvs`` (off by default, so the default is the paper's network):
``coords`` appends two fixed channels holding each pixel's column and row, scaled to [-1, 1], to
the map: the flow a rotation or a translation causes depends on where in the image a
pixel is, which a convolution cannot see otherwise; ``head_hidden`` > 0 puts one hidden ReLU layer of
that width into the action module (``head_dropout`` on it).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from pathlib import Path

import torch
from torch import nn

from train.configs import MODEL_NAMES, NUM_ACTIONS, ModelConfig  # noqa: F401  (re-exported)

MAP_SIZE = 16


def _conv(cin, cout, k, stride=1):
    return [nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


class Perception(nn.Module):
    """The paper's perception module: (B, C, R, R) -> (B, 256) for any R in {64, 128, 256}."""

    def __init__(self, in_channels: int, resolution: int):
        super().__init__()
        pools = int(round(math.log2(resolution))) - 1 - int(math.log2(MAP_SIZE))  # after the stride-2 conv
        if pools < 0 or pools > 3:
            raise ValueError(f"resolution {resolution} cannot give a {MAP_SIZE}x{MAP_SIZE} map")
        use_pool = [True] * pools + [False] * (3 - pools)  # drop the latest pools: cheapest, early downsampling
        layers: list[nn.Module] = []
        for (cin, cout, k, s), pool in zip([(in_channels, 16, 5, 2), (16, 32, 3, 1), (32, 64, 3, 1)], use_pool):
            layers += _conv(cin, cout, k, s)
            if pool:
                layers.append(nn.MaxPool2d(2))
        layers += _conv(64, 1, 1)
        self.net = nn.Sequential(*layers)
        self.out_features = MAP_SIZE * MAP_SIZE

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).flatten(1)


class ServoNet(nn.Module):
    """``encoder`` applied to each of ``n_views`` inputs, features concatenated, ``head`` -> 7 values."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.n_views = 2 if cfg.name in ("inverse-dynamics", "siamese") else 1
        self.encoder = Perception(cfg.in_channels, cfg.resolution)
        nf = self.encoder.out_features * self.n_views
        if cfg.head_hidden > 0:
            # named so that the weights are head.0.* and head.2.* with or without the dropout
            self.head = nn.Sequential(OrderedDict([
                ("0", nn.Linear(nf, cfg.head_hidden)), ("1", nn.ReLU(inplace=True)),
                ("dropout", nn.Dropout(cfg.head_dropout)), ("2", nn.Linear(cfg.head_hidden, cfg.num_actions))]))
        else:
            self.head = nn.Linear(nf, cfg.num_actions)
        self.head_in_features = nf
        if cfg.coords and cfg.name == "lvs":
            g = torch.linspace(-1.0, 1.0, cfg.resolution)
            self.register_buffer("coord_grid", torch.stack(torch.meshgrid(g, g, indexing="xy"))[None], persistent=False)
        else:
            self.coord_grid = None

    @property
    def head_last(self) -> nn.Linear:
        """The action module's output layer (what finetune's head calibration adjusts)."""
        return self.head[-1] if isinstance(self.head, nn.Sequential) else self.head

    def features(self, *views: torch.Tensor) -> torch.Tensor:
        if self.n_views == 1:
            x = views[0]
            if self.coord_grid is not None:
                g = self.coord_grid.to(dtype=x.dtype).expand(x.shape[0], -1, -1, -1)
                x = torch.cat([x, g], 1)
            return self.encoder(x)
        b = views[0].shape[0]
        z = self.encoder(torch.cat(views, 0))  # one pass, shared weights
        return torch.cat(z.split(b, 0), 1)

    def forward(self, *views: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(*views))


def build_model(cfg: ModelConfig) -> ServoNet:
    return ServoNet(cfg)


def save_model(model: ServoNet, run_dir: Path, extra_config: dict | None = None) -> None:
    """``model.safetensors`` + ``config.json`` (each written atomically); ``extra_config`` is the
    run's own settings, with the model's config nested under ``"model"``."""
    from train.rundir import write_json_atomic, write_tensors

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_tensors(model.state_dict(), run_dir / "model.safetensors")
    write_json_atomic(run_dir / "config.json", {**(extra_config or {}), "model": model.cfg.to_dict()})


def load_model(run_dir: Path, device: str = "cpu", what: str = "run") -> ServoNet:
    """The model of a run folder (``config.json`` + ``model.safetensors``), in eval mode. A folder
    that is not a run, or a missing or corrupt weights file, is a UserError naming it."""
    from lvs.errors import UserError
    from train.rundir import read_run_config
    from train.rundir import read_tensors

    run_dir = Path(run_dir)
    cfg_all = read_run_config(run_dir, what)
    if "model" not in cfg_all:
        raise UserError(f"{what} {run_dir} holds no model (its config.json has no model section); give an `lvs pretrain` run")
    model = build_model(ModelConfig.from_dict(cfg_all["model"]))
    model.load_state_dict(read_tensors(run_dir / "model.safetensors", device))
    return model.to(device).eval()
