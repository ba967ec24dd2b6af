"""``lvs pretrain --tune-corr``: the estimator and the policy trained together, end to end.

A policy pretrained on the estimator's maps (``--init``, an ``lvs pretrain --model lvs --corr
CORR_RUN`` run) learns to act on whatever the estimator gives it, but the estimator was trained
only to match pixels (``lvs pretrain --model corr``): every error costs it the same, whether or not
the policy's action depends on it. Here the oracle's cross-entropy flows from the policy through
the map into the estimator (``lvs.corrnet.map_tensor``: the thresholded validity passes its
gradient straight through), so the estimator spends its capacity where the action is decided. The
estimator's own loss (end-point error and co-visibility, ``train.corrtrain.loss_terms``), weighted
by ``corr_weight``, keeps the map a correspondence map.

Each step: a batch of frames with the estimator's augmentation (mirror, colour permutation,
contrast: ``train.corrtrain.batch``; a mirrored pair's action is ``6 - a``), the estimator's map of
each pair, the policy's logits on it, ``CE + corr_weight x estimator loss``; Adam with a cosine
decay for both (``lr`` for the policy, ``corr_lr`` for the estimator).

The run folder is an ``lvs pretrain`` run (the policy: ``config.json``, ``model.safetensors``,
``metrics.jsonl``, ``tb/``, ``checkpoints/`` holding both networks), and ``corr/`` inside it is the
tuned estimator, a correspondence run of its own. The policy's ``model.corr`` names ``corr/``, so
``lvs eval --method RUN`` servos from RGB with the pair that was trained together.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lvs.errors import Diverged, UserError
from lvs.proc import share_cores
from train.configs import PRETRAIN_KIND, ModelConfig, run_identity


@dataclass
class JointConfig:
    init: Path
    """The policy to start from: an `lvs pretrain --model lvs --corr CORR_RUN` run (the policy on that estimator's maps); CORR_RUN is the estimator tuned with it."""
    dataset: Path
    """Training dataset (an `lvs datagen --split train` output): the oracle's actions label the policy, the GT maps the estimator."""
    out: Path = Path("runs/tune-corr")
    """Run folder (rerun the same command to resume after an interruption)."""
    steps: int = 600
    """Optimizer steps (a rerun with more steps extends the run)."""
    batch_size: int = 32
    """Image pairs per step (the estimator runs forward and backward on each)."""
    lr: float = 3e-4
    """The policy's Adam learning rate (cosine decay to 0)."""
    corr_lr: float = 1e-4
    """The estimator's Adam learning rate (cosine decay to 0)."""
    corr_weight: float = 0.1
    """Weight of the estimator's own loss (end-point error in px + 5 x co-visibility cross-entropy) beside the policy's cross-entropy."""
    val: Path | None = None
    """A val-split dataset for validation accuracy and end-point error (the estimator in the loop); a test split is refused."""
    val_frames: int = 2048
    """Validation frames (a fixed random subset of --val)."""
    device: str = "cpu"
    """cpu or cuda."""
    seed: int = 0
    """Seed of batch sampling and augmentation."""
    eval_every: int = 150
    """Steps between validation passes."""
    checkpoint_every: int = 150
    """Steps between checkpoints."""
    augment: bool = True
    """Mirror and colour augmentation."""
    extra: list[Path] = field(default_factory=list)
    """More train-split datasets whose frames join --dataset's (e.g. rounds of `lvs datagen --driver`)."""

    def __post_init__(self):
        from lvs.corrnet import read_config
        from lvs.dataset import dataset_meta
        from train.checks import check_device, extra_datasets, not_test, positive
        from train.rundir import read_run_config

        self.init, self.dataset, self.out = Path(self.init), Path(self.dataset), Path(self.out)
        self.val = Path(self.val) if self.val else None
        positive(self, "steps", "batch_size", "val_frames", "eval_every", "checkpoint_every")
        if not (self.lr > 0 and self.corr_lr > 0 and self.corr_weight >= 0):
            raise UserError("need --lr > 0, --corr-lr > 0 and --corr-weight >= 0")
        check_device(self.device)
        rc = read_run_config(self.init, "--init")
        m = ModelConfig.from_dict(rc.get("model", {})) if rc.get("kind") == PRETRAIN_KIND and "model" in rc else None
        if m is None or m.name != "lvs" or not m.corr or m.memory:
            raise UserError(f"--tune-corr --init {self.init} must be an `lvs pretrain --model lvs --corr CORR_RUN` run "
                            "(without --memory): the policy on the estimator's maps, whose estimator is tuned with it")
        read_config(Path(m.corr), "the --init run's estimator")
        self.model = m
        meta = dataset_meta(self.dataset)
        if meta["split"] != "train":
            raise UserError(f"--dataset {self.dataset} is a {meta['split']}-split dataset; train on a train split")
        if (res := int(meta["resolution"])) != m.resolution:
            raise UserError(f"--dataset {self.dataset} is {res}x{res} but --init {self.init} was trained at "
                            f"{m.resolution}x{m.resolution}; use datasets of one resolution")
        self.extra = [p for p, _ in extra_datasets(self.extra, res)]
        if self.val is not None:
            vmeta = dataset_meta(self.val)
            if int(vmeta["resolution"]) != res:
                raise UserError(f"--val {self.val} is not {res}x{res}; use datasets of one resolution")
            not_test("--val", self.val, vmeta["split"])

    def identity(self) -> dict:
        d = run_identity(self, ("steps", "out", "device", "eval_every", "checkpoint_every", "val_frames"))
        d["tune_corr"], d["extra"] = True, [str(p.resolve()) for p in self.extra]
        return d


def lr_factor(cfg: JointConfig, step: int) -> float:
    return 0.5 * (1.0 + math.cos(math.pi * min(step, cfg.steps) / cfg.steps))


def policy_logits(est, policy, cur, goal, threshold: float = 0.5):
    """The policy's logits on the estimator's map of each (current, goal) pair, differentiable in both;
    also the estimator's raw output (for its own loss)."""
    from lvs.corrnet import map_tensor
    from train.inputs import scale_map

    out = est(cur, goal)
    r, cfg = cur.shape[-1], policy.cfg
    return policy(scale_map(map_tensor(out, r, threshold), r, cfg.use_valid_mask)), out


def evaluate(est, policy, data, frames: np.ndarray, device: str, batch: int = 64) -> dict:
    """Action accuracy against the oracle and the estimator's end-point error (co-visible px), both
    with the estimator in the loop, on ``frames`` of ``data`` (eval mode, no grad)."""
    import torch

    from train.corrtrain import batch as make_batch, loss_terms

    est.eval()
    policy.eval()
    correct, epe, n = 0, 0.0, 0
    with torch.no_grad():
        for i in range(0, len(frames), batch):
            idx = frames[i : i + batch]
            cur, goal, gt = make_batch(data, idx, None, device)
            logits, out = policy_logits(est, policy, cur, goal)
            correct += int((logits.argmax(1).cpu().numpy() == data.action[idx]).sum())
            epe += float(loss_terms(out, gt, 0.0)["epe"]) * len(idx)
            n += len(idx)
    est.train()
    policy.train()
    return {"accuracy": correct / max(n, 1), "epe_px": epe / max(n, 1)}


def _save_corr(est, run_dir: Path, full_cfg: dict, step: int) -> None:
    """``corr/``: the tuned estimator as a correspondence run (``lvs.estimator.Estimator`` reads it)."""
    from lvs.corrnet import CORR_KIND
    from train.rundir import write_json_atomic, write_tensors

    d = run_dir / "corr"
    d.mkdir(parents=True, exist_ok=True)
    write_tensors(est.state_dict(), d / "model.safetensors")
    write_json_atomic(d / "config.json", {"kind": CORR_KIND, "tuned_with": str(run_dir.resolve()), "step": step,
                                           "identity": full_cfg["identity"], "model": est.cfg.to_dict()})


def run(cfg: JointConfig) -> Path:
    import torch
    import torch.nn.functional as Fn
    from tqdm import tqdm

    from lvs.estimator import Estimator
    from lvs.dataset import dataset_meta
    from train.corrtrain import batch as make_batch, loss_terms
    from train.data import TrainData
    from train.models import load_model
    from train.rundir import Checkpoints, MetricsLog, prepare_run_dir, write_json_atomic

    resuming = prepare_run_dir(cfg.out, PRETRAIN_KIND, cfg.identity(), "pretrain --tune-corr")
    run_dir = cfg.out
    full_cfg = {"kind": PRETRAIN_KIND, "identity": cfg.identity(), "steps": cfg.steps, "dataset_split": "train",
                "val_split": dataset_meta(cfg.val)["split"] if cfg.val else None, "init": str(cfg.init.resolve()), "argv": sys.argv}
    policy = load_model(cfg.init, cfg.device, what="--init").train()
    est = Estimator(Path(cfg.model.corr), cfg.model.resolution, cfg.device, what="the --init run's estimator").net.train()
    policy.cfg.corr = str((run_dir / "corr").resolve())  # the policy now reads the estimator tuned with it
    opt = torch.optim.Adam([{"params": policy.parameters(), "lr": cfg.lr}, {"params": est.parameters(), "lr": cfg.corr_lr}])
    peaks = (cfg.lr, cfg.corr_lr)
    checkpoints = Checkpoints(run_dir, "step")
    ck = checkpoints.latest() if resuming else None
    step = int(checkpoints.load(ck, opt, {"model": policy, "corr": est})["step"]) if ck is not None else 0
    write_json_atomic(run_dir / "config.json", {**full_cfg, "model": policy.cfg.to_dict()})

    data = TrainData.load_union([cfg.dataset, *cfg.extra])
    val = TrainData.load(cfg.val) if cfg.val else None
    vframes = None if val is None else np.sort(np.random.default_rng(1234).choice(
        len(val), size=min(cfg.val_frames, len(val)), replace=False))
    log = MetricsLog(run_dir, "step", step if ck is not None else None)
    if vframes is not None and step == 0:  # where it starts
        ev = evaluate(est, policy, val, vframes, cfg.device)
        log({"step": 0, "val_accuracy": ev["accuracy"], "val_epe_px": ev["epe_px"]})
    bar = tqdm(total=cfg.steps, initial=step, desc="pretrain --tune-corr", unit="step", file=sys.stderr, dynamic_ncols=True)
    try:
        while step < cfg.steps:
            rng = np.random.default_rng([cfg.seed, step])  # the batch of step s is fixed: resume-exact
            idx = rng.choice(len(data), size=min(cfg.batch_size, len(data)), replace=len(data) < cfg.batch_size)
            cur, goal, gt, flip = make_batch(data, idx, rng if cfg.augment else None, cfg.device, flips=True)
            y = torch.from_numpy(np.where(flip, 6 - data.action[idx], data.action[idx])).to(cfg.device)
            logits, out = policy_logits(est, policy, cur, goal)
            ce = Fn.cross_entropy(logits, y)
            terms = loss_terms(out, gt, 5.0)
            loss = ce + cfg.corr_weight * terms["loss"]
            if not math.isfinite(loss.item()):
                raise Diverged(f"loss became {loss.item()} at step {step + 1}; the last checkpoint in {run_dir} is kept")
            for group, peak in zip(opt.param_groups, peaks):
                group["lr"] = peak * lr_factor(cfg, step)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            bar.update(1)
            if step % 10 == 0 or step == cfg.steps:
                acc = float((logits.argmax(1) == y).float().mean())
                log({"step": step, "loss": loss.item(), "ce": ce.item(), "epe": float(terms["epe"]), "bce": float(terms["bce"]),
                     "train_batch_accuracy": acc, "lr": cfg.lr * lr_factor(cfg, step - 1)})
                bar.set_postfix(ce=f"{ce.item():.3f}", epe=f"{float(terms['epe']):.2f}")
                share_cores()  # under lvs reproduce: follow the steps running beside this one
            if vframes is not None and (step % cfg.eval_every == 0 or step == cfg.steps):
                ev = evaluate(est, policy, val, vframes, cfg.device)
                log({"step": step, "val_accuracy": ev["accuracy"], "val_epe_px": ev["epe_px"]})
                bar.set_postfix(val_acc=f"{ev['accuracy']:.3f}", val_epe=f"{ev['epe_px']:.2f}")
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                _save_corr(est, run_dir, full_cfg, step)  # before the policy that names it
                checkpoints.save(step, policy, opt, {"step": step}, full_cfg, tensors={"corr": est.state_dict()})
    finally:
        bar.close()
        log.close()
    return run_dir
