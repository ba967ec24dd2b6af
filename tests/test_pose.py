"""The learned pose regressor (``lvs pretrain --model pose``): real renders, the committed estimator
``models/corr-128-ft``, real training at small sizes, and the eval method ``RUN``."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lvs.errors import UserError
from lvscli import lvs, one_line_exit2

CORR = "models/corr-128-ft"
SMALL = ("--model", "pose", "--corr", CORR, "--pairs", 24, "--val-pairs", 8, "--steps", 6, "--round-steps", 4, "--dagger-episodes", 1,
         "--batch-size", 8, "--eval-every", 3, "--checkpoint-every", 2, "--pose-width", 8)


@pytest.fixture(scope="module")
def pose_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pose") / "pose"
    r = lvs("pretrain", "--out", out, "--rounds", 0, *SMALL)
    assert r.returncode == 0, r.stderr
    return out


def test_targets_follow_the_geometry_and_the_mirror_flips_them_consistently():
    import torch

    from lvs.geometry import polar_errors, wrap
    from train.pose import angles, mirrored, pooled, pose_targets, targets

    pose, goal = (1.0, 2.0, 0.3), (2.0, 2.5, -0.4)
    a, p, r = pose_targets(pose, goal)
    assert math.isclose(a, wrap(math.atan2(0.5, 1.0) - 0.3)) and math.isclose(p, -0.7) and math.isclose(r, math.hypot(1, 0.5))
    assert math.isclose(a, polar_errors(pose, goal)[1])
    m = np.random.default_rng(0).normal(size=(2, 128, 128, 3)).astype(np.float32)
    flipped = m[:, :, ::-1].copy()
    flipped[..., 0] *= -1  # a mirrored pair's map: u flipped, du negated
    y = targets(np.array([[a, p, r], [-0.2, 1.0, 0.5]]))
    xm, ym = mirrored(pooled(m), y)
    assert torch.allclose(xm, pooled(flipped), atol=1e-5)
    am, pm = angles(ym)
    assert np.allclose(am, [-a, 0.2], atol=1e-5) and np.allclose(pm, [-p, -1.0], atol=1e-5) and torch.equal(ym[:, 4], y[:, 4])


def test_pairs_are_deterministic_and_resume_exactly_whatever_the_chunks(tmp_path, monkeypatch):
    from train import posedata

    monkeypatch.setenv("LVS_CACHE", str(tmp_path / "a"))
    a = np.load(posedata.first_frames("train", 7, 3, CORR, 128, chunk=3))
    monkeypatch.setenv("LVS_CACHE", str(tmp_path / "b"))
    path = posedata.first_frames("train", 7, 3, CORR, 128, chunk=2)
    b = np.load(path)
    # an interrupted run: only its first chunk was saved; the rerun resumes from the sampler's saved state
    monkeypatch.setenv("LVS_CACHE", str(tmp_path / "c"))
    parts = (tmp_path / "c" / path.relative_to(tmp_path / "b")).with_suffix(".parts")
    parts.mkdir(parents=True)
    first = a["x"][:2], a["pose"][:2]
    import json as js

    rng = np.random.default_rng(3)
    from lvs.env import ServoNavEnv

    env = ServoNavEnv(scenes="train", resolution=128)
    eps = [env.sample_episode(rng) for _ in range(2)]
    env.close()
    np.savez(parts / "chunk-0000.npz", x=first[0], pose=first[1], rng=np.array(js.dumps(rng.bit_generator.state)))
    (parts / "chunk-0001.npz.tmp99.npz").write_bytes(b"half")  # a write killed midway (old and new temporary names)
    (parts / ".tmp99-chunk-0001.npz").write_bytes(b"half")
    c = np.load(posedata.first_frames("train", 7, 3, CORR, 128, chunk=2))
    for other in (b, c):
        assert np.array_equal(a["x"], other["x"]) and np.array_equal(a["pose"], other["pose"])
    from train.pose import pose_targets

    assert np.allclose(a["pose"][:2], [pose_targets(e.start_pose, e.goal_pose) for e in eps], atol=1e-6)
    assert a["x"].shape == (7, 3, 32, 32) and a["x"].dtype == np.float16 and not parts.exists()


def test_seeds_started_together_build_the_pairs_once(tmp_path):
    import os

    code = ("import sys; from train.posedata import first_frames; "
            f"print(first_frames('train', 4, 9, {CORR!r}, 128, chunk=2))")
    env = {**os.environ, "LVS_CACHE": str(tmp_path)}
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate() for p in procs]
    assert all(p.returncode == 0 for p in procs), [e for _, e in outs]
    assert outs[0][0] == outs[1][0] and np.load(outs[0][0].strip())["x"].shape == (4, 3, 32, 32)
    assert sum("pose pairs" in e for _, e in outs) == 1  # one built them, the other waited for its file


def test_run_folder_extends_by_dagger_and_resumes_exactly(pose_run):
    from safetensors.torch import load_file

    cfg = json.loads((pose_run / "config.json").read_text())
    assert cfg["kind"] == "lvs-pose" and cfg["model"]["corr"] == CORR and cfg["round"] == 0
    r = lvs("pretrain", "--out", pose_run, "--rounds", 1, *SMALL)
    assert r.returncode == 0, r.stderr
    rows = [json.loads(x) for x in (pose_run / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in rows if "loss" in x] == [6, 10] and any("dagger_states" in x for x in rows)
    assert any("val_alpha_median_deg" in x for x in rows) and (pose_run / "dagger" / "d1.npz").exists()
    w1 = load_file(str(pose_run / "rounds" / "r1" / "model.safetensors"))
    assert json.loads((pose_run / "config.json").read_text())["round"] == 1
    # killed after round 1's step 2: its final checkpoint and folder never written; the rerun gives the same weights
    import shutil

    shutil.rmtree(pose_run / "rounds" / "r1")
    shutil.rmtree(pose_run / "checkpoints" / "r1-0000004")
    r = lvs("pretrain", "--out", pose_run, "--rounds", 1, *SMALL)
    assert r.returncode == 0, r.stderr
    assert "2/4" in r.stderr.split("pose round 1")[1][:80]  # it resumed from step 2, not from the start
    w2 = load_file(str(pose_run / "rounds" / "r1" / "model.safetensors"))
    assert all(np.array_equal(w1[k].numpy(), w2[k].numpy()) for k in w1)
    steps = [json.loads(x)["step"] for x in (pose_run / "metrics.jsonl").read_text().splitlines() if "loss" in json.loads(x)]
    assert steps == [6, 10]  # each step logged once


def test_init_and_dagger_servo_drive_the_deployed_servo_from_given_weights(pose_run, tmp_path):
    """--init makes round 0 the given regressor; --dagger-servo drives each DAgger round with the options
    (here the odometry memory and the clearance check), and its states are what round 1 learns from."""
    from safetensors.numpy import load_file

    small = list(SMALL[:-2])  # the network and round 0 come from --init
    assert SMALL[-2] == "--pose-width" and small[2:4] == ["--corr", CORR]
    i = small.index("--steps")
    del small[i : i + 2]
    out = tmp_path / "ds"
    servo = "@keep0.2@reach0.2@search8@safe:models/clearance-128@clear0.4"
    r = lvs("pretrain", "--out", out, "--rounds", 1, "--init", pose_run, "--dagger-servo", servo, "--seed", 3, *small)
    assert r.returncode == 0, r.stderr
    w0, init = load_file(str(out / "rounds" / "r0" / "model.safetensors")), load_file(str(pose_run / "model.safetensors"))
    assert w0.keys() == init.keys() and all(np.array_equal(w0[k], init[k]) for k in w0)
    assert any(not np.array_equal(w0[k], v) for k, v in load_file(str(out / "model.safetensors")).items())
    ident = json.loads((out / "config.json").read_text())["identity"]
    assert ident["servo"] == servo and ident["init"] == str(pose_run.resolve()) and ident["model"]["width"] == 8
    assert ident["servo_safe_weights"] and ident["init_weights"]
    d1 = np.load(out / "dagger" / "d1.npz")
    assert len(d1["x"]) == len(d1["pose"]) >= 1
    bare = tmp_path / "bare"  # the same round driven by the bare regressor: a check that vetoes nearly every action changes the states
    strict = servo.replace("@clear0.4", "@clear0.99")
    for run, opts in ((bare, []), (tmp_path / "strict", ["--dagger-servo", strict])):
        assert lvs("pretrain", "--out", run, "--rounds", 1, "--init", pose_run, "--seed", 3, *opts, *small).returncode == 0
    a, b = np.load(bare / "dagger" / "d1.npz")["pose"], np.load(tmp_path / "strict" / "dagger" / "d1.npz")["pose"]
    assert a.shape != b.shape or not np.array_equal(a, b)
    for args, msg in ((("--dagger-servo", "mirror"), "starting with @"), (("--dagger-servo", "@bogus"), "unknown pose-regressor option"),
                      (("--corr", "models/corr-128-ft4"), "reads the maps of"), (("--pose-width", 16), "drop --pose-width"),
                      (("--steps", 5), "drop --pose-width, --pose-inputs, --steps"), (("--init", "nope"), "--init nope does not exist")):
        rest = small[:2] + small[4:] if args[0] == "--corr" else small
        r = lvs("pretrain", "--out", tmp_path / "bad", "--init", pose_run, *rest, *args)
        one_line_exit2(r, msg)
    assert not (tmp_path / "bad").exists()
    for opts, msg in (("@bogus", "--dagger-servo: unknown pose-regressor option @bogus in '@bogus'"),
                      ("@mirror@safe:nope", "@safe:nope does not exist; give a clearance run folder")):  # no --init: caught before round 0 trains
        r = lvs("pretrain", "--out", tmp_path / "bad", *small, "--dagger-servo", opts)
        one_line_exit2(r, msg)
    assert not (tmp_path / "bad").exists()
    r = lvs("pretrain", "--out", tmp_path / "bad@x", "--init", pose_run, *small, "--dagger-servo", "@mirror")  # a method string would split it
    one_line_exit2(r, "holds @ or +")
    assert not (tmp_path / "bad@x").exists()


def test_the_regressor_servos_in_lvs_eval(pose_run, tmp_path):
    from datagen.generate import DatagenConfig, run

    test = run(DatagenConfig(out=tmp_path / "test", split="test", episodes=2, seed=1, resolution=128, shard_size=2))
    r = lvs("eval", "--dataset", test, "--out", tmp_path / "ev", "--method", pose_run, "--method", f"{pose_run}@kbeta-0.1@turn30")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert list(res["methods"]) == [str(pose_run), f"{pose_run}@kbeta-0.1@turn30"]
    assert all(m["episodes"] == 2 for m in res["methods"].values())
    # the results page takes the run folder beside its evaluation
    r = lvs("report", "page", tmp_path / "ev", pose_run, "--out", tmp_path / "page")
    assert r.returncode == 0, r.stderr
    page = (tmp_path / "page" / "README.md").read_text()
    import re

    cfg = json.loads((pose_run / "config.json").read_text())  # round 0, or 1 after the DAgger test extended it
    steps = 6 + cfg["rounds"] * 4
    assert re.search(rf"\| pose \| pose \| pose \(map\), round {cfg['round']} \| 0 \| {steps} \| – \(nothing;", page), page
    assert "° bearing" in page


def test_bad_pose_input_is_one_line_and_exit_2(pose_run, tmp_path):
    from eval.methods import make_controller

    for args, msg in ((("--model", "pose"), "give --corr"), (("--model", "pose", "--corr", CORR, "--dataset", "x"), "drop --dataset"),
                      (("--model", "pose", "--corr", pose_run), "not a correspondence estimator"),
                      (("--model", "pose", "--corr", CORR, "--rounds", -1), "--rounds"),
                      (("--model", "pose", "--corr", CORR, "--pose-inputs", "depth"), "--pose-inputs must be one of map, native, rgb"),
                      (("--model", "pose", "--corr", CORR, "--no-augment", "--smooth", 3), "drop --augment, --smooth"),
                      (("--model", "lvs",), "give --dataset"), (("--model", "pose", "--corr", CORR, "--reverse", 0.3), "use it with --model corr")):
        r = lvs("pretrain", *args, "--out", tmp_path / "bad")
        one_line_exit2(r, msg)
    assert not (tmp_path / "bad").exists()
    for method, msg in ((f"{pose_run}@kbetax", "unknown pose-regressor option"), (f"{pose_run}@turn90", "0 < @turn <= 45"),
                        (f"{pose_run}@keep1.5", "@keep's co-visible share must be in"), (f"{pose_run}@odo@keep0.2", "use one"),
                        (f"{pose_run}@reach0.2", "add @keepV or @commitR"), (f"{pose_run}@keep0.2@reach0", "@reach's distance must be positive"),
                        (f"{pose_run}@keep0.2@search8", "add @reachR"), (f"{pose_run}@keep0.2@reach0.2@search2.5", "positive integer"),
                        (f"{pose_run}@fuse", "it needs @keepV or @commitR"), (f"{pose_run}@odo@fuse", r"\(not @odo\)")):
        with pytest.raises(UserError, match=msg):
            make_controller(method, 128)
    assert make_controller(f"{pose_run}@keep0.2@fuse", 128).filter.fuse
    with pytest.raises(UserError, match="reads 128x128"):
        make_controller(str(pose_run), 64)
    import shutil

    bad = tmp_path / "corrupt"
    shutil.copytree(pose_run / "rounds" / "r0", bad)
    (bad / "model.safetensors").write_bytes(b"not weights")
    with pytest.raises(UserError, match="corrupt"):
        make_controller(str(bad), 128)


def test_a_shipped_pose_run_finds_its_estimator_beside_it(pose_run, tmp_path):
    import shutil

    from eval.methods import make_controller

    models = tmp_path / "models"
    shutil.copytree(CORR, models / "corr")
    shutil.copytree(pose_run / "rounds" / "r0", models / "pose")
    cfg = json.loads((models / "pose" / "config.json").read_text())
    cfg["model"]["corr"] = "../corr"  # relative to the run folder, as models/pose-128 ships it
    (models / "pose" / "config.json").write_text(json.dumps(cfg))
    ctrl = make_controller(str(models / "pose"), 128)
    assert ctrl.estimator.run == models / "pose" / ".." / "corr"
    cfg["model"]["corr"] = "../missing"
    (models / "pose" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(UserError, match="estimator of pose run"):
        make_controller(str(models / "pose"), 128)


def test_pose_runs_joined_with_plus_read_as_one_averaged_regressor(pose_run, tmp_path):
    import shutil

    import torch

    from eval.methods import make_controller
    from train.pose import load_pose

    a, b = pose_run / "rounds" / "r0", tmp_path / "b"
    shutil.copytree(a, b)
    net_b = load_pose(b)
    with torch.no_grad():
        for w in net_b.parameters():
            w.add_(0.05 * torch.randn_like(w))  # another member: other weights, the same estimator and inputs
    from safetensors.torch import save_file

    save_file(net_b.state_dict(), str(b / "model.safetensors"))
    ctrl = make_controller(f"{a}+{b}@kbeta-0.1", 128)
    assert ctrl.name == "pose-r0+b@kbeta-0.1" and math.isclose(ctrl.k_beta, -0.1) and len(ctrl.net.members) == 2
    x = torch.randn(3, 3, 32, 32)
    with torch.no_grad():
        assert torch.allclose(ctrl.net(x), (load_pose(a)(x) + net_b(x)) / 2, atol=1e-6)
    c = tmp_path / "c"
    shutil.copytree(a, c)
    cfg = json.loads((c / "config.json").read_text())
    cfg["model"]["corr"] = "models/corr-128-ft2"  # another estimator's maps
    (c / "config.json").write_text(json.dumps(cfg))
    for method, msg in ((f"{a}+{tmp_path / 'none'}", "does not exist"), (f"{a}+{CORR}", "is not a pose run")):
        with pytest.raises(UserError, match=msg):
            make_controller(method, 128)
    # members on another estimator read its own estimate; every member's output counts equally
    from lvs.env import ServoNavEnv
    from train.pose import angles, features

    mix = make_controller(f"{a}+{c}+{b}@mirror", 128)
    assert [w for *_, w in mix.readers] == pytest.approx([2 / 3, 1 / 3]) and mix.name == "pose-r0+c+b@mirror"
    assert mix.readers[1][0].run == Path("models/corr-128-ft2") and mix.estimator.run != mix.readers[1][0].run
    env = ServoNavEnv(scenes="val", resolution=128)
    try:
        obs, _ = env.reset(seed=2)
    finally:
        env.close()
    mix.act(obs, {})
    mirror = torch.tensor([-1.0, 1, -1, 1, 1])
    with torch.no_grad():
        out = 0
        for nets, est, w in (((load_pose(a), net_b), mix.estimator, 2 / 3), ((load_pose(c),), mix.readers[1][0], 1 / 3)):
            x, xf = features(est, obs["rgb"], obs["goal_rgb"])[1], features(est, obs["rgb"], obs["goal_rgb"], flip=True)[1]
            out = out + w * sum((n(x[None]) + n(xf[None]) * mirror) / 2 for n in nets) / len(nets)
    al, ps = angles(out)
    assert mix.last_pose == pytest.approx((float(al[0]), float(ps[0])), abs=1e-5)


def test_odo_steers_by_the_fused_readings_and_tracks_the_env_pose(pose_run):
    """On the shipped regressor (a tiny one collides at once): after every executed step the filter's odometry is exactly
    the env's motion of the robot."""
    from eval.methods import make_controller
    from lvs.env import ServoNavEnv
    from lvs.episodes import Episode
    from lvs.geometry import step_pose, wrap
    from lvs.rollout import run_episode

    env = ServoNavEnv(scenes="train", resolution=128)
    start = env.world_for("textured_0000").scene.sample_open_pose(np.random.default_rng(4), 0.6, 2.0)
    goal = start
    for a in [3, 4, 4, 3, 3, 2, 3, 3]:
        goal = step_pose(goal, a)
    ctrl = make_controller("models/pose-128@odo8", 128)
    assert ctrl.filter.kappa == pytest.approx(1 / math.radians(8) ** 2)
    seen = []  # after each step: the filter's odometry pose, the env's pose, whether the step collided

    def hook(obs, info, action, reward, term, trunc, ninfo, c):
        seen.append((c.filter.pose, ninfo["pose"], bool(ninfo["collision"]), c.last_pose))

    rec = run_episode(env, ctrl, Episode("textured_0000", start, goal), on_step=hook)
    env.close()
    moved = [(f, p) for f, p, hit, _ in seen if not hit]  # a colliding step is not executed: its odometry is not the env's
    assert ctrl.filter.updates == rec.steps == len(seen) and len(moved) > 1 and all(r is not None for *_, r in seen)
    c, s = math.cos(start[2]), math.sin(start[2])
    for (fx, fy, fth), (x, y, th) in moved:  # the odometry frame is the start pose
        dx, dy = x - start[0], y - start[1]
        assert fx == pytest.approx(c * dx + s * dy, abs=1e-6) and fy == pytest.approx(-s * dx + c * dy, abs=1e-6)
        assert abs(wrap(fth - (th - start[2]))) < 1e-6
    ctrl.reset(None)
    assert ctrl.filter.updates == 0
    with pytest.raises(UserError, match="sigma must be positive"):
        make_controller(f"{pose_run}@odo0", 128)

