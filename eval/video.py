"""Episode videos in the style of the paper's Figure 1: the current view, the goal view, the
coloured correspondence map the policy saw (when it was estimated from the images, the GT map
beside it), and its 7 action values, one frame per step.

Frames come from the one rollout loop's ``on_step`` hook; the MP4 (H.264) is written with PyAV,
which LeRobot already installs.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from lvs.correspondence import colorize

PANEL = 192
_NAMES = ("hard R", "R", "slight R", "straight", "slight L", "L", "hard L")


def _panel(img: np.ndarray, title: str) -> np.ndarray:
    p = cv2.resize(img, (PANEL, PANEL), interpolation=cv2.INTER_NEAREST)
    p = np.ascontiguousarray(p)
    cv2.rectangle(p, (0, 0), (PANEL, 16), (0, 0, 0), -1)
    cv2.putText(p, title, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return p


def _bars(values: np.ndarray, action) -> np.ndarray:
    """The 7 action values as a bar chart; the chosen action in orange."""
    p = np.full((PANEL, PANEL, 3), 255, np.uint8)
    cv2.putText(p, "action values", (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    v = np.asarray(values, float)
    if v.size != 7 or not np.isfinite(v).all():
        return p
    lo, hi = float(v.min()), float(v.max())
    span = max(hi - lo, 1e-9)
    top, bottom = 24, PANEL - 30
    w = PANEL // 8
    for i in range(7):
        x0 = 8 + i * (w + 3)
        h = int((v[i] - lo) / span * (bottom - top - 10)) + 10
        color = (255, 140, 0) if i == action else (70, 110, 200)
        cv2.rectangle(p, (x0, bottom - h), (x0 + w, bottom), color, -1)
        cv2.putText(p, str(i), (x0 + w // 3, bottom + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    if not isinstance(action, (int, np.integer)):  # a continuous Motion
        name, action = f"turn {np.degrees(action.heading_offset):+.0f} deg", -1
    else:
        name = _NAMES[action] if 0 <= action < 7 else "stop"
    cv2.putText(p, f"-> {name}", (4, PANEL - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return p


def frame(obs: dict, values: np.ndarray, action: int, caption: str, cmap: np.ndarray | None = None,
          estimated: bool = False) -> np.ndarray:
    """One video frame: current | goal | correspondence | action values, with a caption strip; with
    ``estimated`` the map the policy estimated from the images, then the GT map beside it."""
    cm = obs["correspondence"] if cmap is None else cmap
    maps = [_panel(colorize(cm), "estimated from RGB" if estimated else "correspondence")]
    if estimated:
        maps.append(_panel(colorize(obs["correspondence"]), "GT map (not used)"))
    row = np.concatenate([_panel(obs["rgb"], "current view"), _panel(obs["goal_rgb"], "goal view"), *maps,
                          _bars(values, action)], 1)
    strip = np.zeros((20, row.shape[1], 3), np.uint8)
    cv2.putText(strip, caption, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([row, strip], 0)


class EpisodeRecorder:
    """Collects frames through ``on_step`` and writes them as one MP4 at ``close``."""

    def __init__(self, path: Path, fps: int = 4):
        self.path, self.fps = Path(path), fps
        self.frames: list[np.ndarray] = []
        self.caption = ""

    def on_step(self, obs, info, action, reward, terminated, truncated, next_info, controller) -> None:
        why = controller.explain()
        values, cmap = why.values, why.correspondence
        d = info.get("d_polar", float("nan"))
        cap = f"{self.caption}  step {info['steps'] + 1}  d_polar {d:.2f}"
        if terminated or truncated:
            cap += "  SUCCESS" if next_info["success"] else ("  COLLISION" if next_info["collision"] else "  TIME OUT")
        # a policy reading an estimated map, or IBVS / PBVS on the estimator's features (corr:RUN)
        estimated = (getattr(getattr(controller, "source", None), "estimate", "gt") != "gt"
                     or (getattr(controller, "features", None) == "corr" and cmap is not None))
        self.frames.append(frame(obs, values, action, cap, cmap, estimated))

    def end_episode(self) -> None:
        if self.frames:  # hold the last frame for a second
            self.frames += [self.frames[-1]] * self.fps

    def close(self) -> Path | None:
        if not self.frames:
            return None
        import av

        self.path.parent.mkdir(parents=True, exist_ok=True)
        h, w = self.frames[0].shape[:2]
        with av.open(str(self.path), "w") as out:
            st = out.add_stream("libx264", rate=self.fps)
            st.width, st.height, st.pix_fmt = w, h, "yuv420p"
            for f in self.frames:
                for pkt in st.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                    out.mux(pkt)
            for pkt in st.encode():
                out.mux(pkt)
        return self.path
