"""Object goals (lvs.objects): the labels agree with the real renderer, the env's crop goals follow
their definition, datagen writes them in the LeRobot schema, eval scores object reaching, bad input."""

import dataclasses
import json

import numpy as np
import pytest

from lvs.controllers import Oracle
from lvs.env import ServoNavEnv
from lvs.errors import UserError
from lvs.objects import OBJECT_SHARE, crop_box, iou, jitter_box, object_labels, reached, size_ratio
from lvs.rollout import run_episode
from lvs.sim import World
from lvscli import lvs, one_line_exit2

SCENE = "textured_0000"


@pytest.fixture(scope="module")
def object_env():
    env = ServoNavEnv(scenes=[SCENE], resolution=64, goal="object")
    yield env
    env.close()


def test_labels_are_the_pixels_that_change_when_the_object_is_removed(object_env):
    """Independent of the labelling maths: render the goal view again without the object's box."""
    ep = object_env.sample_episode(np.random.default_rng(3))
    obj = ep.extra["goal_object"]
    world = object_env.world_for(SCENE)
    _, depth = world.render(ep.goal_pose)
    labels = object_labels(depth, ep.goal_pose, world.intrinsics, world.scene)
    scene = world.scene
    bare = World(dataclasses.replace(scene, boxes=[b for i, b in enumerate(scene.boxes) if i != obj]), 64)
    _, depth_without = bare.render(ep.goal_pose)
    bare.close()
    changed = np.abs(depth_without - depth) > 0.02
    mine = labels == obj
    assert mine.sum() >= OBJECT_SHARE[0] * mine.size
    assert (mine & changed).sum() / (mine | changed).sum() > 0.85


def test_object_goal_episodes_follow_the_crop_definition(object_env):
    rng = np.random.default_rng(0)
    oracle, reached_n = Oracle(), 0
    for _ in range(4):
        ep = object_env.sample_episode(rng)
        obs, info = object_env.reset(options={"episode": ep.to_dict()})  # the dict form replays the same goal
        x0, y0, x1, y1 = info["goal_box"]
        assert info["goal_object"] == ep.extra["goal_object"] and 0 <= x0 < x1 <= 64 and 0 <= y0 < y1 <= 64
        outside = np.ones((64, 64), bool)
        outside[y0:y1, x0:x1] = False
        assert not obs["goal_rgb"][outside].any() and obs["goal_rgb"][~outside].any()  # the crop in place, black around it
        cmap = obs["correspondence"]
        v, u = np.nonzero(cmap[..., 2] > 0.5)
        tu, tv = u + cmap[v, u, 0], v + cmap[v, u, 1]
        assert len(u) >= 16 and (tu >= x0 - 0.5).all() and (tu < x1 - 0.5).all() and (tv >= y0 - 0.5).all() and (tv < y1 - 0.5).all()
        assert not cmap[outside & (cmap[..., 2] < 0.5)].any()  # invalid pixels all zero (CONTRACTS §2)
        rec = run_episode(object_env, oracle, ep)
        assert rec.object_success is not None
        reached_n += rec.object_success
        if rec.object_success and not rec.collision:
            assert rec.steps < object_env.max_steps  # reaching the object ends the episode
    assert reached_n >= 2


def test_a_noisy_detector_changes_the_crop_the_controllers_get_not_the_target(object_env):
    ep = object_env.sample_episode(np.random.default_rng(1))
    _, info = object_env.reset(options={"episode": ep})
    object_env.box_noise = 0.2
    obs, noisy = object_env.reset(options={"episode": ep})
    _, again = object_env.reset(options={"episode": ep})
    object_env.box_noise = 0.0
    assert tuple(noisy["goal_box"]) != tuple(info["goal_box"]) and again["goal_box"] == noisy["goal_box"]  # per episode, repeatable
    x0, y0, x1, y1 = noisy["goal_box"]
    assert not obs["goal_rgb"][:y0].any() and not obs["goal_rgb"][:, x1:].any()
    world = object_env.world_for(SCENE)  # the target stays the true crop
    _, depth = world.render(ep.start_pose)
    labels = object_labels(depth, ep.start_pose, world.intrinsics, world.scene)
    assert object_env.object_outcome() == reached(labels, ep.extra["goal_object"], tuple(ep.extra["goal_box"]))
    from eval.methods import detector_of

    assert detector_of("runs/a@corr:runs/c@box0.15") == ("runs/a@corr:runs/c", (0.15, 0.0)) and detector_of("oracle") == ("oracle", (0, 0))
    assert detector_of("ibvs@part0.5@box.1") == ("ibvs", (0.1, 0.5))
    with pytest.raises(UserError, match="@partP"):
        detector_of("ibvs@part1")
    object_env.box_part = 0.5  # a partial detection: half of the true crop cut off one side, inside it
    obs, part = object_env.reset(options={"episode": ep})
    object_env.box_part = 0.0
    (a0, b0, a1, b1), (c0, d0, c1, d1) = info["goal_box"], part["goal_box"]
    assert a0 <= c0 and b0 <= d0 and c1 <= a1 and d1 <= b1
    assert abs((c1 - c0) * (d1 - d0) / ((a1 - a0) * (b1 - b0)) - 0.5) < 0.1
    assert not obs["goal_rgb"][:d0].any() and not obs["goal_rgb"][d1:].any() and not obs["goal_rgb"][:, :c0].any()
    assert object_env.object_outcome() == reached(labels, ep.extra["goal_object"], tuple(ep.extra["goal_box"]))  # the true crop


def test_reaching_needs_overlap_and_size():
    labels = np.full((64, 64), -1, np.int16)
    labels[20:40, 20:40] = 7
    box = crop_box(labels == 7)
    assert box == (18, 18, 42, 42)
    assert reached(labels, 7, box)["object_success"]
    assert not reached(labels, 3, box)["object_success"]  # not in view
    shifted = np.roll(labels, 12, axis=1)
    assert iou(crop_box(shifted == 7), box) < 0.5 and not reached(shifted, 7, box)["object_success"]
    small = np.full((64, 64), -1, np.int16)
    small[25:35, 25:35] = 7
    assert size_ratio(crop_box(small == 7), box) < 0.75 and not reached(small, 7, box)["object_success"]
    rng = np.random.default_rng(0)
    for _ in range(50):
        j = jitter_box(box, 0.3, 0.3, (64, 64), rng)
        assert 0 <= j[0] < j[2] <= 64 and 0 <= j[1] < j[3] <= 64


def test_datagen_object_goals_lerobot_schema_and_eval(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "obj"
    r = lvs("datagen", "--split", "test", "--scene", "textured_1000", "--episodes", 2, "--resolution", 64, "--goal", "object", "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    meta = json.loads((out / "meta" / "lvs.json").read_text())
    assert meta["goal"] == "object" and all(e["extra"]["goal_object"] >= 0 and e["oracle_steps"] >= 3 for e in meta["episodes"])
    ds = LeRobotDataset("lvs/obj", root=out, video_backend="pyav")
    fr = ds[0]
    assert list(fr["observation.goal_box"].numpy()) == meta["episodes"][0]["extra"]["goal_box"]
    assert int(fr["observation.goal_object"]) == meta["episodes"][0]["extra"]["goal_object"]
    card = (out / "README.md").read_text()
    assert "object crops" in card and "--scene textured_1000" in card  # the card's command makes this dataset
    ev = tmp_path / "ev"
    r = lvs("eval", "--dataset", out, "--out", ev, "--method", "oracle", "--method", "ibvs@box0.3")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((ev / "results.json").read_text())["methods"]
    assert res["oracle"]["object_episodes"] == 2 and res["oracle"]["object_success_rate"] == 1.0  # datagen kept pairs the oracle reaches
    assert res["ibvs@box0.3"]["object_episodes"] == 2 and res["oracle"]["task_success_rate"] == 1.0
    r = lvs("eval", "--dataset", out, "--out", tmp_path / "det", "--suite", "detector", "--method", "ibvs")
    assert r.returncode == 0, r.stderr[-2000:]
    det = json.loads((tmp_path / "det" / "results.json").read_text())["methods"]
    assert sorted(det) == sorted(["ibvs", "ibvs@box0.05", "ibvs@box0.1", "ibvs@box0.2", "ibvs@box0.3", "ibvs@part0.25", "ibvs@part0.5"])
    assert all(m["object_episodes"] == 2 for m in det.values()) and (tmp_path / "det" / "detector.png").stat().st_size > 0
    assert "| ibvs | 1 |" in (tmp_path / "det" / "detector.md").read_text()
    r = lvs("eval", "--dataset", out, "--out", tmp_path / "c", "--suite", "corr")  # needs whole-view goals
    one_line_exit2(r, "needs whole-view goals")
    assert "object reached" in (ev / "results.md").read_text()
    from eval.page import write

    assert "object reached" in (write([ev], tmp_path / "page") / "index.html").read_text()  # the results page shows it too and "object_success" in (ev / "episodes.csv").read_text()


def test_detector_suite_needs_object_goals(tiny_datasets, tmp_path):
    r = lvs("eval", "--dataset", tiny_datasets[1], "--out", tmp_path / "d", "--suite", "detector", "--method", "ibvs")
    one_line_exit2(r, "has none")
    assert not (tmp_path / "d").exists()
    r = lvs("eval", "--dataset", tiny_datasets[1], "--out", tmp_path / "d", "--suite", "detector", "--method", "oracle")
    one_line_exit2(r, "does not read the crop")
    assert not (tmp_path / "d").exists()


def test_object_goals_without_furniture_are_one_line_and_exit_2(tmp_path):
    r = lvs("datagen", "--split", "test", "--scene", "nontextured_1000", "--episodes", 1, "--resolution", 64, "--goal", "object",
            "--out", tmp_path / "x")
    one_line_exit2(r, "no furniture")
    assert not (tmp_path / "x").exists()
    with pytest.raises(ValueError, match="needs furniture"):
        ServoNavEnv(scenes=["nontextured_0000"], resolution=64, goal="object")
    env = ServoNavEnv(scenes=["nontextured_0000"], resolution=64, goal="mixed")  # view goals there
    ep = env.sample_episode(np.random.default_rng(0))
    assert "goal_object" not in ep.extra
    env.close()


def test_finetune_goal_reaches_the_training_env(tmp_path):
    from lvs.errors import UserError
    from train.configs import FinetuneConfig
    from train.envpool import env_kwargs

    cfg = FinetuneConfig(out=tmp_path / "ft", model="lvs", goal="mixed")
    assert env_kwargs(cfg, 128)["goal"] == "mixed"
    assert env_kwargs(FinetuneConfig(out=tmp_path / "v", model="lvs"), 128)["goal"] == "view"
    with pytest.raises(UserError, match="no furniture"):
        FinetuneConfig(out=tmp_path / "o", model="lvs", goal="object")  # the default train scenes include nontextured ones
    r = lvs("finetune", "--model", "lvs", "--goal", "objects", "--out", tmp_path / "x")
    one_line_exit2(r, "unknown --goal")
    assert not (tmp_path / "x").exists()


def test_mixed_goals_are_about_half_crops_where_there_is_furniture():
    env = ServoNavEnv(scenes=[SCENE], resolution=64, goal="mixed")
    n = sum("goal_object" in env.sample_episode(np.random.default_rng(i)).extra for i in range(40))
    env.close()
    assert 12 <= n <= 28  # drawn once per episode: failed object tries do not turn into view goals


def test_crop_share_draws_crops_on_furnished_scenes_and_view_goals_anywhere(tmp_path):
    from train.configs import FinetuneConfig
    from train.envpool import env_kwargs

    env = ServoNavEnv(scenes=["nontextured_0000", SCENE], resolution=64, goal="mixed", crop_share=0.75)
    eps = [env.sample_episode(np.random.default_rng(i)) for i in range(24)]
    env.close()
    crops = [ep for ep in eps if "goal_object" in ep.extra]
    assert 12 <= len(crops) <= 23 and all(ep.scene == SCENE for ep in crops)
    assert any(ep.scene == "nontextured_0000" for ep in eps)  # view goals on every scene
    with pytest.raises(ValueError, match="needs goal='mixed'"):
        ServoNavEnv(scenes=[SCENE], resolution=64, goal="view", crop_share=0.5)
    with pytest.raises(ValueError, match="needs furniture"):
        ServoNavEnv(scenes=["nontextured_0000"], resolution=64, goal="mixed", crop_share=0.5)
    assert env_kwargs(FinetuneConfig(out=tmp_path / "ft", model="lvs", goal="mixed", crop_share=0.5), 128)["crop_share"] == 0.5
    r = lvs("finetune", "--model", "lvs", "--crop-share", "0.5", "--out", tmp_path / "x")
    one_line_exit2(r, "needs --goal mixed")
    assert not (tmp_path / "x").exists()
    # datagen: the env draws the scenes, so a crop share of 1 is all crops even on a split with bare scenes
    r = lvs("datagen", "--split", "val", "--goal", "mixed", "--crop-share", 1, "--episodes", 2, "--resolution", 64,
            "--out", tmp_path / "d")
    assert r.returncode == 0, r.stderr
    meta = json.loads((tmp_path / "d" / "meta" / "lvs.json").read_text())
    assert all(e["extra"]["goal_object"] >= 0 and e["scene"].startswith("textured") for e in meta["episodes"])
    r = lvs("datagen", "--split", "val", "--crop-share", 0.5, "--episodes", 2, "--resolution", 64, "--out", tmp_path / "v")
    one_line_exit2(r, "needs --goal mixed")
    assert not (tmp_path / "v").exists()


def test_task_success_is_each_goals_own_success():
    """What chooses a --goal mixed finetune's best/: the object reached for a crop goal, the pose for a view goal."""
    from lvs.metrics import summarize
    from lvs.rollout import EpisodeRecord

    env = ServoNavEnv(scenes=[SCENE], resolution=64, goal="mixed")
    ep = env.sample_episode(np.random.default_rng(0))
    env.close()
    recs = [EpisodeRecord(ep, success=True), EpisodeRecord(ep, success=False),  # view goals: the pose
            EpisodeRecord(ep, success=False, object_success=True), EpisodeRecord(ep, success=True, object_success=False)]
    s = summarize(recs)
    assert s["task_success_rate"] == 0.5 and s["object_success_rate"] == 0.5 and s["success_rate"] == 0.5
    assert summarize(recs[2:3])["task_success_rate"] == 1.0 and summarize(recs[2:3])["success_rate"] == 0.0
    assert "task_success_rate" not in summarize(recs[:2])  # view goals only: success_rate chooses


def test_align_rotates_in_place_to_frame_a_target_seen_at_the_crops_size(object_env, tmp_path):
    """@align: from the crop's own position, turned 20 degrees off so the target is framed at the
    right size but off its place, the policy's first step is an in-place rotation by those 20
    degrees back (read from the map's matches and the camera model), and that step reaches the
    object in the real env. Where the box is right, or for a view goal, the policy acts."""
    import math

    import torch

    from lvs.controllers import Motion
    from lvs.sources import CorrespondenceSource
    from train.models import ModelConfig, build_model, save_model
    from train.policy import PolicyController

    torch.manual_seed(0)
    save_model(build_model(ModelConfig(name="lvs", resolution=64)).eval(), tmp_path / "m")
    pol = PolicyController.from_run(tmp_path / "m", CorrespondenceSource.parse(["align"]))
    assert pol.name == "m@align"
    rng, tried = np.random.default_rng(3), 0
    while True:
        tried += 1
        assert tried < 20, "no sampled crop of this scene stayed in view when turned 20 degrees"
        d = object_env.sample_episode(rng).to_dict()
        x0, _, x1, _ = d["extra"]["goal_box"]
        off = math.radians(20) * (1 if (x0 + x1) / 2 > 32 else -1)  # turn so the target moves toward the centre
        g = d["goal_pose"]
        d["start_pose"] = [g[0], g[1], g[2] - off]
        obs, info = object_env.reset(options={"episode": d})
        o = object_env.object_outcome()
        if x1 - x0 < 40 and not o["object_success"] and abs(o["object_size_ratio"] - 1) < 0.1:
            break
    pol.reset(object_env.episode)
    step = pol.act(obs, info)
    assert isinstance(step, Motion) and step.forward == 0.0 and step.heading_offset == pytest.approx(off, abs=math.radians(4))
    _, _, terminated, _, info = object_env.step_motion(step.forward, step.heading_offset)
    assert terminated and info["object_success"]
    obs, info = object_env.reset(options={"episode": {**d, "start_pose": g}})  # already framed: the policy's own action
    assert pol.act(obs, info) == int(np.argmax(pol.explain().values))
    assert pol.act(obs, {k: v for k, v in info.items() if k != "goal_box"}) in range(7)  # no crop (a view goal): never a Motion
