"""The results page's training plots (``lvs report page``): learning curves of the finetune runs
(val success, and the test success of evaluated snapshots), of the pretrain runs and of the
correspondence estimator runs."""

from __future__ import annotations

from pathlib import Path

from eval.suites import seed_group


def curves_plot(runs: list[tuple[Path, dict]], evals: list[tuple[Path, dict]], out: Path) -> Path | None:
    """Val success of every finetune run against updates and, where an evaluation scored its
    ``evals/update-N/`` snapshots, their test success: one line pair per seed."""
    from train.rundir import read_metrics

    if (made := _figure(runs, "lvs-finetune")) is None:
        return None
    ft, fig, ax = made
    tests: dict[str, list[tuple[int, float]]] = {}
    for _, r in evals:
        for s in r["methods"].values():
            p = Path(s.get("method", "").split("@")[0])
            if p.parent.name == "evals" and "@" not in s.get("method", ""):
                tests.setdefault(str(p.parent.parent.resolve()), []).append((int(p.name.split("-")[-1]), s["success_rate"]))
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


def _figure(runs: list[tuple[Path, dict]], kind: str):
    """``(runs of kind with a metrics.jsonl, fig, ax)``, or None when there is none."""
    chosen = [(p, c) for p, c in runs if c["kind"] == kind and (p / "metrics.jsonl").exists()]
    if not chosen:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return (chosen, *plt.subplots(figsize=(7.5, 4)))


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
    return _step_curves(runs, "lvs-pretrain", "train_batch_accuracy", [("val_accuracy", "o-", "val")], 100,
                        "action accuracy [%] (faint: training batches)", "lower right", out / "assets" / "pretrain-curves.png")


def corr_plot(runs: list[tuple[Path, dict]], out: Path) -> Path | None:
    """End-point error of every correspondence estimator run against optimizer steps: on training
    batches, and per pixel and 16x16-pooled on its val pairs."""
    return _step_curves(runs, "lvs-corr", "epe", [("val_epe_px", "o-", "val EPE"), ("val_pooled16_epe_px", "s--", "val 16x16 pooled")],
                        1, "end-point error [px] (faint: training batches)", "upper right", out / "assets" / "corr-curves.png")


def _step_curves(runs, kind: str, train_key: str, val_keys: list[tuple[str, str, str]], scale: float, ylabel: str,
                 legend: str, dst: Path) -> Path | None:
    """One colour per run of ``kind``: ``train_key`` on training batches (faint) and each of
    ``val_keys`` (key, line style, label) on its val data, times ``scale``, against optimizer steps."""
    from train.rundir import read_metrics

    if (made := _figure(runs, kind)) is None:
        return None
    chosen, fig, ax = made
    for i, (p, _) in enumerate(chosen):
        m, col = read_metrics(p), f"C{i % 10}"
        tr = [x for x in m if train_key in x]
        ax.plot([x["step"] for x in tr], [scale * x[train_key] for x in tr], "-", color=col, alpha=0.35, lw=1)
        for key, style, label in val_keys:
            va = [x for x in m if key in x]
            ax.plot([x["step"] for x in va], [scale * x[key] for x in va], style, color=col, ms=3, label=f"{p.name}: {label}")
    return _save(fig, ax, "optimizer steps", ylabel, legend, dst)
