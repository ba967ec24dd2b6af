"""``lvs pretrain``: supervised training on the oracle's actions (cross-entropy), validation
accuracy on a held-out dataset, periodic atomic checkpoints, resume after kill, clean NaN stop.

Run directory (CONTRACTS §4): ``config.json``, ``model.safetensors`` (the latest weights),
``metrics.jsonl``, ``tb/`` (TensorBoard), ``checkpoints/step-NNNNNNN/`` (model, optimizer, state).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from lvs.errors import UserError

RUN_KIND = "lvs-pretrain"


class Diverged(RuntimeError):
    """The loss became NaN/inf; the last good checkpoint is kept."""


@dataclass
class PretrainConfig:
    dataset: Path
    model: str = "lvs"
    out: Path = Path("runs/pretrain-lvs")
    steps: int = 1500
    batch_size: int = 128
    lr: float = 1e-3
    val: Path | None = None
    device: str = "cpu"
    seed: int = 0
    eval_every: int = 250
    checkpoint_every: int = 250
    smooth: int = 0
    use_valid_mask: bool = True
    augment: bool = True
    lr_schedule: str = "cosine"
    val_frames: int = 4096
    coords: bool = False
    head_hidden: int = 0
    head_dropout: float = 0.0

    def __post_init__(self):
        from train.models import MODEL_NAMES

        self.dataset, self.out = Path(self.dataset), Path(self.out)
        self.val = Path(self.val) if self.val else None
        if self.model not in MODEL_NAMES:
            raise UserError(f"unknown --model {self.model!r}; use one of {', '.join(MODEL_NAMES)}")
        for name in ("steps", "batch_size", "eval_every", "checkpoint_every"):
            if getattr(self, name) <= 0:
                raise UserError(f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        if not self.lr > 0:
            raise UserError(f"--lr must be positive, got {self.lr}")
        if self.head_hidden < 0:
            raise UserError(f"--head-hidden must be 0 (off) or positive, got {self.head_hidden}")
        if not 0.0 <= self.head_dropout < 1.0:
            raise UserError(f"--head-dropout must be in [0, 1), got {self.head_dropout}")
        if self.head_dropout and not self.head_hidden:
            raise UserError("--head-dropout needs a hidden layer: add --head-hidden N")
        if self.coords and self.model != "lvs":
            raise UserError("--coords applies to --model lvs only")
        if self.lr_schedule not in ("cosine", "constant"):
            raise UserError(f"unknown --lr-schedule {self.lr_schedule!r}; use cosine or constant")

    def lr_at(self, step: int) -> float:
        """Learning rate of step ``step`` (0-based): cosine decay to 0 over ``steps``, or constant."""
        if self.lr_schedule == "constant":
            return self.lr
        return self.lr * 0.5 * (1.0 + math.cos(math.pi * min(step, self.steps) / self.steps))

    def identity(self) -> dict:
        d = asdict(self)
        d = {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}
        for k in ("coords", "head_hidden", "head_dropout"):  # runs from before these options existed keep resuming
            if not d[k]:
                d.pop(k)
        d.pop("steps")  # a resumed run may be extended
        d.pop("out")
        return d


def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def _latest_checkpoint(run: Path) -> Path | None:
    ck = sorted((run / "checkpoints").glob("step-*[0-9]")) if (run / "checkpoints").exists() else []
    return ck[-1] if ck else None


def save_optimizer(optimizer, path: Path) -> None:
    """Optimizer state as safetensors (tensors) + its param groups as JSON metadata - no pickle."""
    from safetensors.torch import save_file

    sd = optimizer.state_dict()
    tensors = {f"{pid}.{k}": v.detach().cpu().contiguous() for pid, st in sd["state"].items() for k, v in st.items()}
    save_file(tensors, str(path), metadata={"param_groups": json.dumps(sd["param_groups"])})


def load_optimizer(optimizer, path: Path) -> None:
    from safetensors import safe_open

    state: dict = {}
    with safe_open(str(path), framework="pt") as f:
        groups = json.loads(f.metadata()["param_groups"])
        for g in groups:  # JSON has no tuples
            if isinstance(g.get("betas"), list):
                g["betas"] = tuple(g["betas"])
        for key in f.keys():
            pid, name = key.split(".", 1)
            state.setdefault(int(pid), {})[name] = f.get_tensor(key)
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def save_checkpoint(run: Path, model, optimizer, step: int, extra: dict, keep: int = 2) -> Path:
    """Write ``checkpoints/step-N`` under a temporary name, rename it, then refresh the top-level
    ``model.safetensors``; older checkpoints beyond ``keep`` are removed."""
    from train.models import save_model

    final = run / "checkpoints" / f"step-{step:07d}"
    tmp = final.with_name(final.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    save_model(model, tmp, extra)
    save_optimizer(optimizer, tmp / "optimizer.safetensors")
    _write_json_atomic(tmp / "state.json", {"step": step})
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    save_model(model, run, extra)
    for old in sorted((run / "checkpoints").glob("step-*[0-9]"))[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def load_checkpoint(ckpt: Path, model, optimizer) -> int:
    from safetensors.torch import load_file

    try:
        model.load_state_dict(load_file(str(ckpt / "model.safetensors")))
        load_optimizer(optimizer, ckpt / "optimizer.safetensors")
        return int(json.loads((ckpt / "state.json").read_text())["step"])
    except Exception as e:
        raise UserError(f"checkpoint {ckpt} is corrupt ({type(e).__name__}); delete it to resume from the one before, or use a new --out") from None


def prepare_run_dir(run: Path, kind: str, identity: dict, label: str) -> bool:
    """Create the run folder, or check that it holds a run of ``kind`` with the same ``identity``
    (the options that define the run). Returns True when resuming. Never touches other files."""
    if run.exists() and not run.is_dir():
        raise UserError(f"--out {run} is a file; give a folder for the run")
    if run.is_dir() and any(run.iterdir()):
        try:
            old = json.loads((run / "config.json").read_text())
        except (OSError, ValueError):
            raise UserError(f"--out {run} holds other files (no lvs run config.json); choose a new folder") from None
        if old.get("kind") != kind:
            raise UserError(f"--out {run} holds a run of another kind ({old.get('kind')!r}); choose a new folder")
        if old.get("identity") != identity:
            raise UserError(f"--out {run} holds a {label} run with other settings; rerun with the same options to resume, or choose a new --out")
        return True
    run.mkdir(parents=True, exist_ok=True)
    return False


def evaluate(model, data, cfg_model, frames: np.ndarray, device: str, batch: int = 256) -> dict:
    """Accuracy and mean cross-entropy on ``frames`` of ``data`` (eval mode, no grad)."""
    import torch
    import torch.nn.functional as Fn

    from train.data import mirror_average, model_inputs

    model.eval()
    correct, correct_tta, loss_sum = 0, 0, 0.0
    with torch.no_grad():
        for i in range(0, len(frames), batch):
            idx = frames[i : i + batch]
            x = [t.to(device) for t in model_inputs(data, idx, cfg_model)]
            y = torch.from_numpy(data.action[idx]).to(device)
            logits = model(*x)
            loss_sum += float(Fn.cross_entropy(logits, y, reduction="sum"))
            correct += int((logits.argmax(1) == y).sum())
            correct_tta += int((mirror_average(model, x, cfg_model, logits).argmax(1) == y).sum())
    model.train()
    return {"accuracy": correct / len(frames), "loss": loss_sum / len(frames),
            "accuracy_mirror_tta": correct_tta / len(frames)}


def run(cfg: PretrainConfig) -> Path:
    import torch
    import torch.nn.functional as Fn
    from tqdm import tqdm

    from train.data import TrainData, dataset_meta, mirror, model_inputs
    from train.models import ModelConfig, build_model

    meta = dataset_meta(cfg.dataset)
    res = int(meta["resolution"])
    vmeta = dataset_meta(cfg.val) if cfg.val else None
    if vmeta is not None and int(vmeta["resolution"]) != res:
        raise UserError(f"--val {cfg.val} is {vmeta['resolution']}x{vmeta['resolution']} but --dataset is {res}x{res}; use datasets of one resolution")
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {cfg.device}: no CUDA device here; use --device cpu")
    resuming = prepare_run_dir(cfg.out, RUN_KIND, cfg.identity(), "pretrain")
    run_dir = cfg.out
    mcfg = ModelConfig(name=cfg.model, resolution=res, use_valid_mask=cfg.use_valid_mask, smooth=cfg.smooth,
                       coords=cfg.coords, head_hidden=cfg.head_hidden, head_dropout=cfg.head_dropout)
    full_cfg = {"kind": RUN_KIND, "identity": cfg.identity(), "steps": cfg.steps,
                "dataset_split": meta["split"], "val_split": vmeta["split"] if vmeta else None,
                "argv": sys.argv}
    torch.manual_seed(cfg.seed)
    model = build_model(mcfg).to(cfg.device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    step = 0
    if resuming and (ck := _latest_checkpoint(run_dir)) is not None:
        step = load_checkpoint(ck, model, opt)
    _write_json_atomic(run_dir / "config.json", {**full_cfg, "model": json.loads(mcfg.to_json())})

    data = TrainData.load(cfg.dataset, smooth=cfg.smooth)
    val = TrainData.load(cfg.val, smooth=cfg.smooth) if cfg.val else None
    pool = data.indices(cfg.model)
    vframes = None
    if val is not None:
        vpool = val.indices(cfg.model)
        vrng = np.random.default_rng(1234)
        vframes = np.sort(vrng.choice(vpool, size=min(cfg.val_frames, len(vpool)), replace=False))

    from torch.utils.tensorboard import SummaryWriter

    tb = SummaryWriter(str(run_dir / "tb"))
    metrics = open(run_dir / "metrics.jsonl", "a")
    bar = tqdm(total=cfg.steps, initial=step, desc=f"pretrain {cfg.model}", unit="step", file=sys.stderr, dynamic_ncols=True)
    model.train()
    last_good = step
    t_last, n_last = time.perf_counter(), step

    def log(obj):
        metrics.write(json.dumps(obj) + "\n")
        metrics.flush()
        for k, v in obj.items():
            if k != "step" and isinstance(v, (int, float)):
                tb.add_scalar(k, v, obj["step"])

    try:
        while step < cfg.steps:
            rng = np.random.default_rng([cfg.seed, step])  # batch of step s is fixed: resume-exact
            idx = rng.choice(pool, size=min(cfg.batch_size, len(pool)), replace=len(pool) < cfg.batch_size)
            x = model_inputs(data, idx, mcfg)
            y = torch.from_numpy(data.action[idx])
            if cfg.augment:
                x, y = mirror(x, y, rng.random(len(idx)) < 0.5, mcfg)
            x, y = [t.to(cfg.device) for t in x], y.to(cfg.device)
            logits = model(*x)
            loss = Fn.cross_entropy(logits, y)
            if not math.isfinite(loss.item()):
                raise Diverged(f"loss became {loss.item()} at step {step + 1}; kept the checkpoint of step {last_good} in {run_dir}")
            for group in opt.param_groups:
                group["lr"] = cfg.lr_at(step)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            bar.update(1)
            if step % 10 == 0 or step == cfg.steps:
                now = time.perf_counter()
                sps = (step - n_last) * cfg.batch_size / max(now - t_last, 1e-9)
                t_last, n_last = now, step
                acc = float((logits.argmax(1) == y).float().mean())
                log({"step": step, "loss": loss.item(), "train_batch_accuracy": acc, "samples_per_s": sps, "lr": cfg.lr_at(step - 1)})
                bar.set_postfix(loss=f"{loss.item():.3f}", acc=f"{acc:.2f}")
            if vframes is not None and (step % cfg.eval_every == 0 or step == cfg.steps):
                ev = evaluate(model, val, mcfg, vframes, cfg.device)
                log({"step": step, "val_accuracy": ev["accuracy"], "val_loss": ev["loss"],
                     "val_accuracy_mirror_tta": ev["accuracy_mirror_tta"]})
                bar.set_postfix(loss=f"{loss.item():.3f}", val_acc=f"{ev['accuracy']:.3f}")
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                save_checkpoint(run_dir, model, opt, step, {k: v for k, v in full_cfg.items()})
                last_good = step
    finally:
        bar.close()
        metrics.close()
        tb.close()
    return run_dir
