"""The one observation -> model-input adapter, used by pretraining batches, the finetune's replay
buffer and Q-function, and the trained-policy controller alike.

A model reads named inputs (``ModelConfig.inputs``): ``correspondence`` (the H x W x 3 map of
CONTRACTS §2), ``held_correspondence`` (``--memory``: the episode's last earlier map with a valid
pixel, zeros before there was one; :class:`HeldMap`), ``rgb``, ``goal_rgb``, ``next_rgb`` (inverse dynamics; as a policy it reads the goal
image: "which action leads to I_g") and ``prev_rgb`` (locomotion). Arrays are kept as they are
stored - the map as float16 (its dataset dtype), images as uint8 - and :func:`to_tensors` turns a
batch of them into the model's input tensors: images scaled to [-0.5, 0.5], map offsets divided by
the image size, the valid mask kept or dropped, locomotion's three frames stacked, and the held
map stacked after the current one.
"""

from __future__ import annotations

import numpy as np

from lvs.sources import TargetMemory

#: storage dtype of each named input
DTYPES = {"correspondence": np.float16, "held_correspondence": np.float16, "rgb": np.uint8, "goal_rgb": np.uint8, "next_rgb": np.uint8, "prev_rgb": np.uint8}


def image_input(x: np.ndarray):
    """(B, R, R, 3) uint8 -> (B, 3, R, R) float in [-0.5, 0.5]."""
    import torch

    t = torch.from_numpy(np.ascontiguousarray(x)).permute(0, 3, 1, 2).float()
    return t.mul_(1.0 / 255.0).sub_(0.5)


def correspondence_input(corr: np.ndarray, resolution: int, use_valid_mask: bool):
    """(B, R, R, 3) maps -> (B, C, R, R) float: offsets divided by the image size, optional mask."""
    import torch

    return scale_map(torch.from_numpy(np.ascontiguousarray(corr)).float().permute(0, 3, 1, 2), resolution, use_valid_mask)


def scale_map(t, resolution: int, use_valid_mask: bool):
    """(B, 3, R, R) map tensor in pixels -> the policy's input: offsets divided by the image size,
    the valid mask kept or dropped (differentiable: ``--tune-corr`` trains through it)."""
    import torch

    t = t * torch.tensor([1.0 / resolution, 1.0 / resolution, 1.0], dtype=t.dtype, device=t.device).view(1, 3, 1, 1)
    return t if use_valid_mask else t[:, :2].contiguous()


def to_tensors(arrays: dict, cfg) -> list:
    """A batch of named input arrays (``cfg.inputs``) -> the model's input tensors, in order."""
    import torch

    out = []
    for name in cfg.inputs:
        if name in ("correspondence", "held_correspondence"):
            out.append(correspondence_input(arrays[name], cfg.resolution, cfg.use_valid_mask))
        else:
            out.append(image_input(arrays[name]))
    return [torch.cat(out, 1)] if cfg.name == "locomotion" or (cfg.name == "lvs" and len(out) > 1) else out


class HeldMap(TargetMemory):
    """``held_correspondence`` online (``--memory``): :class:`lvs.sources.TargetMemory` in the
    input's storage dtype, zeros until a map saw the target."""

    def __init__(self):
        super().__init__(DTYPES["held_correspondence"])

    def step(self, cmap: np.ndarray) -> np.ndarray:
        before = super().step(cmap)
        return np.zeros(np.shape(cmap), self.dtype) if before is None else before


def observation_inputs(obs: dict, cfg, cmap: np.ndarray | None = None, prev_rgb: np.ndarray | None = None,
                       held: HeldMap | None = None) -> dict:
    """One env observation -> the model's named input arrays (one frame, storage dtypes). ``cmap``
    replaces the observation's correspondence map (a smoothed, corrupted or estimated one);
    ``prev_rgb`` is locomotion's previous frame (the current one at an episode's start); ``held``
    the episode's :class:`HeldMap` (``--memory``), stepped here."""
    out = {}
    for name in cfg.inputs:
        if name == "correspondence":
            out[name] = np.asarray(obs["correspondence"] if cmap is None else cmap).astype(DTYPES[name])
        elif name == "held_correspondence":
            if held is None:
                raise ValueError("a --memory model needs the episode's HeldMap")
            out[name] = held.step(out["correspondence"])
        elif name in ("goal_rgb", "next_rgb"):
            out[name] = obs["goal_rgb"]
        elif name == "prev_rgb":
            out[name] = obs["rgb"] if prev_rgb is None else prev_rgb
        else:
            out[name] = obs[name]
    return out


def online_shapes(cfg) -> dict:
    """What a replay buffer stores per frame for ``cfg``'s model: name -> (shape, dtype)."""
    from lvs.errors import UserError

    if "prev_rgb" in cfg.inputs:
        raise UserError(f"model {cfg.name!r} has no single-frame form; use lvs, siamese or inverse-dynamics")
    r = cfg.resolution
    return {name: ((r, r, 3), DTYPES[name]) for name in cfg.inputs}


def mirror(views: list, actions, flip, cfg):
    """Left-right mirror augmentation of the samples where ``flip`` is set: the images (or the
    correspondence map, with ``du`` negated) are flipped horizontally and action ``a`` becomes
    ``6 - a`` - the mirrored world with the mirrored expert (the action set is symmetric)."""
    import torch

    f = torch.as_tensor(flip, dtype=torch.bool)
    out = []
    for v in views:
        m = v.flip(3)
        if cfg.name == "lvs":  # du of every stacked map (the current one and, with --memory, the held one)
            m[:, ::cfg.map_channels] = -m[:, ::cfg.map_channels]
        out.append(torch.where(f[:, None, None, None], m, v))
    return out, torch.where(f, 6 - actions, actions)


def mirror_average(model, x: list, cfg, out=None):
    """Test-time mirror augmentation: the mean of ``model``'s outputs on its inputs ``x`` (``out``,
    if already computed) and on their mirror images, read with actions reversed (a -> 6 - a)."""
    import torch

    n = x[0].shape[0]
    xm, _ = mirror(x, torch.zeros(n, dtype=torch.long), np.ones(n, bool), cfg)
    if out is None:
        out = model(*x)
    return 0.5 * (out + model(*xm).flip(1))
