"""A probe for the images-only issue (session 26): PBVS steered by a *learned* pose regressor on
the estimator's map instead of the planar essential matrix, trained on the states it visits (DAgger).

The estimator's map (``models/corr-128-ft``), average-pooled to 32x32 (du/32, dv/32, valid) plus
two coordinate channels, goes through a small CNN that regresses the goal's bearing alpha and
relative heading psi (as sin/cos, smooth L1) and log distance. Labels are exact and free: the
relative pose of the goal in the robot's frame, from the simulator. Mirror augmentation (u flipped,
du, alpha and psi negated). The controller steers by the oracle's unicycle law on (alpha, psi), as
PBVS does, one 0.1 m step per action.

    PY=.venv/bin/python S=scripts/pose_dagger.py P=out/pose
    $PY $S pairs train 12000 100 $P/pairs-train.npz      # first-frame pairs of the train split (13 min)
    $PY $S pairs val 1000 200 $P/pairs-val.npz          # ... of the val split, to choose on
    $PY $S train $P/r0.pt 3000 --data $P/pairs-train.npz --val $P/pairs-val.npz                # 12.5 min
    $PY $S dagger $P/r0.pt 250 7 $P/dag1.npz             # roll out on train-split episodes (5 min)
    $PY $S train $P/r1.pt 1200 --init $P/r0.pt --data $P/pairs-train.npz,$P/dag1.npz --val $P/pairs-val.npz
    $PY $S dagger $P/r1.pt 250 8 $P/dag2.npz
    $PY $S train $P/r2.pt 1200 --init $P/r1.pt --data $P/pairs-train.npz,$P/dag1.npz,$P/dag2.npz --val $P/pairs-val.npz
    $PY $S eval $P/r2.pt out/reproduce/datasets/val200-128 200   # closed-loop success on a dataset's episodes

``train`` takes ``--seed N`` (0 by default) and keeps the last weights (a DAgger round is judged in closed loop, on val episodes).
One-off research code, not part of the CLI: if it holds up, it becomes a model kind of its own.
"""

import math
import sys

import numpy as np
import torch
import torch.nn.functional as Fn
from torch import nn

from eval.pbvs import PBVS
from lvs.geometry import STEP_FORWARD, unicycle_command

CORR = "models/corr-128-ft"


def rel_pose(pose, goal) -> tuple[float, float, float]:
    """(alpha, psi, rho): the goal's bearing and heading in the robot's frame, and its distance."""
    (x, y, th), (gx, gy, gth) = pose, goal
    dx, dy = gx - x, gy - y
    fx, fy = math.cos(th) * dx + math.sin(th) * dy, -math.sin(th) * dx + math.cos(th) * dy
    return math.atan2(fy, fx), math.remainder(gth - th, 2 * math.pi), math.hypot(fx, fy)


def pooled(corr: np.ndarray) -> torch.Tensor:
    """(N, 128, 128, 3) maps -> (N, 3, 32, 32): du/32, dv/32, valid share."""
    x = Fn.avg_pool2d(torch.from_numpy(np.asarray(corr, np.float32)).permute(0, 3, 1, 2), 4)
    x[:, :2] /= 32.0
    return x


def target(pose: np.ndarray) -> torch.Tensor:
    a, p, r = pose.T
    return torch.tensor(np.stack([np.sin(a), np.cos(a), np.sin(p), np.cos(p), np.log(np.maximum(r, 0.05))], 1),
                        dtype=torch.float32)


class PoseNet(nn.Module):
    def __init__(self, w: int = 64):
        super().__init__()
        yy, xx = torch.meshgrid(torch.linspace(-1, 1, 32), torch.linspace(-1, 1, 32), indexing="ij")
        self.register_buffer("coord", torch.stack([xx, yy])[None])

        def blk(i, o, st):
            return nn.Sequential(nn.Conv2d(i, o, 3, st, 1), nn.GroupNorm(8, o), nn.ReLU())

        self.f = nn.Sequential(blk(5, w, 2), blk(w, w, 1), blk(w, 2 * w, 2), blk(2 * w, 2 * w, 1), blk(2 * w, 2 * w, 2))
        self.h = nn.Sequential(nn.Flatten(), nn.Linear(2 * w * 16, 256), nn.ReLU(), nn.Dropout(0.2), nn.Linear(256, 5))

    def forward(self, x):
        return self.h(self.f(torch.cat([x, self.coord.expand(len(x), -1, -1, -1)], 1)))


def angles(o: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    return torch.atan2(o[:, 0], o[:, 1]).numpy(), torch.atan2(o[:, 2], o[:, 3]).numpy()


def angerr(a, b):
    return np.degrees(np.abs(np.angle(np.exp(1j * (a - b)))))


class PosePBVS(PBVS):
    """PBVS's controller on the estimator's map, steered by the regressor's (alpha, psi)."""

    def __init__(self, weights: str, k_beta: float = -0.3):
        super().__init__("corr", corr_run=CORR, k_beta=k_beta)
        self.reg = PoseNet()
        self.reg.load_state_dict(torch.load(weights))
        self.reg.eval()

    def command(self, obs):
        self.matches(obs)  # the estimator's map -> self._cmap
        with torch.no_grad():
            o = self.reg(pooled(self._cmap[None]))[0]
        alpha, psi = math.atan2(o[0], o[1]), math.atan2(o[2], o[3])
        target_pose = (math.cos(alpha), math.sin(alpha), psi)
        self._turn = unicycle_command((0.0, 0.0, 0.0), target_pose, k_beta=self.k_beta, max_turn=self.max_turn)[1]
        return STEP_FORWARD, self._turn


def cmd_pairs(split: str, n: str, seed: str, out: str):
    """First frames of n start/goal pairs of a split (the env's sampler), with the estimator's maps."""
    from tqdm import tqdm

    from lvs.corrnet import Estimator
    from lvs.env import ServoNavEnv

    torch.set_num_threads(1)  # one pair at a time: a second thread does not pay
    env, rng = ServoNavEnv(scenes=split, resolution=128), np.random.default_rng(int(seed))
    est, maps, poses = Estimator(CORR, 128), [], []
    for _ in tqdm(range(int(n)), desc=f"pairs {split}"):
        ep = env.sample_episode(rng)
        obs, _ = env.reset(options={"episode": ep})  # reuses the sampler's two renders
        maps.append(pooled(est.estimate(obs["rgb"], obs["goal_rgb"])[None])[0].half().numpy())
        poses.append(rel_pose(ep.start_pose, ep.goal_pose))
    np.savez(out, x=np.stack(maps), pose=np.array(poses, np.float32))


def cmd_train(out: str, steps: str, *opts: str):
    o = dict(zip(opts[::2], opts[1::2]))
    data = [np.load(f) for f in o["--data"].split(",")]
    X = torch.cat([torch.from_numpy(d["x"].astype(np.float32)) for d in data])
    Y = torch.cat([target(d["pose"]) for d in data])
    va = np.load(o["--val"])
    Xva, pva = torch.from_numpy(va["x"].astype(np.float32)), va["pose"]
    torch.manual_seed(int(o.get("--seed", 0)))  # --seed N: another training seed (0 gave the README's figures)
    net = PoseNet()
    if "--init" in o:
        net.load_state_dict(torch.load(o["--init"]))
    steps = int(steps)
    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-2)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 1e-3 if "--init" in o else 2e-3, total_steps=steps)
    for it in range(steps):
        i = torch.randint(0, len(X), (128,))
        x, y = X[i], Y[i]
        if torch.rand(()) < 0.5:  # mirror
            x, y = x.flip(-1).clone(), y.clone()
            x[:, 0], y[:, 0], y[:, 2] = -x[:, 0], -y[:, 0], -y[:, 2]
        loss = Fn.smooth_l1_loss(net(x), y, beta=0.1)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if it % 250 == 0 or it == steps - 1:
            net.eval()
            with torch.no_grad():
                a, p = angles(torch.cat([net(Xva[j:j + 512]) for j in range(0, len(Xva), 512)]))
            net.train()
            ea, ep = angerr(a, pva[:, 0]), angerr(p, pva[:, 1])
            print(f"{it} loss {loss.item():.4f} | val pairs: alpha median {np.median(ea):.1f} deg, > 30 deg {np.mean(ea > 30):.2f}, "
                  f"slope {np.polyfit(pva[:, 0], a, 1)[0]:.2f} | psi median {np.median(ep):.1f} deg", flush=True)
    torch.save(net.state_dict(), out)


def cmd_dagger(weights: str, n: str, seed: str, out: str):
    """Drive PosePBVS on n fresh train-split episodes; keep every visited state's map and label."""
    from lvs.env import ServoNavEnv
    from lvs.rollout import run_episode

    env, rng, ctrl = ServoNavEnv(scenes="train", resolution=128), np.random.default_rng(int(seed)), PosePBVS(weights)
    X, P, ok = [], [], []

    def hook(obs, info, action, reward, term, trunc, ninfo, c):
        X.append(pooled(c._cmap[None])[0].half().numpy())
        P.append(rel_pose(info["pose"], env.goal))

    for i in range(int(n)):
        ok.append(run_episode(env, ctrl, env.sample_episode(rng), on_step=hook).success)
        if i % 50 == 49:
            print(f"{i + 1} episodes, success {np.mean(ok):.2f}, {len(X)} states", flush=True)
    np.savez(out, x=np.stack(X), pose=np.array(P, np.float32))


def cmd_eval(weights: str, dataset: str, n: str, k_beta: str = "-0.3"):
    from pathlib import Path

    from lvs.dataset import load_episodes
    from lvs.env import ServoNavEnv
    from lvs.metrics import wilson
    from lvs.rollout import run_episode

    torch.set_num_threads(1)
    eset = load_episodes(Path(dataset), int(n))
    env = ServoNavEnv(scenes=eset.scenes, resolution=eset.resolution, max_steps=eset.max_steps)
    ctrl, recs = PosePBVS(weights, float(k_beta)), []
    for i, ep in enumerate(eset.episodes):
        recs.append(run_episode(env, ctrl, ep))
        if i % 20 == 19:
            print(f"{i + 1}: success {np.mean([r.success for r in recs]):.3f}", flush=True)
    k = sum(r.success for r in recs)
    lo, hi = wilson(k, len(recs))
    print(f"success {k}/{len(recs)} = {k / len(recs):.1%} [{lo:.0%}-{hi:.0%}], collisions {sum(r.collision for r in recs)}")


if __name__ == "__main__":
    cmds = {"pairs": cmd_pairs, "train": cmd_train, "dagger": cmd_dagger, "eval": cmd_eval}
    if len(sys.argv) < 2 or sys.argv[1] not in cmds:
        sys.exit(__doc__)
    torch.set_num_threads(2)
    cmds[sys.argv[1]](*sys.argv[2:])
