"""Procedural indoor scenes (numpy only), deterministic from ``(family, index)``.

A layout is a grid of cells, each labelled with a room id (``-1`` = solid, outside the building).
Walls stand on every boundary between differently labelled cells except doorways; they are merged
into long boxes. Families (the paper's Table III):

- ``textured``: 2-3 furnished rooms joined by doorways, procedurally textured walls, floor, furniture;
- ``nontextured``: the same kind of rooms, plain-coloured walls and floor, no furniture;
- ``corridor``: a long corridor with 90-degree turns, textured walls.

Scene ids are ``"{family}_{index:04d}"``. Indices below ``VAL_INDEX_BASE`` are training scenes,
indices from ``VAL_INDEX_BASE`` validation scenes and from ``TEST_INDEX_BASE`` on test scenes. Every
index has its own layout seed, so the three splits never share a layout. Test scenes use the test
texture set (disjoint pattern generators, see ``lvs.textures``); validation scenes use the train
texture set: val exists for choosing (checkpoints, variants, settings), and giving it the test's
unseen texture families would let those choices see test-split appearance, so the only texture
shift stays the one the test split measures, once.

Collision checks and free-space sampling use the scene's 2D footprint (exact disc-vs-box tests and a
rasterised occupancy / clearance map); the simulator only renders.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np

from lvs.textures import PATTERNS, TextureSpec, random_color

FAMILIES = ("textured", "nontextured", "corridor")
VAL_INDEX_BASE = 500
TEST_INDEX_BASE = 1000
SPLITS = ("train", "val", "test")
#: Default split: 16 train + 6 test scenes across the families (the paper's scene counts), and 6
#: validation scenes (2 per family) of their own.
DEFAULT_COUNTS = {
    "train": {"textured": 6, "nontextured": 5, "corridor": 5},
    "val": {"textured": 2, "nontextured": 2, "corridor": 2},
    "test": {"textured": 2, "nontextured": 2, "corridor": 2},
}
SPLIT_BASE = {"train": 0, "val": VAL_INDEX_BASE, "test": TEST_INDEX_BASE}

ROBOT_RADIUS = 0.18
WALL_THICKNESS = 0.1
OCC_RESOLUTION = 0.05  # metres per occupancy cell
TEXTURE_PX = 256  # square texture tiles, repeated every TEXTURE_TILE_M metres
TEXTURE_TILE_M = 4.0


@dataclass(frozen=True)
class Box:
    """An axis-aligned box: centre and half extents in metres, plus its look."""

    center: tuple[float, float, float]
    half: tuple[float, float, float]
    kind: str  # wall | floor | ceiling | furniture
    texture: TextureSpec

    @property
    def footprint(self) -> tuple[float, float, float, float]:
        cx, cy, _ = self.center
        hx, hy, _ = self.half
        return (cx - hx, cx + hx, cy - hy, cy + hy)


@dataclass
class Scene:
    scene_id: str
    family: str
    index: int
    split: str
    cell_size: float
    labels: np.ndarray  # (nx, ny) int, -1 solid
    boxes: list[Box] = field(default_factory=list)
    wall_height: float = 2.5

    # ------------------------------------------------------------------ geometry
    @property
    def extent(self) -> tuple[float, float]:
        nx, ny = self.labels.shape
        return nx * self.cell_size, ny * self.cell_size

    @cached_property
    def obstacles(self) -> np.ndarray:
        """``(N, 4)`` footprints ``[xmin, xmax, ymin, ymax]`` of walls and furniture."""
        fp = [b.footprint for b in self.boxes if b.kind in ("wall", "furniture")]
        return np.asarray(fp, dtype=float).reshape(-1, 4)

    def clearance_at(self, x: float, y: float) -> float:
        """Exact distance from (x, y) to the nearest obstacle footprint (0 inside one, or outside)."""
        if not self.inside(x, y):
            return 0.0
        o = self.obstacles
        dx = np.maximum(np.maximum(o[:, 0] - x, 0.0), x - o[:, 1])
        dy = np.maximum(np.maximum(o[:, 2] - y, 0.0), y - o[:, 3])
        return float(np.min(np.hypot(dx, dy))) if len(o) else float("inf")

    def inside(self, x: float, y: float) -> bool:
        nx, ny = self.labels.shape
        i, j = int(math.floor(x / self.cell_size)), int(math.floor(y / self.cell_size))
        return 0 <= i < nx and 0 <= j < ny and self.labels[i, j] >= 0

    def collides(self, x: float, y: float, radius: float = ROBOT_RADIUS) -> bool:
        """Whether a robot disc at (x, y) overlaps an obstacle or leaves the building."""
        return self.clearance_at(x, y) < radius

    def segment_collides(self, p0, p1, radius: float = ROBOT_RADIUS, step: float = 0.025) -> bool:
        """Sweep the disc from p0 to p1 (positions) and report any collision along the way."""
        n = max(1, int(math.ceil(math.hypot(p1[0] - p0[0], p1[1] - p0[1]) / step)))
        t = np.arange(1, n + 1) / n
        x = p0[0] + t * (p1[0] - p0[0])
        y = p0[1] + t * (p1[1] - p0[1])
        nx, ny = self.labels.shape
        i, j = np.floor(x / self.cell_size).astype(int), np.floor(y / self.cell_size).astype(int)
        if (i < 0).any() or (j < 0).any() or (i >= nx).any() or (j >= ny).any() or (self.labels[i, j] < 0).any():
            return True
        o = self.obstacles
        # only footprints that meet the segment's bounding box grown by the radius can be within
        # `radius` of a sample point (an exact prefilter: it skips the sweep on most steps)
        o = o[(o[:, 0] < max(p0[0], p1[0]) + radius) & (o[:, 1] > min(p0[0], p1[0]) - radius)
              & (o[:, 2] < max(p0[1], p1[1]) + radius) & (o[:, 3] > min(p0[1], p1[1]) - radius)]
        if not len(o):
            return False
        dx = np.maximum(np.maximum(o[None, :, 0] - x[:, None], 0.0), x[:, None] - o[None, :, 1])
        dy = np.maximum(np.maximum(o[None, :, 2] - y[:, None], 0.0), y[:, None] - o[None, :, 3])
        return bool((dx * dx + dy * dy < radius * radius).any())

    @cached_property
    def occupancy(self) -> np.ndarray:
        """Boolean occupancy map (rows = y, cols = x) at ``OCC_RESOLUTION``; True = blocked or outside."""
        w, h = self.extent
        nx, ny = int(math.ceil(w / OCC_RESOLUTION)), int(math.ceil(h / OCC_RESOLUTION))
        xs = (np.arange(nx) + 0.5) * OCC_RESOLUTION
        ys = (np.arange(ny) + 0.5) * OCC_RESOLUTION
        ci = np.minimum((xs / self.cell_size).astype(int), self.labels.shape[0] - 1)
        cj = np.minimum((ys / self.cell_size).astype(int), self.labels.shape[1] - 1)
        occ = (self.labels[ci][:, cj] < 0).T.copy()
        for xmin, xmax, ymin, ymax in self.obstacles:
            i0, i1 = int(np.floor(xmin / OCC_RESOLUTION)), int(np.ceil(xmax / OCC_RESOLUTION))
            j0, j1 = int(np.floor(ymin / OCC_RESOLUTION)), int(np.ceil(ymax / OCC_RESOLUTION))
            occ[max(j0, 0) : max(j1, 0), max(i0, 0) : max(i1, 0)] = True
        return occ

    @cached_property
    def clearance_map(self) -> np.ndarray:
        """Distance in metres from each occupancy cell centre to the nearest blocked cell."""
        free = (~self.occupancy).astype(np.uint8)
        free = np.pad(free, 1)  # the border counts as blocked
        d = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
        return d.astype(np.float32) * OCC_RESOLUTION

    def free_cells(self, clearance: float) -> np.ndarray:
        """``(N, 2)`` world (x, y) of occupancy cells with at least ``clearance`` metres of room."""
        j, i = np.nonzero(self.clearance_map >= clearance)
        return np.stack([(i + 0.5) * OCC_RESOLUTION, (j + 0.5) * OCC_RESOLUTION], axis=1)

    def sample_free_pose(self, rng: np.random.Generator, clearance: float = ROBOT_RADIUS + 0.1):
        cells = self.free_cells(clearance)
        if len(cells) == 0:
            raise RuntimeError(f"scene {self.scene_id} has no free space with clearance {clearance}")
        x, y = cells[rng.integers(len(cells))]
        x += rng.uniform(-0.5, 0.5) * OCC_RESOLUTION
        y += rng.uniform(-0.5, 0.5) * OCC_RESOLUTION
        return (float(x), float(y), float(rng.uniform(-math.pi, math.pi)))

    def free_distance_ahead(self, pose, max_dist: float = 4.0, radius: float = ROBOT_RADIUS) -> float:
        """How far the disc can drive straight along the pose's heading before colliding."""
        x, y, th = pose
        c, s = math.cos(th), math.sin(th)
        d = 0.0
        while d < max_dist:
            nd = d + 0.05
            if self.collides(x + nd * c, y + nd * s, radius):
                return d
            d = nd
        return max_dist

    @cached_property
    def layout_hash(self) -> str:
        h = hashlib.sha1(np.ascontiguousarray(self.labels).tobytes())
        h.update(np.round(self.obstacles, 3).tobytes())
        return h.hexdigest()[:16]

    @property
    def texture_keys(self) -> set[str]:
        return {b.texture.key for b in self.boxes if b.texture.pattern != "plain"}


# ---------------------------------------------------------------------------- scene ids


def scene_id(family: str, index: int) -> str:
    return f"{family}_{index:04d}"


def parse_scene_id(sid: str) -> tuple[str, int]:
    family, _, idx = sid.rpartition("_")
    if family not in FAMILIES or not idx.isdigit():
        raise ValueError(f"bad scene id {sid!r}; expected FAMILY_NNNN with FAMILY in {FAMILIES}")
    return family, int(idx)


def split_of(index: int) -> str:
    return "test" if index >= TEST_INDEX_BASE else ("val" if index >= VAL_INDEX_BASE else "train")


def default_scene_ids(split: str) -> list[str]:
    """The default 16 train / 6 val / 6 test scene ids, families interleaved (so that any prefix of
    a round-robin over them covers every family)."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; use one of {', '.join(SPLITS)}")
    counts, base = DEFAULT_COUNTS[split], SPLIT_BASE[split]
    return [scene_id(f, base + i) for i in range(max(counts.values())) for f in FAMILIES if i < counts[f]]


# ---------------------------------------------------------------------------- generation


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
    runs = []
    # walls at x = i (between column i-1 and i), spanning y
    for i in range(nx + 1):
        cur = None
        for j in range(ny + 1):
            edge = None
            if j < ny:
                a, b = pad[i, j + 1], pad[i + 1, j + 1]
                if a != b and (i - 1, j, 0) not in doors:
                    edge = (a, b)
            if cur is not None and (edge != cur[2]):
                runs.append((0, float(i), float(cur[0]), float(j), cur[2]))
                cur = None
            if edge is not None and cur is None:
                cur = (j, None, edge)
    for j in range(ny + 1):
        cur = None
        for i in range(nx + 1):
            edge = None
            if i < nx:
                a, b = pad[i + 1, j], pad[i + 1, j + 1]
                if a != b and (i, j - 1, 1) not in doors:
                    edge = (a, b)
            if cur is not None and (edge != cur[2]):
                runs.append((1, float(j), float(cur[0]), float(i), cur[2]))
                cur = None
            if edge is not None and cur is None:
                cur = (i, None, edge)
    return runs


def _texture(rng, split: str, textured: bool, color=None) -> TextureSpec:
    color = color if color is not None else random_color(rng)
    if not textured:
        return TextureSpec("plain", "plain", 0, 1, 1, color)
    tex_set = "test" if split == "test" else "train"  # val scenes: train textures (module docstring)
    patterns = PATTERNS[tex_set]
    pat = patterns[int(rng.integers(len(patterns)))]
    return TextureSpec(tex_set, pat, int(rng.integers(2**31)), TEXTURE_PX, TEXTURE_PX, color)


def _place_furniture(rng, lab, cs, doors, split, boxes_out):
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
        tex = _texture(rng, split, True)
        boxes_out.append(Box((x, y, hz / 2), (sx / 2, sy / 2, hz / 2), "furniture", tex))


def _jitter(rng, rgb, amount: float = 0.12):
    return tuple(float(np.clip(c + rng.uniform(-amount, amount), 0.05, 0.95)) for c in rgb)


def make_scene(family: str, index: int) -> Scene:
    """Build scene ``(family, index)`` deterministically."""
    if family not in FAMILIES:
        raise ValueError(f"unknown scene family {family!r}; use one of {', '.join(FAMILIES)}")
    if index < 0:
        raise ValueError(f"scene index must be >= 0, got {index}")
    split = split_of(index)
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
        tex = _texture(look, split, textured, color)
        if axis == 0:
            c = (const * cs, (a + b) / 2 * cs, wall_h / 2)
            half = (t, length / 2 + t, wall_h / 2)
        else:
            c = ((a + b) / 2 * cs, const * cs, wall_h / 2)
            half = (length / 2 + t, t, wall_h / 2)
        boxes.append(Box(c, half, "wall", tex))
    floor_color = random_color(look, sat=(0.1, 0.5), val=(0.35, 0.75))
    boxes.append(Box((W / 2, H / 2, -0.01), (W / 2 + 0.2, H / 2 + 0.2, 0.01), "floor",
                     _texture(look, split, textured, floor_color)))
    ceil_color = random_color(look, sat=(0.0, 0.1), val=(0.85, 0.97))
    boxes.append(Box((W / 2, H / 2, wall_h + 0.01), (W / 2 + 0.2, H / 2 + 0.2, 0.01), "ceiling",
                     TextureSpec("plain", "plain", 0, 1, 1, ceil_color)))
    if family == "textured":
        _place_furniture(rng, lab, cs, doors, split, boxes)
    return Scene(scene_id(family, index), family, index, split, cs, lab, boxes, wall_h)


def load_scene(sid: str) -> Scene:
    family, index = parse_scene_id(sid)
    return make_scene(family, index)
