import numpy as np
import pytest

from lvs.scenes import FAMILIES, ROBOT_RADIUS, VAL_TEXTURE_BASE, default_scene_ids, load_scene, make_scene, scene_id
from lvs.textures import PATTERNS, TextureSpec, make_texture


def test_default_split_sizes_and_disjoint_ids():
    train, val, test = default_scene_ids("train"), default_scene_ids("val"), default_scene_ids("test")
    assert len(train) == 16 and len(val) == 6 and len(test) == 6
    assert not set(train) & set(test) and not set(val) & (set(train) | set(test))
    assert {load_scene(s).family for s in test} == {load_scene(s).family for s in val} == set(FAMILIES)
    with pytest.raises(ValueError):
        default_scene_ids("validation")


def test_val_scenes_have_their_own_layouts_and_the_train_textures():
    """Val is held out in layout from both train and test; its surfaces draw from the train texture
    set, so the test split's texture families stay unseen by anything chosen on val."""
    split = {k: [load_scene(s) for s in default_scene_ids(k)] for k in ("train", "val", "test")}
    hashes = {k: {s.layout_hash for s in v} for k, v in split.items()}
    assert not hashes["val"] & (hashes["train"] | hashes["test"])
    pat = lambda scenes: {b.texture.pattern for s in scenes for b in s.boxes if b.texture.pattern != "plain"}
    assert pat(split["val"]) and pat(split["val"]) <= pat(split["train"]) and not pat(split["val"]) & pat(split["test"])
    assert all(s.split == "val" for s in split["val"])


def test_val_texture_block_shows_a_texture_set_of_its_own():
    """Val scenes from VAL_TEXTURE_BASE on draw from the val texture set: pattern generators disjoint
    from train's and test's, so a choice made there sees a texture shift without seeing the test's."""
    assert len({p for v in PATTERNS.values() for p in v}) == sum(len(v) for v in PATTERNS.values())
    block = [load_scene(scene_id(f, VAL_TEXTURE_BASE + i)) for i in range(2) for f in FAMILIES]
    assert all(s.split == "val" for s in block)
    sets = {b.texture.texture_set for s in block for b in s.boxes}
    pats = {b.texture.pattern for s in block for b in s.boxes} - {"plain"}
    assert sets == {"val", "plain"} and pats and pats <= set(PATTERNS["val"])
    below = load_scene(scene_id("corridor", VAL_TEXTURE_BASE - 1))
    assert {b.texture.texture_set for b in below.boxes} <= {"train", "plain"}
    # every val generator draws a real pattern: two tones, not a flat tile, and deterministic
    for p in PATTERNS["val"]:
        spec = TextureSpec("val", p, 7, 64, 64, (0.6, 0.4, 0.3))
        img = make_texture(spec)
        assert img.shape == (64, 64, 3) and img.std() > 10 and (img == make_texture(spec)).all()


def test_same_id_same_scene():
    for fam in FAMILIES:
        a, b = make_scene(fam, 3), make_scene(fam, 3)
        assert a.layout_hash == b.layout_hash
        assert [x.texture.key for x in a.boxes] == [x.texture.key for x in b.boxes]
        assert a.boxes == b.boxes
        assert make_scene(fam, 4).layout_hash != a.layout_hash


def test_train_and_test_disjoint_in_layout_and_textures():
    train = [load_scene(s) for s in default_scene_ids("train")]
    test = [load_scene(s) for s in default_scene_ids("test")]
    assert not {s.layout_hash for s in train} & {s.layout_hash for s in test}
    train_tex = set().union(*(s.texture_keys for s in train))
    test_tex = set().union(*(s.texture_keys for s in test))
    assert train_tex and test_tex and not train_tex & test_tex
    # not only different seeds: the test set uses other pattern generators
    pat = lambda scenes: {b.texture.pattern for s in scenes for b in s.boxes if b.texture.pattern != "plain"}
    assert not pat(train) & pat(test)
    assert all(s.split == "test" for s in test) and all(s.split == "train" for s in train)


def test_families_look_as_described():
    tex, plain, corr = make_scene("textured", 1), make_scene("nontextured", 1), make_scene("corridor", 1)
    assert any(b.kind == "furniture" for b in tex.boxes)
    assert not any(b.kind == "furniture" for b in plain.boxes)
    assert all(b.texture.pattern == "plain" for b in plain.boxes)
    assert all(b.texture.pattern != "plain" for b in corr.boxes if b.kind == "wall")
    # a corridor is long and thin: most of its bounding box is solid
    assert (corr.labels < 0).mean() > 0.4


def test_occupancy_and_collision_agree():
    rng = np.random.default_rng(0)
    for fam in FAMILIES:
        s = make_scene(fam, 2)
        occ = s.occupancy
        assert occ.dtype == bool and occ.any() and (~occ).any()
        for _ in range(50):
            x, y, _ = s.sample_free_pose(rng)
            assert not s.collides(x, y)
        # walls are obstacles: the centre of any wall collides
        wall = next(b for b in s.boxes if b.kind == "wall")
        assert s.collides(wall.center[0], wall.center[1])
        assert s.collides(-1.0, -1.0)  # outside the building


def test_the_robot_disc_collides_within_its_radius_of_a_wall():
    """collides() uses the robot's radius: a disc centred 1 cm less than ROBOT_RADIUS from a wall's
    face collides, one 1 cm more does not (in open floor otherwise)."""
    s = make_scene("nontextured", 0)
    checked = 0
    for w in (b for b in s.boxes if b.kind == "wall"):
        (cx, cy, _), (hx, hy, _) = w.center, w.half
        for sign in (-1, 1):
            # the middle of a long face, stepping away along its normal
            if hx < hy:
                at = lambda d: (cx + sign * (hx + d), cy)
            else:
                at = lambda d: (cx, cy + sign * (hy + d))
            far = at(ROBOT_RADIUS + 0.01)
            if s.inside(*far) and s.clearance_at(*far) == pytest.approx(ROBOT_RADIUS + 0.01, abs=1e-6):
                assert not s.collides(*far)
                assert s.collides(*at(ROBOT_RADIUS - 0.01))
                checked += 1
    assert checked >= 4
