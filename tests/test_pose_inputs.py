"""The pose regressor's readings (``lvs eval --method POSE_RUN@mirror``, ``--pose-inputs``, the
shipped regressors, the law's gains): real renders, the committed estimators and regressors, and
real training at small sizes. The run folder, DAgger and the servo options are ``test_pose``."""

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from lvs.errors import UserError
from lvscli import lvs
from test_pose import CORR, SMALL


def test_mirror_averages_the_reading_with_that_of_the_flipped_pair():
    """``RUN@mirror`` on real renders with the shipped regressor: the flipped estimate is the
    estimate of the flipped images (from the goal's kept features), the reading is the mean of the
    two as an ensemble's, and the mirrored pair reads as the mirror image of the pair."""
    import torch

    from eval.methods import make_controller
    from lvs.env import ServoNavEnv
    from train.pose import features

    ctrl = make_controller("models/pose-128@mirror@kbeta-0.1", 128)
    assert ctrl.mirror and ctrl.name.endswith("@mirror@kbeta-0.1") and not make_controller("models/pose-128", 128).mirror
    env = ServoNavEnv(scenes="val", resolution=128)
    try:
        obs, _ = env.reset(seed=3)
    finally:
        env.close()
    rgb, goal = obs["rgb"], obs["goal_rgb"]
    flip = lambda im: np.ascontiguousarray(im[:, ::-1])
    est = ctrl.estimator
    assert np.allclose(est.estimate(rgb, goal, flip=True), est.estimate(flip(rgb), flip(goal)), atol=1e-5)
    _, x = features(est, rgb, goal)
    _, xf = features(est, rgb, goal, flip=True)
    (a, _), (af, _), (am, pm) = ctrl.read(x), ctrl.read(xf), ctrl.read(x, xf)
    with torch.no_grad():
        o, of = ctrl.net(x[None])[0], ctrl.net(xf[None])[0]
    mean = (o + of * torch.tensor([-1.0, 1, -1, 1, 1])) / 2
    assert math.isclose(am, math.atan2(mean[0], mean[1]), abs_tol=1e-5) and math.isclose(pm, math.atan2(mean[2], mean[3]), abs_tol=1e-5)
    assert min(a, -af) - 1e-6 <= am <= max(a, -af) + 1e-6 and abs(a - -af) > 1e-4  # between the two, which differ
    am2, pm2 = ctrl.read(xf, x)  # the flipped pair, mirror-augmented: the mirror image of the reading
    assert math.isclose(am2, -am, abs_tol=1e-5) and math.isclose(pm2, -pm, abs_tol=1e-5)
    ctrl.reset(None)
    assert 0 <= ctrl.act(obs, {}) < 7 and ctrl.last_pose == (am, pm)


def test_mirror_passes_on_a_second_thread_give_the_same_maps_and_actions(monkeypatch):
    """The flipped side of ``@mirror`` (its estimator pass and regressor read) and the clearance
    check of ``@safe`` run beside the plain side on a second thread where there is a core for it
    (``lvs.proc.mirror_thread``): on real renders the maps, the inputs, the readings, the free
    distances and the actions equal those of the same work done in line, bit for bit."""
    import torch

    from eval.methods import make_controller
    from lvs.env import ServoNavEnv
    from lvs.proc import MIRROR_THREAD_ENV, mirror_thread
    from train.pose import features, mirror_mean, read_mirrored

    env = ServoNavEnv(scenes="val", resolution=128)
    try:
        obs, _ = env.reset(seed=5)
        frames = [obs]
        for a in (3, 5, 1):
            frames.append(env.step(a)[0])
    finally:
        env.close()
    ctrl = make_controller("models/pose-128@mirror@keep0.2@safe:models/clearance-128", 128)
    est, threads = ctrl.estimator, torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        runs = {}
        for flag in ("0", "1"):
            monkeypatch.setenv(MIRROR_THREAD_ENV, flag)
            assert (mirror_thread() is None) == (flag == "0" or len(os.sched_getaffinity(0)) < 2)
            ctrl.reset(None)
            runs[flag] = ([ctrl.act(o, {}) for o in frames], ctrl.last_input.clone(), ctrl.last_pose,
                          est.estimate(frames[-1]["rgb"], frames[-1]["goal_rgb"], mirror=True), ctrl.last_free.copy())
        assert runs["0"][0] == runs["1"][0] and torch.equal(runs["0"][1], runs["1"][1]) and runs["0"][2] == runs["1"][2]
        assert np.array_equal(runs["0"][3], runs["1"][3]) and np.array_equal(runs["0"][4], runs["1"][4])
        rgb, goal = frames[1]["rgb"], frames[1]["goal_rgb"]
        forward = ctrl.inner._forward
        cmap, x, o = read_mirrored(est, forward, rgb, goal)  # two features() calls and reads, side by side
        assert np.array_equal(cmap, features(est, rgb, goal)[0]) and torch.equal(x, features(est, rgb, goal)[1])
        with torch.no_grad():
            assert torch.equal(o, mirror_mean(forward(x[None]), forward(features(est, rgb, goal, flip=True)[1][None])))
    finally:
        torch.set_num_threads(threads)


def trains_through_dagger(tmp_path, monkeypatch, inputs: str, channels: int) -> None:
    """A small CLI run with ``--pose-inputs inputs`` through one DAgger round: its pairs, cached under
    their own name, and its visited states have ``channels`` input channels."""
    monkeypatch.setenv("LVS_CACHE", str(tmp_path / "cache"))
    run = tmp_path / inputs
    r = lvs("pretrain", "--out", run, "--rounds", 1, "--pose-inputs", inputs, *SMALL)
    assert r.returncode == 0, r.stderr
    assert json.loads((run / "config.json").read_text())["model"]["inputs"] == inputs
    assert np.load(run / "dagger" / "d1.npz")["x"].shape[1] == channels
    cached = list((tmp_path / "cache" / "pose-pairs").glob("*.npz"))
    assert cached and all(p.name.endswith(f"-{inputs}.npz") for p in cached)
    assert all(np.load(p)["x"].shape[1] == channels for p in cached)


def test_native_inputs_read_the_estimators_own_output_and_train_through_dagger(tmp_path, monkeypatch):
    import torch

    from lvs.estimator import Estimator
    from lvs.env import ServoNavEnv
    from train.pose import features, mirrored, native, pooled, targets

    env = ServoNavEnv(scenes="train", resolution=128)
    obs, _ = env.reset(seed=4)
    env.close()
    est = Estimator(CORR, 128)
    cmap, x = features(est, obs["rgb"], obs["goal_rgb"], "native")
    assert x.shape == (7, 32, 32) and torch.allclose(x[:3], pooled(cmap[None])[0])
    out = est.last_output
    # at 128 the estimator's 1/4 output is already 32x32: the offsets are its own, unthresholded, scaled as the map's
    assert torch.allclose(x[3:5], out["flow"][0] / 32) and torch.allclose(x[5], torch.sigmoid(out["valid_logit"][0, 0]))
    assert 0 < float(x[6].min()) and float(x[6].max()) <= 1 and native(out, 128).shape == (1, 4, 32, 32)
    # where the threshold keeps a whole cell the pooled map and the raw offsets agree within a pixel (the map is upsampled
    # bilinearly, then pooled); elsewhere only the raw ones carry an offset
    kept = x[2] == 1
    assert kept.any() and torch.allclose(x[0][kept], x[3][kept], atol=1 / 32)
    xm, _ = mirrored(x[None], targets(np.zeros((1, 3))))
    assert torch.equal(xm[0, 3], -x[3].flip(-1)) and torch.equal(xm[0, 0], -x[0].flip(-1)) and torch.equal(xm[0, 5], x[5].flip(-1))
    trains_through_dagger(tmp_path, monkeypatch, "native", 7)


def test_rgb_inputs_carry_both_images_mirror_and_recolour_them_as_pairs(tmp_path, monkeypatch):
    import torch

    from lvs.estimator import Estimator
    from lvs.env import ServoNavEnv
    from train.pose import features, mirrored, pooled, recoloured, targets

    env = ServoNavEnv(scenes="train", resolution=128)
    obs, _ = env.reset(seed=5)
    env.close()
    cmap, x = features(Estimator(CORR, 128), obs["rgb"], obs["goal_rgb"], "rgb")
    assert x.shape == (9, 32, 32) and torch.allclose(x[:3], pooled(cmap[None])[0])
    # each image's 4x4 block means, in [-0.5, 0.5], the current image first
    blocks = obs["rgb"].astype(np.float64).reshape(32, 4, 32, 4, 3).mean((1, 3)) / 255 - 0.5
    gblocks = obs["goal_rgb"].astype(np.float64).reshape(32, 4, 32, 4, 3).mean((1, 3)) / 255 - 0.5
    assert np.allclose(x[3:6].permute(1, 2, 0).numpy(), blocks, atol=1e-5) and np.allclose(x[6:].permute(1, 2, 0).numpy(), gblocks, atol=1e-5)
    xm, _ = mirrored(x[None], targets(np.zeros((1, 3))))
    assert torch.equal(xm[0, 0], -x[0].flip(-1)) and torch.equal(xm[0, 3:], x[3:].flip(-1))  # images are flipped, never negated
    xb = torch.stack([x, xm[0]])
    rc = recoloured(xb, np.array([[2, 0, 1], [0, 1, 2]]))
    assert torch.equal(rc[0, :3], x[:3]) and torch.equal(rc[0, 3], x[5]) and torch.equal(rc[0, 6], x[8]) and torch.equal(rc[0, 7], x[6])
    assert torch.equal(rc[1], xm[0]) and torch.equal(recoloured(xb[:, :3], np.zeros((2, 3), int)), xb[:, :3])  # map inputs pass
    trains_through_dagger(tmp_path, monkeypatch, "rgb", 9)


def test_every_shipped_pose_regressor_loads_with_the_estimator_it_was_trained_on():
    """Each ``models/pose-128*`` folder names its estimator relative to itself (``../corr-128-…``),
    that estimator's weights are the ones the run was trained on (``identity.estimator``, the hash
    of its files), and the folder drives as an ``lvs eval`` method on a real render."""
    from eval.methods import make_controller
    from lvs.env import ServoNavEnv
    from lvs.geometry import NUM_ACTIONS
    from train.posedata import estimator_key

    root = Path(__file__).resolve().parents[1]
    runs = sorted((root / "models").glob("pose-128*"))
    assert {"pose-128", "pose-128-s6", "pose-128-ft3-s0", "pose-128-ft3-s2", "pose-128-ft4-s0", "pose-128-ft4-s2"} <= {r.name for r in runs}
    env = ServoNavEnv(scenes="val", resolution=128)
    try:
        obs, _ = env.reset(seed=5)
    finally:
        env.close()
    for run in runs:
        cfg = json.loads((run / "config.json").read_text())
        corr = cfg["model"]["corr"]
        assert corr.startswith("../corr-128"), (run.name, corr)
        trained_on = root / cfg["identity"]["corr"]
        assert (run / corr).resolve() == trained_on.resolve(), run.name
        assert estimator_key(trained_on) == cfg["identity"]["estimator"], f"{run.name}: its estimator was retrained since"
        ctrl = make_controller(str(run.relative_to(root)), 128)
        assert Path(ctrl.estimator.run).resolve() == trained_on.resolve()
        assert ctrl.act(obs, {}) in range(NUM_ACTIONS), run.name


def test_kalpha_scales_the_bearing_term_of_the_steering_law():
    """``RUN@kalphaK``: the unicycle law's gain on the regressor's bearing (the regressor shrinks
    bearings toward 0: ``val_alpha_slope`` 0.68 for ``models/pose-128-ft3-s0``)."""
    from eval.methods import make_controller
    from lvs.geometry import HEADING_OFFSETS, nearest_action, unicycle_command

    plain, strong = make_controller("models/pose-128", 128), make_controller("models/pose-128@kalpha2", 128)
    assert plain.k_alpha == 1.0 and strong.k_alpha == 2.0 and strong.name.endswith("@kalpha2")
    alpha, psi = math.radians(12), math.radians(5)
    for ctrl, k in ((plain, 1.0), (strong, 2.0)):
        turn = unicycle_command((0.0, 0.0, 0.0), (math.cos(alpha), math.sin(alpha), psi), k_alpha=k)[1]
        assert ctrl.steer(alpha, psi) == nearest_action(turn)
    assert HEADING_OFFSETS[strong.steer(alpha, psi)] > HEADING_OFFSETS[plain.steer(alpha, psi)]
    with pytest.raises(UserError, match="@kalpha must be positive"):
        make_controller("models/pose-128@kalpha0", 128)


def test_corr_option_points_every_regressor_at_another_estimator(tmp_path):
    """``RUN@corr:CORR_RUN`` reads CORR_RUN's maps: the same reading as a copy of RUN whose config
    names CORR_RUN, one estimate shared by an ensemble's members, and a clear error for a folder
    that is missing or not an estimator."""
    import shutil

    from eval.methods import make_controller
    from lvs.env import ServoNavEnv

    a, c = Path("models/pose-128"), tmp_path / "c"  # trained on models/corr-128-ft2's maps
    shutil.copytree(a, c)
    cfg = json.loads((c / "config.json").read_text())
    cfg["model"]["corr"] = str(Path(CORR).resolve())
    (c / "config.json").write_text(json.dumps(cfg))
    over = make_controller(f"{a}@corr:{CORR}@mirror", 128)
    assert over.estimator.run == Path(CORR) and over.name == "pose-128@corr:corr-128-ft@mirror"
    env = ServoNavEnv(scenes="val", resolution=128)
    try:
        obs, _ = env.reset(seed=3)
    finally:
        env.close()
    copy = make_controller(f"{c}@mirror", 128)
    assert over.act(obs, {}) == copy.act(obs, {}) and over.last_pose == pytest.approx(copy.last_pose, abs=1e-6)
    trained = make_controller(str(a), 128).estimator.run  # without the option: the estimator it was trained on
    assert trained.resolve() == Path("models/corr-128-ft2").resolve()
    both = make_controller(f"{a}+{c}@corr:{CORR}", 128)
    assert len(both.readers) == 1 and both.estimator.run == Path(CORR)
    for method, msg in ((f"{a}@corr:{tmp_path / 'none'}", "needs an existing estimator"), (f"{a}@corr:", "needs an existing estimator"),
                        (f"{a}@corr:{a}", "not a correspondence estimator")):
        with pytest.raises(UserError, match=msg):
            make_controller(method, 128)
    from eval.methods import check_pose_servo

    with pytest.raises(UserError, match="give that estimator as --corr"):  # DAgger rolls out on the maps it trains on
        check_pose_servo(f"@mirror@corr:{CORR}", 128)
