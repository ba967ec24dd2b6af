"""The layout generator of ``lvs.scenes``: a grid of labelled cells (rooms joined by doorways, or a
corridor with 90-degree turns), walls merged into long boxes on every boundary except doorways,
textures per split, and furniture in the textured family. Deterministic from ``(family, index)``:
every random draw comes from seeds derived from the scene id (``_seed``)."""

from __future__ import annotations

import hashlib

import numpy as np

from lvs.scenes import FAMILIES, TEXTURE_PX, WALL_THICKNESS, Box, Scene, scene_id, split_of, texture_set_of
from lvs.textures import PATTERNS, TextureSpec, random_color


def _seed(family: str, index: int, what: str) -> int:
    d = hashlib.sha256(f"lvs-scene/{family}/{index}/{what}".encode()).digest()
    return int.from_bytes(d[:8], "little")


def _room_labels(rng: np.random.Generator) -> tuple[np.ndarray, set]:
    """Rooms on a 1 m grid: a rectangle split into 2-3 rooms, maybe with a corner cut; returns labels
    and the set of door edges ``(i, j, axis)`` (axis 0: between (i,j) and (i+1,j); 1: (i,j)-(i,j+1))."""
    nx, ny = int(rng.integers(7, 12)), int(rng.integers(6, 10))
    lab = np.zeros((nx, ny), dtype=int)
    k = int(rng.integers(3, nx - 2))
    lab[k:, :] = 1
    if rng.random() < 0.6:  # split the larger room across y
        m = int(rng.integers(2, ny - 2))
        if k >= nx - k:
            lab[:k, m:] = 2
        else:
            lab[k:, m:] = 2
    if rng.random() < 0.5:  # L-shaped building: cut a corner
        ci, cj = int(rng.integers(2, 4)), int(rng.integers(2, 4))
        corner = rng.integers(4)
        si = slice(0, ci) if corner % 2 == 0 else slice(nx - ci, nx)
        sj = slice(0, cj) if corner < 2 else slice(ny - cj, ny)
        trial = lab.copy()
        trial[si, sj] = -1
        if all((trial == r).sum() >= 6 for r in np.unique(lab)):
            lab = trial
    doors: set = set()
    rooms = [r for r in np.unique(lab) if r >= 0]
    for a in rooms:
        for b in rooms:
            if b <= a:
                continue
            cands = []
            for i in range(nx):
                for j in range(ny):
                    if i + 1 < nx and {lab[i, j], lab[i + 1, j]} == {a, b}:
                        cands.append((i, j, 0))
                    if j + 1 < ny and {lab[i, j], lab[i, j + 1]} == {a, b}:
                        cands.append((i, j, 1))
            if cands:
                c = cands[int(rng.integers(len(cands)))]
                doors.add(c)
                # sometimes a double-width doorway
                i, j, ax = c
                nb = (i, j + 1, 0) if ax == 0 else (i + 1, j, 1)
                if rng.random() < 0.4 and nb in cands:
                    doors.add(nb)
    return lab, doors


def _corridor_labels(rng: np.random.Generator) -> np.ndarray:
    """A self-avoiding walk of 3-5 straight segments with 90-degree turns on a coarse grid."""
    for _ in range(200):
        cells = [(0, 0)]
        d = np.array([1, 0])
        ok = True
        nseg = int(rng.integers(3, 6))
        for s in range(nseg):
            length = int(rng.integers(3, 7))
            for _ in range(length):
                nxt = (cells[-1][0] + int(d[0]), cells[-1][1] + int(d[1]))
                if nxt in cells:
                    ok = False
                    break
                cells.append(nxt)
            if not ok:
                break
            d = np.array([-d[1], d[0]]) if rng.random() < 0.5 else np.array([d[1], -d[0]])
        if not ok or len(set(cells)) != len(cells):
            continue
        # no two non-consecutive walk cells may touch sideways (keeps it one corridor)
        pos = {c: n for n, c in enumerate(cells)}
        touching = any(
            (c[0] + dx, c[1] + dy) in pos and abs(pos[(c[0] + dx, c[1] + dy)] - n) > 1
            for n, c in enumerate(cells)
            for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))
        )
        if touching:
            continue
        ci = np.array(cells)
        ci -= ci.min(axis=0)
        lab = -np.ones(tuple(ci.max(axis=0) + 1), dtype=int)
        lab[ci[:, 0], ci[:, 1]] = 0
        return lab
    raise RuntimeError("corridor generation failed")


def _wall_runs(lab: np.ndarray, doors: set) -> list[tuple[int, float, float, float, tuple]]:
    """Merged wall segments ``(axis, const, start, end, rooms)`` in cell units. axis 0: a wall at x=const
    spanning y in [start, end]; axis 1: at y=const spanning x."""
    nx, ny = lab.shape
    pad = -np.ones((nx + 2, ny + 2), dtype=int)
    pad[1:-1, 1:-1] = lab
    return _runs_along(pad, doors, 0, nx, ny) + _runs_along(pad, doors, 1, ny, nx)


def _runs_along(pad: np.ndarray, doors: set, axis: int, n_walls: int, n_cells: int) -> list:
    """The merged runs of one axis: wall ``k`` lies between cells ``k - 1`` and ``k`` across the axis,
    and a run goes on while the pair of rooms it separates stays the same (doors cut it)."""
    runs = []
    for k in range(n_walls + 1):
        cur = None  # (first cell, rooms) of the open run
        for m in range(n_cells + 1):
            edge = None
            if m < n_cells:
                if axis == 0:  # a wall at x = k, between columns k - 1 and k
                    a, b, door = pad[k, m + 1], pad[k + 1, m + 1], (k - 1, m, 0)
                else:  # at y = k
                    a, b, door = pad[m + 1, k], pad[m + 1, k + 1], (m, k - 1, 1)
                if a != b and door not in doors:
                    edge = (a, b)
            if cur is not None and edge != cur[1]:
                runs.append((axis, float(k), float(cur[0]), float(m), cur[1]))
                cur = None
            if edge is not None and cur is None:
                cur = (m, edge)
    return runs


def _texture(rng, tex_set: str, textured: bool, color=None) -> TextureSpec:
    color = color if color is not None else random_color(rng)
    if not textured:
        return TextureSpec("plain", "plain", 0, 1, 1, color)
    patterns = PATTERNS[tex_set]
    pat = patterns[int(rng.integers(len(patterns)))]
    return TextureSpec(tex_set, pat, int(rng.integers(2**31)), TEXTURE_PX, TEXTURE_PX, color)


def _place_furniture(rng, lab, cs, doors, tex_set, boxes_out):
    nx, ny = lab.shape
    door_pts = []
    for i, j, ax in doors:
        if ax == 0:
            door_pts.append(((i + 1) * cs, (j + 0.5) * cs))
        else:
            door_pts.append(((i + 0.5) * cs, (j + 1) * cs))
    placed: list[tuple[float, float, float, float]] = []
    target = int(rng.integers(3, 8))
    tries = 0
    while len(placed) < target and tries < 300:
        tries += 1
        kind = rng.choice(["table", "cabinet", "shelf", "sofa", "box"])
        sx, sy = {
            "table": (rng.uniform(0.8, 1.6), rng.uniform(0.6, 1.0)),
            "cabinet": (rng.uniform(0.5, 1.0), rng.uniform(0.4, 0.6)),
            "shelf": (rng.uniform(0.8, 1.8), rng.uniform(0.3, 0.45)),
            "sofa": (rng.uniform(1.4, 2.0), rng.uniform(0.7, 0.9)),
            "box": (rng.uniform(0.4, 0.7), rng.uniform(0.4, 0.7)),
        }[kind]
        hz = {"table": 0.75, "cabinet": 1.0, "shelf": 1.9, "sofa": 0.8, "box": 0.5}[kind] * rng.uniform(0.85, 1.15)
        if rng.random() < 0.5:
            sx, sy = sy, sx
        x = rng.uniform(sx / 2 + 0.06, nx * cs - sx / 2 - 0.06)
        y = rng.uniform(sy / 2 + 0.06, ny * cs - sy / 2 - 0.06)
        fp = (x - sx / 2, x + sx / 2, y - sy / 2, y + sy / 2)
        # whole footprint inside one room
        i0, i1 = int(fp[0] // cs), int(min(fp[1] // cs, nx - 1))
        j0, j1 = int(fp[2] // cs), int(min(fp[3] // cs, ny - 1))
        rooms = np.unique(lab[i0 : i1 + 1, j0 : j1 + 1])
        if len(rooms) != 1 or rooms[0] < 0:
            continue
        # keep doorways and passages open: 1.0 m from doors, 0.7 m between pieces
        if any(max(fp[0] - px, 0, px - fp[1]) ** 2 + max(fp[2] - py, 0, py - fp[3]) ** 2 < 1.0**2 for px, py in door_pts):
            continue
        if any(not (fp[1] + 0.7 < q[0] or q[1] + 0.7 < fp[0] or fp[3] + 0.7 < q[2] or q[3] + 0.7 < fp[2]) for q in placed):
            continue
        placed.append(fp)
        tex = _texture(rng, tex_set, True)
        boxes_out.append(Box((x, y, hz / 2), (sx / 2, sy / 2, hz / 2), "furniture", tex))


def _jitter(rng, rgb, amount: float = 0.12):
    return tuple(float(np.clip(c + rng.uniform(-amount, amount), 0.05, 0.95)) for c in rgb)


def generate(family: str, index: int) -> Scene:
    """Build scene ``(family, index)`` deterministically (``lvs.scenes.make_scene``)."""
    if family not in FAMILIES:
        raise ValueError(f"unknown scene family {family!r}; use one of {', '.join(FAMILIES)}")
    if index < 0:
        raise ValueError(f"scene index must be >= 0, got {index}")
    split, tex_set = split_of(index), texture_set_of(index)
    rng = np.random.default_rng(_seed(family, index, "layout"))
    look = np.random.default_rng(_seed(family, index, "look"))
    textured = family != "nontextured"
    if family == "corridor":
        cs = float(rng.uniform(1.6, 2.2))
        lab, doors = _corridor_labels(rng), set()
        wall_h = 2.6
    else:
        cs = 1.0
        lab, doors = _room_labels(rng)
        wall_h = 2.5
    boxes: list[Box] = []
    nx, ny = lab.shape
    W, H = nx * cs, ny * cs
    t = WALL_THICKNESS / 2
    room_colors = {r: random_color(look) for r in np.unique(lab)}
    for axis, const, a, b, rooms in _wall_runs(lab, doors):
        length = (b - a) * cs
        color = None
        if family == "nontextured":  # plain walls: the room's colour, each wall a little different
            color = _jitter(look, room_colors[max(rooms)])
        tex = _texture(look, tex_set, textured, color)
        if axis == 0:
            c = (const * cs, (a + b) / 2 * cs, wall_h / 2)
            half = (t, length / 2 + t, wall_h / 2)
        else:
            c = ((a + b) / 2 * cs, const * cs, wall_h / 2)
            half = (length / 2 + t, t, wall_h / 2)
        boxes.append(Box(c, half, "wall", tex))
    floor_color = random_color(look, sat=(0.1, 0.5), val=(0.35, 0.75))
    boxes.append(Box((W / 2, H / 2, -0.01), (W / 2 + 0.2, H / 2 + 0.2, 0.01), "floor",
                     _texture(look, tex_set, textured, floor_color)))
    ceil_color = random_color(look, sat=(0.0, 0.1), val=(0.85, 0.97))
    boxes.append(Box((W / 2, H / 2, wall_h + 0.01), (W / 2 + 0.2, H / 2 + 0.2, 0.01), "ceiling",
                     TextureSpec("plain", "plain", 0, 1, 1, ceil_color)))
    if family == "textured":
        _place_furniture(rng, lab, cs, doors, tex_set, boxes)
    return Scene(scene_id(family, index), family, index, split, cs, lab, boxes, wall_h)
