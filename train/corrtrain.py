"""``lvs pretrain --model corr``: train the dense correspondence estimator (``lvs.corrnet``) on the
exact GT maps of a train-split dataset, top to bottom.

Loss, on every pixel the GT marks co-visible: the end-point error of the fine offsets (upsampled to
H x W) plus half that of the coarse global match, plus ``valid_weight`` x the binary cross-entropy
of the co-visibility logit against the GT valid mask on every pixel. Augmentation: left-right
mirror of both images (the map flipped, ``du`` negated), a random colour-channel permutation of the
pair (our test textures are unseen) and an independent contrast / brightness change per image.

Validation every ``eval_every`` steps on a fixed subset of a val-split dataset's pairs: end-point
error, validity IoU and the 16 x 16 pooled error (``lvs.correspondence.finish_errors``); ``best/``
keeps the weights with the lowest pooled error on val. Same run-folder conventions as the other
models: ``config.json``, ``model.safetensors``, ``metrics.jsonl``, ``tb/``, resumable checkpoints.
"""

from __future__ import annotations

import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from lvs.corrnet import CORR_KIND, CorrConfig
from lvs.errors import Diverged, UserError
from lvs.proc import share_cores


@dataclass
class CorrTrainConfig:
    dataset: Path
    """Training dataset (an `lvs datagen --split train` output): its GT maps are the labels."""
    out: Path = Path("runs/corr")
    """Run folder (rerun the same command to resume after an interruption)."""
    model: CorrConfig = field(default_factory=CorrConfig)
    """The estimator (its resolution is the dataset's)."""
    steps: int = 4000
    """Optimizer steps (a rerun with more steps extends the run)."""
    batch_size: int = 16
    """Image pairs per step."""
    lr: float = 4e-4
    """AdamW peak learning rate (linear warm-up over 100 steps, then cosine decay to 0)."""
    valid_weight: float = 5.0
    """Weight of the co-visibility cross-entropy beside the end-point error (px)."""
    match_weight: float = 0.0
    """Weight of the cross-entropy of the global match at 1/8 against the GT goal cell of each
    current cell (or the dustbin where it has no co-visible match), as LoFTR supervises its coarse
    level: a direct signal for the match beside the end-point error of its expectation (0, off,
    by default until it wins on val)."""
    val: Path | None = None
    """A val-split dataset for validation (a test split is refused)."""
    val_pairs: int = 256
    """Validation pairs (a fixed random subset of --val)."""
    device: str = "cpu"
    """cpu or cuda."""
    seed: int = 0
    """Seed of initialisation, batches and augmentation."""
    eval_every: int = 250
    """Steps between validation passes."""
    checkpoint_every: int = 250
    """Steps between checkpoints."""
    augment: bool = True
    """Mirror and colour augmentation."""
    extra: list[Path] = field(default_factory=list)
    """More train-split datasets whose frames join --dataset's, e.g. those of `lvs datagen --driver`
    (the states a servo driven by an estimate visits, which the oracle's rollouts never reach)."""
    init: Path | None = None
    """An estimator run whose weights start this one (its model settings are used)."""
    grow: int = 0
    """Transformer layers appended to --init's: a larger estimator that starts as --init's exact
    function (each new layer's output projections start at zero, so it begins as the identity) and
    learns its extra context from there, instead of from scratch (needs --init; 0, none, by default)."""
    reverse: float = 0.0
    """Share of the training pairs read backwards: the goal view as the current one and the frame as
    the goal, with the exact map of that pair from the dataset's depth (train/reverse.py). The
    oracle's frames nearly always have the goal ahead, so the maps they teach expand; a servo that
    has passed its goal sees contracting ones. With --reverse > 0, validation also reads the val
    pairs backwards and best/ keeps the lowest mean of the two pooled errors."""

    def __post_init__(self):
        from lvs.dataset import check_view_goals, dataset_meta
        from train.checks import check_device, extra_datasets, not_test, positive

        self.dataset, self.out = Path(self.dataset), Path(self.out)
        self.val = Path(self.val) if self.val else None
        positive(self, "steps", "batch_size", "val_pairs", "eval_every", "checkpoint_every")
        if not (self.lr > 0 and self.valid_weight >= 0 and self.match_weight >= 0 and 0 <= self.reverse <= 1):
            raise UserError("need --lr > 0, --valid-weight >= 0, --match-weight >= 0 and 0 <= --reverse <= 1")
        check_device(self.device)
        meta = dataset_meta(self.dataset)
        res = int(meta["resolution"])
        if meta["split"] != "train":
            raise UserError(f"--dataset {self.dataset} is a {meta['split']}-split dataset; train the estimator on a train split "
                            "(`lvs datagen --split train`) so that val and test scenes stay unseen")
        check_view_goals(self.dataset, meta, "--dataset", "the correspondence estimator")
        checked = extra_datasets(self.extra, res)
        for p, m in checked:
            check_view_goals(p, m, "--extra-dataset", "the correspondence estimator")
        self.extra = [p for p, _ in checked]
        if self.init is not None:
            from lvs.corrnet import read_config

            self.init = Path(self.init)
            self.model = CorrConfig.from_dict(read_config(self.init, "--init")["model"])
        if self.grow < 0 or (self.grow and self.init is None):
            raise UserError(f"--grow {self.grow} appends transformer layers to an --init estimator; give --init CORR_RUN and --grow >= 1")
        self.model.layers += self.grow
        if self.val is not None:
            vmeta = dataset_meta(self.val)
            check_view_goals(self.val, vmeta, "--val", "the correspondence estimator")
            if int(vmeta["resolution"]) != res:
                raise UserError(f"--val {self.val} is {vmeta['resolution']}x{vmeta['resolution']} but --dataset is {res}x{res}; "
                                "use datasets of one resolution")
            not_test("--val", self.val, vmeta["split"])
        self.model = CorrConfig.from_dict({**asdict(self.model), "resolution": res})

    def identity(self) -> dict:
        d = {k: (str(v.resolve()) if isinstance(v, Path) else v) for k, v in asdict(self).items()}
        d["extra"] = [str(p.resolve()) for p in self.extra]
        for k in ("extra", "init", "grow", "match_weight", "reverse"):  # runs from before these options keep their identity
            if not d[k]:
                d.pop(k)
        if not d["model"]["dustbin"]:
            d["model"].pop("dustbin")
        for k in ("steps", "out", "device", "eval_every", "checkpoint_every"):
            d.pop(k)
        return d


def lr_at(cfg: CorrTrainConfig, step: int) -> float:
    warm = min(1.0, (step + 1) / 100)
    return cfg.lr * warm * 0.5 * (1.0 + math.cos(math.pi * min(step, cfg.steps) / cfg.steps))


def load_init(net, init: Path, grow: int = 0, device: str = "cpu") -> None:
    """``net`` starts from the weights of the estimator run ``init``; with ``grow`` its last ``grow``
    transformer layers are new, and their output projections are zeroed, so each is the identity
    (a residual block adding zero) and ``net`` computes exactly what ``init`` does."""
    import torch
    from safetensors.torch import load_file

    base = len(net.layers) - grow
    try:
        state = load_file(str(init / "model.safetensors"), device=device)
    except Exception as e:
        raise UserError(f"--init {init}: model.safetensors is missing or corrupt ({type(e).__name__})") from None
    misfit = UserError(f"--init {init}: model.safetensors does not fit its config.json's estimator; retrain it")
    try:
        missing, unexpected = net.load_state_dict(state, strict=False)
    except RuntimeError:  # a tensor of another shape
        raise misfit from None
    new = {f"layers.{i}." for i in range(base, len(net.layers))}
    if unexpected or any(not any(k.startswith(p) for p in new) for k in missing):
        raise misfit
    with torch.no_grad():
        for layer in list(net.layers)[base:]:
            for out in (layer.self_attn.out_proj, layer.cross_attn.out_proj, layer.ff[-1]):
                out.weight.zero_()
                out.bias.zero_()


# --------------------------------------------------------------------------- batches


def batch(data, idx: np.ndarray, rng: np.random.Generator | None, device: str, flips: bool = False,
          swap: np.ndarray | None = None, rev: np.ndarray | None = None):
    """Current images, goal images (B, 3, R, R) float and GT maps (B, 3, R, R) for frames ``idx``;
    augmented when ``rng`` is given. ``flips``: also return which pairs were mirrored (bool array).
    ``swap`` (bool per pair, with ``rev``, the frames' reverse maps): those pairs read backwards."""
    import torch

    flip = np.zeros(len(idx), bool)
    cur_np, goal_np, gt_np = data.rgb[idx], data.goal_rgb[data.goal_of[idx]], data.corr[idx].astype(np.float32)
    if swap is not None and swap.any():
        cur_np, goal_np = np.where(swap[:, None, None, None], goal_np, cur_np), np.where(swap[:, None, None, None], cur_np, goal_np)
        gt_np = np.where(swap[:, None, None, None], rev[idx].astype(np.float32), gt_np)
    cur = torch.from_numpy(np.ascontiguousarray(cur_np)).permute(0, 3, 1, 2).float().div_(255.0).sub_(0.5)
    goal = torch.from_numpy(np.ascontiguousarray(goal_np)).permute(0, 3, 1, 2).float().div_(255.0).sub_(0.5)
    gt = torch.from_numpy(gt_np).permute(0, 3, 1, 2)
    if rng is not None:
        n = len(idx)
        flip = rng.random(n) < 0.5
        f = torch.from_numpy(flip)[:, None, None, None]
        gt_m = gt.flip(3)
        gt_m[:, 0] = -gt_m[:, 0]
        cur, goal, gt = (torch.where(f, cur.flip(3), cur), torch.where(f, goal.flip(3), goal), torch.where(f, gt_m, gt))
        perm = torch.from_numpy(np.stack([rng.permutation(3) for _ in range(n)]))[:, :, None, None].expand(-1, -1, *cur.shape[2:])
        cur, goal = cur.gather(1, perm), goal.gather(1, perm)
        for img in (cur, goal):
            c = torch.from_numpy(rng.uniform(0.7, 1.3, n).astype(np.float32))[:, None, None, None]
            b = torch.from_numpy(rng.uniform(-0.1, 0.1, n).astype(np.float32))[:, None, None, None]
            img.mul_(c).add_(b).clamp_(-0.5, 0.5)
    out = cur.to(device), goal.to(device), gt.to(device)
    return (*out, flip) if flips else out


def match_targets(gt, cells: int):
    """The GT goal cell (row-major index over ``cells`` x ``cells``) of every current cell at 1/8
    of a (B, 3, R, R) GT map, and whether it has one: at least half its pixels co-visible, and the
    mean goal position of those pixels inside the goal image. Cells without one get index
    ``cells**2`` (the dustbin)."""
    import torch
    import torch.nn.functional as Fn

    r = gt.shape[-1]
    s = r // cells
    frac = Fn.avg_pool2d(gt[:, 2:3], s)  # (B, 1, c, c)
    mean = Fn.avg_pool2d(gt[:, :2] * gt[:, 2:3], s) / frac.clamp_min(1e-6)
    centre = (torch.arange(cells, device=gt.device, dtype=gt.dtype) + 0.5) * s - 0.5
    gx = torch.floor((centre[None, None, :] + mean[:, 0] + 0.5) / s).long()
    gy = torch.floor((centre[None, :, None] + mean[:, 1] + 0.5) / s).long()
    has = (frac[:, 0] >= 0.5) & (gx >= 0) & (gx < cells) & (gy >= 0) & (gy < cells)
    idx = torch.where(has, gy.clamp(0, cells - 1) * cells + gx.clamp(0, cells - 1), torch.full_like(gx, cells * cells))
    return idx.flatten(1), has.flatten(1)


def loss_terms(out: dict, gt, valid_weight: float, match_weight: float = 0.0) -> dict:
    import torch
    import torch.nn.functional as Fn

    r = gt.shape[-1]
    valid = gt[:, 2:3]
    n = valid.sum().clamp_min(1.0)

    def epe(flow):
        up = Fn.interpolate(flow, size=(r, r), mode="bilinear", align_corners=False)
        return (torch.sqrt(((up - gt[:, :2]) ** 2).sum(1, keepdim=True) + 1e-6) * valid).sum() / n

    logit = Fn.interpolate(out["valid_logit"], size=(r, r), mode="bilinear", align_corners=False)
    fine, coarse = epe(out["flow"]), epe(out["coarse"])
    bce = Fn.binary_cross_entropy_with_logits(logit, valid)
    terms = {"loss": fine + 0.5 * coarse + valid_weight * bce, "epe": fine, "epe_coarse": coarse, "bce": bce}
    if match_weight > 0:
        logp = out["match_logp"]
        idx, has = match_targets(gt, out["coarse"].shape[-1])
        if logp.shape[-1] > idx.shape[1]:  # a dustbin: every cell has a target
            nll = -logp.gather(2, idx[..., None])[..., 0].mean()
        else:  # no dustbin: only cells with a match
            nll = -(logp.gather(2, idx.clamp_max(logp.shape[-1] - 1)[..., None])[..., 0] * has).sum() / has.sum().clamp_min(1)
        terms["loss"] = terms["loss"] + match_weight * nll
        terms["match_nll"] = nll
    return terms


def evaluate(net, data, frames: np.ndarray, device: str, batch_size: int = 32, rev: np.ndarray | None = None) -> dict:
    """Quality of the estimator's maps on ``frames`` of ``data`` (eval mode, no grad); with ``rev``
    (the frames' reverse maps), on the same pairs read backwards."""
    import torch

    from lvs.corrnet import to_map
    from lvs.correspondence import estimate_errors, finish_errors

    net.eval()
    acc = []
    with torch.no_grad():
        for i in range(0, len(frames), batch_size):
            idx = frames[i : i + batch_size]
            swap = None if rev is None else np.ones(len(idx), bool)
            cur, goal, gt = batch(data, idx, None, device, swap=swap, rev=rev)
            acc.append(estimate_errors(to_map(net(cur, goal), data.resolution), gt.permute(0, 2, 3, 1).cpu().numpy()))
    net.train()
    return finish_errors(acc)


# --------------------------------------------------------------------------- the loop


def run(cfg: CorrTrainConfig) -> Path:
    import torch
    from tqdm import tqdm

    from lvs.corrnet import build
    from lvs.dataset import dataset_meta
    from train.data import TrainData
    from train.models import save_model
    from train.rundir import Checkpoints, MetricsLog, prepare_run_dir, write_json_atomic

    resuming = prepare_run_dir(cfg.out, CORR_KIND, cfg.identity(), "correspondence")
    run_dir = cfg.out
    full_cfg = {"kind": CORR_KIND, "identity": cfg.identity(), "steps": cfg.steps, "dataset_split": "train",
                "val_split": dataset_meta(cfg.val)["split"] if cfg.val else None, "argv": sys.argv}
    torch.manual_seed(cfg.seed)
    net = build(cfg.model).to(cfg.device)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=1e-4)
    if cfg.init is not None:
        load_init(net, cfg.init, cfg.grow, cfg.device)
    checkpoints = Checkpoints(run_dir, "step")
    ck = checkpoints.latest() if resuming else None
    state = checkpoints.load(ck, opt, {"model": net}) if ck is not None else {"step": 0, "best": None}
    step, best = int(state["step"]), state.get("best")
    write_json_atomic(run_dir / "config.json", {**full_cfg, "model": cfg.model.to_dict()})

    data = TrainData.load_union([cfg.dataset, *cfg.extra])
    val = TrainData.load(cfg.val) if cfg.val else None
    rev = vrev = None
    if cfg.reverse > 0:
        from train.reverse import load_reverse

        rev = load_reverse([cfg.dataset, *cfg.extra])
        vrev = load_reverse([cfg.val]) if cfg.val else None
    vframes = None
    if val is not None:
        vframes = np.sort(np.random.default_rng(1234).choice(len(val), size=min(cfg.val_pairs, len(val)), replace=False))
    log = MetricsLog(run_dir, "step", step if ck is not None else None)
    bar = tqdm(total=cfg.steps, initial=step, desc="pretrain corr", unit="step", file=sys.stderr, dynamic_ncols=True)
    net.train()
    try:
        while step < cfg.steps:
            rng = np.random.default_rng([cfg.seed, step])  # the batch of step s is fixed: resume-exact
            idx = rng.choice(len(data), size=cfg.batch_size, replace=False)
            swap = rng.random(len(idx)) < cfg.reverse if rev is not None else None  # drawn only with --reverse: older runs keep their batches
            cur, goal, gt = batch(data, idx, rng if cfg.augment else None, cfg.device, swap=swap, rev=rev)
            terms = loss_terms(net(cur, goal), gt, cfg.valid_weight, cfg.match_weight)
            loss = terms["loss"]
            if not math.isfinite(loss.item()):
                raise Diverged(f"loss became {loss.item()} at step {step + 1}; the last checkpoint in {run_dir} is kept")
            for group in opt.param_groups:
                group["lr"] = lr_at(cfg, step)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            step += 1
            bar.update(1)
            if step % 10 == 0 or step == cfg.steps:
                row = {k: float(v.detach()) for k, v in terms.items()}
                log({"step": step, **row, "lr": lr_at(cfg, step - 1)})
                bar.set_postfix(epe=f"{row['epe']:.2f}", bce=f"{row['bce']:.3f}")
                share_cores()  # under lvs reproduce: follow the steps running beside this one
            if vframes is not None and (step % cfg.eval_every == 0 or step == cfg.steps):
                ev = evaluate(net, val, vframes, cfg.device)
                row = {f"val_{k}": v for k, v in ev.items() if k != "pairs"}
                score, rule = ev["pooled16_epe_px"], "val pooled16_epe_px"
                if vrev is not None:  # the same val pairs read backwards; best/ on the mean of both ways
                    er = evaluate(net, val, vframes, cfg.device, rev=vrev)
                    row.update({f"val_rev_{k}": v for k, v in er.items() if k != "pairs"})
                    score, rule = (ev["pooled16_epe_px"] + er["pooled16_epe_px"]) / 2, "mean of val pooled16_epe_px both ways"
                log({"step": step, **row})
                bar.set_postfix(val_epe=f"{ev['epe_px']:.2f}", val_pooled=f"{ev['pooled16_epe_px']:.2f}", val_iou=f"{ev['valid_iou']:.2f}")
                if best is None or score < best["pooled16_epe_px"]:
                    best = {"step": step, "pooled16_epe_px": score}
                    save_model(net, run_dir / "best", {**full_cfg, "chosen_on": rule, "step": step})
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                checkpoints.save(step, net, opt, {"step": step, "best": best}, full_cfg)
    finally:
        bar.close()
        log.close()
    return run_dir
