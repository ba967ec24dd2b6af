"""The images-only DAgger steps of ``lvs reproduce`` (docs/images-only-history.md, "DAgger for the policy"): rounds of
train episodes driven by the images-only servo of the round before, labelled by the oracle at every
state it visits; the policy pretrained on the estimator's maps of their union; then each seed's
policy and the estimator tuned together on that union (``lvs pretrain --tune-corr``), chosen on val
over the untuned rounds and scored on test. (A DQN finetune with the estimator in the env workers
was tried and not chosen.)"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from lvs.cli.reproduce_objects import method_args

if TYPE_CHECKING:
    from lvs.cli.reproduce import Scale

# (train episodes as a share of the scale's, datagen seed, what the round's policy trains on: the rounds, newest first)
ROUNDS = ((1 / 2, 21, (1,)), (3 / 8, 22, (2,)), (3 / 8, 23, (3, 2, 1)), (3 / 8, 24, (4, 3, 2, 1)))
#: steps of the joint tuning, as a share of the pretrain's (600 of 1,500)
TUNE_SHARE = 0.4


def dagger_steps(steps: list, s: Scale, d: Path, r: Path, ds: dict, ev: Path, workers: int, pretrain, corr: Path,
                 first_driver: str) -> list[Path]:
    """The DAgger steps, appended to ``steps`` (``pretrain`` is plan's). Round 1 is
    driven by ``first_driver`` (a GT-trained policy on ``corr``'s maps); round k by round k-1's
    seed-0 policy. The last round's policy is trained for every seed. Returns the run folders."""
    res = s.resolution
    pre = lambda tag, seed: r / f"pretrain-{tag}-s{seed}"  # noqa: E731  (plan's naming)
    opts = ("--coords", "--head-hidden", 256, "--corr", corr)
    ds["val-drv1"] = d / f"val-drv1-{res}"  # what each pretrain's val accuracy reads: the first driver's val rollouts
    steps.append(("datagen-val-drv1", ["datagen", "--out", ds["val-drv1"], "--split", "val", "--episodes", s.val, "--seed", 21,
                                       "--workers", workers, "--resolution", res, "--driver", first_driver]))
    driver, last, pres = first_driver, len(ROUNDS), []
    for k, (share, seed, parts) in enumerate(ROUNDS, 1):
        ds[f"train-drv{k}"] = d / f"train-drv{k}-{res}"
        steps.append((f"datagen-train-drv{k}", ["datagen", "--out", ds[f"train-drv{k}"], "--split", "train",
                                                "--episodes", max(int(s.train * share), 2), "--seed", seed, "--workers", workers,
                                                "--resolution", res, "--driver", driver]))
        union = [x for p in parts[1:] for x in ("--extra-dataset", ds[f"train-drv{p}"])]
        tag = f"lvs-rgb-drv{k}"
        for seed_k in (s.seeds if k == last else (0,)):
            pretrain(tag, seed_k, "lvs", ds[f"train-drv{parts[0]}"], ds["val-drv1"], s.pretrain_steps, *opts, *union)
            pres.append(pre(tag, seed_k))
        driver = str(pre(tag, 0))
    steps.append(("eval-rgb-dagger-val", ["eval", "--dataset", ds["val"], "--out", ev / "rgb-dagger-val", *method_args(pres)]))
    final = pres[last - 1:]  # the last round's seeds, chosen on val against the GT-trained policies on the estimate (eval-rgb-ch-val)
    steps.append(("eval-rgb-dagger", ["eval", "--dataset", ds["test"], "--out", ev / "rgb-dagger", "--video", 2, *method_args(final)]))
    n = max(int(s.pretrain_steps * TUNE_SHARE), 2)
    tunes = [r / f"tune-{tag}-s{k}" for k in s.seeds]  # tag: the last round's
    for k, run in zip(s.seeds, tunes):
        steps.append((f"tune-{tag}-s{k}", ["pretrain", "--tune-corr", "--init", pre(tag, k), "--dataset", ds[f"train-drv{parts[0]}"],
                                           *union, "--val", ds["val-drv1"], "--out", run, "--seed", k, "--steps", n,
                                           "--eval-every", max(n // 4, 1), "--checkpoint-every", max(n // 4, 1)]))
    steps.append(("eval-rgb-tune-val", ["eval", "--dataset", ds["val"], "--out", ev / "rgb-tune-val", *method_args(tunes)]))
    steps.append(("eval-rgb-tune", ["eval", "--dataset", ds["test"], "--out", ev / "rgb-tune", "--video", 2, *method_args(tunes)]))
    return pres + tunes
