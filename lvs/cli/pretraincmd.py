"""``lvs pretrain``: the supervised models (the policy, the RGB baselines, the correspondence
estimator, the estimator tuned with the policy, and the pose regressor), one option list."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from lvs.corrnet import CorrConfig as CM
from lvs.errors import UserError
from train.configs import ModelConfig as M
from train.configs import PretrainConfig as P
from train.clearance import ClearanceConfig as CL
from train.configs import doc
from train.corrtrain import CorrTrainConfig as C
from train.jointtrain import JointConfig as J
from train.pose import PoseConfig as PM
from train.posetrain import PoseTrainConfig as PT

def pretrain(
    dataset: Annotated[Optional[Path], typer.Option(help=doc(P, "dataset") + " Not with --model pose, which samples fresh train-split pairs.")] = None,
    model: Annotated[str, typer.Option(help=doc(M, "name"))] = M.name,
    out: Annotated[Optional[Path], typer.Option(help="Run folder (rerun the same command to resume). Default: runs/pretrain-{model}; corr runs/corr; pose runs/pose.")] = None,
    steps: Annotated[Optional[int], typer.Option(help=doc(P, "steps") + f" Default {P.steps}; corr {C.steps}; pose {PT.steps} (round 0); --tune-corr {J.steps}.")] = None,
    batch_size: Annotated[Optional[int], typer.Option(help=doc(P, "batch_size") + f" Default {P.batch_size}; corr {C.batch_size}; pose {PT.batch_size}; --tune-corr {J.batch_size}.")] = None,
    lr: Annotated[Optional[float], typer.Option(help=doc(P, "lr") + f" Default {P.lr:g}; corr {C.lr:g} (AdamW); pose {PT.lr:g} (round 0, one-cycle); --tune-corr {J.lr:g} (the policy's).")] = None,
    lr_schedule: Annotated[str, typer.Option(help=doc(P, "lr_schedule"))] = P.lr_schedule,
    val: Annotated[Optional[Path], typer.Option(help=doc(P, "val"))] = None,
    device: Annotated[str, typer.Option(help=doc(P, "device"))] = P.device,
    seed: Annotated[int, typer.Option(help=doc(P, "seed"))] = P.seed,
    smooth: Annotated[int, typer.Option(help=doc(M, "smooth"))] = M.smooth,
    valid_mask: Annotated[bool, typer.Option(help=doc(M, "use_valid_mask"))] = M.use_valid_mask,
    augment: Annotated[bool, typer.Option(help=doc(P, "augment"))] = P.augment,
    eval_every: Annotated[Optional[int], typer.Option(help=doc(P, "eval_every") + f" Default {P.eval_every}; corr {C.eval_every}; --tune-corr {J.eval_every}.")] = None,
    checkpoint_every: Annotated[Optional[int], typer.Option(help=doc(P, "checkpoint_every") + f" Default {P.checkpoint_every}; corr {C.checkpoint_every}; --tune-corr {J.checkpoint_every}.")] = None,
    coords: Annotated[bool, typer.Option(help=doc(M, "coords"))] = M.coords,
    memory: Annotated[Optional[bool], typer.Option("--memory", help=doc(M, "memory"))] = M.memory,
    head_hidden: Annotated[int, typer.Option(help=doc(M, "head_hidden"))] = M.head_hidden,
    head_dropout: Annotated[float, typer.Option(help=doc(M, "head_dropout"))] = M.head_dropout,
    corr: Annotated[Optional[Path], typer.Option(help=doc(M, "corr"))] = None,
    corr_dim: Annotated[int, typer.Option(help="--model corr: " + doc(CM, "dim"))] = CM.dim,
    corr_layers: Annotated[int, typer.Option(help="--model corr: " + doc(CM, "layers"))] = CM.layers,
    dustbin: Annotated[bool, typer.Option(help="--model corr: " + doc(CM, "dustbin"))] = CM.dustbin,
    match_weight: Annotated[float, typer.Option(help="--model corr: " + doc(C, "match_weight"))] = C.match_weight,
    reverse: Annotated[float, typer.Option(help="--model corr: " + doc(C, "reverse"))] = C.reverse,
    extra_dataset: Annotated[Optional[list[Path]], typer.Option(help="Repeatable. " + doc(P, "extra"))] = None,
    grow: Annotated[int, typer.Option(help="--model corr: " + doc(C, "grow"))] = C.grow,
    init: Annotated[Optional[Path], typer.Option(help="--model corr: " + doc(C, "init") + " --tune-corr: " + doc(J, "init") + " --model pose: " + doc(PT, "init"))] = None,
    tune_corr: Annotated[bool, typer.Option("--tune-corr", help="Train the --init policy and its estimator together, end to end: the oracle's cross-entropy flows through the map into the estimator, beside the estimator's own loss (train/jointtrain.py). Writes a policy run whose corr/ is the tuned estimator.")] = False,
    corr_lr: Annotated[float, typer.Option(help="--tune-corr: " + doc(J, "corr_lr"))] = J.corr_lr,
    corr_weight: Annotated[float, typer.Option(help="--tune-corr: " + doc(J, "corr_weight"))] = J.corr_weight,
    pairs: Annotated[int, typer.Option(help="--model pose: " + doc(PT, "pairs"))] = PT.pairs,
    pairs_seed: Annotated[int, typer.Option(help="--model pose: " + doc(PT, "pairs_seed"))] = PT.pairs_seed,
    val_pairs: Annotated[int, typer.Option(help="--model pose: " + doc(PT, "val_pairs"))] = PT.val_pairs,
    rounds: Annotated[int, typer.Option(help="--model pose: " + doc(PT, "rounds"))] = PT.rounds,
    round_steps: Annotated[int, typer.Option(help="--model pose: " + doc(PT, "round_steps"))] = PT.round_steps,
    round_lr: Annotated[float, typer.Option(help="--model pose: " + doc(PT, "round_lr"))] = PT.round_lr,
    dagger_episodes: Annotated[int, typer.Option(help="--model pose: " + doc(PT, "dagger_episodes"))] = PT.dagger_episodes,
    dagger_servo: Annotated[str, typer.Option(help="--model pose: " + doc(PT, "servo"))] = PT.servo,
    pose_width: Annotated[int, typer.Option(help="--model pose: " + doc(PM, "width"))] = PM.width,
    pose_inputs: Annotated[str, typer.Option(help="--model pose: " + doc(PM, "inputs"))] = PM.inputs,
    clear_frames: Annotated[int, typer.Option(help="--model clearance: " + doc(CL, "frames"))] = CL.frames,
    clear_val_frames: Annotated[int, typer.Option(help="--model clearance: " + doc(CL, "val_frames"))] = CL.val_frames,
) -> None:
    """Train a model supervised on the oracle's actions (cross-entropy): the paper's perception module on the correspondence map (lvs) or a learned baseline on RGB; or, with --model corr, the dense correspondence estimator on the GT maps (RGB pairs in, the map out); or, with --model pose --corr CORR_RUN, a regressor of the goal's pose from the estimator's map, on exact labels and then by DAgger (train/posetrain.py; evaluate it with lvs eval --method RUN); or, with --model clearance, the free distance ahead along each action's heading from the current RGB image, on exact labels at random poses of the train scenes (train/clearance.py; a safety layer for any servo: lvs eval --method METHOD@safe:RUN). Rerun the same command to resume after an interruption."""
    pick = lambda given, default: default if given is None else given  # noqa: E731  (0 reaches the config's check)
    if model != "corr" and reverse != C.reverse:
        raise UserError(f"--reverse trains the correspondence estimator on pairs read backwards; use it with --model corr, not --model {model}")
    if model != "corr" and grow != C.grow:
        raise UserError(f"--grow appends transformer layers to a correspondence estimator; use it with --model corr --init CORR_RUN, not --model {model}")
    if model == "pose":
        if corr is None:
            raise UserError("--model pose reads a correspondence estimator's maps; give --corr CORR_RUN (an `lvs pretrain --model corr` run)")
        if dataset is not None or val is not None:
            raise UserError("--model pose samples fresh train-split pairs and monitors on val-split pairs; drop --dataset and --val "
                            "(choose its rounds with `lvs eval --method RUN/rounds/rK` on a val dataset)")
        given = [f"--{n}" for n, v, d in (("tune-corr", tune_corr, False), ("lr-schedule", lr_schedule, P.lr_schedule),
                                           ("augment", augment, P.augment), ("extra-dataset", extra_dataset or None, None),
                                           ("smooth", smooth, M.smooth), ("coords", coords, M.coords), ("memory", memory, M.memory),
                                           ("head-hidden", head_hidden, M.head_hidden), ("head-dropout", head_dropout, M.head_dropout),
                                           ("valid-mask", valid_mask, M.use_valid_mask), ("corr-dim", corr_dim, CM.dim),
                                           ("corr-layers", corr_layers, CM.layers), ("dustbin", dustbin, CM.dustbin),
                                           ("match-weight", match_weight, C.match_weight), ("corr-lr", corr_lr, J.corr_lr),
                                           ("corr-weight", corr_weight, J.corr_weight)) if v != d]
        if given:
            raise UserError(f"--model pose has its own network and schedule (--pose-width, --lr, --round-lr); drop {', '.join(given)}")
        from train.posetrain import run as run_pose

        if init is not None and (pose_width, pose_inputs, steps, lr) != (PM.width, PM.inputs, None, None):
            raise UserError("--init gives the pose regressor its network and its round 0; drop --pose-width, --pose-inputs, --steps and --lr")
        rollout = None
        if dagger_servo:
            from eval.methods import make_controller

            rollout = lambda r: make_controller(f"{r}{dagger_servo}", res)  # noqa: E731
        cfg = PT(corr=corr, out=out or PT.out, model=PM(width=pose_width, inputs=pose_inputs), pairs=pairs, pairs_seed=pairs_seed,
                 val_pairs=val_pairs, steps=pick(steps, PT.steps), rounds=rounds, round_steps=round_steps,
                 dagger_episodes=dagger_episodes, batch_size=pick(batch_size, PT.batch_size), lr=pick(lr, PT.lr),
                 round_lr=round_lr, device=device, seed=seed, eval_every=pick(eval_every, PT.eval_every),
                 checkpoint_every=pick(checkpoint_every, PT.checkpoint_every), init=init, servo=dagger_servo)
        res = cfg.model.resolution
        if rollout is not None:
            from eval.methods import check_pose_servo

            check_pose_servo(dagger_servo, res)  # a bad --dagger-servo stops here, before round 0 trains
        typer.echo(str(run_pose(cfg, rollout)))
        return
    if model == "clearance":
        given = [f"--{n}" for n, v, d in (("dataset", dataset, None), ("val", val, None), ("corr", corr, None), ("init", init, None),
                                           ("tune-corr", tune_corr, False), ("extra-dataset", extra_dataset or None, None),
                                           ("lr-schedule", lr_schedule, P.lr_schedule), ("augment", augment, P.augment),
                                           ("checkpoint-every", checkpoint_every, None)) if v != d]
        if given:
            raise UserError(f"--model clearance renders its own frames of the train and val scenes and has its own schedule "
                            f"(--clear-frames, --clear-val-frames, --steps, --lr); drop {', '.join(given)}")
        from train.clearance import run as run_clearance

        typer.echo(str(run_clearance(CL(out=out or CL.out, frames=clear_frames, val_frames=clear_val_frames, steps=pick(steps, CL.steps),
                                        batch_size=pick(batch_size, CL.batch_size), lr=pick(lr, CL.lr), seed=seed, device=device,
                                        eval_every=pick(eval_every, CL.eval_every)))))
        return
    if dataset is None:
        raise UserError(f"--model {model} trains on a dataset; give --dataset DIR (an `lvs datagen --split train` output)")
    if tune_corr:
        if init is None:
            raise UserError("--tune-corr needs --init: an `lvs pretrain --model lvs --corr CORR_RUN` run to tune with its estimator")
        given = [f"--{n}" for n, v, d in (("model", model, M.name), ("corr", corr, None), ("coords", coords, M.coords),
                                           ("head-hidden", head_hidden, M.head_hidden), ("smooth", smooth, M.smooth),
                                           ("memory", memory, M.memory), ("lr-schedule", lr_schedule, P.lr_schedule)) if v != d]
        if given:
            raise UserError(f"--tune-corr takes the network and its estimator from --init, and its schedule is cosine; drop {', '.join(given)}")
        from train.jointtrain import run as run_joint

        typer.echo(str(run_joint(J(init=init, dataset=dataset, out=out or J.out, steps=pick(steps, J.steps),
                                   batch_size=pick(batch_size, J.batch_size), lr=pick(lr, J.lr), corr_lr=corr_lr,
                                   corr_weight=corr_weight, val=val, device=device, seed=seed, augment=augment,
                                   eval_every=pick(eval_every, J.eval_every), checkpoint_every=pick(checkpoint_every, J.checkpoint_every),
                                   extra=list(extra_dataset or [])))))
        return
    if model == "corr":
        from train.corrtrain import run as run_corr

        typer.echo(str(run_corr(C(dataset=dataset, out=out or Path("runs/corr"), steps=pick(steps, C.steps), batch_size=pick(batch_size, C.batch_size),
                                  lr=pick(lr, C.lr), val=val, device=device, seed=seed, augment=augment, eval_every=pick(eval_every, C.eval_every),
                                  checkpoint_every=pick(checkpoint_every, C.checkpoint_every), match_weight=match_weight, reverse=reverse,
                                  model=CM(dim=corr_dim, layers=corr_layers, dustbin=dustbin), extra=list(extra_dataset or []),
                                  init=init, grow=grow))))
        return
    steps, batch_size, lr = pick(steps, P.steps), pick(batch_size, P.batch_size), pick(lr, P.lr)
    mcfg = M(name=model, smooth=smooth, use_valid_mask=valid_mask, coords=coords, memory=memory or None, head_hidden=head_hidden,
             head_dropout=head_dropout, corr=str(corr) if corr else None)
    cfg = P(dataset=dataset, model=mcfg, out=out or Path("runs") / f"pretrain-{model}", steps=steps, batch_size=batch_size,
            lr=lr, lr_schedule=lr_schedule, val=val, device=device, seed=seed, augment=augment, eval_every=pick(eval_every, P.eval_every),
            checkpoint_every=pick(checkpoint_every, P.checkpoint_every), extra=list(extra_dataset or []))
    from train.pretrain import run

    typer.echo(str(run(cfg)))
