"""Dataset feature keys and the LeRobot feature spec of an lvs dataset (CONTRACTS §3)."""

from __future__ import annotations

RGB = "observation.images.rgb"
GOAL_RGB = "observation.images.goal_rgb"
DEPTH = "observation.images.depth"
GOAL_DEPTH = "observation.images.goal_depth"
CORRESPONDENCE = "observation.correspondence"
STATE = "observation.state"
GOAL_POSE = "observation.goal_pose"
ORACLE_VALUES = "observation.oracle_values"
ACTION = "action"
DRIVER_ACTION = "driver.action"  # lvs datagen --driver: the action the driver took (``action`` stays the oracle's)
REWARD = "next.reward"
DONE = "next.done"
SUCCESS = "next.success"
GOAL_BOX = "observation.goal_box"  # object goals only: the crop (x0, y0, x1, y1), -1s for a view goal
GOAL_OBJECT = "observation.goal_object"  # object goals only: the furniture piece's scene box index, -1 for a view goal

TASK = "drive until the camera sees the goal view"
FPS = 10
VIDEO_BACKEND = "pyav"  # torchcodec cannot load without a system FFmpeg; choose PyAV explicitly
CORRESPONDENCE_DTYPE = "float16"


def goal_frame(info: dict) -> dict:
    """The object-goal keys of one frame (``-1`` for a view goal of a mixed dataset)."""
    import numpy as np

    box = info.get("goal_box") or (-1, -1, -1, -1)
    obj = info.get("goal_object")
    return {GOAL_BOX: np.asarray(box, dtype=np.int32), GOAL_OBJECT: np.array([-1 if obj is None else obj], dtype=np.int32)}


def dataset_features(resolution: int, objects: bool = False, driven: bool = False) -> dict:
    """LeRobot ``features`` for images stored as (lossless) image files: PNG RGB, TIFF float depth.
    ``objects``: the datasets of ``--goal object`` / ``mixed`` also carry the goal crop's box and object;
    ``driven``: those of ``--driver`` also carry the action the driver took."""
    n = int(resolution)
    hwc = ["height", "width", "channels"]
    img = {"dtype": "image", "shape": (n, n, 3), "names": hwc}
    dep = {"dtype": "image", "shape": (n, n, 1), "names": hwc, "info": {"is_depth_map": True}}
    return {
        RGB: dict(img),
        GOAL_RGB: dict(img),
        DEPTH: {**dep, "info": dict(dep["info"])},
        GOAL_DEPTH: {**dep, "info": dict(dep["info"])},
        CORRESPONDENCE: {"dtype": CORRESPONDENCE_DTYPE, "shape": (n, n, 3), "names": ["height", "width", "du_dv_valid"]},
        STATE: {"dtype": "float32", "shape": (3,), "names": ["x", "y", "theta"]},
        GOAL_POSE: {"dtype": "float32", "shape": (3,), "names": ["x", "y", "theta"]},
        ORACLE_VALUES: {"dtype": "float32", "shape": (7,), "names": [f"a{i}" for i in range(7)]},
        ACTION: {"dtype": "int64", "shape": (1,), "names": ["action_index"]},
        REWARD: {"dtype": "float32", "shape": (1,), "names": None},
        DONE: {"dtype": "bool", "shape": (1,), "names": None},
        SUCCESS: {"dtype": "bool", "shape": (1,), "names": None},
        **({GOAL_BOX: {"dtype": "int32", "shape": (4,), "names": ["x0", "y0", "x1", "y1"]},
            GOAL_OBJECT: {"dtype": "int32", "shape": (1,), "names": None}} if objects else {}),
        **({DRIVER_ACTION: {"dtype": "int64", "shape": (1,), "names": ["action_index"]}} if driven else {}),
    }
