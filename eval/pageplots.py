"""The results page's training plots (``lvs report page``): learning curves of the finetune runs
(val success, and the test success of evaluated snapshots) and of the pretrain runs."""

from __future__ import annotations

from pathlib import Path

from eval.suites import seed_group


def curves_plot(runs: list[tuple[Path, dict]], evals: list[tuple[Path, dict]], out: Path) -> Path | None:
    """Val success of every finetune run against updates and, where an evaluation scored its
    ``evals/update-N/`` snapshots, their test success: one line pair per seed."""
    from train.rundir import read_metrics

    ft = [(p, c) for p, c in runs if c["kind"] == "lvs-finetune" and (p / "metrics.jsonl").exists()]
    if not ft:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tests: dict[str, list[tuple[int, float]]] = {}
    for _, r in evals:
        for s in r["methods"].values():
            p = Path(s.get("method", "").split("@")[0])
            if p.parent.name == "evals" and "@" not in s.get("method", ""):
                tests.setdefault(str(p.parent.parent.resolve()), []).append((int(p.name.split("-")[-1]), s["success_rate"]))
    fig, ax = plt.subplots(figsize=(7.5, 4))
    groups: list[str] = []  # runs that differ only in seed share a colour (and one legend entry)
    for p, c in ft:
        g = seed_group(p.name)
        first = g not in groups
        if first:
            groups.append(g)
        col = f"C{groups.index(g) % 10}"
        ev = [x for x in read_metrics(p) if "eval_success_rate" in x]
        ax.plot([x["updates"] for x in ev], [100 * x["eval_success_rate"] for x in ev], "o-", color=col, ms=3, lw=1,
                label=f"{g}: val (chose)" if first else None)
        t = sorted(tests.get(str(p.resolve()), []))
        if t:
            ax.plot([u for u, _ in t], [100 * v for _, v in t], "s--", color=col, ms=3, lw=1,
                    label=f"{g}: test (scored)" if first else None)
    ax.set_ylim(0, 100)
    return _save(fig, ax, "DQN updates", "success [%]", "lower left", out / "assets" / "finetune-curves.png")


def _save(fig, ax, xlabel: str, ylabel: str, legend: str, dst: Path) -> Path:
    import matplotlib.pyplot as plt

    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc=legend)
    fig.tight_layout()
    dst.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(dst, dpi=90)
    plt.close(fig)
    return dst


def pretrain_plot(runs: list[tuple[Path, dict]], out: Path) -> Path | None:
    """Training-batch and val accuracy of every pretrain run against optimizer steps."""
    from train.rundir import read_metrics

    pre = [(p, c) for p, c in runs if c["kind"] == "lvs-pretrain" and (p / "metrics.jsonl").exists()]
    if not pre:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4))
    for i, (p, _) in enumerate(pre):
        m, col = read_metrics(p), f"C{i % 10}"
        tr = [x for x in m if "train_batch_accuracy" in x]
        va = [x for x in m if "val_accuracy" in x]
        ax.plot([x["step"] for x in tr], [100 * x["train_batch_accuracy"] for x in tr], "-", color=col, alpha=0.35, lw=1)
        ax.plot([x["step"] for x in va], [100 * x["val_accuracy"] for x in va], "o-", color=col, ms=3, label=f"{p.name}: val")
    return _save(fig, ax, "optimizer steps", "action accuracy [%] (faint: training batches)", "lower right",
                 out / "assets" / "pretrain-curves.png")


def corr_plot(runs: list[tuple[Path, dict]], out: Path) -> Path | None:
    """End-point error of every correspondence estimator run against optimizer steps: on training
    batches, and per pixel and 16x16-pooled on its val pairs."""
    from train.rundir import read_metrics

    corr = [(p, c) for p, c in runs if c["kind"] == "lvs-corr" and (p / "metrics.jsonl").exists()]
    if not corr:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4))
    for i, (p, _) in enumerate(corr):
        m, col = read_metrics(p), f"C{i % 10}"
        tr = [x for x in m if "epe" in x]
        va = [x for x in m if "val_pooled16_epe_px" in x]
        ax.plot([x["step"] for x in tr], [x["epe"] for x in tr], "-", color=col, alpha=0.35, lw=1)
        ax.plot([x["step"] for x in va], [x["val_epe_px"] for x in va], "o-", color=col, ms=3, label=f"{p.name}: val EPE")
        ax.plot([x["step"] for x in va], [x["val_pooled16_epe_px"] for x in va], "s--", color=col, ms=3,
                label=f"{p.name}: val 16x16 pooled")
    return _save(fig, ax, "optimizer steps", "end-point error [px] (faint: training batches)", "upper right",
                 out / "assets" / "corr-curves.png")
