"""``lvs finetune``: online DQN on ``lvs/ServoNav-v0`` over the train scenes, from a pretrained
perception module (``--init RUN``) or from scratch (``--model lvs``).

The parts (after the paper, the authors' code, SB3 and CleanRL):

- a preallocated ring replay buffer that stores each frame once (the next observation of a
  transition is the following slot), with timeouts kept non-terminal;
- a target network, hard-copied every ``target_update`` episodes (the authors: every 10 goal
  images) or Polyak-averaged with ``tau``; BatchNorm running statistics are copied with the weights;
- epsilon-greedy with the authors' schedule ``eps_end + (eps_start - eps_end) exp(-t / eps_decay)``;
- Huber loss, gradients clamped to +-``grad_clip`` (the authors), optional double DQN (on by default);
- RMSprop lr 1e-5, batch 128, gamma 0.97, buffer 50k, one update per environment step;
- when starting from a pretrained run, the action head is *calibrated* before the first update: a
  fixed affine map ``Q = s * logits + c`` (argmax-preserving, ``s`` and ``c`` fitted to the buffer's
  Monte-Carlo returns and kept in ``config.json``) puts the pretrained logits on the scale of the
  returns, so the DQN starts from the pretrained policy instead of unlearning logits;
- the environment steps in a worker process while the learner updates (both cores busy), and the
  encoder runs in bfloat16 autocast with channels-last tensors (the head and the loss stay float32).

Run directory (CONTRACTS §4): ``config.json``, ``model.safetensors`` (last), ``best/`` (best test
success), ``metrics.jsonl``, ``tb/``, ``checkpoints/update-N/`` and ``learning_curve.png``. The
replay buffer is not checkpointed (it is 5 GB at the default size): a resumed run refills it with
``learning_starts`` fresh transitions, then continues its update, episode and epsilon counters.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from lvs.errors import UserError

RUN_KIND = "lvs-finetune"
INIT_KINDS = ("lvs-pretrain", RUN_KIND)


# ---------------------------------------------------------------------------- config
@dataclass
class FinetuneConfig:
    out: Path
    init: Path | None = None
    model: str | None = None
    steps: int = 10000  # gradient updates
    resolution: int | None = None
    reward: str = "dist-minimize"
    distance: str = "polar"
    success_bonus: float = 0.0
    batch_size: int = 128
    lr: float = 1e-5
    gamma: float = 0.97
    buffer_size: int = 50000
    learning_starts: int = 1000
    train_freq: int = 1
    target_update: int = 10  # episodes between hard copies (with tau = 1)
    tau: float = 1.0
    double: bool = True
    grad_clip: float = 1.0
    eps_start: float | None = None  # default: 0.9 from scratch (the authors), 0.3 from a pretrained run
    eps_end: float = 0.05
    eps_decay: float = 10000.0
    freeze_encoder: bool = False
    calibrate_head: bool = True
    dueling: bool = True  # a state-value stream beside the (pretrained) action head
    smooth: int | None = None  # correspondence smoothing; default: the init run's
    val: Path | None = None
    eval_every: int = 1000
    eval_episodes: int | None = None
    checkpoint_every: int = 1000
    max_steps: int = 50
    scenes: list[str] = field(default_factory=list)
    device: str = "cpu"
    seed: int = 0
    workers: int = 2  # env worker processes (each steps one env while the learner updates); 0: in-process
    amp: bool = True  # bfloat16 autocast of the encoder on the CPU
    compile: bool = True  # torch.compile the encoder for the batch-size forward/backward passes
    channels_last: bool = True
    threads: int | None = None

    def __post_init__(self):
        from lvs.geometry import DISTANCES, REWARDS

        self.out = Path(self.out)
        self.init = Path(self.init) if self.init else None
        self.val = Path(self.val) if self.val else None
        if self.init is None and self.model is None:
            raise UserError("give --init RUN (an lvs pretrain run) or --model lvs to start from scratch")
        if self.init is not None and self.model is not None:
            raise UserError("give either --init RUN or --model NAME, not both (the init run fixes the model)")
        if self.model is not None and self.model not in ("lvs", "siamese", "inverse-dynamics"):
            raise UserError(f"--model {self.model!r} cannot be finetuned; use lvs, siamese or inverse-dynamics")
        if self.reward not in REWARDS:
            raise UserError(f"unknown --reward {self.reward!r}; use one of {', '.join(REWARDS)}")
        if self.distance not in DISTANCES:
            raise UserError(f"unknown --distance {self.distance!r}; use one of {', '.join(DISTANCES)}")
        for name in ("steps", "batch_size", "buffer_size", "train_freq", "target_update", "eval_every",
                     "checkpoint_every", "max_steps"):
            if getattr(self, name) <= 0:
                raise UserError(f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        if self.learning_starts < self.batch_size:
            raise UserError(f"--learning-starts ({self.learning_starts}) must be at least --batch-size ({self.batch_size})")
        if self.buffer_size < self.learning_starts:
            raise UserError(f"--buffer-size ({self.buffer_size}) must hold --learning-starts ({self.learning_starts}) transitions")
        if not (self.lr > 0 and 0 < self.gamma < 1 and 0 < self.tau <= 1 and self.grad_clip > 0):
            raise UserError("need --lr > 0, 0 < --gamma < 1, 0 < --tau <= 1 and --grad-clip > 0")
        if self.eps_start is None:
            self.eps_start = 0.9 if self.init is None else 0.3
        if not (0 <= self.eps_end <= self.eps_start <= 1 and self.eps_decay > 0):
            raise UserError("need 0 <= --eps-end <= --eps-start <= 1 and --eps-decay > 0")
        if not 0 <= self.workers <= 16:
            raise UserError(f"--workers must be 0 (env in the learner's process) to 16 env worker processes, got {self.workers}")

    def epsilon(self, env_step: int) -> float:
        return self.eps_end + (self.eps_start - self.eps_end) * math.exp(-env_step / self.eps_decay)

    def identity(self) -> dict:
        d = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()}
        for k in ("steps", "out", "device", "workers", "threads", "eval_every", "checkpoint_every", "eval_episodes", "compile"):
            d.pop(k)  # a resumed run may be extended, moved to another device or evaluated differently
        return d


# ---------------------------------------------------------------------------- replay buffer
class ReplayBuffer:
    """A preallocated ring of frames, split into one segment per environment stream (each env
    worker writes its episodes, in order, into its own segment). Slot ``i`` holds an observation;
    when ``valid[i]`` it also holds the action taken there, the reward and the terminal flag, and the
    next observation is the segment's following slot. An episode's last frame (after success,
    collision or timeout) has ``valid`` False, so each frame is stored once. Timeouts are not
    terminal: their last frame is bootstrapped from."""

    def __init__(self, capacity: int, arrays: dict[str, tuple[tuple, np.dtype]], streams: int = 1):
        self.streams = int(streams)
        self.seg = int(capacity) // self.streams
        self.capacity = self.seg * self.streams
        self.obs = {k: np.zeros((self.capacity, *shape), dtype) for k, (shape, dtype) in arrays.items()}
        self.action = np.zeros(self.capacity, np.int64)
        self.reward = np.zeros(self.capacity, np.float32)
        self.terminal = np.zeros(self.capacity, bool)
        self.valid = np.zeros(self.capacity, bool)
        self.pos = [0] * self.streams
        self.size = [0] * self.streams
        self._open = [False] * self.streams

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.obs.values())

    def _slot(self, stream: int, local: int) -> int:
        return stream * self.seg + local % self.seg

    def _write(self, obs: dict, stream: int) -> None:
        i = self._slot(stream, self.pos[stream])
        for k, a in self.obs.items():
            a[i] = obs[k]
        self.valid[i] = False
        self.pos[stream] = (self.pos[stream] + 1) % self.seg
        self.size[stream] = min(self.size[stream] + 1, self.seg)

    def start(self, obs: dict, stream: int = 0) -> None:
        """The first observation of an episode."""
        self._write(obs, stream)
        self._open[stream] = True

    def add(self, action: int, reward: float, terminal: bool, next_obs: dict, stream: int = 0) -> None:
        """The transition from the stream's last written observation."""
        if not self._open[stream]:
            raise RuntimeError("ReplayBuffer.add before start()")
        prev = self._slot(stream, self.pos[stream] - 1)
        self.action[prev], self.reward[prev], self.terminal[prev] = action, reward, terminal
        self.valid[prev] = True
        self._write(next_obs, stream)

    def next_index(self, idx: np.ndarray) -> np.ndarray:
        s = idx // self.seg
        return s * self.seg + (idx - s * self.seg + 1) % self.seg

    def transitions(self) -> int:
        return int(self.valid.sum())

    def sample(self, rng: np.random.Generator, n: int):
        idx = rng.choice(np.flatnonzero(self.valid), size=n, replace=True)
        nxt = self.next_index(idx)
        cur = {k: a[idx] for k, a in self.obs.items()}
        nob = {k: a[nxt] for k, a in self.obs.items()}
        return cur, self.action[idx], self.reward[idx], self.terminal[idx], nob

    def episode_returns(self, gamma: float) -> np.ndarray:
        """Discounted return-to-go of every valid slot, over the episodes held (NaN elsewhere).
        Timeouts are cut (no bootstrap): a mild underestimate, used only to calibrate the head."""
        g = np.full(self.capacity, np.nan, np.float32)
        for s in range(self.streams):
            acc = 0.0
            for j in range(self.size[s]):  # newest first
                i = self._slot(s, self.pos[s] - 1 - j)
                if not self.valid[i]:
                    acc = 0.0
                    continue
                acc = self.reward[i] + gamma * (0.0 if self.terminal[i] else acc)
                g[i] = acc
        return g


# ---------------------------------------------------------------------------- environment worker
def _env_kwargs(cfg: FinetuneConfig, resolution: int) -> dict:
    return dict(scenes=cfg.scenes or "train", resolution=resolution, max_steps=cfg.max_steps, reward=cfg.reward,
                distance=cfg.distance, success_bonus=cfg.success_bonus)


class _EnvRunner:
    """The training env and the observation -> stored-arrays step, in this process."""

    def __init__(self, env_kwargs: dict, model_name: str, smooth: int, seed: int):
        from lvs.env import ServoNavEnv

        self.env = ServoNavEnv(**env_kwargs)
        self.model_name, self.smooth, self.seed = model_name, smooth, seed

    def reset(self, episode_index: int):
        from train.data import observation_arrays

        rng = np.random.default_rng([self.seed, 7, episode_index])
        ep = self.env.sample_episode(rng)
        obs, info = self.env.reset(options={"episode": ep})
        return observation_arrays(obs, self.model_name, self.smooth), _small_info(info)

    def step(self, action: int):
        from train.data import observation_arrays

        obs, r, term, trunc, info = self.env.step(action)
        return observation_arrays(obs, self.model_name, self.smooth), r, term, trunc, _small_info(info)

    def close(self):
        self.env.close()


def _small_info(info: dict) -> dict:
    return {k: info[k] for k in ("success", "collision", "steps", "d_polar", "scene")}


def _worker_main(conn, args) -> None:
    from lvs.proc import die_with_parent

    die_with_parent()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    cv2.setNumThreads(1)
    runner = _EnvRunner(*args)
    while True:
        cmd, arg = conn.recv()
        if cmd == "close":
            runner.close()
            conn.close()
            return
        try:
            conn.send(("ok", getattr(runner, cmd)(arg)))
        except Exception as e:  # pragma: no cover - reported in the learner
            conn.send(("error", f"{type(e).__name__}: {e}"))


class EnvWorker:
    """:class:`_EnvRunner` in a spawned process: ``send`` a command, do other work, ``recv`` the result."""

    def __init__(self, *args):
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, args), daemon=True)
        self.proc.start()
        child.close()

    def send(self, cmd: str, arg=None) -> None:
        self.conn.send((cmd, arg))

    def recv(self):
        status, out = self.conn.recv()
        if status != "ok":
            raise RuntimeError(f"env worker failed: {out}")
        return out

    def close(self) -> None:
        try:
            self.conn.send(("close", None))
            self.proc.join(timeout=10)
        except (OSError, BrokenPipeError):
            pass
        if self.proc.is_alive():
            self.proc.kill()


class InlineEnv:
    """The same interface as :class:`EnvWorker`, run in this process (``--workers 0``)."""

    def __init__(self, *args):
        self.runner = _EnvRunner(*args)
        self._out = None

    def send(self, cmd: str, arg=None) -> None:
        self._out = getattr(self.runner, cmd)(arg)

    def recv(self):
        return self._out

    def close(self) -> None:
        self.runner.close()


# ---------------------------------------------------------------------------- networks
class QFunction:
    """A :class:`train.models.ServoNet` used as a Q-function: the encoder under bfloat16 autocast
    (optional) and channels-last memory, the head and the loss in float32."""

    def __init__(self, model, amp: bool, channels_last: bool, device: str, compile_batch: int | None = None,
                 dueling: bool = False):
        import torch

        self.model = model.to(device)
        self.value = None
        if dueling:  # a state-value stream beside the action head (Wang et al. 2016)
            self.value = torch.nn.Linear(model.head_in_features, 1).to(device)
            torch.nn.init.zeros_(self.value.weight)
            torch.nn.init.zeros_(self.value.bias)
        self.device = device
        self.amp = amp and device == "cpu"
        self.mf = torch.channels_last if channels_last else torch.contiguous_format
        self.model.to(memory_format=self.mf)
        self.compile_batch = compile_batch
        self._compiled = None
        self.scale, self.offset = 1.0, 0.0  # fixed output map Q = scale * head + offset (see calibrate_head)
        if compile_batch:
            self._compiled = torch.compile(self.model.encoder, dynamic=False)

    def __call__(self, arrays: dict):
        import torch

        from train.data import array_views

        views = [v.to(self.device).contiguous(memory_format=self.mf) for v in array_views(arrays, self.model.cfg)]
        n = views[0].shape[0]
        enc = self.model.encoder
        if self._compiled is not None and n == self.compile_batch:  # one fixed shape: no recompiles
            try:
                return self._forward(self._compiled, views, n)
            except Exception as e:  # no C++ toolchain, unsupported platform, ...
                print(f"lvs: warning: torch.compile failed ({type(e).__name__}); running eagerly", file=sys.stderr)
                self._compiled = None
        return self._forward(enc, views, n)

    def _forward(self, enc, views, n):
        import torch

        # bfloat16 pays off on minibatches; a single frame (acting) is faster in float32
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.amp and n > 1):
            if len(views) == 1:
                z = enc(views[0])
            else:
                z = torch.cat(enc(torch.cat(views, 0)).split(n, 0), 1)  # shared encoder, one pass
        z = z.float()
        out = self.model.head(z)
        if self.value is not None:
            # Q = V(s) + scale * (A(s, a) - mean_a A(s, a)); V reads detached features, so the encoder
            # learns only from the action ranking and keeps the pretrained features
            return self.value(z.detach()) + self.scale * (out - out.mean(1, keepdim=True))
        return out if (self.scale == 1.0 and self.offset == 0.0) else out * self.scale + self.offset

    def parameters(self) -> list:
        ps = [p for p in self.model.parameters() if p.requires_grad]
        return ps + (list(self.value.parameters()) if self.value is not None else [])

    def load_from(self, other: "QFunction") -> None:
        """Hard copy of ``other`` (weights and BatchNorm running statistics)."""
        self.model.load_state_dict(other.model.state_dict())
        if self.value is not None:
            self.value.load_state_dict(other.value.state_dict())
        self.scale, self.offset = other.scale, other.offset


class GreedyQ:
    """The greedy policy of a Q-network as a Controller (for the periodic test-split evaluation)."""

    def __init__(self, q: QFunction, smooth: int, name: str = "dqn"):
        self.q, self.smooth, self.name = q, smooth, name
        self.values = np.zeros(7, np.float32)

    def reset(self, episode) -> None:
        pass

    def act(self, observation: dict, info: dict) -> int:
        import torch

        from train.data import observation_arrays

        arr = observation_arrays(observation, self.q.model.cfg.name, self.smooth)
        with torch.no_grad():
            v = self.q({k: a[None] for k, a in arr.items()})[0].cpu().numpy()
        self.values = v
        return int(np.argmax(v))


def dqn_update(q: QFunction, qt: QFunction, opt, params, batch, cfg: FinetuneConfig) -> tuple[float, float]:
    """One DQN step on ``batch`` (from :meth:`ReplayBuffer.sample`): Huber loss against
    ``r + gamma (1 - terminal) Q_target(s', a')`` with ``a'`` the target's argmax, or the online
    net's (in eval mode) with ``cfg.double``; gradients clamped to +-``cfg.grad_clip``. A non-finite
    loss is returned without stepping the optimizer."""
    import torch
    import torch.nn.functional as Fn

    model = q.model
    cur, act, rew, term, nxt = batch
    dev = cfg.device
    with torch.no_grad():
        qn_t = qt(nxt)
        if cfg.double:
            was = model.training
            model.eval()  # select a' with the online net's running statistics
            a_next = q(nxt).argmax(1)
            model.train(was)
            if cfg.freeze_encoder:
                model.encoder.eval()
        else:
            a_next = qn_t.argmax(1)
        qn = qn_t.gather(1, a_next[:, None]).squeeze(1)
        notdone = 1.0 - torch.from_numpy(term.astype(np.float32)).to(dev)
        y = torch.from_numpy(rew).to(dev) + cfg.gamma * notdone * qn
    qsa = q(cur).gather(1, torch.from_numpy(act).to(dev)[:, None]).squeeze(1)
    loss = Fn.smooth_l1_loss(qsa, y)
    loss_v = float(loss.detach())
    if not math.isfinite(loss_v):
        return loss_v, float("nan")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_value_(params, cfg.grad_clip)
    opt.step()
    return loss_v, float(qsa.detach().mean())


def calibrate_head(model, q: QFunction, buffer: ReplayBuffer, gamma: float, rng, n: int = 1024) -> dict:
    """Centre the head's outputs over the actions (argmax unchanged) and set the Q-function's fixed
    output map ``Q = s * head + c``, fitting ``s`` and ``c`` by least squares of the Monte-Carlo
    returns of the buffer's transitions on the centred output of the action taken (``s`` kept in
    [1e-3, 1]: logits and returns are noisy). The head keeps its trained scale, so RMSprop's
    normalised steps move the pretrained ranking of actions as gently as they move any weight -
    scaling the weights down instead made the same steps ~1/s times larger relative to them, and
    the pretrained policy was lost within a thousand updates."""
    import torch

    g = buffer.episode_returns(gamma)
    idx = np.flatnonzero(buffer.valid & np.isfinite(g))
    idx = rng.choice(idx, size=min(n, len(idx)), replace=False)
    arrays = {k: a[idx] for k, a in buffer.obs.items()}
    with torch.no_grad():
        w, b = model.head_last.weight, model.head_last.bias
        w.sub_(w.mean(0, keepdim=True))
        b.sub_(b.mean())
    was = model.training
    model.eval()
    q.scale, q.offset = 1.0, 0.0
    value, q.value = q.value, None  # the head's own outputs
    with torch.no_grad():
        logits = torch.cat([q({k: a[i:i + 256] for k, a in arrays.items()}) for i in range(0, len(idx), 256)]).cpu().numpy()
    model.train(was)
    q.value = value
    x = logits[np.arange(len(idx)), buffer.action[idx]]
    y = g[idx]
    vx = float(np.var(x))
    s = float(np.cov(x, y, bias=True)[0, 1] / vx) if vx > 1e-12 else 1e-3
    s = float(np.clip(s, 1e-3, 1.0))
    c = float(np.mean(y) - s * np.mean(x))
    if q.value is not None:  # the state-value stream starts at the mean return; Q = V + s (A - mean A)
        with torch.no_grad():
            q.value.bias.fill_(float(np.mean(y)))
        c = 0.0
    return {"q_scale": s, "q_offset": c, "calibration_samples": int(len(idx))}


# ---------------------------------------------------------------------------- run directory
def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def _read_run_config(run: Path, what: str) -> dict:
    if not run.exists():
        raise UserError(f"{what} {run} does not exist; give an `lvs pretrain` (or `lvs finetune`) run directory")
    try:
        cfg = json.loads((run / "config.json").read_text())
    except (OSError, ValueError):
        raise UserError(f"{what} {run} is not a run directory (no readable config.json); give an `lvs pretrain` run") from None
    return cfg


def _load_init(cfg: FinetuneConfig):
    """The init run's model (weights loaded) and its model config."""
    from safetensors.torch import load_file

    from train.models import ModelConfig, build_model

    rc = _read_run_config(cfg.init, "--init")
    if rc.get("kind") not in INIT_KINDS or "model" not in rc:
        raise UserError(f"--init {cfg.init} is a {rc.get('kind', 'unknown')!r} directory, not an lvs pretrain or finetune run")
    mcfg = ModelConfig.from_dict(rc["model"])
    if mcfg.name not in ("lvs", "siamese", "inverse-dynamics"):
        raise UserError(f"--init {cfg.init} is a {mcfg.name!r} model, which has no single-frame Q form; use lvs, siamese or inverse-dynamics")
    if cfg.resolution is not None and cfg.resolution != mcfg.resolution:
        raise UserError(f"--init {cfg.init} was trained at {mcfg.resolution}x{mcfg.resolution} but --resolution is {cfg.resolution}; "
                        "drop --resolution or use a run of that resolution")
    weights = cfg.init / "model.safetensors"
    model = build_model(mcfg)
    try:
        model.load_state_dict(load_file(str(weights)))
    except Exception as e:
        raise UserError(f"--init {cfg.init}: cannot load {weights.name} ({type(e).__name__}); the run is incomplete or corrupt") from None
    return model, mcfg


def _latest_checkpoint(run: Path) -> Path | None:
    d = run / "checkpoints"
    ck = sorted(d.glob("update-*[0-9]")) if d.exists() else []
    return ck[-1] if ck else None


def _tensors(module) -> dict:
    return {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}


def _save_value(q: "QFunction", path: Path) -> None:
    from safetensors.torch import save_file

    if q.value is not None:
        save_file(_tensors(q.value), str(path), metadata={"q_scale": repr(q.scale), "formula": "Q = V(z) + q_scale * (A - mean_a A)"})


def _save_checkpoint(run: Path, q: "QFunction", qt: "QFunction", opt, state: dict, extra: dict, keep: int = 2) -> None:
    """``checkpoints/update-N/``: the online net (``model.safetensors`` + ``config.json``, loadable
    as any policy), its value stream, the target net, RMSprop state and the counters; written under a
    temporary name and renamed. The run's top-level model (and value stream) is refreshed too."""
    from safetensors.torch import save_file

    from train.models import save_model
    from train.pretrain import save_optimizer

    final = run / "checkpoints" / f"update-{state['updates']:07d}"
    tmp = final.with_name(final.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    save_model(q.model, tmp, extra)
    _save_value(q, tmp / "value.safetensors")
    save_file(_tensors(qt.model), str(tmp / "target.safetensors"))
    _save_value(qt, tmp / "target_value.safetensors")
    save_optimizer(opt, tmp / "optimizer.safetensors")
    _write_json_atomic(tmp / "state.json", state)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    save_model(q.model, run, extra)
    _save_value(q, run / "value.safetensors")
    for old in sorted((run / "checkpoints").glob("update-*[0-9]"))[:-keep]:
        shutil.rmtree(old, ignore_errors=True)


def _load_checkpoint(ck: Path, q: "QFunction", qt: "QFunction", opt) -> dict:
    from safetensors.torch import load_file

    from train.pretrain import load_optimizer

    try:
        q.model.load_state_dict(load_file(str(ck / "model.safetensors")))
        qt.model.load_state_dict(load_file(str(ck / "target.safetensors")))
        if q.value is not None:
            q.value.load_state_dict(load_file(str(ck / "value.safetensors")))
            qt.value.load_state_dict(load_file(str(ck / "target_value.safetensors")))
        load_optimizer(opt, ck / "optimizer.safetensors")
        return json.loads((ck / "state.json").read_text())
    except Exception as e:
        raise UserError(f"checkpoint {ck} is corrupt ({type(e).__name__}); delete it to resume from the one before, or use a new --out") from None


def load_test_episodes(val: Path, resolution: int, n: int | None):
    """The fixed test-split episodes of an ``lvs datagen --split test`` dataset."""
    from lvs.episodes import Episode
    from train.data import dataset_meta

    meta = dataset_meta(val)
    if int(meta["resolution"]) != resolution:
        raise UserError(f"--val {val} is {meta['resolution']}x{meta['resolution']} but the policy is {resolution}x{resolution}; "
                        "use a test dataset of the policy's resolution")
    if meta["split"] != "test":
        print(f"lvs: warning: --val {val} is a {meta['split']} split; its success is not held-out", file=sys.stderr)
    return [Episode.from_dict(e) for e in meta["episodes"]][:n], int(meta["max_steps"])


def evaluate_policy(controller, episodes, env) -> dict:
    """Success (overall / short / long), SPL and collisions of ``controller`` on ``episodes``."""
    from lvs.metrics import summarize
    from lvs.rollout import run_episode

    recs = [run_episode(env, controller, ep) for ep in episodes]
    s = summarize(recs)
    return {k: s[k] for k in ("success_rate", "success_rate_short", "success_rate_long", "spl", "collision_rate", "steps")}


def plot_learning_curve(run: Path) -> Path | None:
    """``learning_curve.png``: test success and SPL against updates, and the training episodes'
    success (moving average) against updates."""
    rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines() if l.strip()]
    ev = [r for r in rows if "eval_success_rate" in r]
    ep = [r for r in rows if "episode_success" in r]
    if not ev and not ep:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), gridspec_kw={"width_ratios": [3, 2]})
    ax, ax2 = axes
    if ep:
        u = np.array([r["updates"] for r in ep])
        s = np.array([r["episode_success"] for r in ep], float)
        k = max(1, min(100, len(s) // 5))
        ma = lambda x: np.convolve(np.asarray(x, float), np.ones(k) / k, mode="valid")
        ax.plot(u[k - 1:], ma(s), color="0.6", lw=1, label=f"train episodes (moving avg. of {k}, with exploration)")
        # what the agent optimises beside what we score: return, length and collisions of its episodes
        ax2.plot(u[k - 1:], ma([r["episode_return"] for r in ep]), label="episode return")
        ax2.plot(u[k - 1:], ma(s), label="episode success")
        ax2.plot(u[k - 1:], ma([r["episode_collision"] for r in ep]), label="episode collision")
        ax2.plot(u[k - 1:], ma([r["episode_length"] for r in ep]) / 50, label="episode length / 50")
        ax2.set_xlabel("DQN updates")
        ax2.set_title(f"training episodes (moving avg. of {k})", fontsize=9)
        ax2.grid(alpha=0.3)
        ax2.legend(fontsize=7)
    else:
        ax2.axis("off")
    if ev:
        u = [r["updates"] for r in ev]
        ax.plot(u, [r["eval_success_rate"] for r in ev], "o-", label="test success (greedy)")
        ax.plot(u, [r["eval_success_rate_short"] for r in ev], "^--", ms=4, lw=1, label="test short")
        ax.plot(u, [r["eval_success_rate_long"] for r in ev], "v--", ms=4, lw=1, label="test long")
        ax.plot(u, [r["eval_spl"] for r in ev], "s:", ms=4, lw=1, label="test SPL")
    ax.set_xlabel("DQN updates")
    ax.set_ylabel("rate")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title(run.name, fontsize=9)
    fig.tight_layout()
    path = run / "learning_curve.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------- the run
def run(cfg: FinetuneConfig) -> Path:
    import torch
    from tqdm import tqdm

    from lvs.camera import check_resolution
    from train.data import ONLINE_ARRAYS, online_arrays
    from train.models import ModelConfig, build_model

    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {cfg.device}: no CUDA device here; use --device cpu")
    if cfg.init is not None:
        init_model, mcfg = _load_init(cfg)
    else:
        try:
            res = check_resolution(cfg.resolution or 128)
        except ValueError as e:
            raise UserError(str(e)) from None
        mcfg = ModelConfig(name=cfg.model, resolution=res, smooth=cfg.smooth or 0)
        init_model = None
    smooth = mcfg.smooth if cfg.smooth is None else cfg.smooth
    res = mcfg.resolution
    episodes, _ = load_test_episodes(cfg.val, res, cfg.eval_episodes) if cfg.val else ([], None)
    if cfg.scenes:
        from lvs.scenes import load_scene

        for sid in cfg.scenes:
            try:
                load_scene(sid)
            except ValueError as e:
                raise UserError(f"--scene: {e}") from None
    from train.pretrain import prepare_run_dir

    resuming = prepare_run_dir(cfg.out, RUN_KIND, cfg.identity(), "finetune")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    run_dir = cfg.out
    mcfg.smooth = smooth
    full_cfg = {"kind": RUN_KIND, "identity": cfg.identity(), "steps": cfg.steps, "init": str(cfg.init) if cfg.init else None,
                "argv": sys.argv}
    _write_json_atomic(run_dir / "config.json", {**full_cfg, "model": json.loads(mcfg.to_json())})

    torch.manual_seed(cfg.seed)
    model = build_model(mcfg)
    if init_model is not None:
        model.load_state_dict(init_model.state_dict())
    target = build_model(mcfg)
    target.load_state_dict(model.state_dict())
    if cfg.freeze_encoder:
        for p in model.encoder.parameters():
            p.requires_grad_(False)
    cb = cfg.batch_size if cfg.compile else None
    q = QFunction(model, cfg.amp, cfg.channels_last, cfg.device, cb, dueling=cfg.dueling)
    qt = QFunction(target, cfg.amp, cfg.channels_last, cfg.device, cb, dueling=cfg.dueling)
    qt.load_from(q)
    params = q.parameters()
    opt = torch.optim.RMSprop(params, lr=cfg.lr)
    target.eval()
    for p in qt.parameters():
        p.requires_grad_(False)

    state = {"updates": 0, "env_steps": 0, "episodes": 0, "best_success": -1.0, "calibrated": init_model is None or not cfg.calibrate_head}
    loaded = False
    if resuming and (ck := _latest_checkpoint(run_dir)) is not None:
        state = _load_checkpoint(ck, q, qt, opt)
        loaded = True
        qt.scale, qt.offset = q.scale, q.offset = state.get("q_scale", 1.0), state.get("q_offset", 0.0)
        if "q_scale" in state:
            full_cfg["q_scale"], full_cfg["q_offset"] = state["q_scale"], state["q_offset"]
    if resuming and (run_dir / "metrics.jsonl").exists():
        # rows a killed run wrote after its last checkpoint are redone by this one: drop them
        rows = (run_dir / "metrics.jsonl").read_text().splitlines()
        keep = [r for r in rows if loaded and r.strip() and json.loads(r).get("updates", 0) <= state["updates"]]
        tmp = run_dir / "metrics.jsonl.tmp"
        tmp.write_text("".join(r + "\n" for r in keep))
        os.replace(tmp, run_dir / "metrics.jsonl")
    names = online_arrays(mcfg.name)

    from torch.utils.tensorboard import SummaryWriter

    tb = SummaryWriter(str(run_dir / "tb"))
    metrics = open(run_dir / "metrics.jsonl", "a")

    def log(obj):
        metrics.write(json.dumps(obj) + "\n")
        metrics.flush()
        for k, v in obj.items():
            if k not in ("updates", "env_steps") and isinstance(v, (int, float)) and not isinstance(v, bool):
                tb.add_scalar(k, v, obj["updates"])

    eval_env = None
    if episodes:
        from lvs.env import ServoNavEnv

        eval_env = ServoNavEnv(scenes=sorted({e.scene for e in episodes}), resolution=res, max_steps=cfg.max_steps)

    def set_train_mode():
        model.train()
        if cfg.freeze_encoder:
            model.encoder.eval()

    def run_eval():
        model.eval()
        r = evaluate_policy(GreedyQ(q, smooth), episodes, eval_env)
        set_train_mode()
        row = {"updates": state["updates"], "env_steps": state["env_steps"], **{f"eval_{k}": v for k, v in r.items()}}
        log(row)
        return r

    if episodes and not loaded:
        r0 = run_eval()  # the starting policy (pretrained or random), before any update
        print(f"lvs: before finetune: test success {r0['success_rate']:.1%} (short {r0['success_rate_short']:.1%}, "
              f"long {r0['success_rate_long']:.1%})", file=sys.stderr)

    env_args = (_env_kwargs(cfg, res), mcfg.name, smooth, cfg.seed)
    envs = [EnvWorker(*env_args) for _ in range(cfg.workers)] if cfg.workers else [InlineEnv(*env_args)]
    n_env = len(envs)
    buf = ReplayBuffer(cfg.buffer_size, {k: ((res, res, ONLINE_ARRAYS[k][1]), ONLINE_ARRAYS[k][0]) for k in names}, streams=n_env)

    def act(o: dict) -> int:
        model.eval()
        with torch.inference_mode():
            a = int(q({k: v[None] for k, v in o.items()})[0].argmax())
        set_train_mode()
        return a

    set_train_mode()
    bar = tqdm(total=cfg.steps, initial=state["updates"], desc="finetune", unit="upd", file=sys.stderr, dynamic_ncols=True, mininterval=2.0)
    filled = 0  # transitions collected by this process (the buffer starts empty on resume)
    state.setdefault("episodes_started", state["episodes"])
    pending: list[int | None] = [None] * n_env  # the action each env is stepping, None while it resets
    obs: list[dict | None] = [None] * n_env
    ep_return, ep_len = [0.0] * n_env, [0] * n_env
    t_log, u_log, e_log = time.perf_counter(), state["updates"], state["env_steps"]
    t_env = t_upd = 0.0
    try:
        for i, w in enumerate(envs):
            w.send("reset", state["episodes_started"])
            state["episodes_started"] += 1
        i = 0
        while state["updates"] < cfg.steps:
            # observe env i (it stepped or reset while the learner updated)
            w = envs[i]
            t0 = time.perf_counter()
            out = w.recv()
            t_env += time.perf_counter() - t0
            stepped = pending[i] is not None
            if not stepped:
                obs[i], _ = out
                buf.start(obs[i], i)
            else:
                nobs, reward, term, trunc, ninfo = out
                state["env_steps"] += 1
                filled += 1
                ep_return[i] += reward
                ep_len[i] += 1
                buf.add(pending[i], reward, bool(term), nobs, i)
                obs[i] = nobs
                if term or trunc:
                    state["episodes"] += 1
                    log({"updates": state["updates"], "env_steps": state["env_steps"], "episode_return": ep_return[i],
                         "episode_length": ep_len[i], "episode_success": float(ninfo["success"]),
                         "episode_collision": float(ninfo["collision"])})
                    ep_return[i], ep_len[i] = 0.0, 0
                    if cfg.tau >= 1 and state["episodes"] % cfg.target_update == 0 and state["calibrated"]:
                        qt.load_from(q)
                    obs[i] = None
            # act (epsilon-greedy with the online net in eval mode), or start a new episode
            if obs[i] is None:
                w.send("reset", state["episodes_started"])
                state["episodes_started"] += 1
                pending[i] = None
            else:
                rng = np.random.default_rng([cfg.seed, 11, state["env_steps"], i])
                eps = cfg.epsilon(state["env_steps"])
                a = int(rng.integers(7)) if rng.random() < eps else act(obs[i])
                w.send("step", a)  # the env steps in its worker while the learner updates
                pending[i] = a
            i = (i + 1) % n_env
            # learn: one update per environment step
            ready = filled >= cfg.learning_starts and buf.transitions() >= cfg.batch_size
            if not (stepped and ready):
                continue
            if not state["calibrated"]:
                c = calibrate_head(model, q, buf, cfg.gamma, np.random.default_rng([cfg.seed, 13]))
                state["calibrated"] = True
                state["q_scale"], state["q_offset"] = c["q_scale"], c["q_offset"]
                q.scale, q.offset = c["q_scale"], c["q_offset"]
                qt.load_from(q)
                full_cfg["q_scale"], full_cfg["q_offset"] = c["q_scale"], c["q_offset"]
                log({"updates": state["updates"], "env_steps": state["env_steps"], **c})
            if state["env_steps"] % cfg.train_freq:
                continue
            tu = time.perf_counter()
            brng = np.random.default_rng([cfg.seed, 17, state["updates"]])
            loss_v, q_mean = dqn_update(q, qt, opt, params, buf.sample(brng, cfg.batch_size), cfg)
            if not math.isfinite(loss_v):
                from train.pretrain import Diverged

                raise Diverged(f"TD loss became {loss_v} at update {state['updates'] + 1}; the last checkpoint in {run_dir} is kept")
            if cfg.tau < 1:
                with torch.no_grad():
                    pairs = [(target, model)] + ([(qt.value, q.value)] if q.value is not None else [])
                    for tmod, omod in pairs:
                        for pt, po in zip(tmod.parameters(), omod.parameters()):
                            pt.lerp_(po, cfg.tau)
                        for bt, bo in zip(tmod.buffers(), omod.buffers()):
                            bt.copy_(bo)  # BatchNorm running statistics follow the online net
            state["updates"] += 1
            bar.update(1)
            t_upd += time.perf_counter() - tu
            u = state["updates"]
            if u % 100 == 0:
                now = time.perf_counter()
                eps = cfg.epsilon(state["env_steps"])
                log({"updates": u, "env_steps": state["env_steps"], "loss": loss_v, "q_mean": q_mean, "epsilon": eps,
                     "updates_per_s": (u - u_log) / (now - t_log), "env_steps_per_s": (state["env_steps"] - e_log) / (now - t_log),
                     "update_ms": 1e3 * t_upd / max(u - u_log, 1), "env_wait_ms": 1e3 * t_env / max(state["env_steps"] - e_log, 1),
                     "buffer_transitions": buf.transitions()})
                t_log, u_log, e_log = now, u, state["env_steps"]
                t_env = t_upd = 0.0
                bar.set_postfix(loss=f"{loss_v:.4f}", q=f"{q_mean:.3f}", eps=f"{eps:.2f}")
            if episodes and (u % cfg.eval_every == 0 or u == cfg.steps):
                r = run_eval()
                bar.set_postfix(test=f"{r['success_rate']:.1%}")
                if r["success_rate"] > state["best_success"]:
                    state["best_success"] = r["success_rate"]
                    from train.models import save_model

                    save_model(model, run_dir / "best", {**full_cfg, "best_updates": u, "best_success": r["success_rate"]})
                plot_learning_curve(run_dir)
            if u % cfg.checkpoint_every == 0 or u == cfg.steps:
                _save_checkpoint(run_dir, q, qt, opt, {**state}, full_cfg)
    finally:
        bar.close()
        for w in envs:
            w.close()
        if eval_env is not None:
            eval_env.close()
        metrics.close()
        tb.close()
    if episodes:
        plot_learning_curve(run_dir)
    return run_dir
