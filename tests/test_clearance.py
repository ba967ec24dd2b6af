"""The learned clearance check (``lvs pretrain --model clearance``) and its safety layer
(``METHOD@safe:RUN``): real renders of the train and val scenes, real training at small sizes."""

import json
import math

import numpy as np
import pytest

from lvs.errors import UserError
from lvscli import lvs, one_line_exit2

SMALL = ("--model", "clearance", "--clear-frames", 40, "--clear-val-frames", 12, "--steps", 6, "--eval-every", 3, "--batch-size", 8)


@pytest.fixture(scope="module")
def clearance_run(tmp_path_factory):
    import os

    root = tmp_path_factory.mktemp("clear")
    env = {**os.environ, "LVS_CACHE": str(root / "cache")}
    r = lvs("pretrain", "--out", root / "run", *SMALL, env=env)
    assert r.returncode == 0, r.stderr
    return root / "run", env


def test_labels_are_the_free_distance_along_each_heading():
    from lvs.geometry import HEADING_OFFSETS
    from lvs.scenes import ROBOT_RADIUS, default_scene_ids, load_scene
    from train.clearance import REACH, free_distances

    scene = load_scene(default_scene_ids("train")[0])
    pose = scene.sample_free_pose(np.random.default_rng(0), clearance=ROBOT_RADIUS + 0.01)
    free = free_distances(scene, pose)
    assert free.shape == (7,) and ((0 <= free) & (free <= REACH)).all()
    for k, o in enumerate(HEADING_OFFSETS):
        d = float(free[k])
        c, s = math.cos(pose[2] + o), math.sin(pose[2] + o)
        assert not scene.collides(pose[0] + d * c, pose[1] + d * s)  # free up to the label
        if d < REACH:
            assert scene.collides(pose[0] + (d + 0.05) * c, pose[1] + (d + 0.05) * s)  # and blocked just past it


def test_frames_are_deterministic_by_seed(tmp_path, monkeypatch):
    from train.clearance import SIDE, frames

    monkeypatch.setenv("LVS_CACHE", str(tmp_path / "a"))
    a = np.load(frames("train", 5, 3, 128))
    monkeypatch.setenv("LVS_CACHE", str(tmp_path / "b"))
    b = np.load(frames("train", 5, 3, 128))
    c = np.load(frames("train", 5, 4, 128))
    assert a["rgb"].shape == (5, SIDE, SIDE, 3) and a["rgb"].dtype == np.uint8 and a["free"].shape == (5, 7)
    assert np.array_equal(a["rgb"], b["rgb"]) and np.array_equal(a["free"], b["free"]) and not np.array_equal(a["free"], c["free"])


def test_frames_resume_after_an_interruption_and_match_an_uninterrupted_run(tmp_path, monkeypatch):
    import train.clearance as clearance

    monkeypatch.setenv("LVS_CACHE", str(tmp_path / "whole"))
    whole = np.load(clearance.frames("train", 5, 3, 128, chunk=2))
    monkeypatch.setenv("LVS_CACHE", str(tmp_path / "cut"))
    real, calls = clearance.free_distances, []

    def dies_on_the_fourth(scene, pose):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt  # killed inside the second chunk
        return real(scene, pose)

    monkeypatch.setattr(clearance, "free_distances", dies_on_the_fourth)
    with pytest.raises(KeyboardInterrupt):
        clearance.frames("train", 5, 3, 128, chunk=2)
    parts = list((tmp_path / "cut" / "clearance").glob("*.parts/chunk-*.npz"))
    assert len(parts) == 1  # the first chunk was kept
    calls.clear()
    monkeypatch.setattr(clearance, "free_distances", lambda scene, pose: calls.append(1) or real(scene, pose))
    resumed = np.load(clearance.frames("train", 5, 3, 128, chunk=3))
    assert len(calls) == 3  # the rerun labels only the 3 frames left
    assert np.array_equal(whole["rgb"], resumed["rgb"]) and np.array_equal(whole["free"], resumed["free"])
    assert not list((tmp_path / "cut" / "clearance").glob("*.parts"))


def test_a_run_chooses_on_val_and_resumes_exactly(clearance_run):
    import shutil

    from safetensors.torch import load_file

    run, env = clearance_run
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["kind"] == "lvs-clearance" and cfg["val_split"] == "val" and cfg["best"]["step"] in (3, 6)
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "val_mae_m" in r] == [3, 6]
    last = load_file(str(run / "checkpoints" / "step-0000006" / "model.safetensors"))
    shutil.rmtree(run / "checkpoints" / "step-0000006")  # killed after step 3's checkpoint
    r = lvs("pretrain", "--out", run, *SMALL, env=env)
    assert r.returncode == 0, r.stderr
    again = load_file(str(run / "checkpoints" / "step-0000006" / "model.safetensors"))
    assert all(np.array_equal(last[k].numpy(), again[k].numpy()) for k in last)
    assert [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines() if "val_mae_m" in x] == [3, 6]


def test_the_safety_layer_keeps_clear_actions_and_replaces_blocked_ones(clearance_run):
    import torch

    from train.clearance import load
    from train.safe import SafeController

    net = load(clearance_run[0])
    with torch.no_grad():  # a net whose reading is known: the head's last layer reads only its bias
        net.head[-1].weight.zero_()
        net.head[-1].bias.copy_(torch.logit(torch.tensor([0.9, 0.9, 0.05, 0.05, 0.05, 0.9, 0.9])))

    class Fixed:
        name, resolution, filter = "fixed", 128, None

        def __init__(self, a):
            self.a = a

        def reset(self, episode):
            pass

        def act(self, obs, info):
            return self.a

    obs = {"rgb": np.zeros((128, 128, 3), np.uint8)}
    assert SafeController(Fixed(6), net).act(obs, {}) == 6  # 0.9 m free: kept
    assert SafeController(Fixed(4), net).act(obs, {}) == 5  # blocked: the nearest clear heading
    assert SafeController(Fixed(3), net).act(obs, {}) == 1  # straight ahead blocked: the nearer of the two (the right on a tie)
    assert SafeController(Fixed(3), net, clear=0.95).act(obs, {}) == 0  # nothing has 0.95 m: the roomiest
    assert SafeController(Fixed(3), net).resolution == 128
    # @widen1: a heading is as free as the least of it and its neighbours: 1 and 5 now border the blocked 2..4
    assert SafeController(Fixed(6), net, widen=1).act(obs, {}) == 6
    assert SafeController(Fixed(5), net, widen=1).act(obs, {}) == 6 and SafeController(Fixed(1), net, widen=1).act(obs, {}) == 0
    assert SafeController(Fixed(3), net, widen=2).act(obs, {}) == 0  # nothing has 0.2 m once widened by 2: the roomiest
    guard = SafeController(Fixed(5), net, widen=1)
    guard.act(obs, {})
    assert np.allclose(guard.last_free, [0.9, 0.9, 0.05, 0.05, 0.05, 0.9, 0.9], atol=1e-5)  # the net's own reading is kept
    with torch.no_grad():  # of headings equally free once widened, the one the net itself reads roomiest
        net.head[-1].bias.copy_(torch.logit(torch.tensor([0.05, 0.1, 0.05, 0.05, 0.05, 0.15, 0.05])))
    assert SafeController(Fixed(3), net, widen=1).act(obs, {}) == 5 and SafeController(Fixed(3), net).act(obs, {}) == 5


def test_recall_bounds_an_action_by_what_earlier_readings_saw(clearance_run):
    import torch

    from train.clearance import load
    from train.safe import SafeController

    net = load(clearance_run[0])

    def reads(free):  # the head's last layer reads only its bias
        with torch.no_grad():
            net.head[-1].weight.zero_()
            net.head[-1].bias.copy_(torch.logit(torch.tensor(free)))

    class Turn:
        name, resolution, filter = "turn", 128, None

        def __init__(self):
            self.actions = []

        def reset(self, episode):
            pass

        def act(self, obs, info):
            return self.actions.pop(0)

    obs = {"rgb": np.zeros((128, 128, 3), np.uint8)}
    for recall, second in ((0, 0), (5, 1)):
        inner = Turn()
        guard = SafeController(inner, net, clear=0.4, recall=recall)
        inner.actions = [6, 0]
        reads([0.95, 0.95, 0.95, 0.3, 0.95, 0.95, 0.95])  # an obstacle 0.3 m ahead; the robot turns 45 degrees left, clear of it
        assert guard.act(obs, {}) == 6
        reads([0.98] * 7)  # now out of view: the hard right turn would drive the centre within 0.08 m of where it was blocked
        assert guard.act(obs, {}) == second, recall  # remembered: the nearest heading clear of it (action 1 passes 0.13 m beside it)
    guard.reset(None)
    inner.actions = [0]
    assert guard.act(obs, {}) == 0  # a new episode forgets
    from lvs.controllers import Motion
    from lvs.geometry import move_pose

    guard.reset(None)
    inner.actions = [Motion(0.5, 2.0)]  # a continuous step: the memory moves as the env executes it, clipped
    assert guard.act(obs, {}) == Motion(0.5, 2.0) and guard.memory.pose == move_pose((0.0, 0.0, 0.0), 0.1, math.pi / 4)


def test_sweep_is_the_disc_geometry_and_the_memory_a_carved_grid():
    import math

    from lvs.geometry import HEADING_OFFSETS
    from lvs.scenes import ROBOT_RADIUS
    from train.safe import RECALL_RADIUS, ObstacleMemory, sweep

    assert HEADING_OFFSETS[3] == 0.0  # action 3 drives straight ahead
    free = sweep(np.array([[1.0, 0.0]]), (0.0, 0.0, 0.0))
    assert math.isclose(free[3], 1.0 - ROBOT_RADIUS) and np.isinf(np.delete(free, 3)).all()  # 12 degrees off passes it by
    assert np.isinf(sweep(np.array([[-0.5, 0.0]]), (0.0, 0.0, 0.0))).all()  # behind
    assert np.isinf(sweep(np.zeros((0, 2)), (0.0, 0.0, 0.0))).all()
    side = sweep(np.array([[0.5, 0.1]]), (0.0, 0.0, 0.0))[3]  # grazed: touches before its along-distance
    assert math.isclose(side, 0.5 - math.sqrt(ROBOT_RADIUS ** 2 - 0.01))
    mem = ObstacleMemory(1)
    assert np.isinf(mem.free()).all() and mem.occupied().shape == (0, 2)
    ahead = np.full(7, 1.0, np.float32)  # headings read RECALL_MAX free or more mark nothing occupied
    ahead[3] = 0.5
    mem.add(ahead)  # the centre can go 0.5 m straight ahead and no further: the cell beyond is occupied
    assert np.allclose(mem.occupied(), [[0.5, 0.0]])
    assert math.isclose(mem.free()[3], 0.5 - RECALL_RADIUS) and np.isinf(np.delete(mem.free(), 3)).all()
    mem.move(0.1, 0.0)
    assert math.isclose(mem.free()[3], 0.4 - RECALL_RADIUS)
    mem.move(0.1, -math.pi / 2)  # turned right and on: the cell is now 0.4 m to the left and 0.1 m behind, off every heading's path
    assert np.isinf(mem.free()).all() and len(mem.occupied()) == 1
    mem.add(np.full(7, 1.0, np.float32))
    mem.add(np.full(7, 1.0, np.float32))  # two more readings that look elsewhere: the first one is forgotten
    assert len(mem.occupied()) == 0
    mem.reset()
    mem.add(ahead)
    mem.move(0.1, 0.0)
    mem.add(np.full(7, 1.0, np.float32))  # a later view straight through the cell says it is free: carved
    assert len(mem.occupied()) == 0 and np.isinf(mem.free()).all()
    mem.reset()
    assert mem.pose == (0.0, 0.0, 0.0) and len(mem.frames) == 0


def test_widened_is_the_least_over_the_neighbouring_headings():
    from train.safe import widened

    free = np.array([1.0, 0.8, 0.1, 0.9, 0.95, 0.7, 0.3], np.float32)
    assert widened(free, 0) is free
    assert np.allclose(widened(free, 1), [0.8, 0.1, 0.1, 0.1, 0.7, 0.3, 0.3])
    assert np.allclose(widened(free, 6), [0.1] * 7)


def test_safe_servos_in_lvs_eval_and_bad_input_is_one_line(clearance_run, tmp_path):
    from datagen.generate import DatagenConfig, run

    from eval.methods import make_controller

    clr, _ = clearance_run
    val = run(DatagenConfig(out=tmp_path / "val", split="val", episodes=2, seed=1, resolution=128, shard_size=2))
    r = lvs("eval", "--dataset", val, "--out", tmp_path / "ev", "--method", f"oracle@safe:{clr}@clear0.1", "--method", "models/pose-128"
            f"@safe:{clr}")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert list(res["methods"]) == [f"oracle@safe:{clr}@clear0.1", f"models/pose-128@safe:{clr}"]
    assert all(m["episodes"] == 2 for m in res["methods"].values())
    for method, msg in ((f"oracle@safe:{tmp_path / 'none'}", "does not exist"), ("oracle@safe:models/pose-128", "not a trained clearance run"),
                        ("oracle@clear0.2", "add @safe:RUN"), ("oracle@widen2", "add @safe:RUN"),
                        (f"oracle@safe:{clr}@widen0", "give 1 to 6"), (f"oracle@safe:{clr}@widen7", "give 1 to 6"),
                        ("oracle@recall5", "add @safe:RUN"), (f"oracle@safe:{clr}@recall0", "give 1 or more"),
                        (f"oracle@safe:{clr}", None)):
        if msg is None:
            assert make_controller(method, 128).name == f"oracle@safe:{clr.name}"
            assert make_controller(method + "@widen2", 128).widen == 2
            assert make_controller(method + "@recall10", 128).memory.frames.maxlen == 11  # this step and the last 10
            assert make_controller(method + "@recall10", 128).name == f"oracle@safe:{clr.name}@recall10"
            continue
        with pytest.raises(UserError, match=msg):
            make_controller(method, 128)
    r = lvs("pretrain", "--model", "clearance", "--dataset", val, "--out", tmp_path / "bad")
    one_line_exit2(r, "drop --dataset")
    assert not (tmp_path / "bad").exists()


def test_an_override_moves_the_pose_servos_odometry_by_the_executed_step(clearance_run):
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
    ctrl = make_controller(f"models/pose-128@commit0.6@safe:{clearance_run[0]}@clear0.99", 128)
    seen = []

    def hook(obs, info, action, reward, term, trunc, ninfo, c):
        seen.append((c.inner.filter.pose, ninfo["pose"], bool(ninfo["collision"])))

    run_episode(env, ctrl, Episode("textured_0000", start, goal), on_step=hook)
    env.close()
    moved = [(f, p) for f, p, hit in seen if not hit]
    assert ctrl.overrides > 0 and len(moved) > 1  # nothing has 0.99 m: the roomiest action, mostly another one
    c, s = math.cos(start[2]), math.sin(start[2])
    for (fx, fy, fth), (x, y, th) in moved:
        dx, dy = x - start[0], y - start[1]
        assert fx == pytest.approx(c * dx + s * dy, abs=1e-6) and fy == pytest.approx(-s * dx + c * dy, abs=1e-6)
        assert abs(wrap(fth - (th - start[2]))) < 1e-6
