"""A trained policy's test-time options in ``lvs eval --method RUN@…``: @hold, @epsP, @unloop,
@mirror and @track, each on a small untrained network in the real env."""

import math

import numpy as np
import pytest

from lvs.camera import project, renderer_intrinsics, world_to_camera
from lvs.geometry import HEADING_OFFSETS


def test_hold_acts_on_the_last_map_that_saw_the_target(tmp_path):
    """With @hold a map with no valid pixel (the target left the view) is replaced by the episode's
    last map that had one; a new episode forgets it, and maps with valid pixels pass unchanged."""
    import torch

    from lvs.env import ServoNavEnv
    from lvs.sources import CorrespondenceSource
    from train.models import ModelConfig, build_model, save_model
    from train.policy import PolicyController

    torch.manual_seed(0)
    save_model(build_model(ModelConfig(name="lvs", resolution=64, coords=True, head_hidden=16)).eval(), tmp_path / "m")
    env = ServoNavEnv(resolution=64)
    obs, _ = env.reset(seed=1)
    env.close()
    assert obs["correspondence"][..., 2].any()
    empty = dict(obs, correspondence=np.zeros_like(obs["correspondence"]))
    episode = type("E", (), {"start_pose": (0.0, 0.0, 0.0)})()
    held = PolicyController.from_run(tmp_path / "m", CorrespondenceSource.parse(["hold"]))
    plain = PolicyController.from_run(tmp_path / "m")
    assert held.name == "m@hold"
    for pol in (held, plain):
        pol.reset(episode)
    values = {}
    for key, o in (("seen", obs), ("lost", empty)):
        held.act(o, {})
        values[key] = held.explain()
        plain.act(o, {})
        values["plain-" + key] = plain.explain()
    np.testing.assert_array_equal(values["seen"].correspondence, obs["correspondence"])
    np.testing.assert_array_equal(values["lost"].correspondence, obs["correspondence"])
    np.testing.assert_allclose(values["lost"].values, values["seen"].values)
    np.testing.assert_allclose(values["seen"].values, values["plain-seen"].values)
    assert not values["plain-lost"].correspondence[..., 2].any()  # without @hold the policy sees the empty map
    held.reset(episode)  # a new episode starts without a memory
    held.act(empty, {})
    assert not held.explain().correspondence[..., 2].any()


def test_eps_takes_a_random_action_at_that_rate_the_same_on_every_run(tmp_path):
    """With @epsP the policy takes a uniformly random action with probability P instead of its
    argmax (which breaks a memory-less policy's limit cycles); the draws are seeded by the episode,
    so a rerun takes the same actions, and the values it reports are the network's own."""
    import torch

    from lvs.env import ServoNavEnv
    from lvs.errors import UserError
    from lvs.sources import CorrespondenceSource
    from train.models import ModelConfig, build_model, save_model
    from train.policy import PolicyController

    torch.manual_seed(0)
    save_model(build_model(ModelConfig(name="lvs", resolution=64)).eval(), tmp_path / "m")
    env = ServoNavEnv(resolution=64)
    obs, _ = env.reset(seed=1)
    env.close()
    episode = type("E", (), {"start_pose": (1.0, 2.0, 0.5)})()
    plain = PolicyController.from_run(tmp_path / "m")
    plain.reset(episode)
    greedy = plain.act(obs, {})
    pol = PolicyController.from_run(tmp_path / "m", CorrespondenceSource.parse(["eps0.3"]))
    assert pol.name == "m@eps0.3"
    runs = []
    for _ in range(2):
        pol.reset(episode)
        runs.append([pol.act(obs, {}) for _ in range(400)])
        np.testing.assert_allclose(pol.explain().values, plain.explain().values)
    assert runs[0] == runs[1]  # seeded by the episode
    other = np.array(runs[0]) != greedy
    # a random action differs from the argmax with probability 0.3 * 6/7 = 0.257
    assert 0.18 < other.mean() < 0.34, other.mean()
    assert set(runs[0]) == set(range(7))
    with pytest.raises(UserError):
        CorrespondenceSource.parse(["eps1.5"])


def test_unloop_takes_the_next_best_action_where_a_view_repeats(tmp_path):
    """With @unloop a policy that sees a view (and map) it saw before in the episode takes its
    best-valued action not yet taken there - so a greedy policy cannot go round the same loop - and
    its argmax wherever the view is new; a new episode forgets the views."""
    import torch

    from lvs.env import ServoNavEnv
    from lvs.errors import UserError
    from lvs.sources import CorrespondenceSource
    from train.models import ModelConfig, build_model, save_model
    from train.policy import PolicyController

    torch.manual_seed(0)
    save_model(build_model(ModelConfig(name="lvs", resolution=64)).eval(), tmp_path / "m")
    env = ServoNavEnv(resolution=64)
    a, _ = env.reset(seed=1)
    b, *_ = env.step(3)  # one step on: another view
    env.close()
    episode = type("E", (), {"start_pose": (1.0, 2.0, 0.5)})()
    pol = PolicyController.from_run(tmp_path / "m", CorrespondenceSource.parse(["unloop"]))
    assert pol.name == "m@unloop"
    pol.reset(episode)
    first = pol.act(a, {})
    order = [int(x) for x in np.argsort(-pol.explain().values, kind="stable")]
    assert first == order[0]
    b_first = pol.act(b, {})
    assert b_first == int(np.argmax(pol.explain().values))  # a new view: the argmax
    again = [pol.act(dict(a), {}) for _ in range(6)]  # the same view, five more times
    assert again == order[1:]  # each revisit: the best action not yet taken there
    assert pol.act(a, {}) in range(7)  # all tried: a random one
    assert pol.act(b, {}) != b_first  # b is a revisit too
    pol.reset(episode)
    assert pol.act(a, {}) == order[0]  # a new episode: no memory
    wide = PolicyController.from_run(tmp_path / "m", CorrespondenceSource.parse(["unloop8"]))
    assert (wide.name, wide._loops.tol) == ("m@unloop8", 8.0)  # @unloopT: revisits within T
    with pytest.raises(UserError):
        CorrespondenceSource.parse(["unloop-1"])


def test_mirror_tta_policy_is_mirror_equivariant(tmp_path):
    """With @mirror the policy averages its outputs on the map and on the mirrored map, so on the
    mirrored observation it must output the same values in reverse action order (a -> 6 - a)."""
    import torch

    from lvs.env import ServoNavEnv
    from lvs.sources import CorrespondenceSource
    from train.policy import PolicyController
    from train.models import ModelConfig, build_model, save_model

    torch.manual_seed(0)
    save_model(build_model(ModelConfig(name="lvs", resolution=64, coords=True, head_hidden=16)).eval(), tmp_path / "m")
    env = ServoNavEnv(resolution=64)
    obs, _ = env.reset(seed=1)
    env.close()
    flipped = dict(obs, correspondence=obs["correspondence"][:, ::-1].copy())
    flipped["correspondence"][..., 0] *= -1
    plain = PolicyController.from_run(tmp_path / "m")
    tta = PolicyController.from_run(tmp_path / "m", CorrespondenceSource.parse(["mirror"]))
    assert tta.name == "m@mirror"
    for pol in (plain, tta):
        pol.reset(type("E", (), {"start_pose": (0.0, 0.0, 0.0)})())
    v = []
    for o in (obs, flipped):
        assert 0 <= tta.act(o, {}) < 7
        v.append(tta.explain().values)
    np.testing.assert_allclose(v[1], v[0][::-1], rtol=1e-4, atol=1e-5)
    p = []
    for o in (obs, flipped):
        assert 0 <= plain.act(o, {}) < 7
        p.append(plain.explain().values)
    assert not np.allclose(p[1], p[0][::-1], rtol=1e-4, atol=1e-5)  # a random net alone is not


def test_track_turns_toward_where_the_target_was_last_seen(tmp_path):
    """@track: with an empty map (target out of view) the policy turns toward the bearing at which
    the real camera model last saw the target, less the turns taken since; with the target in view
    the policy acts; a model without a correspondence input is refused in one line."""
    import torch

    from lvs.errors import UserError
    from lvs.sources import CorrespondenceSource
    from train.models import ModelConfig, build_model, save_model
    from train.policy import PolicyController

    pose, K = (1.0, 2.0, 0.5), renderer_intrinsics(64)
    right = pose[2] - math.pi / 6  # a point 30 degrees clockwise of the heading, 2 m away
    point = np.array([[pose[0] + 2 * math.cos(right), pose[1] + 2 * math.sin(right), 0.5]])
    u, v = project(world_to_camera(point, pose), K)[0]
    assert u > K.cx  # clockwise is right in the image
    seen = np.zeros((64, 64, 3), np.float32)
    seen[int(v) - 1:int(v) + 2, int(u) - 1:int(u) + 2, 2] = 1.0
    empty = np.zeros_like(seen)
    torch.manual_seed(0)
    save_model(build_model(ModelConfig(name="lvs", resolution=64)).eval(), tmp_path / "m")
    pol = PolicyController.from_run(tmp_path / "m", CorrespondenceSource.parse(["track"]))
    assert pol.name == "m@track"
    obs = lambda cmap: {"rgb": np.zeros((64, 64, 3), np.uint8), "goal_rgb": np.zeros((64, 64, 3), np.uint8), "correspondence": cmap}  # noqa: E731
    pol.reset(type("E", (), {"start_pose": pose})())
    first = pol.act(obs(seen), {})
    assert first == int(np.argmax(pol.explain().values))  # in view: the policy's own action
    assert pol._track.bearing == pytest.approx(-math.pi / 6 - HEADING_OFFSETS[first], abs=0.06)
    pol._track.bearing = -math.pi / 6  # as if the policy had gone straight on
    assert pol.act(obs(empty), {}) == 1  # out of view: the -30 degree turn toward it
    assert pol.act(obs(empty), {}) == 3  # facing it now: straight on
    pol.reset(type("E", (), {"start_pose": pose})())
    assert pol._track.bearing is None  # a new episode forgets it
    save_model(build_model(ModelConfig(name="siamese", resolution=64)).eval(), tmp_path / "rgb")
    with pytest.raises(UserError, match="@track and @align need a policy that reads a correspondence map"):
        PolicyController.from_run(tmp_path / "rgb", CorrespondenceSource.parse(["track"]))
