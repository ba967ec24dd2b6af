import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch

from train.data import TrainData, model_inputs
from train.models import MAP_SIZE, MODEL_NAMES, ModelConfig, Perception, build_model, load_model, save_model
from train.pretrain import PretrainConfig, run
from lvscli import lvs, one_line_exit2


@pytest.mark.parametrize("res,pools", [(256, 3), (128, 2), (64, 1)])
def test_perception_gives_16x16_map(res, pools):
    p = Perception(3, res)
    assert sum(isinstance(m, torch.nn.MaxPool2d) for m in p.net) == pools
    assert p.net(torch.zeros(2, 3, res, res)).shape == (2, 1, MAP_SIZE, MAP_SIZE)


@pytest.mark.parametrize("name,extra", [(n, {}) for n in MODEL_NAMES] + [("lvs", {"coords": True, "head_hidden": 64, "head_dropout": 0.2}),
                                                                          ("lvs", {"memory": True, "coords": True})])
def test_overfits_a_fixed_batch_and_reloads_bit_identical(tiny_datasets, tmp_path, name, extra):
    train, _ = tiny_datasets
    data = TrainData.load(train)
    cfg = ModelConfig(name=name, resolution=data.resolution, **extra)
    torch.manual_seed(0)
    model = build_model(cfg)
    idx = data.indices(name)[:32]
    x = model_inputs(data, idx, cfg)
    y = torch.from_numpy(data.action[idx])
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss = torch.nn.functional.cross_entropy(model(*x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses[::8]
    model.eval()
    save_model(model, tmp_path / "m")
    again = load_model(tmp_path / "m")
    with torch.no_grad():
        assert torch.equal(model(*x), again(*x))
    assert again.cfg == cfg


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_pretrain_run_writes_the_run_directory(tiny_datasets, tiny_val, tmp_path, name):
    train, _ = tiny_datasets
    out = run(PretrainConfig(dataset=train, val=tiny_val, model=name, out=tmp_path / name, steps=6, batch_size=16,
                             eval_every=3, checkpoint_every=3))
    assert (out / "model.safetensors").exists() and (out / "config.json").exists()
    lines = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    assert any("val_accuracy" in l for l in lines) and any("loss" in l for l in lines)
    assert all(0.0 <= l["val_accuracy_mirror_tta"] <= 1.0 for l in lines if "val_accuracy" in l)
    assert (out / "checkpoints" / "step-0000006").exists()
    assert list((out / "tb").iterdir())
    m = load_model(out)
    assert m.cfg.name == name


def test_resume_after_kill_continues_from_last_checkpoint(tiny_datasets, tmp_path):
    train, _ = tiny_datasets
    out = tmp_path / "run"
    args = [sys.executable, "-m", "lvs.cli.app", "pretrain", "--dataset", str(train), "--out", str(out),
            "--steps", "60", "--batch-size", "16", "--checkpoint-every", "10"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and not (out / "checkpoints" / "step-0000020").exists():
        time.sleep(0.1)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = sorted(p.name for p in (out / "checkpoints").glob("step-*[0-9]"))
    assert done, "no checkpoint before the kill"
    last = int(done[-1].split("-")[1])
    assert last < 60
    r = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    # every logged step once, in order: the rows the killed run wrote after its last checkpoint
    # were dropped and written again by the resumed run
    assert [l["step"] for l in lines if "loss" in l] == list(range(10, 61, 10))
    assert json.loads((out / "checkpoints" / "step-0000060" / "state.json").read_text())["step"] == 60


def test_bad_inputs(tiny_datasets, tmp_path):
    train, test = tiny_datasets
    one_line_exit2(lvs("pretrain", "--dataset", tmp_path / "nope", "--out", tmp_path / "r1"), "does not exist")
    foreign = tmp_path / "foreign"
    (foreign / "meta").mkdir(parents=True)
    (foreign / "meta" / "info.json").write_text("{}")
    one_line_exit2(lvs("pretrain", "--dataset", foreign, "--out", tmp_path / "r2"), "not an lvs dataset")
    one_line_exit2(lvs("pretrain", "--dataset", train, "--model", "resnet", "--out", tmp_path / "r3"), "--model")
    # resolution mismatch between train and val
    meta_path = test / "meta" / "lvs.json"
    other = tmp_path / "test256"
    shutil.copytree(test, other)
    m = json.loads(meta_path.read_text())
    m["resolution"] = 256
    (other / "meta" / "lvs.json").write_text(json.dumps(m))
    one_line_exit2(lvs("pretrain", "--dataset", train, "--val", other, "--out", tmp_path / "r4"), "resolution")
    # nothing is chosen on the test split
    line = one_line_exit2(lvs("pretrain", "--dataset", train, "--val", test, "--out", tmp_path / "r6"), "test-split")
    assert "--split val" in line and not (tmp_path / "r6").exists()
    # corrupt checkpoint
    out = tmp_path / "r5"
    r = lvs("pretrain", "--dataset", train, "--out", out, "--steps", "4", "--batch-size", "8", "--checkpoint-every", "2")
    assert r.returncode == 0, r.stderr[-1000:]
    (out / "checkpoints" / "step-0000004" / "model.safetensors").write_bytes(b"garbage")
    one_line_exit2(lvs("pretrain", "--dataset", train, "--out", out, "--steps", "8", "--batch-size", "8",
                       "--checkpoint-every", "2"), "corrupt")


def test_nan_loss_stops_cleanly_and_keeps_last_checkpoint(tiny_datasets, tmp_path):
    train, _ = tiny_datasets
    out = tmp_path / "nan"
    r = lvs("pretrain", "--dataset", train, "--out", out, "--steps", "50", "--batch-size", "8",
            "--checkpoint-every", "1", "--lr", "1e30")
    assert r.returncode == 3, r.stderr[-1000:]
    assert "Traceback" not in r.stderr and "kept the checkpoint" in r.stderr
    cks = sorted((out / "checkpoints").glob("step-*[0-9]"))
    assert cks
    m = load_model(cks[-1])
    assert all(torch.isfinite(p).all() for p in m.parameters())


def test_a_run_written_before_an_option_existed_still_resumes(tmp_path):
    """A run's identity from before a new (unset) option was added matches the new identity; a real
    change of settings still stops with one line naming the option."""
    from lvs.errors import UserError
    from train.rundir import prepare_run_dir

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"kind": "k", "identity": {"lr": 0.1, "model": {"name": "lvs"}}}))
    assert prepare_run_dir(run, "k", {"lr": 0.1, "model": {"name": "lvs", "corr": None}, "init": None}, "pretrain") is True
    with pytest.raises(UserError, match="--lr 0.1 there, 0.2 now"):
        prepare_run_dir(run, "k", {"lr": 0.2, "model": {"name": "lvs"}}, "pretrain")
    with pytest.raises(UserError, match="--model"):
        prepare_run_dir(run, "k", {"lr": 0.1, "model": {"name": "lvs", "corr": "runs/corr"}}, "pretrain")


def test_memory_input_offline_is_what_the_policy_holds_online(tiny_datasets):
    """--memory's held map: for every frame of the real training data, the last earlier frame of
    its episode whose map saw the target (zeros before one did), exactly what ``HeldMap`` gives when
    the episode's maps arrive one step at a time - including across a frame whose map is empty."""
    import numpy as np

    from train.inputs import HeldMap, mirror

    train, _ = tiny_datasets
    data = TrainData.load(train)
    ep0 = np.nonzero(data.episode == data.episode[0])[0]
    assert len(ep0) >= 3
    data.corr[ep0[1]] = 0  # the target leaves the view for one step
    cfg = ModelConfig(name="lvs", resolution=data.resolution, memory=True)
    assert cfg.inputs == ("correspondence", "held_correspondence") and cfg.in_channels == 6
    idx = np.arange(len(data))
    x = model_inputs(data, idx, cfg)[0]
    assert x.shape[1] == 6
    held = HeldMap()
    for i in idx:
        if i == 0 or data.episode[i] != data.episode[i - 1]:
            held.reset()
        want = held.step(data.corr[i])
        np.testing.assert_allclose(x[i, 3:5].numpy(), want[..., :2].transpose(2, 0, 1) / data.resolution, rtol=1e-3, atol=1e-6)
        np.testing.assert_array_equal(x[i, 5].numpy(), want[..., 2])
    assert not x[ep0[0], 3:].any()  # an episode's first frame holds nothing
    assert torch.equal(x[ep0[2], 3:], x[ep0[0], :3])  # across the empty map: the frame before it
    m, _ = mirror([x[:4]], torch.zeros(4, dtype=torch.long), np.ones(4, bool), cfg)
    assert torch.equal(m[0][:, [0, 3]], -x[:4, [0, 3]].flip(3))  # du of both maps negated
    assert torch.equal(m[0][:, [1, 2, 4, 5]], x[:4, [1, 2, 4, 5]].flip(3))
