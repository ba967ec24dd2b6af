"""A learned clearance check from the current RGB image alone (``lvs pretrain --model clearance``)
(the net ``lvs eval --method METHOD@safe:RUN`` reads; the safety layer is ``train.safe``).

Most RGB-only failures are collisions: a misread bearing sends the robot into a wall or a door's
edge (session 32: 48 of the 87 test failures of ``models/pose-128``). How far the robot can drive
along each of its 7 headings is visible in one image: where the floor meets a wall or a piece of
furniture, at the fixed camera height. So a small CNN reads the current image (average-pooled to
64 x 64) and regresses, for each action's heading, the free distance ahead of the robot's disc
(``lvs.scenes.Scene.free_distance_ahead``, clipped to ``REACH`` m), trained on exact labels at
random free poses of the train scenes (:func:`frames`), with a left-right mirror (the actions
reversed) and colour permutation, gain and grey-scale augmentation, since the test textures are
unseen.

The safety layer it gives a servo (``@safe:RUN``) is ``train.safe.SafeController``. Run folder: ``config.json`` + ``model.safetensors``, ``checkpoints/``, ``metrics.jsonl``,
``tb/``; rerun the command to resume.
"""

from __future__ import annotations

import hashlib
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from lvs.errors import Diverged, UserError
from lvs.geometry import HEADING_OFFSETS, NUM_ACTIONS

CLEARANCE_KIND = "lvs-clearance"
#: the input image's side
SIDE = 64
#: free distance labels are clipped here (m)
REACH = 1.0
FRAMES_VERSION = 1


@dataclass
class ClearanceConfig:
    out: Path = Path("runs/clearance")
    """Run folder (rerun the same command to resume)."""
    resolution: int = 128
    """Image size in pixels of the servo it guards (the image is pooled to 64x64)."""
    frames: int = 30000
    """Random free poses of the train scenes, rendered, with their exact free distances (cached)."""
    frames_seed: int = 0
    """Seed of the poses (--seed is the training's)."""
    val_frames: int = 2000
    """Val-split frames on which the error is monitored and the checkpoint chosen."""
    steps: int = 2000
    """Optimizer steps."""
    batch_size: int = 128
    """Images per step."""
    lr: float = 2e-3
    """Peak learning rate (one-cycle)."""
    width: int = 32
    """Channels of the first convolutions (doubling twice)."""
    seed: int = 0
    """Seed of initialisation, batches and augmentation."""
    device: str = "cpu"
    """cpu or cuda."""
    eval_every: int = 250
    """Steps between val passes (and checkpoints)."""

    def __post_init__(self):
        from train.checks import check_device, positive

        self.out = Path(self.out)
        positive(self, "resolution", "frames", "val_frames", "steps", "batch_size", "lr", "eval_every")
        if self.resolution % SIDE:
            raise UserError(f"the clearance net pools the image to {SIDE}x{SIDE}; resolution {self.resolution} is not a multiple")
        if self.width < 8 or self.width % 8:
            raise UserError(f"--width must be a positive multiple of 8 for --model clearance, got {self.width}")
        check_device(self.device)

    def identity(self) -> dict:
        d = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()}
        for k in ("out", "device", "eval_every"):
            d.pop(k)
        return d


def free_distances(scene, pose) -> np.ndarray:
    """The free distance ahead (m, clipped to ``REACH``) along each action's heading from ``pose``."""
    x, y, th = pose
    return np.array([scene.free_distance_ahead((x, y, th + o), max_dist=REACH) for o in HEADING_OFFSETS], np.float32)


def pool(rgb: np.ndarray) -> np.ndarray:
    """``(..., R, R, 3)`` uint8 -> ``(..., 64, 64, 3)`` uint8 block means."""
    r = rgb.shape[-2]
    k = r // SIDE
    x = rgb.reshape(*rgb.shape[:-3], SIDE, k, SIDE, k, 3).astype(np.float32).mean((-4, -2))
    return np.round(x).astype(np.uint8)


def frames(split: str, n: int, seed: int, resolution: int, desc: str | None = None, chunk: int = 2000) -> Path:
    """``$LVS_CACHE/clearance/<split>-<n>-s<seed>-<res>.npz``: ``rgb`` (N, 64, 64, 3) uint8 of random
    free poses (uniform over the split's scenes and their free space, heading uniform) and ``free``
    (N, 7) float32; built when missing (a few minutes: rendering only), in resumable chunks of
    ``chunk`` frames (``lvs.cache.build_chunked``: a rerun after an interruption renders only the
    rest, and the frames are those of an uninterrupted run)."""
    from tqdm import tqdm

    from lvs.cache import build_chunked, cache_dir, locked
    from lvs.env import ServoNavEnv
    from lvs.scenes import ROBOT_RADIUS

    path = cache_dir() / "clearance" / f"{split}-{n}-s{seed}-{resolution}-v{FRAMES_VERSION}.npz"
    if path.exists():
        return path
    rng = np.random.default_rng([seed, int(hashlib.sha1(split.encode()).hexdigest()[:8], 16)])
    env = ServoNavEnv(scenes=split, resolution=resolution)
    bar = tqdm(total=n, desc=desc or f"clearance frames ({split})", unit="frame", file=sys.stderr, dynamic_ncols=True)

    def make(k: int) -> dict:
        rgb, free = np.zeros((k, SIDE, SIDE, 3), np.uint8), np.zeros((k, NUM_ACTIONS), np.float32)
        for i in range(k):
            world = env.world_for(env.scene_ids[int(rng.integers(len(env.scene_ids)))])
            pose = world.scene.sample_free_pose(rng, clearance=ROBOT_RADIUS + 0.01)
            rgb[i] = pool(world.render(pose)[0])
            free[i] = free_distances(world.scene, pose)
            bar.update(1)
        return {"rgb": rgb, "free": free}

    with locked(path):  # two runs started together: one renders, the other waits
        try:
            if not path.exists():
                build_chunked(path, n, chunk, rng, make, bar)
        finally:
            bar.close()
            env.close()
    return path


@dataclass
class ClearanceModel:
    width: int = 32
    resolution: int = 128

    def to_dict(self) -> dict:
        return {"kind": "clearance-model", **asdict(self)}


def build(model: ClearanceModel):
    import torch
    from torch import nn

    class ClearanceNet(nn.Module):
        def __init__(self, model: ClearanceModel):
            super().__init__()
            self.cfg = model
            w = model.width

            def blk(i, o, stride):
                return nn.Sequential(nn.Conv2d(i, o, 3, stride, 1), nn.GroupNorm(8, o), nn.ReLU())

            self.features = nn.Sequential(blk(3, w, 2), blk(w, w, 1), blk(w, 2 * w, 2), blk(2 * w, 2 * w, 1), blk(2 * w, 4 * w, 2),
                                          blk(4 * w, 4 * w, 2))  # 64 -> 4
            self.head = nn.Sequential(nn.Flatten(), nn.Linear(4 * w * 16, 128), nn.ReLU(), nn.Linear(128, NUM_ACTIONS))

        def forward(self, img):
            """``(N, 3, 64, 64)`` float in [-0.5, 0.5] -> ``(N, 7)`` free distance ahead (m)."""
            return REACH * torch.sigmoid(self.head(self.features(img)))

        @staticmethod
        def tensor(rgb):
            return torch.as_tensor(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float().div(255.0).sub(0.5)

    return ClearanceNet(model)


def augmented(img, free, rng: np.random.Generator):
    """A batch mirrored left-right at random (the actions' order reversed), its colour channels
    permuted, each channel scaled by a gain in [0.6, 1.4] and a quarter of the images made grey."""
    import torch

    n = len(img)
    flip = torch.from_numpy(rng.random(n) < 0.5)
    img = torch.where(flip[:, None, None, None], img.flip(-1), img)
    free = torch.where(flip[:, None], free.flip(-1), free)
    perm = torch.from_numpy(np.argsort(rng.random((n, 3)), 1))
    img = torch.gather(img, 1, perm[:, :, None, None].expand_as(img))
    img = (img + 0.5) * torch.from_numpy(rng.uniform(0.6, 1.4, (n, 3, 1, 1)).astype(np.float32)) - 0.5
    grey = torch.from_numpy(rng.random(n) < 0.25)
    img = torch.where(grey[:, None, None, None], img.mean(1, keepdim=True).expand_as(img), img)
    return img.clamp(-0.5, 0.5), free


def val_error(net, img, free) -> dict:
    """Mean absolute error (m) and, for the decision a ``clear`` of 0.2 m takes, the share of truly
    blocked headings (< 0.2 m free) read as clear and of clear ones read as blocked."""
    import torch

    net.eval()
    with torch.no_grad():
        pred = torch.cat([net(img[i : i + 512]) for i in range(0, len(img), 512)])
    net.train()
    blocked = free < 0.2
    return {"val_mae_m": float((pred - free).abs().mean()), "val_missed_blocked": float((pred[blocked] >= 0.2).float().mean()),
            "val_false_blocked": float((pred[~blocked] < 0.2).float().mean())}


def run(cfg: ClearanceConfig) -> Path:
    import torch
    from tqdm import tqdm

    from train.posetrain import one_cycle
    from train.rundir import Checkpoints, MetricsLog, prepare_run_dir, write_json_atomic, write_tensors

    resuming = prepare_run_dir(cfg.out, CLEARANCE_KIND, cfg.identity(), "clearance")
    model = ClearanceModel(cfg.width, cfg.resolution)
    full = {"kind": CLEARANCE_KIND, "identity": cfg.identity(), "dataset_split": "train", "val_split": "val", "argv": sys.argv}
    tr = np.load(frames("train", cfg.frames, cfg.frames_seed, cfg.resolution, "clearance frames (train)"))
    va = np.load(frames("val", cfg.val_frames, cfg.frames_seed + 1, cfg.resolution, "clearance frames (val)"))
    torch.manual_seed(cfg.seed)
    net = build(model).to(cfg.device)
    X, Y = torch.from_numpy(tr["rgb"]), torch.from_numpy(tr["free"])
    vx, vy = net.tensor(va["rgb"]).to(cfg.device), torch.from_numpy(va["free"]).to(cfg.device)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=1e-2)
    checkpoints = Checkpoints(cfg.out, "step", top_level=False)
    ck = checkpoints.latest()
    state = checkpoints.load(ck, opt, {"model": net}) if ck is not None else {"step": 0, "best": None}
    step = int(state["step"])
    log = MetricsLog(cfg.out, "step", step if resuming else None)
    if not resuming:
        write_json_atomic(cfg.out / "config.json", {**full, "model": model.to_dict()})
    bar = tqdm(total=cfg.steps, initial=step, desc="clearance", unit="step", file=sys.stderr, dynamic_ncols=True)
    net.train()
    try:
        while step < cfg.steps:
            rng = np.random.default_rng([cfg.seed, step])  # the batch of step s is fixed: resume-exact
            i = torch.from_numpy(rng.integers(0, len(X), cfg.batch_size))
            img, free = augmented(net.tensor(X[i]), Y[i], rng)
            loss = torch.nn.functional.smooth_l1_loss(net(img.to(cfg.device)), free.to(cfg.device), beta=0.05)
            if not math.isfinite(loss.item()):
                raise Diverged(f"loss became {loss.item()} at step {step + 1}; the last checkpoint in {cfg.out} is kept")
            for g in opt.param_groups:
                g["lr"] = one_cycle(step, cfg.steps, cfg.lr)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            bar.update(1)
            if step % 10 == 0:
                log({"step": step, "loss": loss.item()})
            if step % cfg.eval_every == 0 or step == cfg.steps:
                row = val_error(net, vx, vy)
                log({"step": step, **row})
                bar.set_postfix(val_mae=f"{row['val_mae_m']:.3f}m")
                if state["best"] is None or row["val_mae_m"] < state["best"]["val_mae_m"]:  # chosen on val
                    state["best"] = {"step": step, **row}
                    write_tensors(net.state_dict(), cfg.out / "model.safetensors")
                    write_json_atomic(cfg.out / "config.json", {**full, "model": model.to_dict(), "best": state["best"]})
                state["step"] = step
                checkpoints.save(step, net, opt, dict(state), full)
    finally:
        bar.close()
        log.close()
    print(f"clearance: best val MAE {state['best']['val_mae_m']:.3f} m at step {state['best']['step']}", file=sys.stderr)
    return cfg.out


def load(run: Path, device: str = "cpu"):
    from train.rundir import read_run_config, read_tensors

    cfg = read_run_config(Path(run), "clearance run")
    if cfg.get("kind") != CLEARANCE_KIND or not (Path(run) / "model.safetensors").exists():
        raise UserError(f"@safe:{run} is not a trained clearance run; train one with `lvs pretrain --model clearance --out RUN`")
    model = ClearanceModel(int(cfg["model"]["width"]), int(cfg["model"]["resolution"]))
    net = build(model)
    try:
        net.load_state_dict(read_tensors(Path(run) / "model.safetensors", device))
    except RuntimeError:
        raise UserError(f"{Path(run) / 'model.safetensors'} does not fit the clearance net of its config.json; "
                        "rerun the `lvs pretrain --model clearance` command that wrote it") from None
    return net.to(device).eval()
