"""The DQN algorithm of the finetune, apart from its plumbing: the exploration schedule, the TD
update, the target-network syncs and the calibration of a pretrained head (after the paper, the
authors' code, SB3's ``DQN.train()`` and CleanRL's ``dqn.py``)."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as Fn

from train.inputs import to_tensors


def epsilon(cfg, env_step: int) -> float:
    """The authors' schedule: ``eps_end + (eps_start - eps_end) exp(-t / eps_decay)``."""
    return cfg.eps_end + (cfg.eps_start - cfg.eps_end) * math.exp(-env_step / cfg.eps_decay)


def q_values(q, arrays: dict, device: str = "cpu") -> torch.Tensor:
    """Q-values of a batch of named input arrays (``train.inputs``)."""
    return q(*[v.to(device) for v in to_tensors(arrays, q.cfg)])


def td_update(q, q_target, optimizer, batch, cfg) -> tuple[float, float]:
    """One DQN step on ``batch`` (from ``ReplayBuffer.sample``). Returns the loss and the mean
    Q(s, a); a non-finite loss is returned without stepping the optimizer."""
    cur, act, rew, term, nxt = batch
    dev = cfg.device
    with torch.no_grad():
        # the target network scores the next state
        q_next_all = q_values(q_target, nxt, dev)
        if cfg.double:
            # double DQN: the online net (with its running BatchNorm statistics) picks a'
            was = q.training
            q.eval()
            a_next = q_values(q, nxt, dev).argmax(1)
            q.train(was)
            if cfg.freeze_encoder:
                q.net.encoder.eval()  # a frozen encoder keeps its statistics
        else:
            a_next = q_next_all.argmax(1)
        q_next = q_next_all.gather(1, a_next[:, None]).squeeze(1)
        # 1-step TD target; timeouts are not terminal (the buffer bootstraps them)
        not_done = 1.0 - torch.from_numpy(term.astype(np.float32)).to(dev)
        target = torch.from_numpy(rew).to(dev) + cfg.gamma * not_done * q_next
    # Q(s, a) of the actions taken, in train mode (BatchNorm batch statistics)
    q_all = q_values(q, cur, dev)
    q_sa = q_all.gather(1, torch.from_numpy(act).to(dev)[:, None]).squeeze(1)
    # Huber loss (less sensitive to outliers than the squared error)
    loss = Fn.smooth_l1_loss(q_sa, target)
    if cfg.oracle_margin > 0:
        loss = loss + oracle_margin_loss(q_all, torch.from_numpy(cur["oracle_action"].astype(np.int64)).to(dev),
                                         cfg.oracle_margin)
    loss_v = float(loss.detach())
    if not math.isfinite(loss_v):
        return loss_v, float("nan")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    # gradients clamped elementwise, as the authors (SB3 clips the norm instead)
    torch.nn.utils.clip_grad_value_(q.trainable(), cfg.grad_clip)
    optimizer.step()
    return loss_v, float(q_sa.detach().mean())


def oracle_margin_loss(q_all: torch.Tensor, oracle: torch.Tensor, margin: float) -> torch.Tensor:
    """DQfD's large-margin loss (Hester et al. 2018) with the expert's action at the states the
    policy itself visits (DAgger's labels): ``mean(max_a [Q(s, a) + margin [a != a_E]] - Q(s, a_E))``.
    It is 0 where the expert's action already leads by ``margin``; there TD alone ranks the actions."""
    m = torch.full_like(q_all, margin).scatter_(1, oracle[:, None], 0.0)
    return ((q_all + m).max(1).values - q_all.gather(1, oracle[:, None]).squeeze(1)).mean()


def hard_update(q_target, q) -> None:
    """Copy the online Q-network into the target: weights, BatchNorm running statistics, output map."""
    q_target.load_state_dict(q.state_dict())


def soft_update(q_target, q, tau: float) -> None:
    """Polyak averaging ``target <- (1 - tau) target + tau online``; the buffers (BatchNorm running
    statistics, SB3 GH #996) follow the online network."""
    with torch.no_grad():
        for pt, po in zip(q_target.parameters(), q.parameters()):
            pt.lerp_(po, tau)
        for bt, bo in zip(q_target.buffers(), q.buffers()):
            bt.copy_(bo)


def calibrate_head(q, buffer, gamma: float, rng, n: int = 1024) -> dict:
    """Centre the head's outputs over the actions (argmax unchanged) and set the Q-network's fixed
    output map ``Q = s * head + c``, fitting ``s`` and ``c`` by least squares of the Monte-Carlo
    returns of the buffer's transitions on the centred output of the action taken (``s`` kept in
    [1e-3, 1]: logits and returns are noisy). The head keeps its trained scale, so RMSprop's
    normalised steps move the pretrained ranking of actions as gently as they move any weight -
    scaling the weights down instead made the same steps ~1/s times larger relative to them, and
    the pretrained policy was lost within a thousand updates. With a dueling stream, V's bias
    starts at the mean return and ``c`` is 0."""
    g = buffer.episode_returns(gamma)
    idx = np.flatnonzero(buffer.valid & np.isfinite(g))
    idx = rng.choice(idx, size=min(n, len(idx)), replace=False)
    arrays = {k: a[idx] for k, a in buffer.obs.items()}
    head = q.net.head_last
    with torch.no_grad():
        head.weight.sub_(head.weight.mean(0, keepdim=True))
        head.bias.sub_(head.bias.mean())
    was = q.training
    q.eval()
    with torch.no_grad():
        chunks = [{k: a[i:i + 256] for k, a in arrays.items()} for i in range(0, len(idx), 256)]
        dev = q.q_scale.device
        logits = torch.cat([q.head_outputs(*[v.to(dev) for v in to_tensors(c, q.cfg)]) for c in chunks]).cpu().numpy()
    q.train(was)
    x = logits[np.arange(len(idx)), buffer.action[idx]]
    y = g[idx]
    vx = float(np.var(x))
    s = float(np.cov(x, y, bias=True)[0, 1] / vx) if vx > 1e-12 else 1e-3
    s = float(np.clip(s, 1e-3, 1.0))
    c = float(np.mean(y) - s * np.mean(x))
    if q.value is not None:
        with torch.no_grad():
            q.value.bias.fill_(float(np.mean(y)))
        c = 0.0
    q.q_scale.fill_(s)
    q.q_offset.fill_(c)
    return {"q_scale": s, "q_offset": c, "calibration_samples": int(len(idx))}
