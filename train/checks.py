"""Checks shared by the training configs (``train.configs``, ``train.corrtrain``): each raises a
``UserError`` naming the option and the fix. No torch import unless a GPU is asked for."""

from __future__ import annotations

from pathlib import Path

from lvs.errors import UserError


def positive(cfg, *names: str) -> None:
    for name in names:
        if getattr(cfg, name) <= 0:
            raise UserError(f"--{name.replace('_', '-')} must be positive, got {getattr(cfg, name)}")


def not_test(option: str, root: Path, split: str) -> None:
    """Nothing is chosen on the test split: it is only ever scored, by `lvs eval`."""
    if split == "test":
        raise UserError(f"{option} {root} is a test-split dataset, which is only scored by `lvs eval`; "
                        f"choose on a validation split: `lvs datagen --split val --out DIR`, then {option} DIR")


def extra_datasets(extra, resolution: int) -> list[tuple[Path, dict]]:
    """--extra-dataset: train-split datasets of ``resolution``; each as (path, its meta)."""
    from lvs.dataset import dataset_meta

    out = []
    for p in map(Path, extra):
        m = dataset_meta(p)
        if m["split"] != "train" or int(m["resolution"]) != resolution:
            raise UserError(f"--extra-dataset {p} is a {m['split']}-split dataset at {m['resolution']}x{m['resolution']}; "
                            f"give train-split datasets at {resolution}x{resolution}")
        out.append((p, m))
    return out


def check_corr(run, model: str, resolution: int) -> None:
    """--corr names an estimator of this resolution, for the correspondence-map policy."""
    from lvs.corrnet import read_config

    if model != "lvs":
        raise UserError(f"--corr applies to --model lvs (the policy on the correspondence map); {model} reads RGB images")
    if (r := read_config(Path(run), "--corr")["model"]["resolution"]) != resolution:
        raise UserError(f"--corr {run} was trained at {r}x{r} but the data is {resolution}x{resolution}; use an estimator of that resolution")


def check_device(device: str) -> None:
    if device.startswith("cuda"):
        import torch  # only when a GPU is asked for

        if not torch.cuda.is_available():
            raise UserError(f"--device {device}: no CUDA device here; use --device cpu")
    elif device != "cpu":
        raise UserError(f"unknown --device {device!r}; use cpu or cuda")
