"""The learned dense correspondence estimator (``lvs pretrain --model corr``): current + goal RGB
in, the CONTRACTS §2 map ``(du, dv, valid)`` out, with no depth and no poses.

Why this design. Our offsets reach the image width and the two views share as little as 1/256 of
the image, so local flow (DIS, FlowNet) cannot find the match and most pixels have none. The
estimator therefore matches *globally*, as GMFlow does, and predicts co-visibility explicitly:

1. **Backbone** (shared by both images): strided convs with GroupNorm to features at 1/4 (32x32 at
   128^2, ``dim``/2 channels) and 1/8 (16x16, ``dim`` channels).
2. **Context** at 1/8: sine position codes, then ``layers`` transformer layers of self-attention
   within each image and cross-attention to the other (256 tokens at 128^2: cheap on a CPU).
3. **Global match** at 1/8: softmax over the goal image of the feature correlation; the expected
   goal position minus the pixel's own gives the coarse offset (any distance, one step).
4. **Refinement** at 1/4: the coarse offset upsampled, the goal features warped by it, a (2r+1)^2
   local correlation of each current feature with the warped ones around it (PWC-Net's cost
   volume), a soft-argmax over that window and a small conv head giving
   a residual offset and the co-visibility logit.
5. The 1/4 offsets and validity are bilinearly upsampled to H x W; pixels with validity below the
   threshold (0.5; ``@validP`` in ``lvs eval``) get ``valid = 0, du = dv = 0`` as the contract says.

The goal image is fixed over an episode, so ``lvs.estimator.Estimator`` keeps its backbone features and only
the current image goes through the backbone at each step. torch is imported by the functions that
need it; the training loop is ``train.corrtrain``.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from lvs.errors import UserError

CORR_KIND = "lvs-corr"


@dataclass
class CorrConfig:
    resolution: int = 128
    """Input image size in pixels (64, 128 or 256); set from the training dataset."""
    dim: int = 64
    """Feature channels at 1/8 resolution (half of it at 1/4)."""
    layers: int = 2
    """Transformer layers (self + cross attention) at 1/8 resolution."""
    heads: int = 4
    """Attention heads."""
    radius: int = 3
    """Radius of the local correlation window of the refinement, in 1/4-resolution pixels."""
    dustbin: bool = False
    """A learned no-match score beside the goal positions in the global softmax (SuperGlue's
    dustbin): a pixel with no co-visible match can say so instead of spreading its probability, and
    that probability is one more input of the co-visibility head (off by default until it wins on
    val; runs saved before it existed read as off)."""
    name: str = "corr"

    def __post_init__(self):
        if self.resolution not in (64, 128, 256):
            raise UserError(f"unsupported resolution {self.resolution}; use 64, 128 or 256")
        if self.dim % (2 * self.heads) or self.dim <= 0:
            raise UserError(f"--corr-dim must be a positive multiple of 2 x heads ({2 * self.heads}), got {self.dim}")
        if self.layers < 0 or self.radius < 1:
            raise UserError("--corr-layers must be >= 0 and the refinement radius >= 1")

    def to_dict(self) -> dict:
        return {"kind": "lvs-corr-model", **asdict(self)}

    @classmethod
    def from_dict(cls, d: dict) -> "CorrConfig":
        return cls(**{"dustbin": False, **{k: v for k, v in d.items() if k in cls.__dataclass_fields__}})


@functools.cache
def _modules():
    """The torch modules, defined on first use so that importing this file does not import torch;
    once per process, so that every estimator is of one class and ``torch.compile`` (which guards on
    the module's class) reuses its graphs instead of recompiling them for each estimator built."""
    import torch
    import torch.nn.functional as Fn
    from torch import nn

    def conv(cin, cout, stride=1):
        return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.GroupNorm(8, cout), nn.ReLU(inplace=True))

    class Res(nn.Module):
        def __init__(self, c):
            super().__init__()
            self.a, self.b = conv(c, c), nn.Sequential(nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.GroupNorm(8, c))

        def forward(self, x):
            return Fn.relu(x + self.b(self.a(x)))

    class Backbone(nn.Module):
        def __init__(self, dim):
            h = dim // 2
            super().__init__()
            self.to4 = nn.Sequential(nn.Conv2d(3, 32, 5, 2, 2, bias=False), nn.GroupNorm(8, 32), nn.ReLU(inplace=True),
                                     conv(32, h, 2), Res(h))
            self.to8 = nn.Sequential(conv(h, dim, 2), Res(dim))

        def forward(self, x):
            f4 = self.to4(x)
            return f4, self.to8(f4)

    class Layer(nn.Module):
        """Self-attention within the image, cross-attention to the other, a feed-forward block."""

        def __init__(self, dim, heads):
            super().__init__()
            self.self_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
            self.cross_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
            self.n1, self.n2, self.n3 = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
            self.ff = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

        def forward(self, x, other):
            y = self.n1(x)
            x = x + self.self_attn(y, y, y, need_weights=False)[0]
            o = self.n2(other)
            x = x + self.cross_attn(self.n2(x), o, o, need_weights=False)[0]
            return x + self.ff(self.n3(x))

    class CorrNet(nn.Module):
        def __init__(self, cfg: CorrConfig):
            super().__init__()
            self.cfg = cfg
            d, r = cfg.dim, cfg.radius
            self.backbone = Backbone(d)
            self.layers = nn.ModuleList(Layer(d, cfg.heads) for _ in range(cfg.layers))
            self.proj4 = nn.Conv2d(d // 2, d // 2, 1)
            k = (2 * r + 1) ** 2
            self.refine = nn.Sequential(nn.Conv2d(k + 2 + d // 2 + 2 + int(cfg.dustbin), 48, 3, 1, 1), nn.ReLU(inplace=True),
                                        nn.Conv2d(48, 48, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(48, 3, 3, 1, 1))
            dy, dx = torch.meshgrid(torch.arange(-r, r + 1.0), torch.arange(-r, r + 1.0), indexing="ij")
            if cfg.dustbin:
                self.bin_score = nn.Parameter(torch.tensor(1.0))
            self.register_buffer("window", torch.stack([dx.flatten(), dy.flatten()], 1), persistent=False)  # (k, 2)

        @staticmethod
        def normalise(img_u8):
            """(B, R, R, 3) uint8 tensor -> (B, 3, R, R) float in [-0.5, 0.5]."""
            return img_u8.permute(0, 3, 1, 2).float().div(255.0).sub(0.5)

        def encode(self, img):
            """Backbone features (f4, f8) of a (B, 3, R, R) image batch."""
            return self.backbone(img)

        def _pos(self, h, w, d, device):
            y, x = torch.meshgrid(torch.arange(h, device=device, dtype=torch.float32),
                                  torch.arange(w, device=device, dtype=torch.float32), indexing="ij")
            freq = torch.exp(torch.arange(0, d // 4, device=device) * (-math.log(100.0) / max(d // 4, 1)))
            ang = torch.cat([x.flatten()[:, None] * freq, y.flatten()[:, None] * freq], 1)
            return torch.cat([ang.sin(), ang.cos()], 1)  # (h*w, d)

        def match(self, cur, goal):
            """Offsets and validity from the backbone features of the current and goal images.
            Returns a dict: ``coarse`` (B, 2, R/8, R/8) and ``flow`` (B, 2, R/4, R/4) offsets in
            pixels of the full image, ``valid_logit`` (B, 1, R/4, R/4) and ``match_logp`` (B, hw,
            hw [+ 1 for the dustbin]), the log-probabilities of the global match at 1/8."""
            (c4, c8), (g4, g8) = cur, goal
            b, d, h, w = c8.shape
            s8 = self.cfg.resolution / w
            pos = self._pos(h, w, d, c8.device)
            x = c8.flatten(2).transpose(1, 2) + pos
            y = g8.flatten(2).transpose(1, 2) + pos
            for layer in self.layers:
                x, y = layer(x, y), layer(y, x)
            # global match: expected goal position under the softmax of the correlation
            scores = x @ y.transpose(1, 2) / math.sqrt(d)  # (B, hw, hw)
            if self.cfg.dustbin:
                scores = torch.cat([scores, self.bin_score.expand(b, h * w, 1).to(scores.dtype)], -1)
            logp = torch.log_softmax(scores, -1)
            prob = logp.exp()[..., : h * w]
            nomatch = 1.0 - prob.sum(-1)  # the dustbin's share (0 without one)
            conf = prob.max(-1).values.reshape(b, 1, h, w)
            prob = prob / prob.sum(-1, keepdim=True).clamp_min(1e-6)
            grid = torch.stack(torch.meshgrid(torch.arange(w, device=c8.device, dtype=x.dtype),
                                              torch.arange(h, device=c8.device, dtype=x.dtype), indexing="xy"), -1).reshape(-1, 2)
            coarse = (prob @ grid - grid).transpose(1, 2).reshape(b, 2, h, w) * s8
            # refinement at 1/4: local correlation around the upsampled coarse target
            h4, w4 = c4.shape[-2:]
            s4 = self.cfg.resolution / w4
            up = Fn.interpolate(coarse, size=(h4, w4), mode="bilinear", align_corners=False)
            f1, f2 = self.proj4(c4), self.proj4(g4)
            base = torch.stack(torch.meshgrid(torch.arange(w4, device=c4.device, dtype=up.dtype),
                                              torch.arange(h4, device=c4.device, dtype=up.dtype), indexing="xy"), -1)
            tgt = base[None] + up.permute(0, 2, 3, 1) / s4  # (B, h4, w4, 2) in 1/4 pixels
            norm = torch.tensor([2.0 / w4, 2.0 / h4], device=c4.device, dtype=up.dtype)
            warped = Fn.grid_sample(f2, (tgt + 0.5) * norm - 1.0, align_corners=False)  # goal features at the targets
            r = self.cfg.radius
            # PWC-Net's cost volume: the current feature against the warped goal features around it
            pad = Fn.pad(warped, (r, r, r, r))  # window (dy, dx) of pixel (y, x) = pad[y + r + dy, x + r + dx]
            cost = torch.stack([(pad[:, :, i : i + h4, j : j + w4] * f1).sum(1) for i in range(2 * r + 1) for j in range(2 * r + 1)],
                               1) / math.sqrt(f1.shape[1])  # (B, k, h4, w4)
            conf4 = Fn.interpolate(conf, size=(h4, w4), mode="bilinear", align_corners=False)
            inside = ((tgt[..., 0] >= -0.5) & (tgt[..., 0] < w4 - 0.5) & (tgt[..., 1] >= -0.5) & (tgt[..., 1] < h4 - 0.5))
            feats = [cost, up / self.cfg.resolution, f1, conf4, inside[:, None].to(up.dtype)]
            if self.cfg.dustbin:
                feats.append(Fn.interpolate(nomatch.reshape(b, 1, h, w), size=(h4, w4), mode="bilinear", align_corners=False))
            feats = torch.cat(feats, 1)
            p = torch.softmax(cost, 1)  # soft-argmax in the window
            delta = torch.stack([(p * self.window[:, i, None, None]).sum(1) for i in (0, 1)], 1)
            out = self.refine(feats)
            flow = up + (delta + out[:, :2]) * s4
            return {"coarse": coarse, "flow": flow, "valid_logit": out[:, 2:3], "match_logp": logp}

        def forward(self, cur_img, goal_img):
            b = cur_img.shape[0]
            f4, f8 = self.encode(torch.cat([cur_img, goal_img], 0))
            return self.match((f4[:b], f8[:b]), (f4[b:], f8[b:]))

    return CorrNet


def build(cfg: CorrConfig):
    return _modules()(cfg)


def map_tensor(out: dict, resolution: int, threshold: float = 0.5):
    """The network's output -> (B, 3, H, W) maps of CONTRACTS §2 as a differentiable tensor: the
    values are those of :func:`to_map`, and the thresholded validity passes its gradient straight
    through to the co-visibility probability (``lvs pretrain --tune-corr`` trains through it)."""
    import torch
    import torch.nn.functional as Fn

    flow = Fn.interpolate(out["flow"], size=(resolution, resolution), mode="bilinear", align_corners=False)
    p = torch.sigmoid(Fn.interpolate(out["valid_logit"], size=(resolution, resolution), mode="bilinear", align_corners=False))
    valid = (p > threshold).to(p.dtype) + (p - p.detach())  # exactly 0 or 1 forward
    return torch.cat([flow * valid, valid], 1)


def to_map(out: dict, resolution: int, threshold: float = 0.5) -> np.ndarray:
    """The network's output -> (B, H, W, 3) float32 maps of CONTRACTS §2 (bilinear upsampling);
    pixels whose co-visibility probability is below ``threshold`` are invalid."""
    import torch

    with torch.no_grad():
        m = map_tensor({k: out[k].float() for k in ("flow", "valid_logit")}, resolution, threshold).permute(0, 2, 3, 1)
    return np.ascontiguousarray(m.cpu().numpy())


def read_config(run: Path, what: str = "correspondence run") -> dict:
    """``config.json`` of an estimator run, or a UserError saying what the folder is instead."""
    run = Path(run)
    try:
        cfg = json.loads((run / "config.json").read_text())
    except (OSError, ValueError):
        raise UserError(f"{what} {run} is not a run directory (no readable config.json); "
                        "give an `lvs pretrain --model corr` run") from None
    if cfg.get("kind") != CORR_KIND or "model" not in cfg:
        raise UserError(f"{what} {run} is a {cfg.get('kind', 'unknown')!r} run, not a correspondence estimator; "
                        "train one with `lvs pretrain --model corr --dataset TRAIN --out RUN`")
    return cfg
