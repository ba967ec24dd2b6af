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
texture set (disjoint pattern generators, see ``lvs.textures``). Validation scenes below
``VAL_TEXTURE_BASE`` (the default val scenes among them) use the train texture set; val scenes from
``VAL_TEXTURE_BASE`` on use a val texture set of their own, disjoint from both. Val exists for
choosing (checkpoints, variants, settings): giving it the test's unseen texture families would let
those choices see test-split appearance, while its own unseen families let a choice see *a* texture
shift, as the test split's is, without seeing the test's (``texture_set_of``).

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

from lvs.textures import TextureSpec

FAMILIES = ("textured", "nontextured", "corridor")
VAL_INDEX_BASE = 500
TEST_INDEX_BASE = 1000
#: Val scenes from this index on show the val texture set (unseen in training, disjoint from test's).
VAL_TEXTURE_BASE = 750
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

    def sample_open_pose(self, rng: np.random.Generator, clearance: float, ahead: float, tries: int = 10_000):
        """A free pose (``sample_free_pose``) with ``ahead`` metres of open floor along its heading;
        the draws are those of ``sample_free_pose`` repeated, so a seed gives the same pose."""
        for _ in range(tries):
            pose = self.sample_free_pose(rng, clearance)
            if self.free_distance_ahead(pose, ahead) >= ahead:
                return pose
        raise RuntimeError(f"scene {self.scene_id}: no free pose with {ahead} m open ahead in {tries} draws")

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


def texture_set_of(index: int) -> str:
    """The texture set a scene's textured surfaces draw from (module docstring)."""
    split = split_of(index)
    return "val" if split == "val" and index >= VAL_TEXTURE_BASE else ("test" if split == "test" else "train")


def default_scene_ids(split: str) -> list[str]:
    """The default 16 train / 6 val / 6 test scene ids, families interleaved (so that any prefix of
    a round-robin over them covers every family)."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; use one of {', '.join(SPLITS)}")
    counts, base = DEFAULT_COUNTS[split], SPLIT_BASE[split]
    return [scene_id(f, base + i) for i in range(max(counts.values())) for f in FAMILIES if i < counts[f]]


def make_scene(family: str, index: int) -> Scene:
    """Build scene ``(family, index)`` deterministically (the layout generator: ``lvs.scenegen``)."""
    from lvs.scenegen import generate

    return generate(family, index)


def load_scene(sid: str) -> Scene:
    family, index = parse_scene_id(sid)
    return make_scene(family, index)
