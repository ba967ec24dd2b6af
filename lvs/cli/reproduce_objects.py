"""The object-crop goal steps of ``lvs reproduce`` (README "Object goals"): the datasets, the
mixed-goal policies, the crop-heavy wider recipe and their evaluations, chosen on val and scored
once on the object-goal test split."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lvs.cli.reproduce import Scale


def method_args(paths) -> list:
    """``--method P`` for each of ``paths``."""
    return [x for p in paths for x in ("--method", p)]


def object_steps(steps: list, s: Scale, d: Path, r: Path, ds: dict, ev: Path, workers: int, pretrain, finetune) -> list[Path]:
    """The object-crop goal steps of :func:`plan`, appended to ``steps`` (``pretrain`` and ``finetune``
    are plan's, ``ds`` gains the object-goal datasets): the mixed-goal policies, the crop-heavy wider
    recipe and their evaluations. Returns the object-goal run folders the results pages read."""
    from lvs.scenes import default_scene_ids

    ft = lambda tag, seed: r / f"finetune-{tag}-s{seed}"
    ds["val-mixed"] = d / f"val-mixed-{s.resolution}"
    steps.append(("datagen-val-mixed", ["datagen", "--out", ds["val-mixed"], "--split", "val", "--goal", "mixed",  # twice the view val: about 1 in 5 is a crop
                                        "--episodes", 2 * s.val, "--seed", 0, "--workers", workers, "--resolution", s.resolution]))
    ds["test-object"] = d / f"test-object-{s.resolution}"
    ds["val-object"] = d / f"val-object-{s.resolution}"  # 300 crops on the textured val scenes: what chooses between object recipes
    for split in ("test", "val"):  # crops on the split's textured scenes (the others have no furniture)
        textured = [a for sid in default_scene_ids(split) if sid.startswith("textured") for a in ("--scene", sid)]
        steps.append((f"datagen-{split}-object", ["datagen", "--out", ds[f"{split}-object"], "--split", split, "--goal", "object",
                                                  *textured, "--episodes", s.test, "--seed", 0, "--workers", workers,
                                                  "--resolution", s.resolution]))
    for seed in s.seeds:  # the view policy's own pretrain, finetuned on mixed goals: only the goals differ
        finetune("lvs-mixed", seed, "lvs", ds["val-mixed"], "--goal", "mixed")
    mixed = [ft("lvs-mixed", k) / "best" for k in s.seeds]
    view = [ft("lvs", k) / "best" for k in s.seeds]
    steps.append(("eval-objects", ["eval", "--dataset", ds["test-object"], "--out", ev / "objects", "--video", 2, "--method", "oracle",
                                   "--method", "ibvs", *method_args(view), *method_args(mixed)]))
    if s.corr_steps:  # the same on the estimator's maps (images only)
        c = r / "corr" / "best"
        steps.append(("eval-objects-rgb", ["eval", "--dataset", ds["test-object"], "--out", ev / "objects-rgb",
                                           *method_args(f"{p}@corr:{c}" for p in view + mixed), "--method", f"ibvs-corr:{c}-gtdepth@gain0.3"]))
    steps.append(("eval-objects-detector", ["eval", "--dataset", ds["test-object"], "--out", ev / "objects-detector", "--suite",
                                            "detector", "--method", "ibvs", *method_args(mixed)]))
    steps.append(("eval-objects-view", ["eval", "--dataset", ds["test"], "--out", ev / "objects-view", *method_args(mixed)]))  # view goals
    # the crop-heavy, wider recipe (docs/object-goals-history.md, "A wider network"): crops in half of the episodes, --coords --head-hidden 256
    for k, split, n, sd in (("train-mixed50", "train", 3 * s.train // 2, 3), ("val-mixed50", "val", 10 * s.val // 3, 0)):
        ds[k] = d / f"{k}-{s.resolution}"
        steps.append((f"datagen-{k}", ["datagen", "--out", ds[k], "--split", split, "--goal", "mixed", "--crop-share", 0.5,
                                       "--episodes", n, "--seed", sd, "--workers", workers, "--resolution", s.resolution]))
    for seed in s.seeds:
        pretrain("lvs-mixed50-ch", seed, "lvs", ds["train-mixed50"], ds["val-mixed50"], s.pretrain_steps,
                 "--coords", "--head-hidden", 256)
        finetune("lvs-mixed50-ch", seed, "lvs-mixed50-ch", ds["val-mixed50"], "--goal", "mixed", "--crop-share", 0.5)
    wide = [ft("lvs-mixed50-ch", k) / "best" for k in s.seeds]
    loops = [f"{p}@unloop" for p in wide]  # the test-time option chosen on val (eval-objects-ch-val)
    loops += [f"{p}@align@unloop" for p in wide]  # and in-place alignment on top (session 19), chosen against @unloop on val-object
    steps.append(("eval-objects-ch-val", ["eval", "--dataset", ds["val-mixed50"], "--out", ev / "objects-ch-val", *method_args(wide), *method_args(loops),
                                          *method_args(f"{p}@eps0.05" for p in wide)]))
    steps.append(("eval-objects-ch-val-object", ["eval", "--dataset", ds["val-object"], "--out", ev / "objects-ch-val-object",
                                                 *method_args(loops)]))
    steps.append(("eval-objects-ch", ["eval", "--dataset", ds["test-object"], "--out", ev / "objects-ch", "--video", 2, *method_args(wide),
                                      *method_args(loops)]))
    steps.append(("eval-objects-ch-view", ["eval", "--dataset", ds["test"], "--out", ev / "objects-ch-view", *method_args(wide), *method_args(loops)]))
    if s.corr_steps:  # images only (session 20): these GT-trained policies on the estimate, options chosen on the view val split
        c = r / "corr" / "best"
        est = [f"{p}@corr:{c}" for p in wide]
        steps.append(("eval-rgb-ch-val", ["eval", "--dataset", ds["val"], "--out", ev / "rgb-ch-val", *method_args(est),
                                          *method_args(f"{p}@{o}" for o in ("valid0.3", "fb4", "fb8") for p in est)]))
        steps.append(("eval-rgb-ch", ["eval", "--dataset", ds["test"], "--out", ev / "rgb-ch", "--video", 2, *method_args(est)]))
    for seed in s.seeds:  # a second finetune of each best/ with 3 in 4 crop goals (session 17), chosen against it on val
        finetune("lvs-mixed50-ch-more", seed, ft("lvs-mixed50-ch", seed) / "best", ds["val-mixed50"], "--goal", "mixed",
                 "--crop-share", 0.75, steps_n=s.finetune_steps // 2)
    more = [ft("lvs-mixed50-ch-more", k) / "best" for k in s.seeds]
    steps.append(("eval-objects-ch-more-val", ["eval", "--dataset", ds["val-mixed50"], "--out", ev / "objects-ch-more-val",
                                               *method_args(more), *method_args(f"{p}@unloop" for p in more)]))
    return [ft("lvs-mixed", k) for k in s.seeds] + [ft("lvs-mixed50-ch", k) for k in s.seeds]

