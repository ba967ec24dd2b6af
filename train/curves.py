"""Learning-curve figures of run folders (from their ``metrics.jsonl``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_learning_curve(run: Path) -> Path | None:
    """``learning_curve.png``: --val success and SPL against updates, and the training episodes'
    success (moving average) against updates."""
    from train.rundir import read_metrics

    rows = read_metrics(run)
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
        ax.plot(u, [r["eval_success_rate"] for r in ev], "o-", label="--val success (greedy)")
        ax.plot(u, [r["eval_success_rate_short"] for r in ev], "^--", ms=4, lw=1, label="--val short")
        ax.plot(u, [r["eval_success_rate_long"] for r in ev], "v--", ms=4, lw=1, label="--val long")
        ax.plot(u, [r["eval_spl"] for r in ev], "s:", ms=4, lw=1, label="--val SPL")
        if "eval_task_success_rate" in ev[0]:  # crop goals in --val: what chooses best/
            ax.plot(u, [r["eval_task_success_rate"] for r in ev], "D-", ms=4, label="--val task success (object reached / pose)")
            ax.plot(u, [r["eval_object_success_rate"] for r in ev], "d--", ms=4, lw=1, label="--val object reached")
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
