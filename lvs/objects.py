"""Object goals: the target is a furniture piece given by its image crop, not the whole goal view.

How a crop becomes a goal (the definition every controller and dataset shares):

- **Which pixels are the object.** A pixel of a view shows furniture box ``i`` of the scene when its
  surface point (from the view's metric depth and pose) lies within ``OBJECT_TOL`` of that box.
  This is exact in our simulator (the boxes are the scene's geometry), needs no segmentation
  render, and gives the same labels from the goal view's depth at datagen and at evaluation.
- **The crop.** The object's tight pixel box in the goal view, widened by ``BOX_MARGIN`` of its
  size on each side and clipped to the image: ``(x0, y0, x1, y1)``, pixels ``x0 <= u < x1``,
  ``y0 <= v < y1``. The goal image a controller receives is the goal view with every pixel
  outside the crop set to black (the crop in place, the image size unchanged), so a policy, IBVS
  and the learned estimator take it as they take a view goal.
- **Its correspondence.** The GT map current -> goal view (CONTRACTS §2) restricted to the pixels
  whose match lands inside the crop: the map "between the current view and the crop".
- **Sampling.** An object qualifies when its pixels cover ``OBJECT_SHARE`` (2-60%) of the goal
  view, and the pair's overlap check (1/256 of the image) counts the restricted map's pixels.
- **Reaching it.** Besides the usual pose success, an episode *reaches the object* when, in the
  final view, the object is visible, its crop (same margin rule) has IoU >= ``REACH_IOU`` with the
  goal crop and its apparent size (the square root of the crop's area) is within ``REACH_SIZE`` of
  the goal crop's. This does not depend on the exact pose the crop was taken from.

numpy only.
"""

from __future__ import annotations

import math

import numpy as np

from lvs.camera import CAMERA_HEIGHT, Intrinsics, pixel_rays

OBJECT_TOL = 0.02  # metres: a surface point this close to a furniture box belongs to it
BOX_MARGIN = 0.1  # of the tight box's width / height, on each side
OBJECT_SHARE = (0.02, 0.60)  # of the goal view's pixels
REACH_IOU = 0.5
REACH_SIZE = 0.25  # +-25% in apparent size
NO_BOX = (-1, -1, -1, -1)


def world_points(depth: np.ndarray, pose, K: Intrinsics) -> np.ndarray:
    """``H x W x 3`` world coordinates of every pixel's surface point (z-depth ``depth``)."""
    ru, rv = pixel_rays(K)
    z = np.asarray(depth, np.float32)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    # camera axes in the world: x right = (s, -c, 0), y down = (0, 0, -1), z forward = (c, s, 0)
    x = pose[0] + z * (c + ru * s)
    y = pose[1] + z * (s - ru * c)
    h = CAMERA_HEIGHT - z * rv
    return np.stack([x, y, h], -1)


def furniture(scene) -> list[int]:
    """Indices into ``scene.boxes`` of the furniture pieces (the possible object goals)."""
    return [i for i, b in enumerate(scene.boxes) if b.kind == "furniture"]


def crop_share_problem(goal: str | None, share: float | None, scenes: dict, cli: bool = False) -> str | None:
    """Why a mixed-goal crop share ``share`` cannot apply to ``scenes`` (id -> scene), or None: it
    needs ``goal="mixed"``, a share from 0 to 1 and, above 0, a furnished scene. ``cli`` names the
    command-line flags instead of the keyword arguments."""
    if share is None:
        return None
    what, mixed = (f"--crop-share {share}", "--goal mixed") if cli else (f"crop_share={share!r}", "goal='mixed'")
    if not (goal == "mixed" and 0 <= share <= 1):
        return f"{what} needs {mixed} and a share from 0 to 1"
    if share and not any(furniture(sc) for sc in scenes.values()):
        return f"{what} needs furniture, and scenes {', '.join(scenes)} have none; add textured scenes"
    return None


def object_labels(depth: np.ndarray, pose, K: Intrinsics, scene) -> np.ndarray:
    """``H x W`` int16: the ``scene.boxes`` index of the furniture piece each pixel shows, or -1."""
    p = world_points(depth, pose, K)
    out = np.full(p.shape[:2], -1, np.int16)
    for i in furniture(scene):
        b = scene.boxes[i]
        inside = np.ones(out.shape, bool)
        for a in range(3):
            inside &= np.abs(p[..., a] - b.center[a]) <= b.half[a] + OBJECT_TOL
        out[inside & (out < 0)] = i
    return out


def tight_box(mask: np.ndarray) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)`` of the pixels of ``mask`` (exclusive ends), or ``NO_BOX`` when empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return NO_BOX
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


def crop_box(mask: np.ndarray, margin: float = BOX_MARGIN) -> tuple[int, int, int, int]:
    """The crop of an object's pixels: its tight box widened by ``margin`` of its size, clipped."""
    x0, y0, x1, y1 = tight_box(mask)
    if x0 < 0:
        return NO_BOX
    h, w = mask.shape
    mx, my = margin * (x1 - x0), margin * (y1 - y0)
    return (max(0, int(math.floor(x0 - mx))), max(0, int(math.floor(y0 - my))),
            min(w, int(math.ceil(x1 + mx))), min(h, int(math.ceil(y1 + my))))


def candidates(labels: np.ndarray, share: tuple[float, float] = OBJECT_SHARE) -> list[int]:
    """Objects of a labelled goal view whose pixels cover ``share`` of the image, by index."""
    ids, counts = np.unique(labels[labels >= 0], return_counts=True)
    n = labels.size
    return [int(i) for i, c in zip(ids, counts) if share[0] * n <= c <= share[1] * n]


def mask_outside(img: np.ndarray, box) -> np.ndarray:
    """A copy of ``img`` with every pixel outside ``box`` set to zero (black)."""
    x0, y0, x1, y1 = box
    out = np.zeros_like(img)
    out[y0:y1, x0:x1] = img[y0:y1, x0:x1]
    return out


def restrict_map(cmap: np.ndarray, box) -> np.ndarray:
    """The map with only the pixels whose match lands inside ``box`` of the goal image still valid
    (invalid pixels all zero, as CONTRACTS §2 says)."""
    h, w = cmap.shape[:2]
    u = np.arange(w, dtype=np.float32)[None, :] + cmap[..., 0]
    v = np.arange(h, dtype=np.float32)[:, None] + cmap[..., 1]
    x0, y0, x1, y1 = box
    keep = (cmap[..., 2] > 0.5) & (u >= x0 - 0.5) & (u < x1 - 0.5) & (v >= y0 - 0.5) & (v < y1 - 0.5)
    return cmap * keep[..., None]


def iou(a, b) -> float:
    """Intersection over union of two ``(x0, y0, x1, y1)`` boxes (0 if either is ``NO_BOX``)."""
    if a[0] < 0 or b[0] < 0:
        return 0.0
    ix = max(0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def size_ratio(a, b) -> float:
    """Apparent size of box ``a`` over box ``b``: the square root of their areas' ratio."""
    if a[0] < 0 or b[0] < 0:
        return 0.0
    return math.sqrt(max((a[2] - a[0]) * (a[3] - a[1]), 0) / max((b[2] - b[0]) * (b[3] - b[1]), 1))


def reached(final_labels: np.ndarray, obj: int, goal_box) -> dict:
    """Whether a final view reaches object ``obj`` of crop ``goal_box``: its crop's IoU with the goal
    crop and its apparent size, and the verdict (``REACH_IOU``, ``REACH_SIZE``)."""
    box = crop_box(final_labels == obj)
    o, r = iou(box, goal_box), size_ratio(box, goal_box)
    return {"object_box": box, "object_iou": o, "object_size_ratio": r,
            "object_success": bool(o >= REACH_IOU and abs(r - 1.0) <= REACH_SIZE)}


def jitter_box(box, sigma: float, scale_sigma: float, shape: tuple[int, int], rng: np.random.Generator):
    """A detector's box: ``box`` shifted by N(0, sigma) of its size and scaled by exp(N(0, scale_sigma)),
    clipped to the image and at least 2 px wide and high."""
    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    cx, cy = (x0 + x1) / 2 + rng.normal(0, sigma) * w, (y0 + y1) / 2 + rng.normal(0, sigma) * h
    k = math.exp(rng.normal(0, scale_sigma))
    H, W = shape
    nx0, nx1 = int(round(cx - k * w / 2)), int(round(cx + k * w / 2))
    ny0, ny1 = int(round(cy - k * h / 2)), int(round(cy + k * h / 2))
    nx0, ny0 = min(max(nx0, 0), W - 2), min(max(ny0, 0), H - 2)
    return nx0, ny0, max(min(nx1, W), nx0 + 2), max(min(ny1, H), ny0 + 2)


def truncate_box(box, part: float, rng: np.random.Generator):
    """A partial detection: ``box`` without the strip of ``part`` of its width or height on one side
    drawn at random (as an occluder or a mask that misses part of the object would leave it), at
    least 2 px wide and high."""
    x0, y0, x1, y1 = box
    side = int(rng.integers(4))  # left, right, top, bottom
    if side < 2:
        cut = min(int(round(part * (x1 - x0))), x1 - x0 - 2)
        return (x0 + cut, y0, x1, y1) if side == 0 else (x0, y0, x1 - cut, y1)
    cut = min(int(round(part * (y1 - y0))), y1 - y0 - 2)
    return (x0, y0 + cut, x1, y1) if side == 2 else (x0, y0, x1, y1 - cut)
