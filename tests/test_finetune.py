"""lvs finetune: the replay buffer, a short real DQN run from a tiny pretrain run (kill -9, resume,
reload, eval), the bad inputs, and (opt-in, slow) test success rising through finetuning."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from lvscli import lvs, one_line_exit2


def test_replay_buffer_links_next_frames_per_stream_and_wraps():
    from train.replay import ReplayBuffer

    buf = ReplayBuffer(8, {"x": ((1,), np.float32)}, streams=2)  # 4 slots per stream
    ob = lambda v: {"x": np.array([v], np.float32)}
    # stream 0: episode 10 -> 11 -> 12 (terminal); stream 1: 20 -> 21 (timeout, not terminal)
    buf.start(ob(10), 0)
    buf.start(ob(20), 1)
    buf.add(1, 0.5, False, ob(11), 0)
    buf.add(2, 0.25, False, ob(21), 1)
    buf.add(3, 1.0, True, ob(12), 0)
    assert buf.transitions() == 3
    cur, act, rew, term, nxt = buf.sample(np.random.default_rng(0), 200)
    pairs = {(int(c), int(n), int(a), bool(t)) for c, n, a, t in zip(cur["x"][:, 0], nxt["x"][:, 0], act, term)}
    assert pairs == {(10, 11, 1, False), (11, 12, 3, True), (20, 21, 2, False)}
    g = buf.episode_returns(0.5)
    assert g[0] == pytest.approx(0.5 + 0.5 * 1.0) and g[1] == pytest.approx(1.0) and g[4] == pytest.approx(0.25)
    # stream 0 wraps: a new episode overwrites its oldest frames, never stream 1's
    buf.start(ob(13), 0)
    buf.add(4, 0.0, False, ob(14), 0)
    cur, act, rew, term, nxt = buf.sample(np.random.default_rng(1), 300)
    pairs = {(int(c), int(n)) for c, n in zip(cur["x"][:, 0], nxt["x"][:, 0])}
    # 14 overwrote 10 (slot 0): 10 -> 11 is gone, 13 -> 14 wraps from the last slot to the first
    assert pairs == {(11, 12), (13, 14), (20, 21)}


def test_finetune_from_pretrain_kill_resume_reload_and_eval(tiny_datasets, tiny_val, tmp_path):
    import torch

    from train.models import load_model
    from train.pretrain import PretrainConfig, run as pretrain

    train, test = tiny_datasets
    init = pretrain(PretrainConfig(dataset=train, model="lvs", out=tmp_path / "pre", steps=6, batch_size=16,
                                   checkpoint_every=6))
    out = tmp_path / "ft"
    args = [sys.executable, "-m", "lvs.cli.app", "finetune", "--init", str(init), "--out", str(out), "--steps", "300",
            "--val", str(tiny_val), "--scene", "textured_0000", "--scene", "corridor_0000", "--batch-size", "32",
            "--learning-starts", "64", "--buffer-size", "2000", "--eval-every", "150", "--checkpoint-every", "50",
            "--no-compile", "--threads", "1"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 600
    while time.time() < deadline and not (out / "checkpoints" / "update-0000100").exists() and proc.poll() is None:
        time.sleep(0.1)
    assert proc.poll() is None, proc.stderr.read()[-2000:]
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    killed = max(int(p.name.split("-")[1]) for p in (out / "checkpoints").glob("update-*[0-9]"))
    assert 100 <= killed < 300
    before = json.loads((out / "checkpoints" / f"update-{killed:07d}" / "state.json").read_text())
    r = subprocess.run(args, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    state = json.loads((out / "checkpoints" / "update-0000300" / "state.json").read_text())
    assert state["updates"] == 300
    # counters continue: the resumed run refills the buffer (64 env steps) and goes on from `killed`
    assert state["env_steps"] >= before["env_steps"] + 63 + (300 - killed)  # the 64th refill step also updates
    assert state["episodes"] > before["episodes"]
    rows = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    evals = [r_ for r_ in rows if "eval_success_rate" in r_]
    assert evals[0]["updates"] == 0 and evals[-1]["updates"] == 300  # before finetune, and the last
    assert any("q_scale" in r_ for r_ in rows)
    eps = [r_["epsilon"] for r_ in rows if "epsilon" in r_]
    assert all(a >= b for a, b in zip(eps, eps[1:]))  # epsilon keeps decaying across the resume
    assert (out / "learning_curve.png").stat().st_size > 1000
    assert (out / "best" / "model.safetensors").exists()
    # every evaluated policy is kept (the test curves), the starting one included; best/ is the first
    # evaluation with the highest val success, so the pretrained start competes too
    snaps = sorted(p.name for p in (out / "evals").iterdir())
    assert snaps[0] == "update-0000000" and snaps[-1] == "update-0000300" and "update-0000150" in snaps
    best_at = json.loads((out / "best" / "config.json").read_text())["best_updates"]
    top = max(e["eval_success_rate"] for e in evals)
    assert best_at == next(e["updates"] for e in evals if e["eval_success_rate"] == top)
    assert (out / "qnet.safetensors").exists() and (out / "checkpoints" / "update-0000300" / "target.safetensors").exists()
    assert json.loads((out / "config.json").read_text())["kind"] == "lvs-finetune"
    # the run's model reloads to bit-identical outputs of its last checkpoint
    a, b = load_model(out), load_model(out / "checkpoints" / "update-0000300")
    x = torch.randn(2, 3, 64, 64)
    assert torch.equal(a(x), b(x))
    # and evaluates through lvs eval like any policy
    res = tmp_path / "res"
    r = lvs("eval", "--dataset", test, "--out", res, "--method", out, "--method", f"{out}/best")
    assert r.returncode == 0, r.stderr[-2000:]
    methods = json.loads((res / "results.json").read_text())["methods"]
    assert set(methods) == {"ft", "ft-best"} and all(m["episodes"] == 3 for m in methods.values())


def test_finetune_bad_inputs(tiny_datasets, tmp_path):
    train, test = tiny_datasets
    one_line_exit2(lvs("finetune", "--init", tmp_path / "missing", "--out", tmp_path / "a"), "does not exist")
    one_line_exit2(lvs("finetune", "--init", train, "--out", tmp_path / "b"), "not a run directory")
    ev = tmp_path / "evalrun"
    ev.mkdir()
    (ev / "config.json").write_text(json.dumps({"kind": "lvs-eval"}))
    one_line_exit2(lvs("finetune", "--init", ev, "--out", tmp_path / "c"), "not an lvs pretrain or finetune run")
    from train.pretrain import PretrainConfig, run as pretrain

    init = pretrain(PretrainConfig(dataset=train, model="lvs", out=tmp_path / "pre", steps=2, batch_size=8, checkpoint_every=2))
    one_line_exit2(lvs("finetune", "--init", init, "--out", tmp_path / "d", "--resolution", "128"), "resolution")
    loco = pretrain(PretrainConfig(dataset=train, model="locomotion", out=tmp_path / "loco", steps=1, batch_size=4, checkpoint_every=1))
    one_line_exit2(lvs("finetune", "--init", loco, "--out", tmp_path / "e"), "locomotion")
    one_line_exit2(lvs("finetune", "--out", tmp_path / "f"), "--init RUN")
    one_line_exit2(lvs("finetune", "--model", "lvs", "--out", tmp_path / "g", "--reward", "bogus"), "--reward")
    # a 128x128 test set for a 64x64 policy
    from datagen.generate import DatagenConfig, run as datagen

    t128 = datagen(DatagenConfig(out=tmp_path / "t128", split="test", episodes=1, seed=0, resolution=128, shard_size=1))
    one_line_exit2(lvs("finetune", "--init", init, "--out", tmp_path / "h", "--val", t128), "resolution")
    # nothing is chosen on the test split
    line = one_line_exit2(lvs("finetune", "--init", init, "--out", tmp_path / "i", "--val", test), "test-split")
    assert "--split val" in line and not (tmp_path / "i").exists()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    one_line_exit2(lvs("finetune", "--init", init, "--out", mine), "other files")
    assert (mine / "notes.txt").read_text() == "keep"


@pytest.mark.slow
def test_finetune_raises_test_success_over_the_pretrained_policy(tmp_path):
    """A weak pretrained policy (few supervised steps on a small train set) finetuned online: the
    greedy policy's success on held-out val-split episodes rises."""
    from datagen.generate import DatagenConfig, run as datagen
    from train.pretrain import PretrainConfig, run as pretrain

    train = datagen(DatagenConfig(out=tmp_path / "train", split="train", episodes=30, seed=3, resolution=64, workers=2))
    test = datagen(DatagenConfig(out=tmp_path / "val", split="val", episodes=30, seed=3, resolution=64, workers=2))
    init = pretrain(PretrainConfig(dataset=train, model="lvs", out=tmp_path / "pre", steps=60, batch_size=64,
                                   checkpoint_every=60))
    out = tmp_path / "ft"
    r = lvs("finetune", "--init", init, "--out", out, "--steps", "4000", "--val", test, "--eval-every", "1000",
            "--checkpoint-every", "1000", "--learning-starts", "500", "--lr", "1e-4", "--threads", "1", timeout=3600)
    assert r.returncode == 0, r.stderr[-2000:]
    evals = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines() if "eval_success_rate" in l]
    first, last = evals[0]["eval_success_rate"], evals[-1]["eval_success_rate"]
    assert last > first, [e["eval_success_rate"] for e in evals]


def _short_finetune(init, out, *extra):
    return lvs("finetune", "--init", init, "--out", out, "--steps", "8", "--batch-size", "16", "--learning-starts", "32",
               "--buffer-size", "200", "--scene", "textured_0000", "--workers", "0", "--no-compile", "--threads", "1",
               *extra)


@pytest.mark.parametrize("option", ["coords", "memory"])
def test_finetune_of_a_coords_hidden_head_run_trains_and_evaluates(tiny_datasets, tiny_val, tmp_path, option):
    """The Q-network reads the policy's own features: a --coords run's encoder gets its 5 channels,
    a --memory run's its 8 (the held map stacked, kept per env worker and stored in the replay)."""
    from train.configs import ModelConfig
    from train.pretrain import PretrainConfig, run as pretrain

    train, test = tiny_datasets
    init = pretrain(PretrainConfig(dataset=train, model=ModelConfig(coords=True, head_hidden=16, memory=option == "memory" or None),
                                   out=tmp_path / "pre", steps=4, batch_size=8, checkpoint_every=4))
    out = tmp_path / "ft"
    r = _short_finetune(init, out, "--val", tiny_val, "--eval-every", "8")
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((out / "checkpoints" / "update-0000008" / "state.json").read_text())["updates"] == 8
    model = json.loads((out / "config.json").read_text())["model"]
    assert model["coords"] is True and bool(model["memory"]) == (option == "memory")
    res = tmp_path / "res"
    r = lvs("eval", "--dataset", test, "--out", res, "--method", out)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((res / "results.json").read_text())["methods"]["ft"]["episodes"] == 3


def test_finetune_evaluates_with_the_val_datasets_own_step_limit(tiny_datasets, tiny_val, tmp_path):
    """`lvs eval` and the finetune's periodic evaluation both end an episode at the dataset's
    max_steps (here 3), not at the training episodes' --max-steps (50)."""
    import shutil

    from train.pretrain import PretrainConfig, run as pretrain

    train, test = tiny_datasets
    short = tmp_path / "val-3steps"
    shutil.copytree(tiny_val, short)
    meta = json.loads((short / "meta" / "lvs.json").read_text())
    meta["max_steps"] = 3
    (short / "meta" / "lvs.json").write_text(json.dumps(meta))
    init = pretrain(PretrainConfig(dataset=train, model="lvs", out=tmp_path / "pre", steps=2, batch_size=8, checkpoint_every=2))
    out = tmp_path / "ft"
    r = _short_finetune(init, out, "--val", short, "--eval-every", "8")
    assert r.returncode == 0, r.stderr[-2000:]
    evals = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines() if "eval_steps" in l]
    assert len(evals) == 2 and all(e["eval_steps"] <= 3 for e in evals), evals
    res = tmp_path / "res"
    assert lvs("eval", "--dataset", short, "--out", res, "--method", out).returncode == 0
    assert json.loads((res / "results.json").read_text())["methods"]["ft"]["steps"] <= 3


def test_oracle_margin_loss_is_zero_only_where_the_expert_leads_by_the_margin():
    import torch

    from train.dqn import oracle_margin_loss

    q = torch.tensor([[0.0, 0.5, 0.2], [0.3, 0.0, 0.0]])
    expert = torch.tensor([1, 1])
    # row 0: the expert's action leads by 0.3 >= 0.1 -> 0; row 1: max(0.3 + 0.1, 0 + 0, 0 + 0.1) - 0 = 0.4
    assert float(oracle_margin_loss(q, expert, 0.1)) == pytest.approx(0.2)
    q.requires_grad_(True)
    oracle_margin_loss(q, expert, 0.1).backward()
    assert q.grad[0].abs().sum() == 0 and q.grad[1, 1] < 0 < q.grad[1, 0]
