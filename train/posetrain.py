"""``lvs pretrain --model pose``: the pose regressor (``train.pose``) on a correspondence estimator's
maps, trained on exact simulator labels, then on the states it drives into (DAgger), top to bottom.

1. Round 0: ``pairs`` first frames of fresh train-split start/goal pairs (``train.posedata``),
   ``steps`` AdamW steps of the smooth-L1 loss (beta 0.1) on sin / cos of alpha and psi and on
   log rho, batches of 128 with left-right mirror augmentation, a one-cycle learning rate.
   With ``init``, round 0 is that run's regressor instead.
2. DAgger rounds 1..``rounds``: drive the last round's controller (bare, or with the ``servo``
   options of the servo it will be deployed in) on ``dagger_episodes`` fresh train-split episodes, label every state it visited, and train ``round_steps`` more steps from the
   last weights on all the data so far (peak ``round_lr``). The closed-loop error is far larger than
   the first-frame error, which is why this helps: in the probe of session 26 that this module grew
   from, on ``val200-128``, one round took the servo to 64.0%, two to 66.0%, three to 65.0%
   (README; ``rounds`` 2 was chosen there).

Monitor: every ``eval_every`` steps, the bearing and heading error on ``val_pairs`` first frames of
the val split (median, share above 30 deg); nothing is chosen on it, each round keeps its last
weights. The closed-loop choice (how many rounds, which seed) is ``lvs eval`` on a val dataset of
``RUN/rounds/rK``. Run folder: ``config.json``, ``model.safetensors`` (the last finished round),
``rounds/rK/`` (each round's regressor, an ``lvs eval --method``; the top level is written only
when the last round is finished), ``dagger/dK.npz``,
``metrics.jsonl``, ``tb/``, and ``checkpoints/rK-NNNNNNN/``: rerun the command to resume, or with
a larger ``--rounds`` to extend the run.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from lvs.errors import Diverged, UserError
from lvs.proc import share_cores
from train.pose import POSE_KIND, PoseConfig


@dataclass
class PoseTrainConfig:
    corr: Path
    """The correspondence estimator run (`lvs pretrain --model corr`) whose maps the regressor reads."""
    out: Path = Path("runs/pose")
    """Run folder (rerun the same command to resume; with a larger --rounds to extend)."""
    model: PoseConfig = field(default_factory=PoseConfig)
    """The regressor (its resolution and estimator are set from --corr)."""
    pairs: int = 12000
    """Round 0: first frames of fresh train-split pairs (cached, shared by every seed)."""
    pairs_seed: int = 0
    """Seed of the round-0 and monitor pairs (the sampler's; --seed is the training's)."""
    val_pairs: int = 1000
    """First frames of val-split pairs on which the bearing error is monitored (nothing is chosen on them)."""
    steps: int = 3000
    """Round 0's optimizer steps."""
    rounds: int = 2
    """DAgger rounds after round 0 (2 chosen on val200-128 in closed loop; a rerun with more extends the run)."""
    round_steps: int = 1200
    """Optimizer steps of each DAgger round."""
    dagger_episodes: int = 250
    """Fresh train-split episodes driven in each DAgger round."""
    batch_size: int = 128
    """Pooled maps per step."""
    lr: float = 2e-3
    """Round 0's peak learning rate (one-cycle: 30% warm-up from lr/25, cosine decay)."""
    round_lr: float = 1e-3
    """The DAgger rounds' peak learning rate."""
    device: str = "cpu"
    """cpu or cuda."""
    seed: int = 0
    """Seed of initialisation, batches, augmentation and the DAgger rounds' episodes."""
    eval_every: int = 250
    """Steps between monitor passes on the val pairs."""
    checkpoint_every: int = 250
    """Steps between checkpoints."""
    init: Path | None = None
    """A pose run (on the same estimator) whose weights are round 0 instead of training it; the DAgger rounds follow from them."""
    servo: str = ""
    """The options each DAgger round drives the last round's regressor with, as an `lvs eval --method RUN@...` suffix (e.g. @mirror@keep0.2@safe:models/clearance-128@clear0.4), so that it learns the states of the servo it will be deployed in. Empty: the bare regressor."""

    def __post_init__(self):
        from train.checks import check_device, positive

        self.corr, self.out = Path(self.corr), Path(self.out)
        positive(self, "pairs", "steps", "round_steps", "dagger_episodes", "batch_size", "lr", "round_lr", "eval_every",
                 "checkpoint_every")
        if self.rounds < 0 or self.val_pairs < 0:
            raise UserError(f"--rounds and --val-pairs must be 0 or more, got {self.rounds} and {self.val_pairs}")
        check_device(self.device)
        from lvs.corrnet import read_config

        res = int(read_config(self.corr, "--corr")["model"]["resolution"])
        self.model = PoseConfig.from_dict({**asdict(self.model), "resolution": res, "corr": str(self.corr)})
        if self.servo and not self.servo.startswith("@"):
            raise UserError(f"--dagger-servo is a method's options, starting with @ (e.g. @mirror@keep0.2), not {self.servo!r}")
        for flag, path in (("--out", self.out), ("--init", self.init)):
            if self.servo and path is not None and ("@" in str(path) or "+" in str(path)):
                raise UserError(f"{flag} {path} holds @ or +, which --dagger-servo's method string would read as options or an "
                                "ensemble; give a folder name without them")
        if self.init is not None:
            self.init = Path(self.init)
            self.model = PoseConfig.from_dict({**init_model(self.init, self.corr), "resolution": res, "corr": str(self.corr)})

    def identity(self) -> dict:
        from train.posedata import estimator_key

        d = {k: (str(v.resolve()) if isinstance(v, Path) else v) for k, v in asdict(self).items()}
        d["model"]["corr"] = d["corr"]
        if d["model"].get("inputs") == "map":
            d["model"].pop("inputs")  # the default: a run made before the option existed is the same run
        d["estimator"] = estimator_key(self.corr)  # the estimator's weights: retrained in place, it is another run
        for k in ("out", "rounds", "device", "eval_every", "checkpoint_every"):
            d.pop(k)
        for k in ("init", "servo"):  # the defaults: a run made before the options existed is the same run
            if not d[k]:
                d.pop(k)
        import hashlib
        import re

        digest = lambda f: hashlib.sha1(f.read_bytes()).hexdigest()[:16] if f.exists() else None  # noqa: E731
        if self.init is not None:
            d["init_weights"] = digest(self.init / "model.safetensors")
        if m := re.search(r"@safe:([^@]+)", self.servo):  # the DAgger rounds' clearance check: retrained in place, another run
            d["servo_safe_weights"] = digest(Path(m.group(1)) / "model.safetensors")
        return d


def init_model(init: Path, corr: Path) -> dict:
    """The model config of ``--init``'s regressor, which must read ``corr``'s maps (the same weights)."""
    from train.pose import estimator_of, load_pose
    from train.posedata import estimator_key
    from train.rundir import read_run_config

    read_run_config(init, "--init")
    net = load_pose(init)
    own = estimator_of(init, net)
    if not own.exists() or estimator_key(own) != estimator_key(corr):
        raise UserError(f"--init {init} reads the maps of {own}, not of --corr {corr}; give the estimator it was trained on")
    return asdict(net.cfg)


def one_cycle(step: int, total: int, peak: float) -> float:
    """The one-cycle learning rate of ``step`` (0-based) of ``total``: a cosine warm-up from
    ``peak / 25`` over the first 30%, then a cosine decay to ``peak / 25e4``."""
    lo, up = peak / 25, max(1, int(0.3 * total))
    if step < up:
        return lo + (peak - lo) * 0.5 * (1 - math.cos(math.pi * step / up))
    frac = min(1.0, (step - up) / max(1, total - up))
    end = lo / 1e4
    return end + (peak - end) * 0.5 * (1 + math.cos(math.pi * frac))


def monitor(net, x, poses: np.ndarray) -> dict:
    """Bearing and heading errors of ``net`` on pooled maps ``x`` with true ``(alpha, psi, rho)``."""
    import torch

    from train.pose import angles

    net.eval()
    with torch.no_grad():
        a, p = angles(torch.cat([net(x[i : i + 512]) for i in range(0, len(x), 512)]))
    net.train()
    ea = np.degrees(np.abs(np.angle(np.exp(1j * (a - poses[:, 0])))))
    ep = np.degrees(np.abs(np.angle(np.exp(1j * (p - poses[:, 1])))))
    return {"val_alpha_median_deg": float(np.median(ea)), "val_alpha_over30": float(np.mean(ea > 30)),
            "val_psi_median_deg": float(np.median(ep)), "val_alpha_slope": float(np.polyfit(poses[:, 0], a, 1)[0])}


def _load(paths: list[Path]):
    import torch

    from train.pose import targets

    data = [np.load(p) for p in paths]
    return (torch.cat([torch.from_numpy(d["x"].astype(np.float32)) for d in data]),
            torch.cat([targets(d["pose"]) for d in data]))


def train_round(cfg: PoseTrainConfig, k: int, net, data: list[Path], val, log, offset: int, full_cfg: dict) -> None:
    """Round ``k``: ``steps`` (round 0) or ``round_steps`` steps on ``data``, resumable."""
    import torch
    import torch.nn.functional as Fn
    from tqdm import tqdm

    from train.pose import INPUTS, mirrored, recoloured
    from train.rundir import Checkpoints

    steps, peak = (cfg.steps, cfg.lr) if k == 0 else (cfg.round_steps, cfg.round_lr)
    X, Y = _load(data)
    opt = torch.optim.AdamW(net.parameters(), lr=peak, weight_decay=1e-2)
    checkpoints = Checkpoints(cfg.out, f"r{k}", top_level=False)  # the top level is the last finished round
    ck = checkpoints.latest()
    step = int(checkpoints.load(ck, opt, {"model": net})["step"]) if ck is not None else 0
    bar = tqdm(total=steps, initial=step, desc=f"pose round {k}", unit="step", file=sys.stderr, dynamic_ncols=True)
    net.train()
    try:
        while step < steps:
            rng = np.random.default_rng([cfg.seed, k, step])  # the batch of step s is fixed: resume-exact
            torch.manual_seed(int(rng.integers(2**62)))  # and so are its dropout masks
            i = torch.from_numpy(rng.integers(0, len(X), cfg.batch_size))
            x, y = X[i].to(cfg.device), Y[i].to(cfg.device)
            flip = torch.from_numpy(rng.random(len(i)) < 0.5).to(cfg.device)
            xm, ym = mirrored(x, y)
            x, y = torch.where(flip[:, None, None, None], xm, x), torch.where(flip[:, None], ym, y)
            if x.shape[1] == INPUTS["rgb"]:
                x = recoloured(x, np.argsort(rng.random((len(i), 3)), 1))
            loss = Fn.smooth_l1_loss(net(x), y, beta=0.1)
            if not math.isfinite(loss.item()):
                raise Diverged(f"loss became {loss.item()} at round {k} step {step + 1}; the last checkpoint in {cfg.out} is kept")
            for g in opt.param_groups:
                g["lr"] = one_cycle(step, steps, peak)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            bar.update(1)
            if step % 10 == 0 or step == steps:
                log({"step": offset + step, "round": k, "loss": loss.item(), "lr": one_cycle(step - 1, steps, peak)})
                bar.set_postfix(loss=f"{loss.item():.4f}")
                share_cores()
            if val is not None and (step % cfg.eval_every == 0 or step == steps):
                row = monitor(net, val[0].to(cfg.device), val[1])
                log({"step": offset + step, "round": k, **row})
                bar.set_postfix(loss=f"{loss.item():.4f}", val_alpha=f"{row['val_alpha_median_deg']:.1f}deg")
            if step % cfg.checkpoint_every == 0 or step == steps:
                checkpoints.save(step, net, opt, {"step": step}, full_cfg)
    finally:
        bar.close()


def run(cfg: PoseTrainConfig, rollout=None) -> Path:
    """Train (or resume) the run of ``cfg``. ``rollout(regressor_run) -> controller`` is what each
    DAgger round drives (the CLI builds ``cfg.servo``'s with ``eval.methods``); by default the bare
    regressor."""
    import torch

    from train.pose import build, is_pose_run, load_pose, save_pose
    from train.poseservo import PoseController
    from train.posedata import first_frames, visited_states
    from train.rundir import Checkpoints, MetricsLog, prepare_run_dir, read_metrics, write_json_atomic

    resuming = prepare_run_dir(cfg.out, POSE_KIND, cfg.identity(), "pose")
    run_dir = cfg.out
    full_cfg = {"kind": POSE_KIND, "identity": cfg.identity(), "rounds": cfg.rounds, "dataset_split": "train",
                "val_split": "val" if cfg.val_pairs else None, "argv": sys.argv}
    finished = {k: v for k, v in json.loads((run_dir / "config.json").read_text()).items() if k == "round"} if resuming else {}
    write_json_atomic(run_dir / "config.json", {**full_cfg, "model": cfg.model.to_dict(), **finished})  # round: of the top-level weights
    res = cfg.model.resolution
    data = [first_frames("train", cfg.pairs, cfg.pairs_seed, cfg.corr, res, "pose pairs (train, round 0)", inputs=cfg.model.inputs)]
    val = None
    if cfg.val_pairs:
        v = np.load(first_frames("val", cfg.val_pairs, cfg.pairs_seed + 1, cfg.corr, res, "pose pairs (val, monitor)", inputs=cfg.model.inputs))
        val = (torch.from_numpy(v["x"].astype(np.float32)), v["pose"])

    def offset(k: int) -> int:  # the global step at the start of round k
        return 0 if k == 0 else cfg.steps + (k - 1) * cfg.round_steps

    done = [k for k in range(cfg.rounds + 1) if is_pose_run(run_dir / "rounds" / f"r{k}")]
    first = next((k for k in range(cfg.rounds + 1) if k not in done), None)  # the first unfinished round
    ck = Checkpoints(run_dir, f"r{first}").latest() if first is not None else None
    # metrics rows after the point it resumes from are dropped (none when every round asked for is done: a
    # smaller --rounds keeps the rows of the later rounds on disk)
    at = (offset(first) + (int(ck.name.rsplit("-", 1)[1]) if ck is not None else 0)) if first is not None else 2**62
    log = MetricsLog(run_dir, "step", at if resuming else None)
    torch.manual_seed(cfg.seed)
    net = build(cfg.model).to(cfg.device)
    try:
        for k in range(cfg.rounds + 1):
            if k > 0:
                dk = run_dir / "dagger" / f"d{k}.npz"
                if not dk.exists():
                    dk.parent.mkdir(exist_ok=True)
                    last = run_dir / "rounds" / f"r{k - 1}"
                    ctrl = rollout(last) if rollout is not None else PoseController(load_pose(last))
                    stats = visited_states(ctrl, "train", cfg.dagger_episodes, [cfg.seed, k], dk, desc=f"dagger round {k}")
                    log({"step": offset(k), "round": k, **{f"dagger_{n}": v for n, v in stats.items()}})
                data.append(dk)
            if k in done:
                continue
            if k == 0 and cfg.init is not None:  # round 0 is --init's regressor
                net.load_state_dict(load_pose(cfg.init, cfg.device).state_dict())
                save_pose(net, run_dir / "rounds" / "r0", {**full_cfg, "round": 0})
                continue
            if k > 0:
                net.load_state_dict(load_pose(run_dir / "rounds" / f"r{k - 1}", cfg.device).state_dict())
            train_round(cfg, k, net, data, val, log, offset(k), full_cfg)
            save_pose(net, run_dir / "rounds" / f"r{k}", {**full_cfg, "round": k})
        save_pose(load_pose(run_dir / "rounds" / f"r{cfg.rounds}"), run_dir, {**full_cfg, "round": cfg.rounds})
    finally:
        log.close()
    rows = [r for r in read_metrics(run_dir) if "val_alpha_median_deg" in r]
    if rows:
        print(f"val pairs (monitor): bearing median {rows[-1]['val_alpha_median_deg']:.1f} deg, "
              f"{rows[-1]['val_alpha_over30']:.0%} above 30 deg", file=sys.stderr)
    return run_dir
