"""`lvs pretrain --tune-corr`: the estimator and the policy trained together, end to end; the
differentiable map it trains through; the run it writes (a policy whose corr/ is the tuned
estimator) evaluated from RGB alone; resume; bad input."""

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from lvscli import lvs, one_line_exit2


@pytest.fixture(scope="module")
def rgb_policy(tiny_datasets, tmp_path_factory):
    """A tiny estimator and a policy pretrained on its maps: what --tune-corr starts from."""
    from lvs.corrnet import CorrConfig
    from train.corrtrain import CorrTrainConfig, run

    train, _ = tiny_datasets
    root = tmp_path_factory.mktemp("tune")
    corr = run(CorrTrainConfig(dataset=train, out=root / "corr", steps=2, batch_size=2, model=CorrConfig(dim=32, layers=1)))
    r = lvs("pretrain", "--dataset", train, "--corr", corr, "--coords", "--out", root / "pol", "--steps", 2, "--batch-size", 8)
    assert r.returncode == 0, r.stderr[-2000:]
    return corr, root / "pol"


def test_the_map_tensor_is_the_contract_map_and_passes_gradients_to_validity():
    from lvs.corrnet import map_tensor, to_map

    g = torch.Generator().manual_seed(0)
    out = {"flow": (torch.randn(2, 2, 16, 16, generator=g) * 9).requires_grad_(),
           "valid_logit": torch.randn(2, 1, 16, 16, generator=g).requires_grad_()}
    m = map_tensor(out, 64)
    np.testing.assert_array_equal(m.detach().permute(0, 2, 3, 1).numpy(), to_map(out, 64))  # exactly 0/1, zeros where invalid
    (m[:, 0].sum() + m[:, 2].sum()).backward()
    assert out["valid_logit"].grad.abs().sum() > 0 and out["flow"].grad.abs().sum() > 0  # straight through the threshold


def test_tune_corr_trains_both_resumes_and_servos_from_rgb(rgb_policy, tiny_datasets, tiny_val, tmp_path):
    corr, pol = rgb_policy
    train, test = tiny_datasets
    out = tmp_path / "joint"
    args = ("pretrain", "--tune-corr", "--init", pol, "--dataset", train, "--val", tiny_val, "--out", out,
            "--batch-size", 2, "--eval-every", 2, "--checkpoint-every", 2, "--corr-weight", 0)
    r = lvs(*args, "--steps", 2)
    assert r.returncode == 0, r.stderr[-2000:]
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["kind"] == "lvs-pretrain" and cfg["model"]["corr"] == str((out / "corr").resolve())
    assert json.loads((out / "corr" / "config.json").read_text())["kind"] == "lvs-corr"
    # with --corr-weight 0 only the policy's cross-entropy reaches the estimator, and it moves it
    before, after = load_file(str(corr / "model.safetensors")), load_file(str(out / "corr" / "model.safetensors"))
    assert before.keys() == after.keys() and any(not torch.equal(before[k], after[k]) for k in before)
    p0, p1 = load_file(str(pol / "model.safetensors")), load_file(str(out / "model.safetensors"))
    assert any(not torch.equal(p0[k], p1[k]) for k in p0)
    r = lvs(*args, "--steps", 4)  # extends the run from its checkpoint
    assert r.returncode == 0, r.stderr[-2000:]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    vals = [row["step"] for row in rows if "val_accuracy" in row]
    assert vals == [0, 2, 4] and all(0 <= row["val_accuracy"] <= 1 for row in rows if "val_accuracy" in row)
    assert [row["step"] for row in rows if "ce" in row] == [2, 4]
    # the run is a policy: eval drives it from RGB through its own tuned estimator
    r = lvs("eval", "--dataset", test, "--out", tmp_path / "ev", "--method", out, "--episodes", 1)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "joint@corr-corr" in (tmp_path / "ev" / "results.md").read_text()


def test_tune_corr_bad_input_is_one_line_and_writes_nothing(rgb_policy, tiny_datasets, tiny_val, tmp_path):
    _, pol = rgb_policy
    train, test = tiny_datasets
    gt = tmp_path / "gt"
    assert lvs("pretrain", "--dataset", train, "--out", gt, "--steps", 1, "--batch-size", 4).returncode == 0
    cases = [(("--dataset", train), "needs --init"),
             (("--init", gt, "--dataset", train), "--corr CORR_RUN"),  # a policy on the GT map has no estimator to tune
             (("--init", pol, "--dataset", train, "--val", test), "test-split"),
             (("--init", pol, "--dataset", tiny_val), "train split"),
             (("--init", pol, "--dataset", train, "--corr", pol), "drop --corr")]  # the estimator comes from --init
    for extra, msg in cases:
        assert msg in one_line_exit2(lvs("pretrain", "--tune-corr", *extra, "--out", tmp_path / "x", "--steps", 1))
        assert not (tmp_path / "x").exists()
