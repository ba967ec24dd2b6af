"""``lvs reproduce``: the paper's tables from nothing, as a list of ordinary ``lvs`` commands.

Each step is the command a user would type (``--dry-run`` prints them all). A step that finished is
recorded in ``OUT/reproduce-done.json`` and skipped on the next call; a step that was interrupted
is run again with the same command, which resumes it (datagen redoes only unfinished shards, the
training runs continue from their last checkpoint, an evaluation starts over). Rerun the same
``lvs reproduce`` command to continue where it stopped; ``--only GLOB`` runs some steps, and
``--redo GLOB`` runs finished ones again. Several processes may run side by side (one per core):
each step is locked while it runs (``OUT/.steps/NAME.lock``), a process skips a step another one
holds, a step that reads another step's ``--out`` waits while that one runs elsewhere, and the done
file is read again before every step and updated one step at a time.

What is chosen is chosen on the val split (``--val`` of every training run); the test split is only
scored, by ``lvs eval``, once per table. Every trained row has ``len(seeds)`` training seeds, which
``lvs report page`` groups (mean, spread, each seed's Wilson interval).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from fnmatch import fnmatch
from pathlib import Path
from typing import Annotated, Optional

import typer

from lvs.cli.reproduce_objects import method_args, object_steps
from lvs.cli.reproduce_dagger import dagger_steps
from lvs.proc import CORE_SHARE_ENV, cores_per_job, held_locks


@dataclass(frozen=True)
class Scale:
    train: int  # train episodes
    val: int
    test: int  # the benchmark test split (the tables)
    resolution: int
    pretrain_steps: int  # lvs
    baseline_steps: int  # siamese, locomotion, inverse-dynamics
    finetune_steps: int
    seeds: tuple = (0, 1, 2)
    baselines: tuple = ("siamese", "locomotion", "inverse-dynamics")
    # Table II: the paper's rewards with plain DQN (no success bonus, no oracle margin), beside the default
    rewards: tuple = (("dist-minimize", "polar"), ("progress", "polar"), ("progress", "pose"))
    noise: bool = True
    extra: tuple = ()  # further arguments of every finetune (tiny runs)
    eval_every: int = 1000
    corr_steps: int = 4000  # the correspondence estimator (images only: 0 skips that part)
    objects: bool = True  # object-crop goals: mixed-goal datasets, the mixed-goal policy, its evaluation
    pose_extra: tuple = ()  # further arguments of every pose-regressor run (tiny runs); with corr_steps only


SCALES = {
    # the README's tables: about 14 hours on the 2-core machine, every block included (see the README)
    "paper": Scale(train=800, val=60, test=300, resolution=128, pretrain_steps=1500, baseline_steps=800, finetune_steps=6000),
    # one session (about 2 hours, estimated): 200 train episodes, 400-step baselines, 2,000-update finetunes, no Table II reward runs, no noise figure, no images-only block
    "session": Scale(train=200, val=60, test=300, resolution=128, pretrain_steps=1500, baseline_steps=400,
                     finetune_steps=2000, rewards=(), noise=False, corr_steps=0, objects=False),
    # about 5 minutes: the machinery end to end (the slow test runs it)
    "smoke": Scale(train=6, val=3, test=3, resolution=64, pretrain_steps=3, baseline_steps=2, finetune_steps=20,
                   seeds=(0, 1), baselines=("siamese",), rewards=(), noise=False, eval_every=10, corr_steps=3,
                   extra=("--learning-starts", "128", "--buffer-size", "1000", "--workers", "0", "--no-compile"),
                   pose_extra=("--pairs", "16", "--val-pairs", "8", "--steps", "3", "--rounds", "1", "--round-steps", "2",
                               "--dagger-episodes", "1", "--batch-size", "8")),
}


def plan(out: Path, s: Scale, workers: int) -> list[tuple[str, list[str]]]:
    """(name, lvs arguments) of every step, in order."""
    d, r = out / "datasets", out / "runs"
    ds = {k: d / f"{k}-{s.resolution}" for k in ("train", "val", "test")}
    steps: list[tuple[str, list[str]]] = []
    for split, n, seed in (("train", s.train, 1), ("val", s.val, 0), ("test", s.test, 1)):
        steps.append((f"datagen-{split}", ["datagen", "--out", ds[split], "--split", split, "--episodes", n, "--seed", seed,
                                           "--workers", workers, "--resolution", s.resolution]))
    pre = lambda model, seed: r / f"pretrain-{model}-s{seed}"
    ft = lambda tag, seed: r / f"finetune-{tag}-s{seed}"

    def pretrain(tag: str, seed: int, model: str, train: Path, val: Path, n: int, *opt) -> None:
        """The step pretrain-TAG-sSEED: ``model`` on ``train``, chosen on ``val``."""
        steps.append((f"pretrain-{tag}-s{seed}", ["pretrain", "--dataset", train, "--val", val, "--model", model, *opt,
                                                  "--out", pre(tag, seed), "--steps", n, "--seed", seed, "--eval-every", max(n // 15, 1)]))

    def finetune(tag: str, seed: int, init: str | Path, val: Path, *opt, tail: list | tuple = (), steps_n: int | None = None) -> None:
        """The step finetune-TAG-sSEED: from pretrain-INIT-sSEED (or from the run folder ``init``, when it is a Path), chosen
        on ``val``, checkpointed at every val evaluation (``opt`` after --init, ``tail`` after the common options)."""
        start = init if isinstance(init, Path) else pre(init, seed)
        steps.append((f"finetune-{tag}-s{seed}", ["finetune", "--init", start, *opt, "--out", ft(tag, seed), "--val", val,
                                                  "--steps", steps_n or s.finetune_steps, "--seed", seed, "--eval-every", s.eval_every,
                                                  "--checkpoint-every", s.eval_every, *tail, *s.extra]))

    for model, n in (("lvs", s.pretrain_steps), *((b, s.baseline_steps) for b in s.baselines)):
        for seed in s.seeds:
            pretrain(model, seed, model, ds["train"], ds["val"], n)
    for tag, reward, distance in (("lvs", None, None), *((f"{rw}-{dist}", rw, dist) for rw, dist in s.rewards)):
        for seed in s.seeds:
            finetune(tag, seed, "lvs", ds["val"],
                     tail=(["--reward", reward, "--distance", distance, "--success-bonus", 0, "--oracle-margin", 0] if reward else []))
    ev = out / "eval"
    rgb: list = []  # images only: the estimator, the policy trained on its maps, and the table
    if s.corr_steps:
        corr = r / "corr" / "best"  # the estimator's weights chosen on val
        steps.append(("pretrain-corr", ["pretrain", "--model", "corr", "--dataset", ds["train"], "--val", ds["val"], "--out", r / "corr",
                                        "--steps", s.corr_steps, "--eval-every", max(s.corr_steps // 16, 1),
                                        "--checkpoint-every", max(s.corr_steps // 16, 1)]))
        steps.append(("eval-corr", ["eval", "--suite", "corr", "--dataset", ds["test"], "--out", ev / "corr", "--method", f"corr:{corr}"]))
        for seed in s.seeds:
            pretrain("lvs-rgb", seed, "lvs", ds["train"], ds["val"], s.pretrain_steps, "--corr", corr)
            finetune("lvs-rgb", seed, "lvs-rgb", ds["val"])
        rgb = [ft("lvs-rgb", k) for k in s.seeds] + [pre("lvs-rgb", k) for k in s.seeds]
        steps.append(("eval-rgb", ["eval", "--dataset", ds["test"], "--out", ev / "rgb", "--video", 2,
                                   *method_args([ft("lvs-rgb", k) / "best" for k in s.seeds]),
                                   *method_args([f"{ft('lvs', k) / 'best'}@corr:{corr}" for k in s.seeds]),  # GT-trained, on the estimate
                                   "--method", f"ibvs-corr:{corr}-gtdepth@gain0.3"]))  # gain chosen on val; (the policies on the GT map: table3)
        # depth-free PBVS on the estimate (K_beta chosen on val, README) and on the GT map
        steps.append(("eval-rgb-pbvs", ["eval", "--dataset", ds["test"], "--out", ev / "rgb-pbvs", "--video", 2,
                                        "--method", f"pbvs-corr:{corr}@kbeta-0.1@thr0.5", "--method", "pbvs"]))
        # the pose regressor on the estimate: round 0 and 2 DAgger rounds (the rounds chosen on val200, README), 3 seeds
        pose = [r / f"pose-s{k}" for k in s.seeds]
        for k, run in zip(s.seeds, pose):
            steps.append((f"pretrain-pose-s{k}", ["pretrain", "--model", "pose", "--corr", corr, "--out", run, "--seed", k, *s.pose_extra]))
        steps.append(("eval-rgb-pose", ["eval", "--dataset", ds["test"], "--out", ev / "rgb-pose", "--video", 2, *method_args(pose)]))
    # object-crop goals: a mixed-goal finetune per seed, scored beside the view-trained ones
    objects = object_steps(steps, s, d, r, ds, ev, workers, pretrain, finetune) if s.objects else []
    if s.objects and s.corr_steps:  # DAgger for the images-only policy, first driven by the wider mixed-goal seed 0 on the estimate
        rgb += dagger_steps(steps, s, d, r, ds, ev, workers, pretrain, corr,
                            f"{ft('lvs-mixed50-ch', 0) / 'best'}@corr:{corr}")
    best = [ft("lvs", k) / "best" for k in s.seeds]
    table1 = [pre(b, k) for b in ("lvs", *s.baselines) if b != "inverse-dynamics" for k in s.seeds]
    steps.append(("eval-table1", ["eval", "--dataset", ds["test"], "--out", ev / "table1", "--suite", "table1", *method_args(table1)]))
    table2 = [ft(t, k) for t in ("lvs", *(f"{a}-{b}" for a, b in s.rewards)) for k in s.seeds]
    steps.append(("eval-table2", ["eval", "--dataset", ds["test"], "--out", ev / "table2", "--suite", "table2",
                                  *method_args(r / "best" for r in table2), *method_args(table2)]))  # val-chosen, then each run's last checkpoint
    steps.append(("eval-table3", ["eval", "--dataset", ds["test"], "--out", ev / "table3", "--suite", "table3", *method_args(best),
                                  "--video", 2]))
    if s.noise:
        steps.append(("eval-noise", ["eval", "--dataset", ds["test"], "--out", ev / "noise", "--suite", "noise", *method_args(best)]))
    for k in s.seeds:  # the test curve of each seed's finetune: every snapshot it evaluated on val
        snaps = [ft("lvs", k) / "evals" / f"update-{u:07d}" for u in range(0, s.finetune_steps + 1, s.eval_every)]
        steps.append((f"eval-curves-s{k}", ["eval", "--dataset", ds["test"], "--out", ev / f"curves-s{k}", *method_args(snaps)]))
    runs = [pre(b, k) for b in ("lvs", *s.baselines) for k in s.seeds] + [ft(t, k) for t in ("lvs", *(f"{a}-{b}" for a, b in s.rewards))
                                                                          for k in s.seeds] + rgb
    evals = [ev / n for n in ("table1", "table2", "table3", *(("noise",) if s.noise else ()), *(f"curves-s{k}" for k in s.seeds),
                              *(("rgb", "rgb-pbvs", "rgb-pose") if s.corr_steps else ()))]
    if s.objects:
        evals += [ev / "objects-view", ev / "objects-ch-view", *((ev / "rgb-ch", ev / "rgb-dagger", ev / "rgb-tune") if s.corr_steps else ())]
    steps.append(("report", ["report", "page", *evals, *runs, *objects, "--out", out / "report", "--overwrite"]))
    if s.objects:  # the object-goal test set is another test set: a page of its own
        steps.append(("report-objects", ["report", "page", ev / "objects", ev / "objects-ch", ev / "objects-detector",
                                         *((ev / "objects-rgb",) if s.corr_steps else ()), ev / "objects-ch-val",
                                         ev / "objects-ch-val-object", *objects,
                                         "--out", out / "report-objects", "--overwrite"]))
    return [(name, [str(a) for a in args]) for name, args in steps]


def _read_done(done_file: Path) -> dict:
    return json.loads(done_file.read_text()) if done_file.exists() else {}


def _record(done_file: Path, scale: str, name: str, info: dict | None) -> None:
    """Record one step as finished (``info``) or not (None), keeping what other ``lvs reproduce``
    processes recorded meanwhile (the file is read again, and replaced atomically)."""
    done = _read_done(done_file)
    done.setdefault("scale", scale)
    steps = done.setdefault("steps", {})
    if info is None:
        steps.pop(name, None)
    else:
        steps[name] = info
    tmp = done_file.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(done, indent=1))
    tmp.replace(done_file)


@contextlib.contextmanager
def _step_lock(out: Path, name: str):
    """Yield whether this process holds step ``name`` (False: another process is running it)."""
    folder = out / ".steps"
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / f"{name}.lock", "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            yield False
            return
        yield True


def _same_dataset(args: list[str]) -> bool:
    """Whether the datagen step's --out already holds that dataset, complete (datagen refuses to redo it)."""
    a = dict(zip(args[1::2], args[2::2]))
    try:
        m = json.loads((Path(a["--out"]) / "meta" / "lvs.json").read_text())
    except (OSError, ValueError):
        return False
    return (m.get("split"), m.get("seed"), len(m.get("episodes", [])), m.get("resolution"), m.get("goal", "view")) == (
        a["--split"], int(a["--seed"]), int(a["--episodes"]), int(a["--resolution"]), a.get("--goal", "view"))


POLL_S = 10.0  # how often a process that waits for another one's step looks again


def _needs(steps: list[tuple[str, list[str]]]) -> dict[str, list[str]]:
    """For each step, the earlier steps whose ``--out`` it reads (a path argument, or one inside a method spec)."""
    outs: list[tuple[str, str]] = []
    needs = {}
    for name, args in steps:
        needs[name] = [n for n, p in outs if any(re.search(re.escape(p) + r"(?![\w-])", a) for a in args)]
        if "--out" in args:
            outs.append((name, args[args.index("--out") + 1]))
    return needs


def _step_threads(out: Path, names: list[str], name: str) -> int:
    """CPU threads for step ``name`` as it starts: this machine's cores shared with the steps other
    ``lvs reproduce`` processes are running now (two 2-thread torch learners on 2 cores ran 4.6x
    slower per update than two 1-thread ones: 1,130 against 245 ms). The training loops then
    follow the count as steps start and end beside them (``lvs.proc.share_cores``)."""
    return cores_per_job(1 + len(held_locks(out / ".steps") & (set(names) - {name})))


def _run_step(out: Path, done_file: Path, scale: str, name: str, args: list[str], tag: str, threads: int) -> None:
    if name.startswith("datagen-") and _same_dataset(args):
        typer.echo(f"{tag} {args[2]}: already there (same split, seed and episodes)", err=True)
        _record(done_file, scale, name, {"seconds": 0.0, "reused": True})
        return
    typer.echo(f"{tag} lvs {' '.join(args)}  [{threads} thread(s)]", err=True)
    if name.startswith("eval-"):
        args = [*args, "--overwrite"]  # an interrupted evaluation starts over
    t0 = time.perf_counter()
    env = dict(os.environ)
    if "OMP_NUM_THREADS" not in env:  # yours, if you set it; else a share that follows the running steps
        env.update({"OMP_NUM_THREADS": str(threads), CORE_SHARE_ENV: str(out / ".steps")})
    rc = subprocess.run([sys.executable, "-m", "lvs.cli.app", *args], env=env).returncode
    if rc != 0:
        typer.echo(f"lvs: reproduce step {name} failed (exit {rc}); fix what it said, then rerun the same command", err=True)
        raise typer.Exit(rc)
    _record(done_file, scale, name, {"seconds": round(time.perf_counter() - t0, 1)})


def reproduce(
    out: Annotated[Path, typer.Option(help="Folder for the datasets, runs, evaluations and the report.")] = Path("out/reproduce"),
    scale: Annotated[str, typer.Option(help="paper (the README's tables, ~7 h here, estimated), session (~2 h, estimated) or smoke (~26 min: the machinery end to end).")] = "paper",
    workers: Annotated[int, typer.Option(help="Datagen worker processes.")] = 2,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Print the commands and stop.")] = False,
    only: Annotated[Optional[list[str]], typer.Option(help="Run only the steps whose name matches this glob (repeatable), e.g. 'eval-*'; --dry-run lists the names.")] = None,
    redo: Annotated[Optional[list[str]], typer.Option(help="Run these finished steps again (a glob, repeatable), e.g. after a code change: an evaluation starts over; a finished training run stays as it is (remove its folder to train it again).")] = None,
) -> None:
    """Reproduce the paper's tables: datagen (train / val / test), the pretrains and finetunes with 3 seeds (chosen on val), the eval suites on the test split, and `lvs report page`. Rerun the same command to resume where it stopped."""
    from lvs.errors import UserError

    if scale not in SCALES:
        raise UserError(f"unknown --scale {scale!r}; use one of {', '.join(SCALES)}")
    steps = plan(out, SCALES[scale], workers)
    if only:
        steps = [st for st in steps if any(fnmatch(st[0], pat) for pat in only)]
        if not steps:
            raise UserError(f"--only {' '.join(only)} matches no step; `lvs reproduce --dry-run` lists them")
    done_file = out / "reproduce-done.json"
    done = _read_done(done_file)
    if done.get("scale", scale) != scale:
        raise UserError(f"{out} holds a --scale {done['scale']} reproduction; use that scale or another --out")
    again = [name for name, _ in steps if redo and any(fnmatch(name, pat) for pat in redo)]
    if redo and not again:
        raise UserError(f"--redo {' '.join(redo)} matches no step to run; `lvs reproduce --dry-run` lists them")
    if dry_run:
        for name, args in steps:
            mark = "[done] " if name in done.get("steps", {}) and name not in again else ""
            typer.echo(f"{mark}{name}: lvs {' '.join(args)}")
        return
    out.mkdir(parents=True, exist_ok=True)
    for name in again:
        _record(done_file, scale, name, None)
    every = plan(out, SCALES[scale], workers)
    needs = _needs(every)
    number = {name: i for i, (name, _) in enumerate(steps, 1)}
    said: set = set()  # what this process already said about a step (skipped, waiting)
    awaited: set = set()  # steps of other processes this one waited for
    while True:
        done = _read_done(done_file).get("steps", {})  # read again: another process may have run some
        ran, waiting = False, []
        for name, args in steps:
            if name in done:
                continue
            tag = f"[reproduce {number[name]}/{len(steps)}]"
            todo = [d for d in needs[name] if d not in done]
            held = held_locks(out / ".steps") if todo else set()  # the steps other processes are running now
            failed = [d for d in todo if d in awaited and d not in number and d not in held]
            if failed:
                raise UserError(f"step {failed[0]}, which {name} needs, stopped unfinished in another lvs reproduce process; "
                                f"rerun the same command to run it again")
            elsewhere = [d for d in todo if d not in number and d in held]  # being made by another process
            blocked = [d for d in todo if d in number] + elsewhere  # or still to be made here (waiting itself)
            if blocked:  # run what does not wait, then wait
                waiting.append(name)
                awaited.update(elsewhere)
                if name not in said:
                    typer.echo(f"{tag} {name}: waiting for {', '.join(blocked)}", err=True)
                    said.add(name)
                continue
            with _step_lock(out, name) as mine:
                if not mine:
                    if name not in said:
                        typer.echo(f"{tag} {name}: running in another lvs reproduce process; skipped", err=True)
                        said.add(name)
                    continue
                if name in _read_done(done_file).get("steps", {}):  # finished while we waited for the lock
                    continue
                _run_step(out, done_file, scale, name, args, tag, _step_threads(out, [n for n, _ in every], name))
            ran = True
            break  # start again from the first step: the done file may have changed meanwhile
        if ran:
            continue
        if not waiting:
            break
        time.sleep(POLL_S)
    done = _read_done(done_file)
    done.setdefault("steps", {})
    total = sum(v["seconds"] for v in done["steps"].values())
    page = out / "report" / "index.html"
    typer.echo(f"{page if page.exists() else out}  ({len(done['steps'])} steps done, {total / 60:.1f} min of step time)")
