"""Dense ground-truth correspondence between two views of the planar robot (CONTRACTS §2), and the
corruptions the paper studies. numpy (+ OpenCV's box filter for smoothing); pure functions.

For current pixel (u, v) the goal view sees the same surface point at (u + du, v + dv). Both cameras
share the same height and a horizontal optical axis, so the transform between them is a rotation
about the vertical axis plus a horizontal translation; the maths below uses that to stay cheap.
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np

from lvs.camera import NEAR, Intrinsics, pixel_rays

DEPTH_TOLERANCE = 0.1
MAX_VALID_DEPTH = 0.99 * 30.0


@lru_cache(maxsize=8)
def _grid(K: Intrinsics):
    ru, rv = pixel_rays(K)
    u = np.arange(K.width, dtype=np.float32)[None, :]
    v = np.arange(K.height, dtype=np.float32)[:, None]
    return ru, rv, u, v


def correspondence_map(depth: np.ndarray, pose, goal_depth: np.ndarray, goal_pose, K: Intrinsics) -> np.ndarray:
    """``H x W x 3`` float32 map ``(du, dv, valid)`` from the current view at ``pose`` to the goal view.

    ``depth`` and ``goal_depth`` are metric z-depth images of the two views. A pixel is valid when its
    surface point is in front of the goal camera, lands inside the goal image and agrees with the goal
    depth at the nearest goal pixel within ``DEPTH_TOLERANCE`` metres. Invalid pixels are all zero.
    """
    if K.fx != K.fy:
        raise ValueError("correspondence_map assumes square pixels (fx == fy)")
    ru, rv, u, v = _grid(K)
    Z = np.asarray(depth, dtype=np.float32)
    Zg_img = np.asarray(goal_depth, dtype=np.float32)
    dth = goal_pose[2] - pose[2]
    c, s = np.float32(math.cos(dth)), np.float32(math.sin(dth))
    # translation of the current camera centre, expressed in the goal camera's (x right, z forward)
    ex, ey = pose[0] - goal_pose[0], pose[1] - goal_pose[1]
    cg, sg = math.cos(goal_pose[2]), math.sin(goal_pose[2])
    tx = np.float32(ex * sg - ey * cg)
    tz = np.float32(ex * cg + ey * sg)

    # With r = (u - cx)/f the goal-frame coordinates are x_g = Z (s + r c) + tx, z_g = Z (c - r s) + tz,
    # so du = f (x_g - r z_g) / z_g = f (Z s (1 + r^2) + tx - r tz) / z_g: per-column factors only.
    # (For identical poses s = tx = tz = 0 and the offsets are exactly zero.)
    r = ru[0]
    col_b = c - r * s
    col_a = s * (1 + r * r)
    col_t = tx - r * tz
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        zg = Z * col_b
        zg += tz
        inv = np.float32(K.fx) / zg  # fx == fy for the square pinhole
        du = Z * col_a
        du += col_t
        du *= inv
        dv = Z * (1 - col_b)
        dv -= tz
        dv *= rv
        dv *= inv
        ug = du + u[0]
        vg = dv + v
    half = np.float32(0.5)
    valid = zg > NEAR
    valid &= Z < MAX_VALID_DEPTH
    valid &= ug >= -half
    valid &= ug < K.width - half
    valid &= vg >= -half
    valid &= vg < K.height - half
    # nearest goal pixel (in range wherever valid; truncation == floor there; NaN/inf where invalid)
    with np.errstate(invalid="ignore"):
        ui = (ug + half).astype(np.int32)
        vi = (vg + half).astype(np.int32)
    flat = vi * K.width
    flat += ui
    flat *= valid
    zg_seen = np.take(Zg_img.reshape(-1), flat)  # np.take: ~2x faster than fancy indexing here
    zg_seen -= zg
    valid &= np.abs(zg_seen) < DEPTH_TOLERANCE
    zero = np.float32(0.0)
    # where() clears the NaN/inf that invalid pixels may hold; merge interleaves the three planes
    return cv2.merge([np.where(valid, du, zero), np.where(valid, dv, zero), valid.astype(np.float32)])


def overlap(cmap: np.ndarray) -> int:
    """Number of valid pixels of a correspondence map."""
    return int(np.count_nonzero(cmap[..., 2] > 0.5))


def min_overlap(width: int, height: int) -> int:
    """The qualifying overlap, 1/256 of the image (16 x 16 at 256 x 256)."""
    return int(math.ceil(width * height / 256))


# --------------------------------------------------------------------------- corruptions


def add_offset_noise(cmap: np.ndarray, sigma_px: float, rng: np.random.Generator) -> np.ndarray:
    """Gaussian noise of std ``sigma_px`` on the offsets of valid pixels."""
    out = cmap.copy()
    if sigma_px > 0:
        valid = out[..., 2:3] > 0.5
        noise = rng.normal(0.0, sigma_px, size=out[..., :2].shape).astype(np.float32)
        out[..., :2] += noise * valid
    return out


def drop_coverage(cmap: np.ndarray, coverage: float, rng: np.random.Generator) -> np.ndarray:
    """Keep each valid correspondence with probability ``coverage``; dropped pixels become invalid zeros."""
    if not 0.0 <= coverage <= 1.0:
        raise ValueError(f"coverage must be in [0, 1], got {coverage}")
    out = cmap.copy()
    drop = rng.random(out.shape[:2]) >= coverage
    out[drop] = 0.0
    return out


def smooth(cmap: np.ndarray, kernel: int = 5) -> np.ndarray:
    """Averaging filter over the map (the paper's test-time smoothing).

    Offsets are averaged over the valid pixels of each ``kernel x kernel`` window (a normalised box
    filter), so holes left by dropout are filled from their neighbours; a pixel is valid after
    smoothing when any pixel of its window was.
    """
    if kernel <= 1:
        return cmap.copy()
    valid = cmap[..., 2].astype(np.float32)
    num = cv2.blur(cmap[..., :2] * valid[..., None], (kernel, kernel), borderType=cv2.BORDER_CONSTANT)
    den = cv2.blur(valid, (kernel, kernel), borderType=cv2.BORDER_CONSTANT)
    out = np.zeros_like(cmap)
    has = den > 1e-6
    out[..., 0] = np.where(has, num[..., 0] / np.maximum(den, 1e-6), 0.0)
    out[..., 1] = np.where(has, num[..., 1] / np.maximum(den, 1e-6), 0.0)
    out[..., 2] = has
    return out


def warp_goal_to_current(goal_img: np.ndarray, cmap: np.ndarray) -> np.ndarray:
    """Sample the goal image at (u + du, v + dv) for every current pixel (bilinear)."""
    h, w = cmap.shape[:2]
    u = np.arange(w, dtype=np.float32)[None, :] + cmap[..., 0]
    v = np.arange(h, dtype=np.float32)[:, None] + cmap[..., 1]
    return cv2.remap(goal_img, u.astype(np.float32), v.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def colorize(cmap: np.ndarray, max_px: float | None = None) -> np.ndarray:
    """Optical-flow style colouring (hue = direction, value = magnitude); invalid pixels black. uint8 RGB."""
    du, dv, valid = cmap[..., 0], cmap[..., 1], cmap[..., 2] > 0.5
    mag, ang = cv2.cartToPolar(du.astype(np.float32), dv.astype(np.float32))
    if max_px is None:
        max_px = float(np.percentile(mag[valid], 99)) if valid.any() else 1.0
    hsv = np.zeros(cmap.shape[:2] + (3,), dtype=np.uint8)
    hsv[..., 0] = (ang * 90 / np.pi).astype(np.uint8)
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(mag / max(max_px, 1e-6) * 255, 0, 255).astype(np.uint8)
    hsv[..., 2][valid] = np.maximum(hsv[..., 2][valid], 40)
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    rgb[~valid] = 0
    return rgb


# --------------------------------------------------------------------------- estimate quality

POOL_CELLS = 16  # the policy's perception module sees the map at 16 x 16


def pooled(cmap: np.ndarray, cells: int = POOL_CELLS) -> np.ndarray:
    """(..., H, W, 3) maps -> (..., cells, cells, 3): the mean offset per cell with invalid pixels
    read as zero (as the policy reads them) and the fraction of valid pixels of the cell."""
    h, w = cmap.shape[-3:-1]
    m = np.asarray(cmap, np.float32)
    m = m.reshape(m.shape[:-3] + (cells, h // cells, cells, w // cells, 3))
    return m.mean(axis=(-4, -2))


def estimate_errors(pred: np.ndarray, gt: np.ndarray) -> dict:
    """Sums for the quality of estimated maps ``pred`` against GT maps ``gt`` (both (B, H, W, 3)),
    to be added over batches and finished by :func:`finish_errors`."""
    pv, gv = pred[..., 2] > 0.5, gt[..., 2] > 0.5
    both = pv & gv
    err = np.hypot(pred[..., 0] - gt[..., 0], pred[..., 1] - gt[..., 1])[both]
    pp, pg = pooled(pred), pooled(gt)
    cell = pg[..., 2] > 0
    perr = np.hypot(pp[..., 0] - pg[..., 0], pp[..., 1] - pg[..., 1])[cell]
    return {"pairs": len(pred), "both": int(both.sum()), "epe_sum": float(err.sum()),
            "within1": int((err < 1).sum()), "within3": int((err < 3).sum()), "within5": int((err < 5).sum()),
            "inter": int(both.sum()), "union": int((pv | gv).sum()), "gt_valid": int(gv.sum()), "pred_valid": int(pv.sum()),
            "cells": int(cell.sum()), "pooled_sum": float(perr.sum()), "epe_list": err}


def finish_errors(acc: list[dict]) -> dict:
    """The summary of :func:`estimate_errors` sums: end-point error (px) on the pixels valid in both
    maps (mean and median), the share of those within 1 / 3 / 5 px, validity IoU, coverage (the share
    of GT-valid pixels the estimate marks valid), precision (the share of estimate-valid pixels that
    are GT-valid) and the 16 x 16 pooled end-point error over the cells with any GT-valid pixel. The
    median is None where no pixel is valid in both (strict JSON has no NaN)."""
    if not acc:
        raise ValueError("finish_errors needs the sums of at least one batch")
    s = {k: sum(a[k] for a in acc) for k in acc[0] if k != "epe_list"}
    errs = np.concatenate([a["epe_list"] for a in acc])
    both = max(s["both"], 1)
    return {"pairs": s["pairs"], "epe_px": s["epe_sum"] / both, "epe_median_px": float(np.median(errs)) if len(errs) else None,
            "within_1px": s["within1"] / both, "within_3px": s["within3"] / both, "within_5px": s["within5"] / both,
            "valid_iou": s["inter"] / max(s["union"], 1), "coverage": s["inter"] / max(s["gt_valid"], 1),
            "precision": s["inter"] / max(s["pred_valid"], 1), "pooled16_epe_px": s["pooled_sum"] / max(s["cells"], 1)}


def forward_backward(fwd: np.ndarray, bwd: np.ndarray, max_fb_px: float) -> np.ndarray:
    """The CONTRACTS §2 map of the flow ``fwd`` (current -> goal, H x W x 2 or a map with a valid
    channel), kept where the flow ``bwd`` (goal -> current), read at the target, returns within
    ``max_fb_px`` of the start, the target is inside the image, and both maps mark it valid."""
    h, w = fwd.shape[:2]
    u = np.arange(w, dtype=np.float32)[None, :] + fwd[..., 0]
    v = np.arange(h, dtype=np.float32)[:, None] + fwd[..., 1]
    back = cv2.remap(np.ascontiguousarray(bwd[..., :2]), u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=(1e4, 1e4))
    fb = np.hypot(fwd[..., 0] + back[..., 0], fwd[..., 1] + back[..., 1])
    valid = (fb < max_fb_px) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
    if fwd.shape[-1] == 3:  # maps with a valid channel: both ends must be valid
        bvalid = cv2.remap(np.ascontiguousarray(bwd[..., 2]), u, v, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        valid &= (fwd[..., 2] > 0.5) & (bvalid > 0.5)
    out = np.zeros((h, w, 3), np.float32)
    out[..., 0] = np.where(valid, fwd[..., 0], 0)
    out[..., 1] = np.where(valid, fwd[..., 1], 0)
    out[..., 2] = valid
    return out


def mirror_average(fwd: np.ndarray, mirrored: np.ndarray) -> np.ndarray:
    """Test-time mirror augmentation of a CONTRACTS §2 map: ``mirrored`` is the map of the two
    images flipped left-right (as estimated, not yet flipped back). Flipped back (columns reversed,
    ``du`` negated), it is averaged with ``fwd`` where both mark the pixel valid; elsewhere invalid."""
    back = mirrored[:, ::-1].copy()
    back[..., 0] *= -1
    valid = (fwd[..., 2] > 0.5) & (back[..., 2] > 0.5)
    out = np.zeros_like(fwd, dtype=np.float32)
    out[..., :2] = np.where(valid[..., None], (fwd[..., :2] + back[..., :2]) / 2, 0)
    out[..., 2] = valid
    return out
