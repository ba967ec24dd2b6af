"""``lvs eval --compile``: torch.compile of the servo's networks gives the eager networks' maps and
actions, compiles nothing during a step, and without a C++ compiler stops with one line."""

import json
import subprocess
import sys

import numpy as np
import torch
import pytest

from lvs.estimator import Estimator
from train.data import TrainData
from lvscli import lvs


@pytest.mark.slow
def test_compiled_servo_networks_act_as_eager_ones_and_lvs_eval_records_it(corr_run, tiny_datasets, tmp_path, monkeypatch):
    """torch.compile of the servo's networks (``lvs eval --compile``): the estimator's maps equal eager
    ones up to float rounding (plain, cached-goal and flipped estimates); a guarded pose servo picks
    the same actions, mirrored too, and compiles nothing during its steps; the eval records the option."""
    data = TrainData.load(tiny_datasets[0])
    eager, fast = Estimator(corr_run, data.resolution), Estimator(corr_run, data.resolution, compile=True)
    assert fast.compiled and not eager.compiled
    from torch import _dynamo

    # room for many compiled estimators in one process (TorchDynamo's default, 8 graphs per function
    # over all instances, let the fifth estimator of an lvs benchmark run fall back to eager)
    assert _dynamo.config.recompile_limit >= 64
    rgb, goal = data.rgb[:3], data.goal_rgb[data.goal_of[:3]]
    for flip in (False, True):
        a = np.stack([eager.estimate(r, g, flip=flip) for r, g in zip(rgb, goal)])
        with _dynamo.config.patch(error_on_recompile=True):  # compiled on inputs laid out as a step's: no compile in a step
            b = np.stack([fast.estimate(r, g, flip=flip) for r, g in zip(rgb, goal)])
        same = a[..., 2] == b[..., 2]
        assert same.mean() > 0.999  # a pixel exactly at the validity threshold may flip
        np.testing.assert_allclose(b[..., :2][same], a[..., :2][same], atol=1e-2)
    # the pose regressor and the clearance check compile under LVS_COMPILE, and act as eager ones do
    from lvs.proc import COMPILE_ENV
    from train.clearance import ClearanceModel, build as build_clearance
    from train.safe import SafeController
    from train.pose import PoseConfig, build as build_pose
    from train.poseservo import PoseController

    torch.manual_seed(0)
    net, guard = build_pose(PoseConfig(resolution=data.resolution)).eval(), build_clearance(ClearanceModel(resolution=data.resolution)).eval()
    slow_ctrl = SafeController(PoseController(net, estimator=eager), guard, clear=1.0)
    monkeypatch.setenv(COMPILE_ENV, "1")
    fast_ctrl = SafeController(PoseController(net, estimator=Estimator(corr_run, data.resolution, compile=True)), guard, clear=1.0)
    monkeypatch.delenv(COMPILE_ENV)
    assert fast_ctrl._forward is not guard and fast_ctrl.inner._forward is not net
    # the weights are frozen into each graph: a second regressor of other weights, compiled in the
    # same process, reads with its own (not the first's)
    from lvs.proc import compiled
    from train.pose import CELLS

    other = build_pose(PoseConfig(resolution=data.resolution)).eval()
    x = torch.randn(1, 3, CELLS, CELLS)
    with torch.no_grad():
        assert (other(x) - net(x)).abs().max() > 1e-2
        for n in (net, other):
            np.testing.assert_allclose(compiled(n, torch.zeros(1, 3, CELLS, CELLS), what="a regressor")(x), n(x), atol=1e-5)
    # from the first step on, mirrored too, with the flipped side and the check on the second core
    # where there is one: no network compiles during a step (compiled() made both graphs a step
    # calls, on inputs laid out as a step's; a compile beside a running network breaks it)
    with _dynamo.config.patch(error_on_recompile=True):
        for r, g in zip(rgb, goal):
            acts = [c.act({"rgb": r, "goal_rgb": g}, {}) for c in (slow_ctrl, fast_ctrl)]
            assert acts[0] == acts[1]
            np.testing.assert_allclose(fast_ctrl.last_free, slow_ctrl.last_free, atol=1e-4)
            np.testing.assert_allclose(fast_ctrl.last_pose, slow_ctrl.last_pose, atol=1e-3)
        slow_ctrl.inner.mirror = fast_ctrl.inner.mirror = True
        for r, g in zip(rgb, goal):
            acts = [c.act({"rgb": r, "goal_rgb": g}, {}) for c in (slow_ctrl, fast_ctrl)]
            assert acts[0] == acts[1]
            np.testing.assert_allclose(fast_ctrl.last_free, slow_ctrl.last_free, atol=1e-4)
            np.testing.assert_allclose(fast_ctrl.last_pose, slow_ctrl.last_pose, atol=1e-3)
    _, test = tiny_datasets
    out = tmp_path / "ev"
    r = lvs("eval", "--dataset", test, "--out", out, "--episodes", 1, "--compile", "--method", f"ibvs-corr:{corr_run}-gtdepth")
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "results.json").read_text())["compile"] is True and "compiling the estimator" in r.stderr


def test_compile_without_a_cpp_compiler_is_one_line_and_exit_2(corr_run, tiny_datasets, tmp_path):
    import os

    _, test = tiny_datasets
    env = {**os.environ, "CXX": str(tmp_path / "no-such-g++"), "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "inductor")}
    r = subprocess.run([sys.executable, "-m", "lvs.cli.app", "eval", "--dataset", str(test), "--out", str(tmp_path / "ev"),
                        "--episodes", "1", "--compile", "--method", f"ibvs-corr:{corr_run}-gtdepth"],
                       capture_output=True, text=True, env=env)
    errors = [line for line in r.stderr.splitlines() if line.startswith("lvs: error")]
    assert r.returncode == 2 and len(errors) == 1 and "--compile" in errors[0] and "C++ compiler" in errors[0], r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "ev").exists()
