"""`lvs reproduce --scale smoke`: every step for real at a tiny size, then a rerun that redoes nothing."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from lvscli import lvs, one_line_exit2

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_reproduce_smoke_end_to_end_and_resume(tmp_path):
    out = tmp_path / "rep"
    r = lvs("reproduce", "--scale", "smoke", "--out", out)
    assert r.returncode == 0, r.stderr[-3000:]
    done = json.loads((out / "reproduce-done.json").read_text())
    plan = lvs("reproduce", "--scale", "smoke", "--out", out, "--dry-run").stdout.splitlines()
    assert len(done["steps"]) == len(plan) and all(line.startswith("[done] ") and ": lvs " in line for line in plan)
    md = (out / "report" / "README.md").read_text()
    for title in ("## Table I:", "## Table II:", "## Table III:", "(curves-s0)", "(curves-s1)"):
        assert title in md
    # two seeds of each trained row are grouped into one row (finetunes of each seed's own pretrain too)
    for label in ("pretrain-lvs", "pretrain-siamese", "finetune-lvs/best"):
        assert any(line.startswith(f"| {label} |") and "| 2 |" in line for line in md.splitlines()), label
    # the object-goal block: its own page (another test set), the mixed-goal policy grouped over seeds
    objects = (out / "report-objects" / "README.md").read_text()
    assert "object reached" in objects and "test-object-64" in objects
    assert any(line.startswith("| finetune-lvs-mixed/best |") and "| 2 |" in line for line in objects.splitlines())
    assert "objects-view" in md
    assert "rgb-pbvs" in md and "pbvs-corr:" in md  # the depth-free PBVS on the estimate
    assert "rgb-dagger" in md and (out / "datasets" / "train-drv4-64").exists()  # the images-only DAgger rounds
    assert "rgb-tune" in md and (out / "runs" / "tune-lvs-rgb-drv4-s1" / "corr" / "model.safetensors").exists()  # tuned together
    again = lvs("reproduce", "--scale", "smoke", "--out", out)
    assert again.returncode == 0 and "[reproduce" not in again.stderr  # nothing redone


def test_reproduce_bad_input(tmp_path):
    r = lvs("reproduce", "--scale", "huge", "--out", tmp_path / "x")
    one_line_exit2(r, "--scale")
    assert not (tmp_path / "x").exists()
    r = lvs("reproduce", "--scale", "paper", "--out", tmp_path / "x", "--dry-run")
    assert r.returncode == 0 and len(r.stdout.splitlines()) > 20 and not (tmp_path / "x").exists()
    r = lvs("reproduce", "--out", tmp_path / "x", "--only", "nothing-*")
    one_line_exit2(r, "--only")
    assert not (tmp_path / "x").exists()


def test_reproduce_steps_are_locked_and_redo_runs_finished_ones_again(tmp_path):
    import fcntl

    out = tmp_path / "rep"
    (out / ".steps").mkdir(parents=True)
    (out / "reproduce-done.json").write_text(json.dumps({"scale": "smoke", "steps": {"datagen-train": {"seconds": 1.0}}}))
    with open(out / ".steps" / "datagen-val.lock", "w") as held:  # another process is running datagen-val
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        r = lvs("reproduce", "--scale", "smoke", "--out", out, "--only", "datagen-val")
    assert r.returncode == 0 and "running in another lvs reproduce process; skipped" in r.stderr, r.stderr[-2000:]
    done = json.loads((out / "reproduce-done.json").read_text())
    assert list(done["steps"]) == ["datagen-train"] and not (out / "datasets" / "val-64").exists()
    listed = lvs("reproduce", "--scale", "smoke", "--out", out, "--only", "datagen-train", "--dry-run").stdout
    assert listed.startswith("[done] datagen-train:")
    listed = lvs("reproduce", "--scale", "smoke", "--out", out, "--only", "datagen-train", "--redo", "datagen-*", "--dry-run").stdout
    assert listed.startswith("datagen-train:")
    r = lvs("reproduce", "--scale", "smoke", "--out", out, "--redo", "nothing-*")
    one_line_exit2(r, "--redo")
    assert json.loads((out / "reproduce-done.json").read_text()) == done  # nothing changed by the refusals


def test_reproduce_waits_for_a_step_it_needs_that_another_process_is_running(tmp_path):
    """Two lanes side by side: the one that needs datagen-train's output waits for it instead of
    starting the pretrain on a half-written dataset, and stops with one line if that step ends unfinished."""
    import fcntl
    import time

    from lvs.cli.reproduce import SCALES, _needs, plan

    needs = _needs(plan(tmp_path, SCALES["paper"], 2))
    assert needs["pretrain-lvs-s1"] == ["datagen-train", "datagen-val"]
    assert needs["finetune-progress-pose-s2"] == ["datagen-val", "pretrain-lvs-s2"]
    assert "pretrain-corr" in needs["eval-rgb"] and "finetune-lvs-s0" in needs["eval-table2"]
    assert needs["finetune-lvs-mixed50-ch-s1"] == ["datagen-val-mixed50", "pretrain-lvs-mixed50-ch-s1"]
    assert {f"finetune-lvs-mixed50-ch-s{k}" for k in range(3)} <= set(needs["eval-objects-ch"])
    out = tmp_path / "rep"
    (out / ".steps").mkdir(parents=True)
    held = open(out / ".steps" / "datagen-train.lock", "w")  # another process is making the train split
    fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
    lane = subprocess.Popen([sys.executable, "-m", "lvs.cli.app", "reproduce", "--scale", "smoke", "--out", str(out), "--only",
                             "pretrain-lvs-s0", "--only", "finetune-lvs-s0"], stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    first = lane.stderr.readline()
    assert "pretrain-lvs-s0: waiting for datagen-train" in first, first
    second = lane.stderr.readline()  # its own next step needs the pretrain it has not run yet
    assert "finetune-lvs-s0: waiting for pretrain-lvs-s0" in second, second
    time.sleep(1.0)
    assert lane.poll() is None and not (out / "runs").exists()  # still waiting; nothing started
    held.close()  # that process ends without finishing datagen-train
    rest = lane.stderr.read()
    assert lane.wait(timeout=60) == 2 and "datagen-train, which pretrain-lvs-s0 needs, stopped unfinished" in rest, rest
    assert not (out / "runs").exists() and not (out / "reproduce-done.json").exists()


def test_reproduce_shares_the_cores_with_the_steps_other_processes_are_running(tmp_path):
    import fcntl

    from lvs.cli.reproduce import _step_threads

    names = ["datagen-train", "pretrain-lvs-s0", "pretrain-lvs-s1"]
    cores = os.cpu_count() or 1
    assert _step_threads(tmp_path, names, "pretrain-lvs-s0") == cores  # alone: every core
    (tmp_path / ".steps").mkdir()
    with open(tmp_path / ".steps" / "pretrain-lvs-s1.lock", "w") as held:  # another lane trains seed 1
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert _step_threads(tmp_path, names, "pretrain-lvs-s0") == max(1, cores // 2)
        assert _step_threads(tmp_path, names, "pretrain-lvs-s1") == cores  # its own lock does not count


def test_a_training_step_follows_the_steps_that_start_and_end_beside_it(tiny_datasets, tmp_path, monkeypatch):
    """A step that started alone with every core gives one back when a second starts beside it
    (``lvs.proc.share_cores``, called by the training loops), read from the held locks without
    taking them."""
    import fcntl

    import torch

    from lvs.proc import CORE_SHARE_ENV, held_locks, share_cores
    from train.pretrain import PretrainConfig, run

    cores, before = os.cpu_count() or 1, torch.get_num_threads()
    steps = tmp_path / ".steps"
    steps.mkdir()
    monkeypatch.setenv(CORE_SHARE_ENV, str(steps))
    mine = open(steps / "pretrain-lvs-s0.lock", "w")
    fcntl.flock(mine, fcntl.LOCK_EX | fcntl.LOCK_NB)  # lvs reproduce holds the step it runs
    (steps / "pretrain-lvs-s1.lock").touch()  # a step nobody runs
    try:
        assert held_locks(steps) == {"pretrain-lvs-s0"}
        assert share_cores() == cores and torch.get_num_threads() == cores  # alone
        with open(steps / "pretrain-lvs-s1.lock", "w") as other:  # another lane starts seed 1
            fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
            assert held_locks(steps) == {"pretrain-lvs-s0", "pretrain-lvs-s1"}
            train, _ = tiny_datasets
            run(PretrainConfig(dataset=train, model="lvs", out=tmp_path / "run", steps=10, batch_size=8))
            assert torch.get_num_threads() == max(1, cores // 2)  # the loop gave the core back
        assert share_cores() == cores  # the other step ended: every core again
    finally:
        mine.close()
        torch.set_num_threads(before)
    monkeypatch.delenv(CORE_SHARE_ENV)
    assert share_cores() is None  # outside lvs reproduce nothing changes
